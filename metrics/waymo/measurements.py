"""Per-frame TP / FP / FN / sum of heading accuracy at every score cutoff (numba kernels).

What the op does per (frame, breakdown shard, cutoff): Hungarian matching of the predictions above
the cutoff against the shard's GT on ``round(IoU * 1e6)`` weights (0 where IoU is below the
prediction type's threshold), then counting. Doing that literally is what makes the op slow, so:

* only pairs that can match (``CAN``: same class, IoU >= threshold) are ever computed
  (:func:`candidate_pairs` prunes by bounding circles and z, the IoU kernel decides);
* the ``CAN`` graph of a (frame, shard) splits into connected components; a component is solved
  on its own, and only at the cutoffs where its prediction subset changes;
* one prediction or one GT in a component: the best pair wins outright;
* the component result equals the op's whenever the maximum-weight matching is unique
  (any exact solver then finds it). When it is not (ties: duplicate boxes, equal quantised IoUs),
  the tied cutoffs of that (frame, shard) are re-solved exactly as the op does: the ported
  ``hungarian.cc`` on the full prediction-subset x GT matrix, so its tie choice is reproduced.

Heading accuracy and the float32 sum of it follow ``ComputeHeadingAccuracy`` and
``ComputeDetectionMeasurementFromMatchingResult`` bit for bit: per frame, TPs in input order.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numba import njit

from fpeval.metrics.matching import matching_is_unique, max_weight_matching

# Counts stored per (frame, shard, cutoff): TP, FP, FN at LEVEL_1, FN at LEVEL_2.
TP, FP, FN1, FN2 = 0, 1, 2, 3

# Frames are shared out to this many threads running serial ``nogil`` kernels (0 = one per core).
# numba's ``parallel=True`` would do the same, but costs ~30 s of extra compile time on a first run.
_CPUS = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
BLOCKS_PER_THREAD = 4  # frames are cut into blocks, handed to the threads as they free up


def _threads(workers: int) -> int:
    return workers if workers > 0 else _CPUS


def _frame_blocks(n_frames: int, threads: int) -> list[tuple[int, int]]:
    n_blocks = max(1, min(n_frames, threads * BLOCKS_PER_THREAD)) if threads > 1 else 1
    edges = np.linspace(0, n_frames, n_blocks + 1).astype(np.int64)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


# ---- small helpers with one specialisation each (numba's generic versions cost seconds) ------
@njit(cache=True)
def _argsort_stable(key: np.ndarray) -> np.ndarray:
    """``np.argsort(key, kind="mergesort")`` of a (N,) float64 array (int64 keys are cast first)."""
    return np.argsort(key, kind="mergesort")


@njit(cache=True)
def _sorted_unique(x: np.ndarray) -> np.ndarray:
    """``np.unique`` of (N,) int64 values below 2**53 (exact as float64)."""
    n = x.shape[0]
    out = np.empty(n, dtype=np.int64)
    if n == 0:
        return out
    key = np.empty(n, dtype=np.float64)
    for i in range(n):
        key[i] = x[i]
    order = _argsort_stable(key)
    m = 0
    for t in range(n):
        v = x[order[t]]
        if m == 0 or v != out[m - 1]:
            out[m] = v
            m += 1
    return out[:m]


@njit(cache=True)
def _first_ge_float(a: np.ndarray, lo: int, hi: int, value: float) -> int:
    """``lo + np.searchsorted(a[lo:hi], value)`` (side 'left') for ascending float64 ``a``,
    NaN sorting last as in NumPy (numba's ``searchsorted`` compares the same way)."""
    while lo < hi:
        mid = lo + ((hi - lo) >> 1)
        v = a[mid]
        if v < value or (np.isnan(value) and not np.isnan(v)):
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True)
def _first_ge_int(a: np.ndarray, value: np.int64) -> int:
    """``np.searchsorted(a, value)`` (side 'left') for ascending int64 ``a``."""
    lo = 0
    hi = a.shape[0]
    while lo < hi:
        mid = lo + ((hi - lo) >> 1)
        if a[mid] < value:
            lo = mid + 1
        else:
            hi = mid
    return lo


