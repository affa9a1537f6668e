"""fpeval's Waymo tracker against the independent NumPy twin of the official code.

Every rule of tools/waymo_tracking (gating, velocity use, score threshold, max_age, id
assignment and reset, greedy order, empty frames, frame order) has a hand-built case here, and
generated segments mix them; the tracker's ids and output order must equal the twin's exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from fpeval.dataset import Meta, make_dataset
from fpeval.errors import InputError
from fpeval.synthetic_tracks import WAYMO_CLASS_NAMES, SegmentSpec, synthetic_segments
from fpeval.tracking import TrackingRun
from fpeval.tracking.waymo import track
from tests.waymo_tracker_twin import twin_track

V, P, C = 0, 1, 3  # label indices of VEHICLE, PEDESTRIAN, CYCLIST in Waymo files
SIGN = 2


def _with_rows(ds):
    ds.boxes["source_index"] = np.arange(ds.num_boxes, dtype=np.int64)
    return ds


def _ours(ds, **options):
    out = track(ds, **options)
    got = {}
    for f, fid in enumerate(out.frame_id.tolist()):
        sl = out.frame_boxes(f)
        pairs = list(zip(out.boxes["source_index"][sl].tolist(), [int(t) for t in out.boxes["track_id"][sl].tolist()], strict=True))
        if pairs:
            got[fid] = pairs
    return got, out


def _twin(ds, **kw):
    return {fid: pairs for fid, pairs in twin_track(ds, **kw).items() if pairs}


def _frames(boxes_per_frame, ctx="seg", t0=1_000_000, dt=100_000, poses=None, timestamps=None):
    """A predictions dataset from [[(x, y, vx, vy, label, score), ...] per frame]."""
    n = len(boxes_per_frame)
    ts = np.asarray(timestamps if timestamps is not None else [t0 + i * dt for i in range(n)], dtype=np.int64)
    rows = [(f, *b) for f, frame in enumerate(boxes_per_frame) for b in frame]
    arr = np.array([r[1:] for r in rows], dtype=np.float64).reshape(-1, 6)
    meta = Meta(kind="pred", dataset="waymo", box_frame="ego", class_names=WAYMO_CLASS_NAMES, source="<test>")
    frames = {"frame_id": np.array([f"{ctx}_{t}" for t in ts]), "timestamp_us": ts, "context_name": np.array([ctx] * n)}
    if poses is not None:
        frames["ego_pose"] = np.asarray(poses)
    m = len(rows)
    boxes = {"center": np.column_stack([arr[:, 0], arr[:, 1], np.ones(m)]), "size": np.ones((m, 3)), "yaw": np.zeros(m),
             "velocity": arr[:, 2:4], "label": arr[:, 4].astype(np.int16), "score": arr[:, 5]}
    return _with_rows(make_dataset(meta, frames=frames, boxes=boxes, box_frame=np.array([r[0] for r in rows], dtype=np.int64)))


def _ids(ds, **options):
    got, _ = _ours(ds, **options)
    assert got == _twin(ds, **{k: v for k, v in options.items() if k != "gt"})
    return [[t for _r, t in got.get(fid, [])] for fid in ds.frame_id.tolist()]


def test_gate_per_class_and_float32_boundary():
    # Vehicle gate 0.8: 0.79 matches, 0.81 starts a new track; the pedestrian gate 0.4 is tighter.
    assert _ids(_frames([[(0, 0, 0, 0, V, 0.9)], [(0.79, 0, 0, 0, V, 0.9)], [(1.60, 0, 0, 0, V, 0.9)]])) == [[1], [1], [2]]
    assert _ids(_frames([[(0, 0, 0, 0, P, 0.9)], [(0.39, 0, 0, 0, P, 0.9)], [(0.80, 0, 0, 0, P, 0.9)]])) == [[1], [1], [2]]
    # Exactly at the gate (float32 0.8 vs the float32 distance) still matches.
    x = float(np.float32(0.8))
    assert _ids(_frames([[(0, 0, 0, 0, V, 0.9)], [(x, 0, 0, 0, V, 0.9)]])) == [[1], [1]]
    assert _ids(_frames([[(0, 0, 0, 0, V, 0.9)], [(x, 0, 0, 0, V, 0.9)]], ), max_dist={"VEHICLE": 0.7}) == [[1], [2]]


def test_class_must_agree():
    assert _ids(_frames([[(0, 0, 0, 0, V, 0.9)], [(0.1, 0, 0, 0, C, 0.9)]])) == [[1], [2]]


def test_velocity_projects_the_detection_back():
    # 15 m/s at 10 Hz moves 1.5 m a frame: matched only because det - v * dt lands on the track.
    assert _ids(_frames([[(0, 0, 15, 0, V, 0.9)], [(1.5, 0, 15, 0, V, 0.9)], [(3.0, 0, 15, 0, V, 0.9)]])) == [[1], [1], [1]]
    assert _ids(_frames([[(0, 0, 0, 0, V, 0.9)], [(1.5, 0, 0, 0, V, 0.9)]])) == [[1], [2]]


def test_velocity_is_rotated_by_the_pose():
    yaw = np.pi / 2
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:3, 3] = [100.0, -20.0, 0.0]
    ds = _frames([[(0, 0, 15, 0, V, 0.9)], [(1.5, 0, 15, 0, V, 0.9)]], poses=[pose, pose])
    assert _ids(ds) == [[1], [1]]


def test_score_threshold_opens_tracks_but_any_score_continues_one():
    assert _ids(_frames([[(0, 0, 0, 0, V, 0.75)], [(0, 0, 0, 0, V, 0.76)]])) == [[], [1]]  # strict '>'
    assert _ids(_frames([[(0, 0, 0, 0, V, 0.9)], [(0.1, 0, 0, 0, V, 0.05)], [(0.2, 0, 0, 0, V, 0.05)]])) == [[1], [1], [1]]
    assert _ids(_frames([[(0, 0, 0, 0, V, 0.5)]]), score_thresh=0.4) == [[1]]


def test_float32_score_against_the_threshold_in_float64():
    s = float(np.float32(0.62))  # 0.6200000047...: above 0.62 in float64 (NumPy 1.x), equal in float32
    assert _ids(_frames([[(0, 0, 0, 0, V, s)]]), score_thresh=0.62) == [[1]]


def test_max_age_keeps_a_track_through_gaps():
    far = (50, 50, 0, 0, P, 0.9)  # keeps frames non-empty
    base = [[(0, 0, 0, 0, V, 0.9)], [far], [far], [(0.1, 0, 0, 0, V, 0.9)]]
    assert _ids(_frames(base)) == [[1], [2], [2], [1]]  # unseen for 2 frames (age 1 -> 2 -> 3): revived
    gap3 = [[(0, 0, 0, 0, V, 0.9)], [far], [far], [far], [(0.1, 0, 0, 0, V, 0.9)]]
    assert _ids(_frames(gap3))[4] != [1]
    assert _ids(_frames(gap3), max_age=4)[4] == [1]
    assert _ids(_frames(base), max_age=1)[3] != [1]


def test_aged_track_moves_with_its_last_velocity():
    far = (50, 50, 0, 0, P, 0.9)
    # The first frame's offset is 0 (time_lag 0); seen at frame 1, the track moves 1 m a frame after.
    ds = _frames([[(0, 0, 10, 0, V, 0.9)], [(1.0, 0, 10, 0, V, 0.9)], [far], [(3.0, 0, 10, 0, V, 0.9)]])
    assert _ids(ds)[3] == [1]
    still = _frames([[(0, 0, 10, 0, V, 0.9)], [(1.0, 0, 10, 0, V, 0.9)], [far], [(2.0, 0, 10, 0, V, 0.9)]])
    assert _ids(still)[3] != [1]


def test_empty_frame_ends_every_track():
    ds = _frames([[(0, 0, 0, 0, V, 0.9)], [], [(0.1, 0, 0, 0, V, 0.9)]])
    assert _ids(ds) == [[1], [], [2]]
    only_signs = _frames([[(0, 0, 0, 0, V, 0.9)], [(5, 5, 0, 0, SIGN, 0.9)], [(0.1, 0, 0, 0, V, 0.9)]])
    assert _ids(only_signs) == [[1], [], [2]]


def test_greedy_in_detection_order_not_by_score():
    # Two detections near one track: the first in input order takes it, even with a lower score.
    ds = _frames([[(0, 0, 0, 0, V, 0.9)], [(0.5, 0, 0, 0, V, 0.8), (0.1, 0, 0, 0, V, 0.99)]])
    assert _ids(ds) == [[1], [1, 2]]


def test_equal_distances_take_the_first_track():
    ds = _frames([[(-0.5, 0, 0, 0, V, 0.9), (0.5, 0, 0, 0, V, 0.9)], [(0, 0, 0, 0, V, 0.9)]])
    assert _ids(ds) == [[1, 2], [1]]


def test_output_order_matched_then_new():
    ds = _frames([[(0, 0, 0, 0, V, 0.9)], [(9, 9, 0, 0, V, 0.9), (0.1, 0, 0, 0, V, 0.9)]])
    got, out = _ours(ds)
    assert [r for r, _t in got[ds.frame_id[1]]] == [2, 1]  # matched row 2 first, then the new row 1


def test_ids_restart_per_segment_and_frames_in_timestamp_order():
    a = _frames([[(0, 0, 0, 0, V, 0.9)], [(0.1, 0, 0, 0, V, 0.9)]], ctx="a")
    b = _frames([[(0, 0, 0, 0, V, 0.9), (5, 0, 0, 0, V, 0.9)]], ctx="b")
    from fpeval.dataset import concatenate

    both = _with_rows(concatenate([b, a]))
    got, _ = _ours(both)
    assert got == _twin(both)
    assert [t for _r, t in got[b.frame_id[0]]] == [1, 2]
    assert [t for _r, t in got[a.frame_id[1]]] == [1]
    # Frames given out of timestamp order are tracked in timestamp order.
    shuffled = _frames([[(0.1, 0, 0, 0, V, 0.9)], [(0, 0, 0, 0, V, 0.5)]], timestamps=[2_000_000, 1_900_000])
    assert _ids(shuffled) == [[1], []]


def test_missing_frames_from_the_ground_truth_are_empty_frames():
    ds = _frames([[(0, 0, 0, 0, V, 0.9)], [(0.1, 0, 0, 0, V, 0.9)]], timestamps=[1_000_000, 1_200_000])
    gt_meta = Meta(kind="gt", dataset="waymo", box_frame="ego", class_names=WAYMO_CLASS_NAMES)
    ts = np.array([1_000_000, 1_100_000, 1_200_000])
    gt = make_dataset(gt_meta, frames={"frame_id": np.array([f"seg_{t}" for t in ts]), "timestamp_us": ts,
                                       "context_name": np.array(["seg"] * 3)})
    got, _ = _ours(ds, gt=gt)
    assert got == _twin(ds, extra_frames=[("seg_1100000", "seg", 1_100_000)])
    assert [t for _r, t in got[ds.frame_id[1]]] == [2]
    assert _ids(ds) == [[1], [1]]


@pytest.mark.parametrize("seed", range(6))
def test_generated_segments_equal_the_twin(seed):
    spec = SegmentSpec(segments=3, frames=25, objects=15, center_noise=0.05 + 0.1 * (seed % 3),
                       velocity_noise=0.2 * (seed % 2), false_positives=3.0, seed=seed)
    _gt, det = synthetic_segments(spec)
    det = _with_rows(det)
    rng = np.random.default_rng(seed)
    if seed % 2:  # shuffle the frame table: tracking order comes from the timestamps
        order = rng.permutation(det.num_frames)
        from fpeval.dataset import concatenate

        parts = []
        for f in order.tolist():
            sl = det.frame_boxes(f)
            keep = np.zeros(det.num_boxes, bool)
            keep[sl] = True
            part = det.select_boxes(keep)
            parts.append(_slice_frame(part, f))
        det = _with_rows(concatenate(parts))
    options = {"max_age": 1 + seed % 4, "score_thresh": [0.75, 0.5, 0.3][seed % 3]}
    got, out = _ours(det, **options)
    assert got == _twin(det, **options)
    assert sum(len(v) for v in got.values()) > 20


def _slice_frame(ds, f):
    from dataclasses import replace

    sl = ds.frame_boxes(f)
    frames = {k: v[f:f + 1] for k, v in ds.frames.items()}
    return replace(ds, frames=frames, frame_offsets=np.array([0, sl.stop - sl.start], dtype=np.int64),
                   boxes={k: v[sl] for k, v in ds.boxes.items()},
                   sweep_offsets=np.zeros(2, dtype=np.int64), rack_offsets=np.zeros(2, dtype=np.int64))


def test_poses_come_from_the_ground_truth_when_the_predictions_have_none():
    gt, det = synthetic_segments(SegmentSpec(segments=1, frames=15, objects=10, seed=3))
    det = _with_rows(det)
    poses = {fid: gt.frames["ego_pose"][i] for i, fid in enumerate(gt.frame_id.tolist())}
    from dataclasses import replace

    bare = replace(det, frames={**det.frames, "ego_pose": np.broadcast_to(np.eye(4), (det.num_frames, 4, 4)).copy()})
    got, _ = _ours(bare, gt=gt)
    assert got == _twin(bare, poses=poses)
    run = TrackingRun()
    track(bare, run=run)
    assert any("no vehicle poses" in n for n in run.notes)


def test_unknown_velocity_is_zero_and_said():
    ds = _frames([[(0, 0, np.nan, np.nan, V, 0.9)], [(0.1, 0, np.nan, np.nan, V, 0.9)]])
    run = TrackingRun()
    out = track(ds, run=run)
    assert out.boxes["track_id"].tolist() == ["1", "1"]
    assert any("without a velocity" in n for n in run.notes)
    assert out.meta.extra["tracking"]["notes"] == run.notes
    assert (run.scenes, run.frames, run.tracks) == (1, 2, 1)


def test_dispatch_through_the_registry():
    from fpeval import tracking

    ds = _frames([[(0, 0, 0, 0, V, 0.9)], [(0.1, 0, 0, 0, V, 0.9)]])
    out = tracking.run(ds, max_age=2)
    assert out.boxes["track_id"].tolist() == ["1", "1"]
    with pytest.raises(TypeError, match="hungarian"):
        tracking.run(ds, hungarian=True)


def test_bad_options_and_inputs():
    ds = _frames([[(0, 0, 0, 0, V, 0.9)]])
    with pytest.raises(InputError, match="max_dist"):
        track(ds, max_dist={"TRUCK": 1.0})
    with pytest.raises(InputError, match="max_age"):
        track(ds, max_age=-1)
    with pytest.raises(InputError, match="kind"):
        track(ds.with_meta(kind="gt"))
