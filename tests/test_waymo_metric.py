"""Waymo metric: matcher port, AP integration, known answers of the official op (spec §13), CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fpeval import dataset
from fpeval.metrics.matching import hungarian, matching_is_unique, max_weight_matching
from fpeval.metrics.waymo import evaluate, evaluate_arrays, resolve_difficulty
from fpeval.metrics.waymo.ap import average_precision, legacy_average_precision, precision_recall
from fpeval.metrics.waymo.config import load_config
from fpeval.metrics.waymo.measurements import heading_accuracy, quantized_weight
from tests.cli import CliResult, invoke
from tests.waymo_cases import box, crowd, duplicates, gt_dataset, pred_dataset
from tests.waymo_twins import brute_force_matchings, hungarian_py, match_py, reference_counts


# ---- matcher ---------------------------------------------------------------------------------
def _random_weights(rng, r, c, tie_rate=0.5):
    w = rng.integers(500_000, 1_000_001, size=(r, c))
    if tie_rate:
        w = np.where(rng.random((r, c)) < tie_rate, rng.choice([600_000, 700_000], size=(r, c)), w)
    return np.where(rng.random((r, c)) < 0.5, w, 0).astype(np.int64)


def test_hungarian_port_follows_the_transcription_step_by_step():
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(1, 8))
        edge = _random_weights(rng, n, n)
        perm, lx, ly = hungarian(edge)
        perm_py, lx_py, ly_py = hungarian_py(edge)
        assert perm.tolist() == perm_py and lx.tolist() == lx_py and ly.tolist() == ly_py


def test_matching_is_maximum_weight_on_larger_matrices():
    """Against brute force up to 5 x 5 (the brute-force test below covers <= 4 x 4 with ties)."""
    rng = np.random.default_rng(1)
    for _ in range(80):
        w = _random_weights(rng, int(rng.integers(1, 6)), int(rng.integers(1, 6)), tie_rate=0.2)
        m = max_weight_matching(w)
        best, all_best = brute_force_matchings(w)
        assert sum(int(w[i, j]) for i, j in enumerate(m) if j >= 0) == best
        assert len({j for j in m if j >= 0}) == int((m >= 0).sum())


def test_uniqueness_agrees_with_brute_force():
    rng = np.random.default_rng(2)
    seen = {True: 0, False: 0}
    for _ in range(300):
        w = _random_weights(rng, int(rng.integers(1, 5)), int(rng.integers(1, 5)), tie_rate=0.6)
        m = max_weight_matching(w)
        best, all_best = brute_force_matchings(w)
        unique = matching_is_unique(w, m)
        assert unique == (len(all_best) == 1)
        assert tuple(int(j) for j in m) in all_best
        seen[unique] += 1
    assert seen[True] > 30 and seen[False] > 30


def test_equal_iou_goes_to_the_first_prediction():
    # Two identical predictions on one GT: the op matches the first in input order.
    assert max_weight_matching(np.array([[800_000], [800_000]], dtype=np.int64)).tolist() == [0, -1]
    assert match_py(np.array([[800_000], [800_000]])) == [0, -1]


def _reference_frames(gt, pred, cname, cfg):
    """Op-level inputs of one class, frame by frame, for the literal reference loop."""
    from fpeval.metrics.waymo.algo import can_match_pairs as _can_pairs

    t = cfg.type_id(cname)
    ci = list(cfg.reported_types).index(cname)
    frames = []
    for f in range(gt.num_frames):
        gs, ps = gt.frame_boxes(f), pred.frame_boxes(f)
        gsel = (gt.label[gs] + 1 == t) & (gt.boxes["num_points"][gs] > 0)
        psel = pred.label[ps] + 1 == t
        g7 = gt.boxes7()[gs][gsel].astype(np.float32).astype(np.float64)
        p7 = pred.boxes7()[ps][psel].astype(np.float32).astype(np.float64)
        lev = resolve_difficulty(gt.boxes["difficulty"][gs][gsel], gt.boxes["num_points"][gs][gsel])
        e_p, e_g, e_w, e_ha, _ = _can_pairs(p7, np.full(len(p7), ci), np.full(len(p7), t), np.array([0, len(p7)]),
                                            g7, np.full(len(g7), ci), np.array([0, len(g7)]), cfg)
        kmax = np.searchsorted(cfg.score_cutoffs(), pred.score[ps][psel].astype(np.float32), side="right")
        frames.append({"kmax": kmax, "nlz": np.zeros(len(p7), bool), "level": lev,
                       "e_p": e_p, "e_g": e_g, "e_w": e_w, "e_ha": e_ha})
    return frames


def _assert_like_reference(res, frames, cname, use_numba_km):
    counts, sha = reference_counts(frames, 101, use_numba_km=use_numba_km)
    assert counts[:, 0].sum() > 0
    for level in (1, 2):
        e = res.entry(f"OBJECT_TYPE_TYPE_{cname}_LEVEL_{level}")
        fn = counts[:, 2 if level == 1 else 3]
        np.testing.assert_array_equal(e.tp, counts[:, 0])
        np.testing.assert_array_equal(e.fp, counts[:, 1])
        np.testing.assert_array_equal(e.fn, fn)
        np.testing.assert_array_equal(e.precision_ha, precision_recall(counts[:, 0], counts[:, 1], fn, sha)[2])


def test_components_give_the_op_answer_on_ties():
    """The component shortcut against the op's loop taken literally, on tie-heavy frames."""
    cfg = load_config()
    for gt, pred in (crowd(3, frames=3, n_gt=25, n_pred=80), duplicates(4, exact_gt=True)):
        res = evaluate(gt, pred)
        for cname in ("VEHICLE", "PEDESTRIAN"):
            if (pred.label == ("VEHICLE", "PEDESTRIAN").index(cname)).any():
                _assert_like_reference(res, _reference_frames(gt, pred, cname, cfg), cname, use_numba_km=True)


