"""fpeval's nuScenes metric against the official devkit 1.2.0 (oracle venv, one subprocess).

Generated dataroots (v1.0-trainval with val / train / a custom splits.json split, v1.0-mini with
mini_val / mini_train) and ~40 results files: informative, random, constant and inverse scores,
score ties, shuffled and ordered keys, perfect copies (with 0-point and in-rack boxes), num_pts
given, out-of-range boxes, NaN velocities, wrong attributes, tilted quaternions, duplicates,
missing scores, custom configs. Every AP must be identical, every TP error / NDS within 1e-9
with NaN in the same places, the details curves equal; devkit errors must be fpeval errors.
"""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest

from fpeval import dataset
from fpeval.converters.nuscenes_results import read_results
from fpeval.converters.nuscenes_tables import convert_tables
from fpeval.errors import InputError
from fpeval.metrics.nuscenes import evaluate, load_config
from fpeval.metrics.nuscenes.config import DEFAULT_CONFIG
from fpeval.synthetic_nuscenes import (
    NuScenesSpec,
    ResultsSpec,
    scene_names,
    synthetic_results,
    write_dataroot,
    write_results,
)
from tests.oracles import oracle_python, run_oracle

pytestmark = pytest.mark.oracle

TP_TOL = 1e-9
EXACT = dict(recall=0, center_sigma=0, size_sigma=0, yaw_sigma=0, velocity_sigma=0, false_positives=0, nan_velocity=0, wrong_attribute=0)
PERFECT = ResultsSpec(**{**EXACT, "recall": 1.0}, score_decimals=None, shuffle_samples=False)


# ---- result document edits ---------------------------------------------------------------------
def _boxes(doc):
    for boxes in doc["results"].values():
        yield from boxes


def set_scores(fn):
    def edit(doc, rng):
        for b in _boxes(doc):
            b["detection_score"] = fn(b["detection_score"], rng)
        return doc
    return edit


def flip_yaw(doc, rng):
    for b in _boxes(doc):
        w, x, y, z = b["rotation"]
        b["rotation"] = [-z, y, -x, w]  # q * (0, 0, 0, 1): +pi about the box's z
    return doc


def scale_size(doc, rng):
    for b in _boxes(doc):
        b["size"] = [s * 1.2 for s in b["size"]]
    return doc


def nan_velocity(doc, rng):
    for b in _boxes(doc):
        b["velocity"] = [math.nan, math.nan]
    return doc


def shift(doc, rng):
    for b in _boxes(doc):
        b["translation"][0] += 0.7
    return doc


def duplicates(below: bool):
    def edit(doc, rng):
        for token, boxes in doc["results"].items():
            dups = [dict(b, detection_score=b["detection_score"] - 1.5 if below else b["detection_score"] + 1.5) for b in boxes]
            doc["results"][token] = boxes + dups
        return doc
    return edit


def drop_class(name):
    def edit(doc, rng):
        for token, boxes in doc["results"].items():
            doc["results"][token] = [b for b in boxes if b["detection_name"] != name]
        return doc
    return edit


def drop_some_scores(doc, rng):
    for b in _boxes(doc):
        if rng.random() < 0.3:
            del b["detection_score"]
    return doc


def shuffle_boxes(doc, rng):
    for token, boxes in doc["results"].items():
        doc["results"][token] = [boxes[i] for i in rng.permutation(len(boxes))]
    return doc


def single_far_box(doc, rng):
    tokens = list(doc["results"])
    b = next(_boxes(doc))
    for t in tokens:
        doc["results"][t] = []
    doc["results"][tokens[0]] = [dict(b, translation=[b["translation"][0] + 900, b["translation"][1], 0.0])]
    return doc


def all_empty(doc, rng):
    for t in doc["results"]:
        doc["results"][t] = []
    return doc


def missing_sample(doc, rng):
    del doc["results"][next(iter(doc["results"]))]
    return doc


def too_many_boxes(doc, rng):
    token = next(iter(doc["results"]))
    b = next(_boxes(doc))
    doc["results"][token] = [dict(b) for _ in range(501)]
    return doc


def midpoints(doc, rng):
    """Extra predictions exactly half-way between consecutive boxes of a class: distance ties."""
    for token, boxes in doc["results"].items():
        extra = []
        for a, b in zip(boxes[:-1], boxes[1:], strict=True):
            if a["detection_name"] == b["detection_name"]:
                mid = [(p + q) / 2 for p, q in zip(a["translation"], b["translation"], strict=True)]
                extra.append(dict(a, translation=mid, detection_score=0.5))
        doc["results"][token] = (boxes + extra)[:500]
    return doc


