"""KITTI 3D object detection metrics (2D / BEV / 3D AP, AOS; R11 and R40) without CUDA.

Layout as the other protocols: ``config`` (the protocol as data), ``data`` (typed arrays),
``overlaps`` (2D / BEV / 3D pairs, exact float64 or the port's float32 ``legacy_iou``),
``algo`` (ignore rules, matching, thresholds, accumulation, AP), ``evaluate`` (the entry point).
"""

from fpeval.metrics.kitti.config import KittiConfig, load_config
from fpeval.metrics.kitti.data import KittiBoxes, from_dataset, make_boxes
from fpeval.metrics.kitti.evaluate import KittiResult, evaluate_boxes

__all__ = ["KittiBoxes", "KittiConfig", "KittiResult", "evaluate_boxes", "from_dataset", "load_config", "make_boxes"]
