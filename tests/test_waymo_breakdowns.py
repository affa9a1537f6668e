"""Every breakdown generator of the op (1.6.7) and their combinations, against the op itself.

The op gets arrays built here, independently of fpeval's preprocessing (0-point GT dropped,
difficulty resolved, SIGN left in, GT speed = the ``velocity`` column with unknown -> 0) and a
config whose ``breakdown_generator_ids`` are the combination under test. Every entry fpeval
reports must equal the op's entry of the same name exactly: TP / FP / FN at all 101 cutoffs,
AP, APH, precision, recall and precision_ha bit for bit.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from fpeval.metrics.waymo import evaluate
from fpeval.metrics.waymo.breakdowns import GENERATORS, parse_breakdown
from tests.oracles import run_oracle
from tests.waymo_breakdown_cases import breakdown_cases, quick_case

ALL_OFFICIAL = "range,velocity,size,one_shard,all_but_sign"
# Combinations given to both sides: fpeval keys (OBJECT_TYPE is always first in fpeval).
COMBINATIONS = (
    ALL_OFFICIAL,
    "velocity",
    "size,range",
    "all_but_sign,velocity,one_shard",
)


def _op_arrays(gt, pred, keys):
    ids = list(gt.frame_id.tolist())
    ids += [f for f in pred.frame_id.tolist() if f not in set(ids)]
    pos = {f: i for i, f in enumerate(ids)}
    g_frame = np.array([pos[f] for f in gt.frame_id.tolist()], dtype=np.int64)[gt.box_frame_index()]
    p_frame = np.array([pos[f] for f in pred.frame_id.tolist()], dtype=np.int64)[pred.box_frame_index()]
    pts = gt.boxes["num_points"]
    raw = gt.boxes["difficulty"].astype(np.int64)
    level = np.where(raw != 0, raw, np.where(pts <= 5, 2, 1))
    keep = pts > 0
    speed = gt.boxes["velocity"].astype(np.float32)
    speed[np.isnan(speed).any(axis=1)] = 0.0
    gens = [GENERATORS[k].op_name for k in keys]
    return {
        "gt_bbox": gt.boxes7()[keep].astype(np.float32),
        "gt_type": (gt.label[keep] + 1).astype(np.uint8),
        "gt_frame_id": g_frame[keep],
        "gt_difficulty": level[keep].astype(np.uint8),
        "gt_speed": speed[keep],
        "pred_bbox": pred.boxes7().astype(np.float32),
        "pred_type": (pred.label + 1).astype(np.uint8),
        "pred_frame_id": p_frame,
        "pred_score": pred.score.astype(np.float32),
        "pred_overlap_nlz": pred.boxes.get("overlap_nlz", np.zeros(pred.num_boxes, dtype=bool)),
        "generators": np.array(",".join(gens)),
    }


def _run(tmp, runs):
    """runs: [(gt, pred, op generator keys)] -> the op's outputs, one per run."""
    arrays = {"n_cases": np.array(len(runs))}
    for i, (gt, pred, keys) in enumerate(runs):
        for key, value in _op_arrays(gt, pred, keys).items():
            arrays[f"c{i}__{key}"] = value
    np.savez(tmp / "cases.npz", **arrays)
    run_oracle("waymo", "waymo_runner.py", tmp / "cases.npz", tmp / "out.json")
    return json.loads((tmp / "out.json").read_text())


def _assert_equal(name, res, op):
    """Every fpeval entry equals the op's entry of the same name, bit for bit."""
    names = op["names"]
    for e in res.entries:
        assert e.name in names, (name, e.name)
        i = names.index(e.name)
        pr = np.asarray(op["precision_recall"][i])
        pr_ha = np.asarray(op["precision_recall_ha"][i])
        for col, ours in ((2, e.tp), (3, e.fp), (4, e.fn)):
            np.testing.assert_array_equal(ours, pr[:, col].astype(np.int64), err_msg=f"{name} {e.name} col {col}")
        np.testing.assert_array_equal(e.precision.astype(np.float64), pr[:, 0], err_msg=f"{name} {e.name} P")
        np.testing.assert_array_equal(e.recall.astype(np.float64), pr[:, 1], err_msg=f"{name} {e.name} R")
        np.testing.assert_array_equal(e.precision_ha.astype(np.float64), pr_ha[:, 0], err_msg=f"{name} {e.name} PH")
        assert e.ap == op["ap"][i] and e.aph == op["aph"][i], (name, e.name, e.ap, op["ap"][i], e.aph, op["aph"][i])


