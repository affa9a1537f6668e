"""nuScenes tracking evaluation (devkit 1.2.0 ``TrackingEval``, ``tracking_nips_2019``) without
motmetrics or pandas: ``config`` (the protocol as data), ``data`` (datasets -> per-class frame
lists: filters, score averaging, interpolation), ``algo`` (motmetrics' per-frame matching and
the CLEAR MOT / devkit metrics), ``evaluate`` (the entry point)."""

from fpeval.metrics.nuscenes_tracking.config import TrackingConfig, load_config
from fpeval.metrics.nuscenes_tracking.evaluate import TrackingResult, evaluate

__all__ = ["TrackingConfig", "TrackingResult", "evaluate", "load_config"]
