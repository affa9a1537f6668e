"""The Waymo community detection config, read from metrics/configs/waymo_detection.json."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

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
    if path is None:
        return _default()
    return _parse(json.loads(Path(path).read_text()))


@lru_cache(maxsize=1)
def _default() -> WaymoConfig:
    return _parse(json.loads(CONFIG_PATH.read_text()))


def _parse(doc: dict) -> WaymoConfig:
    cut = doc["score_cutoffs"]
    gt = doc["ground_truth"]
    rng = doc["range_breakdown"]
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
    )
