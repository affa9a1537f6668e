"""KITTI matching and accumulation: the rules of the devkit's ``evaluate_object.cpp`` as the
python port (kitti-object-eval-python; mmdetection3d 1.4.0 ``kitti_utils/eval.py``) has them.

For one class, difficulty, metric and minimum overlap:

1. :func:`ignore_flags`: ``ignored_gt`` (0 evaluated, 1 ignored: a neighbour class such as Van
   for Car, or too small / occluded / truncated for the difficulty; -1 not this class) and
   ``ignored_dt`` (1 when the 2D box is lower than the difficulty's minimum height, whatever
   its class; else 0 for this class, -1 for others). DontCare regions are 2D boxes.
2. :func:`tp_scores` (the port's first ``compute_statistics_jit`` pass): each GT in order takes
   the highest-scoring free detection overlapping it by more than ``min_overlap``; the scores
   of the true positives are the candidate thresholds.
3. :func:`sample_thresholds` (``get_thresholds``): at most ``num_sample_points`` of those scores,
   one per 1/(n-1) step of recall.
4. :func:`accumulate` (``fused_compute_statistics``): at each threshold, detections below it
   are dropped and each GT takes the free detection of largest overlap (an evaluated detection
   before an ignored one); TP / FP / FN and the AOS similarity are summed over frames. A
   detection assigned to an ignored GT, an ignored detection, and (2D boxes only) an unassigned
   detection covering a DontCare region by more than ``min_overlap`` are not false positives.

Overlaps arrive as sparse GT-major pairs (:mod:`.overlaps`); a frame's matching is recomputed
only where a threshold crosses the score of one of its candidate detections, which gives the
same sums as the port's loop over every threshold and every frame.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: the port's "no detection yet" score: a detection scoring at or below it is never matched
NO_DETECTION = -10000000.0


def name_codes(names: np.ndarray, vocabulary: list[str], label: np.ndarray | None = None,
               label_names: tuple[str, ...] = ()) -> np.ndarray:
    """(N,) int64 index of each name in ``vocabulary`` compared case-insensitively (as the port
    lowercases both sides); -1 for a name not in it. With ``label`` / ``label_names``
    (``names == label_names[label]``) the names are looked up once per label."""
    folded = {v.lower(): k for k, v in enumerate(vocabulary)}
    if label is not None:
        lut = np.array([folded.get(n.lower(), -1) for n in label_names], dtype=np.int64)
        return lut[label] if len(lut) else np.full(len(label), -1, dtype=np.int64)
    uniq, inverse = np.unique(np.asarray(names).astype(str), return_inverse=True)
    codes = np.array([folded.get(u.lower(), -1) for u in uniq.tolist()], dtype=np.int64)
    return codes[inverse.reshape(-1)] if len(uniq) else np.zeros(0, dtype=np.int64)


def ignore_flags(gt_code: np.ndarray, gt_height: np.ndarray, gt_occluded: np.ndarray, gt_truncated: np.ndarray,
                 dt_code: np.ndarray, dt_height: np.ndarray, cls: int, neighbour: int,
                 min_height: float, max_occlusion: int, max_truncation: float) -> tuple[np.ndarray, np.ndarray]:
    """``(ignored_gt (G,) int8, ignored_dt (D,) int8)`` for one class and difficulty.

    ``gt_code`` / ``dt_code``: :func:`name_codes` of the names; ``cls`` / ``neighbour`` codes
    (-1: no neighbour class). ``gt_height`` is ``y2 - y1`` of the GT box; ``dt_height``
    ``|y2 - y1|`` of the detection's.
    """
    same = gt_code == cls
    near = (gt_code == neighbour) if neighbour >= 0 else np.zeros(len(gt_code), dtype=bool)
    hard = (gt_occluded > max_occlusion) | (gt_truncated > max_truncation) | (gt_height <= min_height)
    ig_gt = np.full(len(gt_code), -1, dtype=np.int8)
    ig_gt[near | (same & hard)] = 1
    ig_gt[same & ~hard] = 0
    ig_dt = np.where(dt_height < min_height, 1, np.where(dt_code == cls, 0, -1)).astype(np.int8)
    return ig_gt, ig_dt


@njit(cache=True, nogil=True)
def tp_scores(gt_off: np.ndarray, dt_off: np.ndarray, ig_gt: np.ndarray, ig_dt: np.ndarray, score: np.ndarray,
              pair_off: np.ndarray, pair_dt: np.ndarray, pair_val: np.ndarray, min_overlap: float) -> np.ndarray:
    """Scores of the true positives of the port's first pass (highest score wins), any order.

    ``pair_off`` (G+1,): CSR of each GT row's candidate pairs; ``pair_dt`` (P,) detection rows
    ascending within a GT; ``pair_val`` (P,) overlaps.
    """
    out = np.empty(gt_off[-1], dtype=np.float64)
    n = 0
    assigned = np.zeros(len(score), dtype=np.bool_)
    for f in range(len(gt_off) - 1):
        for g in range(gt_off[f], gt_off[f + 1]):
            if ig_gt[g] == -1:
                continue
            best = -1
            best_score = NO_DETECTION
            for p in range(pair_off[g], pair_off[g + 1]):
                d = pair_dt[p]
                if ig_dt[d] == -1 or assigned[d]:
                    continue
                if pair_val[p] > min_overlap and score[d] > best_score:
                    best = d
                    best_score = score[d]
            if best < 0:
                continue
            assigned[best] = True
            if ig_gt[g] == 0 and ig_dt[best] == 0:
                out[n] = score[best]
                n += 1
    return out[:n]


@njit(cache=True, nogil=True)
def sample_thresholds(scores: np.ndarray, num_gt: int, num_sample_points: int) -> np.ndarray:
    """The port's ``get_thresholds``: from the TP scores (descending), the score at each point
    where recall (i + 1) / num_gt is nearest the next 1 / (num_sample_points - 1) step; the
    last score is always taken."""
    s = np.sort(scores)[::-1]
    out = np.empty(len(s), dtype=np.float64)
    n = 0
    current = 0.0
    for i in range(len(s)):
        left = (i + 1) / num_gt
        right = (i + 2) / num_gt if i < len(s) - 1 else left
        if (right - current) < (current - left) and i < len(s) - 1:
            continue
        out[n] = s[i]
        n += 1
        current += 1 / (num_sample_points - 1.0)
    return out[:n]


@njit(cache=True, nogil=True)
def _frame_match(n_gt: int, lg: np.ndarray, lp_off: np.ndarray, ld: np.ndarray, lv: np.ndarray, ig_gt: np.ndarray,
                 ig_dt: np.ndarray, score: np.ndarray, alpha_gt: np.ndarray, alpha_dt: np.ndarray, dc: np.ndarray,
                 thresh: float, assigned: np.ndarray, compute_aos: bool):
    """One frame at one threshold: ``(tp, fn, similarity, assigned evaluated non-DontCare dets)``
    over its ``n_gt`` GT rows ``lg`` that have candidates (local CSR ``lp_off`` into detection
    rows ``ld`` / overlaps ``lv``, already restricted to ``overlap > min_overlap`` and
    detections not of another class). ``assigned``: a scratch (D,) bool array, left as it was."""
    tp = 0
    fn = 0
    sim = 0.0
    n_assigned = 0
    for i in range(n_gt):
        g = lg[i]
        best = -1
        max_overlap = 0.0
        took_ignored = False
        for p in range(lp_off[i], lp_off[i + 1]):
            d = ld[p]
            if assigned[d] or score[d] < thresh:
                continue
            v = lv[p]
            if (v > max_overlap or took_ignored) and ig_dt[d] == 0:
                max_overlap = v
                best = d
                took_ignored = False
            elif best < 0 and ig_dt[d] == 1:
                best = d
                took_ignored = True
        if best < 0:
            if ig_gt[g] == 0:
                fn += 1
            continue
        assigned[best] = True
        if ig_dt[best] == 0 and not dc[best]:
            n_assigned += 1
        if ig_gt[g] == 1 or ig_dt[best] == 1:
            continue
        tp += 1
        if compute_aos:
            sim += (1.0 + np.cos(alpha_gt[g] - alpha_dt[best])) / 2.0
    for p in range(lp_off[n_gt]):
        assigned[ld[p]] = False
    return tp, fn, sim, n_assigned


@njit(cache=True, nogil=True)
def accumulate(gt_off: np.ndarray, ig_gt: np.ndarray, ig_dt: np.ndarray, score: np.ndarray, alpha_gt: np.ndarray,
               alpha_dt: np.ndarray, dc: np.ndarray, pair_off: np.ndarray, pair_dt: np.ndarray, pair_val: np.ndarray,
               min_overlap: float, thresholds: np.ndarray, compute_aos: bool, sorted_scores: np.ndarray,
               free_sorted: np.ndarray) -> np.ndarray:
    """(T, 4) float64 ``[tp, fp, fn, similarity]`` summed over frames at each threshold.

    ``dc`` (D,) bool: the detection covers a DontCare region (2D boxes; all False otherwise).
    ``sorted_scores`` (D,) the scores descending, ``free_sorted`` (D,) bool in that order:
    evaluated (``ig_dt == 0``) and not DontCare. False positives are counted as (evaluated detections above the threshold, not DontCare)
    minus those assigned, the first term over all frames at once.
    """
    t_count = len(thresholds)
    pr = np.zeros((t_count, 4), dtype=np.float64)
    # evaluated, non-DontCare detections at or above each threshold (all frames): one walk
    # down the scores in descending order, the thresholds descending too
    n_free = 0
    q = 0
    for k in range(t_count):
        while q < len(sorted_scores) and sorted_scores[q] >= thresholds[k]:
            if free_sorted[q]:
                n_free += 1
            q += 1
        pr[k, 1] = n_free
    assigned = np.zeros(len(score), dtype=np.bool_)
    n_pairs = len(pair_dt)
    ld = np.empty(n_pairs, dtype=np.int64)
    lv = np.empty(n_pairs, dtype=np.float64)
    cs = np.empty(n_pairs, dtype=np.float64)
    lg = np.empty(len(ig_gt), dtype=np.int64)
    lp_off = np.zeros(len(ig_gt) + 1, dtype=np.int64)
    for f in range(len(gt_off) - 1):
        # the frame's GT with candidates, their candidate pairs, and the candidates' scores
        n_gt = 0
        nc = 0
        base_fn = 0
        for g in range(gt_off[f], gt_off[f + 1]):
            if ig_gt[g] == -1:
                continue
            start = nc
            for p in range(pair_off[g], pair_off[g + 1]):
                d = pair_dt[p]
                if ig_dt[d] != -1 and pair_val[p] > min_overlap:
                    ld[nc] = d
                    lv[nc] = pair_val[p]
                    nc += 1
            if nc == start:
                if ig_gt[g] == 0:
                    base_fn += 1
                continue
            lg[n_gt] = g
            lp_off[n_gt + 1] = nc
            n_gt += 1
        if nc == 0:
            for k in range(t_count):
                pr[k, 2] += base_fn
            continue
        # candidate scores, descending (insertion sort: a handful per frame)
        for i in range(nc):
            v = score[ld[i]]
            j = i
            while j > 0 and cs[j - 1] < v:
                cs[j] = cs[j - 1]
                j -= 1
            cs[j] = v
        active = -1
        tp = 0
        fn = 0
        sim = 0.0
        n_assigned = 0
        a = 0
        for k in range(t_count):
            while a < nc and cs[a] >= thresholds[k]:  # thresholds descend: a only grows
                a += 1
            if a != active:
                active = a
                tp, fn, sim, n_assigned = _frame_match(n_gt, lg, lp_off, ld, lv, ig_gt, ig_dt, score, alpha_gt,
                                                       alpha_dt, dc, thresholds[k], assigned, compute_aos)
            pr[k, 0] += tp
            pr[k, 1] -= n_assigned
            pr[k, 2] += fn + base_fn
            pr[k, 3] += sim
    return pr


def curves(pr: np.ndarray, num_sample_points: int) -> dict[str, np.ndarray]:
    """``recall``, ``precision``, ``aos`` (num_sample_points,) from :func:`accumulate`'s sums,
    each replaced by its maximum over the later points (the port's envelope, NaN kept as its
    ``np.max`` keeps it); points past the last threshold stay 0."""
    out = {}
    t = len(pr)
    with np.errstate(divide="ignore", invalid="ignore"):
        raw = {"recall": pr[:, 0] / (pr[:, 0] + pr[:, 2]), "precision": pr[:, 0] / (pr[:, 0] + pr[:, 1]),
               "aos": pr[:, 3] / (pr[:, 0] + pr[:, 1])}
    for key, values in raw.items():
        arr = np.zeros(num_sample_points)
        arr[:t] = values
        arr[:t] = np.maximum.accumulate(arr[::-1])[::-1][:t]
        out[key] = arr
    return out


def ap_r11(precision: np.ndarray) -> float:
    """Mean of points 0, 4, ..., 40 (11 recall positions), in percent (the port's order)."""
    total = 0
    for i in range(0, precision.shape[-1], 4):
        total = total + precision[i]
    return float(total / 11 * 100)


def ap_r40(precision: np.ndarray) -> float:
    """Mean of points 1 .. 40 (40 recall positions, 0 left out), in percent."""
    total = 0
    for i in range(1, precision.shape[-1]):
        total = total + precision[i]
    return float(total / 40 * 100)


def warm_up() -> None:
    """Load (compile on the first run) the matching kernels."""
    off = np.array([0, 1], dtype=np.int64)
    ig = np.zeros(1, dtype=np.int8)
    s = np.ones(1)
    po = np.array([0, 1], dtype=np.int64)
    pdt = np.zeros(1, dtype=np.int64)
    pv = np.ones(1)
    th = sample_thresholds(tp_scores(off, off, ig, ig, s, po, pdt, pv, 0.5), 1, 41)
    accumulate(off, ig, ig, s, s, s, np.zeros(1, dtype=np.bool_), po, pdt, pv, 0.5, th, True, s,
               np.ones(1, dtype=np.bool_))