def test_reference_loop_with_python_km_on_a_small_tie_case():
    """Same, with the plain-Python hungarian.cc twin as the solver (exact duplicates: ties)."""
    cfg = load_config()
    gt, pred = duplicates(5, exact_gt=True)
    gt = gt.select_boxes(gt.box_frame_index() < 2)
    pred = pred.select_boxes(pred.box_frame_index() < 2)
    _assert_like_reference(evaluate(gt, pred), _reference_frames(gt, pred, "VEHICLE", cfg), "VEHICLE", use_numba_km=False)


# ---- small kernels ---------------------------------------------------------------------------
def test_heading_accuracy_values():
    ha = heading_accuracy(np.array([0.0, np.pi, np.pi / 2, 3.0, -3.0]), np.array([0.0, 0.0, 0.0, -3.0, 3.0]))
    assert ha[0] == 1.0
    assert 0 <= ha[1] < 1e-6
    assert ha[2] == np.float32(0.5)
    np.testing.assert_allclose(ha[3:], 1 - (2 * np.pi - 6) / np.pi, atol=1e-6)


def test_quantized_weight_rounds_half_away_from_zero_in_float():
    # float32(0.5500005) * 1e6 is 550000.4888 in double but exactly 550000.5 in float: the op's
    # product is in float and std::round goes away from zero, so 550001.
    w = quantized_weight(np.array([0.5, 0.7, 0.5500005, 0.5000005, 1.0], dtype=np.float32), 1_000_000)
    assert w.tolist() == [500_000, 700_000, 550_001, 500_000, 1_000_000]


def test_score_cutoffs_are_the_op_floats():
    cut = load_config().score_cutoffs()
    assert cut.dtype == np.float32 and len(cut) == 101
    assert cut[50] == np.float32(0.5) and cut[-1] == np.float32(1.0)
    assert cut.tolist() == [float(np.float32(i * 0.01)) for i in range(100)] + [1.0]
    assert np.all(np.diff(cut) > 0)


# ---- AP integration --------------------------------------------------------------------------
def test_ap_of_a_perfect_curve_and_of_nothing():
    ones = np.ones(101, np.float32)
    # The op's float32 fill-in steps (1 - 0.05 - 0.05 ...) make this 1.0000001, as the op does.
    assert average_precision(ones, ones) == float(np.float32(1.0000001))
    assert average_precision(ones, np.zeros(101, np.float32)) == 0.0


