"""Precision / recall per cutoff and the AP integration of the op, in its float32 arithmetic.

``ComputeMeanAveragePrecision`` (metrics_utils.cc) for packages >= 1.4 (:func:`average_precision`)
and <= 1.3 (:func:`legacy_average_precision`). Keys, values and the running sum are float32; each
trapezoid term is formed in double and added to the float32 sum (docs/waymo_metrics.md).
"""

from __future__ import annotations

import numpy as np

F32 = np.float32


def precision_recall(tp: np.ndarray, fp: np.ndarray, fn: np.ndarray, sum_ha: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``ToDetectionMetrics``: (precision, recall, precision_ha), each (K,) float32.

    tp, fp, fn: (K,) int; sum_ha: (K,) float32. precision = tp / (tp + fp) (0 if no
    predictions), recall = tp / (tp + fn) (0 if no GT); where recall == 0 both precisions are 1.
    """
    tp = np.asarray(tp, dtype=np.int64)
    pos = tp + np.asarray(fp, dtype=np.int64)
    gts = tp + np.asarray(fn, dtype=np.int64)
    tp32 = tp.astype(F32)
    with np.errstate(divide="ignore", invalid="ignore"):
        precision = np.where(pos > 0, tp32 / pos.astype(F32), F32(0)).astype(F32)
        precision_ha = np.where(pos > 0, np.asarray(sum_ha, dtype=F32) / pos.astype(F32), F32(0)).astype(F32)
        recall = np.where(gts > 0, tp32 / gts.astype(F32), F32(0)).astype(F32)
    zero = recall == 0
    precision[zero] = 1.0
    precision_ha[zero] = 1.0
    return precision, recall, precision_ha


def _integrate(points: list[tuple[np.float32, np.float32]]) -> np.float32:
    ap = F32(0.0)
    for i in range(1, len(points)):
        dr = F32(points[i - 1][1] - points[i][1])
        sp = F32(points[i - 1][0] + points[i][0])
        ap = F32(float(ap) + 0.5 * float(dr) * float(sp))
    return ap


def _walk(rp: dict, last: np.float32, delta: np.float32, tol: np.float32) -> list:
    limit = F32(delta + tol)
    points: list[tuple[np.float32, np.float32]] = []
    max_p = F32(0.0)
    for r in sorted(rp, reverse=True):
        while F32(last - r) > limit:
            last = F32(last - delta)
            points.append((max_p, last))
        max_p = max(rp[r], max_p)
        points.append((max_p, r))
        last = r
    return points


def _recall_map(precision: np.ndarray, recall: np.ndarray, rp: dict) -> dict:
    """``recall_precision[r] = max(recall_precision[r], p)`` over the cutoffs, on top of the
    initial entries ``rp`` (a new key starts at 0, as ``std::map::operator[]``). Vectorised: the
    largest float32 precision of each distinct float32 recall."""
    r = np.asarray(recall, F32)
    keys, inverse = np.unique(r, return_inverse=True)
    best = np.zeros(len(keys), dtype=F32)  # precisions are >= 0
    np.maximum.at(best, inverse.reshape(-1), np.asarray(precision, F32))
    for key, value in zip(keys.tolist(), best.tolist(), strict=True):
        k, v = F32(key), F32(value)
        rp[k] = max(rp.get(k, F32(0.0)), v)
    return rp


def average_precision(precision: np.ndarray, recall: np.ndarray, delta: float = 0.05, tol: float = 1e-6) -> float:
    """AP of packages >= 1.4: the curve stops at the largest observed recall. Returns a float32 value."""
    if len(precision) == 0:
        return 0.0
    rp = _recall_map(precision, recall, {F32(0.0): F32(1.0)})
    points = _walk(rp, min(rp), F32(delta), F32(tol))
    if len(points) >= 2:
        points[-1] = (points[-2][0], points[-1][1])
    return float(_integrate(points))


def legacy_average_precision(precision: np.ndarray, recall: np.ndarray, delta: float = 0.05, tol: float = 1e-6) -> float:
    """AP of packages <= 1.3: a fake point (recall 1, precision 0) and the walk starting at 1."""
    if len(precision) == 0:
        return 0.0
    rp = _recall_map(precision, recall, {F32(0.0): F32(1.0), F32(1.0): F32(0.0)})
    points = _walk(rp, F32(1.0), F32(delta), F32(tol))
    points[-1] = (points[-2][0], points[-1][1])
    return float(_integrate(points))