CUSTOM_CFG = {
    "class_range": {"pedestrian": 35, "car": 45, "truck": 55, "bus": 50, "trailer": 40, "construction_vehicle": 50,
                    "motorcycle": 30, "bicycle": 40, "traffic_cone": 25, "barrier": 35},
    "dist_fcn": "center_distance", "dist_ths": [0.25, 1.0, 3.0], "dist_th_tp": 1.0, "min_recall": 0.2,
    "min_precision": 0.05, "max_boxes_per_sample": 500, "mean_ap_weight": 3,
}

# name: (gt key, ResultsSpec, edits, config or None, expect "ok" | "error" | "empty")
CASES = {
    "informative": ("val", ResultsSpec(seed=1), [], None),
    "informative_float32_scores": ("val", ResultsSpec(seed=2, score_decimals=None), [], None),
    "ties_one_decimal": ("val", ResultsSpec(seed=3, score_decimals=1), [], None),
    "random_scores": ("val", ResultsSpec(seed=4), [set_scores(lambda s, r: float(r.random()))], None),
    "constant_scores": ("val", ResultsSpec(seed=5), [set_scores(lambda s, r: 0.5)], None),
    "inverse_scores": ("val", ResultsSpec(seed=6), [set_scores(lambda s, r: 1.0 - s)], None),
    "ordered_keys": ("val", ResultsSpec(seed=7, shuffle_samples=False), [], None),
    "shuffled_boxes_ties": ("val", ResultsSpec(seed=8, score_decimals=1), [shuffle_boxes], None),
    "perfect": ("val", PERFECT, [], None),
    "perfect_num_pts_all": ("val", ResultsSpec(**{**EXACT, "recall": 1.0}, num_pts="all"), [], None),
    "num_pts_some": ("val", ResultsSpec(seed=9, num_pts="some"), [], None),
    "perfect_tied": ("val", PERFECT, [set_scores(lambda s, r: 0.5)], None),
    "perfect_yaw_flip": ("val", PERFECT, [flip_yaw], None),
    "perfect_size_x1.2": ("val", PERFECT, [scale_size], None),
    "perfect_velocity_nan": ("val", PERFECT, [nan_velocity], None),
    "perfect_shift_0.7": ("val", PERFECT, [shift], None),
    "perfect_no_car": ("val", PERFECT, [drop_class("car")], None),
    "perfect_duplicates_below": ("val", PERFECT, [duplicates(True)], None),
    "perfect_duplicates_above": ("val", PERFECT, [duplicates(False)], None),
    "perfect_score_zero": ("val", PERFECT, [set_scores(lambda s, r: 0.0)], None),
    "wrong_attributes": ("val", ResultsSpec(seed=10, wrong_attribute=1.0), [], None),
    "nan_velocities": ("val", ResultsSpec(seed=11, nan_velocity=0.5), [], None),
    "tilted_quaternions": ("val", ResultsSpec(seed=12, tilt=0.05), [], None),
    "many_false_positives": ("val", ResultsSpec(seed=13, false_positives=80), [], None),
    "noisy_centres": ("val", ResultsSpec(seed=14, center_sigma=1.5), [], None),
    "missing_scores": ("val", ResultsSpec(seed=15), [drop_some_scores], None),
    "negative_scores_on_perfect": ("val", PERFECT, [set_scores(lambda s, r: s - 0.5)], None),
    "distance_ties": ("val", ResultsSpec(seed=16, center_sigma=0.0), [midpoints], None),
    "custom_config": ("val", ResultsSpec(seed=17), [], CUSTOM_CFG),
    "custom_config_perfect": ("val", PERFECT, [], CUSTOM_CFG),
    "single_far_box": ("val", ResultsSpec(seed=18), [single_far_box], None),
    "train_split": ("train", ResultsSpec(seed=19), [], None),
    "custom_split": ("custom", ResultsSpec(seed=20), [], None),
    "custom_split_ties": ("custom", ResultsSpec(seed=21, score_decimals=1), [], None),
    "mini_val": ("mini_val", ResultsSpec(seed=22), [], None),
    "mini_val_perfect": ("mini_val", PERFECT, [], None),
    "mini_train_perfect": ("mini_train", PERFECT, [], None),
    "mini_train_constant": ("mini_train", ResultsSpec(seed=23), [set_scores(lambda s, r: 0.25)], None),
    # devkit crashes: fpeval must refuse too (or, for all-empty, return the documented zeros)
    "all_empty": ("val", ResultsSpec(seed=24), [all_empty], None),
    "missing_sample": ("val", ResultsSpec(seed=25), [missing_sample], None),
    "too_many_boxes": ("val", ResultsSpec(seed=26), [too_many_boxes], None),
}
EXPECT = {"all_empty": "empty", "missing_sample": "error", "too_many_boxes": "error",
          # -1.0 scores before a recall < 1 tail: the devkit's descending-confidence assertion fails
          "missing_scores": "error"}


