"""The nuScenes tracker (fpeval.tracking.nuscenes) against its plain-Python twin, and rule by rule."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fpeval import tracking
from fpeval.dataset import Meta, make_dataset
from fpeval.errors import InputError
from fpeval.tracking import TrackingRun
from fpeval.tracking.nuscenes import track
from tests import nusc_tracker_twin as twin
from tests.oracles import run_oracle
from tests.tracking_cases import CLASSES, pub_test_inputs, scenes


def _ids(ds) -> dict[str, list[str]]:
    return {tok: ds.boxes["track_id"][ds.frame_offsets[f]:ds.frame_offsets[f + 1]].tolist()
            for f, tok in enumerate(ds.frame_id.tolist())}


def _rows(ds, tracks) -> dict[str, list[list[float]]]:
    return {tok: tracks.boxes["center"][tracks.frame_offsets[f]:tracks.frame_offsets[f + 1]].tolist()
            for f, tok in enumerate(tracks.frame_id.tolist())}


def _check_against_twin(ds, tracks, expected) -> None:
    assert _ids(tracks) == {t: [b["tracking_id"] for b in v] for t, v in expected.items()}
    assert _rows(ds, tracks) == {t: [b["translation"] for b in v] for t, v in expected.items()}
    scores = {tok: tracks.score[tracks.frame_offsets[f]:tracks.frame_offsets[f + 1]].tolist()
              for f, tok in enumerate(tracks.frame_id.tolist())}
    assert scores == {t: [b["tracking_score"] for b in v] for t, v in expected.items()}


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("ties", [False, True])
@pytest.mark.parametrize("max_age", [0, 3, 6])
def test_greedy_matches_the_twin(seed, ties, max_age):
    ds = scenes(seed, ties=ties)
    frames, results = pub_test_inputs(ds)
    expected = twin.run(frames, results, hungarian=False, max_age=max_age)
    out = track(ds, max_age=max_age)
    _check_against_twin(ds, out, expected)
    assert out.num_boxes > 0.5 * ds.num_boxes  # a real run: most boxes are of tracking classes


def _one_scene(frames: list[list[tuple[str, tuple[float, float], tuple[float, float]]]], dt_us: int = 500_000,
               stamps: list[int] | None = None):
    """A predictions dataset of one scene: per frame, boxes (class, (x, y), (vx, vy))."""
    rows = [b for fr in frames for b in fr]
    n = len(rows)
    center = np.zeros((n, 3))
    center[:, :2] = [b[1] for b in rows] if n else np.zeros((0, 2))
    ts = stamps if stamps is not None else [1_000_000 + k * dt_us for k in range(len(frames))]
    meta = Meta(kind="pred", dataset="nuscenes", box_frame="global", class_names=CLASSES)
    return make_dataset(meta, {"frame_id": np.array([f"f{k}" for k in range(len(frames))]),
                               "scene_name": np.array(["scene-0001"] * len(frames)), "timestamp_us": np.array(ts)},
                        {"center": center, "size": np.ones((n, 3)), "yaw": np.zeros(n),
                         "velocity": np.array([b[2] for b in rows], dtype=np.float64).reshape(n, 2),
                         "label": np.array([CLASSES.index(b[0]) for b in rows], dtype=np.int16),
                         "score": np.linspace(0.9, 0.1, n) if n else np.zeros(0)},
                        frame_offsets=np.concatenate([[0], np.cumsum([len(f) for f in frames])]).astype(np.int64))


def test_velocity_gate_and_projection():
    # a car moving at 4 m/s: projected back by -v * 0.5 s = 2 m, it lands on the track
    moving = _one_scene([[("car", (0.0, 0.0), (0.0, 0.0))], [("car", (6.0, 0.0), (4.0, 0.0))]])
    assert _ids(track(moving)) == {"f0": ["1"], "f1": ["1"]}  # |6 - 2 - 0| = 4 <= gate 4
    # without the projection it would be 6 m away: the same box at rest starts a new track
    still = _one_scene([[("car", (0.0, 0.0), (0.0, 0.0))], [("car", (6.0, 0.0), (0.0, 0.0))]])
    assert _ids(track(still)) == {"f0": ["1"], "f1": ["2"]}
    # pedestrians have a 1 m gate
    ped = _one_scene([[("pedestrian", (0.0, 0.0), (0.0, 0.0))], [("pedestrian", (1.01, 0.0), (0.0, 0.0))]])
    assert _ids(track(ped)) == {"f0": ["1"], "f1": ["2"]}


def test_classes_never_match_and_non_tracking_classes_are_dropped():
    ds = _one_scene([[("car", (0.0, 0.0), (0.0, 0.0)), ("barrier", (5.0, 5.0), (0.0, 0.0))],
                     [("truck", (0.1, 0.0), (0.0, 0.0))]])
    out = track(ds)
    assert _ids(out) == {"f0": ["1"], "f1": ["2"]}
    assert out.num_boxes == 2


def test_greedy_takes_detections_in_order_and_the_first_track_on_ties():
    # two tracks at equal distance from the first detection: it takes track 1 (lower index)
    ds = _one_scene([[("car", (0.0, 0.0), (0.0, 0.0)), ("car", (2.0, 0.0), (0.0, 0.0))],
                     [("car", (1.0, 0.0), (0.0, 0.0)), ("car", (1.5, 0.0), (0.0, 0.0))]])
    assert _ids(track(ds)) == {"f0": ["1", "2"], "f1": ["1", "2"]}
    # the Hungarian assignment minimises the total instead (1 -> track 1 at 1 m, 1.5 -> track 2 at 0.5 m: same
    # here); a case where they differ: the first detection is closest to the second detection's only track
    ds = _one_scene([[("car", (0.0, 0.0), (0.0, 0.0)), ("car", (3.0, 0.0), (0.0, 0.0))],
                     [("car", (2.0, 0.0), (0.0, 0.0)), ("car", (6.5, 0.0), (0.0, 0.0))]])
    assert _ids(track(ds)) == {"f0": ["1", "2"], "f1": ["2", "3"]}  # greedy: 2 m -> track 2 (1 m), 6.5 unmatched
    assert _ids(track(ds, hungarian=True)) == {"f0": ["1", "2"], "f1": ["1", "2"]}  # 2+3.5 < 1+inf


def test_max_age_keeps_unmatched_tracks_moving_and_hidden():
    # the car is missed in frame 1; with max_age 3 its track survives (moved by +v * 0.5 s) and is not output
    frames = [[("car", (0.0, 0.0), (2.0, 0.0))], [], [("car", (2.0, 0.0), (2.0, 0.0))]]
    frames[1] = [("pedestrian", (30.0, 30.0), (0.0, 0.0))]  # a frame with boxes, but not the car
    ds = _one_scene(frames)
    assert _ids(track(ds, max_age=3)) == {"f0": ["1"], "f1": ["2"], "f2": ["1"]}
    assert _ids(track(ds, max_age=1)) == {"f0": ["1"], "f1": ["2"], "f2": ["3"]}


def test_an_empty_frame_drops_every_track_and_ids_restart_per_scene():
    ds = _one_scene([[("car", (0.0, 0.0), (0.0, 0.0))], [], [("car", (0.0, 0.0), (0.0, 0.0))]])
    assert _ids(track(ds)) == {"f0": ["1"], "f1": [], "f2": ["2"]}
    two = scenes(3, n_scenes=2)
    out = track(two)
    for sc in np.unique(two.frames["scene_name"]):
        frames = np.flatnonzero(two.frames["scene_name"] == sc)
        ids = [int(i) for f in frames for i in out.boxes["track_id"][out.frame_offsets[f]:out.frame_offsets[f + 1]]]
        assert min(ids) == 1


def test_a_frame_of_non_tracking_classes_only_is_an_empty_frame_with_a_note():
    ds = _one_scene([[("car", (0.0, 0.0), (0.0, 0.0))], [("barrier", (0.0, 0.0), (0.0, 0.0))],
                     [("car", (0.0, 0.0), (0.0, 0.0))]])
    run = TrackingRun()
    assert _ids(track(ds, run=run)) == {"f0": ["1"], "f1": [], "f2": ["2"]}
    assert "crashes" in run.notes[0] and "f1" in run.notes[0]


def test_frames_are_taken_in_timestamp_order_within_a_scene():
    # file order f0, f1, f2 but time order f0, f2, f1: with max_age 0, f2 (20 m away) ends f0's track,
    # so f1 starts a third one (in file order it would have continued track 1)
    ds = _one_scene([[("car", (0.0, 0.0), (0.0, 0.0))], [("car", (1.0, 0.0), (0.0, 0.0))],
                     [("car", (20.0, 0.0), (0.0, 0.0))]], stamps=[0, 1_000_000, 500_000])
    assert _ids(track(ds, max_age=0)) == {"f0": ["1"], "f1": ["3"], "f2": ["2"]}


def test_hungarian_drops_tracks_of_rejected_pairs():
    # one detection, two tracks: the min-cost assignment pairs it with track 1 (cheapest); a second
    # detection of another class gets an invalid pair (1e18): a new id, and its paired track is
    # dropped (it is in neither list, as in the official code)
    ds = _one_scene([[("car", (0.0, 0.0), (0.0, 0.0)), ("car", (50.0, 0.0), (0.0, 0.0))],
                     [("car", (0.5, 0.0), (0.0, 0.0)), ("truck", (50.0, 0.0), (0.0, 0.0))],
                     [("car", (50.0, 0.0), (0.0, 0.0))]])
    out = track(ds, hungarian=True, max_age=3)
    assert _ids(out) == {"f0": ["1", "2"], "f1": ["1", "3"], "f2": ["4"]}
    greedy = track(ds, max_age=3)
    assert _ids(greedy) == {"f0": ["1", "2"], "f1": ["1", "3"], "f2": ["2"]}  # greedy keeps track 2 aged


def test_nan_velocity_poisons_as_numpy_does_and_hungarian_refuses_it():
    ds = _one_scene([[("car", (0.0, 0.0), (np.nan, 0.0))], [("car", (0.0, 0.0), (0.0, 0.0))],
                     [("car", (0.0, 0.0), (0.0, 0.0))]])
    frames, results = pub_test_inputs(ds)
    run = TrackingRun()
    out = track(ds, run=run)
    _check_against_twin(ds, out, twin.run(frames, results, max_age=3))
    assert "NaN" in run.notes[0]
    with pytest.raises(InputError, match="velocity is not a number"):
        track(ds, hungarian=True)


def test_registry_dispatches_by_dataset_and_refuses_unknown_options():
    ds = scenes(0, n_scenes=1)
    out = tracking.run(ds, max_age=2)
    assert out.meta.extra["tracking"] == {"tracker": "nuscenes", "hungarian": False, "max_age": 2}
    with pytest.raises(TypeError, match="'score_thresh' does not apply to the nuscenes tracker"):
        tracking.run(ds, score_thresh=0.1)
    with pytest.raises(InputError, match="no tracker for dataset 'custom'"):
        tracking.run(ds.with_meta(dataset="custom"))


@pytest.mark.oracle
def test_hungarian_matches_the_twin_with_scipy(tmp_path):
    """--hungarian: fpeval's SciPy-step assignment inside the tracker against the twin calling
    SciPy's linear_sum_assignment itself (oracle venv)."""
    cases = []
    for seed in range(3):
        for ties in (False, True):
            ds = scenes(100 + seed, ties=ties)
            frames, results = pub_test_inputs(ds)
            cases.append((ds, frames, results))
    src, dst = tmp_path / "in.json", tmp_path / "out.json"
    src.write_text(json.dumps([{"frames": f, "results": r, "hungarian": True, "max_age": 3} for _, f, r in cases]))
    run_oracle("nuscenes-tracking", "../nusc_tracker_twin.py", src, dst)
    expected = [d["results"] for d in json.loads(dst.read_text())]
    for (ds, _, _), exp in zip(cases, expected, strict=True):
        _check_against_twin(ds, track(ds, hungarian=True), exp)
