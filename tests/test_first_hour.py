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