def test_ap_stops_at_the_largest_recall_and_legacy_ramps_down():
    precision = np.full(101, 0.8, np.float32)
    recall = np.full(101, 0.5, np.float32)
    assert average_precision(precision, recall) == pytest.approx(0.4, abs=1e-7)
    # <= 1.3: plus a ramp from (0.5, 0.8) to (0.55, 0): 0.5 * 0.05 * 0.8 = 0.02 more.
    assert legacy_average_precision(precision, recall) == pytest.approx(0.42, abs=1e-6)


def test_ap_fill_in_points_carry_the_envelope():
    # Two observed points: (r=0.9, p=0.5) and (r=0.2, p=1.0): the fill-ins between 0.9 and 0.2
    # hold p = 0.5 down to 0.25, then a trapezoid to (0.2, 1.0).
    precision = np.array([0.5, 1.0], np.float32)
    recall = np.array([0.9, 0.2], np.float32)
    expected = 0.5 * (0.9 - 0.25) + 0.5 * 0.05 * (0.5 + 1.0) + 0.2 * 1.0
    assert average_precision(precision, recall) == pytest.approx(expected, abs=2e-6)


def test_precision_recall_rules():
    p, r, pha = precision_recall(np.array([0, 2, 0]), np.array([0, 2, 3]), np.array([0, 2, 0]), np.array([0, 1.5, 0], np.float32))
    assert p.tolist() == [1.0, 0.5, 1.0] and r.tolist() == [0.0, 0.5, 0.0]
    assert pha.tolist() == [1.0, 0.375, 1.0]


# ---- known answers of the op (spec §13) ----------------------------------------------------
def _score(gt_frames, pred_frames, **kw):
    return evaluate(gt_dataset(gt_frames), pred_dataset(pred_frames), **kw)


def _ap(res, cls="VEHICLE", level=1):
    e = res.entry(f"OBJECT_TYPE_TYPE_{cls}_LEVEL_{level}")
    return e.ap, e.aph


def _counts(res, cls="VEHICLE", level=1, k=0):
    e = res.entry(f"OBJECT_TYPE_TYPE_{cls}_LEVEL_{level}")
    return int(e.tp[k]), int(e.fp[k]), int(e.fn[k])


SCENE = [
    [box(10, 0), box(20, 5, yaw=0.3), box(-15, 8, cls="PEDESTRIAN", l=0.9, w=0.8, h=1.8),
     box(5, -12, cls="CYCLIST", l=1.8, w=0.7, h=1.7, yaw=1.0)],
    [box(30, 30, yaw=-2.0), box(-5, -5, cls="PEDESTRIAN", l=0.9, w=0.8, h=1.8, yaw=2.5)],
]


def _copy(frames, score=0.9, **change):
    out = []
    for fr in frames:
        row = []
        for i, b in enumerate(fr):
            bx = list(b["box"])
            if "dyaw" in change:
                bx[6] += change["dyaw"](i)
            row.append({"box": bx, "cls": b["cls"] if "cls" in b else "VEHICLE", "score": score})
        out.append(row)
    return out


def test_perfect_predictions():
    res = _score(SCENE, _copy(SCENE, score=0.37))
    for cls in ("VEHICLE", "PEDESTRIAN", "CYCLIST"):
        assert _ap(res, cls, 1) == pytest.approx((1.0, 1.0), abs=1e-6)
        assert _ap(res, cls, 2) == pytest.approx((1.0, 1.0), abs=1e-6)


def test_no_predictions_and_no_gt():
    assert _ap(_score(SCENE, [[], []])) == (0.0, 0.0)
    assert _ap(_score([[], []], _copy(SCENE))) == (0.0, 0.0)


def test_heading_flips():
    ap, aph = _ap(_score(SCENE, _copy(SCENE, dyaw=lambda i: np.pi)))
    assert ap == pytest.approx(1.0, abs=1e-6) and aph < 1e-6
    ap, aph = _ap(_score(SCENE, _copy(SCENE, dyaw=lambda i: np.pi * (i % 2))))
    assert ap == pytest.approx(1.0, abs=1e-6) and 0.3 < aph < 0.8


