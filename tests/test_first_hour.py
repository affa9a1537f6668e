"""What a new user trips over in the first hour (issue 20, round 2): each case is the literal
text a user sees, from the real entry point (``tests.fuzz_inputs.run``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fpeval import dataset
from tests.fuzz_inputs import run

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def waymo(tmp_path_factory) -> dict[str, Path]:
    from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions

    d = tmp_path_factory.mktemp("waymo")
    spec = SceneSpec(frames=2, gt_per_frame=6, pred_per_frame=8, seed=5)
    gt = synthetic_ground_truth(spec)
    files = {"gt": d / "gt.npz", "pred": d / "pred.npz"}
    dataset.save(gt, files["gt"])
    dataset.save(synthetic_predictions(gt, spec), files["pred"])
    return files


# ---- 5: text rendered through rich is never read as markup -------------------------------------
def test_missing_extra_message_keeps_its_brackets(capsys, tmp_path, monkeypatch, waymo):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "matplotlib" else real(name, *a))
    from fpeval.cli.common import stderr
    from fpeval.cli.demo import _render
    from fpeval.demo.pictures import step_pictures

    section = step_pictures(tmp_path)
    with stderr.capture() as cap:
        stderr.print(_render(section))
    assert "pip install 'fpeval[plot]'" in " ".join(cap.get().split()).replace("│ ", "").replace(" │", "")


def test_notes_and_info_print_brackets_literally(capsys):
    from fpeval.cli.common import Output, render_report

    render_report(Output(), [], ["warning: [plot] stays", "see [bold]x[/bold]"])
    err = capsys.readouterr().err
    assert "warning: [plot] stays" in err
    assert "see [bold]x[/bold]" in err


def test_readme_lists_the_onnx_extra():
    assert "`fpeval[onnx]`" in (ROOT / "README.md").read_text()


@pytest.fixture(scope="module")
def nus(tmp_path_factory) -> dict[str, Path]:
    from fpeval.converters.nuscenes_results import read_results
    from fpeval.converters.nuscenes_tables import convert_tables
    from fpeval.synthetic_nuscenes import (
        NuScenesSpec,
        ResultsSpec,
        synthetic_results,
        write_dataroot,
        write_results,
    )

    d = tmp_path_factory.mktemp("nus")
    f = {"dataroot": d / "nuscenes", "gt": d / "gt.npz", "results": d / "results.json", "pred": d / "pred.npz"}
    spec = NuScenesSpec(version="v1.0-mini", scenes={"mini_val": 1, "mini_train": 1}, samples_per_scene=3,
                        annotations_per_sample=5, seed=1)
    write_dataroot(f["dataroot"], spec)
    gt = convert_tables(f["dataroot"], "v1.0-mini", "mini_val")
    dataset.save(gt, f["gt"])
    write_results(f["results"], synthetic_results(gt, ResultsSpec(seed=1)))
    dataset.save(read_results(f["results"], gt), f["pred"])
    return f


def _rewrite(src: Path, dst: Path, **changes) -> Path:
    """``src``'s members with some replaced, written without validation (a broken file)."""
    with np.load(src, allow_pickle=False) as npz:
        members = {k: npz[k] for k in npz.files}
    for key, edit in changes.items():
        members[key] = edit(members[key].copy())
    np.savez_compressed(dst, **members)
    return dst


# ---- 3: one validation path for every reader and verb -------------------------------------------
def test_score_refuses_the_rotation_inspect_refuses(capsys, tmp_path, nus):
    def minus_inf(q):
        q[1, 0] = -np.inf
        return q

    bad = _rewrite(nus["pred"], tmp_path / "bad_pred.npz", rotation=minus_inf)
    code_i, _, err_i = run(capsys, "inspect", bad)
    code_s, out_s, err_s = run(capsys, "score", bad, nus["gt"], "--json")
    line = f"fpeval: error: {bad}: rotation row 1: quaternion must be finite (or all NaN)\n"
    assert (code_i, err_i) == (1, line)
    assert (code_s, out_s, err_s) == (1, "", line)


# ---- 12: infer --points output says how to get scorable predictions ---------------------------------
def test_custom_predictions_name_the_command_that_scores(capsys, tmp_path, waymo):
    from fpeval.dataset import Meta, make_dataset

    meta = Meta(kind="pred", dataset="custom", box_frame="lidar", class_names=("VEHICLE", "PEDESTRIAN", "CYCLIST"))
    custom = make_dataset(meta, {"frame_id": np.array(["scan"])},
                          {"center": np.zeros((1, 3)), "size": np.ones((1, 3)), "yaw": np.zeros(1),
                           "label": np.zeros(1, np.int16), "score": np.full(1, 0.5)}, frame_offsets=np.array([0, 1]))
    dataset.save(custom, tmp_path / "scan_preds.npz")
    code, out, err = run(capsys, "score", tmp_path / "scan_preds.npz", waymo["gt"])
    assert code == 1 and out == ""
    assert err == (f"fpeval: error: {tmp_path / 'scan_preds.npz'}: meta.dataset: dataset 'custom' (fpeval infer --points: "
                   "boxes in each point file's own frame, frames named after the files) is matched to no ground truth; "
                   "to score, predict on the GT's own frames: fpeval infer --weights W --dataset GT.npz --dataroot DIR "
                   "-o preds.npz (docs/model_inference.md)\n")
    code, _, err = run(capsys, "score", waymo["pred"], tmp_path / "scan_preds.npz")
    assert code == 1 and "dataset 'custom' has no metric" in err


