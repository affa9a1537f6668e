"""Plain-Python / NumPy twins of the Waymo metric kernels, used only by the tests.

* :func:`hungarian_py`: hungarian.cc transcribed once more, without numba.
* :func:`reference_counts`: the op's per-frame loop taken literally (every cutoff, the whole
  prediction-subset x GT matrix, no components), from pairs computed by the library.
* :func:`brute_force_matchings`: every matching of a small weight matrix, for uniqueness checks.
"""

from __future__ import annotations

import itertools

import numpy as np


def hungarian_py(edge: np.ndarray) -> tuple[list[int], list[int], list[int]]:
    """hungarian.cc on a square integer matrix: (perm, lx, ly)."""
    edge = np.asarray(edge, dtype=np.int64)
    n = edge.shape[0]
    lx = [max(0, int(edge[i].max())) for i in range(n)]
    ly = [0] * n
    p = [-1] * n
    ip = [-1] * n

    def neighbours(rows_with_parent, N, parentN):
        for i, parent in rows_with_parent:
            for j in range(n):
                if lx[i] + ly[j] == edge[i, j] and j not in N:
                    N.append(j)
                    parentN.append(parent)

    while True:
        if -1 not in p:
            return p, lx, ly
        i = p.index(-1)
        S, T, parentT = [i], [], []
        N, parentN = [], []
        neighbours([(i, 0)], N, parentN)
        while True:
            if len(N) == len(T) and all(j in T for j in N):
                a = min(lx[r] + ly[j] - int(edge[r, j]) for r in S for j in range(n) if j not in T)
                for r in S:
                    lx[r] -= a
                for j in T:
                    ly[j] += a
                N, parentN = [], []
                neighbours([(r, ii) for ii, r in enumerate(S)], N, parentN)
            jj = next(k for k, j in enumerate(N) if j not in T)
            j = N[jj]
            T.append(j)
            parentT.append(parentN[jj])
            z = ip[j]
            if z == -1:
                jcur = T[-1]
                for k in range(len(T) - 1, -1, -1):
                    if T[k] == jcur:
                        sidx = parentT[k]
                        r = S[sidx]
                        tmp = p[r]
                        p[r] = jcur
                        ip[jcur] = r
                        jcur = tmp
                        if sidx == 0:
                            break
                break
            S.append(z)
            neighbours([(z, len(S) - 1)], N, parentN)


def match_py(weights: np.ndarray) -> list[int]:
    """HungarianMatcher::Match: matched column per row (-1 if none or weight 0)."""
    weights = np.asarray(weights, dtype=np.int64)
    r, c = weights.shape
    if r == 0 or c == 0:
        return [-1] * r
    n = max(r, c)
    edge = np.zeros((n, n), dtype=np.int64)
    edge[:r, :c] = weights
    perm, _, _ = hungarian_py(edge)
    return [perm[i] if perm[i] < c and weights[i, perm[i]] > 0 else -1 for i in range(r)]


def brute_force_matchings(weights: np.ndarray) -> tuple[int, list[tuple[int, ...]]]:
    """(best total, all maximum-weight matchings as tuples of matched column per row, -1 = none)."""
    weights = np.asarray(weights, dtype=np.int64)
    r, c = weights.shape
    best, found = -1, set()
    cols = list(range(c)) + [-1] * r
    for perm in itertools.permutations(cols, r):
        used = [j for j in perm if j >= 0]
        if len(set(used)) != len(used):
            continue
        m = tuple(j if j >= 0 and weights[i, j] > 0 else -1 for i, j in enumerate(perm))
        total = sum(int(weights[i, j]) for i, j in enumerate(m) if j >= 0)
        if total > best:
            best, found = total, {m}
        elif total == best:
            found.add(m)
    return best, sorted(found)


