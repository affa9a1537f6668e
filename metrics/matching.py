"""Maximum-weight bipartite assignment on integer weights, as the Waymo metrics op does it.

:func:`hungarian` is a line-by-line port of Kuhn–Munkres as written in the official
``waymo_open_dataset/metrics/hungarian.cc`` (alternating tree grown from the first unmatched row,
neighbours scanned in column order, the first new neighbour taken, labels improved by the minimum
slack). Following the same steps matters: when several assignments have the same total weight,
the op's choice decides which prediction becomes the true positive, and that changes APH.

:func:`max_weight_matching` is the op's ``HungarianMatcher::Match`` on a rectangular weight matrix:
pad to a square of zeros, solve, drop the pairs of weight 0 (the op drops pairs that fail
``CanMatch``; every pair that passes has weight >= 0.5e6).

:func:`matching_is_unique` tells whether a maximum-weight matching is the only one: the Waymo
metric solves small connected components on their own and relies on it to know when that is
guaranteed to give the op's answer (see metrics/waymo/measurements.py).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def hungarian(edge: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kuhn–Munkres maximum-weight perfect assignment of a square integer matrix.

    edge: (n, n) int64, n >= 1. Returns ``perm`` (n,) int64 (row i -> column perm[i]) and the
    final feasible labels ``lx`` (n,), ``ly`` (n,) int64 (lx[i] + ly[j] >= edge[i, j], with
    equality on the assignment). Same steps, hence same tie choices, as the official hungarian.cc.
    """
    n = edge.shape[0]
    lx = np.zeros(n, dtype=np.int64)
    ly = np.zeros(n, dtype=np.int64)
    for i in range(n):
        m = edge[i, 0]
        for j in range(1, n):
            if edge[i, j] > m:
                m = edge[i, j]
        lx[i] = m if m > 0 else 0
    # Matching: p[i] = column of row i, ip[j] = row of column j (-1 = free).
    p = np.full(n, -1, dtype=np.int64)
    ip = np.full(n, -1, dtype=np.int64)
    # Alternating tree: S rows (S[0] root), T columns with parentT (index into S);
    # N = columns reachable from S in the equality subgraph, with parentN.
    S = np.empty(n, dtype=np.int64)
    T = np.empty(n, dtype=np.int64)
    in_T = np.zeros(n, dtype=np.bool_)
    parentT = np.empty(n, dtype=np.int64)
    N = np.empty(n, dtype=np.int64)
    in_N = np.zeros(n, dtype=np.bool_)
    parentN = np.empty(n, dtype=np.int64)
    while True:
        i = 0
        while i < n and p[i] != -1:
            i += 1
        if i == n:
            return p, lx, ly
        ns = 0
        nt = 0
        in_T[:] = False
        S[ns] = i
        ns += 1
        # FindNeighbours(S) == clear N, AddNeighbours(S[0], 0)
        nn = 0
        in_N[:] = False
        for j in range(n):
            if lx[i] + ly[j] == edge[i, j] and not in_N[j]:
                in_N[j] = True
                N[nn] = j
                parentN[nn] = 0
                nn += 1
        while True:
            # N == T: same size and every member of N is in T.
            same = nn == nt
            if same:
                for k in range(nn):
                    if not in_T[N[k]]:
                        same = False
                        break
            if same:
                a = np.iinfo(np.int64).max
                for ii in range(ns):
                    r = S[ii]
                    for j in range(n):
                        if not in_T[j]:
                            slack = lx[r] + ly[j] - edge[r, j]
                            if slack < a:
                                a = slack
                for ii in range(ns):
                    lx[S[ii]] -= a
                for k in range(nt):
                    ly[T[k]] += a
                nn = 0
                in_N[:] = False
                for ii in range(ns):
                    r = S[ii]
                    for j in range(n):
                        if lx[r] + ly[j] == edge[r, j] and not in_N[j]:
                            in_N[j] = True
                            N[nn] = j
                            parentN[nn] = ii
                            nn += 1
            # PickY: the first member of N (insertion order) not in T.
            jj = 0
            while in_T[N[jj]]:
                jj += 1
            j = N[jj]
            in_T[j] = True
            T[nt] = j
            parentT[nt] = parentN[jj]
            nt += 1
            z = ip[j]
            if z == -1:
                # AugmentMatching: walk from the leaf T[nt-1] back to the root S[0].
                jcur = T[nt - 1]
                for k in range(nt - 1, -1, -1):
                    if T[k] == jcur:
                        sidx = parentT[k]
                        r = S[sidx]
                        tmp_j = p[r]
                        p[r] = jcur
                        ip[jcur] = r
                        jcur = tmp_j
                        if sidx == 0:
                            break
                break
            S[ns] = z
            ns += 1
            for jn in range(n):
                if lx[z] + ly[jn] == edge[z, jn] and not in_N[jn]:
                    in_N[jn] = True
                    N[nn] = jn
                    parentN[nn] = ns - 1
                    nn += 1


@njit(cache=True)
def max_weight_matching(weights: np.ndarray) -> np.ndarray:
    """The op's Hungarian matcher on a rectangular matrix.

    weights: (P, G) int64 >= 0 (0 = cannot match). Returns (P,) int64: the matched column of
    each row, -1 if unmatched or matched with weight 0.
    """
    n_rows, n_cols = weights.shape
    out = np.full(n_rows, -1, dtype=np.int64)
    if n_rows == 0 or n_cols == 0:
        return out
    n = max(n_rows, n_cols)
    edge = np.zeros((n, n), dtype=np.int64)
    for i in range(n_rows):  # a loop, not slice assignment: far cheaper to compile
        for j in range(n_cols):
            edge[i, j] = weights[i, j]
    perm, _, _ = hungarian(edge)
    for i in range(n_rows):
        j = perm[i]
        if j < n_cols and weights[i, j] > 0:
            out[i] = j
    return out


@njit(cache=True)
def matching_weight(weights: np.ndarray, match: np.ndarray) -> np.int64:
    """Sum of weights[i, match[i]] over matched rows."""
    total = np.int64(0)
    for i in range(match.shape[0]):
        if match[i] >= 0:
            total += weights[i, match[i]]
    return total


@njit(cache=True)
def matching_is_unique(weights: np.ndarray, match: np.ndarray) -> bool:
    """True if ``match`` is the only maximum-weight matching of ``weights`` (pairs of weight > 0).

    weights: (P, G) int64 >= 0; match: (P,) from :func:`max_weight_matching`. Another matching
    of the same weight must leave out some pair of ``match`` (it cannot be a strict superset:
    every pair adds weight), so ``match`` is unique iff removing any one of its pairs lowers the
    best total.
    """
    best = matching_weight(weights, match)
    w = weights.copy()
    for i in range(match.shape[0]):
        j = match[i]
        if j < 0:
            continue
        saved = w[i, j]
        w[i, j] = 0
        alt = max_weight_matching(w)
        if matching_weight(w, alt) == best:
            return False
        w[i, j] = saved
    return True
