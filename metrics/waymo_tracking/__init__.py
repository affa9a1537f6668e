"""The Waymo Open Dataset tracking metrics (MOTA / MOTP / miss / mismatch / FP at LEVEL_1 / LEVEL_2).

Reproduces ``py_metrics_ops.tracking_metrics`` of waymo-open-dataset 1.6.7 (``mot.cc``,
``tracking_metrics.cc``) with the config of ``compute_tracking_metrics_main`` (OBJECT_TYPE
shards, metrics/configs/waymo_tracking.json), without TensorFlow; docs/waymo_tracking.md says
what is computed. It shares the detection metric's IoU, candidate pairs, quantised weights,
Hungarian matcher and config rules (:mod:`fpeval.metrics.waymo`, :mod:`fpeval.metrics.matching`).
"""

from fpeval.metrics.waymo_tracking.config import TrackingConfig, load_config
from fpeval.metrics.waymo_tracking.data import (
           DIFFICULTY_RULES,
           TrackingInputs,
           has_track_ids,
           prepare,
)
from fpeval.metrics.waymo_tracking.evaluate import (
           TrackingResult,
           evaluate,
           evaluate_inputs,
           to_metrics,
)

__all__ = ["DIFFICULTY_RULES", "TrackingConfig", "TrackingInputs", "TrackingResult", "evaluate", "evaluate_inputs",
           "has_track_ids", "load_config", "prepare", "to_metrics"]
