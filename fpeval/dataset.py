"""The fpeval ``.npz`` format: one split of ground truth or predictions as flat columnar arrays.

Layout (see docs/format.md for the full table):

* ``meta``: a 0-d unicode array holding a JSON document (:class:`Meta`).
* frame table, F rows: ``frame_id``, ``timestamp_us``, ``ego_pose``, ``lidar_to_ego``,
  ``lidar_path`` (+ optional frame columns).
* sweep table, CSR over frames by ``sweep_offsets`` (F+1): ``sweep_path``, ``sweep_to_lidar``,
  ``sweep_time_lag``.
* box table, N rows sorted by frame, CSR over frames by ``frame_offsets`` (F+1): ``center``,
  ``size``, ``yaw``, ``velocity``, ``label``, ``score``, ``num_points``, ``num_radar_points``,
  ``difficulty``, ``attribute``, ``track_id`` (+ optional box columns).
* rack table (nuScenes bike racks), CSR over frames by ``rack_offsets``: ``rack_center``,
  ``rack_size``, ``rack_rotation``.

Nothing is pickled: strings are fixed-width unicode arrays, so ``np.load(allow_pickle=False)``
reads every array. The schema below is data; :func:`validate` checks a :class:`Dataset` against
it and raises one :class:`~fpeval.errors.FormatError` naming the file, array and first bad row.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import threading
import zipfile
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from fpeval import __version__, filetype, zipmember
from fpeval.atomic import atomic_output
from fpeval.errors import FormatError, InputError

FORMAT_VERSION = 1
KINDS = ("gt", "pred")
BOX_FRAMES = ("global", "ego", "lidar")


@dataclass(frozen=True)
class Column:
    """One array of the format.

    ``shape`` is the per-row shape (``()`` for a scalar per row); ``fill`` is the value used when
    a producer does not supply the column; ``doc`` is what the column means.
    """

    dtype: str
    shape: tuple[int, ...]
    fill: object
    doc: str
    required: bool = True


_EYE = "identity"  # fill marker: a 4x4 identity per row

FRAME_COLUMNS: dict[str, Column] = {
    "frame_id": Column("U", (), None, "unique frame key (Waymo: context_name + '_' + timestamp; nuScenes: sample token)"),
    "timestamp_us": Column("int64", (), 0, "frame timestamp in microseconds"),
    "ego_pose": Column("float64", (4, 4), _EYE, "ego -> global transform"),
    "lidar_to_ego": Column("float64", (4, 4), _EYE, "lidar -> ego transform (calibration)"),
    "lidar_path": Column("U", (), "", "path of the key-frame point cloud, relative to a dataroot"),
    # + the optional columns of each protocol's DatasetSpec (register_dataset)
}

SWEEP_COLUMNS: dict[str, Column] = {
    "sweep_path": Column("U", (), "", "path of a previous sweep's point cloud"),
    "sweep_to_lidar": Column("float64", (4, 4), _EYE, "sweep lidar -> key-frame lidar transform"),
    "sweep_time_lag": Column("float64", (), 0.0, "key-frame time minus sweep time, seconds"),
}

BOX_COLUMNS: dict[str, Column] = {
    "center": Column("float64", (3,), None, "box centre x, y, z in the box_frame, metres"),
    "size": Column("float64", (3,), None, "length, width, height along the box's own x, y, z"),
    "yaw": Column("float64", (), None, "angle of the length axis from +x, counter-clockwise about +z"),
    "velocity": Column("float64", (2,), np.nan, "vx, vy in the box_frame, m/s; NaN = unknown"),
    "label": Column("int16", (), None, "index into meta.class_names"),
    "score": Column("float64", (), np.nan, "confidence (predictions; NaN in ground truth); float64 so nuScenes score ties are kept exactly as in the results JSON"),
    "num_points": Column("int32", (), -1, "lidar points in the box; -1 = unknown"),
    "num_radar_points": Column("int32", (), -1, "radar points in the box; -1 = unknown"),
    "difficulty": Column("int8", (), 0, "Waymo's raw detection_difficulty_level; 0 = unlabelled"),
    "attribute": Column("int16", (), -1, "index into meta.attribute_names; -1 = none"),
    "track_id": Column("U", (), "", "object / instance id; '' = unknown"),
    "rotation": Column("float64", (4,), np.nan, "source quaternion w, x, y, z (nuScenes, kept verbatim for lossless export)", required=False),
}

RACK_COLUMNS: dict[str, Column] = {
    "rack_center": Column("float64", (3,), None, "bike-rack box centre (global)"),
    "rack_size": Column("float64", (3,), None, "bike-rack length, width, height"),
    "rack_rotation": Column("float64", (4,), None, "bike-rack quaternion w, x, y, z"),
}


@dataclass(frozen=True)
class DatasetSpec:
    """One ``meta.dataset`` name and what the format holds for it, declared by its protocol
    (:attr:`fpeval.protocols.base.ScoringProtocol.datasets`) and registered here.

    * ``frame_columns`` / ``box_columns``: optional columns the dataset's converters write
      (``required=False`` :class:`Column` s), added to the schema for every file.
    * ``scores_in_unit_interval``: prediction scores must lie in [0, 1] (Waymo: metrics.proto
      scores are probabilities).
    * ``points_frame``: the frame a split's point files (``lidar_path``) are in, ``"lidar"``
      (moved by ``lidar_to_ego``) or ``"ego"`` (Det3D's Waymo files: the vehicle frame).
    * ``sequence_column``: the frame column naming a frame's sequence (scene, segment), for
      whatever follows tracks across frames (e.g. ``view``'s trails); None: frames stand alone.
    """

    name: str
    frame_columns: Mapping[str, Column] = field(default_factory=dict)
    box_columns: Mapping[str, Column] = field(default_factory=dict)
    scores_in_unit_interval: bool = False
    points_frame: str = "lidar"
    sequence_column: str | None = None


#: ``meta.dataset`` of files no protocol owns (e.g. ``fpeval infer --points``)
#: ``meta.dataset`` of files of no dataset (e.g. ``infer --points`` output): no protocol scores them.
CUSTOM_DATASET = "custom"
CUSTOM = DatasetSpec(CUSTOM_DATASET)
_SPECS: dict[str, DatasetSpec] = {CUSTOM.name: CUSTOM}
_DISCOVERED = [False]


def register_dataset(spec: DatasetSpec) -> None:
    """Add a ``meta.dataset`` name and its extra columns to the format. Called by
    :func:`fpeval.protocols.register_datasets` for every protocol; registering the same spec
    twice, or a bare name (``DatasetSpec(name)``, e.g. a tracking protocol naming the
    dataset its detection protocol declares) is a no-op; a different spec under a known name,
    or a column declared differently, a ``ValueError``."""
    old = _SPECS.get(spec.name)
    if old is not None and spec == DatasetSpec(spec.name):
        return  # a bare name: another protocol of a dataset already declared (e.g. its tracking task)
    if old is not None and old != spec and old != DatasetSpec(spec.name):
        raise ValueError(f"dataset '{spec.name}' is registered twice with different specs")
    for table, extra in (("frame", spec.frame_columns), ("box", spec.box_columns)):
        schema = TABLE_COLUMNS[table]
        for name, col in extra.items():
            if col.required:
                raise ValueError(f"dataset '{spec.name}': extra {table} column '{name}' must be optional (required=False)")
            if name in schema and schema[name] != col:
                raise ValueError(f"dataset '{spec.name}': {table} column '{name}' is already declared differently")
            schema[name] = col
    _SPECS[spec.name] = spec


def unregister_dataset(name: str) -> None:
    """Remove a registered dataset and the extra columns only it declared (a test's protocol)."""
    spec_ = _SPECS.pop(name, None)
    if spec_ is None:
        return
    for table, extra in (("frame", spec_.frame_columns), ("box", spec_.box_columns)):
        for col in extra:
            if not any(col in (s.frame_columns if table == "frame" else s.box_columns) for s in _SPECS.values()):
                TABLE_COLUMNS[table].pop(col, None)


def _discover() -> None:
    """Register every protocol's datasets once, on the first question about them. The names
    come from the protocol registry; the package root wires it in (a leaf imports no protocol)."""
    if not _DISCOVERED[0]:
        _DISCOVERED[0] = True
        import fpeval

        fpeval.register_datasets()


def dataset_names() -> tuple[str, ...]:
    """Every ``meta.dataset`` value the format accepts: the protocols' and ``custom``."""
    _discover()
    return tuple(_SPECS)


def spec(name: str) -> DatasetSpec:
    """The :class:`DatasetSpec` of ``name`` (``custom``'s for a name no protocol registered)."""
    _discover()
    return _SPECS.get(name, CUSTOM)


# ---- value bounds (docs/format.md "Value rules"): what no real file holds ---------------------
#: a rotation block R of a pose is orthonormal when max |R^T R - I| <= this (and det R > 0)
POSE_ORTHONORMAL_TOL = 1e-3
#: the bottom row of a pose is [0, 0, 0, 1] within this
POSE_BOTTOM_TOL = 1e-6
#: a quaternion (rotation, rack_rotation) is of unit norm when |norm - 1| <= this; float32-rounded
#: quaternions of real files are within 1e-7, the devkit's own files within 1e-15
QUATERNION_NORM_TOL = 1e-3
#: box sizes (length, width, height) lie in (0, MAX_SIZE_M] metres ([0, ...] with allow_zero_size)
MAX_SIZE_M = 100.0
#: box and rack centres lie within this many metres of the ego position (global box frame: the
#: frame's ego_pose translation; ego / lidar box frames: the origin)
MAX_CENTER_DISTANCE_M = 1000.0
#: |yaw| <= this (radians): any angle fits in a few turns; 1e3 leaves room for unwrapped sums
MAX_ABS_YAW = 1e3
#: timestamp_us lies in [0, MAX_TIMESTAMP_US]: 2100-01-01T00:00:00Z in microseconds since the epoch
MAX_TIMESTAMP_US = 4_102_444_800_000_000
#: string columns in which control characters (U+0000-U+001F, U+007F-U+009F) are refused
ID_COLUMNS = ("frame_id", "context_name", "scene_name", "track_id", "lidar_path", "sweep_path")

OFFSET_NAMES = {"box": "frame_offsets", "sweep": "sweep_offsets", "rack": "rack_offsets"}
TABLE_COLUMNS = {"frame": FRAME_COLUMNS, "sweep": SWEEP_COLUMNS, "box": BOX_COLUMNS, "rack": RACK_COLUMNS}


def _tables() -> dict[str, dict[str, Column]]:
    """:data:`TABLE_COLUMNS` with every protocol's extra columns registered."""
    _discover()
    return TABLE_COLUMNS


@dataclass(frozen=True)
class Meta:
    """The ``meta`` JSON document.

    ``extra`` holds dataset-specific facts (e.g. nuScenes ``version`` and ``split``, the results
    file's own ``meta``); it must be JSON-serialisable.
    """

    kind: str
    dataset: str
    box_frame: str
    class_names: tuple[str, ...]
    attribute_names: tuple[str, ...] = ()
    source: str = ""
    allow_zero_size: bool = False
    extra: Mapping[str, object] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION
    fpeval_version: str = __version__

    def to_json(self) -> str:
        doc = asdict(self)
        doc["class_names"] = list(self.class_names)
        doc["attribute_names"] = list(self.attribute_names)
        doc["extra"] = dict(self.extra)
        return json.dumps(doc, sort_keys=True)

    @classmethod
    def from_json(cls, text: str, path: str | None = None) -> Meta:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise FormatError(path, f"not valid JSON ({exc.msg})", field="meta") from None
        if not isinstance(doc, dict):
            raise FormatError(path, "must be a JSON object", field="meta")
        known = {f for f in cls.__dataclass_fields__}
        for key in ("kind", "dataset", "box_frame", "class_names"):
            if key not in doc:
                raise FormatError(path, f"missing key '{key}'", field="meta")
        unknown = sorted(set(doc) - known)
        if unknown:
            raise FormatError(path, f"unknown key '{unknown[0]}'", field="meta")
        for key, types, what in _META_TYPES:
            if key in doc and not isinstance(doc[key], types):
                raise FormatError(path, f"'{key}' must be {what}, got {json.dumps(doc[key])[:40]}", field="meta")
        for key in ("class_names", "attribute_names"):
            if not all(isinstance(v, str) for v in doc.get(key, ())):
                raise FormatError(path, f"'{key}' must be a list of strings", field="meta")
        doc["class_names"] = tuple(doc["class_names"])
        doc["attribute_names"] = tuple(doc.get("attribute_names", ()))
        return cls(**doc)


_META_TYPES = (
    ("kind", str, "a string"), ("dataset", str, "a string"), ("box_frame", str, "a string"),
    ("class_names", list, "a list of strings"), ("attribute_names", list, "a list of strings"),
    ("source", str, "a string"), ("allow_zero_size", bool, "true or false"), ("extra", dict, "an object"),
    ("format_version", int, "an integer"), ("fpeval_version", str, "a string"),
)


@dataclass
class Dataset:
    """One split in memory: ``meta`` plus four column tables.

    ``frames``: F rows. ``boxes``: N rows, sorted by frame; boxes of frame ``f`` are rows
    ``frame_offsets[f]:frame_offsets[f+1]``, in their source order (metrics break ties by it).
    ``sweeps`` / ``racks``: CSR over frames by ``sweep_offsets`` / ``rack_offsets``.
    Column names are the on-disk array names.
    """

    meta: Meta
    frames: dict[str, np.ndarray]
    boxes: dict[str, np.ndarray]
    frame_offsets: np.ndarray
    sweeps: dict[str, np.ndarray]
    sweep_offsets: np.ndarray
    racks: dict[str, np.ndarray]
    rack_offsets: np.ndarray

    # ---- sizes and common columns -------------------------------------------------------
    @property
    def num_frames(self) -> int:
        return int(len(self.frames["frame_id"]))

    @property
    def num_boxes(self) -> int:
        return int(self.frame_offsets[-1])

    @property
    def frame_id(self) -> np.ndarray:
        """(F,) str"""
        return self.frames["frame_id"]

    @property
    def center(self) -> np.ndarray:
        """(N, 3) float64"""
        return self.boxes["center"]

    @property
    def size(self) -> np.ndarray:
        """(N, 3) float64 [length, width, height]"""
        return self.boxes["size"]

    @property
    def yaw(self) -> np.ndarray:
        """(N,) float64"""
        return self.boxes["yaw"]

    @property
    def label(self) -> np.ndarray:
        """(N,) int16"""
        return self.boxes["label"]

    @property
    def score(self) -> np.ndarray:
        """(N,) float64"""
        return self.boxes["score"]

    def boxes7(self) -> np.ndarray:
        """(N, 7) float64 [x, y, z, l, w, h, yaw]: the layout of ``metrics.iou``."""
        return np.concatenate([self.center, self.size, self.yaw[:, None]], axis=1)

    def box_frame_index(self) -> np.ndarray:
        """(N,) int64: the frame row of every box."""
        return np.repeat(np.arange(self.num_frames, dtype=np.int64), np.diff(self.frame_offsets))

    def frame_boxes(self, f: int) -> slice:
        """Row slice of the boxes of frame ``f``."""
        return slice(int(self.frame_offsets[f]), int(self.frame_offsets[f + 1]))

    def frame_index(self) -> dict[str, int]:
        """frame_id -> frame row."""
        return {fid: i for i, fid in enumerate(self.frame_id.tolist())}

    # ---- derived datasets ----------------------------------------------------------------
    def select_boxes(self, keep: np.ndarray) -> Dataset:
        """A copy keeping the boxes where ``keep`` ((N,) bool) is true; frames are unchanged."""
        keep = np.asarray(keep, dtype=bool)
        kept_before = np.concatenate([[0], np.cumsum(keep, dtype=np.int64)])
        offsets = kept_before[self.frame_offsets]
        return replace(self, boxes={k: v[keep] for k, v in self.boxes.items()}, frame_offsets=offsets)

    def select_frames(self, keep: np.ndarray) -> Dataset:
        """A copy keeping the frames where ``keep`` ((F,) bool) is true, with their boxes,
        sweeps and racks (order kept)."""
        keep = np.asarray(keep, dtype=bool)

        def table(cols: dict[str, np.ndarray], offsets: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
            rows = np.repeat(keep, np.diff(offsets))
            return {k: v[rows] for k, v in cols.items()}, np.concatenate([[0], np.cumsum(np.diff(offsets)[keep])]).astype(np.int64)

        boxes, frame_offsets = table(self.boxes, self.frame_offsets)
        sweeps, sweep_offsets = table(self.sweeps, self.sweep_offsets)
        racks, rack_offsets = table(self.racks, self.rack_offsets)
        return replace(self, frames={k: v[keep] for k, v in self.frames.items()}, boxes=boxes,
                       frame_offsets=frame_offsets, sweeps=sweeps, sweep_offsets=sweep_offsets, racks=racks,
                       rack_offsets=rack_offsets)

    def with_meta(self, **changes: object) -> Dataset:
        return replace(self, meta=replace(self.meta, **changes))


# ---- construction ---------------------------------------------------------------------------
def _fill_column(name: str, col: Column, n: int) -> np.ndarray:
    if col.fill is None:
        raise ValueError(f"column '{name}' has no default and must be given")
    if col.fill is _EYE:
        return np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    dtype = "<U1" if col.dtype == "U" else col.dtype
    return np.full((n, *col.shape), col.fill, dtype=dtype)


def _complete(table: str, given: Mapping[str, object], n: int) -> dict[str, np.ndarray]:
    schema = _tables()[table]
    unknown = sorted(set(given) - set(schema))
    if unknown:
        raise ValueError(f"unknown {table} column '{unknown[0]}'")
    out: dict[str, np.ndarray] = {}
    for name, col in schema.items():
        if name in given and given[name] is not None:
            arr = np.asarray(given[name])
            if col.dtype == "U":
                arr = arr.astype(str) if arr.size else np.zeros(arr.shape, dtype="<U1")
            else:
                arr = arr.astype(col.dtype, copy=False)
            out[name] = arr
        elif col.required:
            out[name] = _fill_column(name, col, n)
    return out


def offsets_from_counts(counts: Iterable[int] | np.ndarray) -> np.ndarray:
    """(F,) counts -> (F+1,) int64 CSR offsets."""
    counts = np.asarray(counts, dtype=np.int64)
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


def make_dataset(
    meta: Meta,
    frames: Mapping[str, object],
    boxes: Mapping[str, object] | None = None,
    box_frame: np.ndarray | None = None,
    frame_offsets: np.ndarray | None = None,
    sweeps: Mapping[str, object] | None = None,
    sweep_offsets: np.ndarray | None = None,
    racks: Mapping[str, object] | None = None,
    rack_offsets: np.ndarray | None = None,
) -> Dataset:
    """Build a :class:`Dataset`, filling absent optional columns with their defaults.

    Boxes are located either by ``frame_offsets`` (already sorted by frame) or by ``box_frame``
    ((N,) int frame row of each box, any order): they are then stably sorted by frame, so the
    source order within a frame is kept. Sweeps and racks take the same CSR offsets (default:
    none). The result is not validated; :func:`save` and :func:`load` do that.
    """
    n_frames = len(np.asarray(frames["frame_id"]))
    boxes = dict(boxes or {})
    n_boxes = len(np.asarray(boxes["center"])) if "center" in boxes else 0
    if box_frame is not None:
        box_frame = np.asarray(box_frame, dtype=np.int64)
        order = np.argsort(box_frame, kind="stable")
        boxes = {k: np.asarray(v)[order] for k, v in boxes.items()}
        frame_offsets = offsets_from_counts(np.bincount(box_frame, minlength=n_frames)[:n_frames])
    elif frame_offsets is None:
        if n_boxes:
            raise ValueError("boxes need box_frame or frame_offsets")
        frame_offsets = np.zeros(n_frames + 1, dtype=np.int64)
    if n_boxes == 0:
        boxes = {k: v for k, v in boxes.items() if v is not None}
        for name in ("center", "size"):
            boxes.setdefault(name, np.zeros((0, 3)))
        boxes.setdefault("yaw", np.zeros(0))
        boxes.setdefault("label", np.zeros(0, dtype=np.int16))

    def csr(table: str, given, offsets):
        if offsets is None:
            offsets = np.zeros(n_frames + 1, dtype=np.int64)
        offsets = np.asarray(offsets, dtype=np.int64)
        given = dict(given or {})
        schema = _tables()[table]
        if int(offsets[-1]) == 0:
            for name, col in schema.items():
                if col.required and name not in given:
                    dtype = "<U1" if col.dtype == "U" else col.dtype
                    given[name] = np.zeros((0, *col.shape), dtype=dtype)
        return _complete(table, given, int(offsets[-1])), offsets

    sweep_cols, sweep_offsets = csr("sweep", sweeps, sweep_offsets)
    rack_cols, rack_offsets = csr("rack", racks, rack_offsets)
    return Dataset(
        meta=meta,
        frames=_complete("frame", frames, n_frames),
        boxes=_complete("box", boxes, int(frame_offsets[-1])),
        frame_offsets=np.asarray(frame_offsets, dtype=np.int64),
        sweeps=sweep_cols,
        sweep_offsets=sweep_offsets,
        racks=rack_cols,
        rack_offsets=rack_offsets,
    )


# ---- validation -----------------------------------------------------------------------------
def _first_bad(mask: np.ndarray) -> int:
    """Row of the first True in ``mask`` reduced over its trailing axes."""
    if mask.ndim > 1:
        mask = mask.reshape(len(mask), -1).any(axis=1)
    return int(np.flatnonzero(mask)[0])


def _check_offsets(path: str | None, name: str, offsets: np.ndarray, n_frames: int, n_rows: int) -> None:
    if offsets.dtype.kind not in "iu" or offsets.ndim != 1:
        raise FormatError(path, f"must be 1-D integer, got {offsets.dtype} with shape {offsets.shape}", field=name)
    if len(offsets) != n_frames + 1:
        raise FormatError(path, f"has {len(offsets)} entries, expected frames + 1 = {n_frames + 1}", field=name)
    if offsets[0] != 0:
        raise FormatError(path, f"must start at 0, starts at {offsets[0]}", field=name, row=0)
    steps = np.diff(offsets)
    if (steps < 0).any():
        raise FormatError(path, "decreases (offsets must be monotone)", field=name, row=_first_bad(steps < 0) + 1)
    if offsets[-1] != n_rows:
        raise FormatError(path, f"ends at {offsets[-1]} but the table has {n_rows} rows", field=name, row=n_frames)


def _check_table(path: str | None, table: str, cols: Mapping[str, np.ndarray], n: int) -> None:
    schema = _tables()[table]
    for name, col in schema.items():
        if name not in cols:
            if col.required:
                raise FormatError(path, "missing array", field=name)
            continue
        arr = cols[name]
        if arr.shape != (n, *col.shape):
            raise FormatError(path, f"has shape {arr.shape}, expected {(n, *col.shape)}", field=name)
        if col.dtype == "U":
            if arr.dtype.kind != "U":
                raise FormatError(path, f"must be a unicode string array, got {arr.dtype}", field=name)
            if arr.size and arr.dtype.itemsize:
                points = np.ascontiguousarray(arr).view(arr.dtype.byteorder.replace("|", "=") + "u4")
                if points.max() > 0x10FFFF:  # one reduction, no temporary: the rows only when one is bad
                    bad = points.reshape(len(arr), -1).max(axis=1) > 0x10FFFF
                    raise FormatError(path, "string with code points beyond U+10FFFF (not Unicode)", field=name, row=_first_bad(bad))
        elif arr.dtype != np.dtype(col.dtype):
            raise FormatError(path, f"has dtype {arr.dtype}, expected {col.dtype}", field=name)
    unknown = sorted(set(cols) - set(schema))
    if unknown:
        raise FormatError(path, f"unknown {table} array", field=unknown[0])


def validate(ds: Dataset, path: str | None = None) -> None:
    """Raise :class:`FormatError` at the first problem (file, array, first bad row)."""
    m = ds.meta
    if m.format_version != FORMAT_VERSION:
        raise FormatError(path, f"format_version {m.format_version} is not supported (expected {FORMAT_VERSION})", field="meta")
    for key, value, allowed in (("kind", m.kind, KINDS), ("dataset", m.dataset, dataset_names()), ("box_frame", m.box_frame, BOX_FRAMES)):
        if value not in allowed:
            raise FormatError(path, f"{key} '{value}' is not one of {', '.join(allowed)}", field="meta")
    if len(set(m.class_names)) != len(m.class_names) or not m.class_names:
        raise FormatError(path, "class_names must be non-empty and unique", field="meta")

    n_frames = len(ds.frames.get("frame_id", ()))
    _check_table(path, "frame", ds.frames, n_frames)
    for table, offsets, cols in (("box", ds.frame_offsets, ds.boxes), ("sweep", ds.sweep_offsets, ds.sweeps), ("rack", ds.rack_offsets, ds.racks)):
        first = next(iter(_tables()[table]))
        if first not in cols and (n_frames or cols):
            raise FormatError(path, "missing array", field=first)
        n_rows = len(cols[first]) if first in cols else 0
        _check_offsets(path, OFFSET_NAMES[table], np.asarray(offsets), n_frames, n_rows)
        _check_table(path, table, cols, n_rows)

    ids = ds.frames["frame_id"]
    if n_frames:
        order = np.argsort(ids, kind="stable")
        dup = ids[order[1:]] == ids[order[:-1]]
        if dup.any():
            row = int(order[1:][dup].min())
            raise FormatError(path, f"duplicate frame id '{ids[row]}'", field="frame_id", row=row)
        if (ids == "").any():
            raise FormatError(path, "empty frame id", field="frame_id", row=_first_bad(ids == ""))
    for name in ("ego_pose", "lidar_to_ego"):
        _check_poses(path, name, ds.frames[name])
    _check_poses(path, "sweep_to_lidar", ds.sweeps["sweep_to_lidar"])
    ts = ds.frames["timestamp_us"]
    bad = (ts < 0) | (ts > MAX_TIMESTAMP_US)
    if bad.any():
        row = _first_bad(bad)
        raise FormatError(path, f"timestamp {int(ts[row])} is outside 0..{MAX_TIMESTAMP_US} (microseconds; "
                                "the upper bound is the year 2100)", field="timestamp_us", row=row)
    for table in (ds.frames, ds.boxes, ds.sweeps):
        for name in ID_COLUMNS:
            if name in table:
                _check_no_control(path, name, table[name])

    b = ds.boxes
    for name in ("center", "yaw"):
        bad = ~np.isfinite(b[name])
        if bad.any():
            raise FormatError(path, "not finite", field=name, row=_first_bad(bad))
    bad = np.abs(b["yaw"]) > MAX_ABS_YAW
    if bad.any():
        row = _first_bad(bad)
        raise FormatError(path, f"|yaw| = {abs(float(b['yaw'][row])):.6g} rad exceeds {MAX_ABS_YAW:g}", field="yaw", row=row)
    size = b["size"]
    bad = ~np.isfinite(size) | (size < 0) | ((size == 0) & (not m.allow_zero_size)) | (size > MAX_SIZE_M)
    if bad.any():
        row = _first_bad(bad)
        low = ">= 0" if m.allow_zero_size else "> 0"
        raise FormatError(path, f"must be finite, {low} and <= {MAX_SIZE_M:g} m, got {size[row].tolist()}", field="size", row=row)
    ego_of_box = _ego_positions(ds, ds.frame_offsets)
    _check_centres(path, "center", b["center"], ego_of_box)
    bad = np.isinf(b["velocity"])
    if bad.any():
        raise FormatError(path, "infinite (use NaN for unknown)", field="velocity", row=_first_bad(bad))
    label = b["label"]
    bad = (label < 0) | (label >= len(m.class_names))
    if bad.any():
        row = _first_bad(bad)
        raise FormatError(path, f"label {label[row]} is outside 0..{len(m.class_names) - 1} (class_names)", field="label", row=row)
    attr = b["attribute"]
    bad = (attr < -1) | (attr >= len(m.attribute_names))
    if bad.any():
        row = _first_bad(bad)
        raise FormatError(path, f"attribute {attr[row]} is outside -1..{len(m.attribute_names) - 1} (attribute_names)", field="attribute", row=row)
    score = b["score"]
    if m.kind == "pred":
        bad = ~np.isfinite(score)
        if bad.any():
            raise FormatError(path, "prediction score is not finite", field="score", row=_first_bad(bad))
    bad = np.isinf(score)
    unit = spec(m.dataset).scores_in_unit_interval
    if unit:
        bad |= (score < 0) | (score > 1)
    if bad.any():
        row = _first_bad(bad)
        bound = "outside [0, 1]" if unit else "infinite"
        raise FormatError(path, f"score {float(score[row])!r} is {bound}", field="score", row=row)
    for name in ("num_points", "num_radar_points"):
        bad = b[name] < -1
        if bad.any():
            raise FormatError(path, "must be >= -1 (-1 = unknown)", field=name, row=_first_bad(bad))
    bad = b["difficulty"] < 0
    if bad.any():
        raise FormatError(path, "must be >= 0", field="difficulty", row=_first_bad(bad))
    if "rotation" in b:
        q = b["rotation"]
        given = ~np.isnan(q).all(axis=1)
        bad = given & ~np.isfinite(q).all(axis=1)
        if bad.any():
            raise FormatError(path, "quaternion must be finite (or all NaN)", field="rotation", row=_first_bad(bad))
        _check_unit_quaternions(path, "rotation", q, given)
    r = ds.racks
    for name in ("rack_center", "rack_size", "rack_rotation"):
        bad = ~np.isfinite(r[name])
        if bad.any():
            raise FormatError(path, "not finite (NaN is not allowed here)", field=name, row=_first_bad(bad))
    rsize = r["rack_size"]
    bad = (rsize <= 0) | (rsize > MAX_SIZE_M)
    if bad.any():
        row = _first_bad(bad)
        raise FormatError(path, f"must be > 0 and <= {MAX_SIZE_M:g} m, got {rsize[row].tolist()}", field="rack_size", row=row)
    _check_unit_quaternions(path, "rack_rotation", r["rack_rotation"], np.ones(len(rsize), dtype=bool))
    # racks are global (nuScenes): measured from the ego position whatever box_frame says
    _check_centres(path, "rack_center", r["rack_center"], _ego_positions(ds, ds.rack_offsets, force_global=True))
    lag = ds.sweeps["sweep_time_lag"]
    bad = ~np.isfinite(lag)
    if bad.any():
        raise FormatError(path, "not finite", field="sweep_time_lag", row=_first_bad(bad))


def _check_poses(path: str | None, name: str, poses: np.ndarray) -> None:
    """(K, 4, 4) rigid transforms: finite, bottom row [0, 0, 0, 1], rotation orthonormal, det > 0."""
    bad = ~np.isfinite(poses)
    if bad.any():
        raise FormatError(path, "not finite", field=name, row=_first_bad(bad))
    if not len(poses):
        return
    bad = np.abs(poses[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1) > POSE_BOTTOM_TOL
    if bad.any():
        row = _first_bad(bad)
        raise FormatError(path, f"not a rigid transform: bottom row is {poses[row, 3].tolist()}, expected [0, 0, 0, 1]",
                          field=name, row=row)
    rot = poses[:, :3, :3]
    err = np.abs(np.einsum("kji,kjl->kil", rot, rot) - np.eye(3)).max(axis=(1, 2))
    det = _det3(rot)
    bad = (err > POSE_ORTHONORMAL_TOL) | (det <= 0)
    if bad.any():
        row = _first_bad(bad)
        raise FormatError(path, f"not a rigid transform: the rotation block is not a rotation (max |R^T R - I| = {err[row]:.3g}, "
                                f"det = {det[row]:.6g}; tolerance {POSE_ORTHONORMAL_TOL:g})", field=name, row=row)


def _det3(m: np.ndarray) -> np.ndarray:
    """(K,) determinants of (K, 3, 3) matrices by cofactors: no LAPACK call, whose BLAS threads
    would spin on the cores the rest of the command needs."""
    return (m[:, 0, 0] * (m[:, 1, 1] * m[:, 2, 2] - m[:, 1, 2] * m[:, 2, 1])
            - m[:, 0, 1] * (m[:, 1, 0] * m[:, 2, 2] - m[:, 1, 2] * m[:, 2, 0])
            + m[:, 0, 2] * (m[:, 1, 0] * m[:, 2, 1] - m[:, 1, 1] * m[:, 2, 0]))


def _check_unit_quaternions(path: str | None, name: str, q: np.ndarray, given: np.ndarray) -> None:
    norm = np.sqrt((np.where(given[:, None], q, 0.0) ** 2).sum(axis=1))
    bad = given & ~(np.abs(norm - 1.0) <= QUATERNION_NORM_TOL)
    if bad.any():
        row = _first_bad(bad)
        raise FormatError(path, f"quaternion norm {norm[row]:.6g} is not 1 (tolerance {QUATERNION_NORM_TOL:g})", field=name, row=row)


def _ego_positions(ds: Dataset, offsets: np.ndarray, force_global: bool = False) -> np.ndarray | None:
    """(K, 3) the ego position of each row of a CSR table (global box frame), or None (origin).

    A global-frame frame whose ego_pose is the identity has no known pose (e.g. a prediction
    for a frame the ground truth lacks): its rows are given NaN, which skips the check."""
    if ds.meta.box_frame != "global" and not force_global:
        return None
    poses = ds.frames["ego_pose"]
    pos = poses[:, :3, 3].copy()
    unknown = (poses == np.eye(4)).all(axis=(1, 2))
    pos[unknown] = np.nan
    return np.repeat(pos, np.diff(np.asarray(offsets, dtype=np.int64)), axis=0)


def _check_centres(path: str | None, name: str, centre: np.ndarray, ego: np.ndarray | None) -> None:
    rel = centre if ego is None else centre - ego
    with np.errstate(over="ignore", invalid="ignore"):  # 1e200 m is far, not a warning
        dist = np.sqrt((rel ** 2).sum(axis=1))
    bad = dist > MAX_CENTER_DISTANCE_M
    if bad.any():
        row = _first_bad(bad)
        origin = "the origin" if ego is None else "the frame's ego position"
        raise FormatError(path, f"{dist[row]:.6g} m from {origin} (more than {MAX_CENTER_DISTANCE_M:g} m)", field=name, row=row)


#: code points per block of :func:`_no_control_characters`: 1 MiB of uint32, a temporary that stays
#: in cache and is reused (on a large column, fresh full-size temporaries cost more in page faults
#: than the arithmetic)
_SCAN_BLOCK = 1 << 18


def _no_control_characters(arr: np.ndarray, cp: np.ndarray) -> bool:
    """Whether no string of ``arr`` ((N,) unicode, contiguous; ``cp`` its (N, W) uint32 view) holds
    a control character (U+0001-U+001F, U+007F-U+009F) or a NUL before its last character: the
    exact answer of :func:`_check_no_control`'s per-row mask, from reductions over row blocks."""
    rows = max(1, _SCAN_BLOCK // cp.shape[1])
    buf = np.empty(min(len(cp), rows) * cp.shape[1], dtype=np.uint32)
    for r0 in range(0, len(cp), rows):
        part = cp[r0:r0 + rows].reshape(-1)
        # A string's length is its last non-NUL position + 1, so it holds as many non-NUL code
        # points as that only when no NUL comes earlier; no row can hold more, so sums compare.
        if np.count_nonzero(part) != int(np.char.str_len(arr[r0:r0 + rows]).sum()):
            return False
        low = np.subtract(part, np.uint32(1), out=buf[:len(part)])  # NUL wraps round to the top
        if low.min() < 0x1F:  # U+0001-U+001F
            return False
        if part.max() >= 0x7F and np.subtract(part, np.uint32(0x7F), out=low).min() < 0x21:  # U+007F-U+009F
            return False
    return True


def _check_no_control(path: str | None, name: str, arr: np.ndarray) -> None:
    """No control characters (C0, DEL, C1) in a unicode column; NUL padding is not content."""
    if not arr.size or arr.dtype.itemsize == 0:
        return
    arr = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("="))  # a big-endian column's code points too
    cp = arr.view(np.uint32).reshape(len(arr), -1)
    if _no_control_characters(arr, cp):  # the clean case; the rows below only when one is bad
        return
    ctrl = ((cp >= 1) & (cp < 0x20)) | ((cp >= 0x7F) & (cp < 0xA0))
    ctrl[:, :-1] |= (cp[:, :-1] == 0) & (cp[:, 1:] != 0)  # a NUL inside the string
    bad = ctrl.any(axis=1)
    if bad.any():
        row = _first_bad(bad)
        raise FormatError(path, f"control character in {arr[row]!r}", field=name, row=row)


# ---- files ----------------------------------------------------------------------------------
def _member_info(name: str, arr: np.ndarray) -> zipfile.ZipInfo:
    """Zip entry for one array: deflated (level 1) when a sample of it compresses, else stored.

    Measured float columns (centres, sizes, yaws) barely compress (ratio ~0.96) yet cost most of
    the deflate time; ids, labels, counts and poses shrink 5-200x. Stored members also load faster.
    """
    info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
    sample = np.ascontiguousarray(arr).reshape(-1)[: 1 << 14].tobytes()
    worth_it = not sample or len(zlib.compress(sample, 1)) < 0.8 * len(sample)
    info.compress_type = zipfile.ZIP_DEFLATED if worth_it else zipfile.ZIP_STORED
    for attr in ("compress_level", "_compresslevel"):  # the name changed in Python 3.13
        if hasattr(info, attr):
            setattr(info, attr, 1 if worth_it else None)
    return info


def save(ds: Dataset, path: str | Path) -> None:
    """Validate, then write ``path`` atomically as a zip of ``.npy`` members (what ``np.load``
    reads); each member is deflated only where that pays (:func:`_member_info`)."""
    validate(ds, str(path))
    arrays: dict[str, np.ndarray] = {"meta": np.array(ds.meta.to_json())}
    arrays.update(ds.frames)
    arrays["frame_offsets"] = ds.frame_offsets
    arrays.update(ds.boxes)
    arrays["sweep_offsets"] = ds.sweep_offsets
    arrays.update(ds.sweeps)
    arrays["rack_offsets"] = ds.rack_offsets
    arrays.update(ds.racks)
    with atomic_output(path) as handle:
        zf = zipfile.ZipFile(handle, "w")
        try:
            for name, arr in arrays.items():
                arr = np.asanyarray(arr)
                with zf.open(_member_info(name, arr), "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, arr, allow_pickle=False)
        except BaseException:
            _abandon(zf)
            raise
        zf.close()


def _abandon(zf: zipfile.ZipFile) -> None:
    """Let go of an archive whose writing failed (its temporary file is removed): a Ctrl-C inside
    ``ZipFile.open`` leaves zipfile believing a member is open, and its ``close()`` (also the one
    in ``__del__``) would then raise a ValueError in place of the interrupt."""
    zf._writing = False
    with contextlib.suppress(Exception):
        zf.close()


_PARALLEL_READ_BYTES = 32 << 20


# numpy parses a .npy header with ast.literal_eval, and CPython 3.11's AST conversion keeps a
# recursion counter shared by all threads: two threads building ASTs at once can raise "SystemError:
# AST constructor recursion depth mismatch" (CPython gh-106905; seen in CI with the GT and the
# predictions loading on two threads; numba's compiler also calls ast.parse). So the headers numpy
# writes for plain arrays are read with a regular expression, and any other header is handed to
# ast.literal_eval under a lock.
_HEADER_LOCK = threading.Lock()
_PLAIN_HEADER = re.compile(r"\{'descr': '([<>|=]?[a-zA-Z]\d*)', 'fortran_order': (True|False), "
                           r"'shape': \(((?:\d+, ?)*\d*)\), \}\s*")
_READ_CHUNK = 1 << 18  # numpy's own read size for .npy data in a zip


def _npy_header(fp) -> tuple[tuple[int, ...], bool, np.dtype]:
    """(shape, fortran_order, dtype) of the .npy stream ``fp`` (positioned at its start)."""
    version = np.lib.format.read_magic(fp)
    if version not in ((1, 0), (2, 0)):  # 3.0 is for non-latin-1 field names: no fpeval array has fields
        raise ValueError(f"unsupported .npy format version {version}")
    size_raw = fp.read(2 if version == (1, 0) else 4)
    raw = fp.read(int.from_bytes(size_raw, "little")) if len(size_raw) in (2, 4) else b""
    header = raw.decode("latin1")
    m = _PLAIN_HEADER.fullmatch(header)
    if m is None:  # numpy's own reader, which parses with ast.literal_eval: under the lock
        reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        with _HEADER_LOCK:
            try:
                return reader(io.BytesIO(size_raw + raw))
            except Exception:  # ValueError, or the parser's SyntaxError / tokenize.TokenError
                raise ValueError(f"not a .npy header: {header[:80]!r}") from None
    try:
        dtype = np.lib.format.descr_to_dtype(m.group(1))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"bad .npy dtype {m.group(1)!r}: {exc}") from None
    return tuple(int(x) for x in m.group(3).split(",") if x.strip()), m.group(2) == "True", dtype


def _read_npy(zf: zipfile.ZipFile, name: str) -> np.ndarray:
    """The array of member ``name`` (``np.load``'s result for fpeval's arrays: no pickles; its
    header read by :func:`_npy_header`). A member that is not a ``.npy`` comes back as its bytes
    (uint8), as ``np.load`` gives it (the schema then names it)."""
    try:
        info = zf.getinfo(name + ".npy")
    except KeyError:
        return np.frombuffer(zf.read(name), dtype=np.uint8)
    with zipmember.open_member(zf, info) as fp:
        shape, fortran, dtype = _npy_header(fp)
        if dtype.hasobject:
            raise ValueError("an object array (fpeval files hold none; they are never unpickled)")
        count = math.prod(shape)
        if count * dtype.itemsize > info.file_size - fp.tell():  # before allocating what a header claims
            raise ValueError(f"member {name}: its header promises more data than the member holds")
        arr = np.empty(count, dtype=dtype)
        if dtype.itemsize and count:
            raw = memoryview(arr.view(np.uint8))
            got = 0
            while got < len(raw):  # in chunks: a zip member's readinto reads into a temporary first
                n = fp.readinto(raw[got:got + _READ_CHUNK])
                if not n:
                    raise EOFError(f"member {name}: {len(raw) - got} bytes missing")
                got += n
        while fp.read(_READ_CHUNK):  # bytes after the array (np.save writes none): read for the CRC check
            pass
    return arr.reshape(shape[::-1]).transpose() if fortran else arr.reshape(shape)


def _read_members(path: str, npz, names: list[str]) -> dict[str, np.ndarray]:
    """All arrays of an open npz. Big files are inflated by two threads (zlib releases the GIL),
    each with its own handle, members split by compressed size."""
    infos = {i.filename[:-4]: i for i in npz.zip.infolist() if i.filename.endswith(".npy")}
    total = sum(i.compress_size for i in infos.values())
    if total < _PARALLEL_READ_BYTES or (os.cpu_count() or 1) < 2:
        return {name: _read_npy(npz.zip, name) for name in names}
    from concurrent.futures import ThreadPoolExecutor

    halves: list[list[str]] = [[], []]
    sizes = [0, 0]
    for name in sorted(names, key=lambda n: -infos[n].compress_size if n in infos else 0):
        k = int(sizes[1] < sizes[0])
        halves[k].append(name)
        sizes[k] += infos[name].compress_size if name in infos else 0

    def read(part: list[str]) -> dict[str, np.ndarray]:
        with zipfile.ZipFile(path) as own:
            return {name: _read_npy(own, name) for name in part}

    with ThreadPoolExecutor(2) as pool:
        first, second = pool.map(read, halves)
    both = first | second
    return {name: both[name] for name in names}


def load(path: str | Path) -> Dataset:
    """Read and validate an fpeval ``.npz``; raise :class:`FormatError` on any problem.

    Every array the file holds is read and validated, whatever the caller needs of it: one
    validation path, so a file ``inspect`` refuses is refused by every verb.
    """
    p = str(path)
    try:
        npz = filetype.open_npz(p, "fpeval .npz")
    except FormatError:
        raise
    except InputError as exc:  # not a zip of arrays at all: same message, the format's error type
        raise FormatError(exc.path, exc.problem) from None
    with npz:
        names = list(npz.files)  # file order: a re-save gives the same bytes
        if "meta" not in names:
            hint = " (a model.npz from export-weights?)" if "__fpeval_meta__" in names else ""
            raise FormatError(p, f"not an fpeval .npz: no 'meta' array{hint}", field="meta")
        try:
            arrays = _read_members(p, npz, names)
        except (OSError, ValueError, zipfile.BadZipFile, EOFError, zlib.error) as exc:
            raise FormatError(p, f"truncated or corrupt .npz ({type(exc).__name__}: {exc})") from None
    meta_arr = arrays.pop("meta")
    if meta_arr.dtype.kind != "U" or meta_arr.ndim != 0:
        raise FormatError(p, "must be a 0-d unicode array holding JSON", field="meta")
    return from_members(Meta.from_json(str(meta_arr), p), arrays, p)


def from_members(meta: Meta, arrays: Mapping[str, np.ndarray], p: str) -> Dataset:
    """A validated dataset from the non-meta arrays of an fpeval file, by their on-disk names."""
    tables: dict[str, dict[str, np.ndarray]] = {t: {} for t in _tables()}
    offsets: dict[str, np.ndarray] = {}
    owner = {name: t for t, cols in _tables().items() for name in cols}
    offset_owner = {v: k for k, v in OFFSET_NAMES.items()}
    for name, arr in arrays.items():
        if name in offset_owner:
            offsets[offset_owner[name]] = arr
        elif name in owner:
            tables[owner[name]][name] = arr
        else:
            raise FormatError(p, "unknown array", field=name)
    for table, name in OFFSET_NAMES.items():
        if table not in offsets:
            raise FormatError(p, "missing array", field=name)
    ds = Dataset(
        meta=meta,
        frames=tables["frame"],
        boxes=tables["box"],
        frame_offsets=offsets["box"],
        sweeps=tables["sweep"],
        sweep_offsets=offsets["sweep"],
        racks=tables["rack"],
        rack_offsets=offsets["rack"],
    )
    validate(ds, p)
    return ds


def is_fpeval_file(path: str | Path) -> bool:
    """Cheap sniff: a zip whose members include ``meta.npy``."""
    try:
        with zipfile.ZipFile(path) as zf:
            return "meta.npy" in zf.namelist()
    except (OSError, zipfile.BadZipFile):
        return False


def concatenate(parts: list[Dataset], names: list[str] | None = None, check: bool = True) -> Dataset:
    """Join datasets frame-wise (e.g. inference shards). Metas must agree except ``source``.

    ``check=False``: the parts were validated already and may lack columns a metric does not
    read (an accumulator's slimmed batches); the join is then not validated again."""
    if not parts:
        raise ValueError("nothing to concatenate")
    names = names or [f"part {i}" for i in range(len(parts))]
    ref = parts[0].meta
    for part, name in zip(parts[1:], names[1:], strict=True):
        for key in ("kind", "dataset", "box_frame", "class_names", "attribute_names"):
            if getattr(part.meta, key) != getattr(ref, key):
                raise FormatError(name, f"{key} differs from {names[0]}", field="meta")

    def cat(dicts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        keys = list(dict.fromkeys(k for d in dicts for k in d))  # first part's order: same bytes as one run
        out = {}
        for k in keys:
            if not all(k in d for d in dicts):
                raise FormatError(names[0], "optional array present in some parts only", field=k)
            out[k] = np.concatenate([d[k] for d in dicts])
        return out

    def cat_offsets(offs: list[np.ndarray]) -> np.ndarray:
        return offsets_from_counts(np.concatenate([np.diff(o) for o in offs]))

    merged = Dataset(
        meta=replace(ref, allow_zero_size=any(p.meta.allow_zero_size for p in parts)),
        frames=cat([p.frames for p in parts]),
        boxes=cat([p.boxes for p in parts]),
        frame_offsets=cat_offsets([p.frame_offsets for p in parts]),
        sweeps=cat([p.sweeps for p in parts]),
        sweep_offsets=cat_offsets([p.sweep_offsets for p in parts]),
        racks=cat([p.racks for p in parts]),
        rack_offsets=cat_offsets([p.rack_offsets for p in parts]),
    )
    if check:
        validate(merged, names[0])
    return merged
