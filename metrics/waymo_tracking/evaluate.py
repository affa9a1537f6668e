"""The Waymo tracking metric's entry points: MOTA / MOTP / miss / mismatch / FP per class and level.

:func:`evaluate` scores two fpeval datasets; :func:`evaluate_inputs` the prepared arrays. The
per-cutoff measurements are merged over sequences (integer counts; the cost in double) and
turned into metrics as ``ToTrackingMetrics`` does: at each cutoff with GT, the ratios in float32,
MOTA = 1 - (miss + fp + mismatch); the cutoff with the highest MOTA is reported (the lowest on a
tie; nothing above MOTA 0 reports zeros, as the op's proto defaults).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fpeval.dataset import Dataset
from fpeval.metrics.waymo_tracking import mot
from fpeval.metrics.waymo_tracking.config import TYPE_NAMES, TrackingConfig, load_config
from fpeval.metrics.waymo_tracking.data import RANGE_SHARDS, TrackingInputs, prepare
from fpeval.metrics.waymo_tracking.mot import FP, MATCH, MISMATCH, N_FIXED

METRICS = ("MOTA", "MOTP", "miss", "mismatch", "fp", "score_cutoff")


@dataclass
class TrackingResult:
    """Per class and level the op's six outputs, plus the merged per-cutoff measurements.

    ``metrics[class][LEVEL_n]``: MOTA, MOTP, miss, mismatch, fp (rates over the GT count) and the
    chosen score_cutoff, float32 values as Python floats. ``measurements[class][LEVEL_n]``: per
    cutoff (K,) arrays num_misses, num_fps, num_mismatches, num_matches, num_objects_gt (int64)
    and matching_cost (float64).
    """

    metrics: dict[str, dict[str, dict[str, float]]]
    measurements: dict[str, dict[str, dict[str, np.ndarray]]]
    score_cutoffs: np.ndarray
    counts: dict[str, Any] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)
    breakdowns: dict[str, dict[str, dict[str, dict[str, float]]]] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"protocol": "waymo_tracking", "metrics": self.metrics, "breakdowns": self.breakdowns, "counts": self.counts}

    def op_rows(self) -> dict[str, dict[str, float]]:
        """``{OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1: {...}, RANGE_TYPE_VEHICLE_[0, 30)_LEVEL_1: ...}``:
        the op's breakdown names."""
        rows = {f"OBJECT_TYPE_TYPE_{cls}_{lv}": v for cls, levels in self.metrics.items() for lv, v in levels.items()}
        for shard, table in self.breakdowns.items():
            for cls, levels in table.items():
                for lv, v in levels.items():
                    rows[f"RANGE_TYPE_{cls}_{shard.removeprefix('RANGE_')}_{lv}"] = v
        return rows


def to_metrics(m: dict[str, np.ndarray], cutoffs: np.ndarray) -> dict[str, float]:
    """``ToTrackingMetrics`` on one breakdown's per-cutoff measurements."""
    best = {"MOTA": 0.0, "MOTP": 0.0, "miss": 0.0, "mismatch": 0.0, "fp": 0.0, "score_cutoff": 0.0}
    mota_best = np.float32(0.0)
    for k in range(len(cutoffs)):
        n_gt = int(m["num_objects_gt"][k])
        if n_gt == 0:
            continue
        gt32 = np.float32(n_gt)
        miss = np.float32(np.float32(m["num_misses"][k]) / gt32)
        fp = np.float32(np.float32(m["num_fps"][k]) / gt32)
        mismatch = np.float32(np.float32(m["num_mismatches"][k]) / gt32)
        mota = np.float32(1.0 - np.float64(np.float32(np.float32(miss + fp) + mismatch)))
        if mota_best < mota:
            mota_best = mota
            n_match = int(m["num_matches"][k])
            motp = np.float32(float(m["matching_cost"][k]) / n_match) if n_match > 0 else np.float32(0.0)
            best = {"MOTA": float(mota), "MOTP": float(motp), "miss": float(miss), "mismatch": float(mismatch),
                    "fp": float(fp), "score_cutoff": float(cutoffs[k])}
    return best