def test_lw_swapped_with_quarter_turn():
    gt = [[box(10, 0, l=4, w=2)]]
    pred = [[box(10, 0, l=2, w=4, yaw=np.pi / 2, score=0.9)]]
    ap, aph = _ap(_score(gt, pred))
    assert ap == pytest.approx(1.0, abs=1e-6) and aph == pytest.approx(0.5, abs=1e-6)


@pytest.mark.parametrize("cls,length,target,expected", [
    ("VEHICLE", 4.0, 0.69, 0.0), ("VEHICLE", 4.0, 0.71, 1.0), ("VEHICLE", 4.0, 0.51, 0.0),
    ("PEDESTRIAN", 1.0, 0.49, 0.0), ("PEDESTRIAN", 1.0, 0.51, 1.0),
    ("CYCLIST", 2.0, 0.49, 0.0), ("CYCLIST", 2.0, 0.51, 1.0),
])
def test_iou_thresholds(cls, length, target, expected):
    d = length * (1 - target) / (1 + target)
    gt = [[box(10, 0, l=length, w=0.8, h=1.6, cls=cls)]]
    pred = [[box(10 + d, 0, l=length, w=0.8, h=1.6, cls=cls, score=0.8)]]
    assert _ap(_score(gt, pred), cls)[0] == pytest.approx(expected, abs=1e-6)


def test_level_rules():
    gt = [[box(10, 0, points=100), box(-10, 0, points=3)]]
    res = _score(gt, [[box(-10, 0, score=0.9)]])
    assert _counts(res, level=1) == (1, 0, 1) and _counts(res, level=2) == (1, 0, 1)
    assert _ap(res, level=1)[0] == pytest.approx(0.5, abs=1e-6)
    res = _score(gt, [[box(10, 0, score=0.9)]])
    assert _counts(res, level=1) == (1, 0, 0) and _counts(res, level=2) == (1, 0, 1)
    gt = [[box(10, 0, points=100, difficulty=2), box(-10, 0, points=6)]]
    res = _score(gt, [[]])
    assert _counts(res, level=1)[2] == 1 and _counts(res, level=2)[2] == 2


def test_difficulty_rules():
    gt = [[box(10, 0, points=100, difficulty=2), box(-10, 0, points=3, difficulty=0)]]
    official = _score(gt, [[]])
    centerpoint = _score(gt, [[]], difficulty_rule="centerpoint")
    assert _counts(official, level=1)[2] == 0  # label 2 kept -> L2; 3 points -> L2
    assert _counts(centerpoint, level=1)[2] == 1  # 100 points -> L1 under the points rule
    assert resolve_difficulty(np.array([0, 0, 0, 2, 1]), np.array([5, 6, 1, 100, 2])).tolist() == [2, 1, 2, 2, 1]
    assert resolve_difficulty(np.array([2, 1]), np.array([100, 2]), "centerpoint").tolist() == [1, 2]


def test_zero_point_gt_is_dropped_and_its_detection_is_an_fp():
    gt = [[box(10, 0, points=100), box(-10, 0, points=0)]]
    res = _score(gt, [[box(10, 0, score=0.9), box(-10, 0, score=0.9)]])
    assert _ap(res)[0] == pytest.approx(0.5, abs=1e-6)
    assert res.counts["gt_dropped_zero_points"] == 1


def test_score_cutoff_is_inclusive_float32():
    res = _score([[box(10, 0)]], [[box(10, 0, score=0.5)]])
    e = res.entry("OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1")
    assert e.tp[50] == 1 and e.tp[51] == 0 and e.fn[51] == 1


