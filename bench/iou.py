"""Benchmark of metrics.iou.

    python bench/iou.py [--pairs N] [--scene M] [--repeats R]

(a) overlapping pairs per second: the numba aligned 3D kernel against shapely 2's vectorised
    ``shapely.intersection`` + ``shapely.area`` on the same pairs (polygons built inside the
    timed region, since the kernel builds its corners too);
(b) the pairwise 3D matrix of a Waymo-like M x M scene: the pruned matrix against all M x M
    pairs through the aligned kernel (np.repeat / np.tile), results asserted equal.

Timings are the best of several repeats after a warm-up call (numba compilation excluded).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import shapely

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fpeval.metrics.iou import iou_3d_aligned, iou_3d_matrix, iou_3d_sparse  # noqa: E402
from tests.iou_reference import waymo_like_scene  # noqa: E402


def best_of(
    fn: Callable[[], object], repeats: int, warmup: Callable[[], object] | None = None
) -> tuple[float, object]:
    # Warm-up: numba compilation / cache load, first-touch allocations.
    (warmup or fn)()
    best = float("inf")
    result = None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - start)
    return best, result


def overlapping_pairs(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Vehicle-sized boxes and a jittered copy of each: nearly all pairs overlap."""
    a = np.column_stack([
        rng.uniform(-75.0, 75.0, (n, 2)),
        rng.uniform(0.5, 1.5, n),
        rng.uniform(3.5, 5.5, n),
        rng.uniform(1.7, 2.2, n),
        rng.uniform(1.4, 2.0, n),
        rng.uniform(-np.pi, np.pi, n),
    ])
    b = a.copy()
    b[:, :2] += rng.normal(0.0, 0.4, (n, 2))
    b[:, 2] += rng.normal(0.0, 0.2, n)
    b[:, 3:6] *= rng.uniform(0.85, 1.15, (n, 3))
    b[:, 6] += rng.normal(0.0, 0.2, n)
    return a, b


def shapely_iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The straightforward shapely 2 way: corners in numpy, GEOS for the overlap."""

    def corners(boxes: np.ndarray) -> np.ndarray:
        cos, sin = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
        hl, hw = 0.5 * boxes[:, 3], 0.5 * boxes[:, 4]
        x = boxes[:, 0, None] + np.array([1, -1, -1, 1]) * (hl * cos)[:, None] \
            - np.array([1, 1, -1, -1]) * (hw * sin)[:, None]
        y = boxes[:, 1, None] + np.array([1, -1, -1, 1]) * (hl * sin)[:, None] \
            + np.array([1, 1, -1, -1]) * (hw * cos)[:, None]
        return np.stack([x, y], axis=-1)

    area = shapely.area(
        shapely.intersection(shapely.polygons(corners(a)), shapely.polygons(corners(b)))
    )
    lo = np.maximum(a[:, 2] - 0.5 * a[:, 5], b[:, 2] - 0.5 * b[:, 5])
    hi = np.minimum(a[:, 2] + 0.5 * a[:, 5], b[:, 2] + 0.5 * b[:, 5])
    inter = area * np.maximum(hi - lo, 0.0)
    union = a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - inter
    return np.clip(inter / union, 0.0, 1.0)


def dense_all_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    m, n = a.shape[0], b.shape[0]
    return iou_3d_aligned(np.repeat(a, n, axis=0), np.tile(b, (m, 1))).reshape(m, n)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=200_000, help="overlapping pairs in (a)")
    parser.add_argument("--scene", type=int, default=1000, help="boxes per side in (b)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)

    a, b = overlapping_pairs(rng, args.pairs)
    t_numba, ours = best_of(lambda: iou_3d_aligned(a, b), args.repeats)
    t_shapely, theirs = best_of(
        lambda: shapely_iou_3d(a, b), max(1, args.repeats // 2),
        warmup=lambda: shapely_iou_3d(a[:1000], b[:1000]),
    )
    overlapping = float(np.mean(ours > 0))
    print(f"(a) {args.pairs} pairs, {overlapping:.1%} overlapping, "
          f"max |numba - shapely| = {np.max(np.abs(ours - theirs)):.2e}")
    print(f"    numba aligned kernel : {args.pairs / t_numba / 1e6:8.2f} M pairs/s "
          f"({t_numba * 1e9 / args.pairs:7.1f} ns/pair)")
    print(f"    shapely 2 vectorised : {args.pairs / t_shapely / 1e6:8.2f} M pairs/s "
          f"({t_shapely * 1e9 / args.pairs:7.1f} ns/pair)")
    print(f"    speed-up             : {t_shapely / t_numba:8.1f}x")

    gt, pred = waymo_like_scene(rng, args.scene, args.scene)
    t_pruned, matrix = best_of(lambda: iou_3d_matrix(pred, gt), args.repeats)
    t_sparse, sparse = best_of(lambda: iou_3d_sparse(pred, gt), args.repeats)
    t_dense, dense = best_of(lambda: dense_all_pairs(pred, gt), max(1, args.repeats // 2))
    assert np.array_equal(matrix, dense), "pruned matrix differs from the all-pairs matrix"
    n_nonzero = sparse[2].size
    print(f"(b) {args.scene} x {args.scene} Waymo-like scene (±75 m, 30% FP): "
          f"{n_nonzero} nonzero pairs ({n_nonzero / matrix.size:.3%}), results equal")
    print(f"    pruned iou_3d_matrix : {t_pruned * 1e3:8.2f} ms")
    print(f"    pruned iou_3d_sparse : {t_sparse * 1e3:8.2f} ms")
    print(f"    all pairs (aligned)  : {t_dense * 1e3:8.2f} ms")
    print(f"    speed-up (matrix)    : {t_dense / t_pruned:8.1f}x")


if __name__ == "__main__":
    main()
