"""KITTI metric: exact mode against the NumPy + shapely twin, the GT against itself, config data."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fpeval.errors import InputError
from fpeval.metrics.kitti import evaluate_boxes, load_config
from fpeval.metrics.kitti.config import DEFAULT_CONFIG, parse_config
from tests import kitti_twin
from tests.kitti_cases import as_detections, make_case

CFG = load_config()


def _assert_equal_to_twin(gt, dt):
    ours = evaluate_boxes(gt, dt, CFG, "exact")
    twin = kitti_twin.evaluate(gt, dt)
    assert set(twin) == set(ours.ap)
    for key, value in twin.items():
        for which in ("AP_R11", "AP_R40"):
            assert ours.ap[key][which] == pytest.approx(value[which], abs=1e-9), (key, which)
    return ours


def test_exact_equals_twin_quick():
    gt, dt = make_case(3, frames=5, gt_per_frame=8, fp_per_frame=5)
    ours = _assert_equal_to_twin(gt, dt)
    assert any(0 < v["AP_R40"] < 100 for v in ours.ap.values())


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(4))
def test_exact_equals_twin_sweep(seed):
    _assert_equal_to_twin(*make_case(100 + seed, frames=10, gt_per_frame=12, fp_per_frame=8, dont_care=3))


def _self_case():
    # enough evaluated boxes per class and difficulty (>= 40) for the 41 points to reach recall 1
    gt, _ = make_case(7, frames=60, gt_per_frame=24, fp_per_frame=0)
    easy = np.arange(len(gt.names)) % 2 == 0
    gt.occluded[easy] = 0
    gt.truncated[easy] = 0.0
    gt.bbox[easy, 3] = gt.bbox[easy, 1] + 60.0
    return gt, as_detections(gt)


def test_gt_against_itself_is_100_in_exact_mode():
    gt, dt = _self_case()
    res = evaluate_boxes(gt, dt, CFG, "exact")
    for (metric, cls, oset, diff), v in res.ap.items():
        if res.num_valid_gt[(cls, diff)] >= 40:
            assert v["AP_R40"] == pytest.approx(100.0, abs=1e-9), (metric, cls, oset, diff)
            assert v["AP_R11"] == pytest.approx(100.0, abs=1e-9), (metric, cls, oset, diff)
    assert min(res.num_valid_gt.values()) >= 40


def test_gt_against_itself_in_legacy_mode_keeps_the_port_fault():
    gt, dt = _self_case()
    res = evaluate_boxes(gt, dt, CFG, "legacy")
    # 2D boxes are exact in both modes; the port's float32 rotated IoU loses identical boxes
    assert res.ap[("bbox", "Car", "standard", "moderate")]["AP_R40"] == pytest.approx(100.0)
    assert res.ap[("3d", "Car", "standard", "moderate")]["AP_R40"] < 90.0


def test_ignored_detection_of_another_class_absorbs_a_gt():
    """A detection lower than the minimum height is ignored whatever its class, so a low
    Pedestrian detection on a Car GT makes that GT neither TP nor FN (the devkit's order)."""
    gt, dt = make_case(1, frames=1, gt_per_frame=1, fp_per_frame=0, dont_care=0)
    gt.names[:] = "Car"
    gt.bbox[0] = [100, 100, 200, 160]  # 60 px: evaluated at every difficulty
    gt.occluded[:] = 0
    gt.truncated[:] = 0
    det = as_detections(gt)
    res = evaluate_boxes(gt, det, CFG, "exact")
    assert res.ap[("bbox", "Car", "standard", "easy")]["AP_R11"] > 0
    det.names[:] = "Pedestrian"
    det.bbox[0] = [100, 100, 200, 120]  # 20 px high, overlap 1/3 with the GT box
    res = evaluate_boxes(gt, det, CFG, "exact")
    assert res.ap[("bbox", "Car", "standard", "easy")]["AP_R11"] == 0.0


def test_config_is_the_data_file():
    doc = json.loads(DEFAULT_CONFIG.read_text())
    assert CFG.classes == ("Car", "Pedestrian", "Cyclist")
    assert CFG.min_overlap("loose", "bev", "Pedestrian") == 0.25
    assert CFG.min_overlap("loose", "bbox", "Car") == 0.7
    assert CFG.min_height_px == (40.0, 25.0, 25.0)
    bad = dict(doc, overlaps={"standard": {"bbox": [0.7], "bev": [0.7, 0.5, 0.5], "3d": [0.7, 0.5, 0.5]}})
    with pytest.raises(InputError, match="overlaps"):
        parse_config(bad)
    with pytest.raises(InputError, match="unknown"):
        parse_config(dict(doc, extra=1))


def test_thresholds_twin():
    from fpeval.metrics.kitti.algo import sample_thresholds

    rng = np.random.default_rng(0)
    for n_gt in (1, 7, 40, 41, 300):
        scores = rng.uniform(0, 1, min(n_gt, 200))
        ours = sample_thresholds(scores.copy(), n_gt, 41)
        assert ours.tolist() == kitti_twin._thresholds(scores.tolist(), n_gt)
        assert len(ours) <= 42


def test_aos_rule_walks_the_frames_first_boxes():
    from fpeval.metrics.kitti.evaluate import aos_applies

    gt, dt = make_case(2, frames=3, dont_care=0)
    first = gt.offsets[:-1][np.diff(gt.offsets) > 0]
    gt.alpha[first[0]] = -10.0  # the first frame's first box has no alpha: the next frame decides
    assert aos_applies(gt, dt, -10.0)
    gt.alpha[first] = -10.0
    assert not aos_applies(gt, dt, -10.0)
    gt.alpha[:] = 0.0
    dt.alpha[:] = -10.0
    assert not aos_applies(gt, dt, -10.0)


def test_curves_envelope_twin():
    from fpeval.metrics.kitti.algo import curves

    rng = np.random.default_rng(1)
    pr = np.column_stack([rng.integers(0, 9, 30), rng.integers(0, 9, 30), rng.integers(0, 9, 30), rng.uniform(0, 5, 30)])
    pr[3, :2] = 0  # 0 / 0 precision: NaN, which the port's np.max carries to every earlier point
    c = curves(pr.astype(np.float64), 41)
    with np.errstate(divide="ignore", invalid="ignore"):
        prec = np.zeros(41)
        for i in range(30):
            prec[i] = pr[i, 0] / (pr[i, 0] + pr[i, 1])
    for i in range(30):
        prec[i] = np.max(prec[i:])
    np.testing.assert_array_equal(c["precision"], prec)
    assert np.isnan(c["precision"][:4]).all() and (c["precision"][30:] == 0).all()
