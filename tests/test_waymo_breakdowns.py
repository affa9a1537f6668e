"""Every breakdown generator of the op (1.6.7) and their combinations, against the op itself.

The op gets arrays built here, independently of fpeval's preprocessing (0-point GT dropped,
difficulty resolved, SIGN left in, GT speed = the ``velocity`` column with unknown -> 0) and a
config whose ``breakdown_generator_ids`` are the combination under test. Every entry fpeval
reports must equal the op's entry of the same name exactly: TP / FP / FN at all 101 cutoffs,
AP, APH, precision, recall and precision_ha bit for bit.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from fpeval.metrics.waymo import evaluate
from fpeval.metrics.waymo.breakdowns import GENERATORS, parse_breakdown
from tests.oracles import run_oracle
from tests.waymo_breakdown_cases import breakdown_cases, quick_case

ALL_OFFICIAL = "range,velocity,size,one_shard,all_but_sign"
# Combinations given to both sides: fpeval keys (OBJECT_TYPE is always first in fpeval).
COMBINATIONS = (
    ALL_OFFICIAL,
    "velocity",
    "size,range",
    "all_but_sign,velocity,one_shard",
)


def _op_arrays(gt, pred, keys):
    ids = list(gt.frame_id.tolist())
    ids += [f for f in pred.frame_id.tolist() if f not in set(ids)]
    pos = {f: i for i, f in enumerate(ids)}
    g_frame = np.array([pos[f] for f in gt.frame_id.tolist()], dtype=np.int64)[gt.box_frame_index()]
    p_frame = np.array([pos[f] for f in pred.frame_id.tolist()], dtype=np.int64)[pred.box_frame_index()]
    pts = gt.boxes["num_points"]
    raw = gt.boxes["difficulty"].astype(np.int64)
    level = np.where(raw != 0, raw, np.where(pts <= 5, 2, 1))
    keep = pts > 0
    speed = gt.boxes["velocity"].astype(np.float32)
    speed[np.isnan(speed).any(axis=1)] = 0.0
    gens = [GENERATORS[k].op_name for k in keys]
    return {
        "gt_bbox": gt.boxes7()[keep].astype(np.float32),
        "gt_type": (gt.label[keep] + 1).astype(np.uint8),
        "gt_frame_id": g_frame[keep],
        "gt_difficulty": level[keep].astype(np.uint8),
        "gt_speed": speed[keep],
        "pred_bbox": pred.boxes7().astype(np.float32),
        "pred_type": (pred.label + 1).astype(np.uint8),
        "pred_frame_id": p_frame,
        "pred_score": pred.score.astype(np.float32),
        "pred_overlap_nlz": pred.boxes.get("overlap_nlz", np.zeros(pred.num_boxes, dtype=bool)),
        "generators": np.array(",".join(gens)),
    }


def _run(tmp, runs):
    """runs: [(gt, pred, op generator keys)] -> the op's outputs, one per run."""
    arrays = {"n_cases": np.array(len(runs))}
    for i, (gt, pred, keys) in enumerate(runs):
        for key, value in _op_arrays(gt, pred, keys).items():
            arrays[f"c{i}__{key}"] = value
    np.savez(tmp / "cases.npz", **arrays)
    run_oracle("waymo", "waymo_runner.py", tmp / "cases.npz", tmp / "out.json")
    return json.loads((tmp / "out.json").read_text())


def _assert_equal(name, res, op):
    """Every fpeval entry equals the op's entry of the same name, bit for bit."""
    names = op["names"]
    for e in res.entries:
        assert e.name in names, (name, e.name)
        i = names.index(e.name)
        pr = np.asarray(op["precision_recall"][i])
        pr_ha = np.asarray(op["precision_recall_ha"][i])
        for col, ours in ((2, e.tp), (3, e.fp), (4, e.fn)):
            np.testing.assert_array_equal(ours, pr[:, col].astype(np.int64), err_msg=f"{name} {e.name} col {col}")
        np.testing.assert_array_equal(e.precision.astype(np.float64), pr[:, 0], err_msg=f"{name} {e.name} P")
        np.testing.assert_array_equal(e.recall.astype(np.float64), pr[:, 1], err_msg=f"{name} {e.name} R")
        np.testing.assert_array_equal(e.precision_ha.astype(np.float64), pr_ha[:, 0], err_msg=f"{name} {e.name} PH")
        assert e.ap == op["ap"][i] and e.aph == op["aph"][i], (name, e.name, e.ap, op["ap"][i], e.aph, op["aph"][i])


def _reported(keys):
    """Entries fpeval reports for ``keys`` (per class: VEHICLE, PEDESTRIAN, CYCLIST; 2 levels)."""
    shards = {"object_type": 3, "range": 9, "velocity": 15, "size": 6, "one_shard": 1, "all_but_sign": 1}
    return 2 * sum(shards[k] for k in keys)


@pytest.mark.oracle
def test_quick_case_every_generator_equals_the_op(tmp_path):
    """Default tier: one small case touching every rule, all official generators at once."""
    gt, pred = quick_case()
    keys = parse_breakdown(ALL_OFFICIAL)
    op = _run(tmp_path, [(gt, pred, keys)])[0]
    res = evaluate(gt, pred, breakdown=ALL_OFFICIAL)
    assert len(res.entries) == _reported(keys) == 70
    _assert_equal("quick", res, op)
    # The case is not trivial: the VELOCITY and SIZE shards have real curves.
    vel = [e for e in res.entries if e.generator == "VELOCITY"]
    assert sum(0.05 < e.ap < 0.99 for e in vel) >= 4
    assert any(e.fp.sum() != 0 for e in res.entries if e.generator == "SIZE" and e.shard == "large")


@pytest.mark.oracle
@pytest.mark.slow
def test_sweep_every_generator_and_combination_equals_the_op(tmp_path):
    cases = breakdown_cases()
    runs, ours = [], []
    for name, gt, pred in cases:
        for combo in COMBINATIONS:
            keys = parse_breakdown(combo)
            op_keys = keys if combo != "velocity" else ("velocity",)  # the op without OBJECT_TYPE
            runs.append((gt, pred, op_keys))
            ours.append((f"{name} [{combo}]", evaluate(gt, pred, breakdown=combo), keys, op_keys))
    official = _run(tmp_path, runs)
    for (label, res, keys, op_keys), op in zip(ours, official, strict=True):
        assert len(res.entries) == _reported(keys)
        if op_keys != keys:
            res.entries = [e for e in res.entries if e.generator != "OBJECT_TYPE"]
        _assert_equal(label, res, op)
    aps = np.array([a for op in official for a in op["ap"]])
    assert ((aps > 0.05) & (aps < 0.99)).sum() > 200
