"""Benchmark: ``fpeval score tracking_results.json gt.npz`` against the devkit's ``TrackingEval``.

    python bench/nuscenes_tracking.py [--cache DIR] [--scenes 150 --samples 40 --annotations 60]
                                      [--false-tracks 740] [--repeat 3] [--skip-devkit]

Generates once into the cache folder: a val-sized synthetic dataroot (150 official val scene
names x 40 samples = 6000 samples), its GT npz, and a tracking results JSON of ~100 tracked boxes
per sample (GT tracks detected with holes, ID switches and swaps, plus short spurious tracks).

Then measures, each as a whole process from the JSON (wall time, the child's peak RSS):

* fpeval: ``fpeval score tracking_results.json gt.npz --json`` (``--repeat`` times: min /
  median / max);
* devkit: ``TrackingEval(...)`` (which loads the tables itself) + ``evaluate()`` in the
  ``nuscenes-tracking`` oracle venv (nuscenes-devkit 1.2.0, motmetrics 1.4.0, pandas 1.5).

Prints the table with the load average before / after each run, the ratio devkit / fpeval and
checks every metric (per class and mean) within 1e-9. The devkit takes a long time at this
size: run the script in the background and poll its output.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ORACLE = (Path(os.environ.get("FPEVAL_ORACLE_HOME", Path.home() / ".cache" / "fpeval-oracles"))
          / "nuscenes-tracking" / "bin" / "python")

MEASURE = r"""
import json, resource, subprocess, sys, time
out = sys.argv[1]
t = time.perf_counter()
with open(out, "w") as fh:
    p = subprocess.run(sys.argv[2:], stdout=fh, stderr=subprocess.PIPE, text=True)
dt = time.perf_counter() - t
ru = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"seconds": dt, "cpu": ru.ru_utime + ru.ru_stime, "peak_rss": ru.ru_maxrss * 1024,
                  "rc": p.returncode, "stderr": p.stderr[-2000:]}))
"""

DEVKIT_EVAL = r"""
import json, sys, tempfile, time, warnings
warnings.showwarning = lambda *a, **k: None
t0 = time.perf_counter()
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.tracking.evaluate import TrackingEval
with tempfile.TemporaryDirectory() as tmp:
    ev = TrackingEval(config=config_factory("tracking_nips_2019"), result_path=sys.argv[2], eval_set="val",
                      output_dir=tmp, nusc_version="v1.0-trainval", nusc_dataroot=sys.argv[1], verbose=False)
    t1 = time.perf_counter()
    metrics, md = ev.evaluate()
