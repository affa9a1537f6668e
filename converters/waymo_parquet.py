"""Waymo v2 dataset folder (Apache Parquet components) -> fpeval ground truth.

Reads ``lidar_box/*.parquet`` (one file per segment) and, when present, the matching
``vehicle_pose/*.parquet`` for ego poses and ``stats/*.parquet`` for each frame's
time_of_day / location / weather (frame columns of those names, '' where a frame has no row), through pyarrow (extra ``fpeval[waymo]``), reading
only the columns below. Column names are the v2 schema's (waymo-open-dataset
``src/waymo_open_dataset/v2/perception/box.py : LiDARBoxComponent``, ``pose.py :
VehiclePoseComponent``, ``base.py`` keys, ``column_types.py : Box3d`` with size x/y/z = length /
width / height), checked against the 1.6.7 wheel.

Frames: per segment file (sorted by name), the vehicle_pose rows in file order (so frames
without boxes are kept), then any lidar_box frame missing from vehicle_pose is an error; with no
vehicle_pose folder, frames in order of first appearance in lidar_box and identity poses.
Boxes: lidar_box rows in file order; mapping as in :mod:`fpeval.converters.waymo_objects`.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from fpeval.converters.waymo_labels import _ROW_FIELDS, Progress, frame_columns, labels_to_dataset
from fpeval.converters.waymo_protos import TYPE_UNKNOWN
from fpeval.dataset import Dataset
from fpeval.errors import InputError, MissingExtraError
from fpeval.protocol_data import WAYMO_CONTEXT_STATS

KEY_SEGMENT = "key.segment_context_name"
KEY_TIMESTAMP = "key.frame_timestamp_micros"
KEY_OBJECT_ID = "key.laser_object_id"
_B = "[LiDARBoxComponent]"
# fpeval label field -> v2 column
LIDAR_BOX_COLUMNS = {
    "center_x": f"{_B}.box.center.x",
    "center_y": f"{_B}.box.center.y",
    "center_z": f"{_B}.box.center.z",
    "length": f"{_B}.box.size.x",
    "width": f"{_B}.box.size.y",
    "height": f"{_B}.box.size.z",
    "heading": f"{_B}.box.heading",
    "type": f"{_B}.type",
    "num_points": f"{_B}.num_lidar_points_in_box",
    "speed_x": f"{_B}.speed.x",
    "speed_y": f"{_B}.speed.y",
    "difficulty": f"{_B}.difficulty_level.detection",
}
REQUIRED_BOX_COLUMNS = ("center_x", "center_y", "center_z", "length", "width", "height", "heading", "type")
POSE_COLUMN = "[VehiclePoseComponent].world_from_vehicle.transform"
# v2 ``context.py : StatsComponent`` (folder stats/, one row per frame) -> fpeval frame column
STATS_COLUMNS = {name: f"[StatsComponent].{name}" for name in WAYMO_CONTEXT_STATS}
# label field names as messages show them (the v1 proto's) -> v2 column
_MESSAGE_FIELD = {
    "box": f"{_B}.box", "type": LIDAR_BOX_COLUMNS["type"],
    **{f"box.{k}": LIDAR_BOX_COLUMNS[k] for k in ("center_x", "center_y", "center_z", "length", "width", "height", "heading")},
    "detection_difficulty_level": LIDAR_BOX_COLUMNS["difficulty"],
    "num_lidar_points_in_box": LIDAR_BOX_COLUMNS["num_points"],
}


def _pyarrow():
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise MissingExtraError("pyarrow", "waymo", "Reading Waymo v2 parquet folders") from None
    return pq


def find_v2_root(path: str | os.PathLike[str]) -> Path | None:
    """The v2 folder holding ``lidar_box/`` (``path`` itself or its parent), else None."""
    p = Path(path)
    if (p / "lidar_box").is_dir():
        return p
    if p.name == "lidar_box" and p.is_dir():
        return p.parent
    return None


def v2_components(path: str | os.PathLike[str]) -> list[str]:
    """Names of the sub-folders of ``path`` holding ``*.parquet`` files (v2 component tables)."""
    p = Path(path)
    try:
        subs = sorted(q for q in p.iterdir() if q.is_dir())
    except OSError:
        return []
    return [q.name for q in subs if any(q.glob("*.parquet"))]


def missing_table_error(path: str | os.PathLike[str]) -> InputError | None:
    """The error for a v2-looking folder (component sub-folders of parquet files) that lacks
    the ``lidar_box`` table, naming it and the tables it has; None if it does not look like v2."""
    found = v2_components(path)
    if not found:
        return None
    return InputError(str(path), f"Waymo v2 folder without the lidar_box table (lidar_box/*.parquet, needed for boxes); "
                                 f"it has: {', '.join(found)}", field="lidar_box")


def _read_columns(pq, path: Path, wanted: list[str], required: Iterable[str]):
    try:
        schema = pq.read_schema(path)
    except Exception as exc:  # pyarrow raises ArrowInvalid / OSError variants
        raise InputError(str(path), f"not a readable parquet file ({type(exc).__name__}: {exc})") from None
    names = set(schema.names)
    for col in required:
        if col not in names:
            raise InputError(str(path), "missing column (not a Waymo v2 component file?)", field=col)
    present = [c for c in wanted if c in names]
    try:
        return pq.read_table(path, columns=present)
    except Exception as exc:
        raise InputError(str(path), f"not a readable parquet file ({type(exc).__name__}: {exc})") from None


def _column(table, name: str, dtype, fill, path: Path, required: bool) -> np.ndarray:
    if name not in table.column_names:
        return np.full(table.num_rows, fill, dtype=dtype)
    col = table.column(name)
    nulls = col.is_null().to_numpy(zero_copy_only=False)
    if required and nulls.any():
        raise InputError(str(path), "null value", field=name, row=int(np.flatnonzero(nulls)[0]))
    values = col.fill_null(fill).to_numpy(zero_copy_only=False) if nulls.any() else col.to_numpy(zero_copy_only=False)
    return np.asarray(values).astype(dtype)


class _V2Frames:
    """The frames of a v2 folder in the order met: segment name, timestamp (us) and ego pose
    ((4, 4) float64 world_from_vehicle) each; ``no_pose`` counts the identity poses given to
    frames without a vehicle_pose/ component."""

    def __init__(self) -> None:
        self.contexts: list[str] = []
        self.stamps: list[int] = []
        self.poses: list[np.ndarray] = []
        self.no_pose = 0

    def add(self, key: tuple[str, int], pose: np.ndarray) -> int:
        """Append frame ``key`` = (segment, timestamp) with ``pose``; return its index."""
        f = len(self.contexts)
        self.contexts.append(key[0])
        self.stamps.append(key[1])
        self.poses.append(pose)
        return f


def read_v2(
    root: str | os.PathLike[str], progress: Progress | None = None, warnings: list[str] | None = None,
) -> Dataset:
    """Read a v2 folder (holding ``lidar_box/``, optionally ``vehicle_pose/``) as ground truth.

    ``progress(n)``: called with 1 per segment file. Raises InputError naming the parquet file,
    the column and the row on bad input.
    """
    pq = _pyarrow()
    base, box_files = _v2_box_files(root)
    pose_dir = base / "vehicle_pose"
    frames = _V2Frames()
    chunks: list[dict[str, np.ndarray]] = []
    files: list[Path] = []
    dropped = 0
    for file_index, path in enumerate(box_files):
        files.append(path)
        chunk, unknown = _read_box_file(pq, path, file_index, pose_dir, frames)
        dropped += unknown
        chunks.append(chunk)
        if progress is not None:
            progress(1)
    if not frames.contexts:
        raise InputError(str(base), "no frames in the input (empty lidar_box / vehicle_pose components)")
    arr = {k: np.concatenate([c[k] for c in chunks]) for k in _ROW_FIELDS}

    def where(i: int, label_field: str) -> tuple[str, str, int]:
        return str(files[int(arr["file"][i])]), _MESSAGE_FIELD.get(label_field, label_field), int(arr["record"][i])

    frame_cols = frame_columns(frames.contexts, frames.stamps)
    frame_cols["ego_pose"] = np.stack(frames.poses) if frames.poses else np.zeros((0, 4, 4))
    frame_cols.update(_read_stats(pq, base / "stats", files, frames))
    notes = [f"{frames.no_pose} frame(s) have no vehicle_pose/ component: identity ego_pose"] if frames.no_pose else []
    return labels_to_dataset(
        arr, frame_cols, "gt", where, source=str(base), source_format="waymo_v2_parquet",
        dropped_unknown=dropped, warnings=warnings, notes=notes,
    )


def _read_stats(pq, stats_dir: Path, box_files: list[Path], frames: _V2Frames) -> dict[str, np.ndarray]:
    """The frames' context stats from ``stats/<segment file>`` (same names as lidar_box/), as
    (F,) str columns; {} without a stats/ folder."""
    if not stats_dir.is_dir():
        return {}
    index = {key: f for f, key in enumerate(zip(frames.contexts, frames.stamps, strict=True))}
    out = {name: np.full(len(frames.contexts), "", dtype=object) for name in STATS_COLUMNS}
    for path in box_files:
        stats_path = stats_dir / path.name
        if not stats_path.exists():
            continue
        table = _read_columns(pq, stats_path, [KEY_SEGMENT, KEY_TIMESTAMP, *STATS_COLUMNS.values()], [KEY_SEGMENT, KEY_TIMESTAMP])
        seg = _column(table, KEY_SEGMENT, object, "", stats_path, True).astype(str)
        ts = _column(table, KEY_TIMESTAMP, np.int64, 0, stats_path, True)
        rows = [index.get(key, -1) for key in zip(seg.tolist(), ts.tolist(), strict=True)]
        for name, column in STATS_COLUMNS.items():
            if column not in table.column_names:
                continue
            values = _column(table, column, object, "", stats_path, False).astype(str)
            for r, f in enumerate(rows):
                if f >= 0:
                    out[name][f] = values[r]
    return {name: col.astype(str) for name, col in out.items()}


def _v2_box_files(root: str | os.PathLike[str]) -> tuple[Path, list[Path]]:
    """The v2 folder and its ``lidar_box/*.parquet`` files, sorted by name (at least one)."""
    base = find_v2_root(root)
    if base is None:
        raise missing_table_error(root) or InputError(str(root), "not a Waymo v2 folder: no lidar_box/ folder inside")
    box_files = sorted((base / "lidar_box").glob("*.parquet"))
    if not box_files:
        raise InputError(str(base / "lidar_box"), "folder holds no .parquet files")
    return base, box_files


def _read_box_file(pq, path: Path, file_index: int, pose_dir: Path, frames: _V2Frames) -> tuple[dict[str, np.ndarray], int]:
    """The label rows (:data:`_ROW_FIELDS`) of one lidar_box file, TYPE_UNKNOWN dropped, and how
    many were dropped. Its frames (with the poses of the matching vehicle_pose file, if that
    folder exists) are added to ``frames``."""
    wanted = [KEY_SEGMENT, KEY_TIMESTAMP, KEY_OBJECT_ID, *LIDAR_BOX_COLUMNS.values()]
    required = [KEY_SEGMENT, KEY_TIMESTAMP, *(LIDAR_BOX_COLUMNS[k] for k in REQUIRED_BOX_COLUMNS)]
    table = _read_columns(pq, path, wanted, required)
    seg = _column(table, KEY_SEGMENT, object, "", path, True).astype(str)
    ts = _column(table, KEY_TIMESTAMP, np.int64, 0, path, True)
    frame_of: dict[tuple[str, int], int] = {}
    pose_path = pose_dir / path.name
    if pose_dir.is_dir():
        if not pose_path.exists():
            raise InputError(str(pose_path), "no such file (vehicle_pose/ lacks this segment of lidar_box/)")
        pseg, pts, mats = _read_poses(pq, pose_path)
        _add_pose_frames(pose_path, pseg, pts, mats, frames, frame_of)
    frame = _box_frames(path, seg, ts, pose_dir, pose_path, frames, frame_of)
    cols = _box_rows(table, path, frame, file_index)
    keep = cols["type"] != TYPE_UNKNOWN
    return {k: v[keep] for k, v in cols.items()}, int((~keep).sum())


def _read_poses(pq, pose_path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One vehicle_pose file: segment names (M,) str, timestamps (M,) int64 and the poses
    (M, 4, 4) float64 world_from_vehicle (no nulls, 16 finite values a row)."""
    ptable = _read_columns(pq, pose_path, [KEY_SEGMENT, KEY_TIMESTAMP, POSE_COLUMN], [KEY_SEGMENT, KEY_TIMESTAMP, POSE_COLUMN])
    pseg = _column(ptable, KEY_SEGMENT, object, "", pose_path, True).astype(str)
    pts = _column(ptable, KEY_TIMESTAMP, np.int64, 0, pose_path, True)
    col = ptable.column(POSE_COLUMN)
    nulls = col.is_null().to_numpy(zero_copy_only=False)
    if nulls.any():
        raise InputError(str(pose_path), "null pose", field=POSE_COLUMN, row=int(np.flatnonzero(nulls)[0]))
    flat = np.asarray(col.combine_chunks().flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
    if flat.size != 16 * ptable.num_rows:
        raise InputError(str(pose_path), f"expected 16 values per row, got {flat.size} for {ptable.num_rows} rows", field=POSE_COLUMN)
    mats = flat.reshape(-1, 4, 4)
    bad = ~np.isfinite(mats).reshape(-1, 16).all(axis=1)
    if bad.any():
        raise InputError(str(pose_path), "not finite", field=POSE_COLUMN, row=int(np.flatnonzero(bad)[0]))
    return pseg, pts, mats


def _add_pose_frames(pose_path: Path, pseg: np.ndarray, pts: np.ndarray, mats: np.ndarray, frames: _V2Frames,
                     frame_of: dict[tuple[str, int], int]) -> None:
    """Add the vehicle_pose rows as frames, in file order (so frames without boxes are kept);
    ``frame_of`` maps (segment, timestamp) -> frame; a frame twice is an error."""
    for r, key in enumerate(zip(pseg.tolist(), pts.tolist(), strict=True)):
        if key in frame_of:
            raise InputError(str(pose_path), f"duplicate frame {key[0]}_{key[1]}", field=KEY_TIMESTAMP, row=r)
        frame_of[key] = frames.add(key, mats[r])


def _box_frames(path: Path, seg: np.ndarray, ts: np.ndarray, pose_dir: Path, pose_path: Path, frames: _V2Frames,
                frame_of: dict[tuple[str, int], int]) -> np.ndarray:
    """The frame of each lidar_box row ((N,) int64) from its segment (N,) str and timestamp (N,)
    int64: with vehicle_pose/, one of its frames (else an error); without, frames in order of
    first appearance with identity poses."""
    frame = np.empty(len(seg), dtype=np.int64)
    for r, key in enumerate(zip(seg.tolist(), ts.tolist(), strict=True)):
        f = frame_of.get(key)
        if f is None:
            if pose_dir.is_dir():
                raise InputError(str(path), f"frame {key[0]}_{key[1]} has no row in {pose_path}", field=KEY_TIMESTAMP, row=r)
            f = frame_of[key] = frames.add(key, np.eye(4))
            frames.no_pose += 1
        frame[r] = f
    return frame


def _box_rows(table, path: Path, frame: np.ndarray, file_index: int) -> dict[str, np.ndarray]:
    """The :data:`_ROW_FIELDS` columns of a lidar_box table of N rows with frames ``frame``
    ((N,) int64): the required box columns null-checked (type first), the optional ones filled
    and flagged (``has_num_points``, ``has_difficulty``)."""
    n = table.num_rows
    typ = _column(table, LIDAR_BOX_COLUMNS["type"], np.int64, 0, path, True)
    cols: dict[str, np.ndarray] = {name: np.zeros(n) for name in _ROW_FIELDS}
    cols["frame"] = frame
    for key in ("center_x", "center_y", "center_z", "length", "width", "height", "heading"):
        cols[key] = _column(table, LIDAR_BOX_COLUMNS[key], np.float64, np.nan, path, True)
    cols["type"] = typ
    cols["speed_x"] = _column(table, LIDAR_BOX_COLUMNS["speed_x"], np.float64, np.nan, path, False)
    cols["speed_y"] = _column(table, LIDAR_BOX_COLUMNS["speed_y"], np.float64, np.nan, path, False)
    points_name = LIDAR_BOX_COLUMNS["num_points"]
    if points_name in table.column_names:
        has_points = ~table.column(points_name).is_null().to_numpy(zero_copy_only=False)
    else:
        has_points = np.zeros(n, dtype=bool)
    cols["num_points"] = _column(table, points_name, np.int64, -1, path, False)
    cols["has_num_points"] = has_points
    cols["difficulty"] = _column(table, LIDAR_BOX_COLUMNS["difficulty"], np.int64, 0, path, False)
    diff_name = LIDAR_BOX_COLUMNS["difficulty"]
    cols["has_difficulty"] = (~table.column(diff_name).is_null().to_numpy(zero_copy_only=False)
                              if diff_name in table.column_names else np.zeros(n, dtype=bool))
    cols["id"] = _column(table, KEY_OBJECT_ID, object, "", path, False).astype(str) if n else np.zeros(0, dtype="<U1")
    cols["score"] = np.full(n, np.nan)
    cols["has_score"] = np.zeros(n, dtype=bool)
    cols["overlap_nlz"] = np.zeros(n, dtype=bool)
    cols["has_box"] = np.ones(n, dtype=bool)
    cols["file"] = np.full(n, file_index, dtype=np.int64)
    cols["record"] = np.arange(n, dtype=np.int64)
    cols["item"] = np.full(n, -1, dtype=np.int64)
    return cols