def _reported(keys):
    """Entries fpeval reports for ``keys`` (per class: VEHICLE, PEDESTRIAN, CYCLIST; 2 levels)."""
    shards = {"object_type": 3, "range": 9, "velocity": 15, "size": 6, "one_shard": 1, "all_but_sign": 1}
    return 2 * sum(shards[k] for k in keys)


@pytest.mark.oracle
def test_quick_case_every_generator_equals_the_op(tmp_path):
    """Default tier: one small case touching every rule, all official generators at once."""
    gt, pred = quick_case()
    keys = parse_breakdown(ALL_OFFICIAL)
    op = _run(tmp_path, [(gt, pred, keys)])[0]
    res = evaluate(gt, pred, breakdown=ALL_OFFICIAL)
    assert len(res.entries) == _reported(keys) == 70
    _assert_equal("quick", res, op)
    # The case is not trivial: the VELOCITY and SIZE shards have real curves.
    vel = [e for e in res.entries if e.generator == "VELOCITY"]
    assert sum(0.05 < e.ap < 0.99 for e in vel) >= 4
    assert any(e.fp.sum() != 0 for e in res.entries if e.generator == "SIZE" and e.shard == "large")


@pytest.mark.oracle
@pytest.mark.slow
def test_sweep_every_generator_and_combination_equals_the_op(tmp_path):
    cases = breakdown_cases()
    runs, ours = [], []
    for name, gt, pred in cases:
        for combo in COMBINATIONS:
            keys = parse_breakdown(combo)
            op_keys = keys if combo != "velocity" else ("velocity",)  # the op without OBJECT_TYPE
            runs.append((gt, pred, op_keys))
            ours.append((f"{name} [{combo}]", evaluate(gt, pred, breakdown=combo), keys, op_keys))
    official = _run(tmp_path, runs)
    for (label, res, keys, op_keys), op in zip(ours, official, strict=True):
        assert len(res.entries) == _reported(keys)
        if op_keys != keys:
            res.entries = [e for e in res.entries if e.generator != "OBJECT_TYPE"]
        _assert_equal(label, res, op)
    aps = np.array([a for op in official for a in op["ap"]])
    assert ((aps > 0.05) & (aps < 0.99)).sum() > 200


# ---- the rules on hand-made cases (no oracle) ------------------------------------------------
def _two_gt_case(speed_b=(5.0, 0.0), pred_x=2.25, far=True):
    """GT a (stationary) at x=10 and b (speed_b) right behind it; one prediction at pred_x
    between them (IoU with each < 0.7: unmatched), and optionally one far from both."""
    from tests.waymo_cases import box, gt_dataset, pred_dataset

    g = [box(10.0, 0, 1, 4.5, 2, 1.5, points=50), box(14.5, 0, 1, 4.5, 2, 1.5, points=50)]
    p = [box(10.0 + pred_x, 0, 1, 4.5, 2, 1.5, score=0.9)]
    if far:
        p.append(box(60.0, 30, 1, 4.5, 2, 1.5, score=0.8))
    gt = gt_dataset([g])
    from tests.waymo_cases import _with_boxes

    return _with_boxes(gt, velocity=np.array([[0.0, 0.0], list(speed_b)])), pred_dataset([p])


def _fp(res, name):
    return int(res.entry(name).fp[0])


def test_velocity_unmatched_prediction_is_fp_only_in_the_shard_of_its_largest_iou_gt():
    gt, pred = _two_gt_case()
    res = evaluate(gt, pred, breakdown="velocity")
    # Equal IoU with both GT (exactly between): the later GT (b, FAST) wins, as FindGTWithLargestIoU.
    assert _fp(res, "VELOCITY_TYPE_VEHICLE_FAST_LEVEL_2") == 2  # the straddling one + the far one
    assert _fp(res, "VELOCITY_TYPE_VEHICLE_STATIONARY_LEVEL_2") == 1  # only the far one
    for shard in ("SLOW", "MEDIUM", "VERY_FAST"):
        assert _fp(res, f"VELOCITY_TYPE_VEHICLE_{shard}_LEVEL_2") == 1
    assert int(res.entry("VELOCITY_TYPE_VEHICLE_FAST_LEVEL_2").fn[0]) == 1
    assert int(res.entry("VELOCITY_TYPE_VEHICLE_STATIONARY_LEVEL_2").fn[0]) == 1
    assert int(res.entry("VELOCITY_TYPE_VEHICLE_SLOW_LEVEL_2").fn[0]) == 0
    # Closer to a: its FP moves to STATIONARY.
    gt, pred = _two_gt_case(pred_x=1.5)
    res = evaluate(gt, pred, breakdown="velocity")
    assert _fp(res, "VELOCITY_TYPE_VEHICLE_STATIONARY_LEVEL_2") == 2
    assert _fp(res, "VELOCITY_TYPE_VEHICLE_FAST_LEVEL_2") == 1


