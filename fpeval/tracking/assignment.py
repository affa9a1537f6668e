"""The two assignments of CenterPoint's trackers: greedy by row, and min-cost (SciPy's LSAP).

:func:`greedy_assignment` is ``track_utils.greedy_assignment``: rows in order, each takes the
column of its smallest cost (the first one on ties, NumPy ``argmin``: a NaN wins at once) when
that cost is below 1e16, and the column is then closed (set to 1e18).

:func:`linear_sum_assignment` (from the leaf :mod:`fpeval.lsap`) takes the same steps as SciPy's,
which CenterPoint's ``--hungarian`` calls.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fpeval.lsap import linear_sum_assignment

__all__ = ["greedy_assignment", "linear_sum_assignment"]


@njit(cache=True)
def greedy_assignment(cost: np.ndarray) -> np.ndarray:
    """cost: (N, M) float64 (modified in place: matched columns set to 1e18). Returns (K, 2)
    int64 ``[row, column]`` pairs in row order."""
    n, m = cost.shape
    out = np.empty((min(n, m) if m > 0 else 0, 2), dtype=np.int64)
    k = 0
    if m == 0:
        return out[:0]
    for i in range(n):
        j = 0
        best = cost[i, 0]
        if best == best:
            for c in range(1, m):
                v = cost[i, c]
                if v != v:  # argmin stops at the first NaN
                    j = c
                    best = v
                    break
                if v < best:
                    best = v
                    j = c
        if best < 1e16:
            for r in range(n):
                cost[r, j] = 1e18
            out[k, 0] = i
            out[k, 1] = j
            k += 1
    return out[:k]


def warm_up() -> None:
    """Compile / load the kernels (a tiny call of each)."""
    greedy_assignment(np.zeros((1, 1)))
    linear_sum_assignment(np.zeros((2, 1)))
