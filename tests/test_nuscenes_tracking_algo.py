"""The tracking metric's kernels: the component-wise assignment equals motmetrics' whole-matrix
SciPy solve (its twin here), ties included; thresholds and per-threshold metrics on hand cases."""

from __future__ import annotations

import numpy as np
import pytest

from fpeval.lsap import linear_sum_assignment
from fpeval.metrics.nuscenes_tracking.algo import assign_valid, compute_thresholds


def whole_matrix(cost: np.ndarray) -> np.ndarray:
    """motmetrics 1.4.0 ``lsa_solve_scipy``: fill invalid entries, solve, drop invalid pairs."""
    valid = np.isfinite(cost)
    if not valid.any():
        return np.zeros((0, 2), dtype=np.int64)
    c = np.abs(cost[valid]).max() + 1
    filled = np.where(valid, cost, 2 * min(cost.shape) * c + 1)
    pairs = linear_sum_assignment(filled)
    return pairs[valid[pairs[:, 0], pairs[:, 1]]]


@pytest.mark.parametrize("seed", range(3))
def test_component_assignment_equals_the_whole_matrix(seed):
    rng = np.random.default_rng(seed)
    for k in range(1500):
        g, p = rng.integers(1, 9, 2)
        if k % 3 == 0:
            d = rng.integers(0, 4, (g, p)) * 0.5  # equal distances: the fallback must decide
        else:
            d = rng.random((g, p)) * 2.5
        d[d >= 2.0] = np.nan
        d[rng.random((g, p)) < 0.5] = np.nan
        np.testing.assert_array_equal(assign_valid(d), whole_matrix(d), err_msg=f"case {k}\n{d}")


def test_single_rows_take_their_nearest_and_components_are_independent():
    d = np.full((3, 4), np.nan)
    d[0, 0], d[0, 1] = 0.7, 0.3        # one row, two columns: the nearer
    d[1, 2], d[2, 2], d[2, 3] = 1.0, 0.4, 1.5  # 2 x 2 component: (1, 2) + (2, 3) = 2.5 keeps both matched
    assert assign_valid(d).tolist() == [[0, 1], [1, 2], [2, 3]]


def test_thresholds_follow_the_devkit():
    # 4 GT boxes, TP scores 0.9, 0.8, 0.8, 0.1: recall 0.25 .. 1.0
    th, rec = compute_thresholds(np.array([0.8, 0.1, 0.9, 0.8]), 4, 0.1, 40)
    assert rec[0] == 1.0 and rec[-1] == 0.1 and len(th) == 40
    assert th[0] == pytest.approx(0.1) and th[-1] == 0.9
    assert np.isnan(compute_thresholds(np.array([0.5]), 20, 0.1, 40)[0][:30]).all()
