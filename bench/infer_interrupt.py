"""How long a plain ``fpeval infer`` takes to exit after Ctrl-C (issue 20, item 9).

    python bench/infer_interrupt.py [--config NAME] [--after S] [--repeats R]

Runs ``fpeval infer --numpy`` on a full-size config with seeded (random) weights over a few
generated scans in a child process of its own process group, sends SIGINT after ``--after``
seconds, and prints the seconds from the signal to the exit (min / median / max), the exit
code, the last stderr line and the load average. The conv threads used to run every block
left of the current layer before the process could exit.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fpeval.demo.model import demo_scene, seeded_weights  # noqa: E402
from fpeval.model.config import load_config  # noqa: E402
from fpeval.model.weights_npz import export_fused  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="nuscenes_fastpillars_6631")
    ap.add_argument("--after", type=float, default=30.0, help="seconds before the SIGINT")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    cfg = load_config(args.config)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        export_fused(d / "model.npz", seeded_weights(cfg), cfg)
        points, _, _ = demo_scene(cfg, n_objects=4)
        words = []
        for i in range(6):
            np.save(d / f"scan{i}.npy", points)
            words += ["--points", str(d / f"scan{i}.npy")]
        waits, last = [], ""
        for _ in range(args.repeats):
            proc = subprocess.Popen([sys.executable, "-m", "fpeval", "infer", "--numpy", "--weights", str(d / "model.npz"),
                                     *words, "-o", str(d / "preds.npz")], cwd=ROOT, stderr=subprocess.PIPE, text=True,
                                    start_new_session=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
            time.sleep(args.after)
            t0 = time.perf_counter()
            os.killpg(proc.pid, signal.SIGINT)
            _, err = proc.communicate(timeout=600)
            waits.append(time.perf_counter() - t0)
            last = f"exit {proc.returncode}: {err.strip().splitlines()[-1] if err.strip() else ''}"
    print(f"{args.config}: exit after SIGINT min {min(waits):.1f} median {statistics.median(waits):.1f} "
          f"max {max(waits):.1f} s ({args.repeats} runs); {last}; load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
