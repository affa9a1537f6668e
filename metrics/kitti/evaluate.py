"""The KITTI evaluation: 2D / BEV / 3D AP and AOS per class, difficulty and overlap set, R11 and R40.

:func:`evaluate_boxes` wires :mod:`.overlaps` (pairs per metric) and :mod:`.algo` (ignore
flags, first pass, thresholds, accumulation, envelope); :class:`KittiResult` holds every curve
and its :meth:`~KittiResult.summary` is the ``fpeval score --json`` document.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fpeval.metrics.kitti import algo, overlaps
from fpeval.metrics.kitti.config import METRICS, KittiConfig
from fpeval.metrics.kitti.data import KittiBoxes

#: summary key of each metric
METRIC_KEYS = {"bbox": "bbox", "bev": "bev", "3d": "3d"}


@dataclass
class KittiResult:
    """Every number of one evaluation.

    ``curves[(metric, cls, overlap_set, difficulty)]`` = ``{"recall", "precision", "aos",
    "thresholds"}`` arrays ((num_sample_points,) each; ``thresholds`` (T,) the sampled scores);
    ``ap[...]`` = ``{"AP_R11", "AP_R40"}`` floats for the same keys and ``("aos", ...)`` for AOS.
    ``num_valid_gt[(cls, difficulty)]``: evaluated GT boxes.
    """

    cfg: KittiConfig
    iou_mode: str
    compute_aos: bool
    curves: dict[tuple[str, str, str, str], dict[str, np.ndarray]]
    ap: dict[tuple[str, str, str, str], dict[str, float]]
    num_valid_gt: dict[tuple[str, str], int]
    counts: dict[str, int]
    eval_time: float = 0.0
    notes: list[str] = field(default_factory=list)

    def table(self, which: str, overlap_set: str) -> dict[str, dict[str, dict[str, float]]]:
        """``{class: {metric or "aos": {difficulty: AP}}}`` for ``which`` in AP_R11 / AP_R40."""
        out: dict[str, dict[str, dict[str, float]]] = {}
        metrics = [*METRICS, "aos"] if self.compute_aos else list(METRICS)
        for cls in self.cfg.classes:
            out[cls] = {m: {d: self.ap[(m, cls, overlap_set, d)][which] for d in self.cfg.difficulties}
                        for m in metrics}
        return out

    def overall(self, which: str, overlap_set: str) -> dict[str, dict[str, float]]:
        """Mean over the classes (the port's "Overall"), per metric and difficulty."""
        metrics = [*METRICS, "aos"] if self.compute_aos else list(METRICS)
        out = {}
        for m in metrics:
            arr = np.array([[self.ap[(m, c, overlap_set, d)][which] for d in self.cfg.difficulties]
                            for c in self.cfg.classes])
            out[m] = {d: float(v) for d, v in zip(self.cfg.difficulties, arr.mean(axis=0), strict=True)}
        return out

    def summary(self) -> dict[str, Any]:
        sets = self.cfg.overlap_sets
        return {
            "protocol": "kitti",
            "iou_mode": self.iou_mode,
            "aos": self.compute_aos,
            "classes": list(self.cfg.classes),
            "difficulties": list(self.cfg.difficulties),
            "min_overlap": {s: {m: dict(zip(self.cfg.classes, self.cfg.overlaps[s][m], strict=True)) for m in METRICS}
                            for s in sets},
            "AP_R40": {s: self.table("AP_R40", s) for s in sets},
            "AP_R11": {s: self.table("AP_R11", s) for s in sets},
            "overall": {w: {s: self.overall(w, s) for s in sets} for w in ("AP_R40", "AP_R11")},
            "num_gt": {c: {d: self.num_valid_gt[(c, d)] for d in self.cfg.difficulties} for c in self.cfg.classes},
            "counts": dict(self.counts),
            "eval_time_s": self.eval_time,
        }


def _csr_by_gt(g: np.ndarray, n_gt: int) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(np.bincount(g, minlength=n_gt))]).astype(np.int64)


