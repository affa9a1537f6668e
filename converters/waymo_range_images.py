"""Waymo v1 range images -> LiDAR points, without TensorFlow (and without protobuf).

What the official pipeline does (``waymo_open_dataset.utils.frame_utils`` /
``range_image_utils.extract_point_cloud_from_range_image``, and Det3D / CenterPoint's
``det3d/datasets/waymo/waymo_decoder.py`` ``extract_points``, which FastPillars uses), and what
is done here:

* every laser of the frame, sorted by name, paired with its calibration (sorted by name);
* both returns (``ri_return1``, ``ri_return2``); each range image is a zlib-compressed
  serialized ``MatrixFloat`` of shape [H, W, 4]: range, intensity, elongation, is-in-NLZ;
* points are the pixels with range > 0, in row-major order (``tf.where``);
* beam inclinations: the calibration's ``beam_inclinations``, or, when absent, ``height``
  values spread uniformly over [min, max] (``(0.5 + i) / H * (max - min) + min``); then reversed
  (row 0 is the highest beam);
* azimuth of column ``w``: ``((W - w - 0.5) / W * 2 - 1) * pi - atan2(E[1, 0], E[0, 0])``;
* ``p = E @ [r cos(az) cos(inc), r sin(az) cos(inc), r sin(inc), 1]`` (E: the extrinsic, laser
  -> vehicle);
* TOP laser only: each pixel's own pose (``range_image_top_pose``: a MatrixFloat [H, W, 6] of
  roll, pitch, yaw, x, y, z; R = Rz(yaw) Ry(pitch) Rx(roll)) moves the point to the world, and
  the inverse of the frame pose brings it back to the vehicle frame of the frame's timestamp;
* features: intensity and elongation (channels 1, 2); the NLZ channel is dropped.

The official code computes in float32 (TensorFlow's default ``dtype``), and so does this module,
rounding as TensorFlow 2.13's CPU kernels do (Eigen's float32 sin / cos, the same product and
sum order, ``tf.linalg.inv`` as Eigen's LU; see "geometry" below; the products' rounding depends
on the CPU, :data:`FUSED_PRODUCTS`), and returns float32 (as
Det3D's ``points_xyz`` / ``points_feature`` are). The oracle test measures 0 m (bit for bit) to
the official float32 output at vehicle-scale and km-scale poses; the official float32 output is
itself ~4e-5 m (vehicle scale) to ~1e-3 m (km-scale translations: float32 spacing at 4 km is
5e-4 m) from the official code run with ``dtype=tf.float64``.

The frame is read with a small protobuf wire walker: only ``context.name``,
``context.laser_calibrations``, ``timestamp_micros``, ``pose`` and ``lasers`` are looked at;
camera images, labels and the rest are stepped over by their length.
"""

from __future__ import annotations

import math
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

from fpeval.converters.protobuf_wire import WireError, varint
from fpeval.det3d_boxes import det3d_waymo_points
from fpeval.errors import InputError

LASER_NAMES = {0: "UNKNOWN", 1: "TOP", 2: "FRONT", 3: "SIDE_LEFT", 4: "SIDE_RIGHT", 5: "REAR"}
LASER_TOP = 1
RANGE_IMAGE_CHANNELS = 4  # range, intensity, elongation, is_in_nlz
TOP_POSE_CHANNELS = 6  # roll, pitch, yaw, x, y, z

# dataset.proto field numbers (official; see the module docstring of waymo_protos)
_FRAME_CONTEXT, _FRAME_TIMESTAMP, _FRAME_POSE, _FRAME_LASERS = 1, 2, 3, 5
_CONTEXT_NAME, _CONTEXT_LASER_CALIBRATIONS = 1, 3
_CALIB_NAME, _CALIB_INCLINATIONS, _CALIB_INCL_MIN, _CALIB_INCL_MAX, _CALIB_EXTRINSIC = 1, 2, 3, 4, 5
_LASER_NAME, _LASER_RETURN1, _LASER_RETURN2 = 1, 2, 3
_RI_RANGE_IMAGE_COMPRESSED, _RI_POSE_COMPRESSED = 2, 4
_MATRIX_DATA, _MATRIX_SHAPE = 1, 2
_SHAPE_DIMS = 1
_TRANSFORM = 1


_varint = varint


def _fields(buf: memoryview, pos: int = 0, end: int | None = None):
    """Yield ``(field, wire, value)``: value is an int (varint), a memoryview (length-delimited,
    fixed64, fixed32)."""
    end = len(buf) if end is None else end
    while pos < end:
        tag, pos = _varint(buf, pos, end)
        number, wire = tag >> 3, tag & 7
        if number == 0:
            raise WireError("field number 0")
        if wire == 0:
            value, pos = _varint(buf, pos, end)
            yield number, wire, value
            continue
        if wire == 2:
            length, pos = _varint(buf, pos, end)
            stop = pos + length
        elif wire == 1:
            stop = pos + 8
        elif wire == 5:
            stop = pos + 4
        else:
            raise WireError(f"invalid wire type {wire} (field {number})")
        if stop > end:
            raise WireError(f"field {number} runs past the end of its message")
        yield number, wire, buf[pos:stop]
        pos = stop


