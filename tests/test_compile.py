"""First run: ``fpeval warmup``, the compile notice (terminal only), lazy imports, thread-count independence."""

from __future__ import annotations

import json
import os
import pty
import select
import subprocess
import sys

import numpy as np
import pytest

from fpeval import dataset
from tests.nuscenes_helpers import copy_as_prediction, random_scene
from tests.waymo_cases import crowd, duplicates

CLI = "import sys; from fpeval.cli import main; sys.argv[0] = 'fpeval'; main()"
NOTICE = "compiling numba kernels (first run only"


def _env(cache) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["FPEVAL_CACHE_DIR"] = str(cache)
    return env


def _run(args, cache, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", CLI, *map(str, args)], env=_env(cache), capture_output=True,
                          text=True, timeout=600, **kw)


def _run_stderr_on_terminal(args, cache) -> tuple[int, str]:
    """Run with stderr on a pseudo-terminal (stdout a pipe); returns (exit code, stderr text)."""
    master, slave = pty.openpty()
    env = _env(cache)
    env.update(COLUMNS="120", TERM="xterm")
    proc = subprocess.Popen([sys.executable, "-c", CLI, *map(str, args)], env=env, stdout=subprocess.PIPE,
                            stderr=slave, stdin=subprocess.DEVNULL)
    os.close(slave)
    chunks = []
    while True:
        ready, _, _ = select.select([master], [], [], 1.0)
        if ready:
            try:
                data = os.read(master, 65536)
            except OSError:  # the child closed its end
                break
            if not data:
                break
            chunks.append(data)
        elif proc.poll() is not None:
            break
    proc.wait(timeout=600)
    proc.stdout.close()
    os.close(master)
    return proc.returncode, b"".join(chunks).decode("utf-8", "replace")


@pytest.fixture(scope="module")
def nusc_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("nusc")
    gt = random_scene(n_samples=4, per_sample=10, seed=3)
    dataset.save(gt, folder / "gt.npz")
    dataset.save(copy_as_prediction(gt), folder / "pred.npz")
    return folder / "pred.npz", folder / "gt.npz"


def test_warmup_json_summary_and_second_run_loads_from_cache(tmp_path):
    cache = tmp_path / "cache"
    proc = _run(["warmup", "--group", "nuscenes", "--group", "tfrecord", "--json"], cache)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["cache_dir"] == str(cache / "numba")
    assert [g["group"] for g in doc["groups"]] == ["nuscenes", "tfrecord"]
    assert doc["kernels"] >= 2 and doc["compiled"] >= 2 and doc["seconds"] > 0
    assert any((cache / "numba").rglob("*.nbi"))
    again = json.loads(_run(["warmup", "-g", "nuscenes", "-g", "tfrecord", "--json"], cache).stdout)
    assert again["compiled"] == 0 and again["kernels"] == doc["kernels"]


def test_warmup_rejects_an_unknown_group(tmp_path):
    proc = _run(["warmup", "--group", "nope"], tmp_path)
    assert proc.returncode == 2 and "Usage:" in proc.stderr and "nope" in proc.stderr  # a usage error


def test_compile_notice_only_on_a_terminal(tmp_path, nusc_files):
    pred, gt = nusc_files
    # A pipe: results only, no notice (a cold cache all the same).
    piped = _run(["score", pred, gt], tmp_path / "cold-pipe")
    assert piped.returncode == 0, piped.stderr
    assert NOTICE not in piped.stderr
    # A terminal, cold cache: the notice, once.
    code, text = _run_stderr_on_terminal(["score", pred, gt], tmp_path / "cold-tty")
    assert code == 0, text
    assert NOTICE in text
    # Warm now: no notice.
    code, text = _run_stderr_on_terminal(["score", pred, gt], tmp_path / "cold-tty")
    assert code == 0, text
    assert NOTICE not in text
    # --quiet: nothing on a cold cache either.
    code, text = _run_stderr_on_terminal(["score", pred, gt, "--quiet"], tmp_path / "cold-quiet")
    assert code == 0 and NOTICE not in text


