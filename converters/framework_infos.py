"""What the info-pickle readers share (Det3D ``infos_*.pkl``, mmdetection3d ``*_infos_*.pkl``).

An info pickle lists the frames of a split: the key-frame lidar file, its previous sweeps (path,
transform to the key frame's lidar, time lag), the poses and, for train / val, the GT boxes in
the key frame's lidar frame. :func:`build_nuscenes` turns the frames a reader gathered into an
fpeval nuScenes ground-truth :class:`Dataset` in the tables' layout (boxes in the global frame,
``lidar_path`` / ``sweep_path`` relative to the dataroot), so ``fpeval infer --dataset`` and
``fpeval score`` use it as they use ``convert nuscenes``'s npz.

What an info pickle lacks for the official nuScenes numbers is listed in :data:`MISSING`
(``meta.extra["missing"]``, and in ``notes``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from fpeval import protocol_data
from fpeval.converters.nuscenes_tables import transform_matrices
from fpeval.dataset import Dataset, Meta, load, make_dataset, offsets_from_counts, validate
from fpeval.det3d_boxes import columns_to_frame
from fpeval.errors import InputError

#: the folders of a nuScenes dataroot a point file lives under
DATAROOT_FOLDERS = ("samples", "sweeps")


def dataroot_relative(path: str) -> str:
    """An info's point-file path relative to the nuScenes dataroot: from its last ``samples/`` or
    ``sweeps/`` component on (infos hold ``<root given to create_data>/samples/LIDAR_TOP/...``);
    a path without one is kept as written."""
    parts = PurePosixPath(str(path).replace("\\", "/")).parts
    for i in range(len(parts) - 1, -1, -1):
        if parts[i] in DATAROOT_FOLDERS:
            return "/".join(parts[i:])
    return str(path)


def pose_matrix(path: str, translation: object, rotation: object, field_name: str, inverse: bool = False) -> np.ndarray:
    """(4, 4) from a translation (3,) and a quaternion [w, x, y, z] (devkit ``transform_matrix``)."""
    try:
        t = np.asarray(translation, dtype=np.float64).reshape(1, 3)
        q = np.asarray(rotation, dtype=np.float64).reshape(1, 4)
    except (TypeError, ValueError):
        raise InputError(path, "expected a translation (3,) and a quaternion (4,)", field=field_name) from None
    if not (np.isfinite(t).all() and np.isfinite(q).all()):
        raise InputError(path, "must be finite", field=field_name)
    return transform_matrices(t, q, inverse=inverse)[0]


def matrix(path: str, value: object, field_name: str) -> np.ndarray:
    """A (4, 4) float64 transform from a nested list / array."""
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(path, "expected a 4 x 4 matrix", field=field_name) from None
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise InputError(path, f"expected a finite 4 x 4 matrix, got shape {m.shape}", field=field_name)
    return m


@dataclass
class InfoFrame:
    """One frame as an info pickle describes it (boxes in the key frame's lidar frame)."""

    token: str
    timestamp_us: int
    lidar_path: str
    lidar_to_ego: np.ndarray
    ego_pose: np.ndarray
    sweep_paths: list[str] = field(default_factory=list)
    sweep_to_lidar: list[np.ndarray] = field(default_factory=list)
    sweep_lags: list[float] = field(default_factory=list)
    center: np.ndarray | None = None  # (K, 3) box centre, lidar frame
    size: np.ndarray | None = None  # (K, 3) l, w, h
    yaw: np.ndarray | None = None  # (K,) lidar frame
    velocity: np.ndarray | None = None  # (K, 2) lidar frame, NaN unknown
    label: np.ndarray | None = None  # (K,) index into the nuScenes detection classes
    num_lidar: np.ndarray | None = None  # (K,) -1 unknown
    num_radar: np.ndarray | None = None
    track_id: np.ndarray | None = None  # (K,) str


@dataclass
class InfosRead:
    """An info pickle read: the dataset, each frame's ``sample_idx`` (mmdetection3d v2; else the
    position in the file) and the order mmdetection3d 0.x tests in (the infos sorted by timestamp)."""

    dataset: Dataset
    sample_idx: list[int]
    notes: list[str]


#: what an info pickle does not carry and the official nuScenes metric uses, per layout
MISSING = {
    "det3d": ["attribute (mAAE and so NDS need the tables)", "bike racks (the bicycle / motorcycle rack filter)",
              "num_lidar_pts / num_radar_pts (the infos were written with filter_zero: boxes without points are already out)",
              "scene names"],
    "mmdet3d_v1": ["attribute (mAAE and so NDS need the tables)", "bike racks (the bicycle / motorcycle rack filter)",
                   "scene names", "instance tokens"],
    "mmdet3d_v2": ["attribute (mAAE and so NDS need the tables)", "bike racks (the bicycle / motorcycle rack filter)",
                   "scene names", "instance tokens"],
    "mmdet3d_waymo_v2": ["detection_difficulty_level (every box gets LEVEL_2 by the <= 5 points rule, never by the "
                         "annotators' label)", "SIGN boxes (not among the converter's classes)",
                         "boxes without lidar points (filter_empty_3dboxes; the metric drops them anyway)",
                         "no-label zones and speeds (breakdowns only)", "float64 box values (stored as float32)"],
}


def nuscenes_label(path: str, names: Sequence[str], where: str) -> np.ndarray:
    """(K,) int16 index into the nuScenes detection classes; -1 for names outside them (ignored)."""
    classes = protocol_data.nuscenes_detection()["class_names"]
    out = np.full(len(names), -1, dtype=np.int16)
    for i, n in enumerate(names):
        if not isinstance(n, str):
            raise InputError(path, f"class name {n!r} is not a string", field=where, row=i)
        if n in classes:
            out[i] = classes.index(n)
    return out


def build_nuscenes(path: str, frames: list[InfoFrame], layout: str, version: str | None) -> Dataset:
    """The nuScenes GT dataset of ``frames`` (boxes to the global frame as the tables' GT)."""
    det = protocol_data.nuscenes_detection()
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("center", "size", "yaw", "rotation", "velocity", "label",
                                                         "num_points", "num_radar_points", "track_id")}
    counts = []
    for f in frames:
        if f.center is None or not len(f.center):
            counts.append(0)
            continue
        keep = f.label >= 0
        counts.append(int(keep.sum()))
        b = columns_to_frame(f.center[keep], f.size[keep], f.yaw[keep], f.velocity[keep], f.ego_pose @ f.lidar_to_ego)
        for k in ("center", "size", "yaw", "rotation", "velocity"):
            cols[k].append(b[k])
        cols["label"].append(f.label[keep])
        cols["num_points"].append(f.num_lidar[keep].astype(np.int32))
        cols["num_radar_points"].append(f.num_radar[keep].astype(np.int32))
        cols["track_id"].append(f.track_id[keep].astype(str))
    empty = {"center": np.zeros((0, 3)), "size": np.zeros((0, 3)), "yaw": np.zeros(0), "rotation": np.zeros((0, 4)),
             "velocity": np.zeros((0, 2)), "label": np.zeros(0, np.int16), "num_points": np.zeros(0, np.int32),
             "num_radar_points": np.zeros(0, np.int32), "track_id": np.zeros(0, dtype="<U1")}
    boxes = {k: (np.concatenate(v) if v else empty[k]) for k, v in cols.items()}
    boxes["score"] = np.full(len(boxes["yaw"]), np.nan)
    boxes["attribute"] = np.full(len(boxes["yaw"]), -1, dtype=np.int16)
    sweep_counts = [len(f.sweep_paths) for f in frames]
    extra: dict[str, object] = {"infos_layout": layout, "missing": list(MISSING[layout])}
    if version:
        extra["version"] = version
    meta = Meta(kind="gt", dataset="nuscenes", box_frame="global", class_names=tuple(det["class_names"]),
                attribute_names=tuple(det["attribute_names"]), source=path,
                allow_zero_size=bool((boxes["size"] == 0).any()), extra=extra)
    flat = [p for f in frames for p in f.sweep_paths]
    return make_dataset(
        meta,
        frames={"frame_id": np.array([f.token for f in frames], dtype=str),
                "timestamp_us": np.array([f.timestamp_us for f in frames], dtype=np.int64),
                "ego_pose": np.array([f.ego_pose for f in frames]).reshape(-1, 4, 4),
                "lidar_to_ego": np.array([f.lidar_to_ego for f in frames]).reshape(-1, 4, 4),
                "lidar_path": np.array([f.lidar_path for f in frames], dtype=str)},
        boxes=boxes,
        frame_offsets=offsets_from_counts(counts),
        sweeps={"sweep_path": np.array(flat, dtype=str) if flat else np.zeros(0, dtype="<U1"),
                "sweep_to_lidar": np.array([m for f in frames for m in f.sweep_to_lidar]).reshape(-1, 4, 4),
                "sweep_time_lag": np.array([t for f in frames for t in f.sweep_lags], dtype=np.float64)},
        sweep_offsets=offsets_from_counts(sweep_counts),
    )


