"""Waymo converters: Objects .bin, v1 .tfrecord, v2 parquet, export; against the official protos."""

from __future__ import annotations

import builtins
import io
import json
import struct
from pathlib import Path

import numpy as np
import pytest

from fpeval import dataset
from fpeval.converters import waymo_objects as wo
from fpeval.converters import waymo_parquet as wp
from fpeval.converters import waymo_protos
from fpeval.converters import waymo_tfrecord as wt
from fpeval.converters.waymo_sources import classify
from fpeval.errors import InputError, MissingExtraError
from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions
from tests.cli import run as run_cli
from tests.oracles import run_oracle
from tests.waymo_lidar_data import varint
from tests.waymo_v2_data import write_v2_folder

RUNNER = "waymo_protos_runner.py"


# ---- helpers --------------------------------------------------------------------------------
def assert_one_line_error(code: int, err: str, *needles: str) -> str:
    assert code == 1, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("fpeval: error: "), err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    assert "Traceback" not in err
    return lines[0]


def crc32c_twin(data: bytes) -> int:
    """Bit-by-bit CRC32C (the plain twin of the numba slicing-by-8 kernel)."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x82F63B78 if crc & 1 else crc >> 1
    return crc ^ 0xFFFFFFFF


def small_sets(seed: int = 3):
    spec = SceneSpec(frames=12, gt_per_frame=15, pred_per_frame=40, seed=seed)
    gt = synthetic_ground_truth(spec)
    return gt, synthetic_predictions(gt, spec)


def write_bin(path: Path, objects: list) -> Path:
    """Objects written with fpeval's runtime messages (lets tests write values the official
    enum setters refuse, such as type 7)."""
    m = waymo_protos.messages()
    objs = m.Objects()
    objs.objects.extend(objects)
    path.write_bytes(objs.SerializeToString())
    return path


def make_object(ctx="ctx", ts=1, box=(1.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.1), type_=1, score=None, points=None):
    m = waymo_protos.messages()
    o = m.Object()
    b = o.object.box
    b.center_x, b.center_y, b.center_z, b.length, b.width, b.height, b.heading = box
    o.object.type = type_
    if score is not None:
        o.score = score
    if points is not None:
        o.object.num_lidar_points_in_box = points
    o.context_name = ctx
    o.frame_timestamp_micros = ts
    return o


def make_frame(ctx: str, ts: int, labels: list[tuple], image_bytes: int = 0) -> bytes:
    """A Frame serialized by fpeval's runtime, with an unknown 'images' field of junk bytes."""
    m = waymo_protos.messages()
    f = m.Frame()
    f.context.name = ctx
    f.timestamp_micros = ts
    f.pose.transform.extend(np.eye(4).ravel().tolist())
    for box, type_ in labels:
        lab = f.laser_labels.add()
        b = lab.box
        b.center_x, b.center_y, b.center_z, b.length, b.width, b.height, b.heading = box
        lab.type = type_
        lab.num_lidar_points_in_box = 10
    data = f.SerializeToString()
    if image_bytes:  # field 4 (images), length-delimited: stands for a camera image
        payload = b"\xff" * image_bytes
        data += bytes([4 << 3 | 2]) + varint(len(payload)) + payload
    return data


def assert_same_dataset(a: dataset.Dataset, b: dataset.Dataset) -> None:
    assert a.meta.kind == b.meta.kind
    np.testing.assert_array_equal(a.frame_offsets, b.frame_offsets)
    for k in ("frame_id", "timestamp_us", "context_name"):
        np.testing.assert_array_equal(a.frames[k], b.frames[k], err_msg=k)
    for k in ("center", "size", "yaw", "label", "score", "num_points", "difficulty", "track_id", "velocity"):
        np.testing.assert_array_equal(a.boxes[k], b.boxes[k], err_msg=k)


