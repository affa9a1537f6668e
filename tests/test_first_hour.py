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
    from fpeval.demo.pictures import step_pictures
    from fpeval.cli.demo import _render
    from fpeval.cli.common import stderr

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
    from fpeval.synthetic_nuscenes import NuScenesSpec, ResultsSpec, synthetic_results, write_dataroot, write_results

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
