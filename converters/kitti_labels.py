"""KITTI object labels (``label_2/*.txt`` + ``calib/*.txt`` + ``ImageSets``) -> fpeval ground truth.

A label line is ``type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y [score]``
(the devkit's readme). Every field is kept in the ``kitti_*`` box columns, verbatim; the boxes
also go to the LiDAR frame through the frame's calibration (:mod:`.kitti_calib`, OpenPCDet's
transform) so the LiDAR tools (``view``, the model) see them. DontCare regions have no 3D box
(their file values are -1 / -1000 / -10): they are rows of type DontCare with a zero-size box
at the LiDAR origin (``meta.allow_zero_size``) and their 2D box kept.

``frame_id`` is the sample index (``000123``); ``lidar_path`` ``velodyne/000123.bin`` relative
to the folder given; ``image_shape`` the PNG's size when ``image_2/`` is there, else unknown.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np

from fpeval.converters.kitti_calib import Calib, camera_to_lidar, parse_calib
from fpeval.dataset import Dataset, Meta, make_dataset
from fpeval.errors import InputError
from fpeval.protocol_data import kitti_detection

SPLITS = ("train", "val", "trainval", "test")


def type_names() -> tuple[str, ...]:
    return tuple(kitti_detection()["type_names"])


def parse_label_lines(path: str, text: str, with_score: bool) -> dict[str, np.ndarray]:
    """The rows of one label / result file as arrays (``score`` NaN when absent and allowed)."""
    names, nums = [], []
    for line_no, line in enumerate(text.splitlines()):
        parts = line.split()
        if not parts:
            continue
        if len(parts) not in (15, 16) or (len(parts) == 16 and not with_score):
            raise InputError(path, f"expected 15 fields{' (16 with a score)' if with_score else ''}, got {len(parts)}",
                             row=line_no)
        try:
            values = [float(v) for v in parts[1:]]
        except ValueError:
            bad = next(i for i, v in enumerate(parts[1:]) if not _is_float(v))
            raise InputError(path, f"not a number: {parts[bad + 1][:20]!r}", field=_FIELDS[bad + 1], row=line_no) from None
        if not all(np.isfinite(values)):
            bad = int(np.flatnonzero(~np.isfinite(values))[0])
            raise InputError(path, "must be finite", field=_FIELDS[bad + 1], row=line_no)
        if len(values) == 14:
            values.append(np.nan)
        names.append(parts[0])
        nums.append(values)
    arr = np.array(nums, dtype=np.float64).reshape(-1, 15)
    return {"name": np.array(names, dtype=str), "truncated": arr[:, 0], "occluded": arr[:, 1], "alpha": arr[:, 2],
            "bbox": arr[:, 3:7], "dimensions": arr[:, 7:10], "location": arr[:, 10:13], "rotation_y": arr[:, 13],
            "score": arr[:, 14]}


_FIELDS = ("type", "truncated", "occluded", "alpha", "x1", "y1", "x2", "y2", "h", "w", "l", "x", "y", "z",
           "rotation_y", "score")


def _is_float(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


def png_shape(path: Path) -> tuple[int, int] | None:
    """(height, width) from a PNG's IHDR, without decoding; None when not a PNG."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    width, height = struct.unpack(">II", head[16:24])
    return int(height), int(width)


def split_ids(root: Path, split: str | None) -> list[str] | None:
    """Frame ids of ``split``: a file path, or a name looked up in ``ImageSets/`` beside or above ``root``."""
    if split is None:
        return None
    cand = [Path(split)] if split not in SPLITS else [root / "ImageSets" / f"{split}.txt",
                                                       root.parent / "ImageSets" / f"{split}.txt"]
    for c in cand:
        if c.is_file():
            return [line.strip() for line in c.read_text().splitlines() if line.strip()]
    raise InputError(str(cand[0]), f"split file not found (looked at {', '.join(map(str, cand))})", field="split")


