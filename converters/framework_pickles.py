"""What the Det3D ``prediction.pkl`` and OpenPCDet ``result.pkl`` converters share.

Reading the pickle (through the restricted unpickler of :mod:`fpeval.torchpickle`: no code runs,
no torch), checking each per-frame array (one :class:`InputError` naming the file, the field and
the row), matching classes by name, resolving Waymo frames, and building the predictions
:class:`Dataset` in the ground truth's frame (box mapping of :mod:`fpeval.det3d_boxes`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fpeval import torchpickle
from fpeval.dataset import Dataset, Meta, make_dataset
from fpeval.det3d_boxes import (
    columns_to_frame,
    det3d_to_fpeval,
    ego_to_box_frame,
    lidar_to_box_frame,
    nuscenes_attributes,
    pcdet_to_fpeval,
)
from fpeval.errors import InputError
from fpeval.quaternion import quaternion_yaw

NUSCENES_RESULTS_META = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}


def load_pickle(path: str, what: str) -> Any:
    """The file's object with tensors and NumPy arrays as NumPy arrays (restricted unpickler)."""
    return torchpickle.load(path, InputError, what=what)


def check_gt(gt: Dataset, gt_path: str | None) -> None:
    if gt.meta.kind != "gt" or gt.meta.dataset not in ("nuscenes", "waymo"):
        raise InputError(gt_path, f"the ground truth must be a nuScenes or Waymo GT file, got {gt.meta.dataset} {gt.meta.kind}",
                         field="meta")


def array(path: str, value: Any, field: str, width: int | tuple[int, ...] | None, kind: str) -> np.ndarray:
    """``value`` as a checked array: 1-D (``width`` None) or 2-D with ``width`` columns (one of
    a tuple), ``kind`` ``"float"`` (finite numbers), ``"int"`` or ``"str"``."""
    if isinstance(value, (list, tuple)) and kind != "str":
        try:
            value = np.asarray(value, dtype=np.float64 if kind == "float" else np.int64)
        except (TypeError, ValueError):
            raise InputError(path, "not an array of numbers", field=field) from None
    if not isinstance(value, np.ndarray):
        raise InputError(path, f"expected an array (tensor or NumPy), got {type(value).__name__}", field=field)
    arr = value
    if width is None:
        if arr.ndim != 1:
            raise InputError(path, f"shape {arr.shape}, expected (N,)", field=field)
    else:
        widths = (width,) if isinstance(width, int) else width
        if arr.ndim != 2 or arr.shape[1] not in widths:
            want = " or ".join(f"(N, {w})" for w in widths)
            if arr.size == 0 and arr.ndim >= 1 and arr.shape[0] == 0:
                return np.zeros((0, widths[0]))
            raise InputError(path, f"shape {arr.shape}, expected {want}", field=field)
    if kind == "str":
        if arr.size == 0:
            return arr.astype(str)
        if arr.dtype.kind not in "US":
            raise InputError(path, f"dtype {arr.dtype} is not a string type", field=field)
        return arr.astype(str)
    if arr.dtype.kind not in ("biuf" if kind == "float" else "biu") and arr.size:
        raise InputError(path, f"dtype {arr.dtype} is not {'numeric' if kind == 'float' else 'an integer type'}", field=field)
    if kind == "float":
        arr = arr.astype(np.float64)
        bad = ~np.isfinite(arr)
        if bad.any():
            row = int(np.flatnonzero(bad.reshape(len(arr), -1).any(axis=1))[0])
            raise InputError(path, f"must be finite, got {arr[row].tolist()}", field=field, row=row)
        return arr
    return arr.astype(np.int64)


def same_length(path: str, where: str, **arrays: np.ndarray) -> int:
    lengths = {k: len(v) for k, v in arrays.items()}
    n = next(iter(lengths.values()))
    for k, m in lengths.items():
        if m != n:
            first = next(iter(lengths))
            raise InputError(path, f"{m} rows but '{first}' has {n}", field=f"{where}.{k}")
    return n


def class_lookup(names: Sequence[str], target: Sequence[str]) -> dict[str, int]:
    """name -> target index: exact, else case-insensitive (OpenPCDet 'Vehicle' -> 'VEHICLE')."""
    out = {n: i for i, n in enumerate(target)}
    folded = {n.lower(): i for i, n in enumerate(target)}
    for n in names:
        if n not in out and n.lower() in folded:
            out[n] = folded[n.lower()]
    return out


def model_label_map(path: str, model_classes: Sequence[str], target: Sequence[str], source: str) -> np.ndarray:
    """(n_model,) int16 model label -> target class index, by name (case-insensitive fallback)."""
    lookup = class_lookup(model_classes, target)
    missing = [c for c in model_classes if c not in lookup]
    if missing:
        raise InputError(path, f"model class '{missing[0]}' ({source}) is not among the ground truth's classes "
                               f"({', '.join(target)}); pass the model's class order with --classes", field="classes")
    return np.array([lookup[c] for c in model_classes], dtype=np.int16)


# ---- Waymo frames -----------------------------------------------------------------------------
_SEGMENT = re.compile(r"^(?:segment-)?(?P<context>.+?)(?:_with_camera_labels)?(?:\.tfrecord)?_(?P<index>\d+)$")


