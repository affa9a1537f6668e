"""Benchmark: numba compile cost of a first run, and the fixed cost of a warm one.

    python bench/compile.py                      # Waymo 600 frames, a nuScenes case, the demo
    python bench/compile.py --repeat 5 --json out.json --skip-demo

Every measured run is a fresh ``fpeval`` process (``python -c 'from fpeval.cli import entry; entry()'``, what the console script runs)
with ``FPEVAL_CACHE_DIR`` pointing at a folder of its own (``NUMBA_CACHE_DIR`` unset):

* cold: the first run in an empty cache folder (numba compiles every kernel the command uses);
  numba's ``numba:compile`` events are recorded in that process, giving each kernel's compile
  seconds (self time: a kernel's nested callees are counted under the callee). Where the command
  compiles in helper processes too (``fpeval.warmup``), only its own process is in the table:
  the ``warmup-serial`` case (``fpeval warmup --jobs 1``) compiles every kernel in one process
  and gives the per-kernel figures;
* warm: ``--repeat`` more runs on the now filled cache (min and median reported);
* fixed cost: a warm ``fpeval score`` on a one-frame Waymo set (process start to the first frame
  scored and printed), and ``fpeval --help`` (whether it imports numba at all).

Cases: ``fpeval score preds.bin gt.bin`` on ``--frames`` synthetic Waymo frames (Objects .bin,
~60 GT and ~200 predictions per frame), ``fpeval score results.json gt.npz`` on a synthetic
nuScenes val-like split, and ``fpeval demo``. The CPU is shared: the load average is printed
next to the figures.

Also, in the same run: the nuScenes 500 x 400 results-JSON case against the devkit
(``bench/nuscenes_score.py --scenes 25 --samples 20``, the devkit in its oracle venv; skipped
without it or with ``--skip-devkit``), whether pydantic is imported on the way, and with
``--tiers`` the wall time of the two test tiers (``pytest -m "not slow"`` and the whole suite).
The closing table sets each figure against its goal (issue 19).

The processes run with bytecode caching on (``PYTHONDONTWRITEBYTECODE`` removed from their
environment), as an installed package has its ``.pyc`` files: otherwise every run would compile
fpeval's sources first.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

# The fpeval process; with FPEVAL_BENCH_EVENTS set it also records numba's compile events
# (self time per dispatcher and signature) and whether numba was imported, into that file.
RUNNER = r"""
import atexit, json, os, sys, time
events_path = os.environ.pop("FPEVAL_BENCH_EVENTS", None)
record = {"compiles": [], "numba_imported": False, "pydantic_imported": False}
if events_path:
    def _dump():
        record["numba_imported"] = "numba" in sys.modules
        record["pydantic_imported"] = "pydantic" in sys.modules
        with open(events_path, "w") as fh:
            json.dump(record, fh)
    atexit.register(_dump)
    if os.environ.pop("FPEVAL_BENCH_LISTEN", None):
        from numba.core import event as _ev

        class _Compiles(_ev.Listener):
            def __init__(self):
                self.stack = []
            def on_start(self, event):
                self.stack.append([time.perf_counter(), 0.0])
            def on_end(self, event):
                t0, child = self.stack.pop()
                dur = time.perf_counter() - t0
                if self.stack:
                    self.stack[-1][1] += dur
                d = event.data["dispatcher"]
                f = d.py_func
                record["compiles"].append({"kernel": f.__module__ + "." + f.__qualname__,
                                           "args": str(event.data["args"]), "self": dur - child, "total": dur})
        _ev.register("numba:compile", _Compiles())
sys.argv[0] = "fpeval"
from fpeval.cli import entry  # the console script's own function
entry()
"""


def _env(cache: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "PYTHONDONTWRITEBYTECODE")}
    env["FPEVAL_CACHE_DIR"] = str(cache)
    env["PYTHONPATH"] = str(ROOT)
    return env


def run(args: list[str], cache: Path, events: Path | None = None, listen: bool = False) -> tuple[float, str, dict]:
    """(wall seconds, stdout, event record) of one fpeval process."""
    env = _env(cache)
    if events is not None:
        env["FPEVAL_BENCH_EVENTS"] = str(events)
        if listen:
            env["FPEVAL_BENCH_LISTEN"] = "1"
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", RUNNER, *args], env=env, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0,) and args != ["--help"]:
        raise SystemExit(f"fpeval {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    record = json.loads(events.read_text()) if events is not None else {}
    return wall, proc.stdout, record


def make_data(folder: Path, frames: int) -> None:
    """Generated in a child process (its own cache folder), so this script never imports numba."""
    code = r"""
