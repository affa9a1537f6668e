"""fpeval track -> export nuscenes-tracking -> score, the Python API, and bad tracking inputs."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

import fpeval
from fpeval import dataset
from fpeval.converters.nuscenes_tables import convert_tables
from fpeval.synthetic_nuscenes import (
    NuScenesSpec,
    ResultsSpec,
    TrackingResultsSpec,
    synthetic_results,
    synthetic_tracking_results,
    write_dataroot,
    write_results,
)
from tests.fuzz_inputs import run


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("trk_cli")
    write_dataroot(tmp / "root", NuScenesSpec(version="v1.0-trainval", scenes={"val": 2}, samples_per_scene=6,
                                              annotations_per_sample=20, seed=3))
    gt = convert_tables(tmp / "root", "v1.0-trainval", "val")
    dataset.save(gt, tmp / "gt.npz")
    write_results(tmp / "det.json", synthetic_results(gt, ResultsSpec(seed=4, nan_velocity=0.0)))
    doc = synthetic_tracking_results(gt, TrackingResultsSpec(seed=5, shuffle_samples=False))
    (tmp / "trk.json").write_text(json.dumps(doc))
    return {"tmp": tmp, "gt": gt, "doc": doc}


def test_track_export_score_end_to_end(files, capsys):
    tmp = files["tmp"]
    code, out, err = run(capsys, "track", tmp / "det.json", "--gt", tmp / "gt.npz", "-o", tmp / "tracks.npz", "--json")
    assert code == 0, err
    summary = json.loads(out)
    assert summary["tracker"] == "nuscenes" and summary["max_age"] == 3 and summary["boxes"] > 0
    tracks = dataset.load(tmp / "tracks.npz")
    assert (tracks.boxes["track_id"] != "").all()
    code, out, err = run(capsys, "export", "nuscenes-tracking", tmp / "tracks.npz", "--gt", tmp / "gt.npz",
                         "-o", tmp / "tracking_results.json")
    assert code == 0, err
    doc = json.loads((tmp / "tracking_results.json").read_text())
    box = next(b for v in doc["results"].values() for b in v)
    assert set(box) == {"sample_token", "translation", "size", "rotation", "velocity", "tracking_id", "tracking_name",
                        "tracking_score"}
    code, out, err = run(capsys, "score", tmp / "tracking_results.json", tmp / "gt.npz", "--json", "-q")
    assert code == 0, err
    from_json = json.loads(out)
    assert 0 < from_json["amota"] <= 1 and from_json["tp"] > 0
    # the tracks npz is recognised as tracks too, and scores the same
    code, out, err = run(capsys, "score", tmp / "tracks.npz", tmp / "gt.npz", "--json", "-q")
    assert code == 0, err
    assert json.loads(out)["label_metrics"] == from_json["label_metrics"]


def test_python_api_track_and_score(files):
    tmp = files["tmp"]
    tracks = fpeval.track(tmp / "det.json", gt=tmp / "gt.npz", hungarian=True, max_age=1)
    assert tracks.meta.extra["tracking"] == {"tracker": "nuscenes", "hungarian": True, "max_age": 1}
    result = fpeval.score(tracks, tmp / "gt.npz")
    assert result.protocol == "nuscenes_tracking"
    assert result.metrics["amota"] == pytest.approx(np.nanmean(list(result.metrics["label_metrics"]["amota"].values())))
    with pytest.raises(TypeError, match="does not apply to the nuscenes tracker"):
        fpeval.track(tmp / "det.json", gt=tmp / "gt.npz", score_threshold=0.1)


def _write(tmp, name, doc):
    p = tmp / name
    p.write_text(json.dumps(doc))
    return p


def _one_line(err: str) -> str:
    lines = [x for x in err.strip().splitlines() if x]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_tracking_id_reused_across_classes(files, capsys):
    doc = copy.deepcopy(files["doc"])
    tokens = list(doc["results"])
    first = doc["results"][tokens[0]][0]
    later = next((t, i) for t in tokens[1:6] for i, b in enumerate(doc["results"][t])
                 if b["tracking_name"] != first["tracking_name"]
                 and first["tracking_id"] not in [x["tracking_id"] for x in doc["results"][t]])
    doc["results"][later[0]][later[1]]["tracking_id"] = first["tracking_id"]
    path = _write(files["tmp"], "reuse.json", doc)
    code, _, err = run(capsys, "score", path, files["tmp"] / "gt.npz")
    line = _one_line(err)
    assert code == 1
    assert f"sample {later[0]} box {later[1]}" in line and "earlier in the scene" in line


def test_tracking_id_twice_in_a_sample(files, capsys):
    doc = copy.deepcopy(files["doc"])
    tok = next(t for t, v in doc["results"].items() if len(v) >= 2)
    doc["results"][tok][1]["tracking_id"] = doc["results"][tok][0]["tracking_id"]
    code, _, err = run(capsys, "score", _write(files["tmp"], "twice.json", doc), files["tmp"] / "gt.npz")
    assert code == 1 and f"sample {tok} box 1" in _one_line(err) and "twice" in err


def test_missing_tracking_score(files, capsys):
    doc = copy.deepcopy(files["doc"])
    tok = next(t for t, v in doc["results"].items() if len(v) >= 3)
    del doc["results"][tok][2]["tracking_score"]
    code, _, err = run(capsys, "score", _write(files["tmp"], "noscore.json", doc), files["tmp"] / "gt.npz")
    line = _one_line(err)
    assert code == 1 and f"sample {tok} box 2" in line and "tracking_score" in line and "-1.0" in line


def test_tracking_file_scored_as_detection_and_the_reverse(files, capsys):
    tmp = files["tmp"]
    code, _, err = run(capsys, "score", tmp / "trk.json", tmp / "gt.npz", "--protocol", "nuscenes")
    line = _one_line(err)
    first_tok = next(t for t, v in files["doc"]["results"].items() if v)
    assert code == 1 and f"sample {first_tok} box 0" in line and "not nuscenes" in line
    code, _, err = run(capsys, "score", tmp / "det.json", tmp / "gt.npz", "--protocol", "nuscenes_tracking")
    line = _one_line(err)
    assert code == 1 and "box 0 has detection_name" in line and "fpeval track" in line
    # a detections npz forced onto the tracking metric: no track ids
    preds = fpeval.read(tmp / "det.json", gt=tmp / "gt.npz")
    dataset.save(preds, tmp / "det.npz")
    code, _, err = run(capsys, "score", tmp / "det.npz", tmp / "gt.npz", "--protocol", "nuscenes_tracking")
    line = _one_line(err)
    assert code == 1 and f"sample {preds.frame_id[0]} box 0 has no track_id" in line


def test_track_needs_the_gt_for_a_results_json(files, capsys):
    code, _, err = run(capsys, "track", files["tmp"] / "det.json", "-o", files["tmp"] / "x.npz")
    assert code == 1 and "gt" in _one_line(err)
    assert not (files["tmp"] / "x.npz").exists()


def test_curves_picture_draws_the_details_curves(files, tmp_path):
    pytest.importorskip("matplotlib")
    from fpeval.plots.curves import plot_result

    tmp = files["tmp"]
    result = fpeval.score(tmp / "trk.json", tmp / "gt.npz")
    (pic,) = plot_result(result, tmp_path)
    assert pic.path.name == "nuscenes_tracking.png" and pic.path.stat().st_size > 10_000
    details = result.raw.details()
    drawn = pic.drawn["car|mota"]
    conf = np.asarray(details["car"]["confidence"])
    first = int(np.flatnonzero(~np.isnan(conf))[0])
    np.testing.assert_array_equal(drawn["x"], np.asarray(details["car"]["recall_hypo"])[first:])
    np.testing.assert_array_equal(drawn["y"], np.asarray(details["car"]["mota"])[first:])
    assert "car|motp" in pic.drawn


def test_view_shows_track_ids_and_trails(files, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from fpeval import protocols
    from fpeval.plots.bev import frame_scene

    tmp = files["tmp"]
    gt = files["gt"]
    proto = protocols.get("nuscenes_tracking")
    opts = proto.resolve_options({})
    pred = proto.load_pred(tmp / "trk.json", gt, opts)
    scene_rows = np.flatnonzero(gt.frames["scene_name"] == gt.frames["scene_name"][0])
    last = str(gt.frame_id[scene_rows[np.argmax(gt.frames["timestamp_us"][scene_rows])]])
    (m,) = proto.match_frames(pred, gt, [last], 0.0, opts)
    sc = frame_scene(gt, pred, m, proto.name)
    assert sc.pred_track.tolist() == pred.boxes["track_id"][m.pred_rows].tolist()
    np.testing.assert_allclose([t[-1] for t in sc.pred_trails], sc.pred_boxes[:, :2], atol=1e-9)
    assert max(len(t) for t in sc.pred_trails) > 2  # tracks seen in earlier samples of the scene
    code, out, err = run(capsys, "view", tmp / "gt.npz", tmp / "trk.json", "--frame", last, "-o", tmp_path / "v.png", "--json")
    assert code == 0, err
    assert json.loads(out)["protocol"] == "nuscenes_tracking" and (tmp_path / "v.png").stat().st_size > 10_000


@pytest.mark.slow
def test_infer_track_score_end_to_end(tmp_path, capsys):
    """fpeval infer (NumPy model, tiny config, random weights) on a generated dataroot with points
    -> fpeval track -> export nuscenes-tracking -> score: every step through the CLI."""
    from fpeval.demo.model import seeded_weights
    from fpeval.model.config import load_config
    from fpeval.model.weights_npz import export_fused

    write_dataroot(tmp_path / "root", NuScenesSpec(version="v1.0-trainval", scenes={"val": 1}, samples_per_scene=4,
                                                   annotations_per_sample=10, seed=8, write_points=True))
    dataset.save(convert_tables(tmp_path / "root", "v1.0-trainval", "val"), tmp_path / "gt.npz")
    cfg = load_config("tiny")
    export_fused(tmp_path / "model.npz", seeded_weights(cfg), cfg)
    steps = [
        ("infer", "--numpy", "--weights", tmp_path / "model.npz", "--dataset", tmp_path / "gt.npz", "--dataroot",
         tmp_path / "root", "-o", tmp_path / "preds.npz", "-q"),
        ("track", tmp_path / "preds.npz", "--gt", tmp_path / "gt.npz", "-o", tmp_path / "tracks.npz", "-q"),
        ("export", "nuscenes-tracking", tmp_path / "tracks.npz", "--gt", tmp_path / "gt.npz", "-o", tmp_path / "t.json", "-q"),
        ("score", tmp_path / "t.json", tmp_path / "gt.npz", "--json", "-q"),
    ]
    for step in steps:
        code, out, err = run(capsys, *step)
        assert code == 0, f"{step[0]}: {err}"
    doc = json.loads(out)
    assert set(doc["label_metrics"]["amota"]) == {"bicycle", "bus", "car", "motorcycle", "pedestrian", "trailer", "truck"}
    assert dataset.load(tmp_path / "tracks.npz").meta.extra["tracking"]["tracker"] == "nuscenes"