@dataclass
class WaymoFrames:
    """The GT frames by id, by context (contexts sorted by name) and by position within a context
    (frames of a context in timestamp order: the order of the segment's .tfrecord)."""

    index: dict[str, int]
    contexts: list[str]
    by_context: dict[str, list[int]]

    @classmethod
    def of(cls, gt: Dataset) -> WaymoFrames:
        ids = gt.frame_id.tolist()
        if "context_name" in gt.frames and all(gt.frames["context_name"].tolist()):
            contexts = gt.frames["context_name"].tolist()
        else:
            contexts = [f.rsplit("_", 1)[0] for f in ids]
        ts = gt.frames["timestamp_us"].tolist()
        by: dict[str, list[int]] = {}
        for row, ctx in enumerate(contexts):
            by.setdefault(ctx, []).append(row)
        for rows in by.values():
            rows.sort(key=lambda r: (ts[r], r))
        return cls({f: i for i, f in enumerate(ids)}, sorted(by), by)

    def at(self, context: str, position: int) -> int | None:
        rows = self.by_context.get(context)
        if rows is None or not 0 <= position < len(rows):
            return None
        return rows[position]


def pcdet_waymo_row(frames: WaymoFrames, frame_id: Any, metadata: Any) -> int | None:
    """GT row of an OpenPCDet Waymo frame: ``metadata`` context + timestamp when present, else
    ``frame_id`` = ``<tfrecord stem>_<NNN>`` (segment context, frame position in the segment)."""
    if isinstance(metadata, Mapping) and isinstance(metadata.get("context_name"), str) and "timestamp_micros" in metadata:
        row = frames.index.get(f"{metadata['context_name']}_{int(metadata['timestamp_micros'])}")
        if row is not None:
            return row
    if isinstance(frame_id, str):
        m = _SEGMENT.match(frame_id)
        if m:
            return frames.at(m["context"], int(m["index"]))
        return frames.index.get(frame_id)
    return None


# ---- building the dataset ---------------------------------------------------------------------
@dataclass
class FrameBoxes:
    """One frame's boxes as read: GT row, raw boxes in the source frame, scores, GT labels."""

    row: int
    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray


def build_predictions(path: str, gt: Dataset, frames: list[FrameBoxes], convention: str, source_frame: str,
                      extra: Mapping[str, Any] | None = None) -> Dataset:
    """Predictions in the GT's dataset, box frame and classes; frames in file order.

    ``convention``: ``"det3d"`` (``[x, y, z, w, l, h, (vx, vy,) rot]``) or ``"pcdet"``
    (``[x, y, z, dx, dy, dz, heading, (vx, vy)]``); ``source_frame``: ``"lidar"`` or ``"ego"``.
    nuScenes boxes get the official writer's orientation (the composed quaternion, yaw from it
    as the devkit reads it back) and attributes.
    """
    to_fpeval = det3d_to_fpeval if convention == "det3d" else pcdet_to_fpeval
    to_frame = lidar_to_box_frame if source_frame == "lidar" else ego_to_box_frame
    nuscenes = gt.meta.dataset == "nuscenes"
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("center", "size", "yaw", "velocity", "rotation", "label", "score")}
    for fb in frames:
        center, size, yaw, vel = to_fpeval(fb.boxes)
        t = to_frame(gt, fb.row)
        if not nuscenes and np.array_equal(t, np.eye(4)):
            b = {"center": center, "size": size, "yaw": yaw, "velocity": vel}
        else:
            b = columns_to_frame(center, size, yaw, vel, t)
            if nuscenes:
                b["yaw"] = quaternion_yaw(b["rotation"]) if len(yaw) else yaw
            else:
                del b["rotation"]
        for k, v in b.items():
            cols[k].append(v)
        cols["label"].append(fb.labels.astype(np.int16))
        cols["score"].append(fb.scores.astype(np.float64))
    empty = {"center": np.zeros((0, 3)), "size": np.zeros((0, 3)), "yaw": np.zeros(0), "velocity": np.zeros((0, 2)),
             "rotation": np.zeros((0, 4)), "label": np.zeros(0, np.int16), "score": np.zeros(0)}
    boxes = {k: (np.concatenate(v) if v else empty[k]) for k, v in cols.items()}
    if not nuscenes:
        boxes.pop("rotation")
    if (boxes["size"] < 0).any():
        row = int(np.flatnonzero((boxes["size"] < 0).any(axis=1))[0])
        f, k = _locate(frames, row)
        raise InputError(path, f"negative box size {boxes['size'][row].tolist()}", field=f"frame {gt.frame_id[frames[f].row]}", row=k)
    if nuscenes and gt.meta.attribute_names:
        boxes["attribute"] = nuscenes_attributes(gt.meta.class_names, boxes["label"], boxes["velocity"], gt.meta.attribute_names)
    rows = np.array([fb.row for fb in frames], dtype=np.int64)
    frame_cols = {name: col[rows] for name, col in gt.frames.items()}
    ext: dict[str, Any] = {k: gt.meta.extra[k] for k in ("version", "split", "predefined_split") if k in gt.meta.extra}
    if nuscenes:
        ext["results_meta"] = dict(NUSCENES_RESULTS_META)
    ext.update(extra or {})
    meta = Meta(kind="pred", dataset=gt.meta.dataset, box_frame=gt.meta.box_frame, class_names=gt.meta.class_names,
                attribute_names=gt.meta.attribute_names, source=path, allow_zero_size=bool((boxes["size"] == 0).any()),
                extra=ext)
    offsets = np.concatenate([[0], np.cumsum([len(fb.scores) for fb in frames])]).astype(np.int64)
    return make_dataset(meta, frames=frame_cols, boxes=boxes, frame_offsets=offsets)


def _locate(frames: list[FrameBoxes], flat: int) -> tuple[int, int]:
    n = 0
    for f, fb in enumerate(frames):
        if flat < n + len(fb.scores):
            return f, flat - n
        n += len(fb.scores)
    return len(frames) - 1, 0