# ---- 1: class numbers of the Python API --------------------------------------------------------
def _per_box(gt: dataset.Dataset, take: np.ndarray) -> dict[str, np.ndarray]:
    """A training loop's predictions: the GT boxes of rows ``take`` given back with score 0.9."""
    return {"frame_id": gt.frame_id[gt.box_frame_index()[take]], "score": np.full(len(take), 0.9),
            "boxes": np.column_stack([gt.center[take], gt.size[take], gt.yaw[take]])}


def _model_labels(gt: dataset.Dataset, take: np.ndarray) -> np.ndarray:
    model = ("VEHICLE", "PEDESTRIAN", "CYCLIST")  # the Waymo FastPillars config's classes
    return np.array([model.index(gt.meta.class_names[c]) for c in gt.label[take]], dtype=np.int64)


@pytest.fixture(scope="module")
def waymo_cyclists(tmp_path_factory):
    from fpeval.synthetic import SceneSpec, synthetic_ground_truth

    gt = synthetic_ground_truth(SceneSpec(frames=2, gt_per_frame=12, pred_per_frame=1, seed=9))
    keep = np.isin(np.asarray(gt.meta.class_names)[gt.label], ("VEHICLE", "PEDESTRIAN", "CYCLIST"))
    take = np.flatnonzero(keep & (gt.boxes["num_points"] > 0))
    assert "CYCLIST" in np.asarray(gt.meta.class_names)[gt.label[take]]
    return gt, take


def test_model_class_numbers_with_classes_score_cyclists(waymo_cyclists):
    import fpeval

    gt, take = waymo_cyclists
    preds = _per_box(gt, take) | {"label": _model_labels(gt, take)}
    by_list = fpeval.score(preds, gt, classes=["VEHICLE", "PEDESTRIAN", "CYCLIST"])
    by_config = fpeval.score(preds, gt, classes="waymo_fastpillars_6631")
    by_names = fpeval.score(_per_box(gt, take) | {"label": np.asarray(gt.meta.class_names)[gt.label[take]]}, gt)
    for result in (by_list, by_config, by_names):
        assert result.metrics["metrics"]["CYCLIST"]["LEVEL_1"]["AP"] == pytest.approx(1.0)
        assert not any("does not report" in n for n in result.notes)


def test_class_numbers_on_an_unreported_class_warn_in_notes(waymo_cyclists):
    import fpeval

    gt, take = waymo_cyclists
    labels = _model_labels(gt, take)
    result = fpeval.score(_per_box(gt, take) | {"label": labels}, gt)  # numbers read as the GT's list
    n_sign = int((labels == 2).sum())
    assert result.metrics["metrics"]["CYCLIST"]["LEVEL_1"]["AP"] == 0.0
    assert (f"warning: {n_sign} of {len(take)} predictions are of classes the metric does not report (SIGN: {n_sign}; "
            "it reports VEHICLE, PEDESTRIAN, CYCLIST); class numbers index the list VEHICLE, PEDESTRIAN, SIGN, CYCLIST: "
            "for a model with other classes give names, or classes= its class list") in result.notes


def test_classes_errors_name_the_row(waymo_cyclists):
    import fpeval
    from fpeval.errors import FormatError

    gt, take = waymo_cyclists
    with pytest.raises(FormatError, match=r"^<predictions>: label row 0: class number 3 outside the 3 classes "
                                          r"\(VEHICLE, PEDESTRIAN, CYCLIST\)$"):
        fpeval.score(_per_box(gt, take) | {"label": np.full(len(take), 3)}, gt, classes="waymo_fastpillars_6631")
    with pytest.raises(FormatError, match=r"^<predictions>: label row 0: unknown name 'TRUCK'"):
        fpeval.score(_per_box(gt, take) | {"label": np.full(len(take), "TRUCK")}, gt)


