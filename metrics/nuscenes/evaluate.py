"""nuScenes detection evaluation (devkit 1.2.0 ``DetectionEval``) on fpeval datasets.

``evaluate(gt, pred)`` checks the sample sets, filters both sides, matches per (class, threshold)
and returns a :class:`DetectionResult`, whose :meth:`~DetectionResult.summary` is the devkit's
``metrics_summary.json`` document and :meth:`~DetectionResult.details` its
``metrics_details.json`` (``metric_data_list``).

Documented choice: when no box survives anywhere (every sample ``[]``), the devkit raises
``Exception: Error: Invalid box type: None``. fpeval returns the numbers the devkit's own rules
give when that check is bypassed: every AP 0, every TP error 1 (NaN where the devkit forces NaN),
mAP 0 and NDS 0; :attr:`DetectionResult.all_empty` tells the caller so it can warn.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fpeval.dataset import Dataset
from fpeval.errors import InputError
from fpeval.metrics.nuscenes.algo import (
    ClassBoxes,
    ConfidenceOrderError,
    MetricData,
    accumulate,
    calc_ap,
    calc_tp,
    processing_order,
)
from fpeval.metrics.nuscenes.config import (
    NAN_OVERRIDES,
    ORIENTATION_PERIOD_PI,
    TP_METRICS,
    DetectionConfig,
    load_config,
)
from fpeval.metrics.nuscenes.data import eval_arrays
from fpeval.metrics.nuscenes.filters import keep_mask, rack_corners

Progress = Callable[[int], None]


@dataclass
class DetectionResult:
    """Per-class APs and TP errors plus the curves, aggregated as ``DetectionMetrics``.

    label_aps: class -> {dist_th: AP} (dist_th as in the config); label_tp_errors: class ->
    {metric: error}; metric_data: (class, dist_th) -> :class:`MetricData`.
    """

    cfg: DetectionConfig
    label_aps: dict[str, dict[float, float]]
    label_tp_errors: dict[str, dict[str, float]]
    metric_data: dict[tuple[str, float], MetricData]
    eval_time: float
    meta: dict[str, Any] | None = None
    counts: dict[str, dict[str, int]] = field(default_factory=dict)
    all_empty: bool = False

    # ---- the devkit's DetectionMetrics properties, with the same NumPy calls ----------------
    @property
    def mean_dist_aps(self) -> dict[str, float]:
        return {c: np.mean(list(d.values())) for c, d in self.label_aps.items()}

    @property
    def mean_ap(self) -> float:
        return float(np.mean(list(self.mean_dist_aps.values())))

    @property
    def tp_errors(self) -> dict[str, float]:
        return {m: float(np.nanmean([self.label_tp_errors[c][m] for c in self.cfg.class_names])) for m in TP_METRICS}

    @property
    def tp_scores(self) -> dict[str, float]:
        return {m: max(0.0, 1.0 - e) for m, e in self.tp_errors.items()}

    @property
    def nd_score(self) -> float:
        total = float(self.cfg.mean_ap_weight * self.mean_ap + np.sum(list(self.tp_scores.values())))
        return total / float(self.cfg.mean_ap_weight + len(TP_METRICS))

    def summary(self) -> dict[str, Any]:
        """``metrics_summary.json``: threshold keys as strings (``str(0.5)`` = ``"0.5"``)."""
        doc = {
            "label_aps": {c: {str(th): ap for th, ap in d.items()} for c, d in self.label_aps.items()},
            "mean_dist_aps": {c: float(v) for c, v in self.mean_dist_aps.items()},
            "mean_ap": self.mean_ap,
            "label_tp_errors": {c: dict(d) for c, d in self.label_tp_errors.items()},
            "tp_errors": self.tp_errors,
            "tp_scores": self.tp_scores,
            "nd_score": self.nd_score,
            "eval_time": self.eval_time,
            "cfg": self.cfg.serialize(),
        }
        if self.meta is not None:
            doc["meta"] = dict(self.meta)
        return doc

    def details(self) -> dict[str, dict[str, list[float]]]:
        """``metrics_details.json``: per ``"class:dist_th"`` the eight 101-point curves."""
        return {f"{c}:{th}": md.serialize() for (c, th), md in self.metric_data.items()}


def is_predefined_split(gt: Dataset) -> bool:
    """Whether the GT file comes from a predefined split (else a custom ``splits.json`` split)."""
    extra = gt.meta.extra if isinstance(gt.meta.extra, dict) else {}
    return bool(extra.get("predefined_split", True))


def _sample_sets(
    gt: Dataset, pred: Dataset, cfg: DetectionConfig, allow_missing_samples: bool, gt_source: str | None, pred_source: str | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Evaluation samples (GT frame rows, GT order) and each side's frame -> sample row map.

    Predefined splits: a predicted sample outside the GT is an error (the devkit asserts equal
    sample sets). Custom splits: such samples are ignored, as the devkit's
    ``load_prediction_of_sample_tokens`` does.
    """
    predefined = is_predefined_split(gt)
    gt_index = gt.frame_index()
    pred_ids = pred.frame_id.tolist()
    pred_gt_row = np.empty(len(pred_ids), dtype=np.int64)
    for i, token in enumerate(pred_ids):
        row = gt_index.get(token, -1)
        if row < 0 and predefined:
            raise InputError(pred_source, f"sample {token} is not in the ground truth's split", field="results", row=i)
        pred_gt_row[i] = row
    per_sample = np.diff(pred.frame_offsets)
    over = np.flatnonzero((per_sample > cfg.max_boxes_per_sample) & (pred_gt_row >= 0))
    if len(over):
        i = int(over[0])
        raise InputError(pred_source, f"sample {pred_ids[i]} has {per_sample[i]} boxes; at most {cfg.max_boxes_per_sample} per sample are allowed", field="results", row=i)
    present = np.zeros(gt.num_frames, dtype=bool)
    present[pred_gt_row[pred_gt_row >= 0]] = True
    if not allow_missing_samples and not present.all():
        missing = int(np.flatnonzero(~present)[0])
        n_missing = int((~present).sum())
        raise InputError(
            pred_source,
            f"sample {gt.frame_id[missing]} of the ground truth is missing from the predictions "
            f"({n_missing} of {gt.num_frames} missing; --allow-missing-samples scores the subset)",
            field="results",
        )
    eval_rows = np.flatnonzero(present)
    gt_sample = np.full(gt.num_frames, -1, dtype=np.int64)
    gt_sample[eval_rows] = np.arange(len(eval_rows))
    pred_sample = np.where(pred_gt_row >= 0, gt_sample[np.maximum(pred_gt_row, 0)], -1)
    return eval_rows, gt_sample, pred_sample