# ---- pair preparation -----------------------------------------------------------------------
@njit(cache=True)
def _circle_radius(box: np.ndarray) -> float:
    return 0.5 * np.sqrt(box[3] * box[3] + box[4] * box[4])


@njit(cache=True)
def _frame_candidates(p_box, p_cls, g_box, g_cls, p0, p1, g0, g1, out_p, out_g, start, limit) -> int:
    """Candidates of one frame: GT sorted by (class, x); each prediction scans the x window
    its circle plus the largest GT circle of its class can reach. Writes pairs from ``start``
    while below ``limit``; returns ``start`` + the number of candidates (written or not)."""
    n_g = g1 - g0
    n = start
    if n_g == 0 or p1 == p0:
        return n
    key = np.empty(n_g, dtype=np.float64)
    for j in range(n_g):
        key[j] = g_box[g0 + j, 0]
    order = _argsort_stable(key)
    n_cls = 0
    for j in range(n_g):
        if g_cls[g0 + j] + 1 > n_cls:
            n_cls = g_cls[g0 + j] + 1
    # GT of each class, sorted by x: sorted_g[cls_start[c]:cls_start[c+1]].
    cls_start = np.zeros(n_cls + 1, dtype=np.int64)
    for j in range(n_g):
        cls_start[g_cls[g0 + j] + 1] += 1
    for c in range(n_cls):
        cls_start[c + 1] += cls_start[c]
    fill = cls_start[:-1].copy()
    sorted_g = np.empty(n_g, dtype=np.int64)
    sorted_x = np.empty(n_g, dtype=np.float64)
    radius = np.empty(n_g, dtype=np.float64)
    r_max = np.zeros(max(n_cls, 1), dtype=np.float64)
    for t in range(n_g):
        j = g0 + order[t]
        c = g_cls[j]
        sorted_g[fill[c]] = j
        sorted_x[fill[c]] = g_box[j, 0]
        radius[fill[c]] = _circle_radius(g_box[j])
        if radius[fill[c]] > r_max[c]:
            r_max[c] = radius[fill[c]]
        fill[c] += 1
    for i in range(p0, p1):
        c = p_cls[i]
        if c >= n_cls or cls_start[c + 1] == cls_start[c]:
            continue
        ri = _circle_radius(p_box[i])
        lo_x = p_box[i, 0] - (ri + r_max[c]) * (1.0 + 1e-9) - 1e-9
        a = _first_ge_float(sorted_x, cls_start[c], cls_start[c + 1], lo_x)
        hi_x = p_box[i, 0] + (ri + r_max[c]) * (1.0 + 1e-9) + 1e-9
        for t in range(a, cls_start[c + 1]):
            if sorted_x[t] > hi_x:
                break
            j = sorted_g[t]
            dz = abs(p_box[i, 2] - g_box[j, 2])
            if dz > 0.5 * (p_box[i, 5] + g_box[j, 5]) * (1.0 + 1e-9) + 1e-9:
                continue
            dx = p_box[i, 0] - g_box[j, 0]
            dy = p_box[i, 1] - g_box[j, 1]
            reach = (ri + radius[t]) * (1.0 + 1e-9) + 1e-9
            if dx * dx + dy * dy > reach * reach:
                continue
            if n < limit:
                out_p[n] = i
                out_g[n] = j
            n += 1
    return n