t2 = time.perf_counter()
summary = metrics.serialize()
summary["stages"] = {"import+TrackingEval()": t1 - t0, "evaluate()": t2 - t1}
print(json.dumps(summary))
"""


def run(cmd: list[str], out: Path) -> dict:
    load = os.getloadavg()[0]
    p = subprocess.run([sys.executable, "-c", MEASURE, str(out), *cmd], stdout=subprocess.PIPE, text=True, check=True)
    res = json.loads(p.stdout)
    if res["rc"] != 0:
        raise SystemExit(f"{cmd[0]} failed ({res['rc']}):\n{res['stderr']}")
    res["load_before"], res["load_after"] = load, os.getloadavg()[0]
    res["summary"] = json.loads(out.read_text())
    return res


def prepare(args) -> dict[str, Path]:
    from fpeval import dataset
    from fpeval.synthetic_nuscenes import (
        NuScenesSpec,
        TrackingResultsSpec,
        synthetic_tracking_results,
        write_dataroot,
    )

    base = args.cache / f"v{args.scenes}-s{args.samples}-a{args.annotations}"
    root = base / "dataroot"
    paths = {"root": root, "gt": base / "gt.npz", "json": base / f"tracking_f{args.false_tracks:g}.json"}
    spec = NuScenesSpec(version="v1.0-trainval", scenes={"val": args.scenes}, samples_per_scene=args.samples,
                        annotations_per_sample=args.annotations, seed=2026, grouped_annotations=False)
    fpeval = str(Path(sys.executable).with_name("fpeval"))
    if not (root / "counts.json").exists():
        print(f"generating {root} (once) ...", file=sys.stderr, flush=True)
        (root / "counts.json").parent.mkdir(parents=True, exist_ok=True)
        counts = write_dataroot(root, spec)
        (root / "counts.json").write_text(json.dumps(counts))
    if not paths["gt"].exists():
        subprocess.run([fpeval, "convert", "nuscenes", str(root), "--version", "v1.0-trainval", "--split", "val",
                        "-o", str(paths["gt"]), "-q"], check=True)
    if not paths["json"].exists():
        print(f"generating {paths['json']} (once) ...", file=sys.stderr, flush=True)
        gt = dataset.load(paths["gt"])
        doc = synthetic_tracking_results(gt, TrackingResultsSpec(seed=9, false_tracks=args.false_tracks, score_decimals=3))
        paths["json"].write_text(json.dumps(doc))
    return paths


def _same(a, b) -> bool:
    a = math.nan if a is None else a
    b = math.nan if b is None else b
    return (math.isnan(a) and math.isnan(b)) or abs(a - b) <= 1e-9


def compare(ours: dict, theirs: dict) -> list[str]:
    bad = [f"{m}/{c}: {ours['label_metrics'][m][c]} vs {v}" for m, d in theirs["label_metrics"].items()
           for c, v in d.items() if not _same(ours["label_metrics"][m][c], v)]
    return bad + [f"mean {m}: {ours[m]} vs {theirs[m]}" for m in theirs["label_metrics"] if not _same(ours[m], theirs[m])]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "fpeval-bench" / "nuscenes-tracking")
    ap.add_argument("--scenes", type=int, default=150)
    ap.add_argument("--samples", type=int, default=40)
    ap.add_argument("--annotations", type=int, default=60)
    ap.add_argument("--false-tracks", type=float, default=740.0, help="mean spurious tracks per scene")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-devkit", action="store_true")
    ap.add_argument("--skip-fpeval", action="store_true", help="only the devkit (its figures are saved in the cache)")
    ap.add_argument("--reuse-devkit", action="store_true", help="the devkit's figures of the last run saved in the cache")
    args = ap.parse_args()
    paths = prepare(args)
    from fpeval import dataset

    gt = dataset.load(paths["gt"])
    doc = json.loads(paths["json"].read_text())
    n_pred = sum(len(v) for v in doc["results"].values())
    print(f"{gt.num_frames} samples in {args.scenes} scenes, {gt.num_boxes} GT boxes, {n_pred} tracked boxes "
          f"({n_pred / gt.num_frames:.0f} per sample), JSON {paths['json'].stat().st_size / 1e6:.0f} MB", flush=True)
    del gt, doc
    fpeval = str(Path(sys.executable).with_name("fpeval"))
    out_dir = paths["gt"].parent
    ours = []
    for _ in range(0 if args.skip_fpeval else args.repeat):
        r = run([fpeval, "score", str(paths["json"]), str(paths["gt"]), "--json", "-q"], out_dir / "out_fpeval.json")
        ours.append(r)
        print(f"  fpeval score tracking.json  {r['seconds']:7.2f} s wall  {r['cpu']:7.2f} s CPU  "
              f"{r['peak_rss'] / 2**30:5.2f} GB  load {r['load_before']:.1f} -> {r['load_after']:.1f}", flush=True)
    if ours:
        times = sorted(r["seconds"] for r in ours)
        cpus = sorted(r["cpu"] for r in ours)
        print(f"fpeval wall: min {times[0]:.2f} s, median {statistics.median(times):.2f} s, max {times[-1]:.2f} s; "
              f"CPU: min {cpus[0]:.2f} s, median {statistics.median(cpus):.2f} s, max {cpus[-1]:.2f} s")
    saved = out_dir / "devkit_run.json"
    if args.skip_devkit:
        return
    if args.reuse_devkit and saved.exists():
        dev = json.loads(saved.read_text())
        print("devkit: the saved run")
    else:
        if not ORACLE.exists():
            raise SystemExit(f"oracle venv missing ({ORACLE}): run scripts/setup_oracles.sh nuscenes-tracking")
        print("devkit TrackingEval running (long) ...", flush=True)
        dev = run([str(ORACLE), "-c", DEVKIT_EVAL, str(paths["root"]), str(paths["json"])], out_dir / "out_devkit.json")
        saved.write_text(json.dumps(dev))
    print(f"  devkit TrackingEval         {dev['seconds']:7.2f} s wall  {dev['cpu']:7.2f} s CPU  "
          f"{dev['peak_rss'] / 2**30:5.2f} GB  load {dev['load_before']:.1f} -> {dev['load_after']:.1f}")
    print("  devkit stages: " + ", ".join(f"{k} {v:.1f} s" for k, v in dev["summary"]["stages"].items()))
    if not ours:
        return
    med, cmed = statistics.median(times), statistics.median(cpus)
    print(f"ratio devkit / fpeval, wall: {dev['seconds'] / med:.1f}x (median), {dev['seconds'] / times[-1]:.1f}x "
          f"(slowest), {dev['seconds'] / times[0]:.1f}x (fastest); CPU: {dev['cpu'] / cmed:.1f}x (median)")
    problems = compare(ours[-1]["summary"], dev["summary"])
    print("metrics: identical within 1e-9" if not problems else "METRIC DIFFERENCES:\n" + "\n".join(problems[:20]))


if __name__ == "__main__":
    main()