def test_type_confusion_sign_and_degenerate_and_other_frame():
    res = _score([[box(10, 0)]], [[box(10, 0, cls="PEDESTRIAN", score=0.9)]])
    assert _counts(res, "VEHICLE") == (0, 0, 1) and _counts(res, "PEDESTRIAN") == (0, 1, 0)
    base = _score(SCENE, _copy(SCENE))
    signs = [fr + [box(0, 3, cls="SIGN", l=0.5, w=0.5, h=1)] for fr in SCENE]
    with_signs = _score(signs, [fr + [box(0, 3, cls="SIGN", l=0.5, w=0.5, h=1, score=0.9)] for fr in _copy(SCENE)])
    assert [e.ap for e in base.entries] == [e.ap for e in with_signs.entries]
    res = _score([[box(10, 0, w=0.01)]], [[box(10, 0, w=0.01, score=0.9)]])
    assert _counts(res) == (0, 1, 1)
    res = _score([[box(10, 0)], []], [[], [box(10, 0, score=0.9)]])
    assert _counts(res) == (0, 1, 1)


def test_hungarian_beats_score_first():
    gt = [[box(0, 0, l=1, w=1, h=1, cls="PEDESTRIAN"), box(0.5, 0, l=1, w=1, h=1, cls="PEDESTRIAN")]]
    pred = [[box(0.2, 0, l=1, w=1, h=1, cls="PEDESTRIAN", score=0.9),
             box(-0.25, 0, l=1, w=1, h=1, cls="PEDESTRIAN", score=0.8)]]
    assert _counts(_score(gt, pred), "PEDESTRIAN") == (2, 0, 0)


def test_frames_only_in_predictions_are_false_positives():
    res = evaluate(gt_dataset([[box(10, 0)]], ["a"]), pred_dataset([[box(10, 0, score=0.9)], [box(10, 0, score=0.9)]], ["a", "b"]))
    assert _counts(res) == (1, 1, 0)
    assert res.counts["frames_only_in_predictions"] == 1


def test_range_breakdown_shards_each_side_by_its_own_centre():
    # GT at 30.1 m, prediction at 29.9 m (3D distance, z = 0): an FN in [30, 50), an FP in [0, 30).
    gt = [[box(30.1, 0, 0.0, l=4.5)]]
    pred = [[box(29.9, 0, 0.0, l=4.5, score=0.9)]]
    res = _score(gt, pred, breakdown="range")
    near = res.entry("RANGE_TYPE_VEHICLE_[0, 30)_LEVEL_2")
    mid = res.entry("RANGE_TYPE_VEHICLE_[30, 50)_LEVEL_2")
    assert (near.tp[0], near.fp[0], near.fn[0]) == (0, 1, 0)
    assert (mid.tp[0], mid.fp[0], mid.fn[0]) == (0, 0, 1)
    assert _counts(res) == (1, 0, 0)
    # z counts: (29, 0, 8) is 30.08 m away.
    res = _score([[box(29.0, 0, 8.0)]], [[box(29.0, 0, 8.0, score=0.9)]], breakdown="range")
    assert res.entry("RANGE_TYPE_VEHICLE_[30, 50)_LEVEL_1").tp[0] == 1


def test_arrays_interface_matches_dataset_interface():
    gt, pred = duplicates(7)
    res = evaluate(gt, pred)
    keep = gt.boxes["num_points"] > 0
    lev = resolve_difficulty(gt.boxes["difficulty"], gt.boxes["num_points"])
    res2 = evaluate_arrays(gt.boxes7()[keep], gt.label[keep] + 1, gt.box_frame_index()[keep], lev[keep],
                           pred.boxes7(), pred.label + 1, pred.box_frame_index(), pred.score)
    assert [e.ap for e in res.entries] == [e.ap for e in res2.entries]


# ---- CLI -------------------------------------------------------------------------------------
def _cli(*args) -> CliResult:
    return invoke("score", *args)


@pytest.fixture
def files(tmp_path):
    gt = gt_dataset(SCENE)
    pred = pred_dataset(_copy(SCENE, score=0.8, dyaw=lambda i: np.pi * (i % 2)))
    dataset.save(gt, tmp_path / "gt.npz")
    dataset.save(pred, tmp_path / "pred.npz")
    return tmp_path, gt, pred


