"""The op's breakdown generators (``breakdown_generator.cc``): which shard each box is in.

A breakdown generator splits the boxes of a frame into shards; predictions and GT are matched
shard by shard, except for a ground-truth-only generator (VELOCITY), whose shards all match the
predictions of a type against every GT of that type (``ShardsForMatching``) and then count a TP
/ FN only in the shard of the GT (``ComputeDetectionMeasurementFromMatchingResult``). What each
generator does, with the source lines, is in docs/waymo_metrics.md ("Breakdowns").

fpeval reports the shards of the reported classes (VEHICLE, PEDESTRIAN, CYCLIST); the SIGN
shards the op also produces are left out, as under OBJECT_TYPE. TIME_OF_DAY, LOCATION and
WEATHER are declared in ``breakdown.proto`` but the op never implemented them
(``BreakdownGenerator::Create`` aborts on them): fpeval's versions are its own, labelled
non-official, and shard every box of a frame by the frame's ``context.stats`` value.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from fpeval.metrics.waymo.config import WaymoConfig


@dataclass(frozen=True)
class Generator:
    """One breakdown generator.

    ``key``: the fpeval name (``--breakdown``); ``op_name``: ``Breakdown.GeneratorId`` name;
    ``per_class``: shards are (class, sub-shard) as ``3 * (type - 1) + bin`` in the op;
    ``gt_only``: ``IsGroundTruthOnlyBreakdown``; ``official``: implemented by the op;
    ``frame_field``: the per-frame context column a frame-context generator shards by.
    """

    key: str
    op_name: str
    per_class: bool
    gt_only: bool = False
    official: bool = True
    frame_field: str | None = None


GENERATORS: dict[str, Generator] = {g.key: g for g in (
    Generator("object_type", "OBJECT_TYPE", per_class=True),
    Generator("range", "RANGE", per_class=True),
    Generator("velocity", "VELOCITY", per_class=True, gt_only=True),
    Generator("size", "SIZE", per_class=True),
    Generator("one_shard", "ONE_SHARD", per_class=False),
    Generator("all_but_sign", "ALL_BUT_SIGN", per_class=False),
    Generator("time_of_day", "TIME_OF_DAY", per_class=True, official=False, frame_field="time_of_day"),
    Generator("location", "LOCATION", per_class=True, official=False, frame_field="location"),
    Generator("weather", "WEATHER", per_class=True, official=False, frame_field="weather"),
)}

#: ``--breakdown`` values: the generators, and the old single values.
BREAKDOWN_CHOICES: tuple[str, ...] = ("none", *GENERATORS)


def parse_breakdown(value: str | Iterable[str] | None) -> tuple[str, ...]:
    """The generator keys of ``value`` (a comma list or a sequence), OBJECT_TYPE first, each
    once, in the order given; ``"none"`` / empty is OBJECT_TYPE alone. ``ValueError`` naming an
    unknown name."""
    if value is None:
        items: list[str] = []
    elif isinstance(value, str):
        items = [v.strip() for v in value.split(",")]
    else:
        items = [str(getattr(v, "value", v)).strip() for v in value]
    out = ["object_type"]
    for item in items:
        key = item.lower()
        if key in ("", "none"):
            continue
        if key not in GENERATORS:
            raise ValueError(f"unknown breakdown '{item}' (known: {', '.join(GENERATORS)})")
        if key not in out:
            out.append(key)
    return tuple(out)


def needs_sign(keys: Sequence[str]) -> bool:
    """ONE_SHARD holds SIGN boxes too: the inputs must keep them."""
    return "one_shard" in keys


# ---- per-box bins (the op's Shard functions, on float32 inputs promoted to double) ----------
def range_bin(box: np.ndarray, cfg: WaymoConfig) -> np.ndarray:
    """(N,) int64 RANGE bin: Hypot3 of the centre (double) against 30 / 50 m
    (``BreakdownGeneratorRange::Shard``)."""
    r = np.sqrt(box[:, 0] * box[:, 0] + box[:, 1] * box[:, 1] + box[:, 2] * box[:, 2])
    return _bins(r, cfg.range_edges)


def size_bin(box: np.ndarray, cfg: WaymoConfig) -> np.ndarray:
    """(N,) int64 SIZE bin: max(length, width, height) < 7 m is small (0), else large (1)
    (``BreakdownGeneratorSize::Shard``)."""
    return _bins(np.maximum(np.maximum(box[:, 3], box[:, 4]), box[:, 5]), cfg.size_edges)


def velocity_bin(speed: np.ndarray | None, n: int, cfg: WaymoConfig) -> np.ndarray:
    """(N,) int64 VELOCITY bin of (N, 2) float32 [speed_x, speed_y]: sqrt(vx^2 + vy^2) in
    double against the float constants 0.2 / 1 / 3 / 10 m/s (``BreakdownGeneratorVelocity::Shard``).
    No speed (None) is speed 0, as the op does for an object without ``metadata.speed_x/y``."""
    if speed is None:
        return np.zeros(n, dtype=np.int64)
    v = np.asarray(speed, dtype=np.float32).astype(np.float64)
    mag = np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1])
    return _bins(mag, cfg.velocity_edges)


def _bins(value: np.ndarray, edges: Sequence[float]) -> np.ndarray:
    """Index of the first edge ``value`` is below (``value < edge``, edges as C++ ``constexpr
    float`` promoted to double), len(edges) if none; NaN lands in the last bin as in C++."""
    e = np.asarray(edges, dtype=np.float32).astype(np.float64)
    out = np.full(len(value), len(e), dtype=np.int64)
    for i in range(len(e) - 1, -1, -1):
        out[value < e[i]] = i
    return out


def frame_values(column: np.ndarray | None) -> tuple[tuple[str, ...], np.ndarray]:
    """Shards of a frame-context generator: the distinct non-empty values in sorted order, and
    (F,) int64 the value index of each frame (-1: no value, in no shard)."""
    if column is None:
        return (), np.zeros(0, dtype=np.int64)
    col = np.asarray(column).astype(str)
    values = tuple(sorted({v for v in col.tolist() if v}))
    lut = {v: i for i, v in enumerate(values)}
    return values, np.array([lut.get(v, -1) for v in col.tolist()], dtype=np.int64)


def sub_shard_names(gen: Generator, cfg: WaymoConfig, frame_value_names: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The op's shard-name suffixes of a per-class generator (``ShardName``)."""
    if gen.key == "object_type":
        return ("",)
    if gen.key == "range":
        return cfg.range_shard_names
    if gen.key == "size":
        return cfg.size_shard_names
    if gen.key == "velocity":
        return cfg.velocity_shard_names
    if gen.frame_field is not None:
        return frame_value_names
    return ("",)


def shard_name(gen: Generator, class_name: str, sub: str) -> str:
    """``ShardName``: ``OBJECT_TYPE_TYPE_VEHICLE``, ``RANGE_TYPE_VEHICLE_[0, 30)``, ``ONE_SHARD``."""
    if not gen.per_class:
        return gen.op_name
    name = f"{gen.op_name}_TYPE_{class_name}"
    return f"{name}_{sub}" if sub else name
