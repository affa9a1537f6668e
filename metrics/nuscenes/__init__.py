"""nuScenes detection metrics (mAP, TP errors, NDS) reproducing nuscenes-devkit 1.2.0.

Layout follows the devkit's ``nuscenes/eval/detection``: ``config`` (DetectionConfig as data),
``data`` (typed arrays), ``filters`` (range / points / bike racks), ``algo`` (matching, curves,
AP, TP errors), ``evaluate`` (the whole evaluation and the summary document).
"""

from fpeval.metrics.nuscenes.config import DetectionConfig, load_config
from fpeval.metrics.nuscenes.evaluate import DetectionResult, evaluate

__all__ = ["DetectionConfig", "DetectionResult", "evaluate", "load_config"]