# ---- official files (oracle) ----------------------------------------------------------------
@pytest.fixture(scope="module")
def official(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("official")
    run_oracle("waymo", RUNNER, "write", out, "11")
    return out


@pytest.mark.oracle
def test_field_numbers_and_types_match_the_official_protos(tmp_path):
    run_oracle("waymo", RUNNER, "descriptors", tmp_path / "d.json")
    official_fields = json.loads((tmp_path / "d.json").read_text())
    ours = waymo_protos.field_table()
    assert set(ours) == set(official_fields)
    checked = 0
    for message, fields in ours.items():
        for name, (number, type_, label) in fields.items():
            o_number, o_type, o_label = official_fields[message][name]
            assert number == o_number, (message, name)
            assert label == o_label, (message, name)
            # enums are declared int32 on purpose (same varint wire format)
            assert type_ == o_type or (type_ == "int32" and o_type == "enum"), (message, name, type_, o_type)
            checked += 1
    assert checked == sum(len(f) for f in ours.values()) == 34  # 30 + Context.stats and its 3 strings


def _expected_objects(e, kind: str):
    keep = e[f"{kind}_type"] != 0
    ctx, ts = e[f"{kind}_context"][keep], e[f"{kind}_timestamp"][keep]
    keys = [f"{c}_{t}" for c, t in zip(ctx, ts, strict=True)]
    frames = list(dict.fromkeys(f"{c}_{t}" for c, t in zip(e[f"{kind}_context"], e[f"{kind}_timestamp"], strict=True)))
    order = np.argsort([frames.index(k) for k in keys], kind="stable")  # by frame, file order within
    return keep, order, frames


@pytest.mark.oracle
@pytest.mark.parametrize("kind", ["gt", "pred"])
def test_reads_official_objects_exactly(official, kind):
    e = np.load(official / "expected.npz")
    warnings: list[str] = []
    ds = wo.read_objects([official / f"{kind}.bin"], warnings=warnings)  # kind auto-detected
    keep, order, frames = _expected_objects(e, kind)
    assert ds.meta.kind == kind and ds.meta.box_frame == "ego" and ds.meta.dataset == "waymo"
    assert ds.meta.class_names == ("VEHICLE", "PEDESTRIAN", "SIGN", "CYCLIST")
    assert ds.frame_id.tolist() == frames  # first-appearance order
    n_unknown = int((e[f"{kind}_type"] == 0).sum())
    assert n_unknown > 0 and ds.meta.extra["dropped_unknown_type"] == n_unknown
    assert warnings == [f"dropped {n_unknown} TYPE_UNKNOWN object(s) (the metric ignores type 0)"]
    np.testing.assert_array_equal(ds.boxes7(), e[f"{kind}_box"][keep][order])  # doubles: exact
    np.testing.assert_array_equal(ds.label, e[f"{kind}_type"][keep][order] - 1)
    np.testing.assert_array_equal(ds.boxes["track_id"], e[f"{kind}_id"][keep][order])
    speed = np.where(e[f"{kind}_has_speed"][:, None], e[f"{kind}_speed"], np.nan)
    np.testing.assert_array_equal(ds.boxes["velocity"], speed[keep][order])
    np.testing.assert_array_equal(ds.boxes["source_index"], np.flatnonzero(keep)[order])
    if kind == "gt":
        np.testing.assert_array_equal(ds.boxes["difficulty"], e["gt_difficulty"][keep][order])
        np.testing.assert_array_equal(ds.boxes["num_points"], e["gt_num_points"][keep][order])
        assert np.isnan(ds.score).all()
        assert (ds.boxes["num_points"] == 0).any() and (ds.boxes["difficulty"] == 0).any()
    else:
        np.testing.assert_array_equal(ds.score, e["pred_score_f32"][keep][order])  # float32 -> float64 exact
        np.testing.assert_array_equal(ds.boxes["overlap_nlz"], e["pred_overlap_nlz"][keep][order])
        assert (ds.boxes["num_points"] == -1).all()
    dataset.validate(ds)


@pytest.mark.oracle
def test_reads_official_tfrecords_exactly_and_skips_images(official, capsys):
    e = np.load(official / "expected_tf.npz")
    warnings: list[str] = []
    ds = wt.read_tfrecords([official], warnings=warnings)  # a folder of segments
    assert ds.meta.kind == "gt" and ds.meta.extra["source_format"] == "waymo_v1_tfrecord"
    assert ds.frames["context_name"].tolist() == e["frame_context"].tolist()
    np.testing.assert_array_equal(ds.frames["timestamp_us"], e["frame_timestamp"])
    np.testing.assert_array_equal(ds.frames["ego_pose"], e["frame_pose"])
    np.testing.assert_array_equal(ds.frames["lidar_to_ego"], e["frame_top_extrinsic"])
    for name in ("time_of_day", "location", "weather"):  # context.stats, '' where unset
        assert ds.frames[name].tolist() == e[f"frame_{name}"].tolist()
    keep = e["label_type"] != 0
    per_frame = [int(k.sum()) for k in np.split(keep, np.cumsum(e["frame_labels"])[:-1])]
    np.testing.assert_array_equal(np.diff(ds.frame_offsets), per_frame)
    assert 0 in per_frame  # the frame without labels is kept
    np.testing.assert_array_equal(ds.boxes7(), e["label_box"][keep])
    np.testing.assert_array_equal(ds.label, e["label_type"][keep] - 1)
    np.testing.assert_array_equal(ds.boxes["difficulty"], e["label_difficulty"][keep])
    np.testing.assert_array_equal(ds.boxes["num_points"], e["label_num_points"][keep])
    np.testing.assert_array_equal(ds.boxes["track_id"], e["label_id"][keep])
    assert ds.meta.extra["dropped_unknown_type"] == int((~keep).sum())
    # Images / range images / camera labels never reach the protobuf runtime.
    for _, data in wt.iter_records(official / "seg0.tfrecord"):
        reduced = wt.reduced_frame_bytes(data, "seg0", 0)
        fields = {f for f, *_ in wo.scan_fields(reduced, 0)}
        everything = {f for f, *_ in wo.scan_fields(data, 0)}
        assert {4, 5, 7, 8} <= everything and fields <= {1, 2, 3, 6}
        assert len(reduced) < len(data) / 20
    code, _, err = run_cli(capsys, "convert", "waymo", official / "seg0.tfrecord", official / "seg1.tfrecord", "-o", official / "tf.npz")
    assert code == 0, err
    assert_same_dataset(dataset.load(official / "tf.npz"), ds)


@pytest.mark.oracle
@pytest.mark.parametrize("kind", ["gt", "pred"])
def test_round_trip_of_official_files_is_byte_identical(official, tmp_path, capsys, kind):
    src = official / f"{kind}_known.bin"
    code, _, err = run_cli(capsys, "convert", "waymo", src, "-o", tmp_path / "x.npz")
    assert code == 0, err
    code, _, err = run_cli(capsys, "export", "waymo", tmp_path / "x.npz", "-o", tmp_path / "back.bin")
    assert code == 0, err
    assert (tmp_path / "back.bin").read_bytes() == src.read_bytes()
    # with TYPE_UNKNOWN objects in the source: the same objects minus those, in the same order
    ds = wo.read_objects([official / f"{kind}.bin"])
    wo.write_objects(ds, tmp_path / "minus_unknown.bin")
    assert (tmp_path / "minus_unknown.bin").read_bytes() == src.read_bytes()


@pytest.mark.oracle
def test_export_parses_with_the_official_protos(official, tmp_path, capsys):
    gt, pred = small_sets(5)
    pred = pred.with_meta()
    boxes = dict(pred.boxes)
    boxes["track_id"] = np.array([f"p{i}" if i % 3 else "" for i in range(pred.num_boxes)])
    boxes["overlap_nlz"] = np.arange(pred.num_boxes) % 7 == 0
    vel = np.full((pred.num_boxes, 2), np.nan)
    vel[::2] = np.random.default_rng(0).normal(size=(len(vel[::2]), 2))
    boxes["velocity"] = vel
    pred = dataset.make_dataset(pred.meta, pred.frames, boxes, frame_offsets=pred.frame_offsets)
    dataset.save(pred, tmp_path / "pred.npz")
    dataset.save(gt, tmp_path / "gt.npz")
    for name in ("pred", "gt"):
        code, _, err = run_cli(capsys, "export", "waymo", tmp_path / f"{name}.npz", "-o", tmp_path / f"{name}.bin")
        assert code == 0, err
    run_oracle("waymo", RUNNER, "parse", tmp_path / "pred.json", tmp_path / "pred.bin")
    run_oracle("waymo", RUNNER, "parse", tmp_path / "gt.json", tmp_path / "gt.bin")
    for ds, name in ((pred, "pred"), (gt, "gt")):
        rows = json.loads((tmp_path / f"{name}.json").read_text())
        assert len(rows) == ds.num_boxes > 100
        fi = ds.box_frame_index()
        b = ds.boxes
        for i, row in enumerate(rows):
            assert row["box"] == ds.boxes7()[i].tolist()
            assert row["type"] == int(b["label"][i]) + 1
            assert row["context_name"] == ds.frames["context_name"][fi[i]]
            assert row["frame_timestamp_micros"] == int(ds.frames["timestamp_us"][fi[i]])
            assert row["id"] == b["track_id"][i]
            expected_fields = {f"object.box.{k}" for k in ("center_x", "center_y", "center_z", "length", "width", "height", "heading")}
            expected_fields |= {"object.box", "object.type", "context_name", "frame_timestamp_micros"}
            if b["track_id"][i]:
                expected_fields.add("object.id")
            v = b["velocity"][i]
            if np.isfinite(v).any():
                expected_fields |= {"object.metadata", "object.metadata.speed_x", "object.metadata.speed_y"}
                assert row["speed"] == v.tolist()
            if name == "pred":
                expected_fields.add("score")
                assert row["score"] == float(np.float32(b["score"][i]))
                assert row["overlap_with_nlz"] == bool(b["overlap_nlz"][i])
                if b["overlap_nlz"][i]:
                    expected_fields.add("overlap_with_nlz")
            else:
                assert row["num_lidar_points_in_box"] == int(b["num_points"][i])
                assert row["detection_difficulty_level"] == int(b["difficulty"][i])
                expected_fields.add("object.num_lidar_points_in_box")
                if b["difficulty"][i]:
                    expected_fields.add("object.detection_difficulty_level")
            assert set(row["fields"]) == expected_fields, i


@pytest.mark.oracle
def test_truncated_official_tfrecord_names_file_and_record(official, tmp_path, capsys):
    data = (official / "seg1.tfrecord").read_bytes()
    first = struct.unpack("<Q", data[:8])[0] + 16
    cut = tmp_path / "cut.tfrecord"
    cut.write_bytes(data[: first + 1000])  # record 1 is cut
    code, _, err = run_cli(capsys, "convert", "waymo", cut, "-o", tmp_path / "o.npz")
    assert_one_line_error(code, err, str(cut), "record row 1", "truncated")
    assert not (tmp_path / "o.npz").exists()


# ---- without the oracle ---------------------------------------------------------------------
def test_crc32c_kernel_matches_its_twin_and_known_values():
    assert wt.crc32c(b"123456789") == 0xE3069283  # the CRC32C check value
    assert wt.crc32c(bytes(32)) == 0x8A9136AA  # RFC 3720 B.4
    rng = np.random.default_rng(0)
    for n in (0, 1, 7, 8, 9, 63, 1000):
        data = rng.bytes(n)
        assert wt.crc32c(data) == crc32c_twin(data)


@pytest.mark.parametrize("which", ["gt", "pred"])
def test_synthetic_round_trip_bin_npz_bin(tmp_path, which):
    gt, pred = small_sets()
    ds = gt if which == "gt" else pred
    files = wo.write_objects(ds, tmp_path / "a.bin")
    assert files == [tmp_path / "a.bin"]
    back = wo.read_objects(files)
    assert back.meta.kind == which
    assert_same_dataset(back, ds)
    dataset.save(back, tmp_path / "a.npz")
    again = wo.write_objects(dataset.load(tmp_path / "a.npz"), tmp_path / "b.bin")
    assert again[0].read_bytes() == files[0].read_bytes()


def test_interleaved_frames_keep_first_appearance_and_file_order(tmp_path):
    objs = [make_object("b", 2, box=(float(i), 0, 0, 1, 1, 1, 0), score=0.5) for i in range(3)]
    objs.insert(1, make_object("a", 1, box=(10.0, 0, 0, 1, 1, 1, 0), score=0.5))
    objs.append(make_object("a", 1, box=(11.0, 0, 0, 1, 1, 1, 0), score=0.5))
    ds = wo.read_objects([write_bin(tmp_path / "p.bin", objs)])
    assert ds.frame_id.tolist() == ["b_2", "a_1"]
    np.testing.assert_array_equal(ds.center[:, 0], [0, 1, 2, 10, 11])
    np.testing.assert_array_equal(ds.boxes["source_index"], [0, 2, 3, 1, 4])
    wo.write_objects(ds, tmp_path / "back.bin")
    assert (tmp_path / "back.bin").read_bytes() == (tmp_path / "p.bin").read_bytes()


def test_sharding_past_max_bytes(tmp_path, capsys):
    _, pred = small_sets()
    dataset.save(pred, tmp_path / "p.npz")
    code, _, err = run_cli(capsys, "export", "waymo", tmp_path / "p.npz", "-o", tmp_path / "preds.bin", "--max-shard-bytes", "20000")
    assert code == 0, err
    shards = sorted(tmp_path.glob("preds*.bin"))
    n = len(shards)
    assert n >= 3 and not (tmp_path / "preds.bin").exists()
    assert [s.name for s in shards] == [f"preds-{i:05d}-of-{n:05d}.bin" for i in range(n)]
    assert all(s.stat().st_size <= 20000 for s in shards)
    assert_same_dataset(wo.read_objects(shards), pred)
    code, _, err = run_cli(capsys, "convert", "waymo", *shards, "-o", tmp_path / "back.npz")
    assert code == 0, err
    assert_same_dataset(dataset.load(tmp_path / "back.npz"), pred)
    assert not list(tmp_path.glob(".*tmp"))


class RecordingReader(io.RawIOBase):
    """A file wrapper that records the size of every read."""

    def __init__(self, data: bytes) -> None:
        self.inner = io.BytesIO(data)
        self.sizes: list[int] = []

    def read(self, n: int = -1) -> bytes:
        out = self.inner.read(n)
        self.sizes.append(len(out))
        return out

    def readable(self) -> bool:
        return True


def test_reader_streams_in_bounded_chunks(tmp_path):
    gt = synthetic_ground_truth(SceneSpec(frames=200, gt_per_frame=100, seed=9))
    path = wo.write_objects(gt, tmp_path / "big.bin")[0]
    data = path.read_bytes()
    chunk = 64 << 10
    assert len(data) > 20 * chunk
    handle = RecordingReader(data)
    stats = wo.ObjectsStats()
    it = wo.iter_objects(handle, "big.bin", chunk_bytes=chunk, stats=stats)
    first = next(it)
    assert first[0] == 0 and handle.inner.tell() == chunk  # lazy: one chunk read so far
    assert first[1].object.box.length == gt.size[0, 0]
    count = 1 + sum(1 for _ in it)
    assert count == gt.num_boxes == stats.records
    assert max(handle.sizes) <= chunk and len(handle.sizes) >= len(data) // chunk
    assert stats.largest_read <= chunk and 0 < stats.largest_batch <= chunk
    # records longer than a chunk are still read whole
    stats = wo.ObjectsStats()
    assert sum(1 for _ in wo.iter_objects(io.BytesIO(data), "big.bin", chunk_bytes=50, stats=stats)) == gt.num_boxes
    # the numba path holds no more than a chunk either, and gives the same boxes
    for chunk_bytes in (chunk, 50):
        handle = RecordingReader(data)
        stats = wo.ObjectsStats()
        cols = wo._Columns(["big.bin"], lambda item: "object")
        wo._read_fast(handle, "big.bin", 0, cols, chunk_bytes, None, stats)
        assert max(handle.sizes) <= chunk_bytes and stats.largest_batch <= max(chunk_bytes, 200)
        assert stats.records == gt.num_boxes
        np.testing.assert_array_equal(cols.arrays()["length"], gt.size[:, 0])


def test_kind_detection_and_override(tmp_path):
    p = write_bin(tmp_path / "p.bin", [make_object(score=0.3), make_object(score=0.9)])
    g = write_bin(tmp_path / "g.bin", [make_object(points=3), make_object(points=0)])
    g1 = write_bin(tmp_path / "g1.bin", [make_object(points=3, score=1.0)])
    both = write_bin(tmp_path / "both.bin", [make_object(points=3, score=0.5)])
    neither = write_bin(tmp_path / "n.bin", [make_object()])
    assert wo.read_objects([p]).meta.kind == "pred"
    assert wo.read_objects([g]).meta.kind == "gt"
    assert wo.read_objects([g1]).meta.kind == "gt"
    # scores other than 1.0 decide: predictions made from labelled boxes (Waymo's fake_predictions.bin)
    assert wo.read_objects([both]).meta.kind == "pred"
    with pytest.raises(InputError, match="pass the kind explicitly"):
        wo.read_objects([neither])
    forced = wo.read_objects([neither], kind="pred")
    assert forced.meta.kind == "pred" and forced.score.tolist() == [1.0]  # the proto default
    assert wo.read_objects([both], kind="gt").boxes["num_points"].tolist() == [3]
    assert wo.read_objects([both], kind="pred").score.tolist() == [0.5]
    # an explicit kind cannot contradict a clear file (e.g. GT given as predictions)
    with pytest.raises(InputError, match="holds predictions"):
        wo.read_objects([p], kind="gt")
    with pytest.raises(InputError, match="holds ground truth"):
        wo.read_objects([g], kind="pred")


def _bad_bins(tmp_path: Path) -> list[tuple[Path, tuple[str, ...]]]:
    good = make_object(score=0.5)
    cases = []

    def case(name, objs, *needles):
        cases.append((write_bin(tmp_path / f"{name}.bin", objs), needles))

    case("type7", [good, good, make_object(type_=7, score=0.5)], "object.type row 2", "unknown class id 7")
    case("typeneg", [make_object(type_=-1, score=0.5)], "object.type row 0", "unknown class id -1")
    case("nan", [good, make_object(box=(np.nan, 0, 0, 1, 1, 1, 0), score=0.5)], "object.box.center_x row 1", "not finite")
    case("nanyaw", [make_object(box=(0, 0, 0, 1, 1, 1, np.inf), score=0.5)], "object.box.heading row 0")
    case("negsize", [good, good, good, make_object(box=(0, 0, 0, 1, -2, 1, 0), score=0.5)], "object.box.width row 3", "-2.0")
    case("score_hi", [good, make_object(score=1.5)], "score row 1", "outside [0, 1]")
    case("score_lo", [make_object(score=-0.25)], "score row 0", "outside [0, 1]")
    case("score_nan", [good, make_object(score=float("nan"))], "score row 1", "outside [0, 1]")
    case("negpoints", [make_object(points=-4)], "object.num_lidar_points_in_box row 0", "negative")
    return cases


def test_bad_bin_inputs_give_one_line_errors_and_no_output(tmp_path, capsys):
    gt, pred = small_sets()
    good = wo.write_objects(pred, tmp_path / "good.bin")[0].read_bytes()
    cases = _bad_bins(tmp_path)
    trunc = tmp_path / "trunc.bin"
    trunc.write_bytes(good[:-7])
    cases.append((trunc, ("objects row", "truncated")))
    empty = tmp_path / "empty.bin"
    empty.write_bytes(b"")
    cases.append((empty, ("objects", "no objects")))
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x07" + bytes(50))
    cases.append((junk, ("objects row 0", "not a Waymo Objects file")))
    huge = tmp_path / "hugelen.bin"  # a record claiming 4 GB: reported at once, not read
    first = 2 + good[1]
    huge.write_bytes(good[:first] + b"\x0a\xff\xff\xff\xff\x0f" + good[first:])
    cases.append((huge, ("objects row 1", "truncated", "needs 4294967301 bytes")))
    for path, needles in cases:
        out = tmp_path / f"{path.stem}.npz"
        code, _, err = run_cli(capsys, "convert", "waymo", path, "-o", out)
        assert_one_line_error(code, err, str(path), *needles)
        assert not out.exists()
    # the exact record is named for truncation: the last one
    with pytest.raises(InputError) as info:
        wo.read_objects([trunc])
    assert info.value.row == pred.num_boxes - 1


def test_corrupt_record_in_the_middle_is_located(tmp_path):
    objs = [make_object(score=0.5) for _ in range(5)]
    m = waymo_protos.messages()
    data = b"".join(bytes([0x0A]) + varint(len(o.SerializeToString())) + o.SerializeToString() for o in objs)
    bad_payload = b"\x0a\x05\xff\xff\xff\xff\xff"  # Object.object: 5 bytes of invalid Label
    data = data[: 2 * len(data) // 5] + bytes([0x0A]) + varint(len(bad_payload)) + bad_payload + data[2 * len(data) // 5:]
    path = tmp_path / "c.bin"
    path.write_bytes(data)
    assert m is not None
    with pytest.raises(InputError) as info:
        wo.read_objects([path])
    assert info.value.row == 2 and "not a valid Object" in str(info.value)


def test_bad_tfrecords(tmp_path, capsys):
    frame = make_frame("seg", 5, [((0, 0, 0, 4, 2, 1.5, 0), 1)], image_bytes=5000)
    good = b"".join(wt.tfrecord_frame(make_frame("seg", 5 + k, [((0, 0, 0, 4, 2, 1.5, 0), 1)], image_bytes=5000)) for k in range(3))
    variants = {
        "cut_header": (good[: len(good) // 3 * 2 + 5], ("record row 2", "truncated")),
        "cut_data": (good[:-10], ("record row 2", "truncated")),
        "data_crc": (good[: len(good) // 3 + 100] + bytes([good[len(good) // 3 + 100] ^ 1]) + good[len(good) // 3 + 101:], ("record row 1", "data CRC mismatch")),
        "length_crc": (good[:8] + b"\0\0\0\0" + good[12:], ("record row 0", "length CRC")),
        "empty": (b"", ("no frames",)),
    }
    for name, (data, needles) in variants.items():
        path = tmp_path / f"{name}.tfrecord"
        path.write_bytes(data)
        out = tmp_path / f"{name}.npz"
        code, _, err = run_cli(capsys, "convert", "waymo", path, "-o", out)
        assert_one_line_error(code, err, str(path), *needles)
        assert not out.exists()
    bad_label = tmp_path / "label.tfrecord"
    bad_label.write_bytes(wt.tfrecord_frame(frame) + wt.tfrecord_frame(make_frame("seg", 6, [((0, 0, 0, 4, 2, 1.5, 0), 1), ((0, 0, 0, -1, 2, 1.5, 0), 2)])))
    code, _, err = run_cli(capsys, "convert", "waymo", bad_label, "-o", tmp_path / "l.npz")
    assert_one_line_error(code, err, str(bad_label), "laser_labels[1].box.length row 1", "-1.0")
    dup = tmp_path / "dup.tfrecord"
    dup.write_bytes(wt.tfrecord_frame(frame) * 2)
    code, _, err = run_cli(capsys, "convert", "waymo", dup, "-o", tmp_path / "d.npz")
    assert_one_line_error(code, err, "record row 1", "appears twice")
    ok = tmp_path / "ok.tfrecord"
    ok.write_bytes(good[: len(good) // 3])
    code, _, err = run_cli(capsys, "convert", "waymo", ok, "--kind", "pred", "-o", tmp_path / "k.npz")
    assert_one_line_error(code, err, "ground truth only")
    code, _, err = run_cli(capsys, "convert", "waymo", ok, "-o", tmp_path / "k.npz")
    assert code == 0, err
    ds = dataset.load(tmp_path / "k.npz")
    assert ds.frame_id.tolist() == ["seg_5"] and ds.num_boxes == 1


def test_v2_parquet_folder(tmp_path, capsys):
    e = write_v2_folder(tmp_path / "v2", seed=4, segments=3, frames=4)
    warnings: list[str] = []
    ds = wp.read_v2(tmp_path / "v2", warnings=warnings)
    keep = e["type"] != 0
    assert ds.meta.kind == "gt" and ds.meta.box_frame == "ego"
    assert ds.frames["context_name"].tolist() == e["frame_segment"].tolist()  # empty frames too
    np.testing.assert_array_equal(ds.frames["timestamp_us"], e["frame_timestamp"])
    np.testing.assert_array_equal(ds.frames["ego_pose"], e["pose"])
    np.testing.assert_array_equal(ds.boxes7(), e["box"][keep])
    np.testing.assert_array_equal(ds.label, e["type"][keep] - 1)
    np.testing.assert_array_equal(ds.boxes["num_points"], e["num_points"][keep])
    np.testing.assert_array_equal(ds.boxes["difficulty"], e["difficulty"][keep])
    np.testing.assert_array_equal(ds.boxes["velocity"], e["speed"][keep])
    np.testing.assert_array_equal(ds.boxes["track_id"], e["id"][keep])
    assert (np.diff(ds.frame_offsets) == 0).any()
    assert ds.meta.extra["dropped_unknown_type"] == int((~keep).sum())
    for src in (tmp_path / "v2", tmp_path / "v2" / "lidar_box"):
        code, _, err = run_cli(capsys, "convert", "waymo", src, "-o", tmp_path / "v2.npz")
        assert code == 0, err
        assert_same_dataset(dataset.load(tmp_path / "v2.npz"), ds)
    # without vehicle_pose: frames from lidar_box, identity poses, a note
    e2 = write_v2_folder(tmp_path / "nopose", seed=4, segments=1, frames=3, with_pose=False)
    warnings = []
    ds2 = wp.read_v2(tmp_path / "nopose", warnings=warnings)
    assert ds2.num_frames == len(set(e2["timestamp"].tolist()))
    assert (ds2.frames["ego_pose"] == np.eye(4)).all() and "identity ego_pose" in warnings[-1]


def test_bad_v2_inputs(tmp_path, capsys):
    import pyarrow as pa
    import pyarrow.parquet as pq

    write_v2_folder(tmp_path / "v2", seed=1, segments=1, frames=3)
    f = next((tmp_path / "v2" / "lidar_box").glob("*.parquet"))
    table = pq.read_table(f)
    col = wp.LIDAR_BOX_COLUMNS["length"]
    values = table.column(col).to_numpy().copy()
    values[3] = -1.0
    pq.write_table(table.set_column(table.schema.get_field_index(col), col, pa.array(values)), f)
    code, _, err = run_cli(capsys, "convert", "waymo", tmp_path / "v2", "-o", tmp_path / "o.npz")
    assert_one_line_error(code, err, str(f), "[LiDARBoxComponent].box.size.x row 3", "-1.0")
    pq.write_table(table.drop([wp.LIDAR_BOX_COLUMNS["heading"]]), f)
    code, _, err = run_cli(capsys, "convert", "waymo", tmp_path / "v2", "-o", tmp_path / "o.npz")
    assert_one_line_error(code, err, str(f), "[LiDARBoxComponent].box.heading", "missing column")
    values = table.column(col).to_pylist()
    values[2] = None
    pq.write_table(table.set_column(table.schema.get_field_index(col), col, pa.array(values, pa.float64())), f)
    code, _, err = run_cli(capsys, "convert", "waymo", tmp_path / "v2", "-o", tmp_path / "o.npz")
    assert_one_line_error(code, err, "row 2", "null")
    assert not (tmp_path / "o.npz").exists()


def test_source_recognition(tmp_path):
    gt, pred = small_sets()
    shards = wo.write_objects(pred, tmp_path / "bins" / "p.bin", max_bytes=30000)
    assert classify([tmp_path / "bins"]).type == "objects" and classify([tmp_path / "bins"]).paths == shards
    seg = tmp_path / "segs" / "segment-1_with_camera_labels.tfrecord-00000-of-00001"
    seg.parent.mkdir()
    seg.write_bytes(wt.tfrecord_frame(make_frame("s", 1, [])))
    assert classify([tmp_path / "segs"]).type == "tfrecord"
    odd = tmp_path / "segment_no_suffix"
    odd.write_bytes(seg.read_bytes())
    assert classify([odd]).type == "tfrecord"  # by content
    write_v2_folder(tmp_path / "v2", segments=1, frames=2)
    assert classify([tmp_path / "v2"]).type == "v2"
    with pytest.raises(InputError, match="convert them separately"):
        classify([shards[0], seg])
    with pytest.raises(InputError, match="no such file"):
        classify([tmp_path / "missing.bin"])


def test_export_rejects_non_waymo_or_bad_scores(tmp_path, capsys):
    gt, pred = small_sets()
    bad = pred.with_meta(box_frame="global")
    dataset.save(bad, tmp_path / "g.npz")
    code, _, err = run_cli(capsys, "export", "waymo", tmp_path / "g.npz", "-o", tmp_path / "g.bin")
    assert_one_line_error(code, err, "vehicle (ego) frame")
    boxes = dict(pred.boxes)
    boxes["score"] = boxes["score"].copy()
    boxes["score"][5] = 3.0
    # written past the format's checks (save refuses it): export reads it and must refuse it
    members = {"meta": np.array(pred.meta.to_json()), **pred.frames, "frame_offsets": pred.frame_offsets, **boxes,
               "sweep_offsets": pred.sweep_offsets, **pred.sweeps, "rack_offsets": pred.rack_offsets, **pred.racks}
    np.savez(tmp_path / "s.npz", **members)
    code, _, err = run_cli(capsys, "export", "waymo", tmp_path / "s.npz", "-o", tmp_path / "s.bin")
    assert_one_line_error(code, err, "score row 5", "outside [0, 1]")
    assert not list(tmp_path.glob("*.bin")) and not list(tmp_path.glob(".*tmp"))


def test_missing_extras_are_named(monkeypatch, tmp_path):
    _, pred = small_sets()
    path = wo.write_objects(pred, tmp_path / "p.bin")[0]
    real_import = builtins.__import__

    def no(names):
        def fake(name, *args, **kwargs):
            if any(name == n or name.startswith(n + ".") for n in names):
                raise ImportError(name)
            return real_import(name, *args, **kwargs)
        return fake

    monkeypatch.setattr(builtins, "__import__", no(["google.protobuf", "google"]))
    with pytest.raises(MissingExtraError, match=r"Reading Waymo \.bin files needs the 'protobuf' package: pip install 'fpeval\[waymo\]'"):
        waymo_protos.messages()
    with pytest.raises(MissingExtraError, match=r"Reading Waymo \.bin files needs the 'protobuf'"):
        wo.read_objects([path], engine="protobuf")
    with pytest.raises(MissingExtraError, match=r"Writing Waymo \.bin files needs the 'protobuf'"):
        wo.write_objects(pred, tmp_path / "q.bin", engine="protobuf")
    assert wo.write_objects(pred, tmp_path / "q.bin")[0].read_bytes() == path.read_bytes()  # numba encoder
    with pytest.raises(MissingExtraError, match=r"\.tfrecord segments needs the 'protobuf'"):
        wt.read_tfrecords([path])
    assert_same_dataset(wo.read_objects([path]), pred)  # neither does the numba decoder
    monkeypatch.setattr(builtins, "__import__", no(["pyarrow"]))
    with pytest.raises(MissingExtraError, match=r"needs the 'pyarrow' package"):
        wp.read_v2(tmp_path)


def _outcome(path: Path, engine: str):
    try:  # kind given: the file mixes scores and difficulty labels on purpose
        ds = wo.read_objects([path], engine=engine, kind="pred")
    except InputError as exc:
        return ("error", exc.field, exc.row)
    return ds


def _same_outcome(a, b) -> bool:
    if isinstance(a, tuple) or isinstance(b, tuple):
        return a == b
    assert_same_dataset(a, b)
    np.testing.assert_array_equal(a.boxes["source_index"], b.boxes["source_index"])
    np.testing.assert_array_equal(a.boxes["overlap_nlz"], b.boxes["overlap_nlz"])
    return True


def test_fast_decoder_equals_protobuf_runtime_also_on_damaged_files(tmp_path):
    """The numba decoder and the protobuf runtime (its twin) agree: same Dataset or same error
    (field, record), on intact files and after random byte flips, cuts and insertions."""
    gt, pred = small_sets(8)
    objs = []
    m = waymo_protos.messages()
    for i, data in enumerate(wo.encode_objects(pred)):
        o = m.Object.FromString(data)
        if i % 5 == 0:
            o.object.id = f"id-{i}"
        if i % 7 == 0:
            o.object.metadata.speed_x = -1.5 * i
        if i % 11 == 0:
            o.object.detection_difficulty_level = 2
        objs.append(o)
    base = write_bin(tmp_path / "base.bin", objs[:120]).read_bytes()
    extra = b"\x12\x04abcd" + b"\x1a\x00"  # a no-label-zone entry and an unknown field
    base = base[:500] + extra + base[500:] if base[500] == 0x0A else base
    rng = np.random.default_rng(1)
    results = {"error": 0, "ok": 0}
    for trial in range(150):
        data = bytearray(base)
        what = trial % 3
        if what == 0:
            for _ in range(int(rng.integers(1, 4))):
                data[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))
        elif what == 1:
            data = data[: int(rng.integers(1, len(data)))]
        else:
            at = int(rng.integers(len(data)))
            data[at:at] = rng.bytes(int(rng.integers(1, 6)))
        path = tmp_path / f"t{trial}.bin"
        path.write_bytes(bytes(data))
        fast, slow = _outcome(path, "fast"), _outcome(path, "protobuf")
        assert _same_outcome(fast, slow), (trial, fast, slow)
        results["error" if isinstance(fast, tuple) else "ok"] += 1
    assert results["error"] > 20 and results["ok"] > 20  # both kinds of outcome were exercised
    intact = tmp_path / "intact.bin"
    intact.write_bytes(base)
    assert _same_outcome(_outcome(intact, "fast"), _outcome(intact, "protobuf"))


def test_invalid_utf8_is_an_input_error_in_both_engines(tmp_path):
    o = make_object(score=0.5)
    o.object.id = "xyz"
    data = bytearray(write_bin(tmp_path / "ok.bin", [make_object(score=0.5), o]).read_bytes())
    data = bytes(data).replace(b"xyz", b"x\xffz")
    (tmp_path / "bad.bin").write_bytes(data)
    for engine in ("fast", "protobuf"):
        with pytest.raises(InputError, match="not valid UTF-8") as info:
            wo.read_objects([tmp_path / "bad.bin"], engine=engine)
        assert (info.value.field, info.value.row) == ("object.id", 1)


def test_fast_writer_equals_protobuf_runtime_writer(tmp_path):
    gt, pred = small_sets(12)
    boxes = dict(pred.boxes)
    n = pred.num_boxes
    boxes["track_id"] = np.array([["", "a", "ünïcode-✓", "x" * 200][i % 4] for i in range(n)])
    vel = np.full((n, 2), np.nan)
    vel[::3, 0] = 1.25
    vel[1::3] = [-2.0, 0.5]
    boxes["velocity"] = vel
    boxes["overlap_nlz"] = np.arange(n) % 4 == 1
    boxes["num_points"] = np.where(np.arange(n) % 2, 300_000, -1).astype(np.int32)
    boxes["difficulty"] = (np.arange(n) % 3).astype(np.int8)
    frames = dict(pred.frames)
    frames["timestamp_us"] = frames["timestamp_us"].copy()
    frames["timestamp_us"][0] = -5  # negative int64: a 10-byte varint
    frames["context_name"] = np.array([f"ctx-{i}-{'é' * (i % 3)}" for i in range(pred.num_frames)])
    frames["frame_id"] = np.array([f"{c}_{t}" for c, t in zip(frames["context_name"], frames["timestamp_us"], strict=True)])
    rich = dataset.make_dataset(pred.meta, frames, boxes, frame_offsets=pred.frame_offsets)
    empty = dataset.make_dataset(pred.meta, {k: v[:0] for k, v in frames.items()})
    for i, ds in enumerate((gt, pred, rich, empty)):
        for max_bytes in (1.5e9, 3000):
            fast = wo.write_objects(ds, tmp_path / f"f{i}" / "o.bin", max_bytes=max_bytes)
            slow = wo.write_objects(ds, tmp_path / f"s{i}" / "o.bin", max_bytes=max_bytes, engine="protobuf")
            assert [p.name for p in fast] == [p.name for p in slow]
            for a, b in zip(fast, slow, strict=True):
                assert a.read_bytes() == b.read_bytes(), (i, max_bytes, a)
            if ds is rich:  # the writers agree on it, but no real file has a negative timestamp
                with pytest.raises(InputError, match="timestamp_us row 0: timestamp -5 is outside"):
                    wo.read_objects(fast, kind=ds.meta.kind)
            elif ds.num_boxes:
                assert_same_dataset(wo.read_objects(fast, kind=ds.meta.kind), ds)