_LAST: dict[tuple, Dataset | None] = {}  # the last info pickle read (sniffed, then loaded by the protocol)


def info_dataset(path: str | Path, box_convention: str | None = None, obj: object = None) -> Dataset | None:
    """The validated dataset of an info pickle, or None when ``path`` is another pickle (the last
    file read is kept, keyed by path, size and mtime, so sniffing it and loading it read it once;
    ``obj``: the file's object when the caller has unpickled it already)."""
    from fpeval.converters.framework_pickles import load_pickle
    from fpeval.converters.pickle_kinds import INFO_KINDS, kind_of

    try:
        st = Path(path).stat()
        key: tuple | None = (str(Path(path).resolve()), st.st_size, st.st_mtime_ns, box_convention)
    except OSError:
        key = None
    if key is not None and key in _LAST:
        return _LAST[key]
    if obj is None:
        obj = load_pickle(str(path), "pickle")
    ds = None
    if kind_of(obj) in INFO_KINDS:
        ds = read_infos(str(path), obj, box_convention).dataset
        validate(ds, str(path))
    if key is not None:
        _LAST.clear()
        _LAST[key] = ds
    return ds


def load_split(source: Dataset | str | Path) -> Dataset:
    """A ground-truth / inference split: a Dataset, an fpeval .npz or an info pickle (.pkl / .pickle)."""
    if isinstance(source, Dataset):
        return source
    p = Path(source)
    if p.suffix.lower() in (".pkl", ".pickle") and p.is_file():
        ds = info_dataset(p)
        if ds is None:
            raise InputError(str(p), "not an info pickle (a ground truth / split must be an fpeval .npz or a "
                                     "Det3D / mmdetection3d nuScenes info pickle)")
        return ds
    return load(p)


