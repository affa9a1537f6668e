"""fpeval.lsap: SciPy's linear_sum_assignment steps, without SciPy."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from fpeval.lsap import linear_sum_assignment
from tests.oracles import run_oracle


def _brute_force_cost(cost: np.ndarray) -> float:
    n, m = cost.shape
    if n <= m:
        return min(sum(cost[i, c] for i, c in enumerate(cols)) for cols in itertools.permutations(range(m), n))
    return min(sum(cost[r, j] for j, r in enumerate(rows)) for rows in itertools.permutations(range(n), m))


@pytest.mark.parametrize("seed", range(4))
def test_optimal_on_random_rectangles(seed):
    rng = np.random.default_rng(seed)
    for _ in range(150):
        n, m = rng.integers(1, 6, 2)
        cost = rng.random((n, m)) * rng.choice([1.0, 1e3])
        if rng.random() < 0.3:
            cost[rng.random((n, m)) < 0.4] = 1e18
        pairs = linear_sum_assignment(cost)
        assert pairs.shape == (min(n, m), 2)
        assert (np.diff(pairs[:, 0]) > 0).all() and len(set(pairs[:, 1])) == len(pairs)
        assert cost[pairs[:, 0], pairs[:, 1]].sum() == pytest.approx(_brute_force_cost(cost), rel=1e-12)


def test_refuses_nan_and_handles_empty():
    with pytest.raises(ValueError, match="invalid numeric entries"):
        linear_sum_assignment(np.array([[np.nan, 1.0]]))
    assert linear_sum_assignment(np.zeros((0, 3))).shape == (0, 2)


def _tie_matrices(seed: int, count: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(count):
        n, m = rng.integers(1, 8, 2)
        kind = k % 4
        if kind == 0:
            c = rng.integers(0, 3, (n, m)).astype(float)  # many equal-cost optima
        elif kind == 1:
            c = rng.random((n, m))
        elif kind == 2:
            c = np.where(rng.random((n, m)) < 0.4, 1e18, rng.random((n, m)) * 4)  # the tracker's invalid pairs
        else:
            c = np.where(rng.random((n, m)) < 0.5, 1e18 + rng.integers(0, 3, (n, m)) * 256.0,
                         rng.integers(0, 2, (n, m)).astype(float))
        out.append(c)
    return out


@pytest.mark.oracle
def test_same_pairs_as_scipy_on_ties(tmp_path):
    """Where several assignments cost the same, the same one as SciPy (oracle venv)."""
    mats = _tie_matrices(7, 2000)
    np.savez(tmp_path / "in.npz", *mats)
    run_oracle("nuscenes-tracking", "scipy_lsap_runner.py", tmp_path / "in.npz", tmp_path / "out.npz")
    theirs = np.load(tmp_path / "out.npz")
    bad = [i for i, c in enumerate(mats) if not np.array_equal(linear_sum_assignment(c), theirs[f"arr_{i}"])]
    assert not bad, f"{len(bad)} of {len(mats)} differ, first {bad[:5]}"