def test_nuscenes_dict_without_velocity_is_refused_as_the_json_is(nus, tmp_path):
    import fpeval
    from fpeval.errors import InputError

    gt = dataset.load(nus["gt"])
    take = np.arange(min(5, gt.num_boxes))
    preds = _per_box(gt, take) | {"label": gt.label[take]}
    with pytest.raises(InputError) as from_dict:
        fpeval.score(preds, gt)
    doc = json.loads(nus["results"].read_text())
    token = next(t for t, boxes in doc["results"].items() if boxes)
    del doc["results"][token][0]["velocity"]
    (tmp_path / "r.json").write_text(json.dumps(doc))
    with pytest.raises(InputError) as from_json:
        fpeval.score(tmp_path / "r.json", gt)
    words = "missing field 'velocity' (vx, vy of every box, NaN where unknown: the devkit reads it from every box)"
    assert str(from_dict.value) == f"<predictions>: velocity: {words}"
    assert str(from_json.value) == f"{tmp_path / 'r.json'}: results[{token}] row box 0: {words}"


# ---- 8: every output path is checked before the work starts, naming the user's path -----------
WRITING_VERBS = [
    ("infer", "--numpy", "--weights", "{model}", "--points", "{scan}", "-o", "{out}"),
    ("score", "{pred}", "{gt}", "--pr-out", "{out}"),
    ("score", "{pred}", "{gt}", "--plots", "{out}"),
    ("convert", "waymo", "{objects}", "-o", "{out}"),
    ("export", "waymo", "{pred}", "-o", "{out}"),
    ("merge", "{pred}", "-o", "{out}"),
    ("report", "{pred}", "{gt}", "-o", "{out}"),
    ("view", "{gt}", "{pred}", "--frame", "0", "-o", "{out}"),
]


@pytest.mark.parametrize("words", WRITING_VERBS, ids=lambda w: "-".join(w[:2]))
def test_unwritable_output_fails_before_work_naming_the_path(capsys, tmp_path, monkeypatch, waymo, words):
    import fpeval.api
    from fpeval import protocols
    from fpeval.converters.waymo_objects import write_objects

    def no_work(*a, **k):
        raise AssertionError("work started before the output path was checked")

    for name in ("infer_run", "read", "report", "view", "export"):
        monkeypatch.setattr(fpeval.api, name, no_work)
    monkeypatch.setattr(protocols, "detect", no_work)
    monkeypatch.setattr(dataset, "concatenate", no_work)
    (tmp_path / "ro").write_text("a file where a folder should be")
    objects = tmp_path / "pred.bin"
    write_objects(dataset.load(waymo["pred"]), objects)
    out = tmp_path / "ro" / "p.npz"
    args = [w.format(model=tmp_path / "m.npz", scan=tmp_path / "s.npy", out=out, pred=waymo["pred"], gt=waymo["gt"],
                     objects=objects) for w in words]
    code, stdout, err = run(capsys, *args)
    assert (code, stdout) == (1, "")
    assert err == f"fpeval: error: {out}: cannot write: '{tmp_path / 'ro'}' is a file, not a folder\n"


@pytest.mark.skipif(hasattr(__import__("os"), "geteuid") and __import__("os").geteuid() == 0,
                    reason="root writes into read-only folders")
def test_read_only_folder_is_named(capsys, tmp_path, waymo):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        code, _, err = run(capsys, "merge", waymo["pred"], "-o", ro / "p.npz")
    finally:
        ro.chmod(0o755)
    assert code == 1
    assert err == f"fpeval: error: {ro / 'p.npz'}: cannot write into '{ro}' (Permission denied)\n"