def _edges(inputs: TrackingInputs, cfg: TrackingConfig, workers: int):
    """Can-match pairs by prediction: (ep_off (P+1,), e_g, e_iou float32, e_w int64)."""
    from fpeval.metrics.iou import iou_3d_indexed
    from fpeval.metrics.waymo.measurements import candidate_pairs, quantized_weight

    n_cls = inputs.n_classes
    n_blocks = len(inputs.p_off) - 1
    blk_p = np.repeat(np.arange(n_blocks), np.diff(inputs.p_off))
    blk_g = np.repeat(np.arange(n_blocks), np.diff(inputs.g_off))
    p_box, g_box = inputs.p_box, inputs.g_box  # float64 already (float32 values)
    cand_p, cand_g = candidate_pairs(p_box, blk_p % n_cls if n_cls else blk_p, inputs.p_off,
                                     g_box, blk_g % n_cls if n_cls else blk_g, inputs.g_off, workers)
    iou32 = iou_3d_indexed(p_box, g_box, cand_p, cand_g, workers).astype(np.float32)
    can = iou32 >= cfg.thresholds32()[inputs.p_type[cand_p].astype(np.int64)]
    e_p, e_g, e_iou = cand_p[can], cand_g[can], iou32[can]
    order = np.lexsort((e_g, e_p))
    e_p, e_g, e_iou = e_p[order], e_g[order], e_iou[order]
    e_w = quantized_weight(e_iou, cfg.iou_quantization)
    ep_off = np.concatenate([[0], np.cumsum(np.bincount(e_p, minlength=len(inputs.p_box)))]).astype(np.int64)
    return ep_off, e_g.astype(np.int64), e_iou, e_w


