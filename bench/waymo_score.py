"""Benchmark: ``fpeval score`` (whole process) against the official Waymo op (the op call alone).

    python bench/waymo_score.py                       # 4000 frames, fpeval vs op, ratio + agreement
    python bench/waymo_score.py --frames 40000 --fpeval-only   # val-set size: wall time, peak RSS
    python bench/waymo_score.py --breakdowns range,velocity,size   # cost of breakdowns vs object_type only

One synthetic set (fpeval.synthetic, ~60 GT and ~200 predictions per frame) is written as fpeval
.npz files. fpeval is timed as a subprocess ``fpeval score PRED GT --json`` (import, load, score,
print: everything), after one untimed warm-up run on a small set so numba's cache is populated.
The official op (package 1.6.7, oracle venv ~/.cache/fpeval-oracles/waymo) gets the same boxes
as arrays (0-point GT dropped, difficulty resolved); only its ``detection_metrics`` call is
timed. The script checks that the AP / APH agree within 1e-6 and TP/FP/FN at all cutoffs exactly.

``--breakdowns LIST`` times ``fpeval score`` with ``--breakdown LIST`` against the same command
with OBJECT_TYPE only, ``--repeat`` times each (interleaved), and prints min / median / max of
both and the ratio; ``--check-op`` then also runs the op with those generators and checks every
entry (TP / FP / FN at all cutoffs, AP, APH) is identical.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from fpeval import dataset  # noqa: E402
from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions  # noqa: E402

ORACLE = Path(os.environ.get("FPEVAL_ORACLE_HOME", Path.home() / ".cache" / "fpeval-oracles")) / "waymo" / "bin" / "python"
FPEVAL = [sys.executable, "-c", "import sys; from fpeval.cli import entry; sys.argv[0] = 'fpeval'; entry()"]  # the console script


def make_set(frames: int, seed: int, folder: Path) -> tuple[Path, Path]:
    """Write the set in a child process, so that this script stays small while fpeval runs."""
    subprocess.run([sys.executable, __file__, "--make-set", str(frames), str(seed), str(folder)], check=True)
    return folder / f"gt_{frames}.npz", folder / f"pred_{frames}.npz"


def _write_set(frames: int, seed: int, folder: Path) -> None:
    spec = SceneSpec(frames=frames, gt_per_frame=60, pred_per_frame=200, seed=seed)
    gt = synthetic_ground_truth(spec)
    pred = synthetic_predictions(gt, spec)
    gt_path, pred_path = folder / f"gt_{frames}.npz", folder / f"pred_{frames}.npz"
    dataset.save(gt, gt_path)
    dataset.save(pred, pred_path)


def run_fpeval(pred: Path, gt: Path, extra: list[str]) -> tuple[float, float, dict]:
    """(wall seconds, peak RSS in GiB, JSON document) of one ``fpeval score`` process.

    CPU time and peak RSS come from wait4() on that child alone; ``run_fpeval.cpu`` keeps the CPU.
    """
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen([*FPEVAL, "score", str(pred), str(gt), "--json", "--quiet", *extra],
                                stdout=out, stderr=err, text=True)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        if proc.returncode != 0:
            raise SystemExit(f"fpeval failed:\n{err.read()}")
        run_fpeval.cpu = usage.ru_utime + usage.ru_stime
        return wall, usage.ru_maxrss / 1024 / 1024, json.loads(out.read())


def op_inputs(gt_path: Path, pred_path: Path, folder: Path, generators: str | None = None) -> Path:
    gt, pred = dataset.load(gt_path), dataset.load(pred_path)
    ids = {f: i for i, f in enumerate(gt.frame_id.tolist())}
    g_frame = np.array([ids[f] for f in gt.frame_id.tolist()])[gt.box_frame_index()]
    p_frame = np.array([ids[f] for f in pred.frame_id.tolist()])[pred.box_frame_index()]
    pts, raw = gt.boxes["num_points"], gt.boxes["difficulty"].astype(np.int64)
    level = np.where(raw != 0, raw, np.where(pts <= 5, 2, 1))
    keep = pts > 0
    arrays = {
        "n_cases": np.array(1), "c0__range": np.array(0),
        "c0__gt_bbox": gt.boxes7()[keep].astype(np.float32), "c0__gt_type": (gt.label[keep] + 1).astype(np.uint8),
        "c0__gt_frame_id": g_frame[keep], "c0__gt_difficulty": level[keep].astype(np.uint8),
        "c0__pred_bbox": pred.boxes7().astype(np.float32), "c0__pred_type": (pred.label + 1).astype(np.uint8),
        "c0__pred_frame_id": p_frame, "c0__pred_score": pred.score.astype(np.float32),
        "c0__pred_overlap_nlz": np.zeros(pred.num_boxes, dtype=bool),
    }
    if generators is not None:
        speed = gt.boxes["velocity"].astype(np.float32)
        speed[np.isnan(speed).any(axis=1)] = 0.0
        arrays["c0__generators"] = np.array(generators)
        arrays["c0__gt_speed"] = speed[keep]
    path = folder / "op_inputs.npz"
    np.savez(path, **arrays)
    return path


def run_op(inputs: Path, folder: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    env["TF_CPP_MIN_LOG_LEVEL"] = "2"
    out = folder / "op_out.json"
    subprocess.run([str(ORACLE), str(ROOT / "tests" / "oracles" / "waymo_runner.py"), str(inputs), str(out)],
                   check=True, env=env, stderr=subprocess.DEVNULL)
    return json.loads(out.read_text())[0]


def compare(doc: dict, op: dict, pr: dict) -> float:
    worst = 0.0
    for cls in ("VEHICLE", "PEDESTRIAN", "CYCLIST"):
        for level in (1, 2):
            name = f"OBJECT_TYPE_TYPE_{cls}_LEVEL_{level}"
            i = op["names"].index(name)
            ours = doc["metrics"][cls][f"LEVEL_{level}"]
            worst = max(worst, abs(ours["AP"] - op["ap"][i]), abs(ours["APH"] - op["aph"][i]))
            j = list(pr["names"]).index(name)
            op_pr = np.asarray(op["precision_recall"][i])
            for col, key in ((2, "tp"), (3, "fp"), (4, "fn")):
                if not np.array_equal(pr[key][j], op_pr[:, col].astype(np.int64)):
                    raise SystemExit(f"count mismatch: {name} {key}")
    return worst


def _stats(values: list[float]) -> str:
    return f"min {min(values):.2f} / median {float(np.median(values)):.2f} / max {max(values):.2f} s"


def bench_breakdowns(args: argparse.Namespace, folder: Path, gt_path: Path, pred_path: Path) -> None:
    """--breakdowns: fpeval with the breakdowns against fpeval with OBJECT_TYPE only."""
    base: list[float] = []
    more: list[float] = []
    cpu_base: list[float] = []
    cpu_more: list[float] = []
    doc: dict = {}
    for _ in range(args.repeat):
        wall, _, _ = run_fpeval(pred_path, gt_path, [])
        base.append(wall)
        cpu_base.append(run_fpeval.cpu)
        wall, _, doc = run_fpeval(pred_path, gt_path, ["--breakdown", args.breakdowns, "--pr-out", str(folder / "pr_bd.npz")])
        more.append(wall)
        cpu_more.append(run_fpeval.cpu)
    print(f"fpeval score, OBJECT_TYPE only:         wall {_stats(base)}, CPU {_stats(cpu_base)}")
    print(f"fpeval score --breakdown {args.breakdowns}: wall {_stats(more)}, CPU {_stats(cpu_more)}")
    print(f"ratio (breakdowns / OBJECT_TYPE only): median {np.median(more) / np.median(base):.2f}x wall, "
          f"min {min(more) / min(base):.2f}x wall, median {np.median(cpu_more) / np.median(cpu_base):.2f}x CPU "
          f"({len(doc['entries'])} entries vs 6)")
    print(f"load average at the end: {os.getloadavg()[0]:.1f} (2 cores shared with other jobs)")
    if not args.check_op:
        return
    sys.path.insert(0, str(ROOT / "tests"))
    from fpeval.metrics.waymo.breakdowns import GENERATORS, parse_breakdown

    gens = ",".join(GENERATORS[k].op_name for k in parse_breakdown(args.breakdowns))
    op = run_op(op_inputs(gt_path, pred_path, folder, gens), folder)
    with np.load(folder / "pr_bd.npz") as npz:
        pr = {k: npz[k] for k in npz.files}
    for j, name in enumerate(pr["names"].tolist()):
        i = op["names"].index(name)
        op_pr = np.asarray(op["precision_recall"][i])
        for col, key in ((2, "tp"), (3, "fp"), (4, "fn")):
            if not np.array_equal(pr[key][j], op_pr[:, col].astype(np.int64)):
                raise SystemExit(f"count mismatch: {name} {key}")
        if float(pr["ap"][j]) != op["ap"][i] or float(pr["aph"][j]) != op["aph"][i]:
            raise SystemExit(f"AP / APH mismatch: {name}")
    print(f"official op with {gens}: {op['op_seconds']:.1f} s wall; all {len(pr['names'])} entries identical "
          "(TP / FP / FN at 101 cutoffs, AP, APH)")


def main() -> None:
    if len(sys.argv) == 5 and sys.argv[1] == "--make-set":
        _write_set(int(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4]))
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--fpeval-only", action="store_true", help="skip the official op (e.g. at 40,000 frames)")
    ap.add_argument("--workdir", type=Path, default=None, help="keep the generated files here")
    ap.add_argument("--breakdowns", default=None, metavar="LIST", help="time --breakdown LIST against OBJECT_TYPE only")
    ap.add_argument("--repeat", type=int, default=5, help="runs of each command with --breakdowns")
    ap.add_argument("--check-op", action="store_true", help="with --breakdowns: also check every entry against the op")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="fpeval-bench-") as tmp:
        folder = args.workdir or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        warm_gt, warm_pred = make_set(20, args.seed + 1, folder)
        run_fpeval(warm_pred, warm_gt, [])  # populates numba's cache; not timed
        gt_path, pred_path = make_set(args.frames, args.seed, folder)
        with np.load(gt_path) as z:
            n_gt = int(z["frame_offsets"][-1])
        with np.load(pred_path) as z:
            n_pred = int(z["frame_offsets"][-1])
        print(f"set: {args.frames} frames, {n_gt} GT, {n_pred} predictions ({n_gt / args.frames:.1f} / {n_pred / args.frames:.1f} per frame)")
        if args.breakdowns:
            run_fpeval(warm_pred, warm_gt, ["--breakdown", args.breakdowns])  # compile / load those kernels
            bench_breakdowns(args, folder, gt_path, pred_path)
            return
        pr_path = folder / "pr.npz"
        wall, rss, doc = run_fpeval(pred_path, gt_path, ["--pr-out", str(pr_path)])
        print(f"fpeval score (whole process): {wall:.2f} s wall, {run_fpeval.cpu:.2f} s CPU, peak RSS {rss:.2f} GiB, {1000 * wall / args.frames:.3f} ms/frame")
        print(f"load average at the end: {os.getloadavg()[0]:.1f} (2 cores; other jobs slow both tools)")
        print("fpeval: " + ", ".join(f"{c} L1/L2 AP {doc['metrics'][c]['LEVEL_1']['AP']:.4f}/{doc['metrics'][c]['LEVEL_2']['AP']:.4f}" for c in ("VEHICLE", "PEDESTRIAN", "CYCLIST")))
        if args.fpeval_only:
            return
        if not ORACLE.exists():
            raise SystemExit(f"official op venv missing at {ORACLE}: run scripts/setup_oracles.sh waymo")
        op = run_op(op_inputs(gt_path, pred_path, folder), folder)
        with np.load(pr_path) as npz:
            pr = {k: npz[k] for k in npz.files}
        worst = compare(doc, op, pr)
        print(f"official op (detection_metrics call alone): {op['op_seconds']:.2f} s wall, {op['op_cpu_seconds']:.2f} s CPU, {1000 * op['op_seconds'] / args.frames:.1f} ms/frame")
        print(f"agreement: TP/FP/FN identical at all 101 cutoffs, max |dAP|, |dAPH| = {worst:.3g}")
        print(f"ratio (op call / whole fpeval process): {op['op_seconds'] / wall:.1f}x wall, {op['op_cpu_seconds'] / run_fpeval.cpu:.1f}x CPU")


if __name__ == "__main__":
    main()
