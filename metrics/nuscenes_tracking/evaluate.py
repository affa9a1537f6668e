"""nuScenes tracking evaluation (devkit 1.2.0 ``TrackingEval``) on fpeval datasets.

``evaluate(gt, pred)`` checks the sample sets, builds both sides' tracks (:mod:`.data`), then per
class (the devkit's ``TrackingEvaluation.accumulate``):

* a class without GT boxes gets no metric data (its AMOTA / AMOTP and every metric are NaN);
* a first pass with every prediction gives the scores of the MATCHed predictions; the thresholds
  are the scores at recalls ``linspace(0.1, 1, 40)`` (NaN past the reached recall);
* each distinct threshold is evaluated once (predictions with score >= threshold) and its values
  repeated for equal thresholds; unreached thresholds are NaN (no threshold reached at all: the
  config's ``metric_worst``, with ML = the GT tracks, GT / FN = the GT boxes, FP / IDS / FRAG NaN);
* the reported MOTA, MOTP... are those of the threshold of best MOTA (the first on ties: the
  highest recall), AMOTA / AMOTP the mean of MOTAR / MOTP over the 40 thresholds with NaN set to
  the worst value (0 / 2).

Means over classes are NaN-ignoring means, except MT, ML, TP, FP, FN, IDS and FRAG, which are
summed. Documented choice: the devkit raises when either side has no box at all before filtering
("Invalid box type: None"); fpeval reports the numbers its rules give and says so.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fpeval.dataset import Dataset
from fpeval.errors import InputError
from fpeval.metrics.nuscenes_tracking.algo import (
    class_frames,
    compute_thresholds,
    threshold_metrics,
)
from fpeval.metrics.nuscenes_tracking.config import (
    AVG_METRIC_MAP,
    SUMMED_METRICS,
    THRESHOLD_METRICS,
    TRACKING_METRICS,
    TrackingConfig,
    load_config,
)
from fpeval.metrics.nuscenes_tracking.data import build_tracks, frame_table

Progress = Callable[[int], None]
#: TrackingMetricData's curves: ``confidence``, ``recall_hypo`` and these
CURVES = ("recall", "motar", "gt", "mota", "motp", "mt", "ml", "faf", "tp", "fp", "fn", "ids", "frag", "tid", "lgd")


@dataclass
class TrackingResult:
    """Per-class metrics and curves, as ``TrackingMetrics`` / ``TrackingMetricDataList``.

    label_metrics: metric -> class -> value; curves: class -> curve name -> (num_thresholds,)
    float64, index 0 = recall 1.0 (the devkit's order).
    """

    cfg: TrackingConfig
    label_metrics: dict[str, dict[str, float]]
    curves: dict[str, dict[str, np.ndarray]]
    eval_time: float
    meta: dict[str, Any] | None = None
    counts: dict[str, dict[str, int]] = field(default_factory=dict)
    all_empty: bool = False

    def compute_metric(self, name: str) -> float:
        data = list(self.label_metrics[name].values())
        if not data:
            return np.nan
        with np.errstate(invalid="ignore"), _quiet():
            return float(np.nansum(data)) if name in SUMMED_METRICS else float(np.nanmean(data))

    def summary(self) -> dict[str, Any]:
        """``metrics_summary.json``."""
        doc: dict[str, Any] = {"label_metrics": {m: dict(v) for m, v in self.label_metrics.items()},
                               "eval_time": self.eval_time, "cfg": self.cfg.serialize()}
        for name in self.label_metrics:
            doc[name] = self.compute_metric(name)
        if self.meta is not None:
            doc["meta"] = dict(self.meta)
        return doc

    def details(self) -> dict[str, dict[str, list[float]]]:
        """``metrics_details.json``: per class the curves over the thresholds."""
        return {c: {k: np.asarray(v, dtype=np.float64).tolist() for k, v in d.items()} for c, d in self.curves.items()}


class _quiet:
    """np.nanmean of all-NaN warns; the devkit's value (NaN) is what is wanted."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        self._w.__exit__(*exc)


def _frame_map(ds: Dataset, gt: Dataset, frames, source: str | None) -> np.ndarray:
    """(F_ds,) evaluation frame of each of ds's frames; every GT sample must be there."""
    eval_of_gt = np.empty(gt.num_frames, dtype=np.int64)
    eval_of_gt[frames.gt_row] = np.arange(len(frames))
    index = gt.frame_index()
    out = np.empty(ds.num_frames, dtype=np.int64)
    for i, fid in enumerate(ds.frame_id.tolist()):
        r = index.get(fid)
        if r is None:
            raise InputError(source, f"sample {fid} is not in the ground truth's split", field="results", row=i)
        out[i] = eval_of_gt[r]
    if ds is not gt:
        seen = np.zeros(gt.num_frames, dtype=bool)
        seen[out] = True
        if not seen.all():
            missing = frames.gt_row[np.flatnonzero(~seen)[0]]
            raise InputError(source, f"sample {gt.frame_id[missing]} of the ground truth is missing from the tracks "
                             f"({int((~seen).sum())} of {gt.num_frames} missing; the devkit asserts the same sample sets)",
                             field="results")
        if len(np.unique(out)) != len(out):
            raise InputError(source, "a sample appears twice in the tracks", field="results")
    return out


def _accumulate(cf, gt_box_count: int, n_gt_tracks: int, cfg: TrackingConfig) -> dict[str, np.ndarray]:
    """The devkit's ``TrackingEvaluation.accumulate`` for one class with GT."""
    n = cfg.num_thresholds
    first = cf.run(None)
    thresholds, recalls = compute_thresholds(first[-1], gt_box_count, cfg.min_recall, n)
    curves: dict[str, Any] = {"confidence": np.array(thresholds, dtype=np.float64),
                              "recall_hypo": np.array(recalls, dtype=np.float64)}
    per: list[dict[str, float]] = []
    for t, th in enumerate(thresholds):
        if np.isnan(th) or th in thresholds[:t]:
            continue
        per.append(threshold_metrics(cf.run(th)))
    valid = [t for t in thresholds if not np.isnan(t)]
    n_unachieved = n - len(valid)
    rep = [int(np.sum(np.array(thresholds) == t)) for t in np.unique(valid)]
    for name in THRESHOLD_METRICS:
        if not per:
            worst = cfg.metric_worst[name]
            if worst == -1:
                worst = {"ml": n_gt_tracks, "gt": gt_box_count, "fn": gt_box_count}.get(name, np.nan)
            values = [worst] * n
        else:
            vals = np.array([p[name] for p in per], dtype=np.float64)
            values = [np.nan] * n_unachieved + list(np.concatenate([[v] * r for v, r in zip(vals, rep, strict=True)]))
        curves[name] = np.array(values, dtype=np.float64)
    return curves


def evaluate(gt: Dataset, pred: Dataset, cfg: TrackingConfig | None = None, gt_source: str | None = None,
             pred_source: str | None = None, progress: Progress | None = None) -> TrackingResult:
    """Score tracks ``pred`` against ``gt`` (both global-frame nuScenes datasets with ``track_id``)."""
    cfg = cfg or load_config()
    for ds, src, kind in ((gt, gt_source, "gt"), (pred, pred_source, "pred")):
        if ds.meta.kind != kind:
            raise InputError(src, f"expected a {kind} file, got kind '{ds.meta.kind}'", field="meta")
        if ds.meta.box_frame != "global":
            raise InputError(src, f"nuScenes scoring needs boxes in the global frame, got '{ds.meta.box_frame}'", field="meta")
    start = time.time()
    frames = frame_table(gt, gt_source)
    gt_map = _frame_map(gt, gt, frames, gt_source)
    pred_map = _frame_map(pred, gt, frames, pred_source)
    counts_pb = np.diff(pred.frame_offsets)
    if (counts_pb > cfg.max_boxes_per_sample).any():
        i = int(np.flatnonzero(counts_pb > cfg.max_boxes_per_sample)[0])
        raise InputError(pred_source, f"sample {pred.frame_id[i]} has {counts_pb[i]} boxes; at most "
                         f"{cfg.max_boxes_per_sample:g} per sample are allowed", field="results", row=i)
    gtt, gt_kept = build_tracks(gt, gt_map, cfg, gt, frames, gt_source)
    prt, pr_kept = build_tracks(pred, pred_map, cfg, gt, frames, pred_source)
    names = cfg.class_names
    label_metrics: dict[str, dict[str, float]] = {m: {c: np.nan for c in names} for m in TRACKING_METRICS}
    curves: dict[str, dict[str, np.ndarray]] = {}
    n_frames = len(frames)
    for c, name in enumerate(names):
        g = gtt.cls == c
        p = prt.cls == c
        gt_box_count = int(g.sum())
        if gt_box_count == 0:
            curves[name] = {k: np.full(cfg.num_thresholds, np.nan) for k in ("confidence", "recall_hypo", *CURVES)}
        else:
            cf = class_frames(n_frames, gtt.frame[g], gtt.track[g], gtt.xy[g], prt.frame[p], prt.track[p], prt.xy[p],
                              prt.score[p], float(cfg.dist_th_tp))
            curves[name] = _accumulate(cf, gt_box_count, len(np.unique(gtt.track[g])), cfg)
        md = curves[name]
        mota = md["mota"]
        if not np.all(np.isnan(mota)):
            best = int(np.nanargmax(mota))
            for metric in THRESHOLD_METRICS:
                label_metrics[metric][name] = float(md[metric][best])
        for metric, source_metric in AVG_METRIC_MAP.items():
            values = np.array(md[source_metric])
            if np.all(np.isnan(values)):
                value = np.nan
            else:
                values[np.isnan(values)] = cfg.metric_worst[metric]
                value = float(np.nanmean(values))
            label_metrics[metric][name] = value
        if progress is not None:
            progress(1)
    counts = {"gt": {"total": int(gt.num_boxes), "kept": gt_kept, "interpolated": int(gtt.interpolated.sum())},
              "pred": {"total": int(pred.num_boxes), "kept": pr_kept, "interpolated": int(prt.interpolated.sum())}}
    all_empty = gt.num_boxes == 0 or pred.num_boxes == 0
    extra = pred.meta.extra if isinstance(pred.meta.extra, dict) else {}
    meta = extra.get("results_meta")
    if isinstance(meta, dict) and isinstance(extra.get("results_meta_keys"), list):
        meta = {k: meta[k] for k in extra["results_meta_keys"] if k in meta} | meta
    return TrackingResult(cfg=cfg, label_metrics=label_metrics, curves=curves, eval_time=time.time() - start,
                          meta=meta if isinstance(meta, dict) else None, counts=counts, all_empty=all_empty)
