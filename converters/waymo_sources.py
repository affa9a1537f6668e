"""Which Waymo source a path is, and one entry point that reads any of them.

* a v2 folder: holds ``lidar_box/`` (or is ``lidar_box/``) -> :mod:`fpeval.converters.waymo_parquet`
* ``.tfrecord`` files, or folders of them -> :mod:`fpeval.converters.waymo_tfrecord`
* Objects ``.bin`` files, or folders of ``*.bin`` shards -> :mod:`fpeval.converters.waymo_objects`

The type is decided by content (:mod:`fpeval.converters.waymo_sniff`, the same tests the
sniffer asks the Waymo protocol); only a file no content test recognises falls back to its name
(``.tfrecord`` in it: the segment reader, else the Objects reader), so that the reader names
what is wrong with it. All sources given at once must be of one type.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from fpeval.converters import waymo_objects, waymo_parquet, waymo_tfrecord
from fpeval.converters.waymo_labels import Progress
from fpeval.converters.waymo_sniff import file_type, folder_type
from fpeval.dataset import Dataset, concatenate
from fpeval.errors import InputError

SOURCE_TYPES = ("objects", "tfrecord", "v2")


@dataclass(frozen=True)
class WaymoSources:
    """``type`` (one of SOURCE_TYPES), the files (v2: the roots) and the progress total."""

    type: str
    paths: list[Path]
    total: int
    unit: str


def _classify_one(p: Path) -> tuple[str, list[Path]]:
    if not p.exists():
        raise InputError(str(p), "no such file or folder")
    if p.is_dir():
        root = waymo_parquet.find_v2_root(p)
        if root is not None:
            return "v2", [root]
        found = folder_type(p)
        records = sorted(q for q in p.iterdir() if q.is_file() and ".tfrecord" in q.name)
        if found == "tfrecord" or (found is None and records):
            return "tfrecord", records or sorted(q for q in p.iterdir() if q.is_file() and file_type(q) == "tfrecord")
        bins = sorted(q for q in p.iterdir() if q.is_file() and q.suffix == ".bin")
        if bins:
            return "objects", bins
        missing = waymo_parquet.missing_table_error(p)
        if missing is not None:
            raise missing
        raise InputError(str(p), "folder holds no Waymo data (no lidar_box/, *.tfrecord or *.bin)")
    if p.suffix == ".parquet" and p.parent.name == "lidar_box":
        return "v2", [p.parent.parent]
    found = file_type(p)
    if found == "v2":
        return "v2", [p.parent.parent]
    if found is not None:
        return found, [p]
    return ("tfrecord" if ".tfrecord" in p.name else "objects"), [p]


def classify(paths: Iterable[str | os.PathLike[str]]) -> WaymoSources:
    """Recognise the sources (by folder layout, name, then content); they must agree."""
    paths = [Path(p) for p in paths]
    if not paths:
        raise InputError(None, "no input given")
    kinds: list[str] = []
    files: list[Path] = []
    for p in paths:
        kind, found = _classify_one(p)
        if kinds and kind != kinds[0]:
            raise InputError(str(p), f"is a {kind} source but {paths[0]} is a {kinds[0]} source: convert them separately")
        kinds.append(kind)
        files.extend(f for f in found if f not in files)
    kind = kinds[0]
    if kind == "v2":
        total = sum(len(list((waymo_parquet.find_v2_root(r) / "lidar_box").glob("*.parquet"))) for r in files)
        return WaymoSources(kind, files, total, "segments")
    return WaymoSources(kind, files, sum(f.stat().st_size for f in files), "bytes")


def read_sources(
    sources: WaymoSources,
    kind: str | None = None,
    progress: Progress | None = None,
    warnings: list[str] | None = None,
    verify_crc: bool = True,
) -> Dataset:
    """Read classified sources into one Dataset. ``kind`` applies to Objects files only."""
    if sources.type != "objects" and kind == "pred":
        raise InputError(str(sources.paths[0]), f"{sources.type} sources hold ground truth only (got --kind pred)")
    if sources.type == "objects":
        return waymo_objects.read_objects(sources.paths, kind=kind, progress=progress, warnings=warnings)
    if sources.type == "tfrecord":
        return waymo_tfrecord.read_tfrecords(sources.paths, progress=progress, warnings=warnings, verify_crc=verify_crc)
    parts = [waymo_parquet.read_v2(root, progress=progress, warnings=warnings) for root in sources.paths]
    return parts[0] if len(parts) == 1 else concatenate(parts, [str(r) for r in sources.paths])