def test_velocity_matched_prediction_counts_only_in_its_gt_shard():
    gt, pred = _two_gt_case(pred_x=0.05, far=False)  # matches a (IoU ~0.98)
    res = evaluate(gt, pred, breakdown="velocity")
    assert int(res.entry("VELOCITY_TYPE_VEHICLE_STATIONARY_LEVEL_2").tp[0]) == 1
    for shard in ("SLOW", "MEDIUM", "FAST", "VERY_FAST"):
        e = res.entry(f"VELOCITY_TYPE_VEHICLE_{shard}_LEVEL_2")
        assert int(e.tp[0]) == 0 and int(e.fp[0]) == 0  # neither TP nor FP elsewhere


def test_velocity_edges_and_unknown_speed():
    from fpeval.metrics.waymo.breakdowns import velocity_bin
    from fpeval.metrics.waymo.config import load_config

    cfg = load_config()
    f = np.float32
    speeds = np.array([[0.0, 0.0], [np.nextafter(f(0.2), f(0)), 0], [f(0.2), 0], [0, f(1.0)], [f(3.0), 0],
                       [np.nextafter(f(10), f(0)), 0], [f(10), 0], [0.12, 0.16]], dtype=np.float32)
    # 0.2 as a float constant is 0.200000003 in double: float32(0.2) itself is not below it.
    # (0.12, 0.16) as float32 is 0.19999999 m/s: STATIONARY.
    assert velocity_bin(speeds, len(speeds), cfg).tolist() == [0, 0, 1, 2, 3, 3, 4, 0]
    assert velocity_bin(None, 3, cfg).tolist() == [0, 0, 0]
    gt, pred = _two_gt_case(speed_b=(np.nan, 4.0))  # one component unknown: speed 0, as the op
    res = evaluate(gt, pred, breakdown="velocity")
    assert int(res.entry("VELOCITY_TYPE_VEHICLE_STATIONARY_LEVEL_2").fn[0]) == 2


def test_size_edge_is_7m_on_any_axis():
    from fpeval.metrics.waymo.breakdowns import size_bin
    from fpeval.metrics.waymo.config import load_config

    seven = np.float32(7.0)
    below = np.nextafter(seven, np.float32(0))
    b = np.array([[0, 0, 0, below, 2, 2, 0], [0, 0, 0, 7, 2, 2, 0], [0, 0, 0, 2, 7, 2, 0], [0, 0, 0, 2, 2, 7, 0],
                  [0, 0, 0, 2, 2, below, 0]], dtype=np.float32).astype(np.float64)
    assert size_bin(b, load_config()).tolist() == [0, 1, 1, 1, 0]


def test_one_shard_holds_signs_and_all_but_sign_does_not():
    from tests.waymo_cases import box, gt_dataset, pred_dataset

    gt = gt_dataset([[box(10, 0, 1, cls="VEHICLE"), box(20, 5, 1, 0.6, 0.1, 0.8, cls="SIGN")]])
    pred = pred_dataset([[box(10, 0, 1, cls="VEHICLE", score=0.9), box(40, 5, 1, 0.6, 0.1, 0.8, cls="SIGN", score=0.5)]])
    res = evaluate(gt, pred, breakdown="one_shard,all_but_sign")
    one, abs_ = res.entry("ONE_SHARD_LEVEL_2"), res.entry("ALL_BUT_SIGN_LEVEL_2")
    assert (int(one.tp[0]), int(one.fp[0]), int(one.fn[0])) == (1, 1, 1)
    assert (int(abs_.tp[0]), int(abs_.fp[0]), int(abs_.fn[0])) == (1, 0, 0)
    assert res.counts["gt_boxes"] == 1 and res.counts["one_shard_sign_gt"] == 1
    assert res.to_json()["breakdowns"]["ONE_SHARD"]["ONE_SHARD"]["LEVEL_2"]["AP"] == one.ap