@pytest.fixture(scope="module")
def parity(request, tmp_path_factory):
    oracle_python("nuscenes")  # skip early when the venv is absent
    tmp = tmp_path_factory.mktemp("nusc_parity")
    trainval, mini = tmp / "trainval", tmp / "mini"
    spec_tv = NuScenesSpec(version="v1.0-trainval", scenes={"val": 4, "train": 2}, samples_per_scene=10, annotations_per_sample=35, seed=5)
    spec_mini = NuScenesSpec(version="v1.0-mini", scenes={"mini_val": 2, "mini_train": 2}, samples_per_scene=8, annotations_per_sample=30, seed=6, grouped_annotations=False)
    write_dataroot(trainval, spec_tv)
    write_dataroot(mini, spec_mini)
    names = scene_names(spec_tv)
    # a custom split mixing a val and a train scene, listed out of table order
    (trainval / "v1.0-trainval" / "splits.json").write_text(json.dumps({"my_split": [names[-1], names[1]]}))
    roots = {"val": (trainval, "v1.0-trainval", "val"), "train": (trainval, "v1.0-trainval", "train"),
             "custom": (trainval, "v1.0-trainval", "my_split"), "mini_val": (mini, "v1.0-mini", "mini_val"),
             "mini_train": (mini, "v1.0-mini", "mini_train")}
    gts = {key: convert_tables(root, version, split) for key, (root, version, split) in roots.items()}
    # results for the custom split also carry samples outside it (the devkit ignores them)
    results_gt = dict(gts, custom=gts["val"])

    # only the cases this session's tests read go to the devkit (the quick ones in the default tier)
    wanted = {item.callspec.params["name"] for item in request.session.items
              if getattr(item, "originalname", None) == "test_parity" and getattr(item, "module", None) is request.module}
    wanted |= {"informative"}  # test_cli_scores_results_json_like_the_devkit
    cases, docs = [], {}
    for name, (key, spec, edits, cfg) in CASES.items():
        if name not in wanted:
            continue
        src = gts[key] if key != "custom" else dataset.concatenate([gts["custom"], _others(gts["val"], gts["custom"])])
        doc = synthetic_results(src, spec)
        rng = np.random.default_rng(abs(hash(name)) % 2**32)
        for edit in edits:
            doc = edit(copy.deepcopy(doc), rng)
        path = tmp / f"{name}.json"
        write_results(path, doc)
        root, version, split = roots[key]
        case = {"name": name, "dataroot": str(root), "version": version, "eval_set": split, "result_path": str(path)}
        if cfg is not None:
            cfg_path = tmp / f"{name}_cfg.json"
            cfg_path.write_text(json.dumps(cfg))
            case["config_path"] = str(cfg_path)
        cases.append(case)
        docs[name] = doc
    del results_gt
    cases_path, out_path = tmp / "cases.json", tmp / "oracle.json"
    cases_path.write_text(json.dumps(cases))
    run_oracle("nuscenes", "nuscenes_eval_runner.py", cases_path, out_path)
    return {"cases": {c["name"]: c for c in cases}, "gts": gts, "oracle": json.loads(out_path.read_text()), "tmp": tmp}


def _others(val, custom):
    """The val samples that are not in the custom split (extra samples in its results)."""
    keep = ~np.isin(val.frame_id, custom.frame_id)
    sub = val.select_boxes(np.repeat(keep, np.diff(val.frame_offsets)))
    counts = np.diff(sub.frame_offsets)[keep]
    return dataset.make_dataset(sub.meta, {k: v[keep] for k, v in sub.frames.items()}, sub.boxes,
                                frame_offsets=np.concatenate([[0], np.cumsum(counts)]), racks={k: v[:0] for k, v in sub.racks.items()})


