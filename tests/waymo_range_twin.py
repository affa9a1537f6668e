"""Plain NumPy twin of the range-image kernel (tests only): the official float32 steps, whole images.

``range_image_utils.compute_range_image_polar`` / ``compute_range_image_cartesian`` (and
``transform_utils.get_rotation_matrix``, ``tf.linalg.inv``) step by step, as array expressions
over the full [H, W] image in float32, in the order TensorFlow 2.13's CPU kernels round them:

* ``tf.sin`` / ``tf.cos``: Eigen's vectorized ``psincos_float`` (no FMA), ported below;
* ``tf.atan2`` of a scalar: libm ``atan2f`` (called through ctypes);
* ``tf.matmul`` of the batched [H, W, 3, 3] rotations and the per-pixel pose ``einsum``:
  ``(a0 b0 + a1 b1) + a2 b2``, each step rounded;
* the ``einsum`` of one shared 3x3 with every pixel (extrinsic, world -> vehicle): the third
  term fused, ``fma(a2, b2, a0 b0 + a1 b1)``;
* with ``fused`` (TensorFlow on a CPU with AVX-512): every product term fused,
  ``fma(a2, b2, fma(a1, b1, a0 b0))``;
* ``tf.linalg.inv`` of the float32 frame pose: Eigen's ``PartialPivLU`` then the unit-lower
  and upper solves (multiplying by the reciprocal of the pivot).

Then the pixels with range > 0 in row-major order. Used only to check the numba kernel and
small enough to be read next to the official code; it needs nothing but NumPy (and libm).
"""

from __future__ import annotations

import ctypes
import ctypes.util

import numpy as np

f32 = np.float32


def fma32(a, b, c):
    """float32 fused multiply-add (a * b is exact in float64)."""
    return (np.asarray(a, np.float64) * np.asarray(b, np.float64) + np.asarray(c, np.float64)).astype(f32)


def sincos_f32(x, sine):
    """Eigen ``psincos_float`` without FMA (|x| < 18838; Waymo angles are within a few pi)."""
    x_in = np.asarray(x, dtype=f32)
    ax = np.abs(x_in)
    y = ax * f32(0.636619746685028076171875)
    y_round = y + f32(12582912)
    y_int = y_round.view(np.int32)
    y = y_round - f32(12582912)
    for c in (-1.5703125, -0.000483989715576171875, 1.62865035235881805419921875e-07,
              5.5644315544167710640977020375430583953857421875e-11):
        ax = y * f32(c) + ax
    if sine:
        sign = (x_in.view(np.int32) ^ (y_int << 30)) & np.int32(-0x80000000)
    else:
        sign = ((y_int + 1) << 30) & np.int32(-0x80000000)
    x2 = ax * ax
    p_cos = np.full_like(x2, f32(2.4372266125283204019069671630859375e-05))
    for c in (-0.00138865201734006404876708984375, 0.041666619479656219482421875, -0.5, 1.0):
        p_cos = p_cos * x2 + f32(c)
    p_sin = np.full_like(x2, f32(-0.0001959234114083702898469196984621021329076029360294342041015625))
    for c in (0.0083326873655616851693794799871284340042620897293090820312500000,
              -0.1666666203982298255503735617821803316473960876464843750000000000):
        p_sin = p_sin * x2 + f32(c)
    p_sin = (p_sin * x2) * ax + ax
    first = (y_int & 1) == 0
    out = np.where(first, p_sin, p_cos) if sine else np.where(first, p_cos, p_sin)
    return (out.view(np.int32) ^ sign).view(f32)


def atan2f(y, x):
    """libm's float32 atan2 of two scalars."""
    libm = ctypes.CDLL(ctypes.util.find_library("m"))
    libm.atan2f.restype = ctypes.c_float
    libm.atan2f.argtypes = [ctypes.c_float, ctypes.c_float]
    return f32(libm.atan2f(float(y), float(x)))


def dot3(a, b, fused, shared):
    """sum_k a[k] b[k] of three float32 terms as TensorFlow rounds it (see the module docstring)."""
    if fused:
        return fma32(a[2], b[2], fma32(a[1], b[1], a[0] * b[0]))
    if shared:
        return fma32(a[2], b[2], a[0] * b[0] + a[1] * b[1])
    return (a[0] * b[0] + a[1] * b[1]) + a[2] * b[2]


