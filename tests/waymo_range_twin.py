"""Plain NumPy twin of the range-image kernel (tests only): the official formulas, whole images.

``range_image_utils.compute_range_image_polar`` / ``compute_range_image_cartesian`` step by
step, as array expressions over the full [H, W] image in float64 (einsum like the official
code), then the pixels with range > 0 in row-major order.
"""

from __future__ import annotations

import numpy as np


def rotation_rpy(roll, pitch, yaw):
    """(..., 3, 3) Rz(yaw) @ Ry(pitch) @ Rx(roll) as explicit matrix products."""
    one, zero = np.ones_like(roll), np.zeros_like(roll)
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rx = np.stack([np.stack([one, zero, zero], -1), np.stack([zero, cr, -sr], -1), np.stack([zero, sr, cr], -1)], -2)
    ry = np.stack([np.stack([cp, zero, sp], -1), np.stack([zero, one, zero], -1), np.stack([-sp, zero, cp], -1)], -2)
    rz = np.stack([np.stack([cy, -sy, zero], -1), np.stack([sy, cy, zero], -1), np.stack([zero, zero, one], -1)], -2)
    return rz @ (ry @ rx)


def range_image_points_twin(image, extrinsic, inclination, pixel_pose=None, frame_pose=None, features=(1, 2)):
    image = np.asarray(image, dtype=np.float64)
    h, w = image.shape[:2]
    ext = np.asarray(extrinsic, dtype=np.float64)
    az_correction = np.arctan2(ext[1, 0], ext[0, 0])
    ratios = (np.arange(w, 0, -1, dtype=np.float64) - 0.5) / w
    azimuth = np.broadcast_to((ratios * 2.0 - 1.0) * np.pi - az_correction, (h, w))
    incl = np.broadcast_to(np.asarray(inclination, dtype=np.float64)[:, None], (h, w))
    r = image[..., 0]
    pts = np.stack([np.cos(azimuth) * np.cos(incl) * r, np.sin(azimuth) * np.cos(incl) * r, np.sin(incl) * r], -1)
    pts = np.einsum("kr,ijr->ijk", ext[:3, :3], pts) + ext[:3, 3]
    if pixel_pose is not None:
        pp = np.asarray(pixel_pose, dtype=np.float64)
        rot = rotation_rpy(pp[..., 0], pp[..., 1], pp[..., 2])
        pts = np.einsum("hwij,hwj->hwi", rot, pts) + pp[..., 3:]
        w2v = np.linalg.inv(np.asarray(frame_pose, dtype=np.float64))
        pts = np.einsum("ij,hwj->hwi", w2v[:3, :3], pts) + w2v[:3, 3]
    mask = r > 0
    return pts[mask].astype(np.float32), image[mask][:, list(features)].astype(np.float32)
