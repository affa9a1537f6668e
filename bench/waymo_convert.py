"""Reading a Waymo Objects .bin: fpeval vs the official protos, on the same file, same script.

fpeval: `read_objects` in-process (numba decoder, warm cache) and `read_objects(engine="protobuf")`,
plus the whole `fpeval convert waymo` process (which also writes the compressed .npz).
Official: the waymo oracle venv's `metrics_pb2.Objects.ParseFromString` plus the field loop any
user needs to get arrays. Prints the times and the ratios.

    python bench/waymo_convert.py [--frames 4000] [--preds 200]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

OFFICIAL = r"""
import sys, time, numpy as np
from waymo_open_dataset.protos import metrics_pb2
t = time.perf_counter()
objs = metrics_pb2.Objects()
with open(sys.argv[1], "rb") as f:
    objs.ParseFromString(f.read())
rows = []
for o in objs.objects:
    b = o.object.box
    rows.append((b.center_x, b.center_y, b.center_z, b.length, b.width, b.height, b.heading,
                 o.object.type, o.score, o.context_name, o.frame_timestamp_micros))
arr = np.array([r[:9] for r in rows])
print(len(rows), time.perf_counter() - t)
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=4000)
    ap.add_argument("--preds", type=float, default=200.0)
    args = ap.parse_args()
    from fpeval.converters.waymo_objects import write_objects
    from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions

    oracle = Path(os.environ.get("FPEVAL_ORACLE_HOME", Path.home() / ".cache" / "fpeval-oracles")) / "waymo" / "bin" / "python"
    with tempfile.TemporaryDirectory() as tmp:
        spec = SceneSpec(frames=args.frames, gt_per_frame=60, pred_per_frame=args.preds, seed=1)
        pred = synthetic_predictions(synthetic_ground_truth(spec), spec)
        path = write_objects(pred, Path(tmp) / "preds.bin")[0]  # also compiles / loads the numba cache
        t = time.perf_counter()
        path = write_objects(pred, Path(tmp) / "preds.bin")[0]
        t_write = time.perf_counter() - t
        t = time.perf_counter()
        write_objects(pred, Path(tmp) / "preds_rt.bin", engine="protobuf")
        t_write_rt = time.perf_counter() - t
        print(f"{pred.num_boxes} predictions, {path.stat().st_size / 1e6:.1f} MB")
        print(f"fpeval write_objects: numba encoder {t_write:.2f} s, protobuf runtime engine {t_write_rt:.2f} s")
        from fpeval.converters.waymo_objects import read_objects

        read_objects([path])  # compile / load the numba cache
        t = time.perf_counter()
        read_objects([path])
        t_read = time.perf_counter() - t
        t = time.perf_counter()
        read_objects([path], engine="protobuf")
        t_runtime = time.perf_counter() - t
        print(f"fpeval read_objects: numba decoder {t_read:.2f} s, protobuf runtime engine {t_runtime:.2f} s")
        cmd = [sys.executable, "-c", "from fpeval.cli import entry; entry()", "convert", "waymo", str(path), "-o", str(Path(tmp) / "p.npz"), "-q"]
        subprocess.run(cmd, check=True)  # warm the numba cache
        t = time.perf_counter()
        subprocess.run(cmd, check=True)
        t_fpeval = time.perf_counter() - t
        print(f"fpeval convert waymo (whole process, incl. writing the .npz): {t_fpeval:.2f} s")
        if not oracle.exists():
            print("official protos: oracle venv absent (scripts/setup_oracles.sh waymo)")
            return
        out = subprocess.run([str(oracle), "-c", OFFICIAL, str(path)], check=True, capture_output=True, text=True).stdout.split()
        t_official = float(out[1])
        print(f"official metrics_pb2 parse + field loop (in-process, excluding imports): {t_official:.2f} s")
        print(f"ratio official / fpeval read_objects: {t_official / t_read:.1f}x")
        print(f"ratio official / whole fpeval convert process: {t_official / t_fpeval:.1f}x")


if __name__ == "__main__":
    main()
