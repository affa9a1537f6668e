"""Official tools as test oracles, each in its own venv (built by scripts/setup_oracles.sh).

Tests never import an oracle: they run one of the small runner scripts in this folder with the
oracle venv's Python, feeding inputs through files, and read JSON / .npz back.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

ORACLE_HOME = Path(os.environ.get("FPEVAL_ORACLE_HOME", Path.home() / ".cache" / "fpeval-oracles"))
RUNNERS = Path(__file__).parent


def oracle_python(name: str) -> Path:
    """The Python of oracle venv ``name`` (nuscenes, waymo, torch); skip the test if absent."""
    venv = ORACLE_HOME / name
    python = venv / "bin" / "python"
    if not (venv / ".fpeval-ready").exists() or not python.exists():
        if os.environ.get("FPEVAL_REQUIRE_ORACLES") == "1":
            pytest.fail(f"oracle venv '{name}' missing at {venv} (FPEVAL_REQUIRE_ORACLES=1)")
        pytest.skip(f"oracle venv '{name}' not built: run scripts/setup_oracles.sh {name}")
    return python


def run_oracle(name: str, runner: str, *args: str | os.PathLike[str], timeout: float = 1200) -> str:
    """Run ``tests/oracles/RUNNER`` in oracle venv ``name``; return its stdout, fail on error."""
    python = oracle_python(name)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    env["TF_CPP_MIN_LOG_LEVEL"] = "2"
    proc = subprocess.run(
        [str(python), str(RUNNERS / runner), *map(str, args)],
        capture_output=True, text=True, timeout=timeout, env=env,
    )
    if proc.returncode != 0:
        raise AssertionError(f"oracle runner {runner} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return proc.stdout
