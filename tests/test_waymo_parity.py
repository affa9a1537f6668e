"""fpeval's Waymo metric against the official op (1.6.7) on generated cases.

All cases go to the oracle in one subprocess (TF import costs seconds). The op gets arrays built
here, independently of fpeval's preprocessing: 0-point GT dropped, difficulty resolved by the
case's rule, SIGN left in (the op gives it its own shard), frame ids = position in the union of
frames. Counts must agree exactly at all 101 cutoffs; AP / APH / P / R within 1e-6; the RANGE
breakdown is included in every case.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from fpeval.metrics.waymo import evaluate
from tests.conftest import full_tier
from tests.oracles import run_oracle
from tests.waymo_cases import parity_cases

pytestmark = pytest.mark.oracle

ATOL = 1e-6


def _legacy_ap_float64(precision, recall, delta=0.05, err=1e-6):
    """The <= 1.3 integration written from its description (float64), for --legacy-ap."""
    rp = {0.0: 1.0, 1.0: 0.0}
    for p, r in zip(precision, recall, strict=True):
        rp[float(r)] = max(rp.get(float(r), 0.0), float(p))
    last, maxp, pts = 1.0, 0.0, []
    for r in sorted(rp, reverse=True):
        while last - r > delta + err:
            last -= delta
            pts.append([maxp, last])
        maxp = max(maxp, rp[r])
        pts.append([maxp, r])
        last = r
    pts[-1][0] = pts[-2][0]
    return sum(0.5 * (pts[i - 1][1] - pts[i][1]) * (pts[i - 1][0] + pts[i][0]) for i in range(1, len(pts)))


def _op_arrays(rule, gt, pred):
    ids = list(gt.frame_id.tolist())
    ids += [f for f in pred.frame_id.tolist() if f not in set(ids)]
    pos = {f: i for i, f in enumerate(ids)}
    g_frame = np.array([pos[f] for f in gt.frame_id.tolist()], dtype=np.int64)[gt.box_frame_index()]
    p_frame = np.array([pos[f] for f in pred.frame_id.tolist()], dtype=np.int64)[pred.box_frame_index()]
    pts = gt.boxes["num_points"]
    raw = gt.boxes["difficulty"].astype(np.int64)
    by_points = np.where(pts <= 5, 2, 1)
    level = by_points if rule == "centerpoint" else np.where(raw != 0, raw, by_points)
    keep = pts > 0
    return {
        "gt_bbox": gt.boxes7()[keep].astype(np.float32),
        "gt_type": (gt.label[keep] + 1).astype(np.uint8),
        "gt_frame_id": g_frame[keep],
        "gt_difficulty": level[keep].astype(np.uint8),
        "pred_bbox": pred.boxes7().astype(np.float32),
        "pred_type": (pred.label + 1).astype(np.uint8),
        "pred_frame_id": p_frame,
        "pred_score": pred.score.astype(np.float32),
        "pred_overlap_nlz": pred.boxes.get("overlap_nlz", np.zeros(pred.num_boxes, dtype=bool)),
        "range": np.array(1),
    }


#: The cases of the default tier (both difficulty rules, crowds, duplicates, score ties, the
#: range shards, signs); the full tier sends every case (tests/conftest.full_tier).
QUICK = ("realistic-0", "realistic-1", "crowd-small", "duplicates-0", "score-ties-coarse", "range-straddle-0", "signs")


@pytest.fixture(scope="module")
def parity(request, tmp_path_factory):
    cases = parity_cases()
    if not full_tier(request):
        cases = [c for c in cases if c[0] in QUICK]
        assert len(cases) == len(QUICK)
    arrays = {"n_cases": np.array(len(cases))}
    for i, (_name, rule, gt, pred) in enumerate(cases):
        for key, value in _op_arrays(rule, gt, pred).items():
            arrays[f"c{i}__{key}"] = value
    tmp = tmp_path_factory.mktemp("waymo-parity")
    np.savez(tmp / "cases.npz", **arrays)
    run_oracle("waymo", "waymo_runner.py", tmp / "cases.npz", tmp / "out.json")
    official = json.loads((tmp / "out.json").read_text())
    ours = [evaluate(gt, pred, breakdown="range", difficulty_rule=rule) for _n, rule, gt, pred in cases]
    legacy = [evaluate(gt, pred, breakdown="range", difficulty_rule=rule, legacy_ap=True) for _n, rule, gt, pred in cases]
    return cases, official, ours, legacy


@pytest.mark.slow  # a property of the whole sweep (full tier)
def test_there_are_at_least_30_cases(parity):
    cases, official, _, _ = parity
    assert len(cases) >= 30 and len(official) == len(cases)


def test_counts_exact_at_every_cutoff(parity):
    cases, official, ours, _ = parity
    for (name, rule, _g, _p), op, res in zip(cases, official, ours, strict=True):
        assert len(res.entries) == 24
        for e in res.entries:
            pr = np.asarray(op["precision_recall"][op["names"].index(e.name)])
            for col, ours_counts in ((2, e.tp), (3, e.fp), (4, e.fn)):
                np.testing.assert_array_equal(ours_counts, pr[:, col].astype(np.int64), err_msg=f"{name} ({rule}) {e.name} col {col}")


def test_ap_aph_and_curves_within_1e6(parity):
    cases, official, ours, _ = parity
    worst = 0.0
    for (name, _rule, _g, _p), op, res in zip(cases, official, ours, strict=True):
        for e in res.entries:
            i = op["names"].index(e.name)
            pr = np.asarray(op["precision_recall"][i])
            pr_ha = np.asarray(op["precision_recall_ha"][i])
            assert abs(e.ap - op["ap"][i]) <= ATOL, (name, e.name, e.ap, op["ap"][i])
            assert abs(e.aph - op["aph"][i]) <= ATOL, (name, e.name, e.aph, op["aph"][i])
            np.testing.assert_allclose(e.precision, pr[:, 0], atol=ATOL, rtol=0)
            np.testing.assert_allclose(e.recall, pr[:, 1], atol=ATOL, rtol=0)
            np.testing.assert_allclose(e.precision_ha, pr_ha[:, 0], atol=ATOL, rtol=0)
            worst = max(worst, abs(e.ap - op["ap"][i]), abs(e.aph - op["aph"][i]))
    print(f"max |dAP|, |dAPH| over {len(cases)} cases x 24 entries: {worst:.3g}")


@pytest.mark.slow  # a property of the whole sweep (full tier)
def test_cases_are_not_trivial(parity):
    """The suite must exercise real curves: many entries with AP strictly between 0 and 1."""
    _, official, _, _ = parity
    aps = np.array([a for op in official for a in op["ap"]])
    assert ((aps > 0.05) & (aps < 0.99)).sum() > 100


def test_legacy_ap_matches_the_legacy_formula_on_the_op_curves(parity):
    cases, official, _, legacy = parity
    for (name, _r, _g, _p), op, res in zip(cases, official, legacy, strict=True):
        for e in res.entries:
            i = op["names"].index(e.name)
            pr = np.asarray(op["precision_recall"][i])
            pr_ha = np.asarray(op["precision_recall_ha"][i])
            assert abs(e.ap - _legacy_ap_float64(pr[:, 0], pr[:, 1])) <= 2e-6, (name, e.name)
            assert abs(e.aph - _legacy_ap_float64(pr_ha[:, 0], pr_ha[:, 1])) <= 2e-6, (name, e.name)
