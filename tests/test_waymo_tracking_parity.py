"""fpeval's Waymo tracking metric against the official op (1.6.7 ``tracking_metrics``).

The op gets arrays built here, independently of fpeval's preprocessing: 0-point GT dropped,
types ``label + 1``, frame id = timestamp, sequence id = context name, object ids integers of
a per-side enumeration of the id strings (a different numbering than fpeval's). Cases exercise
identity switches (mismatches and evictions), misses, fragmented tracks, false tracks, 0-point
GT, labelled LEVEL_2 GT (the op counts every GT at both levels), duplicate prediction ids in a
frame, no-label-zone predictions, frames only one side has, and tracks from fpeval's tracker.
MOTA, MOTP, miss, mismatch, FP and the chosen cutoff must be identical (float32 bits).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from fpeval.dataset import concatenate
from fpeval.metrics.waymo_tracking import evaluate
from fpeval.synthetic_tracks import SegmentSpec, synthetic_segments, tracked_predictions
from fpeval.tracking.waymo import track
from tests.oracles import run_oracle

pytestmark = pytest.mark.oracle
FIELDS = (("mota", "MOTA"), ("motp", "MOTP"), ("miss", "miss"), ("mismatch", "mismatch"), ("fp", "fp"),
          ("score_cutoff", "score_cutoff"))


def _op_arrays(gt, pred):
    def keys(ds):
        ctx = ds.frames["context_name"]
        ts = ds.frames["timestamp_us"].astype(np.int64)
        f = ds.box_frame_index()
        return ctx[f].astype(str), ts[f]

    def ids(strings):
        table = {s: i for i, s in enumerate(sorted(set(strings.tolist())))}
        return np.array([1000 + 7 * table[s] for s in strings.tolist()], dtype=np.int64)

    keep = gt.boxes["num_points"] > 0
    g_ctx, g_ts = keys(gt)
    p_ctx, p_ts = keys(pred)
    seq_g = np.char.add(np.char.add(g_ctx, "|"), gt.boxes["track_id"].astype(str))
    seq_p = np.char.add(np.char.add(p_ctx, "|"), pred.boxes["track_id"].astype(str))
    return {
        "gt_bbox": gt.boxes7()[keep].astype(np.float32), "gt_type": (gt.label[keep] + 1).astype(np.uint8),
        "gt_frame_id": g_ts[keep], "gt_sequence_id": g_ctx[keep], "gt_object_id": ids(seq_g[keep]) if keep.any() else np.zeros(0, np.int64),
        "gt_difficulty": np.where(gt.boxes["difficulty"][keep] == 2, 2, 1).astype(np.uint8),
        "pred_bbox": pred.boxes7().astype(np.float32), "pred_type": (pred.label + 1).astype(np.uint8),
        "pred_score": pred.score.astype(np.float32), "pred_frame_id": p_ts, "pred_sequence_id": p_ctx,
        "pred_object_id": ids(seq_p), "pred_overlap_nlz": pred.boxes.get("overlap_nlz", np.zeros(pred.num_boxes, bool)),
        "range": np.array(1),
    }


def _edit(ds, **boxes):
    from dataclasses import replace

    return replace(ds, boxes={**ds.boxes, **boxes})


def quick_cases():
    gt, det = synthetic_segments(SegmentSpec(segments=2, frames=20, objects=10, zero_point_rate=0.1, seed=11))
    diff = gt.boxes["difficulty"].copy()
    diff[::4] = 2  # labelled LEVEL_2: the op still counts them at LEVEL_1
    gt = _edit(gt, difficulty=diff)
    cases = [("switches and fragments", gt, tracked_predictions(gt, seed=1, switch_rate=0.15, fragment_rate=0.1))]
    cases.append(("fpeval tracker", gt, track(det, score_thresh=0.5)))
    return cases


def sweep_cases():
    cases = []
    for seed in range(8):
        spec = SegmentSpec(segments=2 + seed % 3, frames=15 + 5 * (seed % 4), objects=8 + 3 * seed, zero_point_rate=0.05 * (seed % 3),
                           false_positives=1.0 + seed, seed=100 + seed)
        gt, det = synthetic_segments(spec)
        tp = tracked_predictions(gt, seed=seed, detect_rate=0.6 + 0.05 * seed, switch_rate=0.03 * seed,
                                 fragment_rate=0.02 * (8 - seed), false_tracks=0.5 * seed, noise=0.05 + 0.03 * seed)
        cases.append((f"tracks seed {seed}", gt, tp))
        cases.append((f"tracker seed {seed}", gt, track(det, max_age=1 + seed % 4, score_thresh=0.3 + 0.08 * seed)))
    # Duplicate prediction ids in a frame (the op keeps the first of the subset) and NLZ predictions.
    gt, _det = synthetic_segments(SegmentSpec(segments=2, frames=12, objects=10, seed=7))
    tp = tracked_predictions(gt, seed=3)
    ids = tp.boxes["track_id"].copy()
    f = tp.box_frame_index()
    for fr in range(0, tp.num_frames, 3):
        rows = np.flatnonzero(f == fr)
        if len(rows) > 2:
            ids[rows[1]] = ids[rows[0]]
    nlz = np.zeros(tp.num_boxes, bool)
    nlz[::5] = True
    cases.append(("duplicate ids and nlz", gt, _edit(tp, track_id=ids, overlap_nlz=nlz)))
    # Frames only in the predictions, or only in the GT.
    keep_frames = np.arange(gt.num_frames) % 4 != 1
    keep = keep_frames[tp.box_frame_index()]
    cases.append(("frames missing from predictions", gt, tp.select_boxes(keep)))
    gt2, _ = synthetic_segments(SegmentSpec(segments=1, frames=10, objects=6, seed=8))
    cases.append(("a sequence only in predictions", gt, concatenate([tp, tracked_predictions(gt2, seed=2)])))
    return cases


def _check(cases, tmp):
    arrays = {"n_cases": np.array(len(cases))}
    for i, (_name, gt, pred) in enumerate(cases):
        for key, value in _op_arrays(gt, pred).items():
            arrays[f"c{i}__{key}"] = value
    np.savez(tmp / "cases.npz", **arrays)
    run_oracle("waymo", "waymo_tracking_runner.py", tmp / "cases.npz", tmp / "out.json")
    official = json.loads((tmp / "out.json").read_text())
    checked = 0
    for (name, gt, pred), op in zip(cases, official, strict=True):
        ours = evaluate(gt, pred, breakdown="range").op_rows()
        for b, row in enumerate(op["names"]):
            if "SIGN" in row:
                continue
            for op_key, key in FIELDS:
                assert np.float32(ours[row][key]) == np.float32(op[op_key][b]), (name, row, key, ours[row][key], op[op_key][b])
            checked += 1
    return checked


def test_the_ops_own_fake_data(tmp_path):
    """The op's tools/fake_ground_truths.bin and fake_predictions.bin (not shipped: point
    FPEVAL_WAYMO_FAKES at a folder holding them, e.g. waymo_open_dataset/metrics/tools of a
    source tree). Predictions there
    reuse GT ids, several in one frame: the duplicate rule is exercised."""
    import os
    from pathlib import Path

    from fpeval.converters.waymo_objects import read_objects

    tools = Path(os.environ.get("FPEVAL_WAYMO_FAKES", "/nonexistent"))
    if not (tools / "fake_predictions.bin").is_file():
        pytest.skip("FPEVAL_WAYMO_FAKES: a folder with the op's fake_ground_truths.bin / fake_predictions.bin")
    gt = read_objects([tools / "fake_ground_truths.bin"], kind="gt")
    pred = read_objects([tools / "fake_predictions.bin"], kind="pred")
    assert _check([("op fake data", gt, pred)], tmp_path) == 24


def test_quick_parity_with_the_op(tmp_path):
    assert _check(quick_cases(), tmp_path) == 2 * 24  # 3 classes x 2 levels, OBJECT_TYPE and 3 RANGE shards


@pytest.mark.slow
def test_parity_sweep_with_the_op(tmp_path):
    cases = sweep_cases()
    assert _check(cases, tmp_path) == 24 * len(cases)
    # The sweep really exercises the rules: mismatches, misses and FPs are not all zero.
    results = [evaluate(gt, pred).metrics for _n, gt, pred in cases]
    assert any(r[c]["LEVEL_2"]["mismatch"] > 0 for r in results for c in r)
    assert any(r[c]["LEVEL_2"]["fp"] > 0 for r in results for c in r)
