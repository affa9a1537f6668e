"""Benchmark: the NumPy FastPillars forward against PyTorch and onnxruntime, same weights and cloud.

    python bench/infer.py [--config nuscenes_fastpillars_6631] [--points 250000] [--repeat 3]
                          [--unset-openblas-env]

1. makes a deploy-form random checkpoint with tests/oracles/torch_runner.py (torch oracle venv)
   and a synthetic cloud of --points points;
2. runs fpeval in a child process (so its peak RSS is its own): pillarise + MAPE, backbone, neck,
   head, post-processing, best of --repeat; and the BLAS library threadpoolctl reports;
3. runs the PyTorch dense part (deploy form, NCHW, 2 threads) and onnxruntime (2 intra-op
   threads, the dense part exported by torch.onnx) on fpeval's own canvas, in the torch venv;
4. prints per-stage times, ratios and peak RSS as a table and one JSON line.

--unset-openblas-env removes OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE for the fpeval child only (some
hosts set them for old OpenBLAS builds; they slow a current numpy).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def torch_python() -> Path:
    home = Path(os.environ.get("FPEVAL_ORACLE_HOME", Path.home() / ".cache" / "fpeval-oracles"))
    py = home / "torch" / "bin" / "python"
    if not py.exists():
        raise SystemExit(f"torch oracle venv missing ({py}): run scripts/setup_oracles.sh torch")
    return py


def runner(*args: object) -> str:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    proc = subprocess.run([str(torch_python()), str(ROOT / "tests" / "oracles" / "torch_runner.py"), *map(str, args)],
                          capture_output=True, text=True, env=env)
    if proc.returncode:
        raise SystemExit(f"torch_runner {args[0]} failed:\n{proc.stderr[-3000:]}")
    return proc.stdout


def synthetic_cloud(cfg, n: int, seed: int = 0) -> np.ndarray:
    """A nuScenes-like sweep: dense ground rings, object clusters, clutter; 5 columns."""
    g = np.random.default_rng(seed)
    x0, y0, z0, x1, y1, z1 = cfg.input.pc_range
    n_ground, n_obj = int(n * 0.55), int(n * 0.3)
    r = np.abs(g.normal(0, 0.45 * (x1 - x0) / 2, n_ground)) + 2.5
    a = g.uniform(-np.pi, np.pi, n_ground)
    ground = np.stack([r * np.cos(a), r * np.sin(a), g.normal(-1.8, 0.1, n_ground)], 1)
    centres = np.stack([g.uniform(x0, x1, 120), g.uniform(y0, y1, 120), g.uniform(-1.5, 0.5, 120)], 1)
    obj = centres[g.integers(0, 120, n_obj)] + g.normal(0, [1.2, 0.7, 0.5], (n_obj, 3))
    n_cl = n - n_ground - n_obj
    clutter = np.stack([g.uniform(x0 - 3, x1 + 3, n_cl), g.uniform(y0 - 3, y1 + 3, n_cl), g.uniform(z0 - 1, z1 + 2, n_cl)], 1)
    xyz = np.concatenate([ground, obj, clutter])
    pts = np.column_stack([xyz, g.uniform(0, 255, len(xyz)), g.choice(np.arange(10) * 0.05, len(xyz))])
    return pts[g.permutation(len(pts))].astype(np.float32)


def child(args: argparse.Namespace) -> None:
    """fpeval side, in its own process: JSON on stdout."""
    from fpeval.model.config import load_config
    from fpeval.model.decode import postprocess
    from fpeval.model.network import FastPillarsNet
    from fpeval.model.weights_npz import load_model_weights

    cfg = load_config(args.config)
    net = FastPillarsNet(cfg, load_model_weights(args.ckpt, cfg))
    pts = np.load(args.points_file)
    net.forward(pts[:2000])  # numba compile / cache load outside the timing
    best: dict[str, float] = {}
    canvas_saved = False
    for _ in range(args.repeat):
        res = net.forward(pts, ["canvas"] if not canvas_saved else [])
        t0 = time.perf_counter()
        postprocess(res.heads, cfg)
        times = dict(res.times, post=time.perf_counter() - t0)
        times["dense"] = times["backbone"] + times["neck"] + times["head"]
        times["total"] = times["dense"] + times["pillars"] + times["post"]
        for k, v in times.items():
            best[k] = min(best.get(k, float("inf")), v)
        if not canvas_saved:
            np.save(args.canvas_out, res.taps.pop("canvas"))
            canvas_saved = True
        del res
    blas = []
    try:
        from threadpoolctl import threadpool_info

        blas = [{k: i.get(k) for k in ("internal_api", "version", "architecture", "num_threads")} for i in threadpool_info()]
    except ImportError:
        blas = [{"note": "threadpoolctl not installed"}]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    env = {k: os.environ.get(k) for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")}
    print(json.dumps({"best_seconds": best, "peak_rss_mb": peak_mb, "blas": blas, "openblas_env": env,
                      "points_used": int(len(pts))}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="nuscenes_fastpillars_6631")
    ap.add_argument("--points", type=int, default=250_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--unset-openblas-env", action="store_true")
    ap.add_argument("--workdir", default=None, help="keep the checkpoint / ONNX / canvas here (reused when present)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--ckpt", help=argparse.SUPPRESS)
    ap.add_argument("--points-file", help=argparse.SUPPRESS)
    ap.add_argument("--canvas-out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return

    from fpeval.model.config import load_config

    cfg = load_config(args.config)
    work = Path(args.workdir or tempfile.mkdtemp(prefix="fpeval-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    (work / "cfg.json").write_text(json.dumps(cfg.to_dict()))
    ckpt, onnx_path = work / "deploy.pth", work / "dense.onnx"
    pts_path, canvas_path = work / "points.npy", work / "canvas.npy"
    pts = synthetic_cloud(cfg, args.points)
    np.save(pts_path, pts)
    t0 = time.perf_counter()
    if not ckpt.exists():
        runner("make-checkpoint", work / "cfg.json", ckpt, "--form", "deploy", "--seed", "1", "--points", pts_path, "--threads", "2")
    if not onnx_path.exists():
        runner("export-onnx", work / "cfg.json", ckpt, onnx_path)
    print(f"setup {time.perf_counter() - t0:.0f} s in {work}", file=sys.stderr)

    env = dict(os.environ)
    if args.unset_openblas_env:
        env.pop("OPENBLAS_CORETYPE", None)
        env.pop("OPENBLAS_L2_SIZE", None)
    proc = subprocess.run([sys.executable, __file__, "--child", "--config", args.config, "--ckpt", str(ckpt),
                           "--points-file", str(pts_path), "--canvas-out", str(canvas_path), "--repeat", str(args.repeat)],
                          capture_output=True, text=True, env=env)
    if proc.returncode:
        raise SystemExit(f"fpeval child failed:\n{proc.stderr[-3000:]}")
    ours = json.loads(proc.stdout.strip().splitlines()[-1])
    torch_doc = json.loads(runner("time-dense", work / "cfg.json", ckpt, "--canvas", canvas_path, "--repeat", args.repeat, "--threads", "2"))
    ort_doc = json.loads(runner("time-onnx", work / "cfg.json", onnx_path, "--canvas", canvas_path, "--repeat", args.repeat, "--threads", "2"))
    o, t = ours["best_seconds"], torch_doc["best_seconds"]
    ort = ort_doc["best_seconds"]["dense"]
    rows = [("pillarise + MAPE", o["pillars"], None, None), ("backbone", o["backbone"], t["backbone"], None),
            ("neck", o["neck"], t["neck"], None), ("head", o["head"], t["head"], None),
            ("dense part", o["dense"], t["dense"], ort), ("post-processing", o["post"], None, None),
            ("total", o["total"], None, None)]
    print(f"FastPillars {cfg.name}, grid {cfg.input.grid_shape}, {args.points} points, best of {args.repeat}")
    print(f"{'stage':<18}{'fpeval s':>10}{'torch s':>10}{'onnxrt s':>10}{'fp/torch':>10}{'fp/ort':>8}")
    for name, a, b, c in rows:
        fmt = lambda v: f"{v:10.3f}" if v is not None else " " * 10  # noqa: E731
        r1 = f"{a / b:10.2f}" if b else " " * 10
        r2 = f"{a / c:8.2f}" if c else ""
        print(f"{name:<18}{fmt(a)}{fmt(b)}{fmt(c)}{r1}{r2}")
    share = o["pillars"] / o["dense"]
    print(f"pillarise + MAPE = {100 * share:.1f} % of the dense part; fpeval peak RSS {ours['peak_rss_mb']:.0f} MB")
    print(f"BLAS: {ours['blas']}; OPENBLAS env in the fpeval process: {ours['openblas_env']}")
    summary = {"config": cfg.name, "points": args.points, "fpeval": o, "torch_dense": t, "onnxruntime_dense": ort,
               "ratio_vs_torch": o["dense"] / t["dense"], "ratio_vs_onnxruntime": o["dense"] / ort,
               "pillars_share_of_dense": share, "peak_rss_mb": ours["peak_rss_mb"], "blas": ours["blas"],
               "openblas_env": ours["openblas_env"], "load_average": os.getloadavg()}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
