"""The devkit's ``accumulate`` / ``calc_ap`` / ``calc_tp`` on arrays.

Matching is greedy per (class, threshold): predictions in descending score, equal scores LATER
box first (the devkit sorts ``(score, index)`` tuples ascending and reverses); each takes the
nearest untaken GT of its sample (strict ``<``, so on equal distance the first GT in table order
wins) and matches iff that distance is ``< dist_th`` (strict). Samples are independent, so the
kernel loops over predictions in global order and scans only the GT of the prediction's sample.
Curves, AP and TP errors then use the same NumPy calls as the devkit, for bit-identical APs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from fpeval.metrics.nuscenes.data import EvalArrays

NELEM = 101  # DetectionMetricData.nelem
TP_ERROR_KEYS = ("trans_err", "vel_err", "scale_err", "orient_err", "attr_err")  # details order


@njit(cache=True, nogil=True)
def greedy_match(
    pred_sample: np.ndarray, pred_xy: np.ndarray, gt_offsets: np.ndarray, gt_xy: np.ndarray, dist_ths: np.ndarray
) -> np.ndarray:
    """Greedy centre-distance matching of one class, for every threshold.

    pred_sample: (P,) int64 sample row of each prediction, in processing order
    pred_xy:     (P, 2) float64 prediction centres x, y
    gt_offsets:  (S+1,) int64 CSR: GT rows of sample s are gt_offsets[s]:gt_offsets[s+1]
    gt_xy:       (G, 2) float64 GT centres x, y, table order within each sample
    dist_ths:    (T,) float64
    returns      (T, P) int64 matched GT row per prediction, -1 for a false positive
    """
    n_pred = pred_sample.shape[0]
    n_th = dist_ths.shape[0]
    match = np.full((n_th, n_pred), -1, dtype=np.int64)
    taken = np.zeros(gt_xy.shape[0], dtype=np.bool_)
    for t in range(n_th):
        taken[:] = False
        th = dist_ths[t]
        for k in range(n_pred):
            s = pred_sample[k]
            px = pred_xy[k, 0]
            py = pred_xy[k, 1]
            best = np.inf
            best_g = -1
            for g in range(gt_offsets[s], gt_offsets[s + 1]):
                if taken[g]:
                    continue
                dx = px - gt_xy[g, 0]
                dy = py - gt_xy[g, 1]
                d = np.sqrt(dx * dx + dy * dy)  # np.linalg.norm of a 2-vector, as center_distance
                if d < best:
                    best = d
                    best_g = g
            if best < th:
                taken[best_g] = True
                match[t, k] = best_g
    return match


class ConfidenceOrderError(ValueError):
    """The interpolated confidence is not descending: the devkit's ``DetectionMetricData`` asserts
    it is, so the official evaluation stops there. Happens with negative scores (a missing
    ``detection_score`` is -1.0) followed by the ``right=0`` tail past the maximum recall."""


def warm_up() -> None:
    """Load (or compile) the matching kernel now, with the argument types of the real call.

    The CLI runs this on a thread while it reads the input files, hiding numba's start-up.
    """
    greedy_match(np.zeros(1, np.int64), np.zeros((1, 2)), np.zeros(2, np.int64), np.zeros((1, 2)), np.ones(1))


@dataclass
class MetricData:
    """The devkit's ``DetectionMetricData``: eight (101,) float64 curves."""

    recall: np.ndarray
    precision: np.ndarray
    confidence: np.ndarray
    trans_err: np.ndarray
    vel_err: np.ndarray
    scale_err: np.ndarray
    orient_err: np.ndarray
    attr_err: np.ndarray

    @classmethod
    def no_predictions(cls) -> MetricData:
        ones = np.ones(NELEM)
        return cls(np.linspace(0, 1, NELEM), np.zeros(NELEM), np.zeros(NELEM), ones, ones.copy(), ones.copy(), ones.copy(), ones.copy())

    @property
    def max_recall_ind(self) -> int:
        """Last index with non-zero confidence (0 if none)."""
        nz = np.nonzero(self.confidence)[0]
        return int(nz[-1]) if len(nz) else 0

    def serialize(self) -> dict[str, list[float]]:
        """The devkit's ``DetectionMetricData.serialize()`` key order."""
        return {k: getattr(self, k).tolist() for k in ("recall", "precision", "confidence", *TP_ERROR_KEYS)}