def test_cli_json_shape_and_pr_out(files):
    tmp, _, _ = files
    proc = _cli(tmp / "pred.npz", tmp / "gt.npz", "--json", "--breakdown", "range", "--pr-out", tmp / "pr.npz")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert set(doc) == {"protocol", "metrics", "breakdowns", "entries", "counts"} and doc["protocol"] == "waymo"
    assert len(doc["entries"]) == 24 and doc["entries"]["RANGE_TYPE_CYCLIST_[50, +inf)_LEVEL_2"].keys() == {"AP", "APH"}
    assert list(doc["metrics"]) == ["VEHICLE", "PEDESTRIAN", "CYCLIST", "ALL_NS"]
    assert set(doc["metrics"]["VEHICLE"]) == {"LEVEL_1", "LEVEL_2"}
    assert doc["metrics"]["VEHICLE"]["LEVEL_1"]["AP"] == pytest.approx(1.0, abs=1e-6)
    mean = np.mean([doc["metrics"][c]["LEVEL_2"]["APH"] for c in ("VEHICLE", "PEDESTRIAN", "CYCLIST")])
    assert doc["metrics"]["ALL_NS"]["LEVEL_2"]["APH"] == pytest.approx(mean)
    assert list(doc["breakdowns"]) == ["RANGE_[0, 30)", "RANGE_[30, 50)", "RANGE_[50, +inf)"]
    assert "VEHICLE" in doc["breakdowns"]["RANGE_[0, 30)"]
    assert "VEHICLE" in proc.stderr and "%" not in proc.stdout
    with np.load(tmp / "pr.npz") as pr:
        assert pr["precision"].shape == (24, 101) and pr["tp"].shape == (24, 101)
        assert pr["names"][0] == "OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1"
        assert set(pr.files) >= {"precision", "recall", "precision_ha", "tp", "fp", "fn", "score_cutoffs"}


def test_cli_table_in_percent(files):
    tmp, _, _ = files
    proc = _cli(tmp / "pred.npz", tmp / "gt.npz", "--legacy-ap", "--difficulty-rule", "centerpoint")
    assert proc.returncode == 0, proc.stderr
    assert "100.00" in proc.stderr and "<= 1.3" in proc.stderr and proc.stdout == ""


def _bad(tmp, name, ds):
    path = tmp / name
    ds.meta.__class__  # noqa: B018
    np.savez(path, **_raw_arrays(ds))
    return path


def _raw_arrays(ds):
    arrays = {"meta": np.array(ds.meta.to_json()), "frame_offsets": ds.frame_offsets,
              "sweep_offsets": ds.sweep_offsets, "rack_offsets": ds.rack_offsets}
    for table in (ds.frames, ds.boxes, ds.sweeps, ds.racks):
        arrays.update(table)
    return arrays


@pytest.mark.parametrize("problem", ["gt-as-pred", "score>1", "nan-box", "negative-size", "unknown-class", "missing-points"])
def test_cli_bad_input_one_line_exit_1(files, problem):
    tmp, gt, pred = files
    pred_path, gt_path = tmp / "pred.npz", tmp / "gt.npz"
    if problem == "gt-as-pred":
        pred_path = gt_path
    elif problem == "score>1":
        b = dict(pred.boxes)
        b["score"] = b["score"].copy()
        b["score"][2] = 1.5
        pred_path = _bad(tmp, "p.npz", dataset.make_dataset(pred.meta, pred.frames, b, frame_offsets=pred.frame_offsets))
    elif problem in ("nan-box", "negative-size"):
        b = dict(pred.boxes)
        key = "center" if problem == "nan-box" else "size"
        b[key] = b[key].copy()
        b[key][1, 0] = np.nan if problem == "nan-box" else -1.0
        pred_path = _bad(tmp, "p.npz", dataset.make_dataset(pred.meta, pred.frames, b, frame_offsets=pred.frame_offsets))
    elif problem == "unknown-class":
        meta = pred.meta.__class__(**{**pred.meta.__dict__, "class_names": ("VEHICLE", "PEDESTRIAN", "SIGN", "TRUCK")})
        b = dict(pred.boxes)
        b["label"] = b["label"].copy()
        b["label"][0] = 3
        pred_path = _bad(tmp, "p.npz", dataset.make_dataset(meta, pred.frames, b, frame_offsets=pred.frame_offsets))
    elif problem == "missing-points":
        b = dict(gt.boxes)
        b["num_points"] = np.full_like(b["num_points"], -1)
        gt_path = _bad(tmp, "g.npz", dataset.make_dataset(gt.meta, gt.frames, b, frame_offsets=gt.frame_offsets))
    proc = _cli(pred_path, gt_path, "--json")
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fpeval: error: "), proc.stderr
    assert proc.stdout == ""
    expected = {"gt-as-pred": "kind", "score>1": "score row 2", "nan-box": "center row 1",
                "negative-size": "size row 1", "unknown-class": "TRUCK", "missing-points": "num_points row 0"}[problem]
    assert expected in lines[0]


