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
