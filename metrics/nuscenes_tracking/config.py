"""The nuScenes tracking protocol as data: the devkit's ``TrackingConfig`` fields.

The default is ``metrics/configs/tracking_nips_2019.json`` (the devkit 1.2.0 config's values).
A custom config is a JSON object with the same ten keys; anything else is bad input (one-line
:class:`~fpeval.errors.InputError` naming the key).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fpeval.errors import InputError
from fpeval.protocol_data import config_dir

DEFAULT_CONFIG_NAME = "tracking_nips_2019"

# constants.py of the devkit
AMOT_METRICS = ("amota", "amotp")
INTERNAL_METRICS = ("recall", "motar", "gt")
LEGACY_METRICS = ("mota", "motp", "mt", "ml", "faf", "tp", "fp", "fn", "ids", "frag", "tid", "lgd")
TRACKING_METRICS = (*AMOT_METRICS, *INTERNAL_METRICS, *LEGACY_METRICS)
#: metrics summed over classes (the others are averaged, NaN ignored)
SUMMED_METRICS = ("mt", "ml", "tp", "fp", "fn", "ids", "frag")
#: average metric -> the per-threshold metric it averages
AVG_METRIC_MAP = {"amota": "motar", "amotp": "motp"}
#: the per-threshold metrics (MOT_METRIC_MAP's non-empty values, in its order)
THRESHOLD_METRICS = ("gt", "tp", "motar", "mota", "motp", "faf", "mt", "ml", "fp", "fn", "ids", "frag", "recall",
                     "tid", "lgd")
DIST_FUNCTIONS = ("center_distance",)
_FIELDS = ("tracking_names", "pretty_tracking_names", "tracking_colors", "class_range", "dist_fcn", "dist_th_tp",
           "min_recall", "max_boxes_per_sample", "metric_worst", "num_thresholds")


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class TrackingConfig:
    """The devkit's ``TrackingConfig``. ``class_names`` is ``sorted(class_range)``, the order of
    every per-class output (as the devkit's)."""

    tracking_names: tuple[str, ...]
    pretty_tracking_names: dict[str, str]
    tracking_colors: dict[str, str]
    class_range: dict[str, float]
    dist_fcn: str
    dist_th_tp: float
    min_recall: float
    max_boxes_per_sample: int
    metric_worst: dict[str, float]
    num_thresholds: int

    @property
    def class_names(self) -> tuple[str, ...]:
        return tuple(sorted(self.class_range))

    def serialize(self) -> dict[str, Any]:
        return {
            "tracking_names": list(self.tracking_names), "pretty_tracking_names": dict(self.pretty_tracking_names),
            "tracking_colors": dict(self.tracking_colors), "class_range": dict(self.class_range),
            "dist_fcn": self.dist_fcn, "dist_th_tp": self.dist_th_tp, "min_recall": self.min_recall,
            "max_boxes_per_sample": self.max_boxes_per_sample, "metric_worst": dict(self.metric_worst),
            "num_thresholds": self.num_thresholds,
        }

    @classmethod
    def from_dict(cls, doc: Any, source: str | None = None) -> TrackingConfig:
        if not isinstance(doc, dict):
            raise InputError(source, "a tracking config must be a JSON object")
        missing = [k for k in _FIELDS if k not in doc]
        if missing:
            raise InputError(source, f"missing key (a tracking config has {', '.join(_FIELDS)})", field=missing[0])
        unknown = sorted(set(doc) - set(_FIELDS))
        if unknown:
            raise InputError(source, f"unknown key (a tracking config has {', '.join(_FIELDS)})", field=unknown[0])
        names = doc["tracking_names"]
        if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
            raise InputError(source, "must be a non-empty list of class names", field="tracking_names")
        cr = doc["class_range"]
        if not isinstance(cr, dict) or set(cr) != set(names):
            raise InputError(source, "must give a range for exactly the tracking_names (the devkit asserts it)",
                             field="class_range")
        for name, value in cr.items():
            if not _number(value):
                raise InputError(source, f"range of '{name}' must be a finite number, got {value!r}", field="class_range")
        if doc["dist_fcn"] not in DIST_FUNCTIONS:
            raise InputError(source, f"unknown distance function {doc['dist_fcn']!r} (known: {', '.join(DIST_FUNCTIONS)})",
                             field="dist_fcn")
        if not _number(doc["dist_th_tp"]) or doc["dist_th_tp"] <= 0:
            raise InputError(source, f"must be a positive number, got {doc['dist_th_tp']!r}", field="dist_th_tp")
        mr = doc["min_recall"]
        if not _number(mr) or not 0 <= mr <= 1:
            raise InputError(source, f"must be a number in [0, 1], got {mr!r}", field="min_recall")
        mb = doc["max_boxes_per_sample"]
        if not _number(mb) or mb < 0:
            raise InputError(source, f"must be a non-negative number, got {mb!r}", field="max_boxes_per_sample")
        nt = doc["num_thresholds"]
        if not isinstance(nt, int) or isinstance(nt, bool) or nt < 1:
            raise InputError(source, f"must be a positive integer, got {nt!r}", field="num_thresholds")
        worst = doc["metric_worst"]
        if not isinstance(worst, dict) or set(worst) != set(TRACKING_METRICS):
            raise InputError(source, f"must give a value for each of {', '.join(TRACKING_METRICS)}", field="metric_worst")
        for key in ("pretty_tracking_names", "tracking_colors"):
            if not isinstance(doc[key], dict):
                raise InputError(source, "must be an object", field=key)
        return cls(
            tracking_names=tuple(names), pretty_tracking_names=dict(doc["pretty_tracking_names"]),
            tracking_colors=dict(doc["tracking_colors"]), class_range=dict(cr), dist_fcn=doc["dist_fcn"],
            dist_th_tp=doc["dist_th_tp"], min_recall=mr, max_boxes_per_sample=mb, metric_worst=dict(worst),
            num_thresholds=nt,
        )


def load_config(path: str | Path | None = None) -> TrackingConfig:
    """Read a tracking config JSON (default: tracking_nips_2019)."""
    p = Path(path) if path is not None else config_dir() / f"{DEFAULT_CONFIG_NAME}.json"
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise InputError(str(p), "no such file") from None
    except OSError as exc:
        raise InputError(str(p), f"cannot read ({exc.strerror})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(str(p), f"not valid JSON ({exc.msg} at line {exc.lineno})") from None
    return TrackingConfig.from_dict(doc, str(p))
