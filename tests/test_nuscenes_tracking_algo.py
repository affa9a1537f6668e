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


def _random_class_frames(rng, n_frames=30, n_obj=6, n_hyp=9):
    """Objects present over runs of frames, hypotheses following them with holes, switches and clutter."""
    frames = []
    for _ in range(n_frames):
        oids = sorted(rng.choice(n_obj, rng.integers(0, n_obj + 1), replace=False).tolist())
        hids = sorted(rng.choice(n_hyp, rng.integers(0, n_hyp + 1), replace=False).tolist())
        d = rng.random((len(oids), len(hids))) * 3.0
        if rng.random() < 0.3:
            d = np.round(d * 2) / 2  # equal distances
        d[d >= 2.0] = np.nan
        frames.append((oids, hids, d))
    return frames


@pytest.mark.parametrize("seed", range(8))
def test_match_frames_equals_its_twin(seed):
    from fpeval.metrics.nuscenes_tracking.algo import match_frames
    from tests.nusc_tracking_twin import events, metrics

    rng = np.random.default_rng(seed)
    frames = _random_class_frames(rng)
    want = metrics(events(frames, lambda d: whole_matrix(d).tolist()))
    g_off = np.concatenate([[0], np.cumsum([len(f[0]) for f in frames])]).astype(np.int64)
    p_off = np.concatenate([[0], np.cumsum([len(f[1]) for f in frames])]).astype(np.int64)
    d_off = np.concatenate([[0], np.cumsum([d.size for _, _, d in frames])]).astype(np.int64)
    g_obj = np.array([o for f in frames for o in f[0]], dtype=np.int64)
    p_hyp = np.array([h for f in frames for h in f[1]], dtype=np.int64)
    d_flat = np.concatenate([d.ravel() for _, _, d in frames]) if d_off[-1] else np.zeros(0)
    counts, sum_d, freq, tracked, frag, tid, lgd, _ = match_frames(
        g_off, g_obj, p_off, p_hyp, np.zeros(len(p_hyp)), np.ones(len(p_hyp), dtype=bool), d_off, d_flat,
        int(g_obj.max()) + 1, int(p_hyp.max()) + 1, False)
    assert counts[:5].tolist() == [want["frames"], want["match"], want["switch"], want["fp"], want["miss"]]
    assert sum_d == pytest.approx(want["sum_d"], rel=1e-12, abs=1e-12)
    present = freq > 0
    ratio = tracked[present] / freq[present]
    assert int((ratio >= 0.8).sum()) == want["mt"] and int((ratio < 0.2).sum()) == want["ml"]
    assert int(frag.sum()) == want["frag"]
    m = tracked[present] > 0
    assert (np.sum(tid[present][m] * 0.5) / m.sum() if m.any() else np.nan) == pytest.approx(want["tid"], nan_ok=True)
    assert (np.sum(lgd[present][m] * 0.5) / m.sum() if m.any() else np.nan) == pytest.approx(want["lgd"], nan_ok=True)
    assert want["switch"] > 0 or seed > 3  # the cases carry ID switches
