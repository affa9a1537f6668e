"""det3d / OpenPCDet boxes -> fpeval boxes in the ground truth's frame: the mapping written once.

Used by the model's inference (:mod:`fpeval.model.infer`) and by the converters of framework
prediction files (Det3D ``prediction.pkl``, OpenPCDet ``result.pkl``), which may not import the
model. A leaf: numpy, :mod:`fpeval.dataset`, :mod:`fpeval.errors`, and the data files of
``fpeval/model/configs`` read by location (the official writer's attribute rule, the shipped
model configs' class order).

* det3d ``[x, y, z, w, l, h, (vx, vy,) rot]`` -> fpeval ``center``, ``size = (l, w, h)``,
  ``yaw = -rot - pi/2`` (the inverse of det3d's ``rot = -yaw - pi/2`` GT encoding).
* OpenPCDet ``[x, y, z, dx, dy, dz, heading, (vx, vy)]``: ``size = (dx, dy, dz)``, ``yaw = heading``.
* To the box frame as the official nuScenes writer (``_lidar_nusc_box_to_global``): rotate +
  translate by ``lidar_to_ego``, then by ``ego_pose``; the velocity (vx, vy, 0) is rotated with
  the box; the orientation is the composed rotation (``rotation`` quaternion, yaw from it).
* Waymo points as Det3D's loader builds them (:func:`det3d_waymo_points`), shared by the
  range-image converter and the model's point-file reader.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from functools import cache
from pathlib import Path

import numpy as np

from fpeval.dataset import Dataset
from fpeval.errors import InputError

HALF_PI = np.pi / 2
MODEL_CONFIG_DIR = Path(__file__).parent / "model" / "configs"


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi)."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi


def det3d_to_fpeval(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """det3d boxes (K, 7|9) ``[x, y, z, w, l, h, (vx, vy,) rot]`` -> fpeval columns, float64.

    Returns ``center`` (K, 3), ``size`` (K, 3) = (length, width, height) = (l, w, h),
    ``yaw`` (K,) = ``-rot - pi/2`` wrapped to [-pi, pi) (angle of the length axis, CCW: the
    inverse of det3d's ``rot = -yaw - pi/2`` for nuScenes GT), ``velocity`` (K, 2) (NaN without
    a vel branch). Same frame as the input (the lidar frame for model output).
    """
    b = np.asarray(boxes, dtype=np.float64)
    center = b[:, :3].copy()
    size = b[:, [4, 3, 5]].copy()
    yaw = wrap_angle(-b[:, -1] - HALF_PI)
    velocity = b[:, 6:8].copy() if b.shape[1] == 9 else np.full((len(b), 2), np.nan)
    return center, size, yaw, velocity


def fpeval_to_det3d(center: np.ndarray, size: np.ndarray, yaw: np.ndarray, velocity: np.ndarray | None = None) -> np.ndarray:
    """Inverse of :func:`det3d_to_fpeval`: (K, 9) (or (K, 7) without velocity) float64."""
    rot = -np.asarray(yaw, dtype=np.float64) - HALF_PI
    parts = [center, np.asarray(size)[:, [1, 0, 2]]]
    if velocity is not None:
        parts.append(velocity)
    parts.append(rot[:, None])
    return np.concatenate(parts, axis=1)


def pcdet_to_fpeval(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """OpenPCDet boxes (K, 7|9) ``[x, y, z, dx, dy, dz, heading, (vx, vy)]`` -> fpeval columns
    (same frame): ``size = (dx, dy, dz)`` (dx along the heading), ``yaw = heading`` as given."""
    b = np.asarray(boxes, dtype=np.float64)
    velocity = b[:, 7:9].copy() if b.shape[1] == 9 else np.full((len(b), 2), np.nan)
    return b[:, :3].copy(), b[:, 3:6].copy(), b[:, 6].copy(), velocity


def rotation_to_quaternion(m: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotation matrices -> (K, 4) unit quaternions [w, x, y, z] (w >= 0)."""
    k = len(m)
    q = np.empty((k, 4))
    tr = np.trace(m, axis1=1, axis2=2)
    for i in range(k):
        r = m[i]
        if tr[i] > 0:
            s = 2.0 * np.sqrt(tr[i] + 1.0)
            q[i] = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
            q[i] = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
        elif r[1, 1] > r[2, 2]:
            s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
            q[i] = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
            q[i] = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q


