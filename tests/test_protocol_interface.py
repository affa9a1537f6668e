"""The protocol interface around the shipped protocols: one sniffer, the dataset registry,
``fpeval.Evaluator``, report() without side effects, status enums, the one varint reader."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

import fpeval
from fpeval import dataset, protocols
from fpeval.dataset import Dataset
from fpeval.errors import InputError
from fpeval.protocols.sniff import sniff
from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions
from tests.nuscenes_helpers import copy_as_prediction, random_scene


def frames_slice(ds: Dataset, lo: int, hi: int) -> Dataset:
    """Frames ``lo:hi`` of ``ds`` with their boxes, sweeps and racks."""
    def cut(table: dict, offsets: np.ndarray) -> tuple[dict, np.ndarray]:
        a, b = int(offsets[lo]), int(offsets[hi])
        return {k: v[a:b] for k, v in table.items()}, offsets[lo:hi + 1] - offsets[lo]

    boxes, box_off = cut(ds.boxes, ds.frame_offsets)
    sweeps, sweep_off = cut(ds.sweeps, ds.sweep_offsets)
    racks, rack_off = cut(ds.racks, ds.rack_offsets)
    return replace(ds, frames={k: v[lo:hi] for k, v in ds.frames.items()}, boxes=boxes, frame_offsets=box_off,
                   sweeps=sweeps, sweep_offsets=sweep_off, racks=racks, rack_offsets=rack_off)


@pytest.fixture(scope="module")
def waymo():
    spec = SceneSpec(frames=7, gt_per_frame=9, pred_per_frame=12, seed=3)
    gt = synthetic_ground_truth(spec)
    return gt, synthetic_predictions(gt, spec)


@pytest.fixture(scope="module")
def nus():
    gt = random_scene(n_samples=7, per_sample=15, seed=5)
    rng = np.random.default_rng(5)
    pred = copy_as_prediction(gt, score=rng.uniform(0.05, 0.95, gt.num_boxes))
    pred.boxes["center"] = pred.boxes["center"] + rng.normal(0, 0.6, pred.boxes["center"].shape)
    return gt, pred


# ---- Evaluator -----------------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["waymo", "nus"])
def test_evaluator_gives_the_score_of_the_concatenation(request, which):
    gt, pred = request.getfixturevalue(which)
    options = {"breakdown": "range"} if which == "waymo" else {}
    want = fpeval.score(pred, gt, **options)
    ev = fpeval.Evaluator(gt, **options)
    for lo, hi in ((0, 2), (2, 3), (3, 7)):
        ev.update(frames_slice(pred, lo, hi))
    got = ev.compute()
    assert got.protocol == want.protocol

    def doc(result):  # nuScenes' eval_time is a wall clock
        return json.dumps({k: v for k, v in result.metrics.items() if k != "eval_time"}, sort_keys=True, default=str)

    assert doc(got) == doc(want)
    for name, arrays in want.pr.items():
        for key, arr in arrays.items():
            np.testing.assert_array_equal(got.pr[name][key], arr, err_msg=f"{name} {key}")


def test_evaluator_refuses_a_frame_twice_and_other_protocols_options(waymo):
    gt, pred = waymo
    ev = fpeval.Evaluator(gt)
    ev.update(frames_slice(pred, 0, 3))
    with pytest.raises(InputError, match="given in an earlier update"):
        ev.update(frames_slice(pred, 2, 4))
    with pytest.raises(TypeError, match="does not apply to the waymo protocol"):
        fpeval.Evaluator(gt, details_out="x.json")
    with pytest.raises(ValueError, match="before any update"):
        fpeval.Evaluator(gt).compute()


def test_evaluator_takes_per_box_arrays(nus):
    gt, pred = nus
    want = fpeval.score(pred, gt)
    ev = fpeval.Evaluator(gt)
    for lo, hi in ((0, 4), (4, 7)):
        part = frames_slice(pred, lo, hi)
        ev.update({"frame_id": np.repeat(part.frame_id, np.diff(part.frame_offsets)), "boxes": part.boxes7(),
                   "velocity": part.boxes["velocity"], "score": part.score, "label": part.label,
                   "attribute": part.boxes["attribute"]})
    assert ev.compute().metrics["nd_score"] == want.metrics["nd_score"]


# ---- report() has no side effects ------------------------------------------------------------------
@pytest.mark.parametrize("which", ["waymo", "nus"])
def test_report_twice_gives_the_same_notes(request, which):
    gt, pred = request.getfixturevalue(which)
    result = fpeval.score(pred, gt)
    proto = protocols.get(result.protocol)
    notes = list(result.notes)
    assert notes and any("GT" in n for n in notes)  # the counts note is made by evaluate()
    first, second = proto.report(result), proto.report(result)
    assert first == second and result.notes == notes


# ---- one sniffer -----------------------------------------------------------------------------------
def test_a_results_json_named_txt_is_the_same_to_read_inspect_and_score(nus, tmp_path):
    from fpeval.summary import summarize_file

    gt, pred = nus
    dataset.save(gt, tmp_path / "gt.npz")
    fpeval.export(pred, tmp_path / "results.txt", gt=gt)
    assert sniff(tmp_path / "results.txt").kind == "nuscenes_results"
    assert summarize_file(tmp_path / "results.txt")["type"] == "nuscenes_results"
    read = fpeval.read(tmp_path / "results.txt", gt=gt)
    assert read.num_boxes == pred.num_boxes
    got = fpeval.score(tmp_path / "results.txt", tmp_path / "gt.npz")
    assert got.metrics["nd_score"] == fpeval.score(read, gt).metrics["nd_score"]
    with pytest.raises(InputError, match="the two files look swapped"):  # a GT given as predictions: swapped
        fpeval.score(tmp_path / "gt.npz", tmp_path / "results.txt")
    dataset.save(read, tmp_path / "pred.npz")
    with pytest.raises(InputError, match="holds predictions only"):  # predictions on both sides
        fpeval.score(tmp_path / "pred.npz", tmp_path / "results.txt")


def test_a_waymo_objects_file_named_json_is_read_as_waymo(waymo, tmp_path):
    from fpeval.converters.waymo_sources import classify

    gt, pred = waymo
    files = fpeval.export(pred, tmp_path / "preds.json")
    assert sniff(files[0]).kind == "waymo_objects" and classify(files).type == "objects"
    assert fpeval.read(files[0], "pred").num_boxes == pred.num_boxes
    assert fpeval.score(files[0], gt).protocol == "waymo"


def test_sniff_names_what_no_protocol_reads(tmp_path):
    (tmp_path / "x.json").write_text('{"not": "results"}')
    with pytest.raises(InputError, match="JSON, but not a file fpeval reads"):
        sniff(tmp_path / "x.json")
    (tmp_path / "t.txt").write_text("hello\n")
    with pytest.raises(InputError, match="text, not a file fpeval reads"):
        fpeval.read(tmp_path / "t.txt")


# ---- the dataset registry --------------------------------------------------------------------------
def test_dataset_names_and_columns_come_from_the_protocols():
    names = dataset.dataset_names()
    assert {"waymo", "nuscenes", "custom"} <= set(names)
    assert dataset.spec("waymo").scores_in_unit_interval and not dataset.spec("nuscenes").scores_in_unit_interval
    assert dataset.spec("waymo").points_frame == "ego" and dataset.spec("nuscenes").points_frame == "lidar"
    assert "source_index" in dataset.TABLE_COLUMNS["box"] and "scene_name" in dataset.TABLE_COLUMNS["frame"]
    dataset.register_dataset(dataset.DatasetSpec("waymo"))  # a bare name (a second task of the dataset): no-op
    assert dataset.spec("waymo").scores_in_unit_interval
    with pytest.raises(ValueError, match="registered twice"):
        dataset.register_dataset(dataset.DatasetSpec("waymo", points_frame="lidar", scores_in_unit_interval=True))
    for proto in protocols.all_protocols():
        assert set(proto.dataset_names()) <= set(names)


def test_an_unregistered_dataset_name_is_refused(waymo):
    gt, _ = waymo
    with pytest.raises(dataset.FormatError, match="dataset 'av2' is not one of"):
        dataset.validate(gt.with_meta(dataset="av2"), "x.npz")


def test_class_lists_are_the_protocols_config_data():
    from fpeval.protocol_data import nuscenes_detection, waymo_class_names

    assert protocols.get("waymo").class_names() == waymo_class_names()
    assert protocols.get("nuscenes").class_names() == tuple(nuscenes_detection()["class_names"])
    assert len(protocols.get("nuscenes").attribute_names()) == 8


# ---- status enums, the varint reader -----------------------------------------------------------------
def test_match_statuses_are_the_enum_values(waymo):
    from fpeval.protocols.base import BoxStatus

    gt, pred = waymo
    proto = protocols.get("waymo")
    opts = proto.resolve_options({})
    (m,) = proto.match_frames(pred, gt, [str(gt.frame_id[0])], 0.3, opts)
    allowed = {s.value for s in BoxStatus}
    assert set(m.gt_status.tolist()) <= allowed and set(m.pred_status.tolist()) <= allowed
    assert m.counts["tp"] == int((m.pred_status == "tp").sum()) and m.levels == ("LEVEL_1", "LEVEL_2")
    assert BoxStatus.TP == "tp" and str(BoxStatus.BELOW) == "below"


def test_the_varint_kernel_matches_the_python_reader():
    from fpeval.converters import waymo_objects_wire as wire
    from fpeval.converters.protobuf_wire import Truncated, WireError, varint

    rng = np.random.default_rng(0)
    values = [0, 1, 127, 128, 300, 2**31 - 1, 2**32, 2**63 - 1, 2**64 - 1, *rng.integers(0, 2**62, 50).tolist()]
    for v in values:
        enc = bytearray()
        x = int(v)
        while True:
            enc.append((x & 0x7F) | (0x80 if x > 0x7F else 0))
            x >>= 7
            if not x:
                break
        got, pos = varint(bytes(enc), 0)
        kv, kpos = wire._varint(np.frombuffer(bytes(enc), np.uint8), 0, len(enc))
        assert (got, pos) == (v, len(enc)) == (int(kv), kpos)
        with pytest.raises(Truncated):
            varint(bytes(enc[:-1]), 0)
        assert wire._varint(np.frombuffer(bytes(enc[:-1]) or b"\x80", np.uint8), 0, len(enc) - 1)[1] == -1
    with pytest.raises(WireError, match="longer than 10 bytes"):
        varint(b"\xff" * 11, 0)


def _per_frame_counts_twin(gt, pred):
    """The plain version: a dict from frame id to row."""
    extra = [f for f in pred.frame_id.tolist() if f not in set(gt.frame_id.tolist())]
    ids = gt.frame_id.tolist() + extra
    row = {f: i for i, f in enumerate(ids)}
    out = {}
    for side, ds in (("gt", gt), ("pred", pred)):
        counts = np.zeros(len(ids), dtype=np.int64)
        for f, n in zip(ds.frame_id.tolist(), np.diff(ds.frame_offsets).tolist(), strict=True):
            counts[row[f]] += n
        out[side] = counts
    return ids, out


def test_per_frame_counts_equal_their_twin_for_shared_missing_extra_and_reordered_frames():
    from fpeval.dataset import concatenate
    from fpeval.protocols.base import per_frame_counts
    from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions

    gt = synthetic_ground_truth(SceneSpec(frames=12, seed=2))
    pred = synthetic_predictions(gt, SceneSpec(frames=12, seed=3))
    other = synthetic_predictions(synthetic_ground_truth(SceneSpec(frames=3, seed=9)), SceneSpec(frames=3, seed=4))
    rng = np.random.default_rng(0)
    frame = [pred.select_frames(np.arange(12) == i) for i in range(12)]
    cases = {"same frames": pred, "some missing": pred.select_frames(rng.random(12) < 0.6),
             "reordered": concatenate([frame[i] for i in rng.permutation(12)]),
             "extra frames": concatenate([pred.select_frames(np.arange(12) % 2 == 0), other])}
    for name, p in cases.items():
        got = per_frame_counts(gt, p)
        ids, want = _per_frame_counts_twin(gt, p)
        assert got["frame_id"].tolist() == ids, name
        for side in ("gt", "pred"):
            assert got[side].dtype == np.int64 and got[side].tolist() == want[side].tolist(), (name, side)
        assert (len(ids) > gt.num_frames) == (name == "extra frames")