def _doubles(chunks: list[tuple[int, memoryview]]) -> np.ndarray:
    """A repeated double from its occurrences (packed or not)."""
    parts = [np.frombuffer(v, dtype="<f8") if w in (1, 2) else None for w, v in chunks]
    if any(p is None for p in parts) or any(w == 2 and len(v) % 8 for w, v in chunks):
        raise WireError("a repeated double has the wrong wire type or length")
    return np.concatenate(parts).astype(np.float64) if parts else np.zeros(0)


def _int32s(chunks: list[tuple[int, object]]) -> list[int]:
    out: list[int] = []
    for w, v in chunks:
        if w == 0:
            values = [int(v)]  # type: ignore[call-overload]
        elif w == 2:
            mv = v if isinstance(v, memoryview) else memoryview(bytes(v))  # type: ignore[arg-type]
            values = []
            pos = 0
            while pos < len(mv):
                x, pos = _varint(mv, pos, len(mv))
                values.append(x)
        else:
            raise WireError("a repeated int32 has the wrong wire type")
        out.extend(x - (1 << 64) if x >= 1 << 63 else x for x in values)
    return out


def parse_matrix(raw: bytes | memoryview, dtype: str = "<f4") -> np.ndarray:
    """A serialized ``MatrixFloat`` (``dtype="<f4"``) or ``MatrixInt32`` (``"<i4"``) -> array of
    its ``shape.dims``. Raises WireError if the data does not fill the shape."""
    buf = memoryview(raw)
    chunks: list[np.ndarray] = []
    dims: list[int] = []
    size = 4
    for number, wire, value in _fields(buf):
        if number == _MATRIX_DATA:
            if dtype == "<f4":
                if wire == 2:
                    if len(value) % size:  # type: ignore[arg-type]
                        raise WireError("packed float data is not a whole number of floats")
                    chunks.append(np.frombuffer(value, dtype="<f4"))  # type: ignore[arg-type]
                elif wire == 5:
                    chunks.append(np.frombuffer(value, dtype="<f4"))  # type: ignore[arg-type]
                else:
                    raise WireError(f"MatrixFloat.data has wire type {wire}")
            else:
                ints = _int32s([(wire, value)])
                chunks.append(np.array(ints, dtype=np.int64).astype(np.int32))
        elif number == _MATRIX_SHAPE:
            if wire != 2:
                raise WireError("MatrixFloat.shape is not a message")
            dim_chunks = [(w, v) for n, w, v in _fields(value) if n == _SHAPE_DIMS]  # type: ignore[arg-type]
            dims.extend(_int32s(dim_chunks))  # a repeated message field: merged
    data = np.concatenate(chunks) if len(chunks) != 1 else chunks[0]
    if not dims or any(d < 0 for d in dims):
        raise WireError(f"matrix shape {dims} is not a valid shape")
    expected = int(np.prod(dims))
    if data.size != expected:
        raise WireError(f"matrix holds {data.size} values but its shape {dims} needs {expected}")
    return data.reshape(dims)


# ---- frame -------------------------------------------------------------------------------------
@dataclass
class Calibration:
    """A ``LaserCalibration``: beam inclinations (as given, may be empty), min / max, extrinsic."""

    name: int
    beam_inclinations: np.ndarray
    inclination_min: float = 0.0
    inclination_max: float = 0.0
    extrinsic: np.ndarray = field(default_factory=lambda: np.zeros((4, 4)))


@dataclass
class LaserData:
    """A ``Laser``: per return (1, 2), the compressed range image and (TOP) the compressed pose."""

    name: int
    range_image: list[bytes | None] = field(default_factory=lambda: [None, None])
    pose: list[bytes | None] = field(default_factory=lambda: [None, None])


@dataclass
class FrameLidar:
    """The lidar part of a ``Frame``."""

    context_name: str
    timestamp_micros: int
    pose: np.ndarray
    calibrations: list[Calibration]
    lasers: list[LaserData]

    @property
    def frame_id(self) -> str:
        return f"{self.context_name}_{self.timestamp_micros}"


def _transform(value: memoryview) -> np.ndarray:
    vals = _doubles([(w, v) for n, w, v in _fields(value) if n == _TRANSFORM])  # type: ignore[misc]
    if vals.size == 0:
        return np.zeros((4, 4))  # unset: the official reshape would fail; caught by the caller
    if vals.size != 16:
        raise WireError(f"a Transform has {vals.size} values, expected 16")
    return vals.reshape(4, 4)


