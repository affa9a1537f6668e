"""The Waymo config as validated data: a custom file changes the numbers; a bad one is one line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import fpeval
from fpeval import dataset
from fpeval.errors import InputError
from fpeval.metrics.waymo.config import CONFIG_PATH, load_config
from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions
from tests.cli import invoke

ROOT = Path(__file__).resolve().parents[1]


def _shipped() -> dict:
    return json.loads(CONFIG_PATH.read_text())


def _write(tmp_path: Path, doc: dict) -> Path:
    p = tmp_path / "cfg.json"
    p.write_text(json.dumps(doc))
    return p


def test_the_shipped_file_parses_as_a_custom_one(tmp_path):
    assert load_config(_write(tmp_path, _shipped())) == load_config()


@pytest.mark.parametrize(
    ("change", "field", "problem"),
    [
        (lambda d: d.pop("iou_thresholds"), "iou_thresholds", "missing key"),
        (lambda d: d.update(extra_key=1), "extra_key", "unknown key"),
        (lambda d: d["score_cutoffs"].update(count=0), "score_cutoffs.count", "must be positive"),
        (lambda d: d["score_cutoffs"].pop("step"), "score_cutoffs.step", "missing key"),
        (lambda d: d.update(iou_thresholds=[0.0, 0.7, 0.5]), "iou_thresholds", "must be 5 numbers"),
        (lambda d: d.update(matcher_type="TYPE_SCORE_FIRST"), "matcher_type", "fpeval implements only"),
        (lambda d: d.update(reported_types=["VEHICLE", "TRUCK"]), "reported_types", "distinct types"),
        (lambda d: d.update(all_ns=["SIGN"]), "all_ns", "every ALL_NS type must be a reported type"),
        (lambda d: d["range_breakdown"].update(edges_m=[50.0, 30.0]), "range_breakdown.edges_m", "increasing"),
        (lambda d: d["ground_truth"].update(level2_max_points="5"), "ground_truth.level2_max_points", "must be an integer"),
    ],
)
def test_a_bad_config_names_the_key(tmp_path, change, field, problem):
    doc = _shipped()
    change(doc)
    path = _write(tmp_path, doc)
    with pytest.raises(InputError) as err:
        load_config(path)
    assert str(err.value).startswith(f"{path}: {field}: ") and problem in str(err.value)


def test_a_custom_config_changes_the_numbers_through_api_and_cli(tmp_path):
    spec = SceneSpec(frames=8, gt_per_frame=20, pred_per_frame=50, seed=5)
    gt = synthetic_ground_truth(spec)
    dataset.save(gt, tmp_path / "gt.npz")
    dataset.save(synthetic_predictions(gt, spec), tmp_path / "pred.npz")
    doc = _shipped()
    doc["iou_thresholds"] = [0.0, 0.9, 0.8, 0.8, 0.8]
    strict = _write(tmp_path, doc)
    base = fpeval.score(tmp_path / "pred.npz", tmp_path / "gt.npz").metrics["metrics"]
    harder = fpeval.score(tmp_path / "pred.npz", tmp_path / "gt.npz", config=strict).metrics["metrics"]
    assert harder["VEHICLE"]["LEVEL_1"]["AP"] < base["VEHICLE"]["LEVEL_1"]["AP"]
    cli = invoke("score", tmp_path / "pred.npz", tmp_path / "gt.npz", "--config", strict, "--json", "-q")
    assert cli.returncode == 0, cli.stderr
    assert json.loads(cli.stdout)["metrics"] == json.loads(json.dumps(harder))
    doc["box_type"] = "TYPE_2D"
    bad = invoke("score", tmp_path / "pred.npz", tmp_path / "gt.npz", "--config", _write(tmp_path, doc))
    assert bad.returncode == 1 and bad.stderr.count("\n") == 1 and "box_type: fpeval implements only" in bad.stderr