def read_infos(path: str, obj: object = None, box_convention: str | None = None) -> InfosRead:
    """An info pickle (Det3D nuScenes, mmdetection3d v1 / v2 nuScenes, v2 Waymo) by content; the notes
    (and the list of what is missing for the official numbers) also go to ``meta.extra``."""
    from fpeval.converters import det3d_infos, mmdet3d_infos
    from fpeval.converters.framework_pickles import load_pickle
    from fpeval.converters.pickle_kinds import kind_of

    if obj is None:
        obj = load_pickle(path, "info pickle")
    kind = kind_of(obj)
    if kind == "det3d_infos":
        read = det3d_infos.read(path, obj)
    elif kind in ("mmdet3d_infos_v1", "mmdet3d_infos_v2"):
        read = mmdet3d_infos.read(path, obj, box_convention)
    else:
        read = None
    if read is not None:
        missing = read.dataset.meta.extra.get("missing", [])
        read.notes.append("not in the info pickle, so not in the ground truth: " + "; ".join(missing))
        extra = {**read.dataset.meta.extra, "notes": list(read.notes)}
        read.dataset = dataclasses.replace(read.dataset, meta=dataclasses.replace(read.dataset.meta, extra=extra))
        return read
    raise InputError(path, "not an info pickle fpeval reads (Det3D nuScenes infos: a list of {'lidar_path', 'token', "
                           "'sweeps', ...}; mmdetection3d: {'infos', 'metadata'} or {'metainfo', 'data_list'})")
