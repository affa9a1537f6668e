"""Benchmark: reading an mmdetection3d 1.x results.pkl without torch against ``pickle.load`` with torch.

    python bench/framework_pickles.py [--frames 6019] [--boxes 300] [--repeat 3]

Writes once (tests/pickle_writers.py, the bytes ``mmengine.dump`` writes) a results.pkl of
``--frames`` entries, each ``pred_instances_3d`` with ``--boxes`` (N, 9) LiDAR boxes, scores and
labels plus the metainfo (``pcd_rotation`` tensor, ``box_mode_3d`` enum, ...). Then, on the same
file, ``--repeat`` times each:

* fpeval: the restricted unpickler (``fpeval.converters.framework_pickles.load_pickle``: tensors
  rebuilt as NumPy arrays, nothing of the file run);
* reference: ``pickle.load`` in the torch oracle venv (real torch tensors; mmdetection3d's box
  class and enum stood in by plain classes of the same names, as tests/oracles does).

Prints min / median / max seconds of each, the ratio of the medians and the load average.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TORCH = Path(os.environ.get("FPEVAL_ORACLE_HOME", Path.home() / ".cache" / "fpeval-oracles")) / "torch" / "bin" / "python"

TORCH_LOAD = r"""
import enum, pickle, sys, time, types
import torch
pkg = "mmdet3d.structures.bbox_3d"
parts = pkg.split(".")
for i in range(len(parts)):
    sys.modules.setdefault(".".join(parts[: i + 1]), types.ModuleType(".".join(parts[: i + 1])))
for mod, name in (("lidar_box3d", "LiDARInstance3DBoxes"), ("cam_box3d", "CameraInstance3DBoxes"), ("depth_box3d", "DepthInstance3DBoxes")):
    m = types.ModuleType(f"{pkg}.{mod}")
    setattr(m, name, type(name, (), {"__module__": m.__name__}))
    sys.modules[m.__name__] = m
mm = types.ModuleType(f"{pkg}.box_3d_mode")
mm.Box3DMode = enum.IntEnum("Box3DMode", {"LIDAR": 0, "CAM": 1, "DEPTH": 2})
mm.Box3DMode.__module__ = mm.__name__
sys.modules[mm.__name__] = mm
times = []
for _ in range(int(sys.argv[2])):
    t = time.perf_counter()
    with open(sys.argv[1], "rb") as f:
        obj = pickle.load(f)
    times.append(time.perf_counter() - t)
    del obj
print(" ".join(map(str, times)))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=6019)
    ap.add_argument("--boxes", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    from fpeval.converters.framework_pickles import load_pickle
    from tests.pickle_writers import mmdet3d_results

    rng = np.random.default_rng(0)
    frames = [{"tensor": rng.normal(size=(args.boxes, 9)).astype(np.float32),
               "scores": rng.uniform(size=args.boxes).astype(np.float32), "labels": rng.integers(0, 10, args.boxes),
               "sample_idx": i, "lidar_path": f"samples/LIDAR_TOP/f{i}.pcd.bin"} for i in range(args.frames)]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "results.pkl"
        path.write_bytes(mmdet3d_results(frames))
        size = path.stat().st_size
        ours = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            obj = load_pickle(str(path), "results.pkl")
            ours.append(time.perf_counter() - t)
            assert len(obj) == args.frames
            del obj
        ref = None
        if TORCH.exists():
            out = subprocess.run([str(TORCH), "-c", TORCH_LOAD, str(path), str(args.repeat)], capture_output=True, text=True,
                                 check=True).stdout
            ref = [float(x) for x in out.split()]
    load = os.getloadavg()
    print(f"results.pkl: {args.frames} entries x {args.boxes} boxes, {size / 1e6:.1f} MB; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(f"fpeval (no torch)      min {min(ours):7.2f}  median {statistics.median(ours):7.2f}  max {max(ours):7.2f} s")
    if ref:
        print(f"pickle.load with torch min {min(ref):7.2f}  median {statistics.median(ref):7.2f}  max {max(ref):7.2f} s")
        print(f"fpeval / torch (medians): {statistics.median(ours) / statistics.median(ref):.2f}x")
    else:
        print(f"torch oracle venv not found at {TORCH}: reference skipped")


if __name__ == "__main__":
    main()
