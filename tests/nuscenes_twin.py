"""Plain-NumPy twins of the nuScenes metric's numba kernels (used only by tests)."""

from __future__ import annotations

import numpy as np


def greedy_match_twin(pred_sample, pred_xy, gt_offsets, gt_xy, dist_ths):
    """Literal transcription of the devkit's ``accumulate`` matching loop (one class).

    For every threshold: each prediction in the given (processing) order scans the GT of its
    sample in table order, skipping taken ones, keeps the first minimal ``np.linalg.norm``
    distance, and matches iff it is ``< dist_th``. Returns (T, P) matched GT rows, -1 = FP.
    """
    match = np.full((len(dist_ths), len(pred_sample)), -1, dtype=np.int64)
    for t, th in enumerate(dist_ths):
        taken = set()
        for k, s in enumerate(pred_sample):
            min_dist, best = np.inf, None
            for g in range(gt_offsets[s], gt_offsets[s + 1]):
                if g in taken:
                    continue
                d = np.linalg.norm(np.array(pred_xy[k]) - np.array(gt_xy[g]))
                if d < min_dist:
                    min_dist, best = d, g
            if min_dist < th:
                taken.add(best)
                match[t, k] = best
    return match
