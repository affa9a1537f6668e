"""The KITTI evaluation: 2D / BEV / 3D AP and AOS per class, difficulty and overlap set, R11 and R40.

:func:`evaluate_boxes` wires :mod:`.overlaps` (pairs per metric) and :mod:`.algo` (ignore
flags, first pass, thresholds, accumulation, envelope); :class:`KittiResult` holds every curve
and its :meth:`~KittiResult.summary` is the ``fpeval score --json`` document.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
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


def pairs_for(metric: str, gt: KittiBoxes, dt: KittiBoxes, iou_mode: str, bev: Any = None,
              floor: float | None = None):
    """``(pair_off (G+1,), pair_dt (P,), pair_val (P,), raw)`` of ``metric``, GT-major, only
    pairs overlapping by more than ``floor``; ``raw`` every nonzero ``(gt_rows, dt_rows,
    values)`` (pass BEV's back as ``bev`` for the 3D call)."""
    if metric == "bbox":
        g, d, v = overlaps.image_pairs(dt.bbox, dt.offsets, gt.bbox, gt.offsets, floor or 0.0)
    else:
        g, d, v = overlaps.box_pairs(dt.cam, dt.offsets, gt.cam, gt.offsets, metric == "3d", iou_mode,
                                     bev if metric == "3d" else None)
    raw = (g, d, v)
    if floor is not None:  # pairs at or below every minimum overlap never match: dropped
        keep = v > floor
        g, d, v = g[keep], d[keep], v[keep]
    return _csr_by_gt(g, len(gt.names)), np.ascontiguousarray(d), np.ascontiguousarray(v), raw


def class_flags(gt: KittiBoxes, dt: KittiBoxes, cfg: KittiConfig) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]:
    """``{(class, difficulty): (ignored_gt, ignored_dt)}`` (:func:`.algo.ignore_flags`)."""
    vocab = list(dict.fromkeys([*cfg.classes, *cfg.neighbour_class.values()]))
    gt_code = algo.name_codes(gt.names, vocab, gt.label, gt.label_names)
    dt_code = algo.name_codes(dt.names, vocab, dt.label, dt.label_names)
    gt_height = gt.bbox[:, 3] - gt.bbox[:, 1]
    dt_height = np.abs(dt.bbox[:, 3] - dt.bbox[:, 1])
    out = {}
    for cls in cfg.classes:
        neighbour = cfg.neighbour_class.get(cls)
        for di, diff in enumerate(cfg.difficulties):
            out[(cls, diff)] = algo.ignore_flags(
                gt_code, gt_height, gt.occluded, gt.truncated, dt_code, dt_height, vocab.index(cls),
                vocab.index(neighbour) if neighbour else -1, cfg.min_height_px[di], cfg.max_occlusion[di],
                cfg.max_truncation[di])
    return out


def aos_applies(gt: KittiBoxes, dt: KittiBoxes, invalid_alpha: float) -> bool:
    """The port's test: some detection has an alpha other than -10, and so does the first box
    of some GT frame (the port walks the frames until one does; it raises on an empty frame
    met before that, fpeval skips it)."""
    pred_alpha = bool((dt.alpha != invalid_alpha).any())
    first = gt.offsets[:-1][np.diff(gt.offsets) > 0]
    return pred_alpha and bool((gt.alpha[first] != invalid_alpha).any())


