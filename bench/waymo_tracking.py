"""Benchmark: ``fpeval score`` on Waymo tracks (whole process) against the official op's
``tracking_metrics`` call, on the same generated split, in the same run.

    python bench/waymo_tracking.py                         # 200 segments x 200 frames, 3 fpeval runs
    python bench/waymo_tracking.py --segments 20 --frames 50 --repeat 5

The split (fpeval.synthetic_tracks: moving objects, GT track ids, 0-point GT; predictions with
identity switches, fragments and false tracks) is written as fpeval .npz files. fpeval is timed as
a subprocess ``fpeval score TRACKS GT --json`` (import, load, score, print), after one untimed
warm-up run on a small split so numba's cache is populated. The op (package 1.6.7, oracle venv
~/.cache/fpeval-oracles/waymo) gets the same boxes as arrays (tests/test_waymo_tracking_parity.py
builds them); only its call is timed. The script checks every output agrees exactly and prints
min / median / max and the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

ORACLE = Path(os.environ.get("FPEVAL_ORACLE_HOME", Path.home() / ".cache" / "fpeval-oracles")) / "waymo" / "bin" / "python"
FPEVAL = [sys.executable, "-c", "import sys; from fpeval.cli import entry; sys.argv[0] = 'fpeval'; entry()"]  # the console script


def write_split(segments: int, frames: int, folder: Path, seed: int = 0, objects: int = 12) -> tuple[Path, Path]:
    from fpeval import dataset
    from fpeval.synthetic_tracks import SegmentSpec, synthetic_segments, tracked_predictions

    gt, _det = synthetic_segments(SegmentSpec(segments=segments, frames=frames, objects=objects, seed=seed))
    tracks = tracked_predictions(gt, seed=seed, switch_rate=0.02, fragment_rate=0.02, false_tracks=1.0)
    gt_path, tr_path = folder / f"gt_{segments}x{frames}.npz", folder / f"tracks_{segments}x{frames}.npz"
    dataset.save(gt, gt_path)
    dataset.save(tracks, tr_path)
    return gt_path, tr_path


def run_fpeval(tracks: Path, gt: Path) -> tuple[float, dict]:
    """(wall seconds, JSON document) of one ``fpeval score`` process; ``run_fpeval.cpu`` its CPU seconds."""
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([*FPEVAL, "score", str(tracks), str(gt), "--json", "--quiet"], capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    run_fpeval.cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    if proc.returncode:
        raise SystemExit(proc.stderr)
    return seconds, json.loads(proc.stdout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--segments", type=int, default=200)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--objects", type=int, default=60, help="objects per segment (about 1/3 alive in a frame)")
    args = ap.parse_args()
    from fpeval import dataset
    from tests.test_waymo_tracking_parity import FIELDS, _op_arrays

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        small_gt, small_tr = write_split(2, 10, folder, seed=1)
        run_fpeval(small_tr, small_gt)  # warm-up: numba cache
        gt_path, tr_path = write_split(args.segments, args.frames, folder, objects=args.objects)
        gt, tr = dataset.load(gt_path), dataset.load(tr_path)
        print(f"split: {args.segments} segments x {args.frames} frames, {gt.num_boxes} GT ({gt.num_boxes / gt.num_frames:.1f} "
              f"a frame), {tr.num_boxes} predictions",
              file=sys.stderr)
        times, cpus, doc = [], [], None
        for _ in range(args.repeat):
            seconds, doc = run_fpeval(tr_path, gt_path)
            times.append(seconds)
            cpus.append(run_fpeval.cpu)
        arrays = {"n_cases": np.array(1)} | {f"c0__{k}": v for k, v in _op_arrays(gt, tr).items()}
        np.savez(folder / "cases.npz", **arrays)
        del gt, tr
        env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
        subprocess.run([str(ORACLE), str(ROOT / "tests" / "oracles" / "waymo_tracking_runner.py"), str(folder / "cases.npz"),
                        str(folder / "op.json")], check=True, env=env | {"TF_CPP_MIN_LOG_LEVEL": "2"})
        op = json.loads((folder / "op.json").read_text())[0]
    rows = {f"OBJECT_TYPE_TYPE_{c}_{lv}": v for c, levels in doc["metrics"].items() for lv, v in levels.items()}
    agree = all(np.float32(rows[n][key]) == np.float32(op[k][b]) for b, n in enumerate(op["names"]) if n in rows for k, key in FIELDS)
    load = os.getloadavg()
    print(f"fpeval score (whole process): min {min(times):.2f} s, median {statistics.median(times):.2f} s, max {max(times):.2f} s "
          f"({len(times)} runs); CPU median {statistics.median(cpus):.2f} s")
    print(f"official op tracking_metrics call: {op['op_seconds']:.2f} s wall, {op['op_cpu_seconds']:.2f} s CPU")
    print(f"ratio (op / fpeval median): {op['op_seconds'] / statistics.median(times):.1f}x; "
          f"(op / fpeval max): {op['op_seconds'] / max(times):.1f}x; CPU {op['op_cpu_seconds'] / statistics.median(cpus):.1f}x")
    print(f"outputs identical: {agree}")
    print(f"load average: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")


if __name__ == "__main__":
    main()
