"""mmdetection3d nuScenes info pickles, both layouts (``tools/create_data.py nuscenes``).

* **v1** (0.x, 1.0.0rc*: ``nuscenes_converter.py``): ``{'infos': [...], 'metadata': {'version'}}``,
  each info ``lidar_path``, ``token``, ``timestamp`` (us), ``lidar2ego_translation`` /
  ``_rotation``, ``ego2global_translation`` / ``_rotation`` (quaternions [w, x, y, z]),
  ``sweeps`` (``data_path``, ``sensor2ego_*``, ``ego2global_*``, ``timestamp``,
  ``sample_data_token``, ...), ``gt_boxes`` (N, 7) in the lidar frame (box centre), ``gt_names``
  (detection names), ``gt_velocity`` (N, 2), ``num_lidar_pts``, ``num_radar_pts``,
  ``valid_flag``. ``gt_boxes`` is ``[x, y, z, w, l, h, -yaw - pi/2]`` up to 0.18 and
  ``[x, y, z, l, w, h, yaw]`` from 1.0.0rc0 on: the file does not say which, so the convention
  is an argument (default 0.x; the choice is in ``notes``).
* **v2** (1.x: ``update_infos_to_v2.py``): ``{'metainfo': {'categories', 'dataset', 'version',
  'info_version'}, 'data_list': [...]}``, each item ``sample_idx``, ``token``, ``timestamp``
  (s), ``ego2global`` (4, 4), ``lidar_points`` ``{lidar_path`` (file name under
  ``samples/LIDAR_TOP``), ``lidar2ego}``, ``lidar_sweeps`` (``lidar_points.lidar_path`` as the v1
  ``data_path``, ``lidar_points.lidar2ego``, ``ego2global``, ``timestamp``), ``instances``
  (``bbox_3d`` as v1 1.x, ``bbox_label_3d`` into ``categories``, ``velocity``,
  ``num_lidar_pts``, ``num_radar_pts``).

Sweeps become ``sweep_to_lidar`` by Det3D's product (key ``ref_from_car . car_from_global``,
sweep ``global_from_car . car_from_current``) and lag ``key time - sweep time`` in seconds, as
the tables converter builds them, so a FastPillars model sees the cloud of the official loader.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from fpeval.converters.framework_infos import (
    InfoFrame,
    InfosRead,
    build_nuscenes,
    dataroot_relative,
    matrix,
    nuscenes_label,
    pose_matrix,
)
from fpeval.converters.framework_pickles import array
from fpeval.errors import InputError

CONVENTIONS = ("0.x", "1.x")


def layout(obj: object) -> str | None:
    """``"v1"``, ``"v2"`` or None."""
    if isinstance(obj, dict) and isinstance(obj.get("data_list"), list) and isinstance(obj.get("metainfo"), dict):
        return "v2"
    if isinstance(obj, dict) and isinstance(obj.get("infos"), list) and isinstance(obj.get("metadata"), dict):
        return "v1"
    return None


def _need(path: str, d: Any, keys: tuple[str, ...], where: str) -> None:
    if not isinstance(d, Mapping):
        raise InputError(path, f"expected a dict, got {type(d).__name__}", field=where)
    for k in keys:
        if k not in d:
            raise InputError(path, f"missing key '{k}'", field=where)


def _sweep(f: InfoFrame, path: str, key_ref: np.ndarray, sweep_path: str, global_from_car: np.ndarray,
           car_from_current: np.ndarray, lag: float) -> None:
    f.sweep_paths.append(dataroot_relative(sweep_path))
    f.sweep_to_lidar.append((key_ref @ global_from_car) @ car_from_current)
    f.sweep_lags.append(lag)


def _boxes(f: InfoFrame, path: str, boxes: np.ndarray, names: list[str], velocity: np.ndarray, num_lidar: np.ndarray,
           num_radar: np.ndarray, convention: str, where: str) -> None:
    b = boxes.astype(np.float64)
    f.center = b[:, :3].copy()
    if convention == "1.x":
        f.size, f.yaw = b[:, 3:6].copy(), b[:, 6].copy()
    else:
        f.size, f.yaw = b[:, [4, 3, 5]], -b[:, 6] - np.pi / 2
    if (f.size < 0).any():
        raise InputError(path, "negative box size", field=where, row=int(np.flatnonzero((f.size < 0).any(1))[0]))
    f.velocity = velocity
    f.label = nuscenes_label(path, names, where)
    f.num_lidar, f.num_radar = num_lidar, num_radar
    f.track_id = np.full(len(b), "")


def _v1_frame(path: str, info: Mapping[str, Any], i: int, convention: str) -> InfoFrame:
    where = f"infos[{i}]"
    _need(path, info, ("lidar_path", "token", "timestamp", "lidar2ego_translation", "lidar2ego_rotation",
                       "ego2global_translation", "ego2global_rotation", "sweeps"), where)
    l2e = pose_matrix(path, info["lidar2ego_translation"], info["lidar2ego_rotation"], f"{where}.lidar2ego")
    e2g = pose_matrix(path, info["ego2global_translation"], info["ego2global_rotation"], f"{where}.ego2global")
    ref = pose_matrix(path, info["lidar2ego_translation"], info["lidar2ego_rotation"], where, inverse=True) @ \
        pose_matrix(path, info["ego2global_translation"], info["ego2global_rotation"], where, inverse=True)
    ts = int(info["timestamp"])
    f = InfoFrame(token=str(info["token"]), timestamp_us=ts, lidar_path=dataroot_relative(str(info["lidar_path"])),
                  lidar_to_ego=l2e, ego_pose=e2g)
    for j, sw in enumerate(info["sweeps"]):
        sw_where = f"{where}.sweeps[{j}]"
        _need(path, sw, ("data_path", "sensor2ego_translation", "sensor2ego_rotation", "ego2global_translation",
                         "ego2global_rotation", "timestamp"), sw_where)
        _sweep(f, path, ref, str(sw["data_path"]),
               pose_matrix(path, sw["ego2global_translation"], sw["ego2global_rotation"], sw_where),
               pose_matrix(path, sw["sensor2ego_translation"], sw["sensor2ego_rotation"], sw_where),
               1e-6 * ts - 1e-6 * int(sw["timestamp"]))
    if "gt_boxes" in info:
        boxes = array(path, info["gt_boxes"], f"{where}.gt_boxes", 7, "float")
        n = len(boxes)
        names = array(path, info.get("gt_names", np.zeros(0, str)), f"{where}.gt_names", None, "str").tolist()
        vel = np.asarray(info.get("gt_velocity", np.full((n, 2), np.nan)), dtype=np.float64).reshape(-1, 2)
        nl = np.asarray(info.get("num_lidar_pts", np.full(n, -1)), dtype=np.int64).reshape(-1)
        nr = np.asarray(info.get("num_radar_pts", np.full(n, -1)), dtype=np.int64).reshape(-1)
        if not (len(names) == len(vel) == len(nl) == len(nr) == n):
            raise InputError(path, "gt_names / gt_velocity / num_lidar_pts / num_radar_pts lengths differ from gt_boxes", field=where)
        _boxes(f, path, boxes, names, vel, nl, nr, convention, f"{where}.gt_boxes")
    return f


def _v2_frame(path: str, info: Mapping[str, Any], i: int, classes: dict[int, str]) -> tuple[InfoFrame, int]:
    where = f"data_list[{i}]"
    _need(path, info, ("sample_idx", "token", "timestamp", "ego2global", "lidar_points"), where)
    lp = info["lidar_points"]
    _need(path, lp, ("lidar_path", "lidar2ego"), f"{where}.lidar_points")
    l2e = matrix(path, lp["lidar2ego"], f"{where}.lidar_points.lidar2ego")
    e2g = matrix(path, info["ego2global"], f"{where}.ego2global")
    ref = np.linalg.inv(l2e) @ np.linalg.inv(e2g)
    ts = float(info["timestamp"])
    name = str(lp["lidar_path"])
    rel = name if "/" in name.replace("\\", "/") else f"samples/LIDAR_TOP/{name}"
    f = InfoFrame(token=str(info["token"]), timestamp_us=int(round(ts * 1e6)), lidar_path=dataroot_relative(rel),
                  lidar_to_ego=l2e, ego_pose=e2g)
    for j, sw in enumerate(info.get("lidar_sweeps") or []):
        sw_where = f"{where}.lidar_sweeps[{j}]"
        _need(path, sw, ("lidar_points", "ego2global", "timestamp"), sw_where)
        _need(path, sw["lidar_points"], ("lidar_path", "lidar2ego"), f"{sw_where}.lidar_points")
        _sweep(f, path, ref, str(sw["lidar_points"]["lidar_path"]), matrix(path, sw["ego2global"], f"{sw_where}.ego2global"),
               matrix(path, sw["lidar_points"]["lidar2ego"], f"{sw_where}.lidar_points.lidar2ego"), ts - float(sw["timestamp"]))
    inst = info.get("instances")
    if inst is not None:
        if not isinstance(inst, list):
            raise InputError(path, "expected a list", field=f"{where}.instances")
        rows = []
        for k, o in enumerate(inst):
            _need(path, o, ("bbox_3d", "bbox_label_3d"), f"{where}.instances[{k}]")
            rows.append(o)
        boxes = array(path, [o["bbox_3d"] for o in rows] if rows else np.zeros((0, 7)), f"{where}.instances.bbox_3d", 7, "float")
        names = [classes.get(int(o["bbox_label_3d"]), "") for o in rows]
        vel = np.array([o.get("velocity", [np.nan, np.nan]) for o in rows], dtype=np.float64).reshape(-1, 2)  # NaN: unknown
        nl = np.array([o.get("num_lidar_pts", -1) for o in rows], dtype=np.int64)
        nr = np.array([o.get("num_radar_pts", -1) for o in rows], dtype=np.int64)
        _boxes(f, path, boxes, names, vel, nl, nr, "1.x", f"{where}.instances")
    idx = info["sample_idx"]
    if not isinstance(idx, int):
        raise InputError(path, f"sample_idx {idx!r} is not an integer", field=where)
    return f, idx


#: ``WaymoConverter.selected_waymo_classes``: what ``bbox_label_3d`` indexes in Waymo v2 infos
WAYMO_INFO_CLASSES = ("VEHICLE", "PEDESTRIAN", "CYCLIST")


def _waymo_v2(path: str, obj: Mapping[str, Any]) -> InfosRead:
    """Waymo v2 infos (1.x ``waymo_converter.py``): per frame ``sample_idx``, ``context_name``,
    ``timestamp`` (us), ``ego2global``; ``instances`` with ``bbox_3d`` float32 ``[x, y, z_bottom,
    length, width, height, heading]`` in the vehicle frame, ``bbox_label_3d`` (VEHICLE,
    PEDESTRIAN, CYCLIST), ``num_lidar_pts``, ``track_id`` when saved."""
    from fpeval import protocol_data
    from fpeval.dataset import Meta, make_dataset, offsets_from_counts

    classes = protocol_data.waymo_class_names()
    frames: dict[str, list] = {k: [] for k in ("frame_id", "timestamp_us", "context_name", "ego_pose")}
    cols: dict[str, list] = {k: [] for k in ("center", "size", "yaw", "label", "num_points", "track_id")}
    counts, sample_idx = [], []
    for i, info in enumerate(obj["data_list"]):
        where = f"data_list[{i}]"
        _need(path, info, ("sample_idx", "context_name", "timestamp", "ego2global"), where)
        ctx, ts = info["context_name"], info["timestamp"]
        if not isinstance(ctx, str) or not isinstance(ts, int):
            raise InputError(path, "context_name must be a string and timestamp an integer (microseconds)", field=where)
        frames["frame_id"].append(f"{ctx}_{ts}")
        frames["timestamp_us"].append(ts)
        frames["context_name"].append(ctx)
        frames["ego_pose"].append(matrix(path, info["ego2global"], f"{where}.ego2global"))
        sample_idx.append(int(info["sample_idx"]))
        inst = info.get("instances") or []
        b = array(path, [o.get("bbox_3d") for o in inst] if inst else np.zeros((0, 7)), f"{where}.instances.bbox_3d", 7, "float")
        b32 = b.astype(np.float32)
        center = b32[:, :3].astype(np.float64)
        center[:, 2] = (b32[:, 2] + b32[:, 5] / np.float32(2)).astype(np.float64)  # bottom -> centre as Prediction2Waymo
        labels = []
        for k, o in enumerate(inst):
            lab = o.get("bbox_label_3d")
            if not isinstance(lab, int) or not 0 <= lab < len(WAYMO_INFO_CLASSES):
                raise InputError(path, f"bbox_label_3d {lab!r} is not 0, 1 or 2 (VEHICLE, PEDESTRIAN, CYCLIST)",
                                 field=f"{where}.instances[{k}]")
            labels.append(classes.index(WAYMO_INFO_CLASSES[lab]))
        cols["center"].append(center)
        cols["size"].append(b[:, 3:6])
        cols["yaw"].append(b[:, 6])
        cols["label"].append(np.array(labels, dtype=np.int16))
        cols["num_points"].append(np.array([int(o.get("num_lidar_pts", -1)) for o in inst], dtype=np.int32))
        cols["track_id"].append(np.array([str(o.get("track_id", "")) for o in inst], dtype=str) if inst else np.zeros(0, "<U1"))
        counts.append(len(inst))
    boxes = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}
    n = len(boxes["yaw"])
    boxes["score"] = np.full(n, np.nan)
    from fpeval.converters.framework_infos import MISSING

    meta = Meta(kind="gt", dataset="waymo", box_frame="ego", class_names=classes, source=path,
                allow_zero_size=bool(n and (boxes["size"] == 0).any()),
                extra={"infos_layout": "mmdet3d_waymo_v2", "missing": list(MISSING["mmdet3d_waymo_v2"])})
    ds = make_dataset(meta, frames={"frame_id": np.array(frames["frame_id"], dtype=str),
                                    "timestamp_us": np.array(frames["timestamp_us"], dtype=np.int64),
                                    "context_name": np.array(frames["context_name"], dtype=str),
                                    "ego_pose": np.array(frames["ego_pose"]).reshape(-1, 4, 4),
                                    "lidar_to_ego": np.repeat(np.eye(4)[None], len(counts), 0),
                                    "lidar_path": np.array([""] * len(counts), dtype=str)},
                      boxes=boxes, frame_offsets=offsets_from_counts(counts))
    return InfosRead(ds, sample_idx, ["mmdetection3d Waymo infos: boxes stored in float32 (centre from the bottom as "
                                      "Prediction2Waymo adds it)"])


def read(path: str, obj: object, convention: str | None = None) -> InfosRead:
    """The nuScenes GT / inference dataset of an mmdetection3d info pickle (v1 or v2)."""
    lay = layout(obj)
    if convention is not None and convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {', '.join(CONVENTIONS)}, got {convention!r}")
    notes: list[str] = []
    if lay == "v2":
        meta = obj["metainfo"]
        name = str(meta.get("dataset", "nuscenes")).lower()
        if name == "waymo":
            return _waymo_v2(path, obj)
        if name != "nuscenes":
            raise InputError(path, f"mmdetection3d {meta.get('dataset')} infos are not read (nuScenes and Waymo only)",
                             field="metainfo.dataset")
        cats = meta.get("categories") or {}
        classes = {int(v): str(k) for k, v in cats.items() if int(v) >= 0}
        pairs = [_v2_frame(path, info, i, classes) for i, info in enumerate(obj["data_list"])]
        frames, sample_idx = [p[0] for p in pairs], [p[1] for p in pairs]
        version = meta.get("version")
    elif lay == "v1":
        conv = convention or "0.x"
        frames = [_v1_frame(path, info, i, conv) for i, info in enumerate(obj["infos"])]
        sample_idx = list(range(len(frames)))
        version = obj["metadata"].get("version")
        if any(f.center is not None for f in frames):
            notes.append(f"mmdetection3d v1 infos: gt_boxes read in the {conv} convention"
                         + (" (files written by v1.0.0rc* use the 1.x one: --box-convention 1.x)" if conv == "0.x" else ""))
    else:
        raise InputError(path, "expected mmdetection3d infos: {'infos', 'metadata'} (v1) or {'metainfo', 'data_list'} (v2)")
    seen: dict[str, int] = {}
    for i, f in enumerate(frames):
        if f.token in seen:
            raise InputError(path, f"token {f.token} also at entry {seen[f.token]}", field=f"[{i}].token")
        seen[f.token] = i
    ds = build_nuscenes(path, frames, f"mmdet3d_{lay}", str(version) if version else None)
    return InfosRead(ds, sample_idx, notes)
