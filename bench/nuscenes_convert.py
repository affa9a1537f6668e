"""Benchmark: ``fpeval convert nuscenes`` against the devkit's ``NuScenes(...)`` table load.

    python bench/nuscenes_convert.py [--cache DIR] [--scenes-train 700 --scenes-val 150]
                                     [--samples 40 --annotations 33] [--split val]

Generates (once, into the cache folder) a trainval-sized synthetic dataroot: 850 official scene
names x 40 samples, ~1.2 M sample_annotation records, LIDAR_TOP key frames + 8..10 sweeps and
the 11 other sensors' key frames (each with its own ego pose). Then runs, each in a fresh
subprocess, with wall time and peak RSS measured by a wrapper process:

* fpeval: ``fpeval convert nuscenes DATAROOT --split SPLIT -o gt.npz`` (this venv), with the
  stdlib JSON parser (``FPEVAL_JSON=stdlib``) and, if installed, orjson (``fpeval[fast]``);
* devkit: ``NuScenes(version, dataroot)`` only (the oracle venv), i.e. the table load and
  reverse index that every devkit evaluation starts with, before ``load_gt`` even runs.

Prints both side by side with the ratios. The devkit needs its oracle venv
(scripts/setup_oracles.sh nuscenes).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ORACLE = Path(os.environ.get("FPEVAL_ORACLE_HOME", Path.home() / ".cache" / "fpeval-oracles")) / "nuscenes" / "bin" / "python"

# A wrapper run as its own process: runs the command, reports wall time and the child's peak RSS.
MEASURE = r"""
import json, resource, subprocess, sys, time
t = time.perf_counter()
p = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
dt = time.perf_counter() - t
ru = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"seconds": dt, "cpu": ru.ru_utime + ru.ru_stime, "peak_rss": ru.ru_maxrss * 1024,
                  "rc": p.returncode, "stderr": p.stderr[-2000:]}))
"""

DEVKIT_LOAD = r"""
import sys
from nuscenes import NuScenes
nusc = NuScenes(version=sys.argv[2], dataroot=sys.argv[1], verbose=False)
print(len(nusc.sample_annotation))
"""


def measure(cmd: list[str], env: dict[str, str] | None = None) -> dict:
    out = subprocess.run([sys.executable, "-c", MEASURE, *cmd], capture_output=True, text=True, check=True,
                         env={**os.environ, **(env or {})})
    res = json.loads(out.stdout)
    if res["rc"] != 0:
        raise SystemExit(f"command failed ({res['rc']}): {' '.join(cmd)}\n{res['stderr']}")
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "fpeval-bench" / "nuscenes-trainval")
    ap.add_argument("--scenes-train", type=int, default=700)
    ap.add_argument("--scenes-val", type=int, default=150)
    ap.add_argument("--samples", type=int, default=40)
    ap.add_argument("--annotations", type=int, default=33)
    ap.add_argument("--split", action="append", default=None, help="split(s) to convert (default: val and train)")
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    splits = args.split or ["val", "train"]

    from fpeval.synthetic_nuscenes import NuScenesSpec, write_dataroot

    spec = NuScenesSpec(version="v1.0-trainval", scenes={"train": args.scenes_train, "val": args.scenes_val},
                        samples_per_scene=args.samples, annotations_per_sample=args.annotations, seed=2024,
                        other_sensors=True, grouped_annotations=False)
    root = args.cache / f"t{args.scenes_train}-v{args.scenes_val}-s{args.samples}-a{args.annotations}"
    marker = root / "counts.json"
    if not marker.exists():
        print(f"generating {root} (once) ...", file=sys.stderr)
        t = time.perf_counter()
        counts = write_dataroot(root, spec)
        marker.write_text(json.dumps(counts))
        print(f"  generated in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    counts = json.loads(marker.read_text())
    table_mb = sum(f.stat().st_size for f in (root / spec.version).glob("*.json")) / 1e6
    print(f"dataroot {root}: {counts['sample']} samples, {counts['sample_annotation']} annotations, "
          f"{counts['sample_data']} sample_data, {counts['ego_pose']} ego poses, {table_mb:.0f} MB of tables")

    fpeval = str(Path(sys.executable).with_name("fpeval"))
    try:
        import orjson  # noqa: F401

        json_impls = ["stdlib", "orjson"]
    except ImportError:
        json_impls = ["stdlib"]
    rows = []
    if not ORACLE.exists():
        raise SystemExit(f"devkit oracle venv missing ({ORACLE}): run scripts/setup_oracles.sh nuscenes")
    for _ in range(args.repeat):
        dev = measure([str(ORACLE), "-c", DEVKIT_LOAD, str(root), spec.version])
        rows.append(("devkit NuScenes(...) load", dev))
        for split in splits:
            out = root.parent / f"bench_{split}_gt.npz"
            for impl in json_impls:
                res = measure([fpeval, "convert", "nuscenes", str(root), "--version", spec.version, "--split", split,
                               "-o", str(out), "--quiet"], env={"FPEVAL_JSON": impl})
                rows.append((f"fpeval convert --split {split} ({impl})", res))
    print(f"{'run':<42} {'wall s':>8} {'CPU s':>8} {'peak RSS':>10}   (CPU: all processes; RSS: largest process)")
    for name, res in rows:
        print(f"{name:<42} {res['seconds']:8.2f} {res['cpu']:8.2f} {res['peak_rss'] / 2**30:7.2f} GB")
    dev_rows = [r for n, r in rows if n.startswith("devkit")]
    dev_t = min(r["seconds"] for r in dev_rows)
    dev_c = min(r["cpu"] for r in dev_rows)
    dev_m = max(r["peak_rss"] for r in dev_rows)
    for split in splits:
        for impl in json_impls:
            res = [r for n, r in rows if n.endswith(f"--split {split} ({impl})")]
            t = min(r["seconds"] for r in res)
            c = min(r["cpu"] for r in res)
            m = max(r["peak_rss"] for r in res)
            print(f"ratio devkit / fpeval ({split}, {impl}): wall {dev_t / t:.2f}x, CPU {dev_c / c:.2f}x, peak RSS {dev_m / m:.2f}x")


if __name__ == "__main__":
    main()