def columns_to_frame(center: np.ndarray, size: np.ndarray, yaw: np.ndarray, velocity: np.ndarray,
                     to_frame: np.ndarray) -> dict[str, np.ndarray]:
    """fpeval box columns in a source frame -> the target frame by the (4, 4) ``to_frame``.

    Returns ``center`` (K, 3), ``size`` (K, 3), ``yaw`` (K,), ``velocity`` (K, 2) (NaN stays
    NaN), ``rotation`` (K, 4) [w, x, y, z] of the composed orientation; yaw = atan2(R[1, 0],
    R[0, 0]) of it (the devkit's quaternion_yaw).
    """
    t = np.asarray(to_frame, dtype=np.float64)
    rot, trans = t[:3, :3], t[:3, 3]
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.zeros((len(yaw), 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
    orient = rot[None] @ rz
    vel3 = np.concatenate([velocity, np.zeros((len(velocity), 1))], axis=1)
    return {
        "center": center @ rot.T + trans,
        "size": size,
        "yaw": np.arctan2(orient[:, 1, 0], orient[:, 0, 0]),
        "velocity": (vel3 @ rot.T)[:, :2],
        "rotation": rotation_to_quaternion(orient) if len(orient) else np.zeros((0, 4)),
    }


def boxes_to_frame(det3d: np.ndarray, lidar_to_frame: np.ndarray) -> dict[str, np.ndarray]:
    """det3d boxes (K, 7|9) in the lidar frame -> fpeval box columns in the target frame
    (``lidar_to_frame`` (4, 4)); see :func:`columns_to_frame`."""
    center, size, yaw_lidar, vel = det3d_to_fpeval(det3d)
    return columns_to_frame(center, size, yaw_lidar, vel, lidar_to_frame)


def lidar_to_box_frame(ds: Dataset, row: int) -> np.ndarray:
    """(4, 4) transform from frame ``row``'s lidar frame to ``ds.meta.box_frame``."""
    frame = ds.meta.box_frame
    if frame == "lidar":
        return np.eye(4)
    lidar_to_ego = ds.frames["lidar_to_ego"][row]
    if frame == "ego":
        return lidar_to_ego
    return ds.frames["ego_pose"][row] @ lidar_to_ego


def ego_to_box_frame(ds: Dataset, row: int) -> np.ndarray:
    """(4, 4) transform from frame ``row``'s ego (vehicle) frame to ``ds.meta.box_frame``."""
    frame = ds.meta.box_frame
    if frame == "ego":
        return np.eye(4)
    if frame == "global":
        return ds.frames["ego_pose"][row]
    return np.linalg.inv(ds.frames["lidar_to_ego"][row])


def label_map(model_classes: Sequence[str], target_classes: Sequence[str], source: str | None) -> np.ndarray:
    """(n_model,) int16: model label -> index into the target's class_names, by name."""
    out = []
    for name in model_classes:
        if name not in target_classes:
            raise InputError(source, f"model class '{name}' is not among its class_names ({', '.join(target_classes)})", field="meta.class_names")
        out.append(target_classes.index(name))
    return np.asarray(out, dtype=np.int16)


@cache
def _attribute_rule() -> dict:
    return json.loads((MODEL_CONFIG_DIR / "nuscenes_attributes.json").read_text())


def nuscenes_attributes(class_names: Sequence[str], labels: np.ndarray, velocity: np.ndarray,
                        attribute_names: Sequence[str]) -> np.ndarray:
    """(K,) int16 attribute index per box by the official writer's rule (-1 where not defined)."""
    rule = _attribute_rule()
    speed = np.hypot(velocity[:, 0], velocity[:, 1])
    out = np.full(len(labels), -1, dtype=np.int16)
    for i, (lab, v) in enumerate(zip(labels.tolist(), speed.tolist(), strict=True)):
        name = class_names[lab]
        attr = (rule["moving"] if v > rule["speed_threshold"] else rule["still"]).get(name) or rule["default"].get(name)
        if attr in attribute_names:
            out[i] = attribute_names.index(attr)
    return out


@cache
def shipped_model_classes(name: str) -> tuple[str, ...]:
    """The flattened task class order of a shipped model config (``fpeval/model/configs/NAME.yaml``):
    what det3d's ``label_preds`` index."""
    import yaml

    path = MODEL_CONFIG_DIR / f"{name}.yaml"
    doc = yaml.safe_load(path.read_text())
    return tuple(c for task in doc["head"]["tasks"] for c in task["class_names"])


def det3d_waymo_points(points_xyz: np.ndarray, points_feature: np.ndarray) -> np.ndarray:
    """Det3D ``read_single_waymo``: ``[x, y, z, tanh(intensity), elongation]`` (N, 5) float32.

    ``points_xyz`` (N, 3) in the vehicle frame, ``points_feature`` (N, 2) intensity and
    elongation (``lidars.points_xyz`` / ``lidars.points_feature`` of Det3D's frame pickles).
    """
    feat = np.array(points_feature, dtype=np.float32, copy=True)
    feat[:, 0] = np.tanh(feat[:, 0])
    return np.ascontiguousarray(np.concatenate([np.asarray(points_xyz, dtype=np.float32), feat], axis=1))
