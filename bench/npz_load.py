"""What validating every array costs when a predictions .npz is loaded (issue 20, item 3).

    python bench/npz_load.py [--frames F] [--per-frame K] [--repeats R]

``dataset.load`` reads and validates every member, the nuScenes quaternions (``rotation``)
included, which ``score`` used to skip. Printed: the whole load, and the part of it the
quaternions take (their member read plus the finite / unit-norm checks), min / median / max
over the repeats, with the load average.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fpeval import dataset  # noqa: E402
from fpeval.dataset import Meta, make_dataset  # noqa: E402
from fpeval.protocol_data import nuscenes_detection  # noqa: E402


def _stats(times: list[float]) -> str:
    return f"min {min(times):.2f} median {statistics.median(times):.2f} max {max(times):.2f} s"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=6000)
    ap.add_argument("--per-frame", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    n = args.frames * args.per_frame
    rng = np.random.default_rng(0)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    meta = Meta(kind="pred", dataset="nuscenes", box_frame="global", class_names=tuple(nuscenes_detection()["class_names"]))
    ds = make_dataset(meta, {"frame_id": np.array([f"t{i:06d}" for i in range(args.frames)])},
                      {"center": rng.uniform(-50, 50, (n, 3)), "size": rng.uniform(1, 4, (n, 3)), "yaw": rng.uniform(-3, 3, n),
                       "label": rng.integers(0, 10, n).astype(np.int16), "score": rng.uniform(0, 1, n), "rotation": q,
                       "velocity": rng.normal(size=(n, 2))},
                      frame_offsets=np.arange(0, n + 1, args.per_frame))
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "preds.npz")
        dataset.save(ds, path)
        whole, rotation = [], []
        for _ in range(args.repeats):
            t = time.perf_counter()
            dataset.load(path)
            whole.append(time.perf_counter() - t)
            t = time.perf_counter()
            with np.load(path) as npz:
                r = npz["rotation"]
            np.isfinite(r).all(axis=1)
            np.abs(np.linalg.norm(r, axis=1) - 1.0)
            rotation.append(time.perf_counter() - t)
    print(f"{n} boxes: dataset.load {_stats(whole)}; of which the quaternions {_stats(rotation)}; "
          f"load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
