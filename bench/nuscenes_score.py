"""Benchmark: ``fpeval score`` (nuScenes) against the devkit's ``DetectionEval`` on the same data.

    python bench/nuscenes_score.py [--cache DIR] [--scenes 150 --samples 40 --annotations 40]
                                   [--preds 400] [--repeat 2] [--skip-devkit]

Generates once into the cache folder: a val-sized synthetic dataroot (150 official val scene
names x 40 samples = 6000 samples, LIDAR_TOP key frames), its converted GT npz, a results JSON
with ~400 predictions per sample (noisy copies of the GT plus low-score false positives, scores
with 2 decimals so ties are common) and that results file converted to a predictions npz.

Then measures, each in a fresh process with wall time and peak RSS taken by a wrapper process:

* fpeval from the npz: ``fpeval score preds.npz gt.npz --json`` (the whole process);
* fpeval from the results JSON: ``fpeval score results.json gt.npz --json``;
* devkit: ``NuScenes(...)`` + ``DetectionEval(...)`` construction + ``evaluate()`` in the
  oracle venv (what the official ``evaluate.py`` does, minus plotting and file output).

The devkit takes minutes at this size; run the script in the background and poll its output.
Prints the table, the ratios devkit / fpeval, and checks that every AP is identical and every
TP error and NDS agree within 1e-9.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ORACLE = Path(os.environ.get("FPEVAL_ORACLE_HOME", Path.home() / ".cache" / "fpeval-oracles")) / "nuscenes" / "bin" / "python"

# Runs the command as its own child, reports wall time, the child's peak RSS and its stdout file.
MEASURE = r"""
import json, resource, subprocess, sys, time
out = sys.argv[1]
t = time.perf_counter()
with open(out, "w") as fh:
    p = subprocess.run(sys.argv[2:], stdout=fh, stderr=subprocess.PIPE, text=True)
dt = time.perf_counter() - t
rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
print(json.dumps({"seconds": dt, "peak_rss": rss, "rc": p.returncode, "stderr": p.stderr[-2000:]}))
"""

DEVKIT_EVAL = r"""
import json, sys, tempfile, time
t0 = time.perf_counter()
from nuscenes import NuScenes
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.detection.evaluate import DetectionEval
nusc = NuScenes(version="v1.0-trainval", dataroot=sys.argv[1], verbose=False)
t1 = time.perf_counter()
with tempfile.TemporaryDirectory() as tmp:
    ev = DetectionEval(nusc, config=config_factory("detection_cvpr_2019"), result_path=sys.argv[2],
                       eval_set="val", output_dir=tmp, verbose=False)
    t2 = time.perf_counter()
    metrics, md = ev.evaluate()