def test_atomic_output_names_the_target_not_the_temporary(tmp_path, monkeypatch):
    import tempfile

    from fpeval.atomic import atomic_output
    from fpeval.errors import InputError

    def denied(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", denied)
    with pytest.raises(InputError, match=rf"^{tmp_path / 'p.npz'}: cannot write \(Permission denied\)$"):
        with atomic_output(tmp_path / "p.npz"):
            pass


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> dict[str, Path]:
    from fpeval.demo.model import demo_scene, seeded_weights
    from fpeval.model.config import load_config
    from fpeval.model.weights_npz import export_fused

    d = tmp_path_factory.mktemp("tiny")
    cfg = load_config("tiny")
    f = {"model": d / "model.npz", "scan": d / "scan.npy"}
    export_fused(f["model"], seeded_weights(cfg), cfg)
    points, _, _ = demo_scene(cfg, n_objects=2)
    np.save(f["scan"], points[::8])
    return f


# ---- 9: Ctrl-C on a plain infer says what was lost ----------------------------------------------
def test_ctrl_c_on_a_plain_infer_says_what_was_lost(capsys, tmp_path, monkeypatch, tiny):
    import fpeval.model.infer as model_infer

    def interrupted(net, files, on_frame, *a, **k):
        on_frame(1)
        raise KeyboardInterrupt

    monkeypatch.setattr(model_infer, "infer_point_files", interrupted)
    out = tmp_path / "p.npz"
    code, stdout, err = run(capsys, "infer", "--numpy", "--weights", tiny["model"], "--points", tiny["scan"],
                            "--points", tiny["scan"], "-o", out)
    assert (code, stdout) == (130, "")
    assert err.endswith(f"fpeval: interrupted after 1 of 2 frames: nothing written to {out} (a run without --workdir keeps "
                        "no partial results); to keep finished frames, run with --workdir DIR, and add --resume to go on "
                        "after a stop\n")
    assert not out.exists()


# ---- 4 and 6: what a file is, by content; files of other tasks named --------------------------------
def _f32(number: int, value: float) -> bytes:
    import struct

    from tests.waymo_lidar_data import tag

    return tag(number, 5) + struct.pack("<f", value)


def _objects_bin(path: Path, score: float | None, points: int | None) -> Path:
    """An Objects .bin (metrics.proto: Object {Label object 1, float score 2, string context_name
    4, int64 frame_timestamp_micros 5}; label.proto: Label {Box 1, type 3, id 4, num_lidar_points 7})."""
    from tests.waymo_lidar_data import dbl, ld, vint

    records = b""
    for i in range(3):
        box = b"".join(dbl(n, v) for n, v in zip((1, 2, 3, 4, 5, 6, 7), (5.0 + 3 * i, 1.0, 0.5, 1.9, 4.2, 1.6, 0.1),
                                                 strict=True))
        label = ld(1, box) + vint(3, 1) + ld(4, f"id{i}".encode()) + (vint(7, points) if points is not None else b"")
        obj = ld(1, label) + (_f32(2, score - 0.1 * i) if score is not None else b"") + ld(4, b"seg") + vint(5, 1000)
        records += ld(1, obj)
    path.write_bytes(records)
    return path


def test_scores_decide_a_bin_with_point_counts_is_predictions(capsys, tmp_path):
    # as Waymo's fake_predictions.bin: predictions made from labelled boxes keep their point counts
    fake = _objects_bin(tmp_path / "fake_predictions.bin", score=0.5, points=40)
    code, out, _ = run(capsys, "inspect", fake, "--json")
    assert code == 0 and json.loads(out)["kind"] == "pred"
    code, _, err = run(capsys, "convert", "waymo", fake, "-o", tmp_path / "p.npz")
    assert code == 0 and dataset.load(tmp_path / "p.npz").meta.kind == "pred"


def test_inspect_takes_the_kind_it_asks_for(capsys, tmp_path):
    bare = _objects_bin(tmp_path / "bare.bin", score=None, points=None)
    code, _, err = run(capsys, "inspect", bare)
    assert code == 1 and err.endswith("pass the kind explicitly (--kind gt|pred)\n")
    code, out, _ = run(capsys, "inspect", bare, "--kind", "gt", "--json")
    assert code == 0 and json.loads(out)["kind"] == "gt" and json.loads(out)["boxes"] == 3


def _segmentation_bin(tmp_path: Path) -> Path:
    # segmentation_metrics.proto: SegmentationFrameList {SegmentationFrame frames = 1};
    # SegmentationFrame {Laser segmentation_labels = 1, string context_name = 2, int64 frame_timestamp_micros = 3}
    from tests.waymo_lidar_data import ld, vint

    frame = ld(1, vint(1, 1) + ld(2, ld(1, b"\x78\x9c" + bytes(20)))) + ld(2, b"segment-1") + vint(3, 1553735853462203)
    seg = tmp_path / "fake_segmentation_predictions.bin"
    seg.write_bytes(ld(1, frame) * 2)
    return seg


SEGMENTATION_WORDS = ("a Waymo 3D segmentation frames file (SegmentationFrameList: per-laser point labels as range "
                      "images), not an Objects .bin of 3D boxes; fpeval scores 3D detection and does not read it")


def test_waymo_segmentation_bin_is_named(capsys, tmp_path):
    seg = _segmentation_bin(tmp_path)
    for args in (("inspect", seg), ("convert", "waymo", seg, "-o", tmp_path / "s.npz")):
        code, out, err = run(capsys, *args)
        assert (code, out, err) == (1, "", f"fpeval: error: {seg}: {SEGMENTATION_WORDS}\n"), args


@pytest.mark.slow
def test_waymo_segmentation_bin_is_named_by_score_on_either_side(capsys, tmp_path, waymo):
    seg = _segmentation_bin(tmp_path)
    for args in (("score", seg, waymo["gt"]), ("score", waymo["pred"], seg)):
        code, out, err = run(capsys, *args)
        assert (code, out, err) == (1, "", f"fpeval: error: {seg}: {SEGMENTATION_WORDS}\n"), args


def test_nuscenes_tracking_results_are_named(capsys, tmp_path, nus):
    gt = dataset.load(nus["gt"])
    token = str(gt.frame_id[0])
    box = {"sample_token": token, "translation": [1.0, 2.0, 1.0], "size": [1.9, 4.5, 1.6], "rotation": [1.0, 0, 0, 0],
           "velocity": [0.0, 0.0], "tracking_id": "7", "tracking_name": "car", "tracking_score": 0.6}
    doc = {"meta": {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False},
           "results": {str(t): [dict(box, sample_token=str(t))] for t in gt.frame_id}}
    track = tmp_path / "tracking_results.json"
    track.write_text(json.dumps(doc))
    # the tracking protocol scores it (its own metric); forced onto the detection metric, the file is named
    code, out, err = run(capsys, "score", track, nus["gt"], "--json")
    assert code == 0, err
    assert "amota" in json.loads(out)
    code, out, err = run(capsys, "score", track, nus["gt"], "--protocol", "nuscenes")
    assert (code, out) == (1, "")
    assert err.startswith(f"fpeval: error: {track}: ") and "tracking_id" in err and len(err.splitlines()) == 1, err
    code, out, _ = run(capsys, "inspect", track, "--json")
    info = json.loads(out)
    assert code == 0 and info["type"] == "nuscenes_tracking_results"
    assert info["classes"] == {"car": gt.num_frames} and info["score_range"] == [0.6, 0.6]


def test_a_frame_with_its_lidar_stripped_says_so(capsys, tmp_path):
    # as Waymo's pvps_data_one_frame.tfrecord: laser calibrations kept, lasers emptied (name UNKNOWN, no range image)
    from fpeval.converters.waymo_tfrecord import tfrecord_frame
    from tests.waymo_lidar_data import dbl, ld, transform_msg, vint

    context = ld(1, b"segment-pvps")
    for name in range(1, 6):
        context += ld(3, vint(1, name) + dbl(3, -0.3) + dbl(4, 0.05) + ld(5, transform_msg(np.eye(4))))
    box = b"".join(dbl(n, v) for n, v in zip((1, 2, 3, 4, 5, 6, 7), (5.0, 1.0, 0.5, 1.9, 4.2, 1.6, 0.1), strict=True))
    frame = ld(1, context) + vint(2, 1553735853462203) + ld(3, transform_msg(np.eye(4))) + ld(5, b"") * 5
    frame += ld(6, ld(1, box) + vint(3, 1) + ld(4, b"obj0") + vint(7, 40))
    seg = tmp_path / "pvps_data_one_frame.tfrecord"
    seg.write_bytes(tfrecord_frame(frame))
    code, _, err = run(capsys, "convert", "waymo", seg, "-o", tmp_path / "gt.npz", "--points", tmp_path / "pts")
    assert code == 1
    assert err == (f"fpeval: error: {seg}: frame segment-pvps_1553735853462203: the frame's LiDAR data was stripped (its "
                   "lasers hold no range images, as in a file kept for its camera data, e.g. Waymo's panoptic "
                   "segmentation frames); fpeval reads points only from frames with LiDAR range images (record at byte 0)\n")


def test_swapped_score_arguments_say_so(capsys, waymo, nus):
    code, out, err = run(capsys, "score", nus["gt"], nus["results"])
    assert (code, out) == (1, "")
    assert err == (f"fpeval: error: the two files look swapped: {nus['results']} holds predictions and {nus['gt']} "
                   f"ground truth; predictions come first: fpeval score {nus['results']} {nus['gt']}\n")
    code, _, err = run(capsys, "score", waymo["gt"], waymo["pred"])
    assert code == 1 and err.startswith(f"fpeval: error: the two files look swapped: {waymo['pred']} holds predictions")


# ---- 2: point columns ------------------------------------------------------------------------------
def _merged_sweeps_bin(path: Path, n: int = 400, seed: int = 0) -> np.ndarray:
    """A 5-column nuScenes-layout .bin whose 5th column is a time lag (0 .. 0.45 s), as user
    pipelines that merge sweeps write it."""
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(-20, 20, (n, 2)), rng.uniform(-1, 1, n), rng.uniform(0, 255, n),
                           rng.choice(np.arange(10) * 0.05, n)]).astype(np.float32)
    pts.tofile(path)
    return pts