def reference_counts(frames, n_cut: int, use_numba_km: bool = False):
    """The op's loop literally. ``frames``: list of dicts with kmax (P,), nlz (P,), level (G,),
    e_p, e_g, e_w, e_ha (pairs, local indices). Returns counts (K, 4) [TP, FP, FN1, FN2] and the
    float32 sum of heading accuracy (K,), frames summed in order."""
    from fpeval.metrics.matching import max_weight_matching

    counts = np.zeros((n_cut, 4), dtype=np.int64)
    sha = np.zeros(n_cut, dtype=np.float32)
    for fr in frames:
        kmax, nlz, level = fr["kmax"], fr["nlz"], fr["level"]
        w_all = np.zeros((len(kmax), len(level)), dtype=np.int64)
        ha_all = np.zeros((len(kmax), len(level)), dtype=np.float32)
        w_all[fr["e_p"], fr["e_g"]] = fr["e_w"]
        ha_all[fr["e_p"], fr["e_g"]] = fr["e_ha"]
        for k in range(n_cut):
            rows = np.flatnonzero(kmax > k)
            w = w_all[rows]
            match = list(max_weight_matching(w)) if use_numba_km else match_py(w)
            tp = sum(1 for j in match if j >= 0)
            fp = sum(1 for a, j in enumerate(match) if j < 0 and not nlz[rows[a]])
            matched = {j for j in match if j >= 0}
            fn1 = sum(1 for g in range(len(level)) if g not in matched and level[g] <= 1)
            fn2 = sum(1 for g in range(len(level)) if g not in matched)
            acc = np.float32(0.0)
            for a, j in enumerate(match):
                if j >= 0:
                    acc = np.float32(acc + ha_all[rows[a], j])
            counts[k] += (tp, fp, fn1, fn2)
            sha[k] = np.float32(sha[k] + acc)
    return counts, sha


def reference_gt_only_counts(frames, n_cut: int, n_sub: int):
    """A ground-truth-only breakdown (VELOCITY) taken literally from
    ``ComputeDetectionMeasurementFromMatchingResult``: per frame and cutoff, the whole
    prediction-subset x GT matching of the type, then per sub-shard s: TP = matched with the GT in
    s; FN = unmatched GT of s; FP = unmatched prediction (not NLZ) whose largest-IoU GT
    (IoU >= 0.01 over every GT of the type, the last on ties) is none or in s. ``frames``: as
    :func:`reference_counts` plus ``sub`` (G,) and ``iou`` (P, G) float32. Returns counts
    (n_sub, K, 4) and sum_ha (n_sub, K)."""
    counts = np.zeros((n_sub, n_cut, 4), dtype=np.int64)
    sha = np.zeros((n_sub, n_cut), dtype=np.float32)
    for fr in frames:
        kmax, nlz, level, sub, iou = fr["kmax"], fr["nlz"], fr["level"], fr["sub"], fr["iou"]
        w_all = np.zeros((len(kmax), len(level)), dtype=np.int64)
        ha_all = np.zeros((len(kmax), len(level)), dtype=np.float32)
        w_all[fr["e_p"], fr["e_g"]] = fr["e_w"]
        ha_all[fr["e_p"], fr["e_g"]] = fr["e_ha"]
        largest = []
        for p in range(len(kmax)):
            best, best_iou = -1, 0.01
            for g in range(len(level)):
                if float(iou[p, g]) >= best_iou:
                    best, best_iou = g, float(iou[p, g])
            largest.append(best)
        for k in range(n_cut):
            rows = np.flatnonzero(kmax > k)
            match = match_py(w_all[rows])
            matched = {j for j in match if j >= 0}
            for s in range(n_sub):
                tp = fp = 0
                acc = np.float32(0.0)
                for a, j in enumerate(match):
                    p = rows[a]
                    if j >= 0:
                        if sub[j] == s:
                            tp += 1
                            acc = np.float32(acc + ha_all[p, j])
                    elif not nlz[p] and (largest[p] < 0 or sub[largest[p]] == s):
                        fp += 1
                fn1 = sum(1 for g in range(len(level)) if g not in matched and sub[g] == s and level[g] <= 1)
                fn2 = sum(1 for g in range(len(level)) if g not in matched and sub[g] == s)
                counts[s, k] += (tp, fp, fn1, fn2)
                sha[s, k] = np.float32(sha[s, k] + acc)
    return counts, sha