def test_demo_step_scores_the_synthetic_predictions(tmp_path):
    from fpeval.demo import STEPS, step_format
    from fpeval.demo.waymo import step_waymo

    assert STEPS.index(step_waymo) == STEPS.index(step_format) + 1
    step_format(tmp_path)
    section = step_waymo(tmp_path)
    assert [r[0] for r in section.rows] == ["VEHICLE", "PEDESTRIAN", "CYCLIST", "ALL_NS"]
    direct = evaluate(dataset.load(tmp_path / "synthetic_gt.npz"), dataset.load(tmp_path / "synthetic_pred.npz"))
    assert section.rows[0][1] == f"{100 * direct.entry('OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1').ap:.2f}"
    assert 10 < float(section.rows[0][1]) < 95


@pytest.mark.slow
def test_cli_scores_objects_bin_like_npz(tmp_path):
    pytest.importorskip("google.protobuf")
    from fpeval.converters.waymo_objects import write_objects
    from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions

    spec = SceneSpec(frames=6, gt_per_frame=30, pred_per_frame=60, seed=21)
    gt = synthetic_ground_truth(spec)
    pred = synthetic_predictions(gt, spec)
    dataset.save(gt, tmp_path / "gt.npz")
    dataset.save(pred, tmp_path / "pred.npz")
    write_objects(gt, tmp_path / "gt.bin")
    write_objects(pred, tmp_path / "pred.bin")
    ref = json.loads(_cli(tmp_path / "pred.npz", tmp_path / "gt.npz", "--json").stdout)["metrics"]
    for p_name, g_name in (("pred.bin", "gt.bin"), ("pred.bin", "gt.npz"), ("pred.npz", "gt.bin")):
        proc = _cli(tmp_path / p_name, tmp_path / g_name, "--json")
        assert proc.returncode == 0, proc.stderr
        got = json.loads(proc.stdout)["metrics"]
        for cls in ref:
            for level in ref[cls]:
                for key in ("AP", "APH"):
                    # Frame order may differ (float32 sums of heading accuracy): 1e-6.
                    assert got[cls][level][key] == pytest.approx(ref[cls][level][key], abs=1e-6)
    assert 0.05 < ref["VEHICLE"]["LEVEL_1"]["AP"] < 0.99
    proc = _cli(tmp_path / "gt.bin", tmp_path / "gt.bin")
    assert proc.returncode == 1 and proc.stderr.startswith("fpeval: error: ") and len(proc.stderr.strip().splitlines()) == 1


def test_candidate_pairs_hold_every_overlapping_pair():
    """Pruning must never drop a same-class pair with IoU > 0 (checked against the dense matrix)."""
    from fpeval.metrics.iou import iou_3d_matrix
    from fpeval.metrics.waymo.measurements import candidate_pairs

    for gt, pred in (crowd(8, frames=3, n_gt=30, n_pred=90), duplicates(9)):
        g7, p7 = gt.boxes7(), pred.boxes7()
        cp, cg = candidate_pairs(p7, pred.label.astype(np.int64), pred.frame_offsets,
                                 g7, gt.label.astype(np.int64), gt.frame_offsets)
        got = set(zip(cp.tolist(), cg.tolist(), strict=True))
        want = set()
        for f in range(gt.num_frames):
            ps, gs = pred.frame_boxes(f), gt.frame_boxes(f)
            iou = iou_3d_matrix(p7[ps], g7[gs])
            same = pred.label[ps][:, None] == gt.label[gs][None, :]
            for i, j in zip(*np.nonzero((iou > 0) & same), strict=True):
                want.add((ps.start + int(i), gs.start + int(j)))
        assert want and want <= got
