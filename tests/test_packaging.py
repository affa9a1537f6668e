"""Packaging: one top-level name in site-packages, every package folder listed, no cache in the tree."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"fpeval": ROOT / "fpeval", "fpeval.converters": ROOT / "converters", "fpeval.metrics": ROOT / "metrics"}


DATA_PACKAGES = {"fpeval.model.configs", "fpeval.metrics.configs"}  # folders of data files only


def _packages_on_disk() -> set[str]:
    found = set()
    for name, folder in FOLDERS.items():
        for init in folder.rglob("__init__.py"):
            rel = init.parent.relative_to(folder)
            found.add(".".join([name, *rel.parts]))
    return found | DATA_PACKAGES


def test_pyproject_lists_every_package_folder():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert set(setuptools["packages"]) == _packages_on_disk()
    assert setuptools["package-dir"] == {"fpeval": "fpeval", "fpeval.converters": "converters", "fpeval.metrics": "metrics"}


@pytest.mark.slow
def test_wheel_has_only_fpeval_at_the_top(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path), str(ROOT)],
        check=True, capture_output=True,
    )
    (wheel,) = tmp_path.glob("fpeval-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"fpeval"}
    for data in ("fpeval/metrics/configs/waymo_detection.json", "fpeval/metrics/configs/detection_cvpr_2019.json",
                 "fpeval/converters/nuscenes_splits.json", "fpeval/model/configs/tiny.yaml"):
        assert data in names
    assert not any(n.endswith((".nbi", ".nbc", ".pyc")) for n in names)


def test_numba_cache_goes_to_the_user_cache_folder(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["FPEVAL_CACHE_DIR"] = str(tmp_path / "cache")
    code = (
        "import fpeval, numba.core.config as c; "
        "from fpeval.metrics import iou; import numpy as np; "
        "b = np.array([[0, 0, 0, 2, 1, 1, 0.3]]); iou.iou_3d_aligned(b, b); print(c.CACHE_DIR)"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == str(tmp_path / "cache" / "numba")
    assert list((tmp_path / "cache" / "numba").rglob("*.nbi"))
    assert not list(ROOT.rglob("*.nbi")), "numba cache files in the source tree"


def test_an_explicit_numba_cache_dir_wins(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "mine"), FPEVAL_CACHE_DIR=str(tmp_path / "other"))
    out = subprocess.run([sys.executable, "-c", "import fpeval, numba.core.config as c; print(c.CACHE_DIR)"],
                         env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == str(tmp_path / "mine")


def test_checkout_layout_serves_the_installed_names():
    # From the repository root (what `python -m fpeval` and pytest see), fpeval.metrics is metrics/.
    out = subprocess.run([sys.executable, "-c", "import fpeval.metrics.iou as m, fpeval.converters as c; print(m.__file__); print(c.__file__)"],
                         cwd=ROOT, capture_output=True, text=True, check=True)
    lines = out.stdout.split()
    assert Path(lines[0]).resolve() == ROOT / "metrics" / "iou.py"
    assert Path(lines[1]).resolve() == ROOT / "converters" / "__init__.py"


def test_the_checkout_links_the_mapped_folders_into_the_package():
    # What static tools (an editor's go-to-definition) follow: see docs/architecture.md, bench/goto_definition.py.
    for name in ("converters", "metrics"):
        link = ROOT / "fpeval" / name
        assert link.is_symlink() and os.readlink(link) == f"../{name}" and link.resolve() == ROOT / name


def test_without_the_links_the_finder_serves_the_same_names(tmp_path):
    # A checkout without symlinks (core.symlinks=false): fpeval/_layout.py's finder takes over.
    import shutil

    copy = tmp_path / "checkout"
    for name in ("fpeval", "converters", "metrics"):
        shutil.copytree(ROOT / name, copy / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("converters", "metrics"):
        (copy / "fpeval" / name).unlink()
    code = "import fpeval.metrics.iou as m, fpeval.converters.waymo_sniff as c; print(m.__file__); print(c.__file__)"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", code], cwd=copy, env=env, capture_output=True, text=True, check=True)
    lines = out.stdout.split()
    assert Path(lines[0]) == copy / "metrics" / "iou.py" and Path(lines[1]) == copy / "converters" / "waymo_sniff.py"
