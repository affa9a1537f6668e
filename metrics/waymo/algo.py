"""Waymo matching and accumulation: which pairs can match, and the per-shard counts.

The kernels are in :mod:`fpeval.metrics.waymo.measurements` (the op's Hungarian matching per
frame, component by component); this module feeds them chunk by chunk.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from fpeval.metrics.waymo.breakdowns import (
    GENERATORS,
    frame_values,
    needs_sign,
    range_bin,
    size_bin,
    sub_shard_names,
    velocity_bin,
)
from fpeval.metrics.waymo.config import WaymoConfig
from fpeval.metrics.waymo.data import ScoringInputs, kept_type_ids
from fpeval.metrics.waymo.measurements import (
    candidate_pairs,
    frame_measurements,
    heading_accuracy,
    ordered_sum_ha,
    quantized_weight,
)

FRAME_CHUNK = 2048  # frames per kernel call: bounds the per-frame buffers and float64 copies



def can_match_pairs(p_box, p_cls, p_type, p_off, g_box, g_cls, g_off, cfg: WaymoConfig, workers: int = 0,
                    overlap: bool = False):
    """Pairs that can match: IoU (float32, as the op caches it) >= threshold of the prediction type.

    Returns pred index, gt index, quantised weight (int64), heading accuracy (float32), and the
    CSR offsets of the pairs over frames; with ``overlap`` also (P,) int64 the GT of each
    prediction's largest IoU >= 0.01 (-1: none), see :func:`largest_iou_gt`.
    """
    from fpeval.metrics.iou import iou_3d_indexed

    cand_p, cand_g = candidate_pairs(p_box, p_cls, p_off, g_box, g_cls, g_off, workers)
    iou32 = iou_3d_indexed(p_box, g_box, cand_p, cand_g, workers).astype(np.float32)
    iou_all = iou32
    can = iou32 >= cfg.thresholds32()[p_type[cand_p]]
    e_p, e_g, iou32 = cand_p[can], cand_g[can], iou32[can]
    e_w = quantized_weight(iou32, cfg.iou_quantization)
    e_ha = heading_accuracy(p_box[e_p, 6], g_box[e_g, 6])
    n_frames = len(p_off) - 1
    frame_of_pred = np.repeat(np.arange(n_frames), np.diff(p_off))
    e_off = np.concatenate([[0], np.cumsum(np.bincount(frame_of_pred[e_p], minlength=n_frames))]).astype(np.int64)
    if overlap:
        return e_p, e_g, e_w, e_ha, e_off, largest_iou_gt(cand_p, cand_g, iou_all, len(p_box))
    return e_p, e_g, e_w, e_ha, e_off


#: ``kOverlapIoUThreshold`` of ``ComputeDetectionMeasurementFromMatchingResult`` (a double).
OVERLAP_IOU = 0.01


def largest_iou_gt(cand_p: np.ndarray, cand_g: np.ndarray, iou32: np.ndarray, n_pred: int) -> np.ndarray:
    """``FindGTWithLargestIoU`` per prediction: (P,) int64 GT index of the largest float IoU
    >= 0.01 among the same-type GT of its frame (every pair with IoU > 0 is a candidate), the
    later GT on ties (the op keeps the last ``iou >= max_iou``); -1 when none reaches 0.01."""
    out = np.full(n_pred, -1, dtype=np.int64)
    keep = iou32.astype(np.float64) >= OVERLAP_IOU
    p, g, v = cand_p[keep], cand_g[keep], iou32[keep]
    if len(p):
        order = np.lexsort((g, v, p))  # by prediction, then IoU, then GT: the last of each wins
        last = np.concatenate([p[order][1:] != p[order][:-1], [True]])
        out[p[order][last]] = g[order][last]
    return out


@dataclass
class GeneratorCounts:
    """Counts of one generator over all frames: ``counts`` (S, K, 4) int64 [TP, FP, FN1, FN2]
    and ``sum_ha`` (S, K) float32 per shard (report order) and cutoff; ``shards`` the op's shard
    names of the S shards."""

    key: str
    shards: list[tuple[str, str]]  # (class name or "", sub-shard name)
    counts: np.ndarray
    sum_ha: np.ndarray


def _layout(key: str, cfg: WaymoConfig, inputs: ScoringInputs) -> tuple[list[tuple[str, str]], tuple[str, ...]]:
    gen = GENERATORS[key]
    if not gen.per_class:
        return [("", "")], ()
    values: tuple[str, ...] = ()
    if gen.frame_field is not None:
        values, _ = frame_values(inputs.frame_context.get(gen.frame_field))
    subs = sub_shard_names(gen, cfg, values)
    return [(c, sub) for c in cfg.reported_types for sub in subs], values


def accumulate(inputs: ScoringInputs, keys: Sequence[str], cfg: WaymoConfig,
               progress: Callable[[int], None] | None = None,
               workers: int = 0) -> tuple[dict[str, GeneratorCounts], int]:
    """TP / FP / FN counts and heading-weighted TP sums of every shard of every generator in
    ``keys`` (``GENERATORS`` keys, ``object_type`` among them) at every cutoff.

    One matching pass per generator, except VELOCITY, which shares OBJECT_TYPE's (its shards
    match a type's predictions against all GT of the type, exactly OBJECT_TYPE's subsets) and
    is counted from it. Works FRAME_CHUNK frames at a time, so the per-frame buffers and the
    float64 copies stay bounded. Returns the counts per generator key and the number of pairs
    that can match.
    """
    cutoffs = cfg.score_cutoffs()
    n_cut = len(cutoffs)
    reported = cfg.reported_type_ids()
    n_cls = len(reported)
    type_to_class = np.full(256, -1, dtype=np.int64)
    type_to_class[reported] = np.arange(n_cls)
    kept = kept_type_ids(cfg, needs_sign(keys))
    type_to_pair = np.full(256, -1, dtype=np.int64)
    type_to_pair[kept] = np.arange(len(kept))
    sign = cfg.type_id("SIGN")
    velocity = "velocity" in keys
    n_vel = len(cfg.velocity_shard_names)
    layouts = {k: _layout(k, cfg, inputs) for k in keys}
    passes = [k for k in keys if k != "velocity"]
    n_sub_of = {k: (n_vel if (k == "object_type" and velocity) else 0) for k in passes}
    n_sh_of = {k: (len(layouts[k][0]) if k != "object_type" else n_cls) for k in passes}
    counts = {k: np.zeros((n_sh_of[k], 1 + n_sub_of[k], n_cut, 4), dtype=np.int64) for k in passes}
    sum_ha = {k: np.zeros((n_sh_of[k], 1 + n_sub_of[k], n_cut), dtype=np.float32) for k in passes}
    frame_value = {k: frame_values(inputs.frame_context.get(GENERATORS[k].frame_field))[1]
                   for k in passes if GENERATORS[k].frame_field is not None}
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
        pairs = can_match_pairs(p_box, type_to_pair[p_type], p_type, p_off, g_box, type_to_pair[g_type], g_off, cfg,
                                workers, overlap=velocity)
        e_p, e_g, e_w, e_ha, e_off = pairs[:5]
        n_pairs += len(e_p)
        g_sub = p_ov = None
        if velocity:
            speed = None if inputs.g_speed is None else inputs.g_speed[ga:gb]
            g_sub = velocity_bin(speed, gb - ga, cfg)
            ov = pairs[5]
            p_ov = np.where(ov >= 0, g_sub[np.maximum(ov, 0)] if len(g_sub) else -1, -1)
        g_frame = p_frame = None
        for key in passes:
            if key == "object_type":
                g_shard, p_shard = g_cls, p_cls
            elif key == "one_shard":
                g_shard, p_shard = np.zeros_like(g_cls), np.zeros_like(p_cls)
            elif key == "all_but_sign":
                g_shard, p_shard = np.where(g_type == sign, -1, 0), np.where(p_type == sign, -1, 0)
            else:
                if key == "range":
                    n_bins, g_bin, p_bin = len(cfg.range_shard_names), range_bin(g_box, cfg), range_bin(p_box, cfg)
                elif key == "size":
                    n_bins, g_bin, p_bin = len(cfg.size_shard_names), size_bin(g_box, cfg), size_bin(p_box, cfg)
                else:  # a frame-context generator: every box takes its frame's value
                    if g_frame is None:
                        g_frame = np.repeat(np.arange(f0, f1), np.diff(g_off))
                        p_frame = np.repeat(np.arange(f0, f1), np.diff(p_off))
                    values = frame_value[key]
                    n_bins = len(layouts[key][1])
                    g_bin = values[g_frame] if len(values) else np.full(len(g_frame), -1)
                    p_bin = values[p_frame] if len(values) else np.full(len(p_frame), -1)
                g_shard = np.where((g_cls >= 0) & (g_bin >= 0), n_bins * g_cls + g_bin, -1)
                p_shard = np.where((p_cls >= 0) & (p_bin >= 0), n_bins * p_cls + p_bin, -1)
            n_sub = n_sub_of[key]
            c, s = frame_measurements(0, f1 - f0, n_sh_of[key], n_cut, p_off, p_shard, kmax, nlz, g_off, g_shard,
                                      g_level, e_off, e_p, e_g, e_w, e_ha, workers=workers,
                                      g_sub=g_sub if n_sub else None, p_ov=p_ov if n_sub else None,
                                      n_sub=n_sub, per_frame=False)
            counts[key] += c.sum(axis=0, dtype=np.int64)
            ordered_sum_ha(sum_ha[key], s)
        if progress is not None:
            progress(f1 - f0)

    out: dict[str, GeneratorCounts] = {}
    for key in keys:
        shards = layouts[key][0]
        if key == "velocity":
            c = counts["object_type"][:, 1:].reshape(n_cls * n_vel, n_cut, 4)
            s = sum_ha["object_type"][:, 1:].reshape(n_cls * n_vel, n_cut)
        else:
            c, s = counts[key][:, 0], sum_ha[key][:, 0]
        out[key] = GeneratorCounts(key, shards, np.ascontiguousarray(c), np.ascontiguousarray(s))
    return out, n_pairs