def _calibration(value: memoryview) -> Calibration:
    name = 0
    incl: list[tuple[int, memoryview]] = []
    cal = Calibration(0, np.zeros(0))
    ext = None
    for n, w, v in _fields(value):
        if n == _CALIB_NAME and w == 0:
            name = int(v)  # type: ignore[call-overload]
        elif n == _CALIB_INCLINATIONS:
            incl.append((w, v))  # type: ignore[arg-type]
        elif n in (_CALIB_INCL_MIN, _CALIB_INCL_MAX) and w == 1:
            x = struct.unpack("<d", v)[0]  # type: ignore[arg-type]
            if n == _CALIB_INCL_MIN:
                cal.inclination_min = x
            else:
                cal.inclination_max = x
        elif n == _CALIB_EXTRINSIC and w == 2:
            ext = _transform(v)  # type: ignore[arg-type]
    cal.name = name
    cal.beam_inclinations = _doubles(incl)
    if ext is not None:
        cal.extrinsic = ext
    return cal


def _range_image(value: memoryview) -> tuple[bytes | None, bytes | None]:
    ri = pose = None
    for n, w, v in _fields(value):
        if w != 2:
            continue
        if n == _RI_RANGE_IMAGE_COMPRESSED:
            ri = bytes(v)  # type: ignore[arg-type]
        elif n == _RI_POSE_COMPRESSED:
            pose = bytes(v)  # type: ignore[arg-type]
    return ri, pose


def _laser(value: memoryview) -> LaserData:
    laser = LaserData(0)
    for n, w, v in _fields(value):
        if n == _LASER_NAME and w == 0:
            laser.name = int(v)  # type: ignore[call-overload]
        elif n in (_LASER_RETURN1, _LASER_RETURN2) and w == 2:
            k = n - _LASER_RETURN1
            laser.range_image[k], laser.pose[k] = _range_image(v)  # type: ignore[arg-type]
    return laser


def parse_frame_lidar(data: bytes | memoryview) -> FrameLidar:
    """The lidar fields of a serialized ``Frame`` (WireError on malformed bytes)."""
    buf = memoryview(data)
    name = ""
    ts = 0
    pose = np.zeros((4, 4))
    calibs: list[Calibration] = []
    lasers: list[LaserData] = []
    for n, w, v in _fields(buf):
        if n == _FRAME_CONTEXT and w == 2:
            for cn, cw, cv in _fields(v):  # type: ignore[arg-type]
                if cn == _CONTEXT_NAME and cw == 2:
                    try:
                        name = bytes(cv).decode("utf-8")  # type: ignore[arg-type]
                    except UnicodeDecodeError:
                        raise WireError("context.name is not valid UTF-8") from None
                elif cn == _CONTEXT_LASER_CALIBRATIONS and cw == 2:
                    calibs.append(_calibration(cv))  # type: ignore[arg-type]
        elif n == _FRAME_TIMESTAMP and w == 0:
            ts = int(v)  # type: ignore[call-overload]
            ts = ts - (1 << 64) if ts >= 1 << 63 else ts
        elif n == _FRAME_POSE and w == 2:
            pose = _transform(v)  # type: ignore[arg-type]
        elif n == _FRAME_LASERS and w == 2:
            lasers.append(_laser(v))  # type: ignore[arg-type]
    return FrameLidar(name, ts, pose, calibs, lasers)


# ---- geometry ------------------------------------------------------------------------------------
# The official code computes in float32 (TensorFlow's default ``dtype``); so does this module, step
# by step in the order TensorFlow 2.13's CPU kernels round (see tests/waymo_range_twin.py, which
# spells the steps out and is checked against it bit for bit). With km-scale pose translations
# the world coordinates of the TOP laser's per-pixel-pose path are float32 (spacing 5e-4 m at
# 4 km): matching the official output to 1e-4 m needs the same roundings, not a closer value.
_F = np.float32


def _tensorflow_fuses_products() -> bool:
    """Whether TensorFlow's CPU matrix products (``tf.einsum``, ``tf.matmul``) fuse every term
    on this machine: ``fma(a2, b2, fma(a1, b1, a0 b0))``.

    Measured against TensorFlow 2.13.1 (the oracle venv) on two x86-64 machines: on a CPU with
    AVX-512 every 3-term product of the official code is a chain of fused multiply-adds; on one
    without, the shared 3x3 products fuse only the last term, ``fma(a2, b2, a0 b0 + a1 b1)``, and
    the per-pixel ones fuse none, ``(a0 b0 + a1 b1) + a2 b2`` (TensorFlow's matrix kernels pick
    their code by the CPU at run time). ``FPEVAL_TF_PRODUCTS=fused|split`` overrides the choice,
    e.g. to reproduce points decoded by TensorFlow on another machine.
    """
    forced = os.environ.get("FPEVAL_TF_PRODUCTS", "").strip().lower()
    if forced in ("fused", "split"):
        return forced == "fused"
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as features
    except ImportError:  # numpy < 2
        try:
            from numpy.core._multiarray_umath import __cpu_features__ as features
        except ImportError:
            return False
    return bool(features.get("AVX512_SKX", False))


