"""Which box matched which, per frame, at one score cutoff (the op's matching, box by box).

The pictures (``fpeval view``, the report's worst frames) mark every box TP / FP / FN by the
metric's own rules, so nothing here is a new matcher:

* :func:`frame_errors` runs the metric's kernel (:func:`~fpeval.metrics.waymo.measurements.frame_measurements`)
  with the one cutoff asked for: TP / FP / FN per frame, for ranking frames;
* :func:`match_frame` solves one frame as the op does at that cutoff (pairs that can match from
  :func:`~fpeval.metrics.waymo.algo.can_match_pairs`, then the ported Hungarian
  :func:`~fpeval.metrics.matching.max_weight_matching` on each class's prediction-subset x GT
  weight matrix, as ``_solve_full`` does), and says which box matched which.

A prediction passes the cutoff when ``cutoff <= score`` in float32 (the op's rule for its own
cutoffs); an unmatched prediction overlapping a no-label zone is not a false positive.
"""

from __future__ import annotations

import numpy as np

from fpeval.dataset import Dataset
from fpeval.metrics.matching import max_weight_matching
from fpeval.metrics.waymo.algo import FRAME_CHUNK, can_match_pairs
from fpeval.metrics.waymo.config import WaymoConfig, load_config
from fpeval.metrics.waymo.data import ScoringInputs, _types, evaluated_gt
from fpeval.metrics.waymo.measurements import FN1, FN2, FP, TP, frame_measurements


def _class_lut(cfg: WaymoConfig) -> np.ndarray:
    reported = cfg.reported_type_ids()
    lut = np.full(256, -1, dtype=np.int64)
    lut[reported] = np.arange(len(reported))
    return lut


def _passes(score: np.ndarray, cutoff: float) -> np.ndarray:
    score32 = np.asarray(score, dtype=np.float32)
    return ~np.isnan(score32) & (np.float32(cutoff) <= score32)


def frame_errors(inputs: ScoringInputs, cutoff: float, config: WaymoConfig | None = None,
                 workers: int = 0) -> np.ndarray:
    """(F, 4) int64 [TP, FP, FN at LEVEL_1, FN at LEVEL_2] per frame of ``inputs`` at ``cutoff``,
    summed over the classes (OBJECT_TYPE shards)."""
    cfg = config or load_config()
    lut = _class_lut(cfg)
    n_cls = len(cfg.reported_types)
    out = np.zeros((inputs.n_frames, 4), dtype=np.int64)
    for f0 in range(0, inputs.n_frames, FRAME_CHUNK):
        f1 = min(inputs.n_frames, f0 + FRAME_CHUNK)
        ga, gb = inputs.g_off[f0], inputs.g_off[f1]
        pa, pb = inputs.p_off[f0], inputs.p_off[f1]
        g_off, p_off = inputs.g_off[f0:f1 + 1] - ga, inputs.p_off[f0:f1 + 1] - pa
        g_box, p_box = inputs.g_box[ga:gb].astype(np.float64), inputs.p_box[pa:pb].astype(np.float64)
        p_type = inputs.p_type[pa:pb].astype(np.int64)
        g_cls, p_cls = lut[inputs.g_type[ga:gb].astype(np.int64)], lut[p_type]
        kmax = _passes(inputs.p_score[pa:pb], cutoff).astype(np.int64)
        e_p, e_g, e_w, e_ha, e_off = can_match_pairs(p_box, p_cls, p_type, p_off, g_box, g_cls, g_off, cfg, workers)
        counts, _ = frame_measurements(0, f1 - f0, n_cls, 1, p_off, p_cls, kmax, inputs.p_nlz[pa:pb], g_off, g_cls,
                                       inputs.g_level[ga:gb].astype(np.int64), e_off, e_p, e_g, e_w, e_ha, workers=workers)
        out[f0:f1] = counts[:, :, 0, 0, :].sum(axis=1)
    return out