def test_fractional_fifth_column_warns_once_and_point_columns_read_it(capsys, tmp_path, tiny):
    from fpeval.model.inputs import single_frame_cloud

    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    pts = _merged_sweeps_bin(a)
    _merged_sweeps_bin(b, seed=1)
    features = ("x", "y", "z", "intensity", "time_lag")
    official = single_frame_cloud(a, features)
    assert (official.points[:, 4] == 0).all()  # the official rule is kept
    assert official.points[:, :4].tolist() == pts[:, :4].tolist()
    timed = single_frame_cloud(a, features, "x,y,z,intensity,time")
    assert timed.points.tolist() == pts.tolist() and not timed.notes

    code, out, err = run(capsys, "infer", "--numpy", "--weights", tiny["model"], "--points", a, "--points", b,
                         "-o", tmp_path / "p.npz", "--json")
    assert code == 0
    line = (f"fpeval: warning: {a}: column 5 of this nuScenes .bin holds fractions (0.000 .. 0.450), not the integer "
            "ring index the layout has; as the official loader (Det3D read_file) it is dropped and the time lag is 0 "
            "(a key frame alone); if it is the time lag of merged sweeps, pass --point-columns x,y,z,intensity,time "
            "(and 1 more file)\n")
    assert err.count("column 5 of this nuScenes .bin") == 1 and line in err
    assert json.loads(out)["warnings"] == [line[len("fpeval: warning: "):-1]]
    code, out, err = run(capsys, "infer", "--numpy", "--weights", tiny["model"], "--points", a,
                         "--point-columns", "x,y,z,intensity,time", "-o", tmp_path / "q.npz", "--json")
    assert code == 0 and "warning" not in err and json.loads(out)["warnings"] == []

    code, out, _ = run(capsys, "inspect", a, "--json")
    info = json.loads(out)
    assert "ring" not in info["ranges"] and info["ranges"]["c4"] == [0.0, pytest.approx(0.45)]
    assert info["notes"][0].startswith("column 5 holds fractions, not the integer ring index")


