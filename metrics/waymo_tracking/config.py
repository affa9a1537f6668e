"""The Waymo tracking protocol as data: metrics/configs/waymo_tracking.json, validated key by key.

The pieces it shares with the detection config (types, IoU thresholds, quantisation, score
cutoffs) are checked by the detection config's own rules (:mod:`fpeval.metrics.waymo.config`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from fpeval.errors import InputError
from fpeval.metrics.waymo import config as detection_config

CONFIG_PATH = Path(__file__).resolve().parent.parent / "configs" / "waymo_tracking.json"
TYPE_NAMES = ("UNKNOWN", "VEHICLE", "PEDESTRIAN", "SIGN", "CYCLIST")  # Label.Type ids

_DOC = "doc"
_KEYS: dict[str, object] = {
    "protocol": ("fixed", "waymo_tracking"),
    "source": _DOC,
    "reported_types": "types",
    "difficulty_levels": "levels",
    "matcher_type": ("fixed", "TYPE_HUNGARIAN"),
    "box_type": ("fixed", "TYPE_3D"),
    "iou_thresholds": "thresholds",
    "iou_quantization": "positive_int",
    "score_cutoffs": {"rule": _DOC, "count": "positive_int", "step": "positive", "last": "unit"},
    "ground_truth": {"drop_num_points_at_most": "int", "tracking_difficulty": _DOC},
}


@dataclass(frozen=True)
class TrackingConfig:
    """What the op is told. Types are Waymo ``Label.Type`` ids."""

    reported_types: tuple[str, ...]
    levels: tuple[int, ...]
    iou_thresholds: tuple[float, ...]
    iou_quantization: int
    cutoff_count: int
    cutoff_step: float
    cutoff_last: float
    drop_num_points_at_most: int

    def score_cutoffs(self) -> np.ndarray:
        """(K,) float32: float32(i * step) for i < count (the product in double), then last."""
        steps = np.arange(self.cutoff_count, dtype=np.float64) * self.cutoff_step
        return np.concatenate([steps, [self.cutoff_last]]).astype(np.float32)

    def reported_type_ids(self) -> np.ndarray:
        """(C,) int64 Waymo type ids of the reported classes, in report order."""
        return np.array([TYPE_NAMES.index(n) for n in self.reported_types], dtype=np.int64)

    def thresholds32(self) -> np.ndarray:
        """(5,) float32 IoU thresholds indexed by type."""
        return np.asarray(self.iou_thresholds, dtype=np.float32)


def load_config(path: str | Path | None = None) -> TrackingConfig:
    """The shipped config (default), or a custom one validated like it."""
    if path is None:
        return _default()
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise InputError(str(p), "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(str(p), f"cannot read a JSON config ({type(exc).__name__})") from None
    except json.JSONDecodeError as exc:
        raise InputError(str(p), f"not valid JSON ({exc.msg} at line {exc.lineno})") from None
    return parse_config(doc, str(p))


@lru_cache(maxsize=1)
def _default() -> TrackingConfig:
    return parse_config(json.loads(CONFIG_PATH.read_text()), str(CONFIG_PATH))


def parse_config(doc: object, source: str | None = None) -> TrackingConfig:
    """Validate a parsed config document; :class:`InputError` naming the first bad key."""
    detection_config._check_keys(_KEYS, doc, "", source)
    assert isinstance(doc, dict)
    cut = doc["score_cutoffs"]
    return TrackingConfig(
        reported_types=tuple(doc["reported_types"]),
        levels=tuple(int(v) for v in doc["difficulty_levels"]),
        iou_thresholds=tuple(float(v) for v in doc["iou_thresholds"]),
        iou_quantization=int(doc["iou_quantization"]),
        cutoff_count=int(cut["count"]),
        cutoff_step=float(cut["step"]),
        cutoff_last=float(cut["last"]),
        drop_num_points_at_most=int(doc["ground_truth"]["drop_num_points_at_most"]),
    )
