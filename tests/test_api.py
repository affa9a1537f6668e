"""The Python API: fpeval.score gives the CLI's numbers on both protocols; inputs as paths,
Datasets and dicts of arrays; options of another protocol refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import fpeval
from fpeval import dataset
from fpeval.errors import FormatError, InputError
from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions
from fpeval.synthetic_nuscenes import (
    NuScenesSpec,
    ResultsSpec,
    synthetic_results,
    write_dataroot,
    write_results,
)
from tests.cli import CliResult, invoke

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args: str) -> CliResult:
    return invoke(*args, cwd=ROOT)


@pytest.fixture(scope="module")
def waymo_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("waymo_api")
    spec = SceneSpec(frames=12, gt_per_frame=25, pred_per_frame=60, seed=3)
    gt = synthetic_ground_truth(spec)
    pred = synthetic_predictions(gt, spec)
    dataset.save(gt, d / "gt.npz")
    dataset.save(pred, d / "pred.npz")
    return d / "pred.npz", d / "gt.npz"


@pytest.fixture(scope="module")
def nuscenes_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("nusc_api")
    root = d / "root"
    write_dataroot(root, NuScenesSpec(scenes={"mini_val": 2}, samples_per_scene=4, annotations_per_sample=12, version="v1.0-mini"))
    gt = fpeval.read(root, version="v1.0-mini", split="mini_val")
    dataset.save(gt, d / "gt.npz")
    write_results(d / "results.json", synthetic_results(gt, ResultsSpec(seed=1)))
    return d / "results.json", d / "gt.npz"


def test_waymo_score_equals_the_cli(waymo_files):
    pred, gt = waymo_files
    result = fpeval.score(pred, gt, breakdown="range")
    assert result.protocol == "waymo"
    cli = _cli("score", str(pred), str(gt), "--breakdown", "range", "--json", "-q")
    assert cli.returncode == 0, cli.stderr
    assert json.loads(cli.stdout) == json.loads(json.dumps(result.to_json()))
    vehicle = result.metrics["metrics"]["VEHICLE"]["LEVEL_2"]
    assert 0.0 < vehicle["APH"] <= vehicle["AP"] <= 1.0
    # PR arrays per breakdown entry, per-frame counts over both sides.
    curve = result.pr["OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2"]
    assert curve["precision"].shape == curve["recall"].shape == curve["score_cutoffs"].shape
    gt_ds, pred_ds = dataset.load(gt), dataset.load(pred)
    assert result.per_frame["gt"].sum() == gt_ds.num_boxes
    assert result.per_frame["pred"].sum() == pred_ds.num_boxes


def test_waymo_score_from_datasets_and_dicts(waymo_files):
    pred, gt = waymo_files
    ref = fpeval.score(pred, gt).metrics
    gt_ds, pred_ds = dataset.load(gt), dataset.load(pred)
    assert fpeval.score(pred_ds, gt_ds).metrics == ref
    members = dict(np.load(pred))
    assert fpeval.score(members, dict(np.load(gt))).metrics == ref
    # What a training loop holds: per-box arrays, classes by name.
    per_box = {
        "frame_id": pred_ds.frame_id[pred_ds.box_frame_index()],
        "boxes": pred_ds.boxes7(),
        "score": pred_ds.score,
        "name": np.array(pred_ds.meta.class_names)[pred_ds.label],
    }
    assert fpeval.score(per_box, gt_ds).metrics["metrics"] == ref["metrics"]


def test_nuscenes_score_equals_the_cli(nuscenes_files, tmp_path):
    results, gt = nuscenes_files
    details = tmp_path / "details.json"
    result = fpeval.score(results, gt, details_out=details)
    assert result.protocol == "nuscenes" and details.exists()
    cli = _cli("score", str(results), str(gt), "--json", "-q")
    assert cli.returncode == 0, cli.stderr
    doc = json.loads(cli.stdout)
    from fpeval.jsonio import dumps_strict

    ours = json.loads(dumps_strict(result.to_json()))
    doc.pop("eval_time"), ours.pop("eval_time")
    assert doc == ours
    assert 0.0 < result.metrics["nd_score"] < 1.0
    assert set(result.pr) == set(json.loads(details.read_text()))


def test_nuscenes_per_box_predictions(nuscenes_files):
    results, gt = nuscenes_files
    gt_ds = dataset.load(gt)
    pred = fpeval.read(results, gt=gt_ds)
    ref = fpeval.score(pred, gt_ds).metrics
    per_box = {
        "frame_id": pred.frame_id[pred.box_frame_index()],
        "boxes": pred.boxes7(),
        "score": pred.score,
        "label": pred.label,
        "velocity": pred.boxes["velocity"],
        "attribute": pred.boxes["attribute"],
    }
    got = fpeval.score(per_box, gt_ds).metrics
    # The results JSON carries num_pts, which the per-box form leaves unknown; the metric ignores it.
    for key in ("mean_ap", "nd_score", "label_aps", "tp_errors"):
        assert got[key] == ref[key], key


def test_options_of_another_protocol_are_refused(waymo_files, nuscenes_files):
    with pytest.raises(TypeError, match="details_out.*does not apply to the waymo protocol"):
        fpeval.score(*waymo_files, details_out="x.json")
    with pytest.raises(TypeError, match="breakdown.*does not apply to the nuscenes protocol"):
        fpeval.score(*nuscenes_files, breakdown="range")
    with pytest.raises(TypeError, match=r"breakdown.: unknown value .distance. \(choose from none, object_type, range"):
        fpeval.score(*waymo_files, breakdown="distance")
    cli = _cli("score", *map(str, waymo_files), "--details-out", "x.json")
    text = " ".join(cli.stderr.replace("│", " ").split())
    assert cli.returncode == 2 and "--details-out" in text and "applies to nuscenes, nuscenes_tracking only; these files are waymo" in text


def test_bad_dict_input_is_one_message(waymo_files):
    pred, gt = waymo_files
    gt_ds = dataset.load(gt)
    bad = {"frame_id": gt_ds.frame_id[:2], "boxes": np.zeros((2, 6)), "score": np.ones(2), "label": np.zeros(2, int)}
    with pytest.raises(FormatError, match=r"<predictions>: boxes: shape \(2, 6\)"):
        fpeval.score(bad, gt_ds)
    nan = {"frame_id": gt_ds.frame_id[:1], "boxes": np.full((1, 7), np.nan), "score": np.ones(1), "label": np.zeros(1, int)}
    with pytest.raises(FormatError, match="<predictions>"):
        fpeval.score(nan, gt_ds)
    with pytest.raises(InputError, match="unknown protocol 'argoverse2'"):
        fpeval.score(pred, gt, protocol="argoverse2")
    with pytest.raises(InputError, match="holds waymo data, not nuscenes"):
        fpeval.score(pred, gt, protocol="nuscenes")


def test_read_and_convert_round_trip(waymo_files, tmp_path):
    pred, gt = waymo_files
    bins = fpeval.export(pred, tmp_path / "pred.bin")
    back = fpeval.convert(bins, tmp_path / "back.npz", kind="pred")
    assert back.num_boxes == dataset.load(pred).num_boxes
    assert fpeval.score(tmp_path / "back.npz", gt).metrics["metrics"] == fpeval.score(pred, gt).metrics["metrics"]


def test_infer_equals_the_cli(tmp_path):
    from tests.test_model_forward import (
        TINY,
        export_fused,
        nuscenes_like_split,
        random_fused,
        run_cli,
    )

    weights = tmp_path / "tiny.npz"
    export_fused(weights, random_fused(TINY), TINY)
    gt, root = nuscenes_like_split(tmp_path, n_frames=2)
    preds = fpeval.infer(weights, dataset_gt=gt, dataroot=root, nsweeps=3)
    r = run_cli("infer", "--weights", weights, "--dataset", gt, "--dataroot", root, "--nsweeps", 3, "-q", "-o", tmp_path / "cli.npz")
    assert r.returncode == 0, r.stderr
    cli = dataset.load(tmp_path / "cli.npz")
    assert preds.num_frames == 2 and preds.num_boxes == cli.num_boxes > 0
    for key in ("center", "size", "yaw", "score", "label", "attribute"):
        np.testing.assert_array_equal(preds.boxes[key], cli.boxes[key])
    with pytest.raises(ValueError, match="exactly one of points= or dataset_gt="):
        fpeval.infer(weights)