def test_openpcdet_waymo_npy_with_point_columns(tmp_path):
    from fpeval.errors import InputError
    from fpeval.model.inputs import single_frame_cloud

    # OpenPCDet's waymo_utils: (N, 6) [x, y, z, raw intensity, elongation, NLZ flag (-1 outside no-label zones)]
    rng = np.random.default_rng(2)
    n = 300
    raw = np.column_stack([rng.uniform(-30, 30, (n, 3)), rng.uniform(0, 900, n), rng.uniform(0, 1, n),
                           np.where(rng.uniform(size=n) < 0.1, 1.0, -1.0)]).astype(np.float32)
    path = tmp_path / "0000.npy"
    np.save(path, raw)
    features = ("x", "y", "z", "intensity", "elongation")
    with pytest.raises(InputError, match=r"points have 6 columns, the model takes 5 .*--point-columns names what each "
                                         r"column of the file is, e.g. x,y,z,tanh\(intensity\),elongation,nlz"):
        single_frame_cloud(path, features)
    cloud = single_frame_cloud(path, features, "x,y,z,tanh(intensity),elongation,nlz")
    keep = raw[:, 5] == -1
    expect = raw[keep, :5].copy()
    expect[:, 3] = np.tanh(expect[:, 3])
    assert cloud.points.tolist() == expect.tolist() and len(cloud.points) < n

    np.save(tmp_path / "five.npy", raw[:, :5])
    notes = single_frame_cloud(tmp_path / "five.npy", features).notes
    assert notes["raw_intensity"] == (
        f"{tmp_path / 'five.npy'}: intensity up to {float(raw[:, 3].max()):.1f}, far outside tanh's range (-1, 1) the "
        "Waymo model takes (Det3D and OpenPCDet feed tanh(intensity)); if the file holds raw intensity (e.g. "
        "OpenPCDet's .npy), pass --point-columns x,y,z,tanh(intensity),elongation")
    assert not single_frame_cloud(tmp_path / "five.npy", features, "x,y,z,tanh(intensity),elongation").notes


@pytest.mark.parametrize("spec,words", [
    ("x,y,z,brightness", "column 4 'brightness' is not one of x, y, z, intensity, elongation, time_lag, ring, nlz, _"),
    ("x,y,intensity", "no column named z"),
    ("x,y,z,intensity,intensity", "column 5 'intensity': 'intensity' is named twice"),
])
def test_bad_point_columns_are_usage_errors(capsys, tmp_path, tiny, spec, words):
    code, _, err = run(capsys, "infer", "--numpy", "--weights", tiny["model"], "--points", tiny["scan"],
                       "--point-columns", spec, "-o", tmp_path / "p.npz")
    assert code == 2 and words in " ".join(err.split())


# ---- 10: every GT input any verb reads, all verbs read -------------------------------------------------
@pytest.fixture(scope="module")
def segment(tmp_path_factory) -> dict[str, Path]:
    import pickle

    from fpeval import api
    from fpeval.arrays import predictions_from_arrays
    from fpeval.converters.waymo_objects import write_objects
    from tests.waymo_lidar_data import make_frame, write_segment

    d = tmp_path_factory.mktemp("segment")
    rng = np.random.default_rng(4)
    f = {"tfrecord": write_segment(d / "seg.tfrecord", [make_frame(rng, "ctx", i) for i in range(2)]),
         "gt": d / "gt.npz", "pred": d / "pred.npz", "gt_bin": d / "gt.bin", "pkl": d / "result.pkl"}
    gt = api.read(f["tfrecord"])
    dataset.save(gt, f["gt"])
    write_objects(gt, f["gt_bin"])
    take = np.arange(gt.num_boxes)
    pred = predictions_from_arrays(_per_box(gt, take) | {"label": gt.label[take]}, gt)
    dataset.save(pred, f["pred"])
    # OpenPCDet result.pkl: boxes in the vehicle frame, classes by name, frames by context + timestamp
    f["pkl"].write_bytes(pickle.dumps([
        {"name": np.array(["Vehicle"]), "score": np.array([0.5], np.float32),
         "boxes_lidar": np.array([[3.0, -1.0, 0.8, 4.2, 1.9, 1.6, 0.0]], np.float32), "frame_id": f"ctx_{i}",
         "metadata": {"context_name": str(gt.frames["context_name"][i]), "timestamp_micros": int(gt.frames["timestamp_us"][i])}}
        for i in range(gt.num_frames)]))
    return f