def test_frame_context_shard_equals_object_type_on_those_frames():
    from tests.waymo_breakdown_cases import velocity_edges, with_context

    gt, pred = velocity_edges(3000)
    gt = with_context(gt, 1)
    res = evaluate(gt, pred, breakdown="time_of_day,weather")
    for field, gen in (("time_of_day", "TIME_OF_DAY"), ("weather", "WEATHER")):
        for value in sorted(set(gt.frames[field].tolist()) - {""}):
            keep = gt.frames[field] == value
            ids = set(gt.frame_id[keep].tolist())
            sub = evaluate(gt.select_frames(keep), pred.select_frames(np.isin(pred.frame_id, list(ids))))
            for cls in ("VEHICLE", "PEDESTRIAN", "CYCLIST"):
                for level in (1, 2):
                    ours = res.entry(f"{gen}_TYPE_{cls}_{value}_LEVEL_{level}")
                    ref = sub.entry(f"OBJECT_TYPE_TYPE_{cls}_LEVEL_{level}")
                    assert not ours.official
                    np.testing.assert_array_equal(ours.tp, ref.tp)
                    np.testing.assert_array_equal(ours.fp, ref.fp)
                    np.testing.assert_array_equal(ours.fn, ref.fn)
                    assert (ours.ap, ours.aph) == (ref.ap, ref.aph)
    assert res.to_json()["non_official"] == ["TIME_OF_DAY", "WEATHER"]


def test_parse_breakdown_and_the_option():
    from fpeval.metrics.waymo.breakdowns import BREAKDOWN_CHOICES
    from fpeval.protocols.waymo import _BREAKDOWNS, WaymoProtocol

    assert _BREAKDOWNS == BREAKDOWN_CHOICES
    assert parse_breakdown("size, range,size") == ("object_type", "size", "range")
    assert parse_breakdown(["velocity"]) == parse_breakdown("velocity") == ("object_type", "velocity")
    assert parse_breakdown("none") == ("object_type",)
    with pytest.raises(ValueError, match="unknown breakdown 'camera'"):
        parse_breakdown("range,camera")
    spec = {o.name: o for o in WaymoProtocol.all_options()}["breakdown"]
    assert spec.coerce(["range", "velocity"], "waymo") == spec.coerce("range,velocity", "waymo") == "range,velocity"
    with pytest.raises(ValueError, match="unknown value 'speed'"):
        spec.coerce("range,speed", "waymo")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    from fpeval.dataset import save
    from tests.waymo_breakdown_cases import cross_shard_overlaps

    tmp = tmp_path_factory.mktemp("breakdowns")
    gt, pred = cross_shard_overlaps(3100)
    save(gt, tmp / "gt.npz")
    save(pred.select_frames(np.arange(pred.num_frames) < 10), tmp / "pred.npz")
    return tmp, gt, pred


