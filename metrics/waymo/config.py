"""The Waymo detection protocol as data: metrics/configs/waymo_detection.json (the community
config of the op), or a custom file with the same keys, validated key by key (one-line
:class:`~fpeval.errors.InputError` naming the key)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from fpeval.errors import InputError

CONFIG_PATH = Path(__file__).resolve().parent.parent / "configs" / "waymo_detection.json"


@dataclass(frozen=True)
class WaymoConfig:
    """What the op is told (see docs/waymo_metrics.md). Types are Waymo ``Label.Type`` ids."""

    type_names: tuple[str, ...]
    reported_types: tuple[str, ...]
    levels: tuple[int, ...]
    iou_thresholds: tuple[float, ...]
    iou_quantization: int
    cutoff_count: int
    cutoff_step: float
    cutoff_last: float
    desired_recall_delta: float
    recall_delta_tolerance: float
    level2_max_points: int
    drop_num_points_at_most: int
    range_edges: tuple[float, ...]
    range_shard_names: tuple[str, ...]
    all_ns: tuple[str, ...]
    size_edges: tuple[float, ...] = (7.0,)
    size_shard_names: tuple[str, ...] = ("small", "large")
    velocity_edges: tuple[float, ...] = (0.2, 1.0, 3.0, 10.0)
    velocity_shard_names: tuple[str, ...] = ("STATIONARY", "SLOW", "MEDIUM", "FAST", "VERY_FAST")

    def score_cutoffs(self) -> np.ndarray:
        """(K,) float32: float32(i * step) for i < count (the product in double), then last."""
        steps = np.arange(self.cutoff_count, dtype=np.float64) * self.cutoff_step
        return np.concatenate([steps, [self.cutoff_last]]).astype(np.float32)

    def type_id(self, name: str) -> int:
        return self.type_names.index(name)

    def reported_type_ids(self) -> np.ndarray:
        """(C,) int64 Waymo type ids of the reported classes, in report order."""
        return np.array([self.type_id(n) for n in self.reported_types], dtype=np.int64)

    def thresholds32(self) -> np.ndarray:
        """(5,) float32 IoU thresholds indexed by prediction type (a proto repeated float)."""
        return np.asarray(self.iou_thresholds, dtype=np.float32)


def load_config(path: str | Path | None = None) -> WaymoConfig:
    """The community config (default), or a custom one validated like the shipped file."""
    if path is None:
        return _default()
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise InputError(str(p), "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(str(p), f"cannot read a JSON config ({type(exc).__name__})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(str(p), f"not valid JSON ({exc.msg} at line {exc.lineno})") from None
    return parse_config(doc, str(p))


@lru_cache(maxsize=1)
def _default() -> WaymoConfig:
    return parse_config(json.loads(CONFIG_PATH.read_text()), str(CONFIG_PATH))


# ---- validation ---------------------------------------------------------------------------
# Every key of a config, with how it is checked. "doc" keys are free text for people; "fixed"
# keys name behaviour fpeval implements in code (the op's Hungarian matcher, 3D boxes, ...), so
# a config asking for another value is refused rather than silently ignored.
_DOC = "doc"
_KEYS: dict[str, object] = {
    "protocol": ("fixed", "waymo"),
    "source": _DOC,
    "type_names": ("fixed", ["UNKNOWN", "VEHICLE", "PEDESTRIAN", "SIGN", "CYCLIST"]),
    "reported_types": "types",
    "breakdown_generator_ids": ("fixed", ["OBJECT_TYPE"]),
    "optional_breakdowns": ("fixed", {"range": "RANGE", "velocity": "VELOCITY", "size": "SIZE", "one_shard": "ONE_SHARD",
                                      "all_but_sign": "ALL_BUT_SIGN", "time_of_day": "TIME_OF_DAY",
                                      "location": "LOCATION", "weather": "WEATHER"}),
    "difficulty_levels": "levels",
    "matcher_type": ("fixed", "TYPE_HUNGARIAN"),
    "box_type": ("fixed", "TYPE_3D"),
    "iou_thresholds": "thresholds",
    "iou_quantization": "positive_int",
    "score_cutoffs": {"rule": _DOC, "count": "positive_int", "step": "positive", "last": "unit"},
    "desired_recall_delta": "positive",
    "recall_delta_tolerance": "non_negative",
    "min_precision": ("fixed", 0.0),
    "min_heading_accuracy": ("fixed", -1.0),
    "ground_truth": {"drop_num_points_at_most": "int", "level2_max_points": "non_negative_int",
                     "difficulty_rules": _DOC},
    "range_breakdown": {"edges_m": "edges", "shard_names": "names", "distance": _DOC},
    "size_breakdown": {"edges_m": "edges", "shard_names": "names", "size": _DOC},
    "velocity_breakdown": {"edges_m_per_s": "edges", "shard_names": "names", "speed": _DOC},
    "all_ns": "types",
}


def _number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_value(rule: object, value: object, key: str, source: str | None) -> None:
    def bad(problem: str) -> InputError:
        return InputError(source, f"{problem}, got {json.dumps(value)}", field=key)

    if isinstance(rule, tuple):
        if value != rule[1]:
            raise bad(f"fpeval implements only {json.dumps(rule[1])}")
    elif rule == _DOC:
        if not isinstance(value, (str, dict)):
            raise bad("must be text (documentation)")
    elif rule in ("int", "positive_int", "non_negative_int"):
        if not isinstance(value, int) or isinstance(value, bool):
            raise bad("must be an integer")
        if (rule == "positive_int" and value <= 0) or (rule == "non_negative_int" and value < 0):
            raise bad("must be " + ("positive" if rule == "positive_int" else ">= 0"))
    elif rule in ("positive", "non_negative", "unit"):
        ok = _number(value) and (value > 0 if rule == "positive" else value >= 0) and (rule != "unit" or value <= 1)
        if not ok:
            raise bad({"positive": "must be a number > 0", "non_negative": "must be a number >= 0",
                       "unit": "must be a number in [0, 1]"}[rule])
    elif rule == "types":
        reportable = ["VEHICLE", "PEDESTRIAN", "SIGN", "CYCLIST"]
        if not isinstance(value, list) or not value or any(v not in reportable for v in value) or len(set(value)) != len(value):
            raise bad(f"must be a non-empty list of distinct types from {', '.join(reportable)}")
    elif rule == "levels":
        if not isinstance(value, list) or not value or any(v not in (1, 2) or isinstance(v, bool) for v in value) or value != sorted(set(value)):
            raise bad("must be [1], [2] or [1, 2]")
    elif rule == "thresholds":
        if not isinstance(value, list) or len(value) != 5 or not all(_number(v) and 0 <= v <= 1 for v in value):
            raise bad("must be 5 numbers in [0, 1], one per Label.Type (UNKNOWN, VEHICLE, PEDESTRIAN, SIGN, CYCLIST)")
    elif rule == "edges":
        if not isinstance(value, list) or not all(_number(v) and v > 0 for v in value) or value != sorted(set(value)):
            raise bad("must be increasing positive distances in metres")
    elif rule == "names":
        if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
            raise bad("must be a list of names")


def _check_keys(schema: dict, doc: object, prefix: str, source: str | None) -> None:
    if not isinstance(doc, dict):
        raise InputError(source, "must be a JSON object", field=prefix or None)
    for key in schema:
        if key not in doc:
            raise InputError(source, "missing key (the shipped waymo_detection.json shows every key)", field=prefix + key)
    unknown = sorted(set(doc) - set(schema))
    if unknown:
        raise InputError(source, f"unknown key (known: {', '.join(schema)})", field=prefix + unknown[0])
    for key, rule in schema.items():
        if isinstance(rule, dict):
            _check_keys(rule, doc[key], f"{prefix}{key}.", source)
        else:
            _check_value(rule, doc[key], prefix + key, source)


def parse_config(doc: object, source: str | None = None) -> WaymoConfig:
    """Validate a parsed config document; :class:`InputError` naming the first bad key."""
    _check_keys(_KEYS, doc, "", source)
    assert isinstance(doc, dict)
    if any(t not in doc["reported_types"] for t in doc["all_ns"]):
        raise InputError(source, "every ALL_NS type must be a reported type", field="all_ns")
    rng = doc["range_breakdown"]
    for key, edges in (("range_breakdown", "edges_m"), ("size_breakdown", "edges_m"), ("velocity_breakdown", "edges_m_per_s")):
        if len(doc[key]["shard_names"]) != len(doc[key][edges]) + 1:
            raise InputError(source, "needs one name more than there are edges", field=f"{key}.shard_names")
    cut = doc["score_cutoffs"]
    gt = doc["ground_truth"]
    return WaymoConfig(
        type_names=tuple(doc["type_names"]),
        reported_types=tuple(doc["reported_types"]),
        levels=tuple(int(v) for v in doc["difficulty_levels"]),
        iou_thresholds=tuple(float(v) for v in doc["iou_thresholds"]),
        iou_quantization=int(doc["iou_quantization"]),
        cutoff_count=int(cut["count"]),
        cutoff_step=float(cut["step"]),
        cutoff_last=float(cut["last"]),
        desired_recall_delta=float(doc["desired_recall_delta"]),
        recall_delta_tolerance=float(doc["recall_delta_tolerance"]),
        level2_max_points=int(gt["level2_max_points"]),
        drop_num_points_at_most=int(gt["drop_num_points_at_most"]),
        range_edges=tuple(float(v) for v in rng["edges_m"]),
        range_shard_names=tuple(rng["shard_names"]),
        all_ns=tuple(doc["all_ns"]),
        size_edges=tuple(float(v) for v in doc["size_breakdown"]["edges_m"]),
        size_shard_names=tuple(doc["size_breakdown"]["shard_names"]),
        velocity_edges=tuple(float(v) for v in doc["velocity_breakdown"]["edges_m_per_s"]),
        velocity_shard_names=tuple(doc["velocity_breakdown"]["shard_names"]),
    )