def test_score_reads_the_tfrecord_gt_view_reads(capsys, segment):
    code, out_npz, _ = run(capsys, "score", segment["pred"], segment["gt"], "--json")
    assert code == 0
    code, out_rec, err = run(capsys, "score", segment["pred"], segment["tfrecord"], "--json")
    assert code == 0, err
    assert json.loads(out_rec)["metrics"] == json.loads(out_npz)["metrics"]
    code, out_dir, _ = run(capsys, "score", segment["pred"], segment["tfrecord"].parent, "--json")
    assert code == 0 and json.loads(out_dir)["metrics"] == json.loads(out_npz)["metrics"]


def test_framework_convert_and_diff_take_a_waymo_bin_gt(capsys, tmp_path, segment):
    outs = {}
    for name in ("gt", "gt_bin", "tfrecord"):
        outs[name] = tmp_path / f"from_{name}.npz"
        code, _, err = run(capsys, "convert", "openpcdet", segment["pkl"], "--gt", segment[name], "-o", outs[name])
        assert code == 0, err
    ref = dataset.load(outs["gt"])
    for name in ("gt_bin", "tfrecord"):
        other = dataset.load(outs[name])
        assert other.boxes7().tolist() == ref.boxes7().tolist() and other.frame_id.tolist() == ref.frame_id.tolist()
    code, out, err = run(capsys, "diff", segment["pred"], segment["pred"], "--gt", segment["gt_bin"], "--json")
    assert code == 0, err


