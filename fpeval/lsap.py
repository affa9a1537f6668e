"""Minimum-cost rectangular assignment taking SciPy's steps (``linear_sum_assignment``).

SciPy's ``rectangular_lsap.cpp`` (Crouse's shortest augmenting path, a Jonker-Volgenant variant):
a wide matrix is solved as given, a tall one transposed; each row's augmenting path scans the
remaining columns from the last to the first and, on equal path costs, prefers a free column;
duals are updated after each row. Following the same steps matters where several assignments
cost the same: CenterPoint's ``--hungarian`` tracker and motmetrics' matcher (its default solver
when only SciPy is installed) then pick what SciPy picks. SciPy is not an fpeval dependency; the
tests compare this against it (tests/test_lsap.py, in the oracle venv).

A leaf: the tracker (``fpeval.tracking``) and the tracking metric both use it.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _solve_wide(cost: np.ndarray) -> np.ndarray:
    """cost: (nr, nc) float64 with nr <= nc, finite. Returns col4row (nr,) int64."""
    nr, nc = cost.shape
    u = np.zeros(nr)
    v = np.zeros(nc)
    spc = np.empty(nc)
    path = np.full(nc, -1, dtype=np.int64)
    col4row = np.full(nr, -1, dtype=np.int64)
    row4col = np.full(nc, -1, dtype=np.int64)
    sr = np.zeros(nr, dtype=np.bool_)
    sc = np.zeros(nc, dtype=np.bool_)
    remaining = np.empty(nc, dtype=np.int64)
    for cur in range(nr):
        min_val = 0.0
        num_rem = nc
        for it in range(nc):
            remaining[it] = nc - it - 1
        sr[:] = False
        sc[:] = False
        spc[:] = np.inf
        i = cur
        sink = -1
        while sink == -1:
            index = -1
            lowest = np.inf
            sr[i] = True
            for it in range(num_rem):
                j = remaining[it]
                r = min_val + cost[i, j] - u[i] - v[j]
                if r < spc[j]:
                    path[j] = i
                    spc[j] = r
                if spc[j] < lowest or (spc[j] == lowest and row4col[j] == -1):
                    lowest = spc[j]
                    index = it
            min_val = lowest
            if min_val == np.inf:
                return np.full(nr, -2, dtype=np.int64)  # infeasible (cannot happen for finite costs)
            j = remaining[index]
            if row4col[j] == -1:
                sink = j
            else:
                i = row4col[j]
            sc[j] = True
            num_rem -= 1
            remaining[index] = remaining[num_rem]
        u[cur] += min_val
        for i in range(nr):
            if sr[i] and i != cur:
                u[i] += min_val - spc[col4row[i]]
        for j in range(nc):
            if sc[j]:
                v[j] -= min_val - spc[j]
        j = sink
        while True:
            i = path[j]
            row4col[j] = i
            prev = col4row[i]
            col4row[i] = j
            j = prev
            if i == cur:
                break
    return col4row


@njit(cache=True)
def lsap_pairs(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Numba-callable core: (N, M) finite float64 -> (rows, cols) (min(N, M),) int64, rows ascending."""
    n, m = cost.shape
    if n == 0 or m == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    if m < n:
        rows = _solve_wide(np.ascontiguousarray(cost.T))
        order = np.argsort(rows, kind="mergesort")
        return rows[order], order.astype(np.int64)
    return np.arange(n, dtype=np.int64), _solve_wide(np.ascontiguousarray(cost))


def linear_sum_assignment(cost: np.ndarray) -> np.ndarray:
    """Minimum-cost assignment of a (N, M) float64 matrix without NaN / -inf.

    Returns (min(N, M), 2) int64 ``[row, column]`` pairs sorted by row, the pairs SciPy's
    ``linear_sum_assignment(cost)`` returns (``np.array(...).T``, as CenterPoint uses them).
    """
    cost = np.ascontiguousarray(cost, dtype=np.float64)
    if cost.ndim != 2:
        raise ValueError("expected a matrix")
    if np.isnan(cost).any() or (cost == -np.inf).any():
        raise ValueError("matrix contains invalid numeric entries")
    rows, cols = lsap_pairs(cost)
    return np.stack([rows, cols], axis=1).astype(np.int64).reshape(-1, 2)
