"""Benchmark: decoding one Waymo frame's LiDAR points from its segment vs the model forward.

    python bench/waymo_points.py [--frames 3] [--repeat 1] [--skip-full]

1. writes a segment of --frames generated frames with real-shaped range images (TOP 64 x 2650,
   four side lasers 200 x 600, both returns, zlib-compressed MatrixFloat, the TOP per-pixel
   pose), filled like real frames (TOP: ~90 % of first-return pixels, ~10 % of second-return
   pixels hit; side lasers: ~15 % / ~2 %; ranges up to 75 m / 20 m), ~250k points a frame;
2. converts it (``read_tfrecords``: the frames' record offsets), then times
   ``segment_frame_points(...).model_input()`` per frame (seek, CRC, zlib, parse, geometry,
   the Det3D tanh rule) after one warm-up call (numba compile / cache load);
3. times the NumPy forward + post-processing (best of --repeat) on frame 0's points with random
   fused weights, for ``tiny_waymo`` (+-12.8 m: most points fall outside its grid) and, unless
   --skip-full, ``waymo_fastpillars_6631`` (+-75.2 m, the real configuration, ~20 s);
4. prints decode seconds per frame next to the forward seconds and the ratio, and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def realistic_frames(n: int, seed: int = 0):
    from tests.waymo_lidar_data import make_frame, range_image

    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        f = make_frame(rng, "bench_segment", i, top=(64, 2650), side=(200, 600), max_range=75.0, top_inclinations=True,
                       translation=(4123.4, -2871.9, 130.2))
        for laser in f.lasers:
            h, w = laser.images[0].shape[:2]
            top = laser.name == 1
            laser.images = [range_image(rng, h, w, 75.0 if top else 20.0, empty=0.05 if top else 0.8),
                            range_image(rng, h, w, 75.0 if top else 20.0, empty=0.85 if top else 0.93)]
        frames.append(f)
    return frames


def forward_seconds(config: str, points: np.ndarray, repeat: int) -> tuple[float, int]:
    from fpeval.model.config import load_config
    from fpeval.model.decode import postprocess
    from fpeval.model.network import FastPillarsNet
    from tests.test_model_forward import random_fused

    cfg = load_config(config)
    net = FastPillarsNet(cfg, random_fused(cfg))
    net.forward(points[:2000])  # compile / cache load outside the timing
    best = float("inf")
    used = 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = net.forward(points)
        postprocess(res.heads, cfg)
        best = min(best, time.perf_counter() - t0)
        used = res.num_points_used
    return best, used


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--skip-full", action="store_true", help="time only the tiny_waymo forward")
    args = ap.parse_args()

    from fpeval.converters import waymo_range_images as wr
    from fpeval.converters.waymo_tfrecord import read_tfrecords
    from tests.waymo_lidar_data import write_segment

    with tempfile.TemporaryDirectory() as tmp:
        seg = write_segment(Path(tmp) / "segment-bench.tfrecord", realistic_frames(args.frames))
        size_mb = seg.stat().st_size / 1e6
        ds = read_tfrecords([seg])
        offsets = [int(o) for o in ds.frames["record_offset"]]
        wr.segment_frame_points(seg, offsets[0]).model_input()  # warm-up
        decode, counts = [], []
        pts0 = None
        for off in offsets:
            t0 = time.perf_counter()
            pts = wr.segment_frame_points(seg, off).model_input()
            decode.append(time.perf_counter() - t0)
            counts.append(len(pts))
            pts0 = pts if pts0 is None else pts0
    forwards = {"tiny_waymo": forward_seconds("tiny_waymo", pts0, args.repeat)}
    if not args.skip_full:
        forwards["waymo_fastpillars_6631"] = forward_seconds("waymo_fastpillars_6631", pts0, args.repeat)
    load = os.getloadavg()
    print(f"segment: {args.frames} frames, {size_mb:.1f} MB; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(f"{'frame':>5} {'points':>8} {'decode s':>9}")
    for i, (d, c) in enumerate(zip(decode, counts, strict=True)):
        print(f"{i:>5} {c:>8} {d:>9.3f}")
    mean = float(np.mean(decode))
    for name, (sec, used) in forwards.items():
        print(f"forward + post {name}: {sec:.3f} s ({used} points in its grid); decode / forward = {mean / sec:.1%}")
    print(json.dumps({"decode_seconds": decode, "points": counts, "segment_mb": size_mb, "load_average": load,
                      "forward_seconds": {k: v[0] for k, v in forwards.items()},
                      "points_in_grid": {k: v[1] for k, v in forwards.items()}}))


if __name__ == "__main__":
    main()