def _fpeval(parity, name):
    case = parity["cases"][name]
    key = CASES[name][0]
    gt = parity["gts"][key]
    cfg = load_config(case.get("config_path") or DEFAULT_CONFIG)
    pred = read_results(case["result_path"], gt)
    return evaluate(gt, pred, cfg, gt_source="gt", pred_source=case["result_path"]), pred, gt, cfg


def _assert_close(ours, theirs, where):
    if theirs is None or (isinstance(theirs, float) and math.isnan(theirs)):
        assert math.isnan(ours), f"{where}: devkit NaN, fpeval {ours}"
    else:
        assert not math.isnan(ours) and abs(ours - theirs) <= TP_TOL, f"{where}: fpeval {ours!r} devkit {theirs!r}"


#: The cases of the default tier: an ordinary one and an error path; the full tier runs all.
QUICK = ("informative", "missing_sample")


@pytest.mark.parametrize("name", [n if n in QUICK else pytest.param(n, marks=pytest.mark.slow) for n in CASES])
def test_parity(parity, name):
    oracle = parity["oracle"][name]
    expect = EXPECT.get(name, "ok")
    if expect == "error":
        assert "error" in oracle, oracle
        with pytest.raises(InputError):
            _fpeval(parity, name)
        return
    if expect == "empty":
        assert "Invalid box type: None" in oracle["error"]
        result = _fpeval(parity, name)[0]
        assert result.all_empty and result.mean_ap == 0 and result.nd_score == 0
        return
    assert "error" not in oracle, oracle["error"]
    result, pred, gt, cfg = _fpeval(parity, name)
    ours, theirs = result.summary(), oracle["summary"]
    assert list(ours["label_aps"]) == list(theirs["label_aps"])
    for c, aps in theirs["label_aps"].items():
        assert list(ours["label_aps"][c]) == list(aps)
        for th, ap in aps.items():
            assert ours["label_aps"][c][th] == ap, f"AP {c}@{th}: fpeval {ours['label_aps'][c][th]!r} devkit {ap!r}"
        assert ours["mean_dist_aps"][c] == theirs["mean_dist_aps"][c]
        for m, err in theirs["label_tp_errors"][c].items():
            _assert_close(ours["label_tp_errors"][c][m], err, f"{c} {m}")
    assert ours["mean_ap"] == theirs["mean_ap"]
    for m in theirs["tp_errors"]:
        _assert_close(ours["tp_errors"][m], theirs["tp_errors"][m], f"m{m}")
        _assert_close(ours["tp_scores"][m], theirs["tp_scores"][m], f"score {m}")
    _assert_close(ours["nd_score"], theirs["nd_score"], "NDS")
    assert ours["cfg"] == theirs["cfg"] and ours["meta"] == theirs["meta"]

    details, their_details = result.details(), oracle["details"]
    assert list(details) == list(their_details)
    for key, curves in their_details.items():
        for curve in ("recall", "precision", "confidence"):
            np.testing.assert_array_equal(details[key][curve], curves[curve], err_msg=f"{key} {curve}")
        for curve in ("trans_err", "vel_err", "scale_err", "orient_err", "attr_err"):
            np.testing.assert_allclose(details[key][curve], curves[curve], rtol=0, atol=TP_TOL, err_msg=f"{key} {curve}")

    # the converted npz gives the same numbers as the results JSON
    npz = parity["tmp"] / f"{name}.npz"
    dataset.save(pred, npz)
    again = evaluate(gt, dataset.load(npz), cfg).summary()
    assert again["label_aps"] == ours["label_aps"] and again["nd_score"] == ours["nd_score"]


def test_parity_covers_enough_cases():
    assert len(CASES) >= 30
    assert {k for k, v in CASES.items() if v[0] in ("mini_val", "mini_train")} and {k for k, v in CASES.items() if v[0] == "custom"}


def test_cli_scores_results_json_like_the_devkit(parity, tmp_path):
    from tests.cli import invoke

    case = parity["cases"]["informative"]
    gt_path = tmp_path / "gt.npz"
    dataset.save(parity["gts"]["val"], gt_path)
    proc = invoke("score", case["result_path"], gt_path, "--json", "-q")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    theirs = parity["oracle"]["informative"]["summary"]
    assert doc["label_aps"] == theirs["label_aps"] and abs(doc["nd_score"] - theirs["nd_score"]) < TP_TOL