# ---- 7: diff ----------------------------------------------------------------------------------------
def test_diff_squeezes_a_leading_batch_dimension_in_one_line(capsys, tmp_path):
    rng = np.random.default_rng(3)
    taps = {f"task{i}_heatmap_long_name": rng.normal(size=(2, 8, 6)).astype(np.float32) for i in range(6)}
    np.savez(tmp_path / "ref.npz", **taps)
    np.savez(tmp_path / "torch.npz", **{k: v[None] for k, v in taps.items()})  # what PyTorch writes
    code, out, err = run(capsys, "diff", tmp_path / "ref.npz", tmp_path / "torch.npz", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["within_tolerance"] and all(t["max_abs_error"] == 0 and t["shape"] == [2, 8, 6] for t in doc["tensors"])
    line = ("note: the candidate's tensors have a leading batch dimension of 1 (as PyTorch dumps them): squeezed in 6 "
            "tensor(s) (task0_heatmap_long_name, task1_heatmap_long_name, task2_heatmap_long_name, "
            "task3_heatmap_long_name and 2 more) to compare")
    assert " ".join(err.split()).count("note:") == 1 and line in " ".join(err.split())


def test_diff_tables_fit_80_columns_without_cutting(capsys, monkeypatch):
    from rich.console import Console

    from fpeval.cli import common
    from fpeval.cli.diff import _report
    from fpeval.deploy.diff import DiffResult, TensorDiff, Tolerance

    narrow = Console(stderr=True, width=80, markup=False, highlight=False)
    monkeypatch.setattr(common, "stderr", narrow)
    tensors = [TensorDiff(f"backbone.stage{i}.reparam_conv_output", (1, 256, 180, 180), 1.234567e-5 * (i + 1),
                          2.3456e-7, 12.3456, 9.87654e-7, 0.99999, 0.0123, True) for i in range(3)]
    with narrow.capture() as cap:
        _report(common.Output(), DiffResult("raw", Tolerance(), tensors=tensors), top=10)
    text = cap.get()
    assert "…" not in text and max(len(line) for line in text.splitlines()) <= 80
    for t in tensors:
        assert t.name in text and "1x256x180x180" in text and f"{t.max_abs_error:.3g}" in text
    assert "1.0e-05" in text and "1.23%" in text  # 1 - cos and over: the last columns are there too


def test_diff_gt_names_the_files(capsys, waymo, nus):
    code, _, err = run(capsys, "diff", waymo["pred"], waymo["pred"], "--gt", nus["gt"])
    assert code == 1
    assert err == f"fpeval: error: {waymo['pred']}: predictions are waymo but the ground truth is nuscenes\n"


# ---- 11: view draws what is there and says what is missing --------------------------------------------
@pytest.mark.slow
def test_view_draws_infer_points_output_alone(capsys, tmp_path, tiny):
    pytest.importorskip("matplotlib")
    from fpeval.model.backends import load
    from fpeval.model.infer import infer_point_files

    preds = tmp_path / "scan_preds.npz"
    net = load("numpy", str(tiny["model"]), None)
    ds, _, _ = infer_point_files(net, [tiny["scan"]])  # what infer --points writes
    dataset.save(ds, preds)
    code, out, err = run(capsys, "view", preds, "--frame", 0, "-o", tmp_path / "v.png", "--json")
    assert code == 0, err
    doc = json.loads(out)
    n = dataset.load(preds).num_boxes
    assert doc["ground_truth"] is False and doc["frames"][0]["pred"] == n
    assert doc["frames"][0]["points"] == len(np.load(tiny["scan"]))  # the file infer --points names
    assert doc["missing"] == ["ground truth: none given (no TP / FP / FN)"]
    assert "missing: ground truth: none given (no TP / FP / FN)" in err
    assert (tmp_path / "v.png").stat().st_size > 10_000


def test_view_of_a_tfrecord_gt_without_its_segment_says_so(capsys, tmp_path, segment):
    pytest.importorskip("matplotlib")
    import shutil

    gt = tmp_path / "gt.npz"
    shutil.copy(segment["gt"], gt)  # converted from seg.tfrecord, which is not beside it here
    code, out, err = run(capsys, "view", gt, "--frame", 0, "-o", tmp_path / "v.png", "--json")
    assert code == 0, err
    row = json.loads(out)["frames"][0]
    words = f"points: seg.tfrecord is not next to {gt}; give --dataroot, the folder of the segments"
    assert row["points"] is None and row["missing"] == [words] and f"missing: {words}" in err
    code, out, err = run(capsys, "view", gt, "--frame", 0, "--dataroot", segment["tfrecord"].parent,
                         "-o", tmp_path / "w.png", "--json")
    assert code == 0 and json.loads(out)["frames"][0]["points"] > 0 and json.loads(out)["frames"][0]["missing"] == []


def test_a_dict_made_from_predictions_keeps_their_class_list(waymo_cyclists):
    import fpeval
    from fpeval.arrays import predictions_from_arrays, to_per_box

    gt, take = waymo_cyclists
    by_name = predictions_from_arrays(_per_box(gt, take) | {"name": np.asarray(gt.meta.class_names)[gt.label[take]]}, gt)
    model = ("VEHICLE", "PEDESTRIAN", "CYCLIST")  # as fpeval.infer --points leaves them: the model's own list
    by_name.boxes["label"] = _model_labels(gt, take).astype(np.int16)
    in_model_classes = by_name.with_meta(class_names=model)
    per_box = to_per_box(in_model_classes)
    assert per_box["classes"].tolist() == list(model) and per_box["label"].max() == 2
    result = fpeval.score(per_box, gt)
    assert result.metrics["metrics"]["CYCLIST"]["LEVEL_1"]["AP"] == pytest.approx(1.0)


def test_diff_counts_tensor_notes_past_three(capsys, tmp_path):
    rng = np.random.default_rng(3)
    taps = {f"t{i}": rng.normal(size=(2, 8, 6)).astype(np.float32) for i in range(6)}
    np.savez(tmp_path / "ref.npz", **taps)
    np.savez(tmp_path / "other.npz", **{k: v.transpose(0, 2, 1) for k, v in taps.items()})  # not a batch dimension
    code, _, err = run(capsys, "diff", tmp_path / "ref.npz", tmp_path / "other.npz")
    notes = [line for line in err.splitlines() if line.startswith("note:")]
    assert code == 3 and len(notes) == 4
    assert notes[-1] == "note: 3 more tensors with notes (all of them in --json)"


def test_conv_threads_stop_when_the_caller_gives_up(monkeypatch):
    # a Ctrl-C (here: an error) while the main thread waits must not leave the conv threads
    # running every block left: the process would wait for them at exit (54 s measured)
    import threading
    import time

    from fpeval.model import layers

    monkeypatch.setattr(layers, "CONV_THREADS", 2)
    done = []
    lock = threading.Lock()

    def make_worker():
        def work(i: int) -> None:
            if i == 0:
                raise KeyboardInterrupt
            time.sleep(0.002)
            with lock:
                done.append(i)
        return work

    with pytest.raises(KeyboardInterrupt):
        layers.run_blocks(2000, make_worker)
    time.sleep(0.5)
    assert len(done) < 50


def test_score_reads_the_nuscenes_dataroot_view_reads(capsys, nus):
    code, out_npz, _ = run(capsys, "score", nus["results"], nus["gt"], "--json")
    assert code == 0
    code, out_root, err = run(capsys, "score", nus["results"], nus["dataroot"], "--json")  # v1.0-mini: mini_val
    assert code == 0, err
    assert json.loads(out_root)["mean_ap"] == json.loads(out_npz)["mean_ap"]
    assert json.loads(out_root)["nd_score"] == json.loads(out_npz)["nd_score"]
