"""Waymo labels -> fpeval Dataset: the mapping and validation shared by all Waymo sources.

Each reader (Objects ``.bin``, v1 ``.tfrecord``, v2 parquet) gathers one row per label
(:data:`_ROW_FIELDS`: the box, type, score, ids, difficulty, points, speed, and where the label
came from); :func:`labels_to_dataset` checks the values, raising one
:class:`~fpeval.errors.InputError` that names the file, the field as the source names it and the
record, and builds the Dataset (``label = type - 1``, TYPE_UNKNOWN dropped and counted, raw
difficulty, ``box_frame="ego"``). See docs/waymo.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fpeval.converters.waymo_protos import TYPE_CYCLIST, TYPE_UNKNOWN
from fpeval.dataset import Dataset, Meta, make_dataset, validate
from fpeval.errors import InputError
from fpeval.protocol_data import waymo_class_names, waymo_type_names

WAYMO_CLASS_NAMES = waymo_class_names()  # Label.Type = label + 1
Progress = Callable[[int], None]


_ROW_FIELDS = (
    "frame", "center_x", "center_y", "center_z", "length", "width", "height", "heading",
    "type", "score", "has_score", "overlap_nlz", "id", "difficulty", "has_difficulty",
    "num_points", "has_num_points", "speed_x", "speed_y", "has_box", "file", "record", "item",
)
_FLUSH_ROWS = 1 << 16  # rows kept as Python tuples before they are packed into arrays


class _Columns:
    """Per-object values gathered while streaming: tuples, packed into arrays every 64 k rows."""

    def __init__(self, paths: list[str], label_prefix: Callable[[int], str]) -> None:
        self.paths = paths  # file of each file_index (for messages)
        self.label_prefix = label_prefix  # item -> how the source names a label ("object", ...)
        self.frame_of: dict[tuple[str, int], int] = {}
        self.contexts: list[str] = []
        self.timestamps: list[int] = []
        self.rows: list[tuple] = []
        self.chunks: list[dict[str, np.ndarray]] = []
        self.dropped_unknown = 0

    def frame(self, context_name: str, timestamp: int, file_index: int = 0, record: int = 0, field: str = "context_name") -> int:
        """Row of frame (context_name, timestamp), added on first appearance."""
        if not isinstance(context_name, str):  # the runtime hands out bytes for invalid UTF-8
            raise InputError(self.paths[file_index], "not valid UTF-8", field=field, row=record)
        key = (context_name, timestamp)
        frame = self.frame_of.get(key)
        if frame is None:
            frame = self.frame_of[key] = len(self.contexts)
            self.contexts.append(context_name)
            self.timestamps.append(timestamp)
        return frame

    def add(self, file_index: int, record: int, obj) -> None:
        """One ``Object`` of an Objects file."""
        frame = self.frame(obj.context_name, obj.frame_timestamp_micros, file_index, record)
        self.add_label(frame, obj.object, obj.score, obj.HasField("score"), obj.overlap_with_nlz, file_index, record, -1)

    def add_label(self, frame: int, lab, score: float, has_score: bool, overlap_nlz: bool, file_index: int, record: int, item: int) -> None:
        """One ``Label`` (of an Object, or of a Frame's laser_labels: ``item`` = its index)."""
        typ = lab.type
        if typ == TYPE_UNKNOWN:
            self.dropped_unknown += 1
            return
        b = lab.box
        md = lab.metadata if lab.HasField("metadata") else None
        ident = lab.id
        if not isinstance(ident, str):
            raise InputError(self.paths[file_index], "not valid UTF-8", field=f"{self.label_prefix(item)}.id", row=record)
        self.rows.append((
            frame, b.center_x, b.center_y, b.center_z, b.length, b.width, b.height, b.heading,
            typ, score, has_score, overlap_nlz, ident,
            lab.detection_difficulty_level, lab.HasField("detection_difficulty_level"),
            lab.num_lidar_points_in_box, lab.HasField("num_lidar_points_in_box"),
            md.speed_x if md is not None and md.HasField("speed_x") else math.nan,
            md.speed_y if md is not None and md.HasField("speed_y") else math.nan,
            lab.HasField("box"), file_index, record, item,
        ))
        if len(self.rows) >= _FLUSH_ROWS:
            self.flush()

    def add_arrays(self, chunk: dict[str, np.ndarray]) -> None:
        """Rows already packed as arrays (the fast path), after any pending tuples."""
        self.flush()
        self.chunks.append(chunk)

    def flush(self) -> None:
        if self.rows:
            cols = zip(*self.rows, strict=True)
            self.chunks.append({name: np.asarray(v) for name, v in zip(_ROW_FIELDS, cols, strict=True)})
            self.rows = []

    def arrays(self) -> dict[str, np.ndarray] | None:
        self.flush()
        if not self.chunks:
            return None
        out = {}
        for name in _ROW_FIELDS:  # field by field, freeing the parts as we go (peak memory)
            out[name] = np.concatenate([c.pop(name) for c in self.chunks])
        self.chunks = []
        return out




def decide_kind(has_score: np.ndarray, has_gt_fields: np.ndarray, score: np.ndarray, path: str) -> str:
    """'gt' or 'pred' from which fields the objects carry.

    Predictions carry ``score`` and no ``num_lidar_points_in_box`` / ``detection_difficulty_level``;
    ground truth the other way round (its score defaults to 1.0). If both kinds of field occur,
    the scores decide: all exactly 1.0 is ground truth (the default written out), any other
    score is predictions (a ground truth has no confidences; e.g. Waymo's own
    ``fake_predictions.bin``, predictions made from labelled boxes, keeps their point counts).
    Neither kind of field: ambiguous, the kind must be given explicitly.
    """
    any_score, any_gt = bool(has_score.any()), bool(has_gt_fields.any())
    if any_gt and (not any_score or bool((score[has_score] == 1.0).all())):
        return "gt"
    if any_score:
        return "pred"
    why = "objects carry neither scores nor ground-truth fields (num_lidar_points_in_box / detection_difficulty_level)"
    raise InputError(path, f"cannot tell ground truth from predictions: {why}; pass the kind explicitly (--kind gt|pred)", field="objects")


def check_kind(kind: str, has_score: np.ndarray, has_gt_fields: np.ndarray, path: str) -> None:
    """An explicit kind may settle an ambiguous file, but not contradict a clear one: objects
    with ground-truth fields and no score are not predictions, objects with scores and no
    ground-truth field are not ground truth (e.g. a GT file given as predictions)."""
    any_score, any_gt = bool(has_score.any()), bool(has_gt_fields.any())
    if kind == "pred" and any_gt and not any_score:
        raise InputError(path, "holds ground truth (num_lidar_points_in_box / detection_difficulty_level, no scores), not predictions", field="objects")
    if kind == "gt" and any_score and not any_gt:
        raise InputError(path, "holds predictions (scores, no num_lidar_points_in_box / detection_difficulty_level), not ground truth", field="objects")


Where = Callable[[int, str], tuple[str, str, int]]
"""``where(row, label_field) -> (file, field as the source names it, record)`` for messages."""


def _check(where: Where, bad: np.ndarray, field: str, problem: Callable[[int], str]) -> None:
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        path, name, record = where(i, field)
        raise InputError(path, problem(i), field=name, row=record)


def frame_columns(contexts: list[str], timestamps: list[int]) -> dict[str, np.ndarray]:
    """Frame table columns from (context_name, timestamp) per frame."""
    return {
        "frame_id": np.array([f"{c}_{t}" for c, t in zip(contexts, timestamps, strict=True)]),
        "timestamp_us": np.asarray(timestamps, dtype=np.int64),
        "context_name": np.array(contexts),
    }


def empty_rows() -> dict[str, np.ndarray]:
    """The row columns of :class:`_Columns` with no rows."""
    arr = {name: np.zeros(0) for name in _ROW_FIELDS}
    arr.update({name: np.zeros(0, dtype=bool) for name in ("has_score", "overlap_nlz", "has_difficulty", "has_num_points", "has_box")})
    arr["id"] = np.zeros(0, dtype="<U1")
    for name in ("frame", "type", "difficulty", "num_points", "file", "record", "item"):
        arr[name] = np.zeros(0, dtype=np.int64)
    return arr


@dataclass
class _Labels:
    """The typed label columns of N rows (from :data:`_ROW_FIELDS`).

    center: (N, 3) float64 [x, y, z]; size: (N, 3) float64 [length, width, height];
    yaw: (N,) float64 heading; typ: (N,) int64 Label.Type; score: (N,) float64;
    has_score: (N,) bool; difficulty: (N,) int64 raw detection_difficulty_level;
    has_points: (N,) bool; num_points: (N,) int64, -1 where absent; has_gt: (N,) bool (a
    ground-truth field present: num_lidar_points_in_box or detection_difficulty_level).
    """

    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    typ: np.ndarray
    score: np.ndarray
    has_score: np.ndarray
    difficulty: np.ndarray
    has_points: np.ndarray
    num_points: np.ndarray
    has_gt: np.ndarray


def labels_to_dataset(
    arr: dict[str, np.ndarray] | None,
    frames: dict[str, np.ndarray],
    kind: str | None,
    where: Where,
    source: str,
    source_format: str,
    dropped_unknown: int = 0,
    warnings: list[str] | None = None,
    notes: list[str] | None = None,
    extra: dict[str, object] | None = None,
    extra_boxes: dict[str, np.ndarray] | None = None,
) -> Dataset:
    """Validate the gathered label rows (see ``_ROW_FIELDS``) and build the Dataset.

    Raises :class:`InputError` at the first bad value, located by ``where``. ``kind`` None:
    decided by :func:`decide_kind`.
    """
    if arr is None:
        arr = empty_rows()
    n = len(arr["frame"])
    src = source
    lab = _typed_labels(arr)
    _check_labels(where, arr, lab)
    kind = _label_kind(kind, where, lab, src)
    boxes = _box_columns(arr, lab, kind, n)
    boxes.update(extra_boxes or {})
    notes = list(notes or [])
    if dropped_unknown:
        notes.insert(0, f"dropped {dropped_unknown} TYPE_UNKNOWN object(s) (the metric ignores type 0)")
    if warnings is not None:
        warnings.extend(notes)
    meta = Meta(
        kind=kind, dataset="waymo", box_frame="ego", class_names=WAYMO_CLASS_NAMES, source=src,
        allow_zero_size=bool((lab.size == 0).any()),
        extra={"source_format": source_format, "dropped_unknown_type": dropped_unknown, **(extra or {})},
    )
    ds = _grouped_dataset(meta, frames, boxes, arr.pop("frame").astype(np.int64, copy=False), n)
    validate(ds, src)  # the format's value rules (poses, ids, bounds), naming the source
    return ds


def _typed_labels(arr: dict[str, np.ndarray]) -> _Labels:
    """The box, type, score and ground-truth columns of ``arr``, typed.

    The box columns are popped from ``arr`` once copied, so large inputs are not held twice
    (``where`` only needs file / record / item).
    """
    center = np.stack([arr.pop("center_x"), arr.pop("center_y"), arr.pop("center_z")], axis=1).astype(np.float64, copy=False)
    size = np.stack([arr.pop("length"), arr.pop("width"), arr.pop("height")], axis=1).astype(np.float64, copy=False)
    yaw = arr.pop("heading").astype(np.float64, copy=False)
    typ = arr["type"].astype(np.int64, copy=False)
    score = arr["score"].astype(np.float64, copy=False)
    has_score = arr["has_score"].astype(bool, copy=False)
    difficulty = arr["difficulty"].astype(np.int64, copy=False)
    has_points = arr["has_num_points"].astype(bool, copy=False)
    num_points = np.where(has_points, arr["num_points"], -1).astype(np.int64, copy=False)
    has_gt = has_points | arr["has_difficulty"].astype(bool)
    return _Labels(center, size, yaw, typ, score, has_score, difficulty, has_points, num_points, has_gt)


def _check_labels(where: Where, arr: dict[str, np.ndarray], lab: _Labels) -> None:
    """The first bad value, in this order: a missing box, an unknown type, a non-finite centre,
    a non-finite or negative size, a non-finite heading, a difficulty outside 0..2, a negative
    point count."""
    center, size, yaw, typ = lab.center, lab.size, lab.yaw, lab.typ
    difficulty, has_points, num_points = lab.difficulty, lab.has_points, lab.num_points
    _check(where, ~arr["has_box"].astype(bool), "box", lambda i: "missing (every object needs a box)")
    _check(where, (typ < TYPE_UNKNOWN) | (typ > TYPE_CYCLIST), "type",
           lambda i: f"unknown class id {typ[i]} (Label.Type is 0..{TYPE_CYCLIST}: {', '.join(waymo_type_names())})")
    for k, name in enumerate(("center_x", "center_y", "center_z")):
        _check(where, ~np.isfinite(center[:, k]), f"box.{name}", lambda i, k=k: f"not finite ({center[i, k]})")
    for k, name in enumerate(("length", "width", "height")):
        _check(where, ~np.isfinite(size[:, k]) | (size[:, k] < 0), f"box.{name}",
               lambda i, k=k: f"must be finite and >= 0, got {size[i, k]}")
    _check(where, ~np.isfinite(yaw), "box.heading", lambda i: f"not finite ({yaw[i]})")
    _check(where, (difficulty < 0) | (difficulty > 2), "detection_difficulty_level",
           lambda i: f"{difficulty[i]} is not 0 (UNKNOWN), 1 (LEVEL_1) or 2 (LEVEL_2)")
    _check(where, has_points & (num_points < 0), "num_lidar_points_in_box", lambda i: f"negative ({num_points[i]})")


def _label_kind(kind: str | None, where: Where, lab: _Labels, src: str) -> str:
    """``kind`` checked against the fields present (decided from them when None); prediction
    scores must lie in [0, 1]."""
    score = lab.score
    if kind is None:
        kind = decide_kind(lab.has_score, lab.has_gt, score, src)
    else:
        check_kind(kind, lab.has_score, lab.has_gt, src)
    if kind == "pred":
        _check(where, ~np.isfinite(score) | (score < 0) | (score > 1), "score",
               lambda i: f"prediction score {score[i]} is outside [0, 1]")
    return kind


def _box_columns(arr: dict[str, np.ndarray], lab: _Labels, kind: str, n: int) -> dict[str, object]:
    """The Dataset box columns of the ``n`` rows: ``label = type - 1``, the score of predictions
    only (NaN for ground truth), raw difficulty, velocity (N, 2) float64 [speed_x, speed_y],
    overlap_nlz for predictions."""
    boxes: dict[str, object] = {
        "center": lab.center, "size": lab.size, "yaw": lab.yaw,
        "label": (lab.typ - 1).astype(np.int16),
        "score": lab.score if kind == "pred" else np.full(n, np.nan),
        "num_points": lab.num_points.astype(np.int32),
        "difficulty": lab.difficulty.astype(np.int8),
        "track_id": arr["id"].astype(str),
        "velocity": np.stack([arr.pop("speed_x"), arr.pop("speed_y")], axis=1).astype(np.float64, copy=False),
    }
    if kind == "pred":
        boxes["overlap_nlz"] = arr["overlap_nlz"].astype(bool)
    return boxes


def _grouped_dataset(meta: Meta, frames: dict[str, np.ndarray], boxes: dict[str, object], frame: np.ndarray,
                     n: int) -> Dataset:
    """The Dataset of boxes whose frames are ``frame`` ((N,) int64): rows already grouped by
    frame take offsets without a reorder copy."""
    if n == 0 or bool((frame[1:] >= frame[:-1]).all()):  # already grouped by frame: no reorder copy
        offsets = np.searchsorted(frame, np.arange(len(frames["frame_id"]) + 1), side="left").astype(np.int64)
        return make_dataset(meta, frames=frames, boxes=boxes, frame_offsets=offsets)
    return make_dataset(meta, frames=frames, boxes=boxes, box_frame=frame)


# ---- writing -------------------------------------------------------------------------------