t3 = time.perf_counter()
summary = metrics.serialize()
summary["meta"] = ev.meta.copy()
summary["stages"] = {"import+NuScenes": t1 - t0, "DetectionEval()": t2 - t1, "evaluate()": t3 - t2}
print(json.dumps(summary))
"""


def start(cmd: list[str], out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", MEASURE, str(out), *cmd], stdout=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen, what: str) -> dict:
    stdout, _ = proc.communicate()
    res = json.loads(stdout)
    if res["rc"] != 0:
        raise SystemExit(f"{what} failed ({res['rc']}):\n{res['stderr']}")
    return res


def prepare(args) -> dict[str, Path]:
    from fpeval import dataset
    from fpeval.converters.nuscenes_results import read_results
    from fpeval.synthetic_nuscenes import (
        NuScenesSpec,
        ResultsSpec,
        synthetic_results,
        write_dataroot,
        write_results,
    )

    base = args.cache / f"v{args.scenes}-s{args.samples}-a{args.annotations}"
    root = base / "dataroot"
    paths = {"root": root, "gt": base / "gt.npz", "json": base / f"results_p{args.preds}.json", "npz": base / f"preds_p{args.preds}.npz"}
    spec = NuScenesSpec(version="v1.0-trainval", scenes={"val": args.scenes}, samples_per_scene=args.samples,
                        annotations_per_sample=args.annotations, seed=2025, grouped_annotations=False)
    fpeval = str(Path(sys.executable).with_name("fpeval"))
    if not (root / "counts.json").exists():
        print(f"generating {root} (once) ...", file=sys.stderr, flush=True)
        counts = write_dataroot(root, spec)
        (root / "counts.json").write_text(json.dumps(counts))
    if not paths["gt"].exists():
        subprocess.run([fpeval, "convert", "nuscenes", str(root), "--version", "v1.0-trainval", "--split", "val", "-o", str(paths["gt"]), "-q"], check=True)
    if not paths["json"].exists():
        print(f"generating {paths['json']} (once) ...", file=sys.stderr, flush=True)
        gt = dataset.load(paths["gt"])
        per_sample_gt = gt.num_boxes / gt.num_frames
        fps = max(0.0, args.preds - 0.9 * per_sample_gt)
        doc = synthetic_results(gt, ResultsSpec(seed=7, false_positives=fps, score_decimals=2))
        write_results(paths["json"], doc)
    if not paths["npz"].exists():
        gt = dataset.load(paths["gt"])
        dataset.save(read_results(paths["json"], gt), paths["npz"])
    return paths


def compare(ours: dict, theirs: dict) -> list[str]:
    problems = []
    for c, aps in theirs["label_aps"].items():
        for th, ap in aps.items():
            if ours["label_aps"][c][th] != ap:
                problems.append(f"AP {c}@{th}: {ours['label_aps'][c][th]} vs {ap}")
        for m, e in theirs["label_tp_errors"][c].items():
            o = ours["label_tp_errors"][c][m]
            if (e is None or (isinstance(e, float) and math.isnan(e))) != (o is None):
                problems.append(f"{c} {m}: NaN position differs")
            elif o is not None and abs(o - e) > 1e-9:
                problems.append(f"{c} {m}: {o} vs {e}")
    if abs(ours["nd_score"] - theirs["nd_score"]) > 1e-9:
        problems.append(f"NDS {ours['nd_score']} vs {theirs['nd_score']}")
    return problems


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "fpeval-bench" / "nuscenes-score")
    ap.add_argument("--scenes", type=int, default=150)
    ap.add_argument("--samples", type=int, default=40)
    ap.add_argument("--annotations", type=int, default=40)
    ap.add_argument("--preds", type=int, default=400, help="predictions per sample in the results JSON")
    ap.add_argument("--repeat", type=int, default=3, help="fpeval runs from the npz (the best is reported)")
    ap.add_argument("--json-repeat", type=int, default=1, help="fpeval runs from the results JSON")
    ap.add_argument("--skip-devkit", action="store_true")
    ap.add_argument("--reuse-devkit", action="store_true",
                    help="take the devkit's figures from the last full run (saved in the cache) instead of rerunning it")
    args = ap.parse_args()
    paths = prepare(args)
    out_dir = paths["gt"].parent
    n_json = paths["json"].stat().st_size / 1e6
    from fpeval import dataset

    gt = dataset.load(paths["gt"])
    pred = dataset.load(paths["npz"])
    print(f"{gt.num_frames} samples, {gt.num_boxes} GT boxes, {pred.num_boxes} predictions "
          f"({pred.num_boxes / pred.num_frames:.0f} per sample), results JSON {n_json:.0f} MB", flush=True)
    del gt, pred

    fpeval = str(Path(sys.executable).with_name("fpeval"))
    rows: dict[str, list[dict]] = {"fpeval score preds.npz": [], "fpeval score results.json": []}
    plan = [("fpeval score preds.npz", paths["npz"])] * args.repeat + [("fpeval score results.json", paths["json"])] * args.json_repeat
    for name, src in plan:
        out = out_dir / f"out_{'npz' if src.suffix == '.npz' else 'json'}.json"
        res = finish(start([fpeval, "score", str(src), str(paths["gt"]), "--json", "-q"], out), name)
        res["summary"] = json.loads(out.read_text())
        rows[name].append(res)
        print(f"  {name:<28} {res['seconds']:7.2f} s  {res['peak_rss'] / 2**30:5.2f} GB", flush=True)
    saved = out_dir / "devkit_run.json"
    if args.reuse_devkit and saved.exists():
        rows["devkit NuScenes + DetectionEval (saved run)"] = [json.loads(saved.read_text())]
    elif not args.skip_devkit:
        if not ORACLE.exists():
            raise SystemExit(f"devkit oracle venv missing ({ORACLE}): run scripts/setup_oracles.sh nuscenes")
        print("devkit DetectionEval running (minutes) ...", flush=True)
        out = out_dir / "out_devkit.json"
        proc = start([str(ORACLE), "-c", DEVKIT_EVAL, str(paths["root"]), str(paths["json"])], out)
        t = time.perf_counter()
        while proc.poll() is None:
            time.sleep(10)
            print(f"  ... {time.perf_counter() - t:.0f} s", flush=True)
        res = finish(proc, "devkit")
        res["summary"] = json.loads(out.read_text())
        rows["devkit NuScenes + DetectionEval"] = [res]
        saved.write_text(json.dumps(res))

    print(f"\n{'run':<34} {'seconds':>9} {'peak RSS':>10}   mAP      NDS")
    best = {}
    for name, runs in rows.items():
        if not runs:
            continue
        r = min(runs, key=lambda r: r["seconds"])
        best[name] = r
        print(f"{name:<34} {r['seconds']:9.2f} {r['peak_rss'] / 2**30:8.2f} GB   {r['summary']['mean_ap']:.4f}   {r['summary']['nd_score']:.4f}")
    dev = best.get("devkit NuScenes + DetectionEval") or best.get("devkit NuScenes + DetectionEval (saved run)")
    if dev is not None:
        print("devkit stages: " + ", ".join(f"{k} {v:.1f} s" for k, v in dev["summary"]["stages"].items()))
        for name in [n for n in ("fpeval score preds.npz", "fpeval score results.json") if n in best]:
            print(f"ratio devkit / {name}: {dev['seconds'] / best[name]['seconds']:.1f}x time, "
                  f"{dev['peak_rss'] / best[name]['peak_rss']:.1f}x peak RSS")
            problems = compare(best[name]["summary"], dev["summary"])
            print(f"numbers vs devkit ({name}): " + ("identical APs, TP errors / NDS within 1e-9" if not problems else "; ".join(problems[:5])))
    if "fpeval score preds.npz" not in best or "fpeval score results.json" not in best:
        return
    a, b = best["fpeval score preds.npz"]["summary"], best["fpeval score results.json"]["summary"]
    print("npz vs results JSON: " + ("same numbers" if a["label_aps"] == b["label_aps"] and a["nd_score"] == b["nd_score"] else "DIFFERENT"))


if __name__ == "__main__":
    main()
