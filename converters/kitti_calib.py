"""KITTI ``calib/*.txt`` and the LiDAR <-> camera box transforms (OpenPCDet's, in float64).

A calib file holds ``P0``..``P3`` (3x4 projections of the rectified cameras), ``R0_rect``
(3x3) and ``Tr_velo_to_cam`` (3x4), one ``KEY: v v v ...`` line each (``Tr_imu_to_velo`` is
read and not kept). The transforms are OpenPCDet's ``calibration_kitti.Calibration`` and
``box_utils`` ones, in float64 where OpenPCDet casts the matrices to float32 (positions then
differ by ~1e-6 m):

* camera -> LiDAR (``boxes3d_kitti_camera_to_lidar``): centre = inv(R0 Tr) [x y z 1] with the
  height added to z (the label's location is the bottom centre), size ``(l, w, h)``,
  yaw = -(ry + pi / 2);
* LiDAR -> camera (``boxes3d_lidar_to_kitti_camera``): the inverse;
* the 2D box of a 3D box (``boxes3d_kitti_camera_to_imageboxes``): the 8 corners through P2,
  divided by the rectified depth, the extent clipped to the image;
* alpha of a LiDAR box (``generate_prediction_dicts``): ``-arctan2(-y, x) + ry``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fpeval.errors import InputError

KEYS = {"P2": (3, 4), "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4)}


@dataclass(frozen=True)
class Calib:
    """One frame's calibration: ``P2`` (3, 4), ``R0_rect`` (3, 3), ``Tr_velo_to_cam`` (3, 4) float64."""

    P2: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray

    def rect_from_lidar(self) -> np.ndarray:
        """(4, 4) LiDAR -> rectified camera: R0_rect (extended) @ Tr_velo_to_cam (extended)."""
        r0 = np.eye(4)
        r0[:3, :3] = self.R0_rect
        tr = np.eye(4)
        tr[:3, :4] = self.Tr_velo_to_cam
        return r0 @ tr


def parse_calib(path: str | Path) -> Calib:
    """A calib file; ``InputError`` naming the file, key and line for a bad one."""
    p = str(path)
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise InputError(p, f"cannot read ({exc.strerror or exc})") from None
    found: dict[str, np.ndarray] = {}
    for line_no, line in enumerate(text.splitlines()):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        key = key.strip()
        if key == "R_rect":  # the raw-data naming of some files
            key = "R0_rect"
        if not sep:
            raise InputError(p, f"expected 'KEY: numbers', got {line[:40]!r}", row=line_no)
        if key not in KEYS:
            continue
        try:
            values = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise InputError(p, "not a list of numbers", field=key, row=line_no) from None
        shape = KEYS[key]
        if values.size != shape[0] * shape[1] or not np.isfinite(values).all():
            raise InputError(p, f"expected {shape[0] * shape[1]} finite numbers, got {values.size}", field=key, row=line_no)
        found[key] = values.reshape(shape)
    for key in KEYS:
        if key not in found:
            raise InputError(p, "missing", field=key)
    return Calib(found["P2"], found["R0_rect"], found["Tr_velo_to_cam"])


def _hom(pts: np.ndarray) -> np.ndarray:
    return np.concatenate([pts, np.ones((len(pts), 1))], axis=1)


def camera_to_lidar(location: np.ndarray, dims_hwl: np.ndarray, rotation_y: np.ndarray,
                    calib: Calib) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(center (N, 3), size (N, 3) [l, w, h], yaw (N,))`` in the LiDAR frame of label boxes."""
    inv = np.linalg.inv(calib.rect_from_lidar())
    center = (_hom(location) @ inv.T)[:, :3]
    h, w, length = dims_hwl[:, 0], dims_hwl[:, 1], dims_hwl[:, 2]
    center[:, 2] += h / 2
    return center, np.stack([length, w, h], axis=1), -(rotation_y + np.pi / 2)


def lidar_to_camera(center: np.ndarray, size_lwh: np.ndarray, yaw: np.ndarray,
                    calib: Calib) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(location (N, 3) bottom centre, dimensions (N, 3) [h, w, l], rotation_y (N,))``."""
    bottom = center.copy()
    bottom[:, 2] -= size_lwh[:, 2] / 2
    loc = (_hom(bottom) @ calib.rect_from_lidar().T)[:, :3]
    dims = np.stack([size_lwh[:, 2], size_lwh[:, 1], size_lwh[:, 0]], axis=1)
    return loc, dims, -yaw - np.pi / 2


def image_boxes(location: np.ndarray, dims_hwl: np.ndarray, rotation_y: np.ndarray, calib: Calib,
                image_shape_hw: tuple[int, int] | None) -> np.ndarray:
    """(N, 4) ``[x1, y1, x2, y2]``: the projected corners' extent, clipped to the image."""
    n = len(location)
    if n == 0:
        return np.zeros((0, 4))
    h, w, length = dims_hwl[:, 0], dims_hwl[:, 1], dims_hwl[:, 2]
    xc = np.stack([length / 2, length / 2, -length / 2, -length / 2] * 2, axis=1)
    zc = np.stack([w / 2, -w / 2, -w / 2, w / 2] * 2, axis=1)
    yc = np.concatenate([np.zeros((n, 4)), -np.repeat(h[:, None], 4, axis=1)], axis=1)
    c, s = np.cos(rotation_y)[:, None], np.sin(rotation_y)[:, None]
    # corners @ R with R = [[c, 0, -s], [0, 1, 0], [s, 0, c]] (row vectors), as OpenPCDet
    x = xc * c + zc * s + location[:, 0:1]
    y = yc + location[:, 1:2]
    z = -xc * s + zc * c + location[:, 2:3]
    pts = np.stack([x, y, z], axis=2).reshape(-1, 3)
    proj = _hom(pts) @ calib.P2.T
    uv = (proj[:, :2] / pts[:, 2:3]).reshape(n, 8, 2)
    out = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
    if image_shape_hw is not None:
        hh, ww = image_shape_hw
        out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0, ww - 1)
        out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0, hh - 1)
    return out


def lidar_alpha(center: np.ndarray, rotation_y: np.ndarray) -> np.ndarray:
    """(N,) alpha of LiDAR boxes as OpenPCDet writes it: ``-arctan2(-y, x) + ry``."""
    return -np.arctan2(-center[:, 1], center[:, 0]) + rotation_y


def calib_of_frame(frames: dict[str, np.ndarray], row: int) -> Calib | None:
    """The calibration stored in a dataset's frame columns (None when absent / NaN)."""
    if "kitti_P2" not in frames:
        return None
    calib = Calib(frames["kitti_P2"][row], frames["kitti_R0_rect"][row], frames["kitti_Tr_velo_to_cam"][row])
    if not (np.isfinite(calib.P2).all() and np.isfinite(calib.R0_rect).all() and np.isfinite(calib.Tr_velo_to_cam).all()):
        return None
    return calib