#: TensorFlow's product rounding on this machine (see :func:`_tensorflow_fuses_products`).
FUSED_PRODUCTS: bool = _tensorflow_fuses_products()
_SIN_COS_COEFFS = (-1.5703125, -0.000483989715576171875, 1.62865035235881805419921875e-07,
                   5.5644315544167710640977020375430583953857421875e-11)


def sincos_f32(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sin, cos) of float32 ``x`` as ``tf.sin`` / ``tf.cos`` give them on CPU: Eigen's vectorized
    ``psincos_float`` (without FMA); valid for |x| < 18838 (angles here are within a few pi)."""
    x_in = np.asarray(x, dtype=_F)
    ax = np.abs(x_in)
    y_round = ax * _F(0.636619746685028076171875) + _F(12582912)
    y_int = y_round.view(np.int32)
    y = y_round - _F(12582912)
    for c in _SIN_COS_COEFFS:
        ax = y * _F(c) + ax
    x2 = ax * ax
    p_cos = np.full_like(x2, _F(2.4372266125283204019069671630859375e-05))
    for c in (-0.00138865201734006404876708984375, 0.041666619479656219482421875, -0.5, 1.0):
        p_cos = p_cos * x2 + _F(c)
    p_sin = np.full_like(x2, _F(-0.0001959234114083702898469196984621021329076029360294342041015625))
    for c in (0.0083326873655616851693794799871284340042620897293090820312500000,
              -0.1666666203982298255503735617821803316473960876464843750000000000):
        p_sin = p_sin * x2 + _F(c)
    p_sin = (p_sin * x2) * ax + ax
    first = (y_int & 1) == 0
    sign_s = (x_in.view(np.int32) ^ (y_int << 30)) & np.int32(-0x80000000)
    sign_c = ((y_int + 1) << 30) & np.int32(-0x80000000)
    sin = (np.where(first, p_sin, p_cos).view(np.int32) ^ sign_s).view(_F)
    cos = (np.where(first, p_cos, p_sin).view(np.int32) ^ sign_c).view(_F)
    return sin, cos


def inverse_f32(m: np.ndarray) -> np.ndarray:
    """``tf.linalg.inv`` of a float32 4x4: Eigen's PartialPivLU, then the unit-lower and upper
    solves of the permuted identity (scaling by the pivot's reciprocal)."""
    lu = np.array(m, dtype=_F)
    n = lu.shape[0]
    perm = list(range(n))
    for k in range(n):
        piv = k + int(np.argmax(np.abs(lu[k:, k])))
        if lu[piv, k] != 0:
            if piv != k:
                lu[[k, piv]] = lu[[piv, k]]
                perm[k], perm[piv] = perm[piv], perm[k]
            lu[k + 1:, k] = lu[k + 1:, k] / lu[k, k]
        lu[k + 1:, k + 1:] = lu[k + 1:, k + 1:] - lu[k + 1:, k:k + 1] * lu[k:k + 1, k + 1:]
    x = np.eye(n, dtype=_F)[perm]
    for j in range(n):
        for i in range(j):
            x[j] = x[j] - x[i] * lu[j, i]
    for j in range(n - 1, -1, -1):
        for i in range(j + 1, n):
            x[j] = x[j] - x[i] * lu[j, i]
        x[j] = x[j] * (_F(1) / lu[j, j])
    return x


def beam_inclinations(calib: Calibration, height: int) -> np.ndarray:
    """(H,) float32 inclination of each range-image ROW (row 0 = the highest beam), as the
    official code builds it: the calibration's values as float32 (``tf.constant``), or
    ``compute_inclination`` in float32 over [min, max] when it has none; then reversed."""
    if calib.beam_inclinations.size:
        incl = calib.beam_inclinations.astype(_F)
    else:
        lo, hi = _F(calib.inclination_min), _F(calib.inclination_max)
        incl = (_F(0.5) + np.arange(height).astype(_F)) / _F(height) * (hi - lo) + lo
    return np.ascontiguousarray(incl[::-1], dtype=_F)


@njit(cache=True)
def _atan2f(y, x):  # pragma: no cover - numba
    """libm ``atan2f`` of two float32 (numba calls the C library's float32 function)."""
    return math.atan2(np.float32(y), np.float32(x))


def azimuths(extrinsic: np.ndarray, width: int) -> np.ndarray:
    """(W,) float32 azimuth of each range-image column, in the laser frame (float32 steps)."""
    ext = np.asarray(extrinsic, dtype=np.float64).astype(_F)
    # a scalar tf.atan2 is libm's atan2f; NumPy's float32 arctan2 is its own SIMD code since 2.x
    # on some CPUs and differs from atan2f in the last bit for ~1/3 of inputs (measured)
    correction = _F(_atan2f(ext[1, 0], ext[0, 0]))
    ratios = (np.arange(width, 0, -1).astype(_F) - _F(0.5)) / _F(width)
    return (ratios * _F(2) - _F(1)) * _F(np.pi) - correction


@njit(cache=True)
def _fma32(a, b, c):  # pragma: no cover - numba
    """float32 fused multiply-add (the float64 product of two float32 is exact)."""
    return np.float32(np.float64(a) * np.float64(b) + np.float64(c))


@njit(cache=True)
def _shared_dot3(m0, p0, m1, p1, m2, p2, fused):  # pragma: no cover - numba
    """One row of a shared 3x3 times a point, as ``tf.einsum`` rounds it (see FUSED_PRODUCTS)."""
    if fused:
        return _fma32(m2, p2, _fma32(m1, p1, m0 * p0))
    return _fma32(m2, p2, m0 * p0 + m1 * p1)


@njit(cache=True)
def _pixel_dot3(a0, b0, a1, b1, a2, b2, fused):  # pragma: no cover - numba
    """A 3-term product of per-pixel matrices (batched ``tf.matmul`` / ``einsum``), TF's rounding."""
    if fused:
        return _fma32(a2, b2, _fma32(a1, b1, a0 * b0))
    return (a0 * b0 + a1 * b1) + a2 * b2


@njit(cache=True)
def _points_kernel(image, sin_in, cos_in, sin_az, cos_az, ext, pose_sc, pixel_pose, w2v, use_pose, features, fused, xyz, feat):  # pragma: no cover - numba
    """Pixels with range > 0 -> ``xyz[k]`` (vehicle frame) and ``feat[k] = image[h, w, features]``;
    returns the count k. Everything float32, rounded as the official TensorFlow ops round:

    * polar -> laser frame: ``(cos_az * cos_incl) * r``, ``(sin_az * cos_incl) * r``, ``sin_incl * r``;
    * a shared 3x3 (``ext``, ``w2v``: (4, 4)) applied to every pixel (``tf.einsum``):
      ``fma(m2, p2, m0 p0 + m1 p1) + t`` (``fused``: ``fma(m2, p2, fma(m1, p1, m0 p0)) + t``);
    * TOP: ``pose_sc`` (H, W, 6) sin / cos of roll, pitch, yaw; R = Rz(yaw) @ (Ry(pitch) @ Rx(roll))
      as batched 3x3 matmuls ``(a0 b0 + a1 b1) + a2 b2``; world = ``(R0 p0 + R1 p1) + R2 p2 + t``
      (t = ``pixel_pose[h, w, 3:]``; ``fused``: every term fused); then ``w2v`` (the float32
      inverse of the frame pose).
    """
    h_n, w_n, _ = image.shape
    zero = np.float32(0.0)
    one = np.float32(1.0)
    a = np.empty((3, 3), dtype=np.float32)
    b = np.empty((3, 3), dtype=np.float32)
    c = np.empty((3, 3), dtype=np.float32)
    rot = np.empty((3, 3), dtype=np.float32)
    k = 0
    for h in range(h_n):
        ci = cos_in[h]
        si = sin_in[h]
        for w in range(w_n):
            r = image[h, w, 0]
            if not r > zero:
                continue
            px = cos_az[w] * ci * r
            py = sin_az[w] * ci * r
            pz = si * r
            x = _shared_dot3(ext[0, 0], px, ext[0, 1], py, ext[0, 2], pz, fused) + ext[0, 3]
            y = _shared_dot3(ext[1, 0], px, ext[1, 1], py, ext[1, 2], pz, fused) + ext[1, 3]
            z = _shared_dot3(ext[2, 0], px, ext[2, 1], py, ext[2, 2], pz, fused) + ext[2, 3]
            if use_pose:
                sr, cr = pose_sc[h, w, 0], pose_sc[h, w, 1]
                sp, cp = pose_sc[h, w, 2], pose_sc[h, w, 3]
                sy, cy = pose_sc[h, w, 4], pose_sc[h, w, 5]
                # get_rotation_matrix: r_yaw @ (r_pitch @ r_roll), zeros and ones included
                a[0, 0], a[0, 1], a[0, 2] = one, zero, zero
                a[1, 0], a[1, 1], a[1, 2] = zero, cr, -sr
                a[2, 0], a[2, 1], a[2, 2] = zero, sr, cr
                b[0, 0], b[0, 1], b[0, 2] = cp, zero, sp
                b[1, 0], b[1, 1], b[1, 2] = zero, one, zero
                b[2, 0], b[2, 1], b[2, 2] = -sp, zero, cp
                for i in range(3):
                    for j in range(3):
                        c[i, j] = _pixel_dot3(b[i, 0], a[0, j], b[i, 1], a[1, j], b[i, 2], a[2, j], fused)
                b[0, 0], b[0, 1], b[0, 2] = cy, -sy, zero
                b[1, 0], b[1, 1], b[1, 2] = sy, cy, zero
                b[2, 0], b[2, 1], b[2, 2] = zero, zero, one
                for i in range(3):
                    for j in range(3):
                        rot[i, j] = _pixel_dot3(b[i, 0], c[0, j], b[i, 1], c[1, j], b[i, 2], c[2, j], fused)
                gx = _pixel_dot3(rot[0, 0], x, rot[0, 1], y, rot[0, 2], z, fused) + pixel_pose[h, w, 3]
                gy = _pixel_dot3(rot[1, 0], x, rot[1, 1], y, rot[1, 2], z, fused) + pixel_pose[h, w, 4]
                gz = _pixel_dot3(rot[2, 0], x, rot[2, 1], y, rot[2, 2], z, fused) + pixel_pose[h, w, 5]
                x = _shared_dot3(w2v[0, 0], gx, w2v[0, 1], gy, w2v[0, 2], gz, fused) + w2v[0, 3]
                y = _shared_dot3(w2v[1, 0], gx, w2v[1, 1], gy, w2v[1, 2], gz, fused) + w2v[1, 3]
                z = _shared_dot3(w2v[2, 0], gx, w2v[2, 1], gy, w2v[2, 2], gz, fused) + w2v[2, 3]
            xyz[k, 0] = x
            xyz[k, 1] = y
            xyz[k, 2] = z
            for j in range(features.shape[0]):
                feat[k, j] = image[h, w, features[j]]
            k += 1
    return k


def pose_sincos(pixel_pose: np.ndarray) -> np.ndarray:
    """(H, W, 6) float32 sin, cos of roll, pitch, yaw of a per-pixel pose (as ``tf.sin`` / ``tf.cos``)."""
    s, c = sincos_f32(np.asarray(pixel_pose, dtype=_F)[..., :3])
    return np.ascontiguousarray(np.stack([s, c], -1).reshape(*s.shape[:-1], 6))


def range_image_points(image: np.ndarray, extrinsic: np.ndarray, inclination: np.ndarray,
                       pixel_pose: np.ndarray | None = None, frame_pose: np.ndarray | None = None,
                       features: tuple[int, ...] = (1, 2), pixel_pose_sincos: np.ndarray | None = None,
                       fused: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pixels with range > 0: ``xyz`` (N, 3) in the vehicle frame and their channels
    ``features`` (N, F), both float32 (computed in float32 as the official code), in row-major
    pixel order.

    ``image`` (H, W, C); ``inclination`` (H,) per row (already reversed, see
    :func:`beam_inclinations`; cast to float32); ``pixel_pose`` (H, W, 6) with ``frame_pose``
    (4, 4): the TOP laser's per-pixel pose (vehicle -> world at the pixel's time) and the frame's
    pose; ``pixel_pose_sincos``: :func:`pose_sincos` of it, when already computed (both returns
    share the pose); ``fused``: TensorFlow's product rounding to follow (default: this machine's,
    :data:`FUSED_PRODUCTS`).
    """
    image = np.ascontiguousarray(image, dtype=np.float32)
    h, w, c = image.shape
    feats = np.asarray(features, dtype=np.int64)
    if feats.size and (feats.min() < 0 or feats.max() >= c):
        raise ValueError(f"feature channels {features} outside the image's {c} channels")
    ext = np.ascontiguousarray(np.asarray(extrinsic, dtype=np.float64).astype(_F))
    use_pose = pixel_pose is not None
    if use_pose:
        if frame_pose is None:
            raise ValueError("frame_pose must be given with pixel_pose")
        pose6 = np.ascontiguousarray(pixel_pose, dtype=np.float32)
        pose_sc = pose_sincos(pose6) if pixel_pose_sincos is None else np.ascontiguousarray(pixel_pose_sincos, dtype=_F)
        if pose_sc.shape != pose6.shape:
            raise ValueError(f"pixel_pose_sincos has shape {pose_sc.shape}, expected {pose6.shape}")
        w2v = np.ascontiguousarray(inverse_f32(np.asarray(frame_pose, dtype=np.float64).astype(_F)))
    else:
        pose6 = pose_sc = np.zeros((1, 1, TOP_POSE_CHANNELS), np.float32)
        w2v = np.eye(4, dtype=_F)
    sin_in, cos_in = sincos_f32(np.asarray(inclination).astype(_F))
    sin_az, cos_az = sincos_f32(azimuths(extrinsic, w))
    xyz = np.empty((h * w, 3), dtype=np.float32)
    feat = np.empty((h * w, feats.size), dtype=np.float32)
    n = _points_kernel(image, sin_in, cos_in, sin_az, cos_az, ext, pose_sc, pose6, w2v, use_pose, feats,
                       FUSED_PRODUCTS if fused is None else bool(fused), xyz, feat)
    return xyz[:n], feat[:n]


# ---- a frame's points ----------------------------------------------------------------------------
@dataclass
class FramePoints:
    """Det3D's ``lidars``: ``points_xyz`` (N, 3) and ``points_feature`` (N, 2: intensity,
    elongation) float32 in the vehicle frame, lasers sorted by name, return 1 then 2 per laser;
    ``counts``: points per (laser name, return)."""

    points_xyz: np.ndarray
    points_feature: np.ndarray
    counts: dict[tuple[int, int], int] = field(default_factory=dict)

    def model_input(self) -> np.ndarray:
        """(N, 5) float32 ``x, y, z, tanh(intensity), elongation`` (Det3D ``read_single_waymo``)."""
        return det3d_waymo_points(self.points_xyz, self.points_feature)


class FrameError(Exception):
    """A problem with one laser of one frame (turned into an InputError by the caller)."""

    def __init__(self, laser: str | None, problem: str) -> None:
        super().__init__(problem)
        self.laser = laser
        self.problem = problem


def _decompress(blob: bytes | None, laser: str, what: str) -> bytes:
    if not blob:
        raise FrameError(laser, f"{what} is empty (a frame without range images)")
    try:
        return zlib.decompress(blob)
    except zlib.error as exc:
        raise FrameError(laser, f"corrupt zlib stream in {what} ({exc})") from None


def _matrix(blob: bytes | None, laser: str, what: str, channels: int) -> np.ndarray:
    raw = _decompress(blob, laser, what)
    try:
        m = parse_matrix(raw)
    except WireError as exc:
        raise FrameError(laser, f"{what} is not a valid MatrixFloat ({exc})") from None
    if m.ndim != 3 or m.shape[2] < channels:
        raise FrameError(laser, f"{what} has shape {list(m.shape)}, expected [H, W, {channels}]")
    return m


#: A frame whose ``lasers`` entries are kept but emptied (name UNKNOWN, no range image), as in
#: Waymo's camera-segmentation (PVPS) files.
STRIPPED_LIDAR = ("the frame's LiDAR data was stripped (its lasers hold no range images, as in a file kept for its "
                  "camera data, e.g. Waymo's panoptic segmentation frames); fpeval reads points only from frames "
                  "with LiDAR range images")


def frame_points(frame: FrameLidar) -> FramePoints:
    """Both returns of every laser of ``frame`` as Det3D's ``extract_points`` gives them.

    Raises FrameError naming the laser: no lasers / empty range image, corrupt zlib, a laser
    without calibration (or a calibration without laser), a bad matrix or transform.
    """
    if not frame.lasers:
        raise FrameError(None, "the frame has no lasers (no range images; was it written without lidar data?)")
    if not any(r is not None for laser in frame.lasers for r in laser.range_image):
        raise FrameError(None, STRIPPED_LIDAR)
    calibs: dict[int, Calibration] = {}
    for c in frame.calibrations:
        calibs[c.name] = c
    lasers = sorted(frame.lasers, key=lambda laser: laser.name)
    names = [laser.name for laser in lasers]
    for laser in lasers:
        if laser.name not in calibs:
            raise FrameError(LASER_NAMES.get(laser.name, str(laser.name)), "no laser calibration in context.laser_calibrations for this laser")
    for c in frame.calibrations:
        if c.name not in names:
            raise FrameError(LASER_NAMES.get(c.name, str(c.name)), "a laser calibration without range images for this laser")
    if len(set(names)) != len(names):
        raise FrameError(None, f"a laser appears twice in the frame (names {names})")
    if not np.isfinite(frame.pose).all() or frame.pose[3, 3] == 0:
        raise FrameError(None, "the frame pose is missing or not finite")
    xyz_parts, feat_parts = [], []
    counts: dict[tuple[int, int], int] = {}
    for laser in lasers:
        lname = LASER_NAMES.get(laser.name, str(laser.name))
        calib = calibs[laser.name]
        if not np.isfinite(calib.extrinsic).all() or calib.extrinsic[3, 3] == 0:
            raise FrameError(lname, "the calibration extrinsic is missing or not finite")
        pixel_pose = pose_sc = None
        if laser.name == LASER_TOP:
            pixel_pose = _matrix(laser.pose[0], lname, "ri_return1.range_image_pose_compressed", TOP_POSE_CHANNELS)
        for k in range(2):
            what = f"ri_return{k + 1}.range_image_compressed"
            image = _matrix(laser.range_image[k], lname, what, 3)
            if pixel_pose is not None and pixel_pose.shape[:2] != image.shape[:2]:
                raise FrameError(lname, f"range image pose shape {list(pixel_pose.shape)} does not match {what} {list(image.shape)}")
            height = image.shape[0]
            incl = beam_inclinations(calib, height)
            if incl.shape[0] != height:
                raise FrameError(lname, f"{incl.shape[0]} beam inclinations for a range image of {height} rows")
            if pixel_pose is not None and pose_sc is None:
                pose_sc = pose_sincos(pixel_pose)
            xyz, feat = range_image_points(image, calib.extrinsic, incl, pixel_pose, frame.pose if pixel_pose is not None else None,
                                           pixel_pose_sincos=pose_sc)
            xyz_parts.append(xyz)
            feat_parts.append(feat)
            counts[(laser.name, k + 1)] = len(xyz)
    return FramePoints(np.concatenate(xyz_parts), np.concatenate(feat_parts), counts)


# ---- segments ---------------------------------------------------------------------------------
def read_record_at(path: str | os.PathLike[str], offset: int, verify_crc: bool = True) -> bytes:
    """The data of the TFRecord record whose header starts at byte ``offset`` of ``path``."""
    from fpeval.converters.waymo_tfrecord import masked_crc32c

    name = str(path)
    try:
        handle = open(path, "rb")
    except FileNotFoundError:
        raise InputError(name, "no such segment file") from None
    with handle:
        handle.seek(offset)
        header = handle.read(12)
        if len(header) < 12:
            raise InputError(name, f"no TFRecord record at byte {offset} (the file is {os.fstat(handle.fileno()).st_size} bytes)", field="record_offset")
        if verify_crc and masked_crc32c(header[:8]) != struct.unpack("<I", header[8:])[0]:
            raise InputError(name, f"no TFRecord record at byte {offset} (length CRC mismatch: wrong offset or another file)", field="record_offset")
        length = struct.unpack("<Q", header[:8])[0]
        data = handle.read(length)
        footer = handle.read(4)
        if len(data) < length or len(footer) < 4:
            raise InputError(name, f"truncated: the record at byte {offset} ends past the end of the file", field="record_offset")
        if verify_crc and masked_crc32c(data) != struct.unpack("<I", footer)[0]:
            raise InputError(name, f"corrupt: data CRC mismatch in the record at byte {offset}", field="record_offset")
    return data


def segment_frame_points(path: str | os.PathLike[str], offset: int, frame_id: str | None = None,
                         verify_crc: bool = True) -> FramePoints:
    """Seek to the record at ``offset`` of segment ``path`` and decode its lasers.

    Errors are one-line InputErrors naming the segment, the frame and the laser.
    """
    data = read_record_at(path, offset, verify_crc)
    try:
        frame = parse_frame_lidar(data)
    except WireError as exc:
        raise InputError(str(path), f"the record at byte {offset} is not a valid Waymo Frame ({exc})", field=f"frame {frame_id}" if frame_id else None) from None
    fid = frame.frame_id
    if frame_id is not None and fid != frame_id:
        raise InputError(str(path), f"the record at byte {offset} holds frame {fid}, not {frame_id} (was the segment rewritten after conversion?)", field=f"frame {frame_id}")
    try:
        return frame_points(frame)
    except FrameError as exc:
        where = f"frame {fid}" + (f" laser {exc.laser}" if exc.laser else "")
        raise InputError(str(path), f"{exc.problem} (record at byte {offset})", field=where) from None


def write_point_files(frames: dict[str, np.ndarray], files: list[Path], outdir: Path, verify_crc: bool = True,
                      progress=None) -> np.ndarray:
    """Decode every frame (``frames``: a converted segment's frame table with ``source_file`` and
    ``record_offset``; ``files``: the segments read) into ``outdir/<frame_id>.npy`` ((N, 5)
    float32 model input, see :meth:`FramePoints.model_input`); returns the file names."""
    by_name: dict[str, Path] = {}
    for f in files:
        if f.name in by_name and by_name[f.name] != f:
            raise InputError(str(f), f"two segments share the file name {f.name} ({by_name[f.name]}); points are written per file name")
        by_name[f.name] = f
    outdir.mkdir(parents=True, exist_ok=True)
    names = []
    from fpeval.atomic import atomic_output

    for fid, src, off in zip(frames["frame_id"], frames["source_file"], frames["record_offset"], strict=True):
        pts = segment_frame_points(by_name[str(src)], int(off), str(fid), verify_crc).model_input()
        name = f"{fid}.npy"
        with atomic_output(outdir / name) as handle:
            np.save(handle, pts)
        names.append(name)
        if progress is not None:
            progress(1)
    return np.array(names)