def matmul3_seq(a, b, fused=False):
    """(..., 3, 3) @ (..., 3, 3) in float32, each output ``(a0 b0 + a1 b1) + a2 b2`` (or fused)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=f32)
    for i in range(3):
        for j in range(3):
            out[..., i, j] = dot3([a[..., i, k] for k in range(3)], [b[..., k, j] for k in range(3)], fused, False)
    return out


def rotation_rpy(roll, pitch, yaw, fused=False):
    """(..., 3, 3) float32 Rz(yaw) @ (Ry(pitch) @ Rx(roll)) as get_rotation_matrix multiplies them."""
    one, zero = np.ones_like(roll), np.zeros_like(roll)
    cr, sr, cp, sp, cy, sy = (sincos_f32(roll, False), sincos_f32(roll, True), sincos_f32(pitch, False),
                              sincos_f32(pitch, True), sincos_f32(yaw, False), sincos_f32(yaw, True))
    rx = np.stack([np.stack([one, zero, zero], -1), np.stack([zero, cr, -sr], -1), np.stack([zero, sr, cr], -1)], -2)
    ry = np.stack([np.stack([cp, zero, sp], -1), np.stack([zero, one, zero], -1), np.stack([-sp, zero, cp], -1)], -2)
    rz = np.stack([np.stack([cy, -sy, zero], -1), np.stack([sy, cy, zero], -1), np.stack([zero, zero, one], -1)], -2)
    return matmul3_seq(rz, matmul3_seq(ry, rx, fused), fused)


def inv4_f32(m):
    """Eigen PartialPivLU(m).inverse() of a float32 4x4, as tf.linalg.inv computes it."""
    lu = np.array(m, dtype=f32)
    perm = list(range(4))
    for k in range(4):
        piv = k + int(np.argmax(np.abs(lu[k:, k])))
        if lu[piv, k] != 0:
            if piv != k:
                lu[[k, piv]] = lu[[piv, k]]
                perm[k], perm[piv] = perm[piv], perm[k]
            lu[k + 1:, k] = lu[k + 1:, k] / lu[k, k]
        lu[k + 1:, k + 1:] = lu[k + 1:, k + 1:] - lu[k + 1:, k:k + 1] * lu[k:k + 1, k + 1:]
    x = np.eye(4, dtype=f32)[perm]
    for j in range(4):
        for i in range(j):
            x[j] = x[j] - x[i] * lu[j, i]
    for j in range(3, -1, -1):
        for i in range(j + 1, 4):
            x[j] = x[j] - x[i] * lu[j, i]
        x[j] = x[j] * (f32(1) / lu[j, j])
    return x


def shared_transform(m, pts, fused=False):
    """``einsum('bkr,bijr->bijk', m[:3, :3], pts) + m[:3, 3]`` in float32, TF's rounding."""
    out = [dot3(m[k, :3], [pts[..., r] for r in range(3)], fused, True) + m[k, 3] for k in range(3)]
    return np.stack(out, -1)


def inclination_f32(calib_inclinations, lo, hi, height):
    """The official per-row inclinations (float32, reversed): the list, or uniform over [lo, hi]."""
    if len(calib_inclinations):
        incl = np.asarray(calib_inclinations, dtype=np.float64).astype(f32)
    else:
        lo32, hi32 = f32(lo), f32(hi)
        incl = (f32(0.5) + np.arange(height).astype(f32)) / f32(height) * (hi32 - lo32) + lo32
    return incl[::-1].copy()


def range_image_points_twin(image, extrinsic, inclination, pixel_pose=None, frame_pose=None, features=(1, 2), fused=False):
    image = np.asarray(image, dtype=f32)
    h, w = image.shape[:2]
    ext = np.asarray(extrinsic, dtype=np.float64).astype(f32)
    az_correction = atan2f(ext[1, 0], ext[0, 0])
    ratios = (np.arange(w, 0, -1).astype(f32) - f32(0.5)) / f32(w)
    azimuth = (ratios * f32(2) - f32(1)) * f32(np.pi) - az_correction
    incl = np.asarray(inclination).astype(f32)
    r = image[..., 0]
    cos_az, sin_az = sincos_f32(azimuth, False)[None, :], sincos_f32(azimuth, True)[None, :]
    cos_in, sin_in = sincos_f32(incl, False)[:, None], sincos_f32(incl, True)[:, None]
    pts = np.stack([cos_az * cos_in * r, sin_az * cos_in * r, np.broadcast_to(sin_in * r, (h, w))], -1)
    pts = shared_transform(ext, pts, fused)
    if pixel_pose is not None:
        pp = np.asarray(pixel_pose, dtype=f32)
        rot = rotation_rpy(pp[..., 0], pp[..., 1], pp[..., 2], fused)
        pts = np.stack([dot3([rot[..., i, k] for k in range(3)], [pts[..., k] for k in range(3)], fused, False)
                        for i in range(3)], -1) + pp[..., 3:]
        pts = shared_transform(inv4_f32(np.asarray(frame_pose, dtype=np.float64).astype(f32)), pts, fused)
    mask = r > 0
    return pts[mask], image[mask][:, list(features)].astype(f32)