@njit(cache=True, nogil=True)
def _candidate_pairs_block(p_box, p_cls, p_off, g_box, g_cls, g_off, fa, fb) -> tuple[np.ndarray, np.ndarray]:
    """:func:`candidate_pairs` of frames fa..fb-1 (global indices). One pass: each frame writes
    into a slot of 8 pairs per prediction; the rare frame with more candidates is searched again
    into its exact place."""
    n_frames = fb - fa
    slot = np.zeros(n_frames + 1, dtype=np.int64)
    for f in range(n_frames):
        slot[f + 1] = slot[f] + 8 * (p_off[fa + f + 1] - p_off[fa + f])
    buf_p = np.empty(slot[n_frames], dtype=np.int64)
    buf_g = np.empty(slot[n_frames], dtype=np.int64)
    counts = np.zeros(n_frames, dtype=np.int64)
    for f in range(n_frames):
        counts[f] = _frame_candidates(p_box, p_cls, g_box, g_cls, p_off[fa + f], p_off[fa + f + 1], g_off[fa + f],
                                      g_off[fa + f + 1], buf_p, buf_g, slot[f], slot[f + 1]) - slot[f]
    offs = np.zeros(n_frames + 1, dtype=np.int64)
    for f in range(n_frames):
        offs[f + 1] = offs[f] + counts[f]
    out_p = np.empty(offs[n_frames], dtype=np.int64)
    out_g = np.empty(offs[n_frames], dtype=np.int64)
    for f in range(n_frames):
        if counts[f] <= slot[f + 1] - slot[f]:
            for t in range(counts[f]):  # loops, not slice assignment: far cheaper to compile
                out_p[offs[f] + t] = buf_p[slot[f] + t]
                out_g[offs[f] + t] = buf_g[slot[f] + t]
        else:
            _frame_candidates(p_box, p_cls, g_box, g_cls, p_off[fa + f], p_off[fa + f + 1], g_off[fa + f],
                              g_off[fa + f + 1], out_p, out_g, offs[f], offs[f + 1])
    return out_p, out_g


