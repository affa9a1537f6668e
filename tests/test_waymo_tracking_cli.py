"""``fpeval track`` and ``fpeval score`` on Waymo tracks: the object.id round trip and task detection."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fpeval import dataset
from fpeval.converters.waymo_objects import objects_have_ids, read_objects
from fpeval.metrics.waymo_tracking import evaluate
from fpeval.synthetic_tracks import SegmentSpec, synthetic_segments
from fpeval.tracking.waymo import track
from tests.fuzz_inputs import run


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("waymo-track")
    gt, det = synthetic_segments(SegmentSpec(segments=2, frames=15, objects=8, seed=5))
    dataset.save(gt, tmp / "gt.npz")
    dataset.save(det, tmp / "det.npz")
    return tmp, gt, det


def test_track_to_bin_keeps_ids_and_scores_as_tracking(files, capsys):
    tmp, gt, det = files
    code, out, err = run(capsys, "track", tmp / "det.npz", "--gt", tmp / "gt.npz", "-o", tmp / "tracks.bin", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["boxes"] > 0 and doc["tracks"] > 0
    assert objects_have_ids(tmp / "tracks.bin")
    back = read_objects([tmp / "tracks.bin"], kind="pred")
    ours = track(det, gt=gt)
    assert sorted(back.boxes["track_id"].tolist()) == sorted(ours.boxes["track_id"].tolist())
    code, out, err = run(capsys, "export", "waymo", tmp / "gt.npz", "-o", tmp / "gt.bin", "-q")
    assert code == 0, err
    gt_back = read_objects([tmp / "gt.bin"], kind="gt")
    assert gt_back.boxes["track_id"].tolist() == gt.boxes["track_id"].tolist()  # GT object.id kept
    code, out, err = run(capsys, "score", tmp / "tracks.bin", tmp / "gt.bin", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["protocol"] == "waymo_tracking"
    expected = evaluate(gt, ours).metrics
    assert doc["metrics"]["VEHICLE"]["LEVEL_2"]["MOTA"] == pytest.approx(expected["VEHICLE"]["LEVEL_2"]["MOTA"], abs=0)
    code, out, err = run(capsys, "score", tmp / "tracks.bin", tmp / "gt.bin", "--task", "detection", "--json")
    assert code == 0, err
    assert json.loads(out)["protocol"] == "waymo"


def test_tracking_chosen_by_the_ids_is_said(files, capsys):
    """Track ids switch the metric from AP to MOTA: the note says so, and a detection-only option
    names --task detection instead of only refusing."""
    tmp, gt, det = files
    tracks = track(det, gt=gt)
    dataset.save(tracks, tmp / "tracks_said.npz")
    code, out, err = run(capsys, "score", tmp / "tracks_said.npz", tmp / "gt.npz")
    said = " ".join(err.split())  # the note is wrapped on stderr
    assert code == 0 and "carry track ids, so they are scored for tracking" in said and "--task detection" in said
    code, out, err = run(capsys, "score", tmp / "tracks_said.npz", tmp / "gt.npz", "--task", "tracking")
    assert code == 0 and "carry track ids" not in " ".join(err.split())
    from fpeval import api

    assert any("carry track ids" in n for n in api.score(tmp / "tracks_said.npz", tmp / "gt.npz").notes)
    code, out, err = run(capsys, "score", tmp / "tracks_said.npz", tmp / "gt.npz", "--breakdown", "velocity")
    assert code == 2 and "not velocity" in err and "--task detection" in err
    code, out, err = run(capsys, "score", tmp / "tracks_said.npz", tmp / "gt.npz", "--breakdown", "velocity",
                         "--task", "detection", "--json")
    assert code == 0 and json.loads(out)["protocol"] == "waymo"


def test_detections_scored_as_detection_unless_asked(files, capsys):
    tmp, _gt, _det = files
    code, out, err = run(capsys, "score", tmp / "det.npz", tmp / "gt.npz", "--json")
    assert code == 0 and json.loads(out)["protocol"] == "waymo"
    code, out, err = run(capsys, "score", tmp / "det.npz", tmp / "gt.npz", "--task", "tracking")
    assert code == 1 and "without a track id" in err and "fpeval track" in err
    code, out, err = run(capsys, "score", tmp / "det.npz", tmp / "gt.npz", "--task", "segmentation")
    assert code == 2


def test_track_report_table(files, capsys, tmp_path):
    tmp, _gt, _det = files
    code, _out, err = run(capsys, "track", tmp / "det.npz", "-o", tmp_path / "t.npz")
    assert code == 0, err
    t = dataset.load(tmp_path / "t.npz")
    assert (t.boxes["track_id"] != "").all() and t.meta.extra["tracking"]["tracker"] == "fastpillars_waymo"
    code, _out, err = run(capsys, "score", tmp_path / "t.npz", tmp / "gt.npz")
    assert code == 0, err
    assert "MOTA" in err and "LEVEL_1 = LEVEL_2" in err


def test_duplicate_gt_ids_in_a_frame_are_refused(files):
    _tmp, gt, det = files
    ids = gt.boxes["track_id"].copy()
    f = gt.box_frame_index()
    rows = np.flatnonzero(f == 3)
    same = rows[gt.label[rows] == gt.label[rows[0]]]
    if len(same) < 2:
        pytest.skip("no two boxes of one class in frame 3")
    ids[same[1]] = ids[same[0]]
    from dataclasses import replace

    from fpeval.errors import InputError

    bad = replace(gt, boxes={**gt.boxes, "track_id": ids, "num_points": np.full(gt.num_boxes, 50, np.int32)})
    with pytest.raises(InputError, match="twice in one frame"):
        evaluate(bad, track(det))


@pytest.mark.slow
def test_infer_track_score_on_a_generated_segment(tmp_path):
    """The whole chain on generated .tfrecord segments: convert -> infer -> track -> score."""
    from fpeval.model.config import load_config
    from fpeval.model.weights_npz import export_fused
    from tests.test_model_forward import random_fused, run_cli
    from tests.waymo_lidar_data import make_frame, write_segment

    rng = np.random.default_rng(5)
    segs = tmp_path / "segs"
    segs.mkdir()
    write_segment(segs / "segment-a.tfrecord", [make_frame(rng, "ctx_a", i) for i in range(4)])
    write_segment(segs / "segment-b.tfrecord", [make_frame(rng, "ctx_b", i) for i in range(3)])
    cfg = load_config("tiny_waymo")
    export_fused(tmp_path / "model.npz", random_fused(cfg, seed=3), cfg)
    steps = [
        ("convert", "waymo", segs, "-o", tmp_path / "gt.npz", "-q"),
        ("infer", "--numpy", "--weights", tmp_path / "model.npz", "--dataset", tmp_path / "gt.npz", "--dataroot", segs,
         "-o", tmp_path / "preds.npz", "-q"),
        ("track", tmp_path / "preds.npz", "--gt", tmp_path / "gt.npz", "-o", tmp_path / "tracks.bin", "--score-thresh", "0.1", "-q"),
        ("export", "waymo", tmp_path / "gt.npz", "-o", tmp_path / "gt.bin", "-q"),
    ]
    for args in steps:
        r = run_cli(*args)
        assert r.returncode == 0, (args[0], r.stderr)
    gt = dataset.load(tmp_path / "gt.npz")
    assert (gt.boxes["track_id"] != "").all()  # Label.id kept from the segments
    r = run_cli("score", tmp_path / "tracks.bin", tmp_path / "gt.bin", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["protocol"] == "waymo_tracking" and doc["counts"]["sequences"] == 2
    assert doc["counts"]["predictions"] > 0


def test_tracking_difficulty_and_range_options(files, capsys, tmp_path):
    from dataclasses import replace

    tmp, gt, det = files
    dataset.save(track(det, gt=gt), tmp_path / "t.npz")
    diff = gt.boxes["difficulty"].copy()
    diff[::2] = 2  # labelled LEVEL_2
    dataset.save(replace(gt, boxes={**gt.boxes, "difficulty": diff}), tmp_path / "gt2.npz")
    code, out, err = run(capsys, "score", tmp_path / "t.npz", tmp_path / "gt2.npz", "--json", "--tracking-difficulty", "detection",
                         "--breakdown", "range")
    assert code == 0, err
    doc = json.loads(out)
    lv = doc["metrics"]["VEHICLE"]
    assert lv["LEVEL_1"] != lv["LEVEL_2"]  # LEVEL_2 GT (<= 5 points) leave LEVEL_1
    assert set(doc["breakdowns"]) == {"RANGE_[0, 30)", "RANGE_[30, 50)", "RANGE_[50, +inf)"}
    code, out, err = run(capsys, "score", tmp_path / "t.npz", tmp_path / "gt2.npz", "--json")
    same = json.loads(out)["metrics"]["VEHICLE"]
    assert same["LEVEL_1"] == same["LEVEL_2"] and same["LEVEL_2"] == lv["LEVEL_2"]



def test_view_trails_of_ego_frame_tracks_follow_the_vehicle(files):
    """Waymo boxes are in each frame's vehicle frame: a trail point of an earlier frame goes
    through the world (that frame's pose) into this frame's vehicle frame."""
    pytest.importorskip("matplotlib")
    from fpeval import protocols
    from fpeval.plots.bev import TRAIL_FRAMES, frame_scene

    _tmp, gt, det = files
    tracks = track(det, gt=gt)
    ctx, ts = tracks.frames["context_name"], tracks.frames["timestamp_us"]
    seg = np.flatnonzero(ctx == ctx[0])
    seg = seg[np.argsort(ts[seg])]
    here = int(seg[-1])
    pose = tracks.frames["ego_pose"]
    assert np.abs(pose[here][:3, 3] - pose[seg[0]][:3, 3]).max() > 1.0  # the vehicle drives
    proto = protocols.get("waymo_tracking")
    (m,) = proto.match_frames(tracks, gt, [str(tracks.frame_id[here])], 0.0, proto.resolve_options({}))
    sc = frame_scene(gt, tracks, m, proto.name)
    tid = tracks.boxes["track_id"]
    to_here = np.linalg.inv(pose[here])
    checked = 0
    for k, r in enumerate(m.pred_rows.tolist()):
        want = []
        for f in seg[-1 - TRAIL_FRAMES:-1].tolist():
            sl = tracks.frame_boxes(f)
            hit = np.flatnonzero(tid[sl] == tid[r])
            for c in tracks.center[sl][hit]:
                want.append((to_here @ pose[f] @ np.append(c, 1.0))[:2])
        want.append(sc.pred_boxes[k, :2])
        np.testing.assert_allclose(sc.pred_trails[k], np.array(want), atol=1e-9)
        checked += len(want) > 1
    assert checked > 0
