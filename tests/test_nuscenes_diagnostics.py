"""Non-official nuScenes diagnostics (per distance / size bin) and --frames with-predictions.

A bin's numbers are the devkit-equal metric (:func:`fpeval.metrics.nuscenes.evaluate`, checked
against nuscenes-devkit by tests/test_nuscenes_parity.py) on the inputs filtered by the bin, each
side by its own box; these tests check the filter and the labelling.
"""

from __future__ import annotations

import json

import numpy as np

from fpeval import api, dataset
from fpeval.metrics.nuscenes import evaluate, load_config
from fpeval.metrics.nuscenes.diagnostics import diagnostics
from fpeval.metrics.nuscenes.filters import ego_distance
from tests.nuscenes_helpers import copy_as_prediction, random_scene


def _scene():
    gt = random_scene(n_samples=8, per_sample=40, seed=5)
    rng = np.random.default_rng(5)
    pred = copy_as_prediction(gt, score=rng.uniform(0, 1, gt.num_boxes))
    c = pred.boxes["center"].copy()
    c[:, :2] += rng.normal(0, 0.6, (len(c), 2))  # some matches at 0.5 m, some across bin edges
    b = dict(pred.boxes)
    b["center"] = c
    return gt, dataset.make_dataset(pred.meta, pred.frames, b, frame_offsets=pred.frame_offsets)


def test_distance_bins_equal_the_metric_on_filtered_inputs():
    gt, pred = _scene()
    cfg = load_config()
    bins = diagnostics(gt, pred, "distance", evaluate, cfg)
    assert [b.name for b in bins] == ["[0, 20) m", "[20, 30) m", "[30, 40) m", "[40, 50) m", "[50, +inf) m"]
    ego = gt.frames["ego_pose"][:, :3, 3]
    g_d = ego_distance(gt.center, ego[gt.box_frame_index()])
    p_d = ego_distance(pred.center, ego[pred.box_frame_index()])  # same samples, same order
    for b, (lo, hi) in zip(bins[:2], ((0, 20), (20, 30)), strict=True):
        ref = evaluate(gt.select_boxes((g_d >= lo) & (g_d < hi)), pred.select_boxes((p_d >= lo) & (p_d < hi)), cfg)
        assert b.result.mean_ap == ref.mean_ap and b.result.nd_score == ref.nd_score
        assert b.gt_boxes == int(((g_d >= lo) & (g_d < hi)).sum())
    assert 0 < bins[0].result.mean_ap < 1 and bins[4].gt_boxes == 0
    assert sum(b.gt_boxes for b in bins) == gt.num_boxes


def test_cli_diagnostics_and_frames_are_labelled(tmp_path, capsys):
    from tests.fuzz_inputs import run

    gt, pred = _scene()
    dataset.save(gt, tmp_path / "gt.npz")
    dataset.save(pred.select_boxes(pred.box_frame_index() < 6), tmp_path / "pred.npz")
    code, out, err = run(capsys, "score", tmp_path / "pred.npz", tmp_path / "gt.npz", "--diagnostics", "distance,size",
                         "--frames", "with-predictions", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["non_official"] == ["frames with-predictions", "diagnostics distance", "diagnostics size"]
    assert doc["frames"]["gt_frames"] == 8 and doc["frames"]["gt_frames_kept"] == 6
    assert [b["bin"] for b in doc["diagnostics"]["size"]["bins"]][0] == "[0, 1) m"
    assert doc["diagnostics"]["distance"]["official"] is False and "ego_dist" in doc["diagnostics"]["distance"]["filter"]
    assert "per-distance diagnostics [NON-OFFICIAL" in err.replace("\n", " ") or "NON-OFFICIAL" in err
    ref = api.score(pred.select_frames(np.arange(8) < 6), gt.select_frames(np.arange(8) < 6))
    assert doc["mean_ap"] == ref.metrics["mean_ap"]