def cummean(x: np.ndarray) -> np.ndarray:
    """NaN-aware cumulative mean (devkit ``cummean``): all-NaN -> ones; leading NaNs -> 0."""
    if np.isnan(x).sum() == len(x):
        return np.ones(len(x))
    sum_vals = np.nancumsum(x.astype(float))
    count_vals = np.cumsum(~np.isnan(x))
    return np.divide(sum_vals, count_vals, out=np.zeros_like(sum_vals), where=count_vals != 0)


def angle_diff(x: np.ndarray, y: np.ndarray, period: float) -> np.ndarray:
    """Signed smallest angle from y to x (devkit ``angle_diff``, vectorised; np.mod == Python %)."""
    diff = np.mod(x - y + period / 2, period) - period / 2
    return np.where(diff > np.pi, diff - 2 * np.pi, diff)


def processing_order(score: np.ndarray) -> np.ndarray:
    """(P,) int64: descending score, ties LATER index first (the devkit's reversed tuple sort)."""
    return np.argsort(score, kind="stable")[::-1]


@dataclass
class ClassBoxes:
    """Filtered boxes of one class, as rows into the two sides' :class:`EvalArrays`.

    gt_rows:    (G,) int64 GT rows grouped by sample, table order within a sample
    gt_offsets: (S+1,) int64 CSR over samples into ``gt_rows``
    pred_rows:  (P,) int64 prediction rows in processing order (descending score, later first)
    """

    gt: EvalArrays
    gt_rows: np.ndarray
    gt_offsets: np.ndarray
    pred: EvalArrays
    pred_rows: np.ndarray
    _yaw: tuple[np.ndarray, np.ndarray] | None = None
    _score: np.ndarray | None = None

    def yaws(self, match: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(G,) GT yaw and (P,) prediction yaw (NaN where never matched), computed once per class.

        match: (T, P) from :meth:`match`; only predictions matched at some threshold need a yaw.
        """
        if self._yaw is None:
            pred_yaw = np.full(len(self.pred_rows), np.nan)
            used = np.flatnonzero((match >= 0).any(axis=0))
            pred_yaw[used] = self.pred.yaw_at(self.pred_rows[used])
            self._yaw = (self.gt.yaw_at(self.gt_rows), pred_yaw)
        return self._yaw

    @property
    def npos(self) -> int:
        return int(len(self.gt_rows))

    @property
    def pred_score(self) -> np.ndarray:
        """(P,) scores in processing order (gathered once per class)."""
        if self._score is None:
            self._score = self.pred.score[self.pred_rows]
        return self._score

    def match(self, dist_ths: np.ndarray) -> np.ndarray:
        """(T, P) matched class-local GT index (into ``gt_rows``) per prediction, -1 = FP."""
        if len(self.pred_rows) == 0 or self.npos == 0:
            return np.full((len(dist_ths), len(self.pred_rows)), -1, dtype=np.int64)
        return greedy_match(
            np.ascontiguousarray(self.pred.sample[self.pred_rows], dtype=np.int64),
            np.ascontiguousarray(self.pred.center[self.pred_rows, :2], dtype=np.float64),
            np.ascontiguousarray(self.gt_offsets, dtype=np.int64),
            np.ascontiguousarray(self.gt.center[self.gt_rows, :2], dtype=np.float64),
            np.ascontiguousarray(dist_ths, dtype=np.float64),
        )


def match_errors(
    boxes: ClassBoxes, pred_k: np.ndarray, gt_k: np.ndarray, period: float, yaws: tuple[np.ndarray, np.ndarray] | None = None
) -> dict[str, np.ndarray]:
    """The five TP errors of matched pairs (devkit ``accumulate`` step 7), in match order.

    pred_k / gt_k: positions in ``boxes.pred_rows`` / ``boxes.gt_rows``; ``yaws``: the
    per-position yaws of :meth:`ClassBoxes.yaws` (computed here when not given).
    """
    pr, gr = boxes.pred_rows[pred_k], boxes.gt_rows[gt_k]
    p, g = boxes.pred, boxes.gt
    pc, gc = p.center[pr], g.center[gr]
    dx, dy = pc[:, 0] - gc[:, 0], pc[:, 1] - gc[:, 1]
    trans = np.sqrt(dx * dx + dy * dy)
    dv = p.velocity[pr] - g.velocity[gr]
    vel = np.sqrt(dv[:, 0] * dv[:, 0] + dv[:, 1] * dv[:, 1])
    gs, ps = g.size[gr], p.size[pr]
    mins = np.minimum(gs, ps)
    inter = mins[:, 0] * mins[:, 1] * mins[:, 2]
    union = gs[:, 0] * gs[:, 1] * gs[:, 2] + ps[:, 0] * ps[:, 1] * ps[:, 2] - inter
    scale = 1 - inter / union
    if yaws is None:
        gt_yaw, pred_yaw = g.yaw_at(gr), p.yaw_at(pr)
    else:
        gt_yaw, pred_yaw = yaws[0][gt_k], yaws[1][pred_k]
    orient = np.abs(angle_diff(gt_yaw, pred_yaw, period))
    ga, pa = g.attribute[gr], p.attribute[pr]
    attr = np.where(ga < 0, np.nan, 1 - (ga == pa).astype(np.float64))
    return {"trans_err": trans, "vel_err": vel, "scale_err": scale, "orient_err": orient, "attr_err": attr}


def accumulate(
    boxes: ClassBoxes, match: np.ndarray, period: float, yaws: tuple[np.ndarray, np.ndarray] | None = None
) -> MetricData:
    """One (class, threshold): PR / confidence curves and TP-error curves (devkit ``accumulate``).

    match: (P,) int64 matched class-local GT index per prediction in processing order (-1 = FP).
    """
    npos = boxes.npos
    if npos == 0:
        return MetricData.no_predictions()
    is_tp = match >= 0
    if not is_tp.any():
        return MetricData.no_predictions()
    tp = np.cumsum(is_tp.astype(np.int64)).astype(float)
    fp = np.cumsum((~is_tp).astype(np.int64)).astype(float)
    conf = boxes.pred_score
    prec = tp / (fp + tp)
    rec = tp / float(npos)
    rec_interp = np.linspace(0, 1, NELEM)
    prec = np.interp(rec_interp, rec, prec, right=0)
    conf_i = np.interp(rec_interp, rec, conf, right=0)
    if not (conf_i[:-1] >= conf_i[1:]).all():
        raise ConfidenceOrderError(f"lowest matched score {conf[is_tp][-1]!r}")

    pred_rows = np.flatnonzero(is_tp)
    errors = match_errors(boxes, pred_rows, match[pred_rows], period, yaws)
    match_conf = conf[pred_rows]
    curves = {}
    for key in TP_ERROR_KEYS:
        tmp = cummean(errors[key])
        curves[key] = np.interp(conf_i[::-1], match_conf[::-1], tmp[::-1])[::-1]
    return MetricData(recall=rec_interp, precision=prec, confidence=conf_i, **curves)


def calc_ap(md: MetricData, min_recall: float, min_precision: float) -> float:
    """devkit ``calc_ap``: mean of max(precision - min_precision, 0) above min_recall, rescaled."""
    prec = np.copy(md.precision)
    prec = prec[round(100 * min_recall) + 1:]
    prec -= min_precision
    prec[prec < 0] = 0
    return float(np.mean(prec)) / (1.0 - min_precision)


def calc_tp(md: MetricData, min_recall: float, metric_name: str) -> float:
    """devkit ``calc_tp``: mean error over bins min_recall+1 .. max_recall_ind; 1.0 if empty."""
    first_ind = round(100 * min_recall) + 1
    last_ind = md.max_recall_ind
    if last_ind < first_ind:
        return 1.0
    return float(np.mean(getattr(md, metric_name)[first_ind: last_ind + 1]))