def evaluate_inputs(inputs: TrackingInputs, config: TrackingConfig | None = None, workers: int = 0) -> TrackingResult:
    """Score prepared inputs (see :func:`fpeval.metrics.waymo_tracking.data.prepare`)."""
    cfg = config or load_config()
    cutoffs = cfg.score_cutoffs()
    levels = np.asarray(cfg.levels, dtype=np.int64)
    ep_off, e_g, e_iou, e_w = _edges(inputs, cfg, workers)
    # Last cutoff index each prediction passes (score >= cutoff, float32).
    p_kmax = np.searchsorted(cutoffs, inputs.p_score, side="right").astype(np.int64) - 1
    # Cutoffs share their work when every pair that can match has IoU >= 0.5 (MOTP's sums are
    # then exact in any order); a custom config below that runs one MOT per cutoff, as the op.
    shared = float(cfg.thresholds32()[cfg.reported_type_ids()].min(initial=1.0)) >= 0.5
    kernel = mot.mot_counts if shared else mot.mot_counts_per_cutoff
    counts, cost = kernel(inputs.n_classes, len(cutoffs), inputs.seq_off, inputs.seq_gids, inputs.seq_pids, inputs.g_off,
                          inputs.g_oid, inputs.g_level.astype(np.int64), inputs.p_off, inputs.p_oid, p_kmax, inputs.p_nlz,
                          ep_off, e_g, e_iou, e_w, levels, workers)
    total = counts.sum(axis=0)  # (C, K, fields): integers, any order
    cost_total = np.zeros(cost.shape[1:], dtype=np.float64)
    for s in range(cost.shape[0]):  # merged in sequence order, as the op (exact with thresholds >= 0.5)
        cost_total += cost[s]
    n_lv = len(levels)
    per_range = inputs.n_classes != len(cfg.reported_types)
    metrics: dict[str, dict[str, dict[str, float]]] = {}
    measurements: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for c in range(inputs.n_classes):
        name = cfg.reported_types[c // 3] if per_range else cfg.reported_types[c]
        key = f"{name}|{RANGE_SHARDS[c % 3]}" if per_range else name
        metrics[key] = {}
        measurements[key] = {}
        for li, lv in enumerate(cfg.levels):
            m = {"num_misses": total[c, :, N_FIXED + li], "num_fps": total[c, :, FP],
                 "num_mismatches": total[c, :, MISMATCH], "num_matches": total[c, :, MATCH],
                 "num_objects_gt": total[c, :, N_FIXED + n_lv + li], "matching_cost": cost_total[c]}
            measurements[key][f"LEVEL_{lv}"] = m
            metrics[key][f"LEVEL_{lv}"] = to_metrics(m, cutoffs)
    return TrackingResult(metrics=metrics, measurements=measurements, score_cutoffs=cutoffs, counts=dict(inputs.counts))


def evaluate(gt: Dataset, pred: Dataset, config: TrackingConfig | str | None = None, difficulty_rule: str = "op",
             workers: int = 0, gt_path: str | None = None, pred_path: str | None = None,
             breakdown: str = "none") -> TrackingResult:
    """Waymo tracking metrics of ``pred`` (with ``track_id``) against ``gt`` (with ``track_id``).

    ``breakdown="range"`` adds the op's RANGE shards (``result.breakdowns``: ``RANGE_[0, 30)`` ->
    class -> level -> metrics), each a MOT of its own over the boxes of that distance."""
    cfg = config if isinstance(config, TrackingConfig) else load_config(config)
    inputs = prepare(gt, pred, cfg, difficulty_rule, gt_path=gt_path, pred_path=pred_path)
    result = evaluate_inputs(inputs, cfg, workers)
    result.options = {"difficulty_rule": difficulty_rule, "breakdown": breakdown}
    if breakdown == "range":
        ranged = evaluate_inputs(prepare(gt, pred, cfg, difficulty_rule, gt_path=gt_path, pred_path=pred_path,
                                         breakdown="range"), cfg, workers)
        for key, levels in ranged.metrics.items():
            name, shard = key.split("|")
            result.breakdowns.setdefault(f"RANGE_{shard}", {})[name] = levels
    return result


def warm_up() -> None:
    """Load (or compile) the kernels, e.g. in a thread while files are read."""
    from fpeval.metrics.iou import iou_3d_indexed
    from fpeval.metrics.waymo.measurements import candidate_pairs, quantized_weight
    from fpeval.metrics.waymo_tracking import data

    data.dense_ids(np.zeros(2, np.int64), np.array(["a", "b"]), 1)
    two = np.array([0, 2], dtype=np.int64)
    rows, off = data._group_rows(two, np.zeros(1, np.int64), np.zeros(2, np.int64), 1, 1)
    data._first_repeat(off, np.zeros(2, np.int64), 1)
    data._gather_boxes(np.zeros((2, 3)), np.ones((2, 3)), np.zeros(2), rows)
    box = np.array([[10.0, 0.0, 1.0, 4.0, 2.0, 1.5, 0.0]], dtype=np.float32)
    one = np.zeros(1, dtype=np.int64)
    candidate_pairs(box.astype(np.float64), one, np.array([0, 1]), box.astype(np.float64), one, np.array([0, 1]), 1)
    quantized_weight(iou_3d_indexed(box, box, one, one, 1).astype(np.float32), 1000000)
    _warm_mot(mot.mot_counts)


def warm_up_per_cutoff() -> None:
    """Load (or compile) the one-MOT-per-cutoff kernel (configs with an IoU threshold below 0.5)."""
    _warm_mot(mot.mot_counts_per_cutoff)


def _warm_mot(kernel) -> None:
    """One sequence of one empty frame: the kernels run (and so load or compile) once."""
    empty = np.zeros(0, dtype=np.int64)
    one, two = np.zeros(1, np.int64), np.zeros(2, np.int64)
    kernel(1, 1, np.array([0, 1]), one, one, two, empty, empty, two, empty, empty, np.zeros(0, bool), np.zeros(1, np.int64),
           empty, np.zeros(0, np.float32), empty, np.ones(1, np.int64), 1)


__all__ = ["METRICS", "TYPE_NAMES", "TrackingResult", "evaluate", "evaluate_inputs", "to_metrics", "warm_up"]
