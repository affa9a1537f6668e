"""Every example of docs/api.md runs, in order, in one namespace, in an empty folder."""

from __future__ import annotations

import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "api.md"
BLOCK = re.compile(r"(<!-- not run[^>]*-->\n)?```python\n(.*?)```", re.S)


def test_every_api_example_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    blocks = [(m.group(1) is None, m.group(2)) for m in BLOCK.finditer(DOC.read_text())]
    assert len(blocks) >= 8
    namespace: dict = {}
    ran = 0
    for run, code in blocks:
        if run:
            exec(compile(code, f"{DOC.name} block {ran}", "exec"), namespace)  # noqa: S102
            ran += 1
    out = capsys.readouterr().out
    assert "waymo" in out and "does not apply to the waymo protocol" in out and "shape (1, 6)" in out
    assert (tmp_path / "preds.bin").exists() and (tmp_path / "preds_again.npz").exists()
    assert ran == len(blocks) - 1