def evaluate_boxes(gt: KittiBoxes, dt: KittiBoxes, cfg: KittiConfig, iou_mode: str = "exact",
                   progress: Callable[[int], None] | None = None, workers: int = 0) -> KittiResult:
    """Score ``dt`` against ``gt`` (same frames, same order); ``workers`` threads run the
    (class, difficulty, overlap set) passes of a metric side by side (0: one per core)."""
    if gt.num_frames != dt.num_frames:
        raise ValueError(f"GT has {gt.num_frames} frames, detections {dt.num_frames}")
    t0 = time.perf_counter()
    compute_aos = aos_applies(gt, dt, cfg.invalid_alpha)
    is_dc = gt.names == cfg.dont_care
    dc_bbox = np.ascontiguousarray(gt.bbox[is_dc])
    dc_off = np.concatenate([[0], np.cumsum(is_dc)])[gt.offsets].astype(np.int64)
    curves: dict = {}
    ap: dict = {}
    n_sample = cfg.num_sample_points
    flags = class_flags(gt, dt, cfg)
    num_valid = {k: int((v[0] == 0).sum()) for k, v in flags.items()}
    by_score = np.argsort(-dt.score, kind="stable")
    sorted_scores = dt.score[by_score]
    ig_sorted = {k: v[1][by_score] == 0 for k, v in flags.items()}  # evaluated detections, by score
    n_threads = workers if workers > 0 else (os.cpu_count() or 1)
    bev = None
    with ThreadPoolExecutor(max_workers=n_threads) as pool:
        for metric in METRICS:
            floor = min(min(cfg.overlaps[o][metric]) for o in cfg.overlap_sets)
            pair_off, pair_dt, pair_val, bev = pairs_for(metric, gt, dt, iou_mode, bev, floor)
            with_aos = compute_aos and metric == "bbox"
            dc_of: dict[float, tuple[np.ndarray | None, dict]] = {}
            if metric == "bbox" and len(dc_bbox):
                for mo in sorted({cfg.min_overlap(o, metric, c) for o in cfg.overlap_sets for c in cfg.classes}):
                    hits = overlaps.dont_care_hits(dt.bbox, dt.offsets, dc_bbox, dc_off, mo)
                    dc_of[mo] = (hits, {k: v & ~hits[by_score] for k, v in ig_sorted.items()})

            def one(cls: str, diff: str, oset: str, metric: str = metric, pair_off: np.ndarray = pair_off,
                    pair_dt: np.ndarray = pair_dt, pair_val: np.ndarray = pair_val, with_aos: bool = with_aos,
                    dc_of: dict = dc_of) -> tuple:
                ig_gt, ig_dt = flags[(cls, diff)]
                mo = cfg.min_overlap(oset, metric, cls)
                scores = algo.tp_scores(gt.offsets, dt.offsets, ig_gt, ig_dt, dt.score, pair_off, pair_dt, pair_val, mo)
                th = (algo.sample_thresholds(scores, max(num_valid[(cls, diff)], 1), n_sample) if len(scores)
                      else np.zeros(0))
                dc, free = dc_of.get(mo, (None, ig_sorted))
                pr = algo.accumulate(gt.offsets, ig_gt, ig_dt, dt.score, gt.alpha, dt.alpha,
                                     np.zeros(len(dt.names), dtype=np.bool_) if dc is None else dc, pair_off, pair_dt,
                                     pair_val, mo, th, with_aos, sorted_scores, free[(cls, diff)])
                c = algo.curves(pr, n_sample)
                c["thresholds"] = th
                return (metric, cls, oset, diff), c

            jobs = [pool.submit(one, c, d, o) for c in cfg.classes for d in cfg.difficulties for o in cfg.overlap_sets]
            for job in jobs:
                key, c = job.result()
                curves[key] = c
                ap[key] = {"AP_R11": algo.ap_r11(c["precision"]), "AP_R40": algo.ap_r40(c["precision"])}
                if with_aos:
                    ap[("aos", *key[1:])] = {"AP_R11": algo.ap_r11(c["aos"]), "AP_R40": algo.ap_r40(c["aos"])}
            if progress is not None:
                progress(len(cfg.classes))
    counts = {"gt": int(len(gt.names)), "gt_dont_care": int(is_dc.sum()), "pred": int(len(dt.names)),
              "frames": int(gt.num_frames)}
    return KittiResult(cfg, iou_mode, compute_aos, curves, ap, num_valid, counts, time.perf_counter() - t0)