def candidate_pairs(p_box, p_cls, p_off, g_box, g_cls, g_off, workers: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Same-frame, same-class pairs whose footprints' bounding circles and z ranges touch.

    p_box: (P, 7) float64, p_cls: (P,) int64, p_off: (F+1,) CSR over frames; same for g_*.
    Returns (pred index, gt index) int64 arrays, grouped by frame. Every pair with IoU > 0 is in.
    Blocks of frames run on ``workers`` threads (0 = one per core); the result does not depend
    on it.
    """
    args = (np.ascontiguousarray(p_box, dtype=np.float64), np.ascontiguousarray(p_cls, dtype=np.int64),
            np.ascontiguousarray(p_off, dtype=np.int64), np.ascontiguousarray(g_box, dtype=np.float64),
            np.ascontiguousarray(g_cls, dtype=np.int64), np.ascontiguousarray(g_off, dtype=np.int64))
    blocks = _frame_blocks(len(args[2]) - 1, _threads(workers))
    if len(blocks) == 1:
        return _candidate_pairs_block(*args, blocks[0][0], blocks[0][1])
    with ThreadPoolExecutor(max_workers=_threads(workers)) as pool:
        parts = list(pool.map(lambda b: _candidate_pairs_block(*args, b[0], b[1]), blocks))
    return np.concatenate([p for p, _ in parts]), np.concatenate([g for _, g in parts])


@njit(cache=True)
def _normalize_angle(rad: float) -> float:
    # WrapToRange(-pi, pi, rad) in double, as metrics_utils.cc (PositiveModulo).
    lo = -np.pi
    y = np.pi - lo
    x = rad - lo
    x_div_y = x * (1.0 / y)
    modulo = x - np.trunc(x_div_y) * y
    shifted = y + modulo
    if modulo >= 0:
        r = modulo
    elif shifted >= y:
        r = 0.0
    else:
        r = shifted
    return r + lo


@njit(cache=True)
def heading_accuracy(pred_heading: np.ndarray, gt_heading: np.ndarray) -> np.ndarray:
    """``ComputeHeadingAccuracy`` per pair: (N,) float32 from (N,) float64 headings.

    Headings are float32 values (as the op receives them); angles are normalised in double and
    stored as float, the difference is float, the final ratio is double rounded to float.
    """
    n = pred_heading.shape[0]
    out = np.empty(n, dtype=np.float32)
    for i in range(n):
        pd = np.float32(_normalize_angle(pred_heading[i]))
        gt = np.float32(_normalize_angle(gt_heading[i]))
        diff = np.float32(abs(pd - gt))
        if np.float64(diff) > np.pi:
            diff = np.float32(2.0 * np.pi - np.float64(diff))
        v = 1.0 - np.float64(diff) / np.pi
        out[i] = np.float32(min(1.0, max(0.0, v)))
    return out


@njit(cache=True)
def quantized_weight(iou32: np.ndarray, scale: int) -> np.ndarray:
    """``QuantizedIoU``: std::round(float IoU * kMaxIoU) with the product in float: (N,) int64."""
    out = np.empty(iou32.shape[0], dtype=np.int64)
    s = np.float32(scale)
    for i in range(iou32.shape[0]):
        prod = np.float32(iou32[i] * s)
        out[i] = np.int64(np.floor(np.float64(prod) + 0.5))
    return out


# ---- per (frame, shard) measurements ---------------------------------------------------------
@njit(cache=True)
def _find(parent, a):
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


@njit(cache=True)
def _solve_full(kmax, nlz, g_level, e_p, e_g, e_w, e_ha, n_p, n_g, k, ha_row_of, ha_mat, m_g, track):
    """The op at one cutoff: Hungarian on the whole subset x GT matrix. Returns (tp, tp_nlz, tp_l1).

    With ``track``, ``m_g[row, k]`` gets the matched GT of each prediction row (-1: none)."""
    rows = np.empty(n_p, dtype=np.int64)
    row_of = np.full(n_p, -1, dtype=np.int64)
    n_rows = 0
    for p in range(n_p):
        if kmax[p] > k:
            row_of[p] = n_rows
            rows[n_rows] = p
            n_rows += 1
    for r in range(ha_mat.shape[0]):
        ha_mat[r, k] = 0.0
        if track:
            m_g[r, k] = -1
    if n_rows == 0 or n_g == 0:
        return 0, 0, 0
    w = np.zeros((n_rows, n_g), dtype=np.int64)
    hw = np.zeros((n_rows, n_g), dtype=np.float32)
    for e in range(e_p.shape[0]):
        r = row_of[e_p[e]]
        if r >= 0:
            w[r, e_g[e]] = e_w[e]
            hw[r, e_g[e]] = e_ha[e]
    match = max_weight_matching(w)
    tp = 0
    tp_nlz = 0
    tp_l1 = 0
    for r in range(n_rows):
        g = match[r]
        if g >= 0:
            p = rows[r]
            tp += 1
            if nlz[p]:
                tp_nlz += 1
            if g_level[g] <= 1:
                tp_l1 += 1
            ha_mat[ha_row_of[p], k] = hw[r, g]
            if track:
                m_g[ha_row_of[p], k] = g
    return tp, tp_nlz, tp_l1


@njit(cache=True)
def _shard_measurements(kmax, nlz, g_level, g_sub, p_ov, n_sub, e_p, e_g, e_w, e_ha, n_cut, counts_out, sha_out):
    """One (frame, matching shard). kmax: (P,) number of cutoffs each prediction passes; nlz: (P,)
    bool; g_level: (G,) 1 or 2; edges e_*: local pred / gt index, weight, heading accuracy.

    Channel 0 of counts_out (1 + n_sub, K, 4) / sha_out (1 + n_sub, K) is the shard itself: TP /
    FP / FN1 / FN2 are added, sum_ha written. Channels 1 + s are the ground-truth-only sub-shards
    (VELOCITY) that share this shard's matching (``ComputeDetectionMeasurementFromMatchingResult``):
    g_sub (G,) is each GT's sub-shard; a TP or FN counts in its GT's sub-shard only; an unmatched
    prediction not in a no-label zone is an FP in every sub-shard when p_ov (P,) is -1 (no GT with
    IoU >= 0.01), else only in sub-shard p_ov (that of its largest-IoU GT)."""
    n_p = kmax.shape[0]
    n_g = g_level.shape[0]
    n_e = e_p.shape[0]
    track = n_sub > 0
    tp = np.zeros(n_cut, dtype=np.int64)
    tp_nlz = np.zeros(n_cut, dtype=np.int64)
    tp_l1 = np.zeros(n_cut, dtype=np.int64)
    # Rows of the heading-accuracy table: predictions with an edge, in input order.
    ha_row_of = np.full(n_p, -1, dtype=np.int64)
    n_rows = 0
    has_edge = np.zeros(n_p, dtype=np.bool_)
    for e in range(n_e):
        has_edge[e_p[e]] = True
    row_pred = np.empty(n_p, dtype=np.int64)
    for p in range(n_p):
        if has_edge[p]:
            ha_row_of[p] = n_rows
            row_pred[n_rows] = p
            n_rows += 1
    ha_mat = np.zeros((n_rows, n_cut), dtype=np.float32)
    m_g = np.full((n_rows if track else 0, n_cut if track else 0), -1, dtype=np.int64)
    tied = np.zeros(n_cut, dtype=np.bool_)

    if n_e > 0:
        # Connected components of the CAN graph (preds 0..n_p-1, GT n_p..n_p+n_g-1).
        parent = np.arange(n_p + n_g)
        for e in range(n_e):
            a = _find(parent, e_p[e])
            b = _find(parent, n_p + e_g[e])
            if a != b:
                parent[max(a, b)] = min(a, b)
        root = np.empty(n_p + n_g, dtype=np.int64)
        for v in range(n_p + n_g):
            root[v] = _find(parent, v)
        # Edges grouped by component root (stable: input order kept inside a component).
        e_root = np.empty(n_e, dtype=np.int64)
        for e in range(n_e):
            e_root[e] = root[e_p[e]]
        order = _argsort_stable(e_root.astype(np.float64))
        s = 0
        while s < n_e:
            t = s
            rt = e_root[order[s]]
            while t < n_e and e_root[order[t]] == rt:
                t += 1
            if t - s == 1:
                # One prediction, one GT: matched at every cutoff the prediction passes.
                e = order[s]
                p = e_p[e]
                g = e_g[e]
                r = ha_row_of[p]
                for k in range(kmax[p]):
                    tp[k] += 1
                    if nlz[p]:
                        tp_nlz[k] += 1
                    if g_level[g] <= 1:
                        tp_l1[k] += 1
                    ha_mat[r, k] = e_ha[e]
                    if track:
                        m_g[r, k] = g
            else:
                _solve_component(order[s:t], kmax, nlz, g_level, e_p, e_g, e_w, e_ha, n_cut,
                                 tp, tp_nlz, tp_l1, ha_row_of, ha_mat, tied, m_g, track)
            s = t
        for k in range(n_cut):
            if tied[k]:
                a, b, c = _solve_full(kmax, nlz, g_level, e_p, e_g, e_w, e_ha, n_p, n_g, k,
                                      ha_row_of, ha_mat, m_g, track)
                tp[k] = a
                tp_nlz[k] = b
                tp_l1[k] = c

    # Subset sizes per cutoff (non-NLZ predictions only can be FPs).
    passing = np.zeros(n_cut + 1, dtype=np.int64)
    for p in range(n_p):
        if not nlz[p]:
            passing[kmax[p]] += 1
    n_g1 = 0
    for g in range(n_g):
        if g_level[g] <= 1:
            n_g1 += 1
    above = 0
    for k in range(n_cut - 1, -1, -1):
        above += passing[k + 1]
        counts_out[0, k, TP] += tp[k]
        counts_out[0, k, FP] += above - (tp[k] - tp_nlz[k])
        counts_out[0, k, FN1] += n_g1 - tp_l1[k]
        counts_out[0, k, FN2] += n_g - tp[k]
        acc = np.float32(0.0)
        for r in range(n_rows):
            acc += ha_mat[r, k]
        sha_out[0, k] = acc
    if track:
        _sub_shard_counts(kmax, nlz, g_level, g_sub, p_ov, n_sub, n_cut, row_pred[:n_rows], ha_mat, m_g,
                          counts_out, sha_out)


@njit(cache=True)
def _sub_shard_counts(kmax, nlz, g_level, g_sub, p_ov, n_sub, n_cut, row_pred, ha_mat, m_g, counts_out, sha_out):
    """Channels 1..n_sub of :func:`_shard_measurements` from the matches ``m_g`` (rows, K)."""
    n_p = kmax.shape[0]
    n_g = g_level.shape[0]
    n_rows = row_pred.shape[0]
    # Non-NLZ predictions passing each cutoff, by overlap code (0: none, 1 + s: sub-shard s).
    passing = np.zeros((n_sub + 1, n_cut + 1), dtype=np.int64)
    for p in range(n_p):
        if not nlz[p]:
            passing[p_ov[p] + 1, kmax[p]] += 1
    n_gs = np.zeros(n_sub, dtype=np.int64)
    n_gs1 = np.zeros(n_sub, dtype=np.int64)
    for g in range(n_g):
        n_gs[g_sub[g]] += 1
        if g_level[g] <= 1:
            n_gs1[g_sub[g]] += 1
    above = np.zeros(n_sub + 1, dtype=np.int64)
    tp = np.zeros(n_sub, dtype=np.int64)
    tp_l1 = np.zeros(n_sub, dtype=np.int64)
    matched = np.zeros(n_sub + 1, dtype=np.int64)
    acc = np.zeros(n_sub, dtype=np.float32)
    for k in range(n_cut - 1, -1, -1):
        for o in range(n_sub + 1):
            above[o] += passing[o, k + 1]
            matched[o] = 0
        for s in range(n_sub):
            tp[s] = 0
            tp_l1[s] = 0
            acc[s] = np.float32(0.0)
        for r in range(n_rows):
            g = m_g[r, k]
            if g < 0:
                continue
            s = g_sub[g]
            tp[s] += 1
            if g_level[g] <= 1:
                tp_l1[s] += 1
            acc[s] += ha_mat[r, k]
            p = row_pred[r]
            if not nlz[p]:
                matched[p_ov[p] + 1] += 1
        for s in range(n_sub):
            counts_out[1 + s, k, TP] += tp[s]
            counts_out[1 + s, k, FP] += above[0] + above[1 + s] - matched[0] - matched[1 + s]
            counts_out[1 + s, k, FN1] += n_gs1[s] - tp_l1[s]
            counts_out[1 + s, k, FN2] += n_gs[s] - tp[s]
            sha_out[1 + s, k] = acc[s]


@njit(cache=True)
def _solve_component(edges, kmax, nlz, g_level, e_p, e_g, e_w, e_ha, n_cut,
                     tp, tp_nlz, tp_l1, ha_row_of, ha_mat, tied, m_g, track):
    """Solve one CAN component at each distinct prediction subset; write its matches."""
    n_ce = edges.shape[0]
    # Local ids of the component's predictions and GT, ascending (= input order).
    cp = np.empty(n_ce, dtype=np.int64)
    cg = np.empty(n_ce, dtype=np.int64)
    for a in range(n_ce):
        cp[a] = e_p[edges[a]]
        cg[a] = e_g[edges[a]]
    preds = _sorted_unique(cp)
    gts = _sorted_unique(cg)
    n_cp = preds.shape[0]
    n_cg = gts.shape[0]
    w_full = np.zeros((n_cp, n_cg), dtype=np.int64)
    ha_full = np.zeros((n_cp, n_cg), dtype=np.float32)
    for a in range(n_ce):
        i = _first_ge_int(preds, cp[a])
        j = _first_ge_int(gts, cg[a])
        w_full[i, j] = e_w[edges[a]]
        ha_full[i, j] = e_ha[edges[a]]
    levels = _sorted_unique(kmax[preds])  # ascending distinct cutoff counts
    lo = 0
    for li in range(levels.shape[0]):
        hi = levels[li]
        if hi <= lo:
            continue
        # Cutoffs lo..hi-1 share the subset {p : kmax[p] >= hi}.
        rows = np.empty(n_cp, dtype=np.int64)
        n_rows = 0
        for i in range(n_cp):
            if kmax[preds[i]] >= hi:
                rows[n_rows] = i
                n_rows += 1
        rows = rows[:n_rows]
        w = np.empty((n_rows, n_cg), dtype=np.int64)
        for a in range(n_rows):
            for j in range(n_cg):
                w[a, j] = w_full[rows[a], j]
        unique = True
        match = np.full(n_rows, -1, dtype=np.int64)
        if n_rows == 1:
            best = -1
            for j in range(n_cg):
                if w[0, j] > 0 and (best < 0 or w[0, j] > w[0, best]):
                    best = j
            for j in range(n_cg):
                if j != best and w[0, j] == w[0, best]:
                    unique = False
            match[0] = best
        elif n_cg == 1:
            best = -1
            for a in range(n_rows):
                if w[a, 0] > 0 and (best < 0 or w[a, 0] > w[best, 0]):
                    best = a
            for a in range(n_rows):
                if a != best and w[a, 0] == w[best, 0]:
                    unique = False
            if best >= 0:
                match[best] = 0
        else:
            match = max_weight_matching(w)
            unique = matching_is_unique(w, match)
        if not unique:
            for k in range(lo, hi):
                tied[k] = True
        else:
            for a in range(n_rows):
                j = match[a]
                if j < 0:
                    continue
                p = preds[rows[a]]
                g = gts[j]
                r = ha_row_of[p]
                for k in range(lo, hi):
                    tp[k] += 1
                    if nlz[p]:
                        tp_nlz[k] += 1
                    if g_level[g] <= 1:
                        tp_l1[k] += 1
                    ha_mat[r, k] = ha_full[rows[a], j]
                    if track:
                        m_g[r, k] = g
        lo = hi


@njit(cache=True, nogil=True)
def _frame_measurements_block(f0, fa, fb, n_shards, n_sub, n_cut, per_frame, p_off, p_shard, p_kmax, p_nlz, p_ov,
                              g_off, g_shard, g_level, g_sub, e_off, e_p, e_g, e_w, e_ha, counts, sha):
    """:func:`frame_measurements` of frames fa..fb-1: sha rows fa-f0..fb-f0-1; counts the same
    rows when ``per_frame``, else all added into row 0 (a block's own slice)."""
    for f in range(fa, fb):
        fi = f - f0
        ci = fi if per_frame else 0
        pa, pb = p_off[f], p_off[f + 1]
        ga, gb = g_off[f], g_off[f + 1]
        ea, eb = e_off[f], e_off[f + 1]
        # Local index of each box inside its shard, in input order.
        p_local = np.empty(pb - pa, dtype=np.int64)
        g_local = np.empty(gb - ga, dtype=np.int64)
        n_p_sh = np.zeros(n_shards, dtype=np.int64)
        n_g_sh = np.zeros(n_shards, dtype=np.int64)
        n_e_sh = np.zeros(n_shards, dtype=np.int64)
        for i in range(pa, pb):
            s = p_shard[i]
            if s >= 0:
                p_local[i - pa] = n_p_sh[s]
                n_p_sh[s] += 1
        for j in range(ga, gb):
            s = g_shard[j]
            if s >= 0:
                g_local[j - ga] = n_g_sh[s]
                n_g_sh[s] += 1
        for e in range(ea, eb):
            s = p_shard[e_p[e]]
            if s >= 0 and g_shard[e_g[e]] == s:
                n_e_sh[s] += 1
        for s in range(n_shards):
            if n_p_sh[s] == 0 and n_g_sh[s] == 0:
                continue
            kmax = np.empty(n_p_sh[s], dtype=np.int64)
            nlz = np.empty(n_p_sh[s], dtype=np.bool_)
            ov = np.full(n_p_sh[s], -1, dtype=np.int64)
            for i in range(pa, pb):
                if p_shard[i] == s:
                    kmax[p_local[i - pa]] = p_kmax[i]
                    nlz[p_local[i - pa]] = p_nlz[i]
                    if n_sub > 0:
                        ov[p_local[i - pa]] = p_ov[i]
            lev = np.empty(n_g_sh[s], dtype=np.int64)
            sub = np.zeros(n_g_sh[s], dtype=np.int64)
            for j in range(ga, gb):
                if g_shard[j] == s:
                    lev[g_local[j - ga]] = g_level[j]
                    if n_sub > 0:
                        sub[g_local[j - ga]] = g_sub[j]
            m = n_e_sh[s]
            le_p = np.empty(m, dtype=np.int64)
            le_g = np.empty(m, dtype=np.int64)
            le_w = np.empty(m, dtype=np.int64)
            le_ha = np.empty(m, dtype=np.float32)
            c = 0
            for e in range(ea, eb):
                if p_shard[e_p[e]] == s and g_shard[e_g[e]] == s:
                    le_p[c] = p_local[e_p[e] - pa]
                    le_g[c] = g_local[e_g[e] - ga]
                    le_w[c] = e_w[e]
                    le_ha[c] = e_ha[e]
                    c += 1
            _shard_measurements(kmax, nlz, lev, sub, ov, n_sub, le_p, le_g, le_w, le_ha, n_cut,
                                counts[ci, s], sha[fi, s])


def frame_measurements(f0, f1, n_shards, n_cut, p_off, p_shard, p_kmax, p_nlz,
                       g_off, g_shard, g_level, e_off, e_p, e_g, e_w, e_ha, workers: int = 0,
                       g_sub=None, p_ov=None, n_sub: int = 0, per_frame: bool = True):
    """Measurements of frames f0..f1-1 for one breakdown generator (one matching pass).

    p_off / g_off / e_off: CSR over frames of predictions, GT and CAN pairs (pairs hold global
    pred / gt indices). p_shard / g_shard: (N,) matching shard id, -1 = not evaluated.
    ``n_sub`` > 0 adds ground-truth-only sub-shards sharing each shard's matching (VELOCITY):
    g_sub (G,) the sub-shard of each GT, p_ov (P,) that of each prediction's largest-IoU GT
    (-1: none), see :func:`_shard_measurements`.

    Returns counts (F, n_shards, 1 + n_sub, n_cut, 4) int64 (F = f1-f0 when ``per_frame``, else
    one row per block of frames, to be summed) and sum_ha (f1-f0, n_shards, 1 + n_sub, n_cut)
    float32 (per frame, for the ordered float32 merge). Blocks of frames run on ``workers``
    threads (0 = one per core); frames are independent, so the result does not depend on it.
    """
    f0, f1, n_shards, n_cut, n_sub = int(f0), int(f1), int(n_shards), int(n_cut), int(n_sub)
    n_f = f1 - f0
    n_ch = 1 + n_sub
    blocks = _frame_blocks(n_f, _threads(workers))
    counts = np.zeros((n_f if per_frame else len(blocks), n_shards, n_ch, n_cut, 4), dtype=np.int64)
    sha = np.zeros((n_f, n_shards, n_ch, n_cut), dtype=np.float32)
    if g_sub is None:
        g_sub = np.zeros(len(g_shard), dtype=np.int64)
    if p_ov is None:
        p_ov = np.full(len(p_shard), -1, dtype=np.int64)

    def i64(a):
        return np.ascontiguousarray(a, dtype=np.int64)

    arrays = (i64(p_off), i64(p_shard), i64(p_kmax), np.ascontiguousarray(p_nlz, dtype=np.bool_), i64(p_ov),
              i64(g_off), i64(g_shard), i64(g_level), i64(g_sub), i64(e_off), i64(e_p), i64(e_g), i64(e_w),
              np.ascontiguousarray(e_ha, dtype=np.float32))

    def run(b: int) -> None:
        lo, hi = blocks[b]
        out = counts if per_frame else counts[b:b + 1]
        _frame_measurements_block(f0, f0 + lo, f0 + hi, n_shards, n_sub, n_cut, per_frame, *arrays, out, sha)

    if len(blocks) == 1:
        run(0)
    else:
        with ThreadPoolExecutor(max_workers=_threads(workers)) as pool:
            list(pool.map(run, range(len(blocks))))
    return counts, sha


@njit(cache=True)
def ordered_sum_ha(total: np.ndarray, sha: np.ndarray) -> None:
    """total (S, C, K) float32 += sha (F, S, C, K) frame by frame, in frame order (as the op merges)."""
    for f in range(sha.shape[0]):
        for s in range(sha.shape[1]):
            for c in range(sha.shape[2]):
                for k in range(sha.shape[3]):
                    total[s, c, k] = np.float32(total[s, c, k] + sha[f, s, c, k])
