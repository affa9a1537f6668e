"""A corpus of malformed inputs for every reader, made at test time from small valid files.

Each case writes one bad file, runs the verb that reads it through the CLI in-process and
requires: exit 1, one line ``fpeval: error: BAD_FILE...`` on stderr, no traceback, nothing on
stdout and no output file. Cases whose reader another change is rewriting are marked xfail
(not strict).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from tests.fuzz_inputs import (
    build_inputs,
    evil_pickle,
    ld,
    make_frame,
    make_scenario,
    members_of,
    run,
    vi,
    write_members,
)


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> dict[str, Path]:
    return build_inputs(tmp_path_factory.mktemp("good"))


@dataclass
class Case:
    """``make(good, bad_dir) -> bad path``; ``argv`` with {bad}, {out} and names of ``good``."""

    make: Callable[[dict[str, Path], Path], Path]
    argv: list[str]
    needle: str = ""
    marks: tuple = ()


# ---- npz ------------------------------------------------------------------------------------------
MERGE = ["merge", "{bad}", "-o", "{out}"]


def npz(src: str, change: Callable[[dict[str, np.ndarray]], None]):
    def make(good, d):
        m = members_of(good[src])
        change(m)
        path = d / "bad.npz"
        write_members(path, m)
        return path
    return make


def _set(name, fn):
    def change(m):
        m[name] = fn(m[name].copy())
    return change


def _row0(name, value):
    def fn(a):
        a[0] = value
        return a
    return _set(name, fn)


def _meta(fn):
    def change(m):
        doc = json.loads(str(m["meta"]))
        fn(doc)
        m["meta"] = np.array(json.dumps(doc))
    return change


def _pose(name, fn):
    def change(m):
        a = m[name].copy()
        fn(a[0])
        m[name] = a
    return change


def _scale(p):
    p[:3, :3] *= 2


def _bottom(p):
    p[3, 0] = 0.5


def _reflect(p):
    p[:3, 0] *= -1


def _add_rack(size=(1.0, 1.0, 1.0), rotation=(1.0, 0, 0, 0)):
    def change(m):
        off = m["rack_offsets"].copy()
        off[1:] += 1
        m["rack_offsets"] = off
        centre = m["ego_pose"][0][:3, 3] + [3.0, 0, 0]
        m["rack_center"] = np.concatenate([[centre], m["rack_center"]])
        m["rack_size"] = np.concatenate([[size], m["rack_size"]]).astype(np.float64)
        m["rack_rotation"] = np.concatenate([[rotation], m["rack_rotation"]]).astype(np.float64)
    return change


def _dup_frame_id(m):
    a = m["frame_id"].copy()
    a[1] = a[0]
    m["frame_id"] = a


def _truncated_npz(good, d):
    path = d / "bad.npz"
    data = good["pred"].read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


CASES: dict[str, Case] = {
    "npz-missing-frame_offsets": Case(npz("pred", lambda m: m.pop("frame_offsets")), MERGE, "frame_offsets"),
    "npz-missing-center": Case(npz("pred", lambda m: m.pop("center")), MERGE, "center"),
    "npz-missing-meta": Case(npz("pred", lambda m: m.pop("meta")), MERGE, "meta"),
    "npz-center-float32": Case(npz("pred", _set("center", lambda a: a.astype(np.float32))), MERGE, "center"),
    "npz-label-float": Case(npz("pred", _set("label", lambda a: a.astype(np.float64))), MERGE, "label"),
    "npz-size-shape": Case(npz("pred", _set("size", lambda a: a[:, :2].copy())), MERGE, "size"),
    "npz-offsets-decrease": Case(npz("pred", _set("frame_offsets", lambda a: a[[0, 2, 1, 3]])), MERGE, "frame_offsets"),
    "npz-offsets-end": Case(npz("pred", _set("frame_offsets", lambda a: a + np.array([0, 0, 0, 1]))), MERGE, "frame_offsets"),
    "npz-offsets-float": Case(npz("pred", _set("frame_offsets", lambda a: a.astype(np.float64))), MERGE, "frame_offsets"),
    "npz-center-nan": Case(npz("pred", _row0("center", np.nan)), MERGE, "center row 0"),
    "npz-yaw-inf": Case(npz("pred", _row0("yaw", np.inf)), MERGE, "yaw row 0"),
    "npz-yaw-absurd": Case(npz("pred", _row0("yaw", 1e6)), MERGE, "yaw row 0"),
    "npz-size-negative": Case(npz("pred", _row0("size", -1.0)), MERGE, "size row 0"),
    "npz-size-zero": Case(npz("gt", _row0("size", 0.0)), MERGE, "size row 0"),
    "npz-size-huge": Case(npz("gt", _row0("size", 1000.0)), MERGE, "size row 0"),
    "npz-center-far": Case(npz("pred", _row0("center", 5e4)), MERGE, "center row 0"),
    "npz-global-center-far": Case(npz("nus_gt", _row0("center", 0.0)), MERGE, "center row 0"),
    "npz-duplicate-frame-id": Case(npz("pred", _dup_frame_id), MERGE, "duplicate frame id"),
    "npz-unknown-class": Case(npz("pred", _row0("label", 99)), MERGE, "label row 0"),
    "npz-score-above-1": Case(npz("pred", _row0("score", 1.5)), MERGE, "score row 0"),
    "npz-score-negative": Case(npz("pred", _row0("score", -0.1)), MERGE, "score row 0"),
    "npz-score-nan": Case(npz("pred", _row0("score", np.nan)), MERGE, "score row 0"),
    "npz-velocity-inf": Case(npz("pred", _row0("velocity", np.inf)), MERGE, "velocity row 0"),
    "npz-ego-pose-scaled": Case(npz("gt", _pose("ego_pose", _scale)), MERGE, "ego_pose row 0"),
    "npz-ego-pose-bottom-row": Case(npz("gt", _pose("ego_pose", _bottom)), MERGE, "ego_pose row 0"),
    "npz-lidar-to-ego-reflection": Case(npz("gt", _pose("lidar_to_ego", _reflect)), MERGE, "lidar_to_ego row 0"),
    "npz-lidar-to-ego-nan": Case(npz("gt", _row0("lidar_to_ego", np.nan)), MERGE, "lidar_to_ego row 0"),
    "npz-sweep-to-lidar-scaled": Case(npz("nus_gt", _pose("sweep_to_lidar", _scale)), MERGE, "sweep_to_lidar row 0"),
    "npz-timestamp-negative": Case(npz("gt", _row0("timestamp_us", -1)), MERGE, "timestamp_us row 0"),
    "npz-timestamp-int64-max": Case(npz("gt", _row0("timestamp_us", np.iinfo(np.int64).max)), MERGE, "timestamp_us row 0"),
    "npz-frame-id-control": Case(npz("gt", _set("frame_id", lambda a: np.char.add(a, "\n"))), MERGE, "frame_id row 0"),
    "npz-frame-id-empty": Case(npz("gt", _row0("frame_id", "")), MERGE, "frame_id row 0"),
    "npz-track-id-control": Case(npz("gt", _row0("track_id", "a\x00b")), MERGE, "track_id row 0"),
    "npz-context-control": Case(npz("gt", _row0("context_name", "seg\x1b[31m")), MERGE, "context_name row 0"),
    "npz-rotation-not-unit": Case(npz("nus_pred", _row0("rotation", 0.9)), MERGE, "rotation row 0"),
    "npz-rack-size-nan": Case(npz("nus_gt", _add_rack(size=(np.nan, 1.0, 1.0))), MERGE, "rack_size row 0"),
    "npz-rack-rotation-not-unit": Case(npz("nus_gt", _add_rack(rotation=(0.5, 0, 0, 0))), MERGE, "rack_rotation row 0"),
    "npz-meta-not-json": Case(npz("pred", lambda m: m.update(meta=np.array("{nope"))), MERGE, "meta"),
    "npz-meta-missing-kind": Case(npz("pred", _meta(lambda d: d.pop("kind"))), MERGE, "meta"),
    "npz-meta-class-names-number": Case(npz("pred", _meta(lambda d: d.update(class_names=5))), MERGE, "meta"),
    "npz-meta-extra-list": Case(npz("pred", _meta(lambda d: d.update(extra=[1]))), MERGE, "meta"),
    "npz-unknown-array": Case(npz("pred", lambda m: m.update(bogus=np.zeros(3))), MERGE, "bogus"),
    "npz-truncated": Case(_truncated_npz, MERGE),
}


# ---- Waymo Objects .bin ------------------------------------------------------------------------------
WAYMO = ["convert", "waymo", "{bad}", "-o", "{out}"]


def raw(name: str, suffix: str, fn: Callable[[bytes], bytes]):
    def make(good, d):
        path = d / f"bad{suffix}"
        path.write_bytes(fn(good[name].read_bytes()))
        return path
    return make


def data(suffix: str, payload: bytes):
    def make(good, d):
        path = d / f"bad{suffix}"
        path.write_bytes(payload)
        return path
    return make


CASES.update({
    "bin-truncated-mid-record": Case(raw("objects", ".bin", lambda b: b[:-7]), WAYMO, "truncated"),
    "bin-truncated-in-header": Case(raw("objects", ".bin", lambda b: b + b"\x0a"), WAYMO, "truncated"),
    "bin-bad-varint": Case(data(".bin", b"\x0a" + b"\xff" * 11), WAYMO),
    "bin-wire-type-varint": Case(data(".bin", vi(1, 5) * 3), WAYMO, "not a Waymo Objects file"),
    "bin-invalid-wire-type": Case(raw("objects", ".bin", lambda b: b"\x0f" + b), WAYMO),
    "bin-huge-length": Case(data(".bin", b"\x0a" + b"\xff\xff\xff\xff\xff\xff\xff\xff\x7f" + b"\x00" * 30), WAYMO, "truncated"),
    "bin-inner-garbage": Case(data(".bin", ld(1, b"\xff\xff\xff")), WAYMO),
    "bin-other-task": Case(data(".bin", ld(3, b"me@example.com") + ld(4, b"method") + ld(2, ld(1, b"abc"))), WAYMO,
                           "top-level field"),
    "bin-segmentation-frames": Case(data(".bin", ld(1, ld(1, b"1001709016804468_6380_000") + vi(2, 155) + ld(3, b"\x08\x01")) * 2),
                                    WAYMO),
    "bin-empty": Case(data(".bin", b""), WAYMO),
    "bin-score-above-1": Case(data(".bin", ld(1, ld(1, ld(1, b"".join(bytes([i << 3 | 1]) + np.float64(2.0).tobytes() for i in range(1, 8)))
                                                   + vi(3, 1)) + bytes([2 << 3 | 5]) + np.float32(1.5).tobytes()
                                             + ld(4, b"ctx") + vi(5, 7))), WAYMO, "score"),
})

# ---- tfrecord ------------------------------------------------------------------------------------------


def tfr(records: list[bytes]):
    def make(good, d):
        from fpeval.converters.waymo_tfrecord import tfrecord_frame

        path = d / "bad.tfrecord"
        path.write_bytes(b"".join(tfrecord_frame(r) for r in records))
        return path
    return make


def _flip(at: int):
    def fn(b: bytes) -> bytes:
        i = at if at >= 0 else len(b) + at
        return b[:i] + bytes([b[i] ^ 0x10]) + b[i + 1:]
    return fn


CASES.update({
    "tfrecord-truncated": Case(raw("tfrecord", ".tfrecord", lambda b: b[:-20]), WAYMO, "truncated"),
    "tfrecord-cut-header": Case(raw("tfrecord", ".tfrecord", lambda b: b[:6]), WAYMO, "truncated"),
    "tfrecord-bad-data-crc": Case(raw("tfrecord", ".tfrecord", _flip(40)), WAYMO, "CRC"),
    "tfrecord-bad-length-crc": Case(raw("tfrecord", ".tfrecord", _flip(9)), WAYMO, "CRC"),
    "tfrecord-scenario": Case(tfr([make_scenario()]), WAYMO, "record row 0: not a Waymo Frame"),
    "tfrecord-no-pose": Case(tfr([ld(1, ld(1, b"seg")) + vi(2, 5)]), WAYMO, "record row 0: not a Waymo Frame"),
    "tfrecord-empty-context": Case(tfr([make_frame("", 5)]), WAYMO, "record row 0"),
    "tfrecord-labels-wire-type": Case(tfr([make_frame() + vi(6, 3)]), WAYMO, "record row 0"),
    "tfrecord-pose-not-rigid": Case(tfr([make_frame(pose=np.diag([2.0, 2.0, 2.0, 1.0]))]), WAYMO, "ego_pose row 0"),
    "tfrecord-control-in-context": Case(tfr([make_frame("seg\x07")]), WAYMO, "row 0"),
})

# ---- Waymo v2 parquet -------------------------------------------------------------------------------------


def _v2_without_lidar_box(good, d):
    root = d / "v2"
    (root / "vehicle_pose").mkdir(parents=True)
    (root / "vehicle_pose" / "seg.parquet").write_bytes(b"PAR1")
    return root


def _v2_not_parquet(good, d):
    root = d / "v2"
    (root / "lidar_box").mkdir(parents=True)
    path = root / "lidar_box" / "seg.parquet"
    path.write_bytes(b"PAR1 this is not parquet")
    return path


def _v2_missing_column(good, d):
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    root = d / "v2"
    (root / "lidar_box").mkdir(parents=True)
    path = root / "lidar_box" / "seg.parquet"
    pq.write_table(pa.table({"key.segment_context_name": ["s"], "key.frame_timestamp_micros": [1]}), path)
    return path


CASES.update({
    "v2-no-lidar-box-table": Case(_v2_without_lidar_box, WAYMO, "lidar_box"),
    "v2-not-parquet": Case(_v2_not_parquet, ["convert", "waymo", "{bad}", "-o", "{out}"]),
    "v2-missing-column": Case(_v2_missing_column, ["convert", "waymo", "{bad}", "-o", "{out}"], "missing column"),
})

# ---- JSON: nuScenes results (through the public CLI only) ---------------------------------------------
RESULTS = ["convert", "nuscenes-results", "{bad}", "--gt", "{nus_gt}", "-o", "{out}"]


def results(fn: Callable[[dict], object], replace: bool = False):
    """A results file edited in place by ``fn`` (or, with ``replace``, what ``fn`` returns)."""
    def make(good, d):
        doc = json.loads(good["nus_results"].read_text())
        new = fn(doc)
        path = d / "bad.json"
        if not replace:
            new = doc
        path.write_text(new if isinstance(new, str) else json.dumps(new))
        return path
    return make


def _first_box(doc):
    return next(b for boxes in doc["results"].values() for b in boxes)


def _dup_sample(doc):
    text = json.dumps(doc)
    tok, boxes = next(iter(doc["results"].items()))
    return text.replace('"results": {', '"results": {' + json.dumps(tok) + ": " + json.dumps(boxes) + ", ", 1)


CASES.update({
    "json-results-list": Case(results(lambda d: d.update(results=[1, 2])), RESULTS),
    "json-no-results-key": Case(results(lambda d: d.pop("results")), RESULTS),
    "json-top-level-list": Case(results(lambda d: [d], replace=True), RESULTS),
    "json-translation-string": Case(results(lambda d: _first_box(d).update(translation="1,2,3")), RESULTS, "translation"),
    "json-size-missing": Case(results(lambda d: _first_box(d).pop("size")), RESULTS, "size"),
    "json-score-string": Case(results(lambda d: _first_box(d).update(detection_score="high")), RESULTS, "score"),
    "json-score-infinite": Case(results(lambda d: _first_box(d).update(detection_score=1e400)), RESULTS, "score"),
    "json-unknown-class": Case(results(lambda d: _first_box(d).update(detection_name="dragon")), RESULTS, "dragon"),
    "json-duplicate-sample-token": Case(results(_dup_sample, replace=True), RESULTS, "more than once"),
    "json-deep-nesting": Case(results(lambda d: '{"meta": {}, "results": ' + "[" * 100000 + "]" * 100000 + "}", replace=True),
                              RESULTS, "nested too deeply"),
    "json-truncated": Case(results(lambda d: json.dumps(d)[:-40], replace=True), RESULTS),
})

# ---- JSON: nuScenes tables (convert nuscenes; the bad file is a table inside the dataroot) ------------------
NUSC = ["convert", "nuscenes", "{root}", "--version", "v1.0-mini", "--split", "mini_val", "-o", "{out}"]


def table(name: str, fn: Callable[[list], object]):
    def make(good, d):
        root = d / "root"
        shutil.copytree(good["dataroot"], root)
        path = root / "v1.0-mini" / f"{name}.json"
        recs = json.loads(path.read_text())
        new = fn(recs)
        path.write_text(new if isinstance(new, str) else json.dumps(recs if new is None else new))
        return path
    return make


def _field0(key, value, where=lambda r: True):
    def fn(recs):
        next(r for r in recs if where(r))[key] = value
    return fn


def _lidar(r):
    return "LIDAR_TOP" in r.get("filename", "")


CASES.update({
    "table-sample-token-list": Case(table("sample_annotation", _field0("sample_token", ["x"])), NUSC, "sample_token"),
    "table-sample-token-float": Case(table("sample_annotation", _field0("sample_token", 1.5)), NUSC, "sample_token"),
    "table-sample-token-bool": Case(table("sample_annotation", _field0("sample_token", True)), NUSC, "sample_token"),
    "table-sample-token-null": Case(table("sample_annotation", _field0("sample_token", None)), NUSC, "sample_token"),
    "table-calib-token-float": Case(table("sample_data", _field0("calibrated_sensor_token", 2.5)), NUSC, "calibrated_sensor_token"),
    "table-calib-token-list": Case(table("sample_data", _field0("calibrated_sensor_token", [1])), NUSC, "calibrated_sensor_token"),
    "table-sd-sample-token-null": Case(table("sample_data", _field0("sample_token", None)), NUSC, "sample_token"),
    "table-sd-prev-number": Case(table("sample_data", _field0("prev", 3, _lidar)), NUSC, "prev"),
    "table-sample-token-of-sample-list": Case(table("sample", _field0("token", ["a"])), NUSC, "token"),
    "table-instance-category-number": Case(table("instance", _field0("category_token", 7)), NUSC, "category_token"),
    "table-ann-instance-list": Case(table("sample_annotation", _field0("instance_token", ["a"])), NUSC, "instance_token"),
    "table-ann-next-null": Case(table("sample_annotation", _field0("next", None)), NUSC, "next"),
    "table-ann-attributes-string": Case(table("sample_annotation", _field0("attribute_tokens", "abc")), NUSC, "attribute_tokens"),
    "table-not-a-list": Case(table("sample", lambda r: {"records": r}), NUSC),
    "table-truncated": Case(table("sample_annotation", lambda r: json.dumps(r)[:-30]), NUSC),
    "table-record-number": Case(table("category", lambda r: [*r, 5]), NUSC),
    "table-ann-rotation-not-unit": Case(table("sample_annotation", lambda r: [dict(a, rotation=[2.0, 0, 0, 0]) for a in r]), NUSC,
                                        "rotation"),
})

# ---- pickles ------------------------------------------------------------------------------------------------
DET3D = ["convert", "det3d", "{bad}", "--gt", "{nus_gt}", "-o", "{out}"]
PCDET = ["convert", "openpcdet", "{bad}", "--gt", "{gt}", "-o", "{out}"]
WEIGHTS = ["export-weights", "{bad}", "--config", "tiny", "-o", "{out}"]
MMDET3D = ["convert", "mmdet3d", "{bad}", "--gt", "{nus_gt}", "-o", "{out}"]
INFOS = ["convert", "infos", "{bad}", "-o", "{out}"]

CASES.update({
    "det3d-payload": Case(data(".pkl", evil_pickle()), DET3D),
    "det3d-unknown-global": Case(data(".pkl", b"\x80\x04cdatetime\ndatetime\n)R."), DET3D),
    "det3d-truncated": Case(raw("det3d_pkl", ".pkl", lambda b: b[: len(b) // 2]), DET3D),
    "det3d-not-a-dict": Case(data(".pkl", __import__("pickle").dumps([1, 2, 3])), DET3D),
    "pcdet-payload": Case(data(".pkl", evil_pickle()), PCDET),
    "pcdet-truncated": Case(raw("pcdet_pkl", ".pkl", lambda b: b[:-9]), PCDET),
    "pcdet-unknown-global": Case(data(".pkl", b"\x80\x04csubprocess\nPopen\n)R."), PCDET),
    "mmdet3d-payload": Case(data(".pkl", evil_pickle()), MMDET3D),
    "mmdet3d-truncated": Case(raw("mmdet3d_pkl", ".pkl", lambda b: b[: len(b) // 2]), MMDET3D),
    "mmdet3d-other-mmdet3d-global": Case(data(".pkl", b"\x80\x02cmmdet3d.apis\ninit_model\n)R."), MMDET3D, "mmdet3d.apis.init_model"),
    "mmdet3d-box-wrong-state": Case(raw("mmdet3d_pkl", ".pkl", lambda b: b.replace(b"box_dim", b"box_dix")), MMDET3D, "box_dim"),
    "infos-payload": Case(data(".pkl", evil_pickle()), INFOS),
    "infos-truncated": Case(raw("infos_pkl", ".pkl", lambda b: b[:-7]), INFOS),
    "infos-not-infos": Case(data(".pkl", __import__("pickle").dumps({"infos": 3})), INFOS, "not an info pickle"),
    "infos-no-token": Case(raw("infos_pkl", ".pkl", lambda b: b.replace(b"token", b"tokex")), INFOS, "not an info pickle"),
    "weights-payload": Case(data(".pth", evil_pickle()), WEIGHTS),
    "weights-truncated": Case(raw("checkpoint", ".pth", lambda b: b[:-5]), WEIGHTS),
    "weights-unknown-global": Case(data(".pth", b"\x80\x04cbuiltins\neval\n)R."), WEIGHTS),
})

# ---- point files ---------------------------------------------------------------------------------------------
INFER = ["infer", "--numpy", "--weights", "{model}", "--points", "{bad}", "-o", "{out}"]


def npy(arr):
    def make(good, d):
        path = d / "bad.npy"
        np.save(path, arr)
        return path
    return make


CASES.update({
    "points-bin-odd-size": Case(data(".bin", bytes(203)), INFER, "203 bytes"),
    "points-bin-empty": Case(data(".bin", b""), INFER, "0 bytes"),
    "points-bin-cut": Case(raw("points_bin", ".bin", lambda b: b[:-2]), INFER, "not a whole number"),
    "points-npy-int32": Case(npy(np.zeros((10, 4), np.int32)), INFER, "int32"),
    "points-npy-bool": Case(npy(np.zeros((10, 4), bool)), INFER, "bool"),
    "points-npy-1d": Case(npy(np.zeros(10, np.float32)), INFER, "shape"),
    "points-npy-empty": Case(npy(np.zeros((0, 4), np.float32)), INFER, "empty"),
    "points-npy-truncated": Case(raw("points_npy", ".npy", lambda b: b[:-11]), INFER),
    "points-npy-wide": Case(npy(np.zeros((10, 9), np.float32)), INFER, "columns"),
})


def test_corpus_is_large_enough():
    assert len(CASES) >= 60
    prefixes = {name.split("-")[0] for name in CASES}
    assert {"npz", "bin", "tfrecord", "v2", "json", "table", "det3d", "pcdet", "mmdet3d", "infos", "weights", "points"} <= prefixes


@pytest.mark.parametrize("name", [pytest.param(n, marks=c.marks) for n, c in CASES.items()])
def test_malformed_input_is_one_line_exit_1(capsys, good, tmp_path, name):
    case = CASES[name]
    bad_dir = tmp_path / "bad"
    bad_dir.mkdir()
    bad = case.make(good, bad_dir)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / ("out.json" if case.argv[0] == "export" else "out.npz")
    names = {k: str(v) for k, v in good.items()} | {"bad": str(bad), "out": str(out), "root": str(bad.parent.parent)}
    argv = [w.format(**names) if "{" in w else w for w in case.argv]
    code, stdout, err = run(capsys, *argv)
    assert code == 1, f"exit {code}: {err}"
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and stdout == ""
    assert lines[0].startswith(f"fpeval: error: {bad}"), f"does not name {bad}: {lines[0]}"
    assert case.needle in lines[0], lines[0]
    assert not list(out_dir.iterdir()), "output (or a temporary) left behind"