def test_cli_breakdown_list_json_keys_are_the_op_names(files, capsys):
    from tests.fuzz_inputs import run

    tmp, _, _ = files
    code, out, err = run(capsys, "score", tmp / "pred.npz", tmp / "gt.npz", "--breakdown", "range,velocity,size", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert len(doc["entries"]) == 2 * (3 + 9 + 15 + 6)
    assert "VELOCITY_TYPE_PEDESTRIAN_VERY_FAST_LEVEL_2" in doc["entries"] and "SIZE_TYPE_CYCLIST_large_LEVEL_1" in doc["entries"]
    assert list(doc["breakdowns"])[3:8] == [f"VELOCITY_{s}" for s in ("STATIONARY", "SLOW", "MEDIUM", "FAST", "VERY_FAST")]
    assert "TYPE_VEHICLE_SLOW" in err and "ground-truth-only" in err and "non_official" not in doc
    code, _, err = run(capsys, "score", tmp / "pred.npz", tmp / "gt.npz", "--breakdown", "range,camera")
    assert code == 2 and "unknown value 'camera'" in err


def test_frames_with_predictions_is_labelled_and_scores_the_subset(files, capsys):
    from fpeval import api
    from tests.fuzz_inputs import run

    tmp, gt, pred = files
    code, out, err = run(capsys, "score", tmp / "pred.npz", tmp / "gt.npz", "--frames", "with-predictions", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["frames"] == {"rule": "with-predictions", "official": False, "gt_frames": 16, "gt_frames_kept": 10,
                             "gt_boxes_dropped": int(gt.num_boxes - gt.frame_offsets[10])}
    assert doc["non_official"] == ["frames with-predictions"] and "NON-OFFICIAL" in err
    keep = np.arange(gt.num_frames) < 10
    ref = api.score(pred.select_frames(keep), gt.select_frames(keep))
    assert doc["metrics"] == json.loads(json.dumps(ref.metrics["metrics"]))
    full = api.score(tmp / "pred.npz", tmp / "gt.npz")
    assert full.metrics["metrics"]["VEHICLE"]["LEVEL_2"]["AP"] < doc["metrics"]["VEHICLE"]["LEVEL_2"]["AP"]


@pytest.mark.slow
def test_pictures_per_breakdown_generator(files, tmp_path):
    pytest.importorskip("matplotlib")
    from fpeval import api
    from fpeval.plots.curves import plot_result

    tmp, _, _ = files
    result = api.score(tmp / "pred.npz", tmp / "gt.npz", breakdown=["velocity", "size", "one_shard", "all_but_sign"])
    pictures = plot_result(result, tmp_path)
    assert [p.path.name for p in pictures] == ["waymo_pr.png", "waymo_pr_velocity.png", "waymo_pr_size.png",
                                               "waymo_pr_one_shard.png"]
    drawn = {k for p in pictures for k in p.drawn}
    assert {f"{e.name}|precision" for e in result.raw.entries} <= drawn  # every entry has its curve


@pytest.mark.oracle
@pytest.mark.slow
def test_velocity_on_the_ops_own_fake_files_equals_the_op(tmp_path):
    """waymo-open-dataset's metrics/tools/fake_ground_truths.bin and fake_predictions.bin (not
    shipped here: point FPEVAL_WAYMO_FAKES at a folder holding them)."""
    import os
    from pathlib import Path

    folder = os.environ.get("FPEVAL_WAYMO_FAKES")
    if not folder or not (Path(folder) / "fake_predictions.bin").exists():
        pytest.skip("FPEVAL_WAYMO_FAKES: a folder with the op's fake_ground_truths.bin / fake_predictions.bin")
    gt_bin, pred_bin = Path(folder) / "fake_ground_truths.bin", Path(folder) / "fake_predictions.bin"
    run_oracle("waymo", "waymo_objects_runner.py", gt_bin, pred_bin, "OBJECT_TYPE,VELOCITY", tmp_path / "out.json")
    op = json.loads((tmp_path / "out.json").read_text())[0]
    from fpeval import api

    res = api.score(pred_bin, gt_bin, breakdown="velocity", task="detection").raw  # the file carries object.id
    assert len(res.entries) == 36
    _assert_equal("fake files", res, op)


@pytest.mark.slow
def test_velocity_counts_equal_the_literal_twin():
    """The fused OBJECT_TYPE + VELOCITY kernel against the op's per-shard loop taken literally."""
    from fpeval.metrics.iou import iou_3d_aligned
    from fpeval.metrics.waymo.breakdowns import velocity_bin
    from fpeval.metrics.waymo.config import load_config
    from tests.test_waymo_metric import _reference_frames
    from tests.waymo_breakdown_cases import cross_shard_overlaps
    from tests.waymo_twins import reference_gt_only_counts

    cfg = load_config()
    gt, pred = cross_shard_overlaps(3200)
    gt, pred = gt.select_frames(np.arange(gt.num_frames) < 6), pred.select_frames(np.arange(pred.num_frames) < 6)
    res = evaluate(gt, pred, breakdown="velocity")
    names = cfg.velocity_shard_names
    for cname in ("VEHICLE", "PEDESTRIAN", "CYCLIST"):
        frames = _reference_frames(gt, pred, cname, cfg)
        t = cfg.type_id(cname)
        for f, fr in enumerate(frames):
            gs, ps = gt.frame_boxes(f), pred.frame_boxes(f)
            gsel = (gt.label[gs] + 1 == t) & (gt.boxes["num_points"][gs] > 0)
            psel = pred.label[ps] + 1 == t
            g7 = gt.boxes7()[gs][gsel].astype(np.float32).astype(np.float64)
            p7 = pred.boxes7()[ps][psel].astype(np.float32).astype(np.float64)
            fr["sub"] = velocity_bin(gt.boxes["velocity"][gs][gsel].astype(np.float32), len(g7), cfg)
            pi, gi = np.meshgrid(np.arange(len(p7)), np.arange(len(g7)), indexing="ij")
            iou = np.asarray(iou_3d_aligned(p7[pi.ravel()], g7[gi.ravel()])) if len(p7) and len(g7) else np.zeros(0)
            fr["iou"] = iou.astype(np.float32).reshape(len(p7), len(g7))
        counts, sha = reference_gt_only_counts(frames, 101, len(names))
        assert counts[:, :, 0].sum() > 0 and counts[:, :, 1].sum() > 0
        for s, shard in enumerate(names):
            for level in (1, 2):
                e = res.entry(f"VELOCITY_TYPE_{cname}_{shard}_LEVEL_{level}")
                np.testing.assert_array_equal(e.tp, counts[s, :, 0])
                np.testing.assert_array_equal(e.fp, counts[s, :, 1])
                np.testing.assert_array_equal(e.fn, counts[s, :, 2 if level == 1 else 3])
                from fpeval.metrics.waymo.ap import precision_recall

                fn = counts[s, :, 2 if level == 1 else 3]
                np.testing.assert_array_equal(e.precision_ha, precision_recall(counts[s, :, 0], counts[s, :, 1], fn, sha[s])[2])


@pytest.mark.slow
def test_report_has_the_breakdown_pictures_and_the_non_official_label(files, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from tests.fuzz_inputs import run

    tmp, _, _ = files
    code, out, err = run(capsys, "report", tmp / "pred.npz", tmp / "gt.npz", "-o", tmp_path / "r.html", "--breakdown",
                         "velocity,size", "--score-frames", "with-predictions", "--frames", "2", "--json")
    assert code == 0, err
    doc = json.loads(out)
    html = (tmp_path / "r.html").read_text()
    assert "NON-OFFICIAL" in html and "VELOCITY" in html and doc["metrics"]["non_official"] == ["frames with-predictions"]
    assert doc["images"] == 4  # OBJECT_TYPE, VELOCITY, SIZE curves + the worst frames
    code, _, err = run(capsys, "report", tmp / "pred.npz", tmp / "gt.npz", "-o", tmp_path / "r2.html", "--breakdown", "speed")
    assert code == 2 and "unknown value 'speed'" in err and not (tmp_path / "r2.html").exists()


@pytest.mark.oracle
@pytest.mark.slow
def test_frame_context_shards_equal_the_op_on_those_frames(tmp_path):
    """TIME_OF_DAY / WEATHER have no rule in the op (BreakdownGenerator::Create aborts on them);
    fpeval's rule puts a whole frame in the shard of its value, so each shard must equal the
    op's OBJECT_TYPE on the frames of that value."""
    from tests.waymo_breakdown_cases import velocity_edges, with_context

    gt, pred = velocity_edges(3300)
    gt = with_context(gt, 2)
    res = evaluate(gt, pred, breakdown="time_of_day,weather")
    runs, expected = [], []
    for field, gen in (("time_of_day", "TIME_OF_DAY"), ("weather", "WEATHER")):
        for value in sorted(set(gt.frames[field].tolist()) - {""}):
            keep = gt.frames[field] == value
            runs.append((gt.select_frames(keep), pred.select_frames(np.isin(pred.frame_id, gt.frame_id[keep])),
                         ("object_type",)))
            expected.append((gen, value))
    official = _run(tmp_path, runs)
    for (gen, value), op in zip(expected, official, strict=True):
        for cls in ("VEHICLE", "PEDESTRIAN", "CYCLIST"):
            for level in (1, 2):
                e = res.entry(f"{gen}_TYPE_{cls}_{value}_LEVEL_{level}")
                i = op["names"].index(f"OBJECT_TYPE_TYPE_{cls}_LEVEL_{level}")
                pr = np.asarray(op["precision_recall"][i])
                np.testing.assert_array_equal(e.tp, pr[:, 2].astype(np.int64))
                np.testing.assert_array_equal(e.fp, pr[:, 3].astype(np.int64))
                np.testing.assert_array_equal(e.fn, pr[:, 4].astype(np.int64))
                assert (e.ap, e.aph) == (op["ap"][i], op["aph"][i]), (gen, value, cls, level)