def box_columns(rows: dict[str, np.ndarray], calib: Calib, names: tuple[str, ...], path: str,
                dont_care: str = "DontCare") -> dict[str, np.ndarray]:
    """Dataset box columns of one frame's parsed rows (labels from ``names``)."""
    lookup = {n: i for i, n in enumerate(names)}
    folded = {n.lower(): i for i, n in enumerate(names)}
    labels = np.empty(len(rows["name"]), dtype=np.int16)
    for k, name in enumerate(rows["name"].tolist()):
        idx = lookup.get(name, folded.get(name.lower()))
        if idx is None:
            raise InputError(path, f"unknown type '{name}' (KITTI types: {', '.join(names)})", field="type", row=k)
        labels[k] = idx
    dc = rows["name"] == dont_care
    center, size, yaw = camera_to_lidar(rows["location"], rows["dimensions"], rows["rotation_y"], calib)
    center[dc] = 0.0
    size[dc] = 0.0
    yaw[dc] = 0.0
    bad = ~dc & ~(rows["dimensions"] > 0).all(axis=1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise InputError(path, f"dimensions must be > 0, got {rows['dimensions'][k].tolist()}", field="h w l", row=k)
    return {"center": center, "size": size, "yaw": yaw, "label": labels, "score": rows["score"],
            "kitti_truncated": rows["truncated"], "kitti_occluded": rows["occluded"].astype(np.int8),
            "kitti_alpha": rows["alpha"], "kitti_bbox": rows["bbox"], "kitti_dimensions": rows["dimensions"],
            "kitti_location": rows["location"], "kitti_rotation_y": rows["rotation_y"]}


def calib_columns(calibs: list[Calib]) -> dict[str, np.ndarray]:
    return {"kitti_P2": np.array([c.P2 for c in calibs]).reshape(-1, 3, 4),
            "kitti_R0_rect": np.array([c.R0_rect for c in calibs]).reshape(-1, 3, 3),
            "kitti_Tr_velo_to_cam": np.array([c.Tr_velo_to_cam for c in calibs]).reshape(-1, 3, 4)}


def read_kitti(root: str | Path, split: str | None = None, label_dir: str = "label_2",
               progress: Callable[[int], None] | None = None) -> Dataset:
    """The KITTI folder ``root`` (``training/``: ``label_2/``, ``calib/``, optional ``image_2/``)
    as ground truth, frames of ``split`` (a name in ``ImageSets`` or a file of ids; default: every
    label file, sorted)."""
    base = Path(root)
    if not base.is_dir():
        raise InputError(str(base), "no such folder (expected a KITTI training/ folder with label_2/ and calib/)")
    labels = base / label_dir
    calib_dir = base / "calib"
    for d in (labels, calib_dir):
        if not d.is_dir():
            raise InputError(str(d), "not a folder (expected a KITTI training/ folder with label_2/ and calib/)")
    ids = split_ids(base, split)
    if ids is None:
        ids = sorted(p.stem for p in labels.glob("*.txt"))
    if not ids:
        raise InputError(str(labels), "no label files")
    names = type_names()
    cols: dict[str, list[np.ndarray]] = {}
    counts, calibs, shapes = [], [], []
    for fid in ids:
        lp = labels / f"{fid}.txt"
        if not lp.is_file():
            raise InputError(str(lp), f"label file of frame '{fid}' not found")
        calib = parse_calib(calib_dir / f"{fid}.txt")
        rows = parse_label_lines(str(lp), lp.read_text(), with_score=False)
        b = box_columns(rows, calib, names, str(lp))
        b.pop("score")
        for k, v in b.items():
            cols.setdefault(k, []).append(v)
        counts.append(len(rows["name"]))
        calibs.append(calib)
        shapes.append(png_shape(base / "image_2" / f"{fid}.png") or (-1, -1))
        if progress is not None:
            progress(1)
    boxes = {k: np.concatenate(v) for k, v in cols.items()}
    frames = {"frame_id": np.array(ids, dtype=str), "lidar_path": np.array([f"velodyne/{i}.bin" for i in ids]),
              "image_shape": np.array(shapes, dtype=np.int64), **calib_columns(calibs)}
    meta = Meta(kind="gt", dataset="kitti", box_frame="lidar", class_names=names, source=str(base),
                allow_zero_size=bool((boxes["size"] == 0).any()),
                extra={"split": split or "", "label_dir": label_dir})
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return make_dataset(meta, frames=frames, boxes=boxes, frame_offsets=offsets)