def pairs_for(metric: str, gt: KittiBoxes, dt: KittiBoxes, iou_mode: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(pair_off (G+1,), pair_dt (P,), pair_val (P,))`` of ``metric``, GT-major."""
    if metric == "bbox":
        g, d, v = overlaps.image_pairs(dt.bbox, dt.offsets, gt.bbox, gt.offsets)
    else:
        g, d, v = overlaps.box_pairs(dt.cam, dt.offsets, gt.cam, gt.offsets, metric == "3d", iou_mode)
    return _csr_by_gt(g, len(gt.names)), np.ascontiguousarray(d), np.ascontiguousarray(v)


def aos_applies(gt: KittiBoxes, dt: KittiBoxes, invalid_alpha: float) -> bool:
    """The port's test: some detection has an alpha other than -10, and the first box of the
    first GT frame that has boxes does too."""
    pred_alpha = bool((dt.alpha != invalid_alpha).any())
    first = gt.offsets[:-1][np.diff(gt.offsets) > 0]
    return pred_alpha and len(first) > 0 and bool(gt.alpha[first[0]] != invalid_alpha)


def evaluate_boxes(gt: KittiBoxes, dt: KittiBoxes, cfg: KittiConfig, iou_mode: str = "exact",
                   progress: Callable[[int], None] | None = None) -> KittiResult:
    """Score ``dt`` against ``gt`` (same frames, same order)."""
    if gt.num_frames != dt.num_frames:
        raise ValueError(f"GT has {gt.num_frames} frames, detections {dt.num_frames}")
    t0 = time.perf_counter()
    compute_aos = aos_applies(gt, dt, cfg.invalid_alpha)
    gt_height = gt.bbox[:, 3] - gt.bbox[:, 1]
    dt_height = np.abs(dt.bbox[:, 3] - dt.bbox[:, 1])
    is_dc = gt.names == cfg.dont_care
    dc_bbox = np.ascontiguousarray(gt.bbox[is_dc])
    dc_off = np.concatenate([[0], np.cumsum(is_dc)])[gt.offsets].astype(np.int64)
    curves: dict = {}
    ap: dict = {}
    num_valid: dict = {}
    n_sample = cfg.num_sample_points
    no_dc = np.zeros(len(dt.names), dtype=np.bool_)
    for metric in METRICS:
        pair_off, pair_dt, pair_val = pairs_for(metric, gt, dt, iou_mode)
        with_aos = compute_aos and metric == "bbox"
        for cls in cfg.classes:
            for di, diff in enumerate(cfg.difficulties):
                ig_gt, ig_dt = algo.ignore_flags(
                    gt.names, gt_height, gt.occluded, gt.truncated, dt.names, dt_height, cls,
                    cfg.neighbour_class.get(cls), cfg.min_height_px[di], cfg.max_occlusion[di], cfg.max_truncation[di])
                n_valid = int((ig_gt == 0).sum())
                num_valid[(cls, diff)] = n_valid
                for oset in cfg.overlap_sets:
                    mo = cfg.min_overlap(oset, metric, cls)
                    scores = algo.tp_scores(gt.offsets, dt.offsets, ig_gt, ig_dt, dt.score, pair_off, pair_dt,
                                            pair_val, mo)
                    th = algo.sample_thresholds(scores, max(n_valid, 1), n_sample) if len(scores) else np.zeros(0)
                    dc = (overlaps.dont_care_hits(dt.bbox, dt.offsets, dc_bbox, dc_off, mo)
                          if metric == "bbox" and len(dc_bbox) else no_dc)
                    pr = algo.accumulate(gt.offsets, ig_gt, ig_dt, dt.score, gt.alpha, dt.alpha, dc, pair_off, pair_dt,
                                         pair_val, mo, th, with_aos)
                    c = algo.curves(pr, n_sample)
                    c["thresholds"] = th
                    curves[(metric, cls, oset, diff)] = c
                    ap[(metric, cls, oset, diff)] = {"AP_R11": algo.ap_r11(c["precision"]),
                                                     "AP_R40": algo.ap_r40(c["precision"])}
                    if with_aos:
                        ap[("aos", cls, oset, diff)] = {"AP_R11": algo.ap_r11(c["aos"]),
                                                        "AP_R40": algo.ap_r40(c["aos"])}
            if progress is not None:
                progress(1)
    counts = {"gt": int(len(gt.names)), "gt_dont_care": int(is_dc.sum()), "pred": int(len(dt.names)),
              "frames": int(gt.num_frames)}
    return KittiResult(cfg, iou_mode, compute_aos, curves, ap, num_valid, counts, time.perf_counter() - t0)
