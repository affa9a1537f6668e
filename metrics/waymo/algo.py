"""Waymo matching and accumulation: which pairs can match, and the per-shard counts.

The kernels are in :mod:`fpeval.metrics.waymo.measurements` (the op's Hungarian matching per
frame, component by component); this module feeds them chunk by chunk.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from fpeval.metrics.waymo.config import WaymoConfig
from fpeval.metrics.waymo.data import ScoringInputs
from fpeval.metrics.waymo.measurements import (
    candidate_pairs,
    frame_measurements,
    heading_accuracy,
    ordered_sum_ha,
    quantized_weight,
)

FRAME_CHUNK = 2048  # frames per kernel call: bounds the per-frame buffers and float64 copies



def range_bin(box: np.ndarray, cfg: WaymoConfig) -> np.ndarray:
    """(N,) int64 range shard of each box: 0 below the first edge, 1 below the second, else 2."""
    r = np.sqrt(box[:, 0] * box[:, 0] + box[:, 1] * box[:, 1] + box[:, 2] * box[:, 2])
    near, mid = cfg.range_edges
    return np.where(r < near, 0, np.where(r < mid, 1, 2)).astype(np.int64)


def can_match_pairs(p_box, p_cls, p_type, p_off, g_box, g_cls, g_off, cfg: WaymoConfig, workers: int = 0):
    """Pairs that can match: IoU (float32, as the op caches it) >= threshold of the prediction type.

    Returns pred index, gt index, quantised weight (int64), heading accuracy (float32), and the
    CSR offsets of the pairs over frames.
    """
    from fpeval.metrics.iou import iou_3d_aligned

    cand_p, cand_g = candidate_pairs(p_box, p_cls, p_off, g_box, g_cls, g_off, workers)
    if len(cand_p):
        iou32 = np.asarray(iou_3d_aligned(p_box[cand_p], g_box[cand_g]), dtype=np.float64).astype(np.float32)
    else:
        iou32 = np.zeros(0, dtype=np.float32)
    can = iou32 >= cfg.thresholds32()[p_type[cand_p]]
    e_p, e_g, iou32 = cand_p[can], cand_g[can], iou32[can]
    e_w = quantized_weight(iou32, cfg.iou_quantization)
    e_ha = heading_accuracy(p_box[e_p, 6], g_box[e_g, 6])
    n_frames = len(p_off) - 1
    frame_of_pred = np.repeat(np.arange(n_frames), np.diff(p_off))
    e_off = np.concatenate([[0], np.cumsum(np.bincount(frame_of_pred[e_p], minlength=n_frames))]).astype(np.int64)
    return e_p, e_g, e_w, e_ha, e_off


def accumulate(inputs: ScoringInputs, gens: list[tuple[str, int, list[str]]], cfg: WaymoConfig,
               progress: Callable[[int], None] | None = None,
               workers: int = 0) -> tuple[list[np.ndarray], list[np.ndarray], int]:
    """TP / FP / FN counts and heading-weighted TP sums of every shard at every cutoff.

    ``gens``: ``(generator, shards, shard names)`` per breakdown generator. Returns, per
    generator, counts (shards, cutoffs, 4) int64 [TP, FP, FN1, FN2] and sum_ha (shards, cutoffs)
    float32, and the number of pairs that can match. Works FRAME_CHUNK frames at a time, so the
    per-frame buffers and the float64 copies stay bounded.
    """
    cutoffs = cfg.score_cutoffs()
    n_cut = len(cutoffs)
    reported = cfg.reported_type_ids()
    type_to_class = np.full(256, -1, dtype=np.int64)
    type_to_class[reported] = np.arange(len(reported))
    counts = [np.zeros((n_sh, n_cut, 4), dtype=np.int64) for _, n_sh, _ in gens]
    sum_ha = [np.zeros((n_sh, n_cut), dtype=np.float32) for _, n_sh, _ in gens]
    n_frames = inputs.n_frames
    n_pairs = 0
    for f0 in range(0, n_frames, FRAME_CHUNK):
        f1 = min(n_frames, f0 + FRAME_CHUNK)
        ga, gb = inputs.g_off[f0], inputs.g_off[f1]
        pa, pb = inputs.p_off[f0], inputs.p_off[f1]
        g_off = inputs.g_off[f0:f1 + 1] - ga
        p_off = inputs.p_off[f0:f1 + 1] - pa
        g_box = inputs.g_box[ga:gb].astype(np.float64)
        p_box = inputs.p_box[pa:pb].astype(np.float64)
        g_type = inputs.g_type[ga:gb].astype(np.int64)
        p_type = inputs.p_type[pa:pb].astype(np.int64)
        g_cls, p_cls = type_to_class[g_type], type_to_class[p_type]
        g_level = inputs.g_level[ga:gb].astype(np.int64)
        score32 = inputs.p_score[pa:pb]
        # Number of cutoffs each prediction passes (score >= cutoff, float32); NaN passes none.
        kmax = np.searchsorted(cutoffs, score32, side="right").astype(np.int64)
        kmax[np.isnan(score32)] = 0
        nlz = inputs.p_nlz[pa:pb]
        e_p, e_g, e_w, e_ha, e_off = can_match_pairs(p_box, p_cls, p_type, p_off, g_box, g_cls, g_off, cfg, workers)
        n_pairs += len(e_p)
        for gi, (gen, n_sh, _names) in enumerate(gens):
            if gen == "OBJECT_TYPE":
                g_shard, p_shard = g_cls, p_cls
            else:
                g_shard = 3 * g_cls + range_bin(g_box, cfg)
                p_shard = 3 * p_cls + range_bin(p_box, cfg)
            c, s = frame_measurements(0, f1 - f0, n_sh, n_cut, p_off, p_shard, kmax, nlz,
                                      g_off, g_shard, g_level, e_off, e_p, e_g, e_w, e_ha, workers=workers)
            counts[gi] += c.sum(axis=0, dtype=np.int64)
            ordered_sum_ha(sum_ha[gi], s)
        if progress is not None:
            progress(f1 - f0)

    return counts, sum_ha, n_pairs
