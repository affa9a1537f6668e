"""KITTI val-split scoring, whole process: ``fpeval score preds.npz gt.npz`` on generated data.

The val split's size (3769 frames) with ~25-30 GT and ~100 predictions a frame (jittered copies,
duplicates, false positives, DontCare regions; tests/kitti_cases.py), written once to
``--workdir``. Each run is a fresh ``python -m fpeval score ... --json -q`` process (numba's
cache warm: a first untimed run fills it), timed wall-clock; min / median / max and the load
average are printed. ``--reference`` also times mmdetection3d 1.4.0's kitti_utils/eval.py (the
kitti oracle venv, its numba.cuda IoU under the CUDA simulator) on the first ``--ref-frames``
frames only: the simulator runs one Python thread per box pair block and cannot do the split
in reasonable time, so the figure is for that subset and says so.

    python bench/kitti_score.py [--runs 5] [--mode exact|legacy] [--reference --ref-frames 20]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def make_inputs(workdir: Path, frames: int) -> tuple[Path, Path]:
    from fpeval import dataset
    from tests.kitti_cases import make_case
    from tests.kitti_files import datasets

    gt_path, pred_path = workdir / f"kitti_gt_{frames}.npz", workdir / f"kitti_pred_{frames}.npz"
    if not (gt_path.exists() and pred_path.exists()):
        gt, dt = make_case(1, frames=frames, gt_per_frame=38, fp_per_frame=150)
        g, p = datasets(gt, dt)
        dataset.save(g, gt_path)
        dataset.save(p, pred_path)
    return gt_path, pred_path


def time_cli(gt: Path, pred: Path, mode: str, runs: int) -> tuple[list[float], dict]:
    cmd = [sys.executable, "-m", "fpeval", "score", str(pred), str(gt), "--json", "-q", "--kitti-iou", mode]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    doc = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True, env=env, cwd=ROOT).stdout)
    times, cpu = [], []
    for _ in range(runs):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True, env=env, cwd=ROOT)
        times.append(time.perf_counter() - t)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    return times, cpu, doc


def time_reference(gt_path: Path, pred_path: Path, frames: int, workdir: Path) -> float | None:
    from fpeval import dataset
    from fpeval.metrics.kitti import from_dataset
    from tests.kitti_cases import write_oracle_cases
    from tests.oracles import ORACLE_HOME, RUNNERS

    python = ORACLE_HOME / "kitti" / "bin" / "python"
    if not python.exists():
        print("reference: the kitti oracle venv is absent (bash scripts/setup_oracles.sh kitti)")
        return None
    gt, pred = dataset.load(gt_path), dataset.load(pred_path)
    ids = gt.frame_id[:frames]
    g, d = from_dataset(gt, ids, "gt"), from_dataset(pred, ids, "pred")
    cases = workdir / f"kitti_ref_{frames}.npz"
    write_oracle_cases(cases, {"bench": (g, d)})
    out = workdir / "kitti_ref.json"
    subprocess.run([str(python), str(RUNNERS / "kitti_eval_runner.py"), str(cases), str(out)], check=True)
    ref = json.loads(out.read_text())["bench"]
    # the same subset in fpeval's legacy mode: every AP should be equal
    from fpeval.metrics.kitti import evaluate_boxes, load_config

    cfg = load_config()
    ours = evaluate_boxes(g, d, cfg, "legacy")
    equal = total = 0
    for metric in ("bbox", "bev", "3d", "aos"):
        for which, key in (("AP_R11", "mAP11"), ("AP_R40", "mAP40")):
            arr = ref.get(f"{key}_{metric}")
            if arr is None:
                continue
            for ci, c in enumerate(cfg.classes):
                for di, dname in enumerate(cfg.difficulties):
                    for si, o in enumerate(cfg.overlap_sets):
                        total += 1
                        equal += ours.ap[(metric, c, o, dname)][which] == arr[ci][di][si]
    print(f"legacy mode on the same {frames} frames: {equal} of {total} APs equal to the port's")
    return ref["seconds"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3769)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--mode", default="exact", choices=("exact", "legacy"))
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/fpeval-bench-kitti"))
    ap.add_argument("--reference", action="store_true")
    ap.add_argument("--ref-frames", type=int, default=20)
    args = ap.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    gt, pred = make_inputs(args.workdir, args.frames)
    from fpeval import dataset

    g, p = dataset.load(gt), dataset.load(pred)
    print(f"inputs: {g.num_frames} frames, {g.num_boxes / g.num_frames:.1f} GT and {p.num_boxes / p.num_frames:.1f} "
          f"predictions a frame")
    load0 = os.getloadavg()
    times, cpu, doc = time_cli(gt, pred, args.mode, args.runs)
    load = os.getloadavg()
    print(f"fpeval score ({args.mode} IoU), whole process: wall min {min(times):.2f} s, median {statistics.median(times):.2f} s, "
          f"max {max(times):.2f} s; CPU (user + sys) min {min(cpu):.2f} s, median {statistics.median(cpu):.2f} s over "
          f"{len(times)} runs; load average before {load0[0]:.2f}, after {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; "
          f"{os.cpu_count()} cores")
    print(f"  Car 3D AP_R40 moderate: {doc['AP_R40']['standard']['Car']['3d']['moderate']:.4f}")
    if args.reference:
        ref = time_reference(gt, pred, args.ref_frames, args.workdir)
        if ref is not None:
            print(f"mmdetection3d 1.4.0 eval.py (CUDA simulator) on the first {args.ref_frames} frames only: "
                  f"{ref:.1f} s in do_eval ({ref / args.ref_frames:.2f} s a frame; the {args.frames} frames would take "
                  f"~{ref / args.ref_frames * args.frames / 3600:.1f} h at that rate); load average "
                  f"{os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
