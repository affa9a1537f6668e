"""One CLI contract for every verb (docs/cli.md), the verbs enumerated from the typer app.

For every verb: ``--help`` at 80 columns is whole (no cut option names, no ``…``, no ``<bool>``);
``--json`` prints one parseable document; usage errors exit 2 with the usage line; a matrix of
wrong inputs (missing, empty, ``.npy``, text renamed ``.npz``, JSON, an Objects ``.bin``, a folder)
exits 1 with one line naming the wrong file, no traceback and no output file; outputs get the
permissions ``open()`` gives. A new verb fails ``test_every_verb_has_a_contract_case`` until it
is given a case below.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from fpeval import dataset
from fpeval.cli.app import build_command, iter_verbs
from tests.cli import run

ROOT = Path(__file__).resolve().parents[1]


# ---- inputs -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """Good inputs of every kind and the wrong-input matrix (``bad_*``)."""
    from fpeval.converters.waymo_objects import write_objects
    from fpeval.demo.model import demo_scene, seeded_weights
    from fpeval.model.config import load_config
    from fpeval.model.weights_npz import export_fused
    from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions
    from fpeval.synthetic_nuscenes import (
        NuScenesSpec,
        ResultsSpec,
        synthetic_results,
        write_dataroot,
        write_results,
    )

    d = tmp_path_factory.mktemp("inputs")
    spec = SceneSpec(frames=3, gt_per_frame=10, pred_per_frame=20, seed=3)
    gt = synthetic_ground_truth(spec)
    f = {"gt": d / "gt.npz", "pred": d / "pred.npz", "objects": d / "pred.bin"}
    dataset.save(gt, f["gt"])
    dataset.save(synthetic_predictions(gt, spec), f["pred"])
    write_objects(dataset.load(f["pred"]), f["objects"])

    from fpeval.converters.nuscenes_tables import convert_tables

    f["dataroot"] = d / "nuscenes"
    nspec = NuScenesSpec(version="v1.0-mini", scenes={"mini_val": 1, "mini_train": 1}, samples_per_scene=3,
                         annotations_per_sample=5, seed=1)
    write_dataroot(f["dataroot"], nspec)
    ngt = convert_tables(f["dataroot"], "v1.0-mini", "mini_val")
    f["nus_gt"], f["nus_results"], f["nus_pred"] = d / "nus_gt.npz", d / "nus_results.json", d / "nus_pred.npz"
    dataset.save(ngt, f["nus_gt"])
    write_results(f["nus_results"], synthetic_results(ngt, ResultsSpec(seed=1)))
    from fpeval.converters.nuscenes_results import read_results

    dataset.save(read_results(f["nus_results"], ngt), f["nus_pred"])
    from fpeval.tracking import run as run_tracker

    f["nus_tracks"] = d / "nus_tracks.npz"
    dataset.save(run_tracker(dataset.load(f["nus_pred"]), gt=ngt), f["nus_tracks"])
    import pickle

    f["det3d_pkl"], f["pcdet_pkl"] = d / "prediction.pkl", d / "result.pkl"
    f["det3d_pkl"].write_bytes(pickle.dumps({str(t): {"box3d_lidar": np.zeros((0, 9), np.float32), "scores": np.zeros(0, np.float32),
                                                     "label_preds": np.zeros(0, np.int64)} for t in ngt.frame_id}))
    f["pcdet_pkl"].write_bytes(pickle.dumps([{"name": np.array(["Vehicle"]), "score": np.array([0.5], np.float32),
                                              "boxes_lidar": np.array([[1, 2, 0, 4, 2, 1.5, 0.1]], np.float32),
                                              "frame_id": "x", "metadata": {"context_name": str(gt.frames["context_name"][0]),
                                                                            "timestamp_micros": int(gt.frames["timestamp_us"][0])}}]))

    from fpeval.converters.kitti_labels import read_kitti
    from fpeval.converters.kitti_results import read_results as read_kitti_results
    from tests.kitti_cases import make_case
    from tests.kitti_files import rounded, write_results_folder, write_root

    kgt, kdt = make_case(4, frames=3, gt_per_frame=5, fp_per_frame=2)
    write_root(d / "kitti", rounded(kgt))
    f["kitti_root"], f["kitti_results"] = d / "kitti" / "training", d / "kitti_results"
    write_results_folder(f["kitti_results"], rounded(kdt))
    f["kitti_gt"], f["kitti_pred"] = d / "kitti_gt.npz", d / "kitti_pred.npz"
    kgt_ds = read_kitti(f["kitti_root"])
    dataset.save(kgt_ds, f["kitti_gt"])
    dataset.save(read_kitti_results(f["kitti_results"], kgt_ds), f["kitti_pred"])

    from tests.pickle_writers import mmdet3d_results

    f["mmdet3d_pkl"], f["infos_pkl"] = d / "results.pkl", d / "infos.pkl"
    f["mmdet3d_pkl"].write_bytes(mmdet3d_results([{"tensor": np.zeros((0, 9), np.float32), "scores": np.zeros(0), "labels": np.zeros(0),
                                                   "sample_idx": i, "lidar_path": str(ngt.frames["lidar_path"][i])}
                                                  for i in range(ngt.num_frames)]))
    f["infos_pkl"].write_bytes(pickle.dumps([{"lidar_path": f"data/nuScenes/{ngt.frames['lidar_path'][i]}", "token": str(t), "sweeps": [],
                                              "ref_from_car": np.eye(4), "car_from_global": np.eye(4), "timestamp": 1.5 + i,
                                              "gt_boxes": np.zeros((0, 9)), "gt_names": np.zeros(0, "<U3")}
                                             for i, t in enumerate(ngt.frame_id)]))

    cfg = load_config("tiny")
    f["model"] = d / "model.npz"
    export_fused(f["model"], seeded_weights(cfg), cfg)
    points, _, _ = demo_scene(cfg, n_objects=2)
    f["points"] = d / "scan.npy"
    np.save(f["points"], points[::8])

    bad = d / "bad"
    bad.mkdir()
    f["bad_missing"] = bad / "missing.npz"
    (bad / "empty.npz").write_bytes(b"")
    f["bad_empty"] = bad / "empty.npz"
    np.save(bad / "array.npy", np.arange(10.0))
    f["bad_npy"] = bad / "array.npy"
    (bad / "text.npz").write_text("frame_id,x,y\n0,1,2\n")
    f["bad_text_npz"] = bad / "text.npz"
    (bad / "doc.json").write_text('{"hello": [1, 2, 3]}\n')
    f["bad_json"] = bad / "doc.json"
    f["bad_objects_bin"] = bad / "objects.bin"
    f["bad_objects_bin"].write_bytes(f["objects"].read_bytes())
    (bad / "folder").mkdir()
    f["bad_folder"] = bad / "folder"
    return f


BAD_KINDS = ("missing", "empty", "npy", "text_npz", "json", "objects_bin", "folder")


@dataclass
class Case:
    """How a verb is run: ``ok`` a valid command line (``{out}`` = the output file, names of
    :func:`files` in braces); ``slots`` command lines with ``{bad}`` where a wrong input goes,
    each with the wrong kinds that are valid there (skipped)."""

    ok: list[str]
    out_suffix: str = ".npz"
    slots: list[tuple[list[str], tuple[str, ...]]] = field(default_factory=list)
    usage: list[list[str]] = field(default_factory=list)
    xfail_json: bool = False


CASES: dict[tuple[str, ...], Case] = {
    ("demo",): Case(ok=["demo", "--workdir", "{outdir}", "--json"], usage=[["demo", "--workdir", "{gt}"]]),
    ("inspect",): Case(ok=["inspect", "{gt}", "--json"],
                       slots=[(["inspect", "{bad}"], ("npy", "objects_bin"))]),
    ("merge",): Case(ok=["merge", "{pred}", "-o", "{out}", "--json"],
                     slots=[(["merge", "{bad}", "-o", "{out}"], ()),
                            (["merge", "{pred}", "{bad}", "-o", "{out}"], ())]),
    ("score",): Case(ok=["score", "{pred}", "{gt}", "--json", "-q"],
                     slots=[(["score", "{bad}", "{gt}"], ("objects_bin",)),
                            (["score", "{pred}", "{bad}"], ())],
                     usage=[["score", "{nus_results}", "{nus_gt}", "--breakdown", "range"]]),
    ("infer",): Case(ok=["infer", "--numpy", "--weights", "{model}", "--points", "{points}", "-o", "{out}", "--json"],
                     slots=[(["infer", "--weights", "{bad}", "--points", "{points}", "-o", "{out}"], ()),
                            (["infer", "--weights", "{model}", "--points", "{bad}", "-o", "{out}"], ("objects_bin",)),
                            (["infer", "--weights", "{model}", "--dataset", "{bad}", "--dataroot", "{dataroot}", "-o", "{out}"], ())],
                     usage=[["infer", "--weights", "{model}", "-o", "{out}"],
                            ["infer", "--weights", "{model}", "--points", "{points}", "--dataset", "{nus_gt}", "-o", "{out}"],
                            ["infer", "--weights", "{model}", "--dataset", "{nus_gt}", "-o", "{out}"],
                            ["infer", "--weights", "{model}", "--points", "{points}", "--shard", "2of3", "-o", "{out}"],
                            ["infer", "--weights", "{model}", "--points", "{points}", "--conv-algo", "fft", "-o", "{out}"]]),
    ("view",): Case(ok=["view", "{gt}", "{pred}", "--frame", "0", "-o", "{out}", "--json"], out_suffix=".png",
                    slots=[(["view", "{bad}", "{pred}", "--frame", "0", "-o", "{out}"], ()),
                           (["view", "{gt}", "{bad}", "--frame", "0", "-o", "{out}"], ("objects_bin",)),
                           (["view", "{gt}", "{pred}", "--frame", "0", "--points", "{bad}", "-o", "{out}"], ("npy",))],
                    usage=[["view", "{gt}", "{pred}", "-o", "{out}"],
                           ["view", "{gt}", "--frame", "0", "--frames", "2", "-o", "{out}"],
                           ["view", "{gt}", "{pred}", "--frame", "0"],
                           ["view", "{gt}", "--frames", "2", "--points", "{points}", "-o", "{out}"]]),
    ("report",): Case(ok=["report", "{pred}", "{gt}", "--frames", "2", "-o", "{out}", "--json"], out_suffix=".html",
                      slots=[(["report", "{bad}", "{gt}", "-o", "{out}"], ("objects_bin",)),
                             (["report", "{pred}", "{bad}", "-o", "{out}"], ())]),
    ("diff",): Case(ok=["diff", "{pred}", "{pred}", "--json"],
                    slots=[(["diff", "{bad}", "{pred}"], ("objects_bin",)),
                           (["diff", "{pred}", "{bad}"], ("objects_bin",))],
                    usage=[["diff", "{pred}", "{pred}", "--tol", "-1"]]),
    ("export-onnx",): Case(ok=["export-onnx", "{model}", "-o", "{out}", "--json"], out_suffix=".onnx",
                           slots=[(["export-onnx", "{bad}", "-o", "{out}"], ())],
                           usage=[["export-onnx", "{model}", "-o", "{out}", "--opset", "5"]]),
    ("warmup",): Case(ok=["warmup", "-g", "iou", "--json"], usage=[["warmup", "-g", "nope"]]),
    ("export-weights",): Case(ok=["export-weights", "{model}", "--config", "tiny", "-o", "{out}", "--json"],
                              slots=[(["export-weights", "{bad}", "--config", "tiny", "-o", "{out}"], ())]),
    ("convert", "waymo"): Case(ok=["convert", "waymo", "{objects}", "-o", "{out}", "--json"],
                               slots=[(["convert", "waymo", "{bad}", "-o", "{out}"], ("objects_bin",))],
                               usage=[["convert", "waymo", "{objects}"]]),
    ("convert", "nuscenes"): Case(ok=["convert", "nuscenes", "{dataroot}", "--version", "v1.0-mini", "--split", "mini_val", "-o", "{out}", "--json"],
                                  slots=[(["convert", "nuscenes", "{bad}", "--version", "v1.0-mini", "--split", "mini_val", "-o", "{out}"], ())]),
    ("convert", "nuscenes-results"): Case(ok=["convert", "nuscenes-results", "{nus_results}", "--gt", "{nus_gt}", "-o", "{out}", "--json"],
                                          slots=[(["convert", "nuscenes-results", "{bad}", "--gt", "{nus_gt}", "-o", "{out}"], ()),
                                                 (["convert", "nuscenes-results", "{nus_results}", "--gt", "{bad}", "-o", "{out}"], ())]),
    ("convert", "det3d"): Case(ok=["convert", "det3d", "{det3d_pkl}", "--gt", "{nus_gt}", "-o", "{out}", "--json"],
                               slots=[(["convert", "det3d", "{bad}", "--gt", "{nus_gt}", "-o", "{out}"], ()),
                                      (["convert", "det3d", "{det3d_pkl}", "--gt", "{bad}", "-o", "{out}"], ())]),
    ("convert", "openpcdet"): Case(ok=["convert", "openpcdet", "{pcdet_pkl}", "--gt", "{gt}", "-o", "{out}", "--json"],
                                   slots=[(["convert", "openpcdet", "{bad}", "--gt", "{gt}", "-o", "{out}"], ()),
                                          (["convert", "openpcdet", "{pcdet_pkl}", "--gt", "{bad}", "-o", "{out}"], ())]),
    ("convert", "kitti"): Case(ok=["convert", "kitti", "{kitti_root}", "-o", "{out}", "--json"],
                               slots=[(["convert", "kitti", "{bad}", "-o", "{out}"], ())],
                               usage=[["convert", "kitti", "{kitti_root}"]]),
    ("convert", "kitti-results"): Case(ok=["convert", "kitti-results", "{kitti_results}", "--gt", "{kitti_gt}", "-o", "{out}", "--json"],
                                       slots=[(["convert", "kitti-results", "{bad}", "--gt", "{kitti_gt}", "-o", "{out}"], ()),
                                              (["convert", "kitti-results", "{kitti_results}", "--gt", "{bad}", "-o", "{out}"], ())]),
    ("export", "kitti"): Case(ok=["export", "kitti", "{kitti_pred}", "-o", "{out}", "--json"], out_suffix="",
                              slots=[(["export", "kitti", "{bad}", "-o", "{out}"], ()),
                                     (["export", "kitti", "{nus_pred}", "-o", "{out}"], ())],
                              usage=[["export", "kitti", "{kitti_pred}"]]),

    ("convert", "mmdet3d"): Case(ok=["convert", "mmdet3d", "{mmdet3d_pkl}", "--gt", "{nus_gt}", "-o", "{out}", "--json"],
                                 slots=[(["convert", "mmdet3d", "{bad}", "--gt", "{nus_gt}", "-o", "{out}"], ()),
                                        (["convert", "mmdet3d", "{mmdet3d_pkl}", "--gt", "{bad}", "-o", "{out}"], ())],
                                 usage=[["convert", "mmdet3d", "{mmdet3d_pkl}", "--gt", "{nus_gt}", "-o", "{out}", "--box-convention", "2.x"]]),
    ("convert", "infos"): Case(ok=["convert", "infos", "{infos_pkl}", "-o", "{out}", "--json"],
                               slots=[(["convert", "infos", "{bad}", "-o", "{out}"], ())],
                               usage=[["convert", "infos", "{infos_pkl}"]]),
    ("export", "waymo"): Case(ok=["export", "waymo", "{pred}", "-o", "{out}", "--json"], out_suffix=".bin",
                              slots=[(["export", "waymo", "{bad}", "-o", "{out}"], ()),
                                     (["export", "waymo", "{nus_pred}", "-o", "{out}"], ())],
                              usage=[["export", "waymo", "{pred}"]]),
    # nuScenes detections as the ok case; the Waymo slots (an Objects .bin is valid Waymo input) and usage too
    ("track",): Case(ok=["track", "{nus_pred}", "--gt", "{nus_gt}", "-o", "{out}", "--json"],
                     slots=[(["track", "{bad}", "--gt", "{nus_gt}", "-o", "{out}"], ("objects_bin",)),
                            (["track", "{nus_pred}", "--gt", "{bad}", "-o", "{out}"], ()),
                            (["track", "{bad}", "-o", "{out}"], ("objects_bin",)),
                            (["track", "{pred}", "--gt", "{bad}", "-o", "{out}"], ("objects_bin",))],
                     usage=[["track", "{pred}", "-o", "{out}", "--max-dist", "TRUCK"]]),
    ("export", "nuscenes-tracking"): Case(
        ok=["export", "nuscenes-tracking", "{nus_tracks}", "--gt", "{nus_gt}", "-o", "{out}", "--json"], out_suffix=".json",
        slots=[(["export", "nuscenes-tracking", "{bad}", "-o", "{out}"], ()),
               (["export", "nuscenes-tracking", "{nus_tracks}", "--gt", "{bad}", "-o", "{out}"], ()),
               (["export", "nuscenes-tracking", "{nus_pred}", "-o", "{out}"], ())]),
    ("export", "nuscenes"): Case(ok=["export", "nuscenes", "{nus_pred}", "--gt", "{nus_gt}", "-o", "{out}", "--json"], out_suffix=".json",
                                 slots=[(["export", "nuscenes", "{bad}", "-o", "{out}"], ()),
                                        (["export", "nuscenes", "{nus_pred}", "--gt", "{bad}", "-o", "{out}"], ())]),
}

VERBS = iter_verbs()


def _fill(words: list[str], files: dict[str, Path], **extra: Path) -> list[str]:
    names = {k: str(v) for k, v in files.items()} | {k: str(v) for k, v in extra.items()}
    return [w.format(**names) if "{" in w else w for w in words]


def _find(verb: tuple[str, ...]):
    cmd = build_command()
    for word in verb:
        cmd = cmd.commands[word]
    return cmd


# ---- structure --------------------------------------------------------------------------------
def test_every_verb_has_a_contract_case():
    assert set(VERBS) == set(CASES), "give each new verb a Case in tests/test_cli_contract.py"


def test_cli_package_exposes_its_entry_points_only_and_has_no_import_cycle():
    import fpeval.cli

    assert fpeval.cli.__all__ == ["entry", "main"]  # the console script's, and the in-process one
    # the app module imports no command module; a fresh interpreter imports each command module alone
    code = ("import importlib, sys; import fpeval.cli.app as a; "
            "assert not [m for m in sys.modules if m.startswith('fpeval.cli.') and m.split('.')[-1] in a.COMMAND_MODULES]; "
            "[importlib.import_module('fpeval.cli.' + m) for m in a.COMMAND_MODULES]")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))


def test_version(capsys):
    import fpeval

    code, out, _ = run(capsys, "--version")
    assert code == 0 and out.strip() == f"fpeval {fpeval.__version__}"


# ---- help ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("verb", [(), *sorted({v[:1] for v in VERBS if len(v) > 1}), *VERBS], ids=lambda v: " ".join(v) or "fpeval")
def test_help_is_whole_at_80_columns(capsys, monkeypatch, verb):
    monkeypatch.setenv("COLUMNS", "80")
    code, out, err = run(capsys, *verb, "--help")
    assert code == 0, err
    assert "…" not in out and "<bool>" not in out
    assert max(len(line) for line in out.splitlines()) <= 80
    cmd = _find(verb)
    for param in cmd.params:
        if getattr(param, "hidden", False):
            continue
        for name in [*param.opts, *param.secondary_opts]:
            if name.startswith("-"):
                assert name in out, f"option {name} missing from the help of {' '.join(verb)}"
    for sub in getattr(cmd, "commands", {}):
        assert sub in out


# ---- --json -------------------------------------------------------------------------------------
@pytest.mark.parametrize("verb", sorted(CASES), ids=" ".join)
def test_json_parses_and_outputs_get_open_permissions(capsys, files, tmp_path, verb):
    case = CASES[verb]
    out_path = tmp_path / f"out{case.out_suffix}"
    old = os.umask(0o022)
    try:
        code, out, err = run(capsys, *_fill(case.ok, files, out=out_path, outdir=tmp_path / "demo"))
    finally:
        os.umask(old)
    assert code == 0, err
    doc = json.loads(out)
    assert isinstance(doc, (dict, list))
    if "{out}" in case.ok:
        assert out_path.exists()
        assert out_path.stat().st_mode & 0o777 == (0o755 if out_path.is_dir() else 0o644)
        assert doc.get("output", doc.get("files", [{}])[0].get("path")) == str(out_path)


# ---- usage errors ---------------------------------------------------------------------------------
@pytest.mark.parametrize("verb", sorted(CASES), ids=" ".join)
def test_unknown_option_and_missing_argument_exit_2(capsys, verb):
    code, _, err = run(capsys, *verb, "--no-such-option")
    assert code == 2 and "Usage:" in err and "Traceback" not in err
    if any(p.required for p in _find(verb).params):
        code, _, err = run(capsys, *verb)
        assert code == 2 and "Usage:" in err, err


USAGE = [(verb, i) for verb, case in sorted(CASES.items()) for i in range(len(case.usage))]


@pytest.mark.parametrize("verb,i", USAGE, ids=[f"{' '.join(v)}-{i}" for v, i in USAGE])
def test_usage_errors_exit_2(capsys, files, tmp_path, verb, i):
    out_path = tmp_path / "out.npz"
    code, out, err = run(capsys, *_fill(CASES[verb].usage[i], files, out=out_path))
    assert code == 2, err
    assert "Usage:" in err and "Traceback" not in err
    assert not out_path.exists()


# ---- wrong inputs ---------------------------------------------------------------------------------
def _matrix():
    for verb, case in sorted(CASES.items()):
        for s, (words, valid) in enumerate(case.slots):
            kinds = BAD_KINDS if "{bad}" in words else ("wrong_dataset",)
            for kind in kinds:
                if kind in valid:
                    continue
                yield pytest.param(verb, s, kind, id=f"{' '.join(verb)}-{s}-{kind}")


@pytest.mark.parametrize("verb,slot,kind", list(_matrix()))
def test_wrong_input_is_one_line_naming_the_file(capsys, files, tmp_path, verb, slot, kind):
    case = CASES[verb]
    words = case.slots[slot][0]
    out_path = tmp_path / f"out{case.out_suffix}"
    bad = files.get(f"bad_{kind}", files["nus_pred"])
    code, out, err = run(capsys, *_fill(words, files, out=out_path, bad=bad))
    assert code == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fpeval: error: "), err
    assert f"fpeval: error: {bad}" in lines[0], f"the error does not start by naming {bad}: {lines[0]}"
    assert "Traceback" not in err and out == ""
    assert not out_path.exists() and not list(tmp_path.iterdir()), "output (or a temporary) left behind"


# ---- the demo keeps what it tells the user to use ------------------------------------------------------
@pytest.mark.slow  # full tier: docs/testing.md
def test_demo_files_and_printed_commands_work(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, out, err = run(capsys, "demo", "--json")
    assert code == 0, err
    assert "fpeval-demo" in err.splitlines()[0]  # the default folder is said first
    doc = json.loads(out)
    assert doc["workdir"] == "fpeval-demo"
    paths = [p for s in doc["sections"] for p in s["files"].values()]
    assert paths and all(Path(p).exists() for p in paths)
    commands = [c for s in doc["sections"] for c in s["commands"]]
    assert any(c.startswith("fpeval score ") for c in commands)
    for command in commands:
        assert f"try: {command}" in err  # printed as the user sees it, on one line
        if command.startswith("fpeval score "):
            words = shlex.split(command)
            code, out, err2 = run(capsys, *words[1:], "--json", "-q")
            assert code == 0, err2
            assert json.loads(out)
    # and from a shell, the way the user runs it
    score = next(c for c in commands if c.startswith("fpeval score "))
    proc = subprocess.run([sys.executable, "-m", "fpeval", *shlex.split(score)[1:], "-q"], cwd=tmp_path,
                          capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.returncode == 0, proc.stderr


def test_verb_modules_table_matches_the_registered_verbs():
    """``fpeval VERB`` imports only VERB's module (app.VERB_MODULES): each listed verb must be
    registered by exactly that module, so a verb moved to another module fails here."""
    import fpeval.cli.app as a

    a.load_commands()
    owner = {(info.name or info.callback.__name__).replace("_", "-"): info.callback.__module__.rsplit(".", 1)[-1]
             for info in a.app.registered_commands}
    for verb, module in a.VERB_MODULES.items():
        assert owner.get(verb) == module, (verb, module, owner.get(verb))
    groups = {g.name for g in a.app.registered_groups}
    assert not groups & set(a.VERB_MODULES)  # 'convert' / 'export' always load every module


def test_one_verb_imports_only_its_module_and_no_pydantic(tmp_path):
    # A fresh process is the point: what `fpeval score` imports on its way to a result.
    from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions

    spec = SceneSpec(frames=1, gt_per_frame=5, pred_per_frame=8, seed=1)
    gt = synthetic_ground_truth(spec)
    dataset.save(gt, tmp_path / "gt.npz")
    dataset.save(synthetic_predictions(gt, spec), tmp_path / "pred.npz")
    code = ("import sys; sys.argv = ['fpeval', 'score', sys.argv[1], sys.argv[2], '--json', '-q']\n"
            "from fpeval.cli import main\n"
            "try:\n    main()\nexcept SystemExit as exc:\n    assert not exc.code, exc.code\n"
            "print(sorted(m for m in sys.modules if m.startswith('fpeval.cli.') or m.split('.')[0] == 'pydantic'))")
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path / "pred.npz"), str(tmp_path / "gt.npz")],
                          cwd=ROOT, capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.returncode == 0, proc.stderr
    loaded = json.loads(proc.stdout.strip().splitlines()[-1].replace("'", '"'))
    assert loaded == ["fpeval.cli.app", "fpeval.cli.coerce", "fpeval.cli.common", "fpeval.cli.score", "fpeval.cli.warmup"]


@pytest.mark.parametrize("annotation", [int, float])
def test_plain_numbers_convert_as_typer_does(annotation):
    """fpeval.cli.coerce takes only the spellings it is sure of; for those its number equals
    typer's (pydantic's); every other spelling goes to typer itself."""
    from typer._coercion import build_runtime_param

    from fpeval.cli.coerce import _MISS, _leaf

    words = ["0", "7", "-3", "12345678901234567890", "1.5", "-0.25", "3e2", "1E-3", "2.5e+10", "007", "+1", "1_000",
             " 4", "4 ", "", "x", "1.", ".5", "nan", "inf", "1e400", "0x10", "١٢"]
    cmd = build_command()
    param = next(p for p in cmd.commands["warmup"].params if p.name == "jobs")  # an int option
    desc = param.type_descriptor
    for word in words:
        ours = _leaf(word, annotation, desc.parameter_info, param, None)
        if ours is _MISS:
            continue
        # typer's descriptor with only the annotation changed (its other fields differ by typer version)
        changes = {f.name: annotation for f in dataclasses.fields(desc) if f.name in ('annotation', 'validation_annotation')}
        typed = dataclasses.replace(desc, **changes)
        theirs = build_runtime_param(typed).coerce(word, param=param, ctx=None)
        assert type(ours) is type(theirs) and ours == theirs, (word, ours, theirs)


def test_an_error_raised_while_handling_ctrl_c_is_the_interrupt(monkeypatch, capsys):
    from fpeval import cli
    from fpeval.cli import app

    def command_whose_cleanup_fails(args):
        def run(**kwargs):
            try:
                raise KeyboardInterrupt
            finally:
                raise ValueError("Can't close the ZIP file while there is an open writing handle on it")
        return run

    monkeypatch.setattr(app, "build_command", command_whose_cleanup_fails)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["score", "a", "b"])
    assert exit_info.value.code == 130
    assert capsys.readouterr().err == "fpeval: error: interrupted\n"  # as a plain Ctrl-C

    def command_with_a_plain_bug(args):
        def run(**kwargs):
            raise ValueError("a bug")
        return run

    monkeypatch.setattr(app, "build_command", command_with_a_plain_bug)
    with pytest.raises(ValueError, match="a bug"):  # not taken for an interrupt
        cli.main(["score", "a", "b"])


def test_console_entry_asks_numpy_for_small_pages_unless_the_environment_says(tmp_path):
    # the first touch of transparent huge pages costs several times that of small pages on the
    # virtual machines measured, and idle OpenBLAS threads spin; the console script sets both
    # before NumPy is imported, unless the user's environment does
    script = tmp_path / "run.py"
    script.write_text(
        "import sys\n"
        "from fpeval import cli\n"
        "assert 'numpy' not in sys.modules\n"
        "def show():\n"
        "    import os, numpy\n"
        "    import gc\n"
        "    assert gc.get_threshold()[0] == 20000, gc.get_threshold()  # fewer collections of numba's objects\n"
        "    print(numpy._core.multiarray._get_madvise_hugepage(), os.environ['OPENBLAS_THREAD_TIMEOUT'])\n"
        "cli.main = show\n"
        "cli.entry()\n")
    env = {k: v for k, v in os.environ.items() if k not in ("NUMPY_MADVISE_HUGEPAGE", "OPENBLAS_THREAD_TIMEOUT")}
    env |= {"PYTHONPATH": str(ROOT)}
    for extra, want in [({}, "False 4"), ({"NUMPY_MADVISE_HUGEPAGE": "1", "OPENBLAS_THREAD_TIMEOUT": "28"}, "True 28")]:
        proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env | extra, timeout=60)
        assert proc.returncode == 0, proc.stderr
        assert proc.stdout.strip() == want, extra


def test_console_entry_exits_promptly_with_the_exit_handlers_run_and_output_flushed(tmp_path):
    # entry() ends with os._exit after the command: the exit handlers must still run, non-daemon
    # threads be waited for, buffered output reach a file, and sys.exit's codes keep their meaning
    script = tmp_path / "run.py"
    script.write_text(
        "import atexit, sys, threading, time\n"
        "from fpeval import cli\n"
        "mode, marker = sys.argv.pop(1), sys.argv.pop(1)\n"
        "atexit.register(lambda: open(marker, 'w').write('atexit ran'))\n"
        "def late():\n"
        "    time.sleep(0.3)\n"
        "    print('thread done')\n"
        "threading.Thread(target=late).start()\n"
        "from concurrent.futures import ThreadPoolExecutor\n"
        "pool = ThreadPoolExecutor(2)  # never shut down: its idle workers must not hold the exit\n"
        "pool.submit(time.sleep, 0.01).result()\n"
        "if mode == 'message':\n"
        "    cli.main = lambda: sys.exit('fpeval: stopped')\n"
        "elif mode == 'big':\n"
        "    cli.main = lambda: print('x' * 200000)\n"
        "cli.entry()\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    marker = tmp_path / "marker.txt"
    for mode, argv, code in [("cli", ["--version"], 0), ("cli", ["score"], 2), ("message", [], 1), ("big", [], 0)]:
        marker.unlink(missing_ok=True)
        out = tmp_path / "out.txt"
        with out.open("w") as fh:
            proc = subprocess.run([sys.executable, str(script), mode, str(marker), *argv], stdout=fh,
                                  stderr=subprocess.PIPE, text=True, env=env, timeout=60)
        assert proc.returncode == code, (mode, argv, proc.stderr)
        assert marker.read_text() == "atexit ran"
        lines = out.read_text().splitlines()
        assert "thread done" in lines, (mode, lines[-3:])  # the thread was waited for (it may finish first)
        if mode == "big":
            assert "x" * 200000 in lines
        if mode == "message":
            assert proc.stderr == "fpeval: stopped\n"
        if argv == ["--version"]:
            assert any(line.startswith("fpeval ") for line in lines)