def _class_slices(cls_sorted: np.ndarray, n_classes: int) -> np.ndarray:
    """(C+1,) boundaries of each class in an array sorted by class."""
    return np.searchsorted(cls_sorted, np.arange(n_classes + 1))


def _rack_corners(gt: Dataset, eval_rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bike-rack corners (R, 3, 8) of the evaluated samples and their CSR offsets over them."""
    rack_counts = np.diff(gt.rack_offsets)[eval_rows]
    rack_offsets = np.concatenate([[0], np.cumsum(rack_counts)]).astype(np.int64)
    rack_rows = np.concatenate([np.arange(gt.rack_offsets[r], gt.rack_offsets[r + 1]) for r in eval_rows[rack_counts > 0]] or [np.zeros(0, np.int64)]).astype(np.int64)
    r = gt.racks
    corners = rack_corners(r["rack_center"][rack_rows], r["rack_size"][rack_rows], r["rack_rotation"][rack_rows]) if len(rack_rows) else np.zeros((0, 3, 8))
    return corners, rack_offsets


def _class_groups(gt_arr, gt_keep: np.ndarray, pred_arr, pred_keep: np.ndarray, gt: Dataset,
                  n_classes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Kept rows grouped by class: ``(gt_rows, gt_bounds, pred_rows, pred_bounds)``.

    GT: stable, so sample then table order within each class. Predictions in processing order,
    then grouped by class (stable keeps that order). The devkit's list order is the results key
    order for predefined splits, but the split's sample order (GT order) for custom splits, whose
    predictions it re-collects per sample.
    """
    gt_rows = np.flatnonzero(gt_keep)
    gt_rows = gt_rows[np.argsort(gt_arr.cls[gt_rows].astype(np.int16), kind="stable")]  # int16: radix sort
    pred_rows = np.flatnonzero(pred_keep)
    if not is_predefined_split(gt):
        pred_rows = pred_rows[np.argsort(pred_arr.sample[pred_rows], kind="stable")]
    pred_rows = pred_rows[processing_order(pred_arr.score[pred_rows])]
    pred_rows = pred_rows[np.argsort(pred_arr.cls[pred_rows].astype(np.int16), kind="stable")]
    return gt_rows, _class_slices(gt_arr.cls[gt_rows], n_classes), pred_rows, _class_slices(pred_arr.cls[pred_rows], n_classes)


def _class_curves(c: int, cfg: DetectionConfig, gt_arr, gt_rows: np.ndarray, gt_bounds: np.ndarray, pred_arr,
                  pred_rows: np.ndarray, pred_bounds: np.ndarray, n_samples: int,
                  pred_source: str | None) -> list[tuple[float, MetricData]]:
    """Match class ``c`` at every distance threshold: ``[(dist_th, MetricData)]``."""
    name = cfg.class_names[c]
    g_rows = gt_rows[gt_bounds[c]:gt_bounds[c + 1]]
    g_offsets = np.concatenate([[0], np.cumsum(np.bincount(gt_arr.sample[g_rows], minlength=n_samples))]).astype(np.int64)
    boxes = ClassBoxes(gt=gt_arr, gt_rows=g_rows, gt_offsets=g_offsets, pred=pred_arr, pred_rows=pred_rows[pred_bounds[c]:pred_bounds[c + 1]])
    match = boxes.match(np.array(cfg.dist_ths, dtype=np.float64))
    period = np.pi if name in ORIENTATION_PERIOD_PI else 2 * np.pi
    yaws = boxes.yaws(match)
    out = []
    for t, th in enumerate(cfg.dist_ths):
        try:
            out.append((th, accumulate(boxes, match[t], period, yaws)))
        except ConfidenceOrderError as exc:
            raise InputError(
                pred_source,
                f"class {name} at dist_th {th}: negative detection scores make the interpolated confidence "
                f"rise past the maximum recall ({exc}); the devkit's DetectionMetricData asserts it descends "
                "and stops here (a missing detection_score counts as -1.0)",
                field="detection_score",
            ) from None
    return out


def _results_meta(pred: Dataset) -> dict | None:
    extra = pred.meta.extra if isinstance(pred.meta.extra, dict) else {}
    meta = extra.get("results_meta")
    if isinstance(meta, dict) and isinstance(extra.get("results_meta_keys"), list):
        # the npz stores meta JSON with sorted keys; the converter remembers the file's order
        meta = {k: meta[k] for k in extra["results_meta_keys"] if k in meta} | meta
    return meta


def evaluate(
    gt: Dataset,
    pred: Dataset,
    cfg: DetectionConfig | None = None,
    allow_missing_samples: bool = False,
    gt_source: str | None = None,
    pred_source: str | None = None,
    progress: Progress | None = None,
    workers: int = 0,
) -> DetectionResult:
    """Score ``pred`` against ``gt`` (both global-frame nuScenes datasets) as devkit 1.2.0.

    ``pred`` frames are the results' samples in results-JSON key order (their box order is the
    devkit's processing order for ties). Every GT sample must be present unless
    ``allow_missing_samples`` (then the GT is restricted to the predicted samples). ``progress``
    is called with 1 after each class. ``workers``: threads for the per-class work (0 = automatic:
    up to 2, one per core, for large inputs only).
    """
    cfg = cfg or load_config()
    for ds, src, kind in ((gt, gt_source, "gt"), (pred, pred_source, "pred")):
        if ds.meta.kind != kind:
            raise InputError(src, f"expected a {kind} file, got kind '{ds.meta.kind}'", field="meta")
        if ds.meta.box_frame != "global":
            raise InputError(src, f"nuScenes scoring needs boxes in the global frame, got '{ds.meta.box_frame}'", field="meta")
    eval_rows, gt_sample, pred_sample = _sample_sets(gt, pred, cfg, allow_missing_samples, gt_source, pred_source)
    start = time.time()
    n_samples = len(eval_rows)
    gt_arr = eval_arrays(gt, gt_sample, cfg, gt_source)
    pred_arr = eval_arrays(pred, pred_sample, cfg, pred_source)

    ego = gt.frames["ego_pose"][eval_rows, :3, 3].astype(np.float64)
    corners, rack_offsets = _rack_corners(gt, eval_rows)
    counts = {"gt": {"total": int((gt_arr.sample >= 0).sum())}, "pred": {"total": int((pred_arr.sample >= 0).sum())}}
    gt_keep = keep_mask(gt_arr, cfg, ego, corners, rack_offsets)
    pred_keep = keep_mask(pred_arr, cfg, ego, corners, rack_offsets)
    counts["gt"]["kept"] = int(gt_keep.sum())
    counts["pred"]["kept"] = int(pred_keep.sum())
    # The devkit raises 'Invalid box type: None' when either side has no box at all before filtering.
    all_empty = counts["gt"]["total"] == 0 or counts["pred"]["total"] == 0
    groups = _class_groups(gt_arr, gt_keep, pred_arr, pred_keep, gt, len(cfg.class_names))

    def one_class(c: int) -> list[tuple[float, MetricData]]:
        return _class_curves(c, cfg, gt_arr, groups[0], groups[1], pred_arr, groups[2], groups[3], n_samples, pred_source)

    # Classes are independent; the kernel releases the GIL and NumPy mostly does, so threads
    # share the cores. Results are collected in class order whatever the thread timing.
    n_workers = workers if workers > 0 else (min(2, os.cpu_count() or 1) if len(groups[2]) > 100_000 else 1)
    if n_workers > 1:
        with ThreadPoolExecutor(n_workers) as pool:
            per_class = list(pool.map(one_class, range(len(cfg.class_names))))
    else:
        per_class = [one_class(c) for c in range(len(cfg.class_names))]
    metric_data: dict[tuple[str, float], MetricData] = {}
    for name, results in zip(cfg.class_names, per_class, strict=True):
        for th, md in results:
            metric_data[(name, th)] = md
        if progress is not None:
            progress(1)
    label_aps: dict[str, dict[float, float]] = {}
    label_tp: dict[str, dict[str, float]] = {}
    for name in cfg.class_names:
        label_aps[name] = {th: calc_ap(metric_data[(name, th)], cfg.min_recall, cfg.min_precision) for th in cfg.dist_ths}
        md_tp = metric_data[(name, cfg.dist_th_tp)]
        label_tp[name] = {
            m: (np.nan if m in NAN_OVERRIDES.get(name, ()) else calc_tp(md_tp, cfg.min_recall, m)) for m in TP_METRICS
        }
    return DetectionResult(
        cfg=cfg, label_aps=label_aps, label_tp_errors=label_tp, metric_data=metric_data,
        eval_time=time.time() - start, meta=_results_meta(pred), counts=counts, all_empty=all_empty,
    )