import sys
from pathlib import Path
from fpeval import dataset
from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions
from fpeval.synthetic_nuscenes import NuScenesSpec, ResultsSpec, synthetic_results, write_dataroot, write_results
from fpeval.converters.waymo_objects import write_objects
from fpeval.converters.nuscenes_tables import convert_tables
folder, frames = Path(sys.argv[1]), int(sys.argv[2])
spec = SceneSpec(frames=frames, gt_per_frame=60, pred_per_frame=200, seed=11)
gt = synthetic_ground_truth(spec)
pred = synthetic_predictions(gt, spec)
write_objects(gt, folder / "waymo_gt.bin")
write_objects(pred, folder / "waymo_pred.bin")
tiny = SceneSpec(frames=1, gt_per_frame=60, pred_per_frame=200, seed=12)
tgt = synthetic_ground_truth(tiny)
dataset.save(tgt, folder / "tiny_gt.npz")
dataset.save(synthetic_predictions(tgt, tiny), folder / "tiny_pred.npz")
nspec = NuScenesSpec(version="v1.0-trainval", scenes={"val": 10}, samples_per_scene=40, annotations_per_sample=40, seed=5)
write_dataroot(folder / "nusc_root", nspec)
ngt = convert_tables(folder / "nusc_root", nspec.version, "val")
dataset.save(ngt, folder / "nusc_gt.npz")
write_results(folder / "nusc_results.json", synthetic_results(ngt, ResultsSpec(seed=5, false_positives=100)))
print(gt.num_boxes, pred.num_boxes, ngt.num_frames, ngt.num_boxes)
"""
    out = subprocess.run([sys.executable, "-c", code, str(folder), str(frames)], env=_env(folder / "gen-cache"),
                         cwd=ROOT, check=True, capture_output=True, text=True).stdout.split()
    print(f"data: Waymo {frames} frames, {out[0]} GT / {out[1]} predictions (.bin); "
          f"nuScenes {out[2]} samples, {out[3]} GT boxes (results JSON vs gt.npz)")


def per_kernel(record: dict) -> dict[str, tuple[int, float]]:
    """kernel -> (specialisations compiled, self seconds)."""
    out: dict[str, tuple[int, float]] = {}
    for c in record.get("compiles", []):
        n, s = out.get(c["kernel"], (0, 0.0))
        out[c["kernel"]] = (n + 1, s + c["self"])
    return out


def measure_case(name: str, args: list[str], folder: Path, repeat: int) -> dict:
    cache = folder / f"cache-{name}"
    shutil.rmtree(cache, ignore_errors=True)
    cold, out, record = run(args, cache, folder / f"events-{name}.json", listen=True)
    load_cold = os.getloadavg()
    warm = [run(args, cache)[0] for _ in range(repeat)]
    res = {"case": name, "args": args, "cold": cold, "warm_min": min(warm), "warm_median": statistics.median(warm),
           "load_cold": load_cold, "load_warm": os.getloadavg(), "kernels": per_kernel(record),
           "compile_seconds": sum(c["self"] for c in record.get("compiles", [])),
           "specialisations": len(record.get("compiles", []))}
    if name == "demo":
        try:
            doc = json.loads(out)
            sections = doc["sections"] if isinstance(doc, dict) else doc  # demo --json: {workdir, sections}
            res["demo_waymo_note"] = next(s["notes"][0] for s in sections if s["name"] == "waymo")
        except (ValueError, StopIteration, KeyError):
            pass
    print(f"  {name}: cold {cold:.2f} s, warm min {res['warm_min']:.2f} s / median {res['warm_median']:.2f} s "
          f"(numba compile {res['compile_seconds']:.1f} s in {res['specialisations']} specialisations; "
          f"loadavg {' '.join(f'{x:.2f}' for x in res['load_warm'])})", flush=True)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--repeat", type=int, default=3, help="warm runs per case")
    ap.add_argument("--workdir", type=Path, default=None, help="keep data and cache folders here")
    ap.add_argument("--skip-demo", action="store_true")
    ap.add_argument("--skip-warmup", action="store_true", help="no serial 'fpeval warmup' case")
    ap.add_argument("--json", type=Path, default=None, help="also write every figure to this JSON file")
    ap.add_argument("--fixed-repeat", type=int, default=5, help="warm one-frame runs for the fixed cost (min reported)")
    ap.add_argument("--skip-devkit", action="store_true", help="no nuScenes 500 x 400 case against the devkit")
    ap.add_argument("--tiers", action="store_true", help="also time the default test tier and the full suite (long)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="fpeval-bench-compile-") as tmp:
        folder = args.workdir or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        print(f"loadavg at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())} ({os.cpu_count()} cores)")
        make_data(folder, args.frames)
        cases = [
            ("waymo", ["score", str(folder / "waymo_pred.bin"), str(folder / "waymo_gt.bin"), "--json", "--quiet"]),
            ("nuscenes", ["score", str(folder / "nusc_results.json"), str(folder / "nusc_gt.npz"), "--json", "--quiet"]),
        ]
        if not args.skip_demo:
            cases.append(("demo", ["demo", "--json", "--quiet"]))
        if (ROOT / "fpeval" / "warmup.py").exists() and not args.skip_warmup:
            # Every kernel compiled in this one process: the per-kernel figures of the table.
            cases.insert(0, ("warmup-serial", ["warmup", "--jobs", "1", "--json", "--quiet"]))
        results = [measure_case(name, a, folder, args.repeat) for name, a in cases]

        # Fixed cost: warm score of one frame (the Waymo case's cache is warm now), and --help.
        waymo_cache = folder / "cache-waymo"
        tiny = ["score", str(folder / "tiny_pred.npz"), str(folder / "tiny_gt.npz"), "--json", "--quiet"]
        _, _, score_rec = run(tiny, waymo_cache, folder / "events-tiny.json")
        fixed = sorted(run(tiny, waymo_cache)[0] for _ in range(args.fixed_repeat))
        helps = []
        for _ in range(args.repeat):
            wall, _, rec = run(["--help"], waymo_cache, folder / "events-help.json")
            helps.append(wall)
        fixed_doc = {"score_1_frame_min": fixed[0], "score_1_frame_median": statistics.median(fixed),
                     "score_1_frame_runs": len(fixed), "score_imports_pydantic": score_rec.get("pydantic_imported"),
                     "help_min": min(helps), "help_imports_numba": rec.get("numba_imported"), "load": os.getloadavg()}
        nusc = None if args.skip_devkit else nuscenes_vs_devkit(folder)
        tiers = run_tiers() if args.tiers else None

        names = sorted({k for r in results for k in r["kernels"]},
                       key=lambda k: -max(r["kernels"].get(k, (0, 0.0))[1] for r in results))
        print()
        head = f"{'kernel (self compile seconds, specialisations)':<64}" + "".join(f"{r['case']:>14}" for r in results)
        print(head)
        print("-" * len(head))
        for k in names:
            cells = []
            for r in results:
                n, s = r["kernels"].get(k, (0, 0.0))
                cells.append(f"{s:8.2f} ({n:2d})" if n else f"{'-':>14}")
            print(f"{k.removeprefix('fpeval.'):<64}" + "".join(f"{c:>14}" for c in cells))
        print("-" * len(head))
        print(f"{'numba compile, total':<64}" + "".join(f"{r['compile_seconds']:14.2f}" for r in results))
        print(f"{'specialisations compiled':<64}" + "".join(f"{r['specialisations']:14d}" for r in results))
        print(f"{'cold whole process (s)':<64}" + "".join(f"{r['cold']:14.2f}" for r in results))
        print(f"{'warm whole process, min (s)':<64}" + "".join(f"{r['warm_min']:14.2f}" for r in results))
        print(f"{'warm whole process, median (s)':<64}" + "".join(f"{r['warm_median']:14.2f}" for r in results))
        print(f"{'ratio cold / warm min':<64}" + "".join(f"{r['cold'] / r['warm_min']:13.1f}x" for r in results))
        print(f"{'loadavg after cold run (1 min)':<64}" + "".join(f"{r['load_cold'][0]:14.2f}" for r in results))
        print()
        print(f"fixed cost, warm 'fpeval score' of 1 Waymo frame: min {fixed_doc['score_1_frame_min']:.2f} s, "
              f"median {fixed_doc['score_1_frame_median']:.2f} s")
        print(f"'fpeval --help': min {fixed_doc['help_min']:.2f} s, imports numba: {fixed_doc['help_imports_numba']}; "
              f"'fpeval score' imports pydantic: {fixed_doc['score_imports_pydantic']}")
        for r in results:
            if "demo_waymo_note" in r:
                print(f"demo Waymo section (cold run): {r['demo_waymo_note']}")
        print(f"loadavg at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())} (2 cores shared: other jobs slow every figure)")
        goals(results, fixed_doc, nusc, tiers, args.frames)
        if args.json is not None:
            args.json.write_text(json.dumps({"cases": results, "fixed": fixed_doc, "nuscenes_500x400": nusc,
                                             "tiers": tiers}, indent=2))


def nuscenes_vs_devkit(folder: Path) -> dict | None:
    """The 500 x 400 results-JSON case of bench/nuscenes_score.py (25 val scenes x 20 samples,
    400 predictions per sample), fpeval and the devkit in the same run. None without the devkit."""
    script = ROOT / "bench" / "nuscenes_score.py"
    cmd = [sys.executable, str(script), "--cache", str(folder / "nusc-bench"), "--scenes", "25", "--samples", "20",
           "--repeat", "2", "--json-repeat", "3"]
    print("\nnuScenes 500 x 400 against the devkit: " + " ".join(cmd[1:]), flush=True)
    load0 = os.getloadavg()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
    text = proc.stdout
    if proc.returncode != 0:
        print(f"  skipped: {proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else proc.returncode}")
        return None
    doc: dict = {"load_start": load0, "load_end": os.getloadavg()}
    for line in text.splitlines():
        if line.startswith(("fpeval score", "devkit NuScenes")):  # the closing table's rows
            parts = line.split()
            try:
                doc[line[:34].strip()] = float(parts[-5])
            except (ValueError, IndexError):
                pass
        if line.startswith("ratio devkit / fpeval score results.json"):
            doc["ratio_json"] = float(line.split(":")[1].split("x")[0])
        if line.startswith("ratio devkit / fpeval score preds.npz"):
            doc["ratio_npz"] = float(line.split(":")[1].split("x")[0])
        if line.startswith("numbers vs devkit (fpeval score results.json)"):
            doc["numbers"] = line.split(": ", 1)[1]
    for line in text.splitlines()[-12:]:
        print("  " + line)
    return doc


def run_tiers() -> dict:
    """Wall seconds of the default tier and of the whole suite (pytest in this interpreter)."""
    out = {}
    for name, marker in (("default tier (-m 'not slow')", ["-m", "not slow"]), ("full suite", [])):
        load0 = os.getloadavg()
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *marker], cwd=ROOT,
                              capture_output=True, text=True)
        out[name] = {"seconds": time.perf_counter() - t0, "rc": proc.returncode, "load_start": load0,
                     "load_end": os.getloadavg(), "summary": proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""}
        print(f"  {name}: {out[name]['seconds']:.0f} s ({out[name]['summary']})", flush=True)
    return out


def goals(results: list[dict], fixed: dict, nusc: dict | None, tiers: dict | None, frames: int) -> None:
    """Each figure against its goal (issue 19), with the load average it was taken at."""
    by = {r["case"]: r for r in results}
    rows = [(f"warm 'fpeval score', 1 Waymo frame (min of {fixed['score_1_frame_runs']})",
             f"{fixed['score_1_frame_min']:.2f} s", "<= 0.6 s", fixed["score_1_frame_min"] <= 0.6, fixed["load"][0])]
    if nusc and "ratio_json" in nusc:
        rows.append(("nuScenes 500 x 400 results JSON, devkit / fpeval", f"{nusc['ratio_json']:.1f}x", ">= 20x",
                     nusc["ratio_json"] >= 20, nusc["load_end"][0]))
    if "waymo" in by:
        r = by["waymo"]
        rows.append((f"cold 'fpeval score', Waymo {frames} frames (.bin)", f"{r['cold']:.1f} s", "<= 15 s (idle)",
                     r["cold"] <= 15, r["load_cold"][0]))
    if "demo" in by:
        r = by["demo"]
        rows.append(("cold 'fpeval demo'", f"{r['cold']:.1f} s", "<= 40 s", r["cold"] <= 40, r["load_cold"][0]))
    for name, t in (tiers or {}).items():
        goal = 300 if name.startswith("default") else 1200
        rows.append((name, f"{t['seconds']:.0f} s", f"<= {goal} s", t["seconds"] <= goal and t["rc"] == 0, t["load_end"][0]))
    print()
    print(f"{'goal (issue 19)':<56}{'measured':>12}{'goal':>16}{'met':>6}{'load 1 min':>12}")
    for name, got, goal, ok, load in rows:
        print(f"{name:<56}{got:>12}{goal:>16}{'yes' if ok else 'no':>6}{load:12.2f}")
    print(f"({os.cpu_count()} cores; a load above that many means every figure here is slower than on an idle machine)")


if __name__ == "__main__":
    main()
