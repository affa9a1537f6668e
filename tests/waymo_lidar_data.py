"""Generated Waymo v1 segments WITH lidar data, written as protobuf wire bytes by hand.

No protobuf and no TensorFlow: each message is encoded with the official field numbers of
``dataset.proto`` / ``label.proto`` (checked against the official protos by the oracle runner
tests/oracles/waymo_range_runner.py, whose segments fpeval reads the same way). Range images
are zlib-compressed serialized ``MatrixFloat`` (packed float data + shape), as the dataset
stores them; the TOP laser also gets its per-pixel pose and every return a camera projection
(``MatrixInt32``).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fpeval.converters.waymo_tfrecord import tfrecord_frame


def varint(n: int) -> bytes:
    n &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def tag(number: int, wire: int) -> bytes:
    return varint(number << 3 | wire)


def ld(number: int, payload: bytes) -> bytes:
    return tag(number, 2) + varint(len(payload)) + payload


def vint(number: int, value: int) -> bytes:
    return tag(number, 0) + varint(value)


def dbl(number: int, value: float) -> bytes:
    return tag(number, 1) + struct.pack("<d", value)


def transform_msg(m: np.ndarray) -> bytes:
    return b"".join(dbl(1, float(v)) for v in np.asarray(m, dtype=np.float64).ravel())


def matrix_float(arr: np.ndarray) -> bytes:
    data = np.ascontiguousarray(arr, dtype="<f4").tobytes()
    shape = b"".join(vint(1, int(d)) for d in arr.shape)
    return ld(1, data) + ld(2, shape)


def matrix_int32(arr: np.ndarray) -> bytes:
    data = b"".join(varint(int(v)) for v in np.asarray(arr).ravel())
    shape = b"".join(vint(1, int(d)) for d in arr.shape)
    return ld(1, data) + ld(2, shape)


def rpy_transform(roll: float, pitch: float, yaw: float, t) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    m = np.eye(4)
    m[:3, :3] = rz @ ry @ rx
    m[:3, 3] = t
    return m


@dataclass
class LaserSpec:
    name: int
    extrinsic: np.ndarray
    images: list[np.ndarray]                 # two (H, W, 4) range images
    pixel_pose: np.ndarray | None = None     # TOP: (H, W, 6)
    inclinations: np.ndarray | None = None   # beam_inclinations, or None for min / max only
    incl_range: tuple[float, float] = (-0.3, 0.05)
    compressed: list[bytes | None] | None = None  # override the compressed range images (bad input)


@dataclass
class FrameSpec:
    context: str
    timestamp: int
    pose: np.ndarray
    lasers: list[LaserSpec]
    boxes: list[tuple[tuple[float, ...], int]] = field(default_factory=list)
    calibrations: list[int] | None = None  # names to write calibrations for (default: every laser)
    stats: tuple[str, str, str] | None = None  # context.stats time_of_day, location, weather


def frame_bytes(f: FrameSpec) -> bytes:
    calib_names = [laser.name for laser in f.lasers] if f.calibrations is None else f.calibrations
    by_name = {laser.name: laser for laser in f.lasers}
    context = ld(1, f.context.encode())
    for name in calib_names:
        laser = by_name[name]
        c = vint(1, name)
        if laser.inclinations is not None:
            c += b"".join(dbl(2, float(v)) for v in laser.inclinations)
        c += dbl(3, laser.incl_range[0]) + dbl(4, laser.incl_range[1]) + ld(5, transform_msg(laser.extrinsic))
        context += ld(3, c)
    if f.stats is not None:
        context += ld(4, b"".join(ld(n, v.encode()) for n, v in zip((2, 3, 4), f.stats, strict=True)))
    out = ld(1, context) + vint(2, f.timestamp) + ld(3, transform_msg(f.pose))
    out += ld(4, b"\x08\x01" + ld(2, b"\xff\xd8" + bytes(3000)))  # a camera image fpeval must skip
    for laser in f.lasers:
        body = vint(1, laser.name)
        for k in range(2):
            blob = zlib.compress(matrix_float(laser.images[k])) if laser.compressed is None else laser.compressed[k]
            ri = b"" if blob is None else ld(2, blob)
            h, w = laser.images[k].shape[:2]
            ri += ld(3, zlib.compress(matrix_int32(np.zeros((h, w, 6), np.int32))))
            if k == 0 and laser.pixel_pose is not None:
                ri += ld(4, zlib.compress(matrix_float(laser.pixel_pose)))
            body += ld(2 + k, ri)
        out += ld(5, body)
    for i, (box, type_) in enumerate(f.boxes):
        b = b"".join(dbl(n, float(v)) for n, v in zip((1, 2, 3, 5, 4, 6, 7), box, strict=True))  # length = 5, width = 4
        out += ld(6, ld(1, b) + vint(3, type_) + ld(4, f"obj{i}".encode()) + vint(7, 40))
    return out


def range_image(rng: np.random.Generator, h: int, w: int, max_range: float, empty: float = 0.3) -> np.ndarray:
    r = rng.uniform(0.5, max_range, (h, w))
    u = rng.random((h, w))
    r[u < empty] = 0.0
    r[(u >= empty) & (u < empty + 0.05)] = -1.0
    return np.stack([r, rng.gamma(1.0, 0.6, (h, w)), rng.uniform(0, 1.5, (h, w)),
                     np.where(rng.random((h, w)) < 0.05, 1.0, -1.0)], axis=-1).astype(np.float32)


MOUNTS = {1: (0.003, -0.004, 0.0105, (1.43, 0.0, 2.18)), 2: (0.01, 0.02, 0.005, (4.07, 0.0, 0.69)),
          3: (-0.015, 0.01, 1.57, (3.24, 1.03, 0.98)), 4: (0.02, -0.01, -1.575, (3.24, -1.02, 0.98)),
          5: (0.005, 0.015, 3.135, (-1.15, 0.0, 0.46))}


def make_frame(rng: np.random.Generator, context: str, index: int, top=(16, 200), side=(8, 50), max_range: float = 12.0,
               top_inclinations: bool = True, translation=(35.2, -12.7, 1.3)) -> FrameSpec:
    """A frame with all five lasers (out of name order), small range images by default."""
    t = np.asarray(translation, dtype=np.float64) + np.array([1.5, 0.4, 0.01]) * index
    yaw0 = 0.7 + 0.02 * index
    pose = rpy_transform(0.012, -0.021, yaw0, t)
    lasers = []
    for name in (2, 4, 1, 5, 3):
        h, w = top if name == 1 else side
        roll, pitch, yaw, tr = MOUNTS[name]
        spec = LaserSpec(name, rpy_transform(roll, pitch, yaw, tr),
                         [range_image(rng, h, w, max_range if name == 1 else max_range / 2) for _ in range(2)])
        with_list = top_inclinations if name == 1 else not top_inclinations
        spec.incl_range = (-0.31, 0.04) if name == 1 else (-1.57, 0.52)
        if with_list:
            spec.inclinations = np.sort(rng.uniform(*spec.incl_range, h))
        if name == 1:
            pp = np.zeros((h, w, 6))
            pp[..., 0] = 0.012 + rng.normal(0, 1e-3, (h, w))
            pp[..., 1] = -0.021 + rng.normal(0, 1e-3, (h, w))
            pp[..., 2] = yaw0 + np.linspace(-0.01, 0.01, w)[None, :]
            pp[..., 3:] = t + np.linspace(-0.5, 0.5, w)[None, :, None] * np.array([1.0, 0.3, 0.02])
            spec.pixel_pose = pp.astype(np.float32)
        lasers.append(spec)
    boxes = [((3.0 + 2 * j, -1.0 + j, 0.8, 4.2, 1.9, 1.6, 0.1 * j), 1 + j % 2) for j in range(3)]
    return FrameSpec(context, 1_550_000_000_000_000 + 100_000 * index, pose, lasers, boxes)


def write_segment(path: Path, frames: list[FrameSpec]) -> Path:
    path.write_bytes(b"".join(tfrecord_frame(frame_bytes(f)) for f in frames))
    return path
