"""KITTI through the generic verbs and the API: score, --plots, view, report, inspect, options."""

from __future__ import annotations

import json

import numpy as np
import pytest

import fpeval
from fpeval import dataset
from tests.fuzz_inputs import run
from tests.kitti_cases import make_case
from tests.kitti_files import datasets


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("kitti_protocol")
    gt, dt = make_case(5, frames=6)
    g, p = datasets(gt, dt)
    dataset.save(g, d / "gt.npz")
    dataset.save(p, d / "pred.npz")
    return {"gt": d / "gt.npz", "pred": d / "pred.npz", "g": g, "p": p}


def test_score_json_and_tables(files, capsys):
    code, out, err = run(capsys, "score", files["pred"], files["gt"], "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["protocol"] == "kitti" and doc["iou_mode"] == "exact"
    assert set(doc["AP_R40"]) == {"standard", "loose"}
    assert set(doc["AP_R40"]["standard"]["Car"]) == {"bbox", "bev", "3d", "aos"}
    code, out, err = run(capsys, "score", files["pred"], files["gt"])
    assert code == 0 and "KITTI AP_R40" in err and "Car @0.7/0.7/0.7" in err


def test_option_of_another_protocol_is_a_usage_error(files, capsys):
    code, _, err = run(capsys, "score", files["pred"], files["gt"], "--breakdown", "range")
    assert code == 2, err
    code, _, err = run(capsys, "score", files["pred"], files["gt"], "--kitti-iou", "float16")
    assert code == 2, err


def test_plots_draw_the_metric_arrays(files, tmp_path):
    result = fpeval.score(str(files["pred"]), str(files["gt"]))
    from fpeval.plots.curves import plot_result

    pics = plot_result(result, tmp_path)
    assert sorted(p.path.name for p in pics) == ["kitti_pr_loose.png", "kitti_pr_standard.png"]
    drawn = {k: v for p in pics for k, v in p.drawn.items()}
    assert len(drawn) == 2 * 3 * 3 * 3  # sets x classes x metrics x difficulties
    name = "3d:Car:standard:hard"
    n = max(len(result.pr[name]["thresholds"]), 1)
    np.testing.assert_array_equal(drawn[f"{name}|precision"]["y"], result.pr[name]["precision"][:n])
    np.testing.assert_array_equal(drawn[f"{name}|precision"]["x"], result.pr[name]["recall"][:n])


@pytest.mark.slow
def test_view_report_inspect(files, tmp_path, capsys):
    code, out, err = run(capsys, "view", files["gt"], files["pred"], "--frame", "0", "-o", tmp_path / "f.png", "--json")
    assert code == 0, err
    assert (tmp_path / "f.png").stat().st_size > 10_000
    code, out, err = run(capsys, "report", files["pred"], files["gt"], "--frames", "2", "-o", tmp_path / "r.html", "--json")
    assert code == 0, err
    html = (tmp_path / "r.html").read_text()
    assert "KITTI precision / recall per class and difficulty (standard)" in html and "Worst frames" in html
    code, out, err = run(capsys, "inspect", files["gt"], "--json")
    assert code == 0, err
    assert json.loads(out)["dataset"] == "kitti"


def test_frame_marks_follow_the_metric(files):
    from fpeval.protocols import get

    proto = get("kitti")
    opts = proto.resolve_options({})
    errors = proto.frame_errors(files["p"], files["g"], 0.0, opts)
    ms = proto.match_frames(files["p"], files["g"], [str(f) for f in files["g"].frame_id], 0.0, opts)
    assert [m.counts["tp"] for m in ms] == errors["tp"].tolist()
    assert errors["tp"].sum() > 0 and errors["fp"].sum() > 0
    m = ms[0]
    tp_gt = m.gt_rows[m.gt_status == "tp"]
    # a GT marked TP points at a prediction marked TP that points back
    for g, d in zip(tp_gt, m.gt_match[m.gt_status == "tp"], strict=True):
        k = int(np.flatnonzero(m.pred_rows == d)[0])
        assert m.pred_status[k] == "tp" and m.pred_match[k] == g


def test_api_lidar_arrays_and_legacy_keyword(files):
    p = files["p"]
    arrays = {"frame_id": np.repeat(p.frame_id, np.diff(p.frame_offsets)), "boxes": p.boxes7(), "score": p.score,
              "label": p.label}
    res = fpeval.score(arrays, str(files["gt"]), kitti_iou="legacy")
    assert res.metrics["iou_mode"] == "legacy"
    assert any("legacy IoU" in n for n in res.notes)
    with pytest.raises(TypeError, match="kitti_iou"):
        fpeval.score(arrays, str(files["gt"]), kitti_iou="nope")


def test_evaluator_batches_equal_score(files):
    if not hasattr(fpeval, "Evaluator"):
        pytest.skip("fpeval.Evaluator comes with the protocol interface of issue 21")
    p = files["p"]
    rows = np.repeat(np.arange(p.num_frames), np.diff(p.frame_offsets))
    ev = fpeval.Evaluator(str(files["gt"]), kitti_iou="legacy")
    for batch in (range(0, 3), range(3, p.num_frames)):
        keep = np.isin(rows, list(batch))
        ev.update({"frame_id": p.frame_id[rows[keep]], "boxes": p.boxes7()[keep], "score": p.score[keep],
                   "label": p.label[keep]}, frames=[str(p.frame_id[f]) for f in batch])
    got = ev.compute()
    arrays = {"frame_id": p.frame_id[rows], "boxes": p.boxes7(), "score": p.score, "label": p.label}
    want = fpeval.score(arrays, str(files["gt"]), kitti_iou="legacy")
    assert got.metrics["AP_R40"] == want.metrics["AP_R40"] and got.metrics["AP_R11"] == want.metrics["AP_R11"]
