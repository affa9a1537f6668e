"""The plug-in contract: a protocol defined in tests/toy_protocol.py alone, registered with one
call, runs every verb (convert, inspect, score, report, view, diff, export) and the Python API.

Nothing in fpeval names the toy dataset: if a verb needed an edit outside the toy's own file to
reach it, this test fails. The files are named with misleading suffixes (a ``.json`` ground
truth, a ``.bin`` predictions file) to show that they are recognised by content.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import fpeval
from fpeval import dataset, protocols
from fpeval.errors import InputError
from tests.fuzz_inputs import run

GT_TEXT = """TOYBOXES 1 gt
frame f0 100
box car 10.0 0.0 0.5 4.0 2.0 1.5 0.0
box car 20.0 5.0 0.5 4.0 2.0 1.5 0.3
box person 5.0 -3.0 0.9 0.6 0.6 1.8 0.0
frame f1 200
box car -8.0 2.0 0.5 4.0 2.0 1.5 1.0
"""
PRED_TEXT = """TOYBOXES 1 pred
frame f0 100
box car 10.3 0.2 0.5 4.0 2.0 1.5 0.0 0.9 flag
box car 30.0 0.0 0.5 4.0 2.0 1.5 0.0 0.8
box person 5.5 -3.0 0.9 0.6 0.6 1.8 0.0 0.4
frame f1 200
box car -8.5 2.0 0.5 4.0 2.0 1.5 1.0 0.7
"""
# At max_dist 1.0: car TP 2 of 3 predictions and 3 GT, person TP 1 of 1 / 1 (0.5 m away).
CAR = {"precision": 2 / 3, "recall": 2 / 3}
# At max_dist 0.45: the person (0.5 m) and the f1 car (0.5 m) no longer match; f0's car (0.36 m) does.
CAR_TIGHT = {"precision": 1 / 3, "recall": 1 / 3}


@pytest.fixture(scope="module")
def toy():
    proto = protocols.register("toy", "tests.toy_protocol:ToyProtocol")
    yield proto
    protocols.unregister("toy")


@pytest.fixture
def files(tmp_path, toy):
    gt, pred = tmp_path / "gt.json", tmp_path / "preds.bin"
    gt.write_text(GT_TEXT)
    pred.write_text(PRED_TEXT)
    return {"gt": gt, "pred": pred, "dir": tmp_path}


def test_the_registry_line_is_all_it_takes(toy):
    assert "toy" in protocols.names() and protocols.get("toy") is toy
    assert "toy" in dataset.dataset_names() and "toy_flag" in dataset.TABLE_COLUMNS["box"]
    assert protocols.for_dataset("toy") is toy


def test_sniffed_by_content_not_by_suffix(files):
    from fpeval.protocols.sniff import sniff

    found = sniff(files["gt"])
    assert (found.kind, found.protocol) == ("toy_boxes", "toy")
    assert sniff(files["pred"]).protocol == "toy"


def test_convert_inspect_export_round_trip(capsys, files):
    d = files["dir"]
    code, out, err = run(capsys, "convert", "toy", files["pred"], "-o", d / "preds.npz", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert (doc["kind"], doc["frames"], doc["boxes"], doc["source_type"]) == ("pred", 2, 4, "toy_boxes")
    ds = dataset.load(d / "preds.npz")
    assert ds.meta.dataset == "toy" and ds.boxes["toy_flag"].tolist() == [True, False, False, False]
    np.testing.assert_allclose(ds.score, [0.9, 0.8, 0.4, 0.7])

    code, out, _ = run(capsys, "inspect", files["pred"], "--json")
    info = json.loads(out)
    assert code == 0 and (info["type"], info["dataset"], info["boxes"]) == ("toy_boxes", "toy", 4)
    assert info["classes"]["car"]["boxes"] == 3 and info["classes"]["person"]["score_range"] == [0.4, 0.4]
    code, out, _ = run(capsys, "inspect", d / "preds.npz", "--json")
    assert code == 0 and json.loads(out)["type"] == "dataset"

    code, out, err = run(capsys, "export", "toy", d / "preds.npz", "-o", d / "again.txt", "--json")
    assert code == 0, err
    again = fpeval.read(d / "again.txt")
    for key in ("center", "size", "yaw", "score", "label", "toy_flag"):
        np.testing.assert_array_equal(again.boxes[key], ds.boxes[key])

    # a toy file given to another protocol's converter, and a Waymo file to the toy's
    code, _, err = run(capsys, "convert", "toy", d / "preds.npz", "-o", d / "x.npz")
    assert code == 1 and "not toy boxes text file" in err and not (d / "x.npz").exists()


def test_score_cli_flags_come_from_the_toy_options(capsys, files):
    d = files["dir"]
    code, out, err = run(capsys, "score", files["pred"], files["gt"], "--json", "--table-out", d / "t.csv")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["classes"]["car"]["precision"] == pytest.approx(CAR["precision"])
    assert doc["classes"]["car"]["recall"] == pytest.approx(CAR["recall"])
    assert doc["classes"]["person"]["f1"] == pytest.approx(1.0)
    assert doc["recall"] == pytest.approx(3 / 4) and "Toy detection" in err
    assert (d / "t.csv").read_text().splitlines()[1].startswith("car,0.666")
    code, out, _ = run(capsys, "score", files["pred"], files["gt"], "--json", "--max-dist", "0.45")
    assert code == 0 and json.loads(out)["classes"]["car"]["precision"] == pytest.approx(CAR_TIGHT["precision"])
    code, _, err = run(capsys, "score", files["pred"], files["gt"], "--breakdown", "range")
    assert code == 2 and "applies to waymo only" in err
    code, _, err = run(capsys, "score", "--help")
    assert code == 0 and "--max-dist" in err + _ and "Toy:" in err + _


def test_report_view_diff(capsys, files):
    pytest.importorskip("matplotlib")
    d = files["dir"]
    code, out, err = run(capsys, "report", files["pred"], files["gt"], "-o", d / "r.html", "--json", "--score-min", "0.5")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["protocol"] == "toy" and doc["images"] == 2 and doc["tables"] == 1  # toy_scores.png + the sheet
    assert doc["worst_frames"][0] == {"frame_id": "f0", "tp": 1, "fp": 1, "fn": 2}  # the person is below 0.5
    assert "Toy precision / recall per class" in (d / "r.html").read_text()

    code, out, err = run(capsys, "view", files["gt"], files["pred"], "--frame", "1", "-o", d / "v.png", "--json")
    assert code == 0, err
    row = json.loads(out)["frames"][0]
    assert (row["frame_id"], row["tp"], row["fp"], row["fn"], row["points"]) == ("f1", 1, 0, 0, None)

    other = PRED_TEXT.replace("0.9 flag", "0.5 flag")
    (d / "other.txt").write_text(other)
    code, out, err = run(capsys, "diff", files["pred"], d / "other.txt", "--gt", files["gt"], "--json")
    assert code == 3, err  # a score moved by 0.4: outside the score tolerance
    doc = json.loads(out)
    assert doc["protocol"] == "toy" and {(m["class_name"], m["metric"]) for m in doc["metrics"]} >= {("car", "f1")}
    assert max(f["max_abs_score_delta"] for f in doc["frames"]) == pytest.approx(0.4)


def test_python_api(files):
    d = files["dir"]
    gt = fpeval.read(files["gt"])
    assert gt.meta.kind == "gt" and gt.num_boxes == 4
    with pytest.raises(InputError, match="holds kind 'gt', expected 'pred'"):
        fpeval.read(files["gt"], "pred")
    result = fpeval.score(files["pred"], files["gt"], max_dist=0.45)
    assert result.protocol == "toy" and result.metrics["classes"]["car"]["recall"] == pytest.approx(CAR_TIGHT["recall"])
    with pytest.raises(TypeError, match="does not apply to the toy protocol"):
        fpeval.score(files["pred"], files["gt"], legacy_ap=True)
    fpeval.convert(files["pred"], d / "p.npz")
    assert fpeval.export(d / "p.npz", d / "p.txt") == [d / "p.txt"]
    assert fpeval.read(d / "p.txt").num_boxes == 4
    # in-memory predictions (per-box arrays) are scored by the GT's protocol
    preds = fpeval.read(files["pred"])
    same = fpeval.score({"frame_id": np.repeat(preds.frame_id, np.diff(preds.frame_offsets)), "boxes": preds.boxes7(),
                         "score": preds.score, "label": preds.label}, gt)
    assert same.metrics["classes"]["car"]["f1"] == pytest.approx(fpeval.score(preds, gt).metrics["classes"]["car"]["f1"])
    res = fpeval.diff(d / "p.npz", files["pred"], gt=files["gt"])
    assert res.within_tolerance and res.protocol == "toy"
    assert all(math.isclose(m.delta, 0.0, abs_tol=0) for m in res.metrics)


def test_python_api_pictures(files):
    pytest.importorskip("matplotlib")
    d = files["dir"]
    result = fpeval.score(files["pred"], files["gt"])
    assert [p.name for p in fpeval.plot_curves(result, d / "curves")] == ["toy_scores.png"]
    doc = fpeval.view(files["gt"], output=d / "gt.png", frame="f0")
    assert doc["frames"][0]["gt"] == 3 and not doc["predictions"]
    doc = fpeval.report(files["pred"], files["gt"], d / "r.html", frames=1)
    assert doc["metrics"]["classes"]["person"]["tp"] == 1


def test_evaluator_goes_through_the_same_interface(files):
    gt, preds = fpeval.read(files["gt"]), fpeval.read(files["pred"])
    ev = fpeval.Evaluator(files["gt"], max_dist=0.45)
    for f in range(preds.num_frames):
        rows = slice(preds.frame_offsets[f], preds.frame_offsets[f + 1])
        ev.update({"frame_id": np.full(rows.stop - rows.start, preds.frame_id[f]), "boxes": preds.boxes7()[rows],
                   "score": preds.score[rows], "label": preds.label[rows]})
    assert ev.compute().metrics == fpeval.score(preds, gt, max_dist=0.45).metrics
