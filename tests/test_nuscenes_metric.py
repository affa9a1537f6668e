"""nuScenes detection metric: rules and known answers of the spec (no oracle needed)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fpeval import dataset
from fpeval.errors import InputError
from fpeval.metrics.nuscenes import evaluate, load_config
from fpeval.metrics.nuscenes.algo import (
    MetricData,
    calc_ap,
    calc_tp,
    cummean,
    greedy_match,
    processing_order,
)
from fpeval.metrics.nuscenes.config import DEFAULT_CONFIG, DetectionConfig
from fpeval.metrics.nuscenes.data import quaternion_yaw, rotation_matrices
from tests.cli import CliResult, invoke
from tests.nuscenes_helpers import (
    copy_as_prediction,
    drop_frame,
    make_gt,
    make_pred,
    random_scene,
    yaw_quaternion,
)
from tests.nuscenes_twin import greedy_match_twin

CAR, PED, MOTO, BIKE, CONE, BARRIER = 0, 5, 6, 7, 8, 9


def run_cli(*args: str) -> CliResult:
    return invoke(*args)


@pytest.fixture(scope="module")
def scene():
    return random_scene(n_samples=8, per_sample=25, seed=3)


def perturbed(gt, **changes):
    """Perfect predictions with some columns replaced."""
    pred = copy_as_prediction(gt)
    for k, v in changes.items():
        pred.boxes[k] = v
    return pred


# ---- config ------------------------------------------------------------------------------------
def test_default_config_is_the_devkits_file():
    cfg = load_config()
    assert cfg.class_names == ("car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle", "bicycle", "traffic_cone", "barrier")
    assert cfg.class_range["car"] == 50 and cfg.class_range["pedestrian"] == 40 and cfg.class_range["barrier"] == 30
    assert cfg.dist_ths == (0.5, 1.0, 2.0, 4.0) and cfg.dist_th_tp == 2.0
    assert (cfg.min_recall, cfg.min_precision, cfg.max_boxes_per_sample, cfg.mean_ap_weight) == (0.1, 0.1, 500, 5)
    assert cfg.serialize() == json.loads(DEFAULT_CONFIG.read_text())


@pytest.mark.parametrize("change, field", [
    ({"drop": "min_recall"}, "min_recall"),
    ({"add": ("max_range", 3)}, "max_range"),
    ({"set": ("dist_th_tp", 3.0)}, "dist_th_tp"),
    ({"set": ("dist_fcn", "iou")}, "dist_fcn"),
    ({"set": ("min_precision", 1.0)}, "min_precision"),
])
def test_bad_config_is_one_line_error_naming_the_key(tmp_path, change, field):
    doc = json.loads(DEFAULT_CONFIG.read_text())
    if "drop" in change:
        del doc[change["drop"]]
    for key in ("add", "set"):
        if key in change:
            doc[change[key][0]] = change[key][1]
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError) as err:
        load_config(path)
    assert field in str(err.value) and "\n" not in str(err.value)


def test_bad_class_range_names_the_class():
    doc = json.loads(DEFAULT_CONFIG.read_text())
    doc["class_range"]["van"] = doc["class_range"].pop("car")
    with pytest.raises(InputError, match="van"):
        DetectionConfig.from_dict(doc)


# ---- kernels -----------------------------------------------------------------------------------
def test_greedy_match_equals_the_plain_twin_with_ties():
    rng = np.random.default_rng(0)
    for trial in range(30):
        n_samples = 4
        gt_counts = rng.integers(0, 6, n_samples)
        offsets = np.concatenate([[0], np.cumsum(gt_counts)]).astype(np.int64)
        # coarse grid: many equal distances and distances exactly at a threshold
        gt_xy = rng.integers(-3, 4, (offsets[-1], 2)).astype(np.float64) * 0.5
        n_pred = int(rng.integers(0, 15))
        pred_sample = rng.integers(0, n_samples, n_pred).astype(np.int64)
        pred_xy = rng.integers(-3, 4, (n_pred, 2)).astype(np.float64) * 0.5
        ths = np.array([0.5, 1.0, 2.0, 4.0])
        got = greedy_match(pred_sample, pred_xy, offsets, gt_xy, ths)
        np.testing.assert_array_equal(got, greedy_match_twin(pred_sample, pred_xy, offsets, gt_xy, ths), err_msg=f"trial {trial}")


def test_processing_order_is_descending_score_later_box_first():
    score = np.array([0.5, 0.9, 0.5, 0.1, 0.9])
    devkit = [i for (v, i) in sorted((v, i) for (i, v) in enumerate(score.tolist()))][::-1]
    assert processing_order(score).tolist() == devkit == [4, 1, 2, 0, 3]


def test_cummean_rules():
    np.testing.assert_array_equal(cummean(np.array([np.nan, 1, np.nan, 3])), [0, 1, 1, 2])
    np.testing.assert_array_equal(cummean(np.array([np.nan, np.nan])), [1, 1])
    np.testing.assert_allclose(cummean(np.array([1.0, 2.0, 6.0])), [1, 1.5, 3])


def test_calc_tp_needs_ten_percent_recall_and_ignores_zero_confidence():
    md = MetricData.no_predictions()
    md.trans_err = np.full(101, 0.25)
    md.confidence = np.zeros(101)
    md.confidence[:11] = 0.5  # max_recall_ind 10 < 11
    assert calc_tp(md, 0.1, "trans_err") == 1.0
    md.confidence[:31] = 0.5
    assert calc_tp(md, 0.1, "trans_err") == 0.25
    md.precision = np.full(101, 0.55)
    assert calc_ap(md, 0.1, 0.1) == pytest.approx(0.5)


def test_quaternion_yaw_is_the_rotated_x_axis_heading():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(200, 4)) * 3  # not normalised, tilted
    rot = rotation_matrices(q)
    np.testing.assert_array_equal(quaternion_yaw(q), np.arctan2(rot[:, 1, 0], rot[:, 0, 0]))
    # bit-identical to the converter's (verified there against pyquaternion)
    from fpeval.converters.nuscenes_tables import quaternion_yaw as converter_yaw

    np.testing.assert_array_equal(quaternion_yaw(q), converter_yaw(q))
    np.testing.assert_allclose(quaternion_yaw(-q), quaternion_yaw(q), atol=1e-15)
    yaw = rng.uniform(-np.pi, np.pi, 50)
    np.testing.assert_allclose(quaternion_yaw(yaw_quaternion(yaw)), yaw, atol=1e-12)
    # rotation matrices are orthonormal with det 1
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)


# ---- known answers (spec §10) ------------------------------------------------------------------
def test_perfect_predictions(scene):
    r = evaluate(scene, copy_as_prediction(scene))
    s = r.summary()
    assert s["mean_ap"] == pytest.approx(1, abs=1e-12) and s["nd_score"] == pytest.approx(1, abs=1e-12)
    assert all(v == 0 for v in s["tp_errors"].values())
    nan = {(c, m) for c, d in s["label_tp_errors"].items() for m, v in d.items() if math.isnan(v)}
    assert nan == {("traffic_cone", "orient_err"), ("traffic_cone", "vel_err"), ("traffic_cone", "attr_err"), ("barrier", "vel_err"), ("barrier", "attr_err")}
    assert set(s["label_aps"]["car"]) == {"0.5", "1.0", "2.0", "4.0"}
    assert list(r.details())[:2] == ["car:0.5", "car:1.0"] and len(r.details()) == 40


def test_all_scores_tied(scene):
    r = evaluate(scene, perturbed(scene, score=np.full(scene.num_boxes, 0.5)))
    assert r.mean_ap == pytest.approx(1, abs=1e-12) and r.nd_score == pytest.approx(1, abs=1e-12)


def test_yaw_flipped_gives_8pi_over_9(scene):
    pred = perturbed(scene, rotation=yaw_quaternion(scene.yaw + np.pi), yaw=scene.yaw + np.pi)
    r = evaluate(scene, pred)
    assert r.tp_errors["orient_err"] == pytest.approx(8 * np.pi / 9, abs=1e-9)
    assert r.label_tp_errors["barrier"]["orient_err"] == pytest.approx(0, abs=1e-9)
    assert r.nd_score == pytest.approx(0.9, abs=1e-9) and r.mean_ap == pytest.approx(1, abs=1e-12)


def test_yaw_plus_03(scene):
    r = evaluate(scene, perturbed(scene, rotation=yaw_quaternion(scene.yaw + 0.3), yaw=scene.yaw + 0.3))
    assert r.tp_errors["orient_err"] == pytest.approx(0.3, abs=1e-9)
    assert r.nd_score == pytest.approx(0.97, abs=1e-9)


def test_size_scaled(scene):
    r = evaluate(scene, perturbed(scene, size=scene.size * 1.2))
    assert r.tp_errors["scale_err"] == pytest.approx(1 - 1 / 1.728, abs=1e-9)
    assert r.nd_score == pytest.approx((5 + 4 + 1 / 1.728) / 10, abs=1e-9)
    assert round(r.nd_score, 4) == 0.9579


def test_shifted_07_m(scene):
    shifted = scene.center.copy()
    shifted[:, 0] += 0.7
    r = evaluate(scene, perturbed(scene, center=shifted))
    assert all(r.label_aps[c][0.5] == 0 for c in r.cfg.class_names)
    assert r.tp_errors["trans_err"] == pytest.approx(0.7, abs=0.05)


def test_velocity_nan_and_zero(scene):
    r = evaluate(scene, perturbed(scene, velocity=np.full((scene.num_boxes, 2), np.nan)))
    assert r.tp_errors["vel_err"] == 1.0 and r.nd_score == pytest.approx(0.9, abs=1e-12)
    r0 = evaluate(scene, perturbed(scene, velocity=np.zeros((scene.num_boxes, 2))))
    assert 0 < r0.tp_errors["vel_err"] < 10


def test_wrong_attributes(scene):
    attr = scene.boxes["attribute"]
    wrong = np.where(attr >= 0, (attr + 1) % 8, 3)
    r = evaluate(scene, perturbed(scene, attribute=wrong))
    assert r.tp_errors["attr_err"] == pytest.approx(1.0) and r.nd_score == pytest.approx(0.9, abs=1e-12)


def test_missing_class(scene):
    pred = copy_as_prediction(scene, keep=scene.label != CAR)
    r = evaluate(scene, pred)
    assert r.mean_ap == pytest.approx(0.9, abs=1e-12)
    assert r.label_aps["car"] == {0.5: 0.0, 1.0: 0.0, 2.0: 0.0, 4.0: 0.0}
    assert r.tp_errors["trans_err"] == pytest.approx(0.1) and r.tp_errors["scale_err"] == pytest.approx(0.1)
    assert r.tp_errors["orient_err"] == pytest.approx(1 / 9) and r.tp_errors["vel_err"] == pytest.approx(1 / 8)
    assert r.tp_errors["attr_err"] == pytest.approx(1 / 8)
    assert round(r.nd_score, 4) == 0.8939


def test_duplicates_cost_the_recall_one_bin(scene):
    perfect = copy_as_prediction(scene)
    n = scene.num_boxes
    tokens = scene.frame_id.tolist()
    b = perfect.boxes
    sample = np.concatenate([perfect.box_frame_index(), perfect.box_frame_index()])
    dup = make_pred(scene, tokens, sample, np.concatenate([b["center"]] * 2), np.concatenate([b["label"]] * 2),
                    np.concatenate([b["score"], b["score"] - 0.95]), size=np.concatenate([b["size"]] * 2),
                    yaw=np.concatenate([b["yaw"]] * 2), velocity=np.concatenate([b["velocity"]] * 2),
                    attribute=np.concatenate([b["attribute"]] * 2))
    r = evaluate(scene, dup)
    assert dup.num_boxes == 2 * n
    for c in r.cfg.class_names:
        assert r.label_aps[c][2.0] == pytest.approx(1 - 0.5 / 81, abs=1e-12)
    assert round(r.nd_score, 4) == 0.9969


def test_score_zero_match_gives_ap_1_ate_1():
    gt = make_gt(["a"], [0], [[5.0, 0, 0]], [CAR])
    pred = make_pred(gt, ["a"], [0], [[5.0, 0, 0]], [CAR], [0.0])
    r = evaluate(gt, pred)
    assert r.label_aps["car"][2.0] == pytest.approx(1, abs=1e-12)
    assert r.label_tp_errors["car"]["trans_err"] == 1.0


def test_threshold_is_strict():
    gt = make_gt(["a", "b"], [0, 1], [[5.0, 0, 0], [5.0, 0, 0]], [CAR, CAR])
    pred = make_pred(gt, ["a", "b"], [0, 1], [[6.9999999, 0, 0], [7.0, 0, 0]], [CAR, CAR], [0.9, 0.8])
    r = evaluate(gt, pred)
    md = r.metric_data[("car", 2.0)]
    # at 2.0 the first prediction matches and the one at exactly 2.0 does not: recall stops at 0.5
    assert md.precision[49] == 1.0 and md.precision[50] == 0.5 and md.precision[51] == 0.0
    assert r.metric_data[("car", 4.0)].precision[100] == 1.0


def test_score_ties_process_the_later_box_first():
    gt = make_gt(["a"], [0], [[5.0, 0, 0]], [CAR])
    far, on = [20.0, 0, 0], [5.0, 0, 0]
    ap_fp_first_in_file = evaluate(gt, make_pred(gt, ["a"], [0, 0], [far, on], [CAR, CAR], [0.5, 0.5])).label_aps["car"][2.0]
    ap_tp_first_in_file = evaluate(gt, make_pred(gt, ["a"], [0, 0], [on, far], [CAR, CAR], [0.5, 0.5])).label_aps["car"][2.0]
    # later box first: [far, on] processes the TP first -> precision 1 up to recall 1, then 0.5 at 1.0
    assert ap_fp_first_in_file == pytest.approx((89 * 0.9 + 0.4) / 90 / 0.9, abs=1e-12)
    # [on, far] processes the FP first: precision rises linearly from 0 to 0.5
    expected = np.interp(np.linspace(0, 1, 101), [0.0, 1.0], [0.0, 0.5])[11:] - 0.1
    assert ap_tp_first_in_file == pytest.approx(np.clip(expected, 0, None).mean() / 0.9, abs=1e-12)


def test_equal_distance_takes_the_first_gt_in_table_order():
    gt = make_gt(["a"], [0, 0], [[4.0, 0, 0], [6.0, 0, 0]], [CAR, CAR], size=[[4, 2, 1.5], [8, 2, 1.5]])
    pred = make_pred(gt, ["a"], [0], [[5.0, 0, 0]], [CAR], [0.9], size=[[4, 2, 1.5]])
    assert evaluate(gt, pred).label_tp_errors["car"]["scale_err"] == 0.0
    gt2 = make_gt(["a"], [0, 0], [[6.0, 0, 0], [4.0, 0, 0]], [CAR, CAR], size=[[8, 2, 1.5], [4, 2, 1.5]])
    assert evaluate(gt2, pred).label_tp_errors["car"]["scale_err"] == pytest.approx(0.5)


def test_class_range_is_strict_on_ego_xy_distance():
    # ego at (100, 0); the car at exactly 50 m is out, at 49.999 in; z is ignored
    gt = make_gt(["a"], [0, 0, 0], [[150.0, 0, 0], [100, 49.999, 30.0], [100, -30.0, 0]], [CAR, CAR, CONE], ego_xy=[[100.0, 0.0]])
    pred = copy_as_prediction(gt)
    r = evaluate(gt, pred)
    assert r.counts["gt"] == {"total": 3, "kept": 1} and r.counts["pred"] == {"total": 3, "kept": 1}


def test_points_filter():
    gt = make_gt(["a"], [0, 0, 0], [[5.0, 0, 0], [10, 0, 0], [15, 0, 0]], [CAR] * 3,
                 num_lidar=[0, 0, 3], num_radar=[2, 0, 0])
    # lidar 0 + radar 2 is kept; 0 + 0 is dropped, so its perfect copy is an FP
    r = evaluate(gt, copy_as_prediction(gt, score=np.array([0.9, 0.8, 0.7])))
    assert r.counts["gt"]["kept"] == 2 and r.counts["pred"]["kept"] == 3
    md = r.metric_data[("car", 2.0)]
    assert md.precision[100] == pytest.approx(2 / 3)
    # num_pts: 0 in the results deletes the prediction
    pred0 = make_pred(gt, ["a"], [0], [[5.0, 0, 0]], [CAR], [0.9], num_points=[0])
    r0 = evaluate(gt, pred0)
    assert r0.counts["pred"]["kept"] == 0 and r0.mean_ap == 0


def test_bike_racks_filter_gt_and_predictions_inclusively():
    # rack 4 m long (x), 2 m wide, 2 m high at (10, 0, 1), rotated 90 degrees: spans x 9..11, y -2..2
    racks = {"rack_center": [[10.0, 0, 1]], "rack_size": [[4.0, 2.0, 2.0]], "rack_rotation": yaw_quaternion(np.array([np.pi / 2]))}
    centers = [[10.0, 1.0, 1.0], [10.0, 2.0, 1.0], [10.0, 0.0, 1.0], [10.0, 3.0, 1.0], [20.0, 0, 1.0]]
    labels = [BIKE, MOTO, CAR, BIKE, BIKE]
    gt = make_gt(["a"], [0] * 5, centers, labels, racks=racks, rack_sample=[0])
    r = evaluate(gt, copy_as_prediction(gt))
    # the bike inside and the motorcycle on the rack's face (inclusive) go; the car and the outside bikes stay
    assert r.counts["gt"]["kept"] == 3 and r.counts["pred"]["kept"] == 3
    assert r.label_aps["bicycle"][2.0] == pytest.approx(1, abs=1e-12)
    assert r.label_aps["motorcycle"][2.0] == 0.0  # no GT left


def test_every_sample_empty_returns_zeros():
    gt = make_gt(["a", "b"], [0], [[5.0, 0, 0]], [CAR])
    pred = make_pred(gt, ["a", "b"], np.zeros(0), np.zeros((0, 3)), np.zeros(0, int), np.zeros(0))
    r = evaluate(gt, pred)
    assert r.all_empty and r.mean_ap == 0 and r.nd_score == 0
    assert all(v == 1.0 for v in r.tp_errors.values())


def test_single_out_of_range_box_gives_zeros():
    gt = make_gt(["a"], [0], [[5.0, 0, 0]], [CAR])
    r = evaluate(gt, make_pred(gt, ["a"], [0], [[500.0, 0, 0]], [CAR], [0.5]))
    assert not r.all_empty and r.mean_ap == 0 and r.nd_score == 0


# ---- sample sets and bad input ----------------------------------------------------------------
def test_sample_set_rules(scene):
    sub = drop_frame(copy_as_prediction(scene), 0)
    with pytest.raises(InputError, match=scene.frame_id[0]):
        evaluate(scene, sub)
    r = evaluate(scene, sub, allow_missing_samples=True)
    assert r.mean_ap == pytest.approx(1, abs=1e-12) and r.counts["gt"]["total"] == scene.num_boxes - 25


def test_too_many_boxes_names_the_sample():
    gt = make_gt(["a", "b"], [0], [[5.0, 0, 0]], [CAR])
    n = 501
    pred = make_pred(gt, ["a", "b"], np.ones(n, int), np.tile([5.0, 0, 0], (n, 1)), np.zeros(n, int), np.full(n, 0.5))
    with pytest.raises(InputError, match="sample b has 501 boxes"):
        evaluate(gt, pred)


def test_cli_json_is_strict_and_details_are_written(tmp_path, scene):
    gt_path, pred_path = tmp_path / "gt.npz", tmp_path / "pred.npz"
    dataset.save(scene, gt_path)
    dataset.save(copy_as_prediction(scene), pred_path)
    details = tmp_path / "details.json"
    proc = run_cli("score", str(pred_path), str(gt_path), "--json", "--details-out", str(details))
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout, parse_constant=lambda c: pytest.fail(f"non-strict token {c}"))
    assert set(doc) == {"label_aps", "mean_dist_aps", "mean_ap", "label_tp_errors", "tp_errors", "tp_scores", "nd_score", "eval_time", "cfg", "meta"}
    assert doc["label_tp_errors"]["traffic_cone"]["attr_err"] is None
    assert doc["cfg"]["dist_ths"] == [0.5, 1.0, 2.0, 4.0]
    assert "mAP" in proc.stderr and "Per-class results" in proc.stderr and "NDS" in proc.stderr
    curves = json.loads(details.read_text())
    assert len(curves) == 40 and len(curves["barrier:4.0"]["precision"]) == 101


def test_cli_bad_input_is_one_line(tmp_path, scene):
    gt_path, pred_path = tmp_path / "gt.npz", tmp_path / "pred.npz"
    dataset.save(scene, gt_path)
    pred = copy_as_prediction(scene)
    dataset.save(pred.select_boxes(pred.box_frame_index() != 2), pred_path)
    bad_cfg = tmp_path / "cfg.json"
    bad_cfg.write_text('{"class_range": {}}')
    proc = run_cli("score", str(pred_path), str(gt_path), "--config", str(bad_cfg))
    assert proc.returncode == 1 and proc.stderr.count("\n") == 1 and "dist_fcn" in proc.stderr
    # a sample present with zero boxes is fine; a missing one is an error naming it
    dataset.save(drop_frame(dataset.load(pred_path), 0), pred_path)
    proc = run_cli("score", str(pred_path), str(gt_path), "--json")
    assert proc.returncode == 1 and proc.stdout == "" and scene.frame_id[0] in proc.stderr
    assert proc.stderr.startswith("fpeval: error:") and proc.stderr.count("\n") == 1
    proc = run_cli("score", str(pred_path), str(gt_path), "--json", "--allow-missing-samples")
    assert proc.returncode == 0 and json.loads(proc.stdout)["mean_ap"] < 1


def test_demo_step_scores_its_generated_files(tmp_path):
    from fpeval.demo import STEPS
    from fpeval.demo.nuscenes import step_nuscenes

    assert step_nuscenes in STEPS
    section = step_nuscenes(tmp_path)
    assert len(section.rows) == 10 and 0.2 < section.metrics["mean_ap"] < 1 and 0.2 < section.metrics["nd_score"] < 1
    proc = run_cli("score", section.files["results"], section.files["gt"], "--json", "-q")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["mean_ap"] == section.metrics["mean_ap"] and doc["nd_score"] == section.metrics["nd_score"]


def test_parallel_npz_read_gives_the_same_arrays(tmp_path, scene, monkeypatch):
    path = tmp_path / "pred.npz"
    pred = copy_as_prediction(scene)
    dataset.save(pred, path)
    serial = dataset.load(path)
    monkeypatch.setattr(dataset, "_PARALLEL_READ_BYTES", 0)  # force the two-thread path
    parallel = dataset.load(path)
    for table in ("frames", "boxes", "racks", "sweeps"):
        a, b = getattr(serial, table), getattr(parallel, table)
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    np.testing.assert_array_equal(serial.frame_offsets, parallel.frame_offsets)


def test_warm_up_compiles_the_signature_evaluate_uses(scene):
    from fpeval.metrics.nuscenes.algo import warm_up

    warm_up()
    evaluate(scene, copy_as_prediction(scene))
    assert len(greedy_match.signatures) == 1


def test_threaded_classes_give_the_same_result(scene):
    pred = copy_as_prediction(scene)
    pred.boxes["center"] = pred.boxes["center"] + np.random.default_rng(5).normal(0, 0.6, pred.boxes["center"].shape)
    serial = evaluate(scene, pred, workers=1)
    threaded = evaluate(scene, pred, workers=3)
    from fpeval.cli.common import dumps_strict

    assert dumps_strict(serial.summary() | {"eval_time": 0}) == dumps_strict(threaded.summary() | {"eval_time": 0})
    assert 0 < serial.mean_ap < 1
    assert serial.details() == threaded.details()
