"""Det3D / official FastPillars nuScenes infos (``infos_val_10sweeps_withvelo_filter_True.pkl``).

What ``tools/create_data.py nuscenes_data_prep`` writes (``det3d/datasets/nuscenes/nusc_common.py``
``_fill_trainval_infos``): ``pickle.dump`` of a **list** of per-sample dicts, in the devkit's
``nusc.sample`` order filtered to the split:

| key | value |
|---|---|
| ``lidar_path`` | the key frame's file, ``<root given to create_data>/samples/LIDAR_TOP/...`` |
| ``token`` | sample token |
| ``timestamp`` | ``1e-6 * sample_data.timestamp`` (seconds) |
| ``ref_from_car``, ``car_from_global`` | (4, 4): ego -> lidar, global -> ego (inverse transforms) |
| ``sweeps`` | ``nsweeps - 1`` dicts ``{lidar_path, sample_data_token, transform_matrix, time_lag, ...}``; when the chain is short, the key frame itself (``transform_matrix`` None, lag 0) then copies of the last |
| ``gt_boxes`` | (N, 9) ``[x, y, z, w, l, h, vx, vy, -yaw - pi/2]`` in the key frame's lidar frame (centre, devkit wlh) |
| ``gt_names`` | (N,) detection names (``ignore`` for other categories); ``gt_boxes_token`` the annotation tokens |

The official loader (``det3d/datasets/pipelines/loading.py``, ``LoadPointCloudFromFile``) reads
the key frame and every sweep: ``remove_close`` (|x| < 1 and |y| < 1), then ``transform_matrix``
(skipped when None) and the sweep's ``time_lag``. The padding entries are not kept in the
dataset: fpeval's multi-sweep reader pads by the same rule (the key frame, then copies of the
last sweep), so the cloud is the same.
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
)
from fpeval.converters.framework_pickles import array
from fpeval.det3d_boxes import det3d_to_fpeval
from fpeval.errors import InputError

KEYS = ("lidar_path", "token", "sweeps", "ref_from_car", "car_from_global", "timestamp")


def is_infos(obj: object) -> bool:
    """A list of per-sample dicts with ``lidar_path``, ``token`` and ``sweeps`` (nuScenes) or
    ``path`` and ``anno_path`` (Waymo)."""
    return (isinstance(obj, list) and bool(obj) and all(isinstance(e, dict) for e in obj)
            and (all({"lidar_path", "token", "sweeps"} <= e.keys() for e in obj)
                 or all({"path", "anno_path", "token"} <= e.keys() for e in obj)))


def _rigid_inverse(m: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    r = m[:3, :3].T
    out[:3, :3] = r
    out[:3, 3] = -(r @ m[:3, 3])
    return out


def _gt_boxes(path: str, value: Any, where: str) -> np.ndarray:
    """(N, 9|7) float64; finite but for the velocity columns (NaN: the devkit knew no velocity)."""
    try:
        b = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(path, "not an array of numbers", field=where) from None
    if b.size == 0:
        return np.zeros((0, 9))
    if b.ndim != 2 or b.shape[1] not in (9, 7):
        raise InputError(path, f"shape {b.shape}, expected (N, 9) or (N, 7)", field=where)
    cols = [0, 1, 2, 3, 4, 5, b.shape[1] - 1]
    bad = ~np.isfinite(b[:, cols]).all(axis=1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InputError(path, f"must be finite, got {b[row].tolist()}", field=where, row=row)
    return b


def _frame(path: str, info: Mapping[str, Any], i: int) -> InfoFrame:
    where = f"[{i}]"
    for k in KEYS:
        if k not in info:
            raise InputError(path, f"missing key '{k}'", field=where)
    token, lidar = info["token"], info["lidar_path"]
    if not isinstance(token, str) or not isinstance(lidar, str):
        raise InputError(path, "token and lidar_path must be strings", field=where)
    lidar_to_ego = _rigid_inverse(matrix(path, info["ref_from_car"], f"{where}.ref_from_car"))
    ego_pose = _rigid_inverse(matrix(path, info["car_from_global"], f"{where}.car_from_global"))
    ts = info["timestamp"]
    if not isinstance(ts, (int, float)) or not np.isfinite(ts):
        raise InputError(path, f"timestamp {ts!r} is not a number", field=f"{where}.timestamp")
    f = InfoFrame(token=token, timestamp_us=int(round(float(ts) * 1e6)), lidar_path=dataroot_relative(lidar),
                  lidar_to_ego=lidar_to_ego, ego_pose=ego_pose)
    if not isinstance(info["sweeps"], list):
        raise InputError(path, "expected a list of sweeps", field=f"{where}.sweeps")
    last = None
    for j, sw in enumerate(info["sweeps"]):
        sw_where = f"{where}.sweeps[{j}]"
        if not isinstance(sw, Mapping) or "lidar_path" not in sw or "transform_matrix" not in sw or "time_lag" not in sw:
            raise InputError(path, "expected {'lidar_path', 'transform_matrix', 'time_lag', ...}", field=sw_where)
        sd = sw.get("sample_data_token")
        if sw["transform_matrix"] is None or (sd is not None and sd == last):
            continue  # the builder's padding: re-derived by the multi-sweep reader
        last = sd
        lag = sw["time_lag"]
        if not isinstance(lag, (int, float)) or not np.isfinite(lag):
            raise InputError(path, f"time_lag {lag!r} is not a number", field=sw_where)
        f.sweep_paths.append(dataroot_relative(str(sw["lidar_path"])))
        f.sweep_to_lidar.append(matrix(path, sw["transform_matrix"], f"{sw_where}.transform_matrix"))
        f.sweep_lags.append(float(lag))
    if "gt_boxes" in info:
        boxes = _gt_boxes(path, info["gt_boxes"], f"{where}.gt_boxes")
        names = array(path, info.get("gt_names", np.zeros(0, dtype=str)), f"{where}.gt_names", None, "str")
        if len(names) != len(boxes):
            raise InputError(path, f"{len(names)} names for {len(boxes)} boxes", field=f"{where}.gt_names")
        tokens = info.get("gt_boxes_token")
        tokens = np.asarray(tokens, dtype=str) if tokens is not None and len(tokens) == len(boxes) else np.full(len(boxes), "")
        f.center, f.size, f.yaw, f.velocity = det3d_to_fpeval(boxes)
        if (f.size < 0).any():
            raise InputError(path, "negative box size", field=f"{where}.gt_boxes", row=int(np.flatnonzero((f.size < 0).any(1))[0]))
        f.label = nuscenes_label(path, names.tolist(), f"{where}.gt_names")
        f.num_lidar = np.full(len(boxes), -1)
        f.num_radar = np.full(len(boxes), -1)
        f.track_id = tokens
    return f


def read(path: str, obj: object) -> InfosRead:
    """The nuScenes GT / inference dataset of a Det3D infos list (see the module docstring)."""
    if not is_infos(obj):
        raise InputError(path, "expected Det3D infos: a list of per-sample dicts")
    if "anno_path" in obj[0]:
        raise InputError(path, "Det3D Waymo infos hold no context names or timestamps (they are in the annos/ "
                               "pickles): convert the .tfrecord segments (fpeval convert waymo) instead")
    frames = [_frame(path, info, i) for i, info in enumerate(obj)]
    seen: dict[str, int] = {}
    for i, f in enumerate(frames):
        if f.token in seen:
            raise InputError(path, f"token {f.token} also at entry {seen[f.token]}", field=f"[{i}].token")
        seen[f.token] = i
    ds = build_nuscenes(path, frames, "det3d", None)
    return InfosRead(ds, list(range(len(frames))), [])