def match_frame(inputs: ScoringInputs, frame: int, cutoff: float,
                config: WaymoConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``frame`` of ``inputs`` matched at ``cutoff``.

    Returns ``gt_match`` (G,) int64: the frame-local prediction index matched to each of the
    frame's GT (-1: none), and ``pred_match`` (P,) int64: the frame-local GT index of each
    prediction (-1: unmatched or below the cutoff); G / P are the frame's rows of ``inputs``.
    """
    cfg = config or load_config()
    lut = _class_lut(cfg)
    ga, gb = int(inputs.g_off[frame]), int(inputs.g_off[frame + 1])
    pa, pb = int(inputs.p_off[frame]), int(inputs.p_off[frame + 1])
    g_box, p_box = inputs.g_box[ga:gb].astype(np.float64), inputs.p_box[pa:pb].astype(np.float64)
    p_type = inputs.p_type[pa:pb].astype(np.int64)
    g_cls, p_cls = lut[inputs.g_type[ga:gb].astype(np.int64)], lut[p_type]
    e_p, e_g, e_w, _, _ = can_match_pairs(p_box, p_cls, p_type, np.array([0, pb - pa]), g_box, g_cls,
                                          np.array([0, gb - ga]), cfg, workers=1)
    above = _passes(inputs.p_score[pa:pb], cutoff)
    gt_match = np.full(gb - ga, -1, dtype=np.int64)
    pred_match = np.full(pb - pa, -1, dtype=np.int64)
    for c in range(len(cfg.reported_types)):
        rows = np.flatnonzero((p_cls == c) & above)  # the shard's subset, input order
        cols = np.flatnonzero(g_cls == c)
        if len(rows) == 0 or len(cols) == 0:
            continue
        row_of = np.full(pb - pa, -1, dtype=np.int64)
        row_of[rows] = np.arange(len(rows))
        col_of = np.full(gb - ga, -1, dtype=np.int64)
        col_of[cols] = np.arange(len(cols))
        w = np.zeros((len(rows), len(cols)), dtype=np.int64)
        sel = (row_of[e_p] >= 0) & (col_of[e_g] >= 0)
        w[row_of[e_p[sel]], col_of[e_g[sel]]] = e_w[sel]
        match = max_weight_matching(w)
        for r, j in enumerate(match.tolist()):
            if j >= 0:
                pred_match[rows[r]] = cols[j]
                gt_match[cols[j]] = rows[r]
    return gt_match, pred_match


def input_rows(gt: Dataset, pred: Dataset, difficulty_rule: str = "official",
               config: WaymoConfig | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the rows of :func:`~fpeval.metrics.waymo.data.prepare`'s inputs come from.

    Returns ``g_rows`` (G',) and ``p_rows`` (P',) int64: the dataset box row of each GT /
    prediction row of the inputs (in the inputs' order), and ``level`` (G,) int64 the resolved
    difficulty of every GT row of the dataset.
    """
    cfg = config or load_config()
    _, level, _, g_keep = evaluated_gt(gt, difficulty_rule, cfg)
    p_keep = np.isin(_types(pred, None), cfg.reported_type_ids())
    index = {fid: i for i, fid in enumerate(gt.frame_id.tolist())}
    for fid in pred.frame_id.tolist():
        index.setdefault(fid, len(index))
    pred_pos = np.array([index[f] for f in pred.frame_id.tolist()], dtype=np.int64)
    p_frame = np.repeat(pred_pos, np.diff(pred.frame_offsets))
    # prepare groups by frame position with a stable sort; GT rows are already in frame order
    p_rows = np.flatnonzero(p_keep)
    p_rows = p_rows[np.argsort(p_frame[p_rows], kind="stable")]
    return np.flatnonzero(g_keep), p_rows, level


__all__ = ["FN1", "FN2", "FP", "TP", "frame_errors", "input_rows", "match_frame"]
