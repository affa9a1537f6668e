"""The nuScenes detection protocol as data: the devkit's ``DetectionConfig`` fields.

The default is ``metrics/configs/detection_cvpr_2019.json``, a verbatim copy of the devkit
1.2.0 file. A custom config is a JSON object with exactly the same eight keys; anything else is
bad input (one-line :class:`~fpeval.errors.InputError`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fpeval.errors import InputError
from fpeval.protocol_data import nuscenes_detection

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "detection_cvpr_2019.json"

# nuscenes/eval/detection/constants.py, as data in metrics/configs/nuscenes_detection.json
DETECTION_NAMES: tuple[str, ...] = tuple(nuscenes_detection()["class_names"])
ATTRIBUTE_NAMES: tuple[str, ...] = tuple(nuscenes_detection()["attribute_names"])
# Summation order of NDS and of the summary tables.
TP_METRICS: tuple[str, ...] = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
TP_METRIC_LABELS = {"trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE", "attr_err": "mAAE"}
# evaluate.py overrides these per-class errors with NaN whatever the data.
NAN_OVERRIDES: dict[str, tuple[str, ...]] = {
    "traffic_cone": ("attr_err", "vel_err", "orient_err"),
    "barrier": ("attr_err", "vel_err"),
}
# Classes whose centres are tested against the bike racks.
BIKE_CLASSES = ("bicycle", "motorcycle")
# Orientation error period (barrier heading is only defined up to 180 degrees).
ORIENTATION_PERIOD_PI = ("barrier",)
DIST_FUNCTIONS = ("center_distance",)

_FIELDS = (
    "class_range", "dist_fcn", "dist_ths", "dist_th_tp", "min_recall", "min_precision",
    "max_boxes_per_sample", "mean_ap_weight",
)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


@dataclass(frozen=True)
class DetectionConfig:
    """The devkit's ``DetectionConfig``. ``class_range`` order is the class order of every output.

    Numbers keep the type they had in the JSON (``dist_ths`` entries are JSON floats, so the
    summary's threshold keys read ``"0.5"``, ``"1.0"``: ``str(th)`` as the devkit's ``json.dump``).
    """

    class_range: dict[str, float]
    dist_fcn: str
    dist_ths: tuple[float, ...]
    dist_th_tp: float
    min_recall: float
    min_precision: float
    max_boxes_per_sample: int
    mean_ap_weight: float

    @property
    def class_names(self) -> tuple[str, ...]:
        return tuple(self.class_range)

    def serialize(self) -> dict[str, Any]:
        """The devkit's ``DetectionConfig.serialize()`` (``cfg`` in metrics_summary.json)."""
        return {
            "class_range": dict(self.class_range),
            "dist_fcn": self.dist_fcn,
            "dist_ths": list(self.dist_ths),
            "dist_th_tp": self.dist_th_tp,
            "min_recall": self.min_recall,
            "min_precision": self.min_precision,
            "max_boxes_per_sample": self.max_boxes_per_sample,
            "mean_ap_weight": self.mean_ap_weight,
        }

    @classmethod
    def from_dict(cls, doc: Any, source: str | None = None) -> DetectionConfig:
        """Validate a parsed config document; raise :class:`InputError` naming the bad key."""
        if not isinstance(doc, dict):
            raise InputError(source, "a detection config must be a JSON object")
        missing = [k for k in _FIELDS if k not in doc]
        if missing:
            raise InputError(source, f"missing key (a detection config has {', '.join(_FIELDS)})", field=missing[0])
        unknown = sorted(set(doc) - set(_FIELDS))
        if unknown:
            raise InputError(source, f"unknown key (a detection config has {', '.join(_FIELDS)})", field=unknown[0])
        cr = doc["class_range"]
        if not isinstance(cr, dict) or set(cr) != set(DETECTION_NAMES):
            names = set(cr) if isinstance(cr, dict) else set()
            extra = sorted(names - set(DETECTION_NAMES))
            lack = [n for n in DETECTION_NAMES if n not in names]
            what = f"unknown class '{extra[0]}'" if extra else f"class '{lack[0]}' missing" if lack else "must be an object"
            raise InputError(source, f"{what}: class_range must list exactly the 10 detection classes", field="class_range")
        for name, value in cr.items():
            if not _is_number(value):
                raise InputError(source, f"range of '{name}' must be a finite number, got {value!r}", field="class_range")
        if doc["dist_fcn"] not in DIST_FUNCTIONS:
            raise InputError(source, f"unknown distance function {doc['dist_fcn']!r} (known: {', '.join(DIST_FUNCTIONS)})", field="dist_fcn")
        ths = doc["dist_ths"]
        if not isinstance(ths, list) or not ths or not all(_is_number(t) for t in ths):
            raise InputError(source, f"must be a non-empty list of numbers, got {ths!r}", field="dist_ths")
        if not _is_number(doc["dist_th_tp"]) or doc["dist_th_tp"] not in ths:
            raise InputError(source, f"{doc['dist_th_tp']!r} must be one of dist_ths {ths}", field="dist_th_tp")
        for key, lo, hi, hi_open in (("min_recall", 0.0, 1.0, False), ("min_precision", 0.0, 1.0, True)):
            v = doc[key]
            if not _is_number(v) or v < lo or v > hi or (hi_open and v == hi):
                raise InputError(source, f"must be a number in [0, 1{')' if hi_open else ']'}, got {v!r}", field=key)
        mb = doc["max_boxes_per_sample"]
        if not isinstance(mb, int) or isinstance(mb, bool) or mb < 0:
            raise InputError(source, f"must be a non-negative integer, got {mb!r}", field="max_boxes_per_sample")
        if not _is_number(doc["mean_ap_weight"]):
            raise InputError(source, f"must be a number, got {doc['mean_ap_weight']!r}", field="mean_ap_weight")
        return cls(
            class_range=dict(cr), dist_fcn=doc["dist_fcn"], dist_ths=tuple(ths), dist_th_tp=doc["dist_th_tp"],
            min_recall=doc["min_recall"], min_precision=doc["min_precision"],
            max_boxes_per_sample=mb, mean_ap_weight=doc["mean_ap_weight"],
        )


def load_config(path: str | Path | None = None) -> DetectionConfig:
    """Read a detection config JSON (default: detection_cvpr_2019)."""
    p = Path(path) if path is not None else DEFAULT_CONFIG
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
    return DetectionConfig.from_dict(doc, str(p))
