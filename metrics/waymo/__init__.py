"""The Waymo Open Dataset 3D detection metrics (AP / APH at LEVEL_1 / LEVEL_2), without TensorFlow.

Reproduces ``waymo_open_dataset.metrics.ops.py_metrics_ops.detection_metrics`` of package 1.6.7
with the community config (metrics/configs/waymo_detection.json); docs/waymo_metrics.md says
what is computed and where fpeval's choices lie.

* :func:`evaluate` scores two fpeval datasets (``kind='pred'`` against ``kind='gt'``): GT
  preprocessing (0-point GT dropped, difficulty rule, SIGN dropped), frames joined by frame id.
* :func:`evaluate_arrays` is the op's own interface: already-preprocessed arrays with int64
  frame ids, as the op takes them (used by the parity tests).

Both return a :class:`WaymoResult` (plain data: lists, dicts, numpy arrays).
"""

from fpeval.metrics.waymo.config import WaymoConfig, load_config
from fpeval.metrics.waymo.data import (
    DIFFICULTY_RULES,
    SCORING_COLUMNS,
    WAYMO_TYPES,
    ScoringInputs,
    prepare,
    prepare_arrays,
    resolve_difficulty,
    slim,
)
from fpeval.metrics.waymo.evaluate import (
    BREAKDOWNS,
    BreakdownEntry,
    WaymoResult,
    evaluate,
    evaluate_arrays,
    evaluate_inputs,
    warm_up,
)

__all__ = [
    "BREAKDOWNS", "DIFFICULTY_RULES", "SCORING_COLUMNS", "WAYMO_TYPES", "BreakdownEntry", "ScoringInputs", "WaymoConfig", "WaymoResult", "evaluate", "evaluate_arrays", "evaluate_inputs",
    "prepare", "load_config", "prepare_arrays", "resolve_difficulty", "slim", "warm_up",
]