def test_cold_detection_follows_the_cache_folder(tmp_path, monkeypatch):
    from fpeval import warmup

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "numba"))
    assert not warmup.is_warm("tfrecord") and warmup.cold_seconds(["tfrecord"]) > 0
    calls = []
    warmup.prepare(["tfrecord"], calls.append)
    assert len(calls) == 1 and warmup.is_warm("tfrecord") and warmup.cold_seconds(["tfrecord"]) == 0.0
    assert warmup.prepare(["tfrecord"], calls.append) == 0.0 and len(calls) == 1


def test_help_and_warm_module_import_no_numba(tmp_path):
    code = (
        "import sys; sys.argv = ['fpeval', '--help']\n"
        "import fpeval.warmup\n"
        "from fpeval.cli import main\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        "print('numba' in sys.modules, 'fpeval.demo' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], env=_env(tmp_path), capture_output=True, text=True, timeout=120)
    assert out.stdout.strip().splitlines()[-1] == "False False", out.stderr


@pytest.mark.parametrize("workers", [1, 2, 7])
def test_frame_kernels_do_not_depend_on_the_thread_count(workers):
    """The frame kernels run on threads over blocks of frames: results identical for any count."""
    from fpeval.metrics.waymo import evaluate
    from fpeval.metrics.waymo.measurements import candidate_pairs

    for gt, pred in (crowd(8, frames=9, n_gt=30, n_pred=90), duplicates(9)):
        args = (pred.boxes7(), pred.label.astype(np.int64), pred.frame_offsets,
                gt.boxes7(), gt.label.astype(np.int64), gt.frame_offsets)
        ref = candidate_pairs(*args, workers=1)
        got = candidate_pairs(*args, workers=workers)
        np.testing.assert_array_equal(ref[0], got[0])
        np.testing.assert_array_equal(ref[1], got[1])
        a = evaluate(gt, pred, breakdown="range", workers=1)
        b = evaluate(gt, pred, breakdown="range", workers=workers)
        for x, y in zip(a.entries, b.entries, strict=True):
            assert (x.ap, x.aph) == (y.ap, y.aph)
            for key in ("tp", "fp", "fn", "precision", "recall", "precision_ha"):
                np.testing.assert_array_equal(getattr(x, key), getattr(y, key))


def test_single_specialisation_helpers_match_numpy():
    """The helpers that replaced np.argsort / np.unique / np.searchsorted in the Waymo kernels."""
    from fpeval.metrics.waymo.measurements import (
        _argsort_stable,
        _first_ge_float,
        _first_ge_int,
        _sorted_unique,
    )

    rng = np.random.default_rng(4)
    for n in (0, 1, 7, 300):
        x = rng.integers(-5, 40, n)
        np.testing.assert_array_equal(_sorted_unique(x), np.unique(x))
        key = rng.choice([0.5, 1.0, np.nan, -2.0, 3.25], n)
        np.testing.assert_array_equal(_argsort_stable(key), np.argsort(key, kind="mergesort"))
        s = np.sort(key)
        si = np.sort(x)
        for v in (-3.0, 0.5, 1.0, 2.0, 5.0, np.nan):
            for lo, hi in ((0, n), (n // 3, n - n // 4)):
                hi = max(lo, hi)
                assert _first_ge_float(s, lo, hi, v) == lo + np.searchsorted(s[lo:hi], v)
        for v in (-9, 0, 3, 50):
            assert _first_ge_int(si, np.int64(v)) == np.searchsorted(si, v)


def test_every_name_the_warm_functions_import_exists():
    # The warm functions import kernels inside their bodies; a renamed kernel must fail here,
    # not only when `fpeval warmup` runs (the first-run notice path skips failures). They live
    # with their kernel groups: fpeval.warmup (model, iou) and each protocol's module.
    import ast
    import importlib
    import inspect

    import fpeval.warmup as w

    checked = 0
    for group in w.groups().values():
        for target in group.warm:
            module_name, _, function = target.partition(":")
            module = importlib.import_module(module_name)
            assert callable(getattr(module, function, None)), f"{group.name}: no warm function {target}"
            tree = ast.parse(inspect.getsource(getattr(module, function)))
            for node in ast.walk(tree):
                if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("fpeval"):
                    imported = importlib.import_module(node.module)
                    for alias in node.names:
                        assert hasattr(imported, alias.name) or importlib.util.find_spec(f"{node.module}.{alias.name}"), \
                            f"{target} imports {alias.name} from {node.module}, which has no such name"
                        checked += 1
    assert checked > 10
