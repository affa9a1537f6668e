"""The nuScenes detection protocol: mAP, TP errors and NDS (nuscenes-devkit 1.2.0)."""

from __future__ import annotations

import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fpeval import dataset
from fpeval.atomic import atomic_output
from fpeval.dataset import Dataset
from fpeval.errors import InputError
from fpeval.jsonio import dumps_strict
from fpeval.protocols.base import (
    FrameMatch,
    OptionSpec,
    Progress,
    ReportTable,
    ScoreResult,
    ScoringProtocol,
    Source,
    advance_of,
    frame_match_of,
    is_framework_pickle,
    per_frame_counts,
    read_framework_pickle,
    unreported_classes_note,
)
from fpeval.protocols.sources import dataset_from_source


def _fmt(value: float, digits: int) -> str:
    return "nan" if value != value else f"{value:.{digits}f}"


class NuScenesProtocol(ScoringProtocol):
    name = "nuscenes"
    title = "nuScenes detection (mAP, TP errors, NDS; devkit 1.2.0 rules)"
    datasets = ("nuscenes",)
    options = (
        OptionSpec("config", Path, None, "A detection config JSON (default: detection_cvpr_2019).",
                   metavar="PATH"),
        OptionSpec("details_out", Path, None, "Write the per-class PR and TP curves (metrics_details.json).",
                   metavar="PATH", output=True),
        OptionSpec("allow_missing_samples", bool, False, "Score only the samples present in the results."),
    )

    def kernel_groups(self, preds: Source, gt: Source) -> list[str]:
        json_in = isinstance(preds, (str, Path)) and Path(preds).suffix.lower() == ".json"
        return ["nuscenes", "nuscenes_read"] if json_in else ["nuscenes"]

    def claims(self, path: Path, role: str) -> bool:
        # predictions: a results JSON or a framework pickle; GT: an npz, or a dataroot (as view reads it)
        if role == "gt":
            from fpeval.converters.nuscenes_tables import dataroot_versions

            return path.is_dir() and bool(dataroot_versions(path))
        return path.suffix.lower() == ".json" or is_framework_pickle(path)

    def warm_up(self) -> threading.Thread:
        """Import numba and load the matching kernel on a thread while the files are read
        (zlib / JSON parsing and numba's start-up then share the two cores)."""

        def run() -> None:
            from fpeval.metrics.nuscenes.algo import warm_up

            warm_up()

        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        return thread

    def load_gt(self, source: Source, options: Mapping[str, Any]) -> Dataset:
        if isinstance(source, (str, Path)) and Path(source).is_dir():
            from fpeval.converters.nuscenes_tables import convert_tables, default_version_split

            gt, name = convert_tables(source, *default_version_split(source)), str(source)
        elif isinstance(source, (str, Path)):
            gt, name = dataset.load(source), str(source)
        else:
            gt, name = dataset_from_source(source, None, "<ground truth>")
        if gt.meta.kind != "gt":
            raise InputError(name, f"GT must be a ground-truth file (kind 'gt'), got kind '{gt.meta.kind}'", field="meta")
        return gt

    def load_pred(self, source: Source, gt: Dataset, options: Mapping[str, Any]) -> Dataset:
        if not isinstance(source, (str, Path)):
            if isinstance(source, Mapping) and "meta" not in source and "velocity" not in source:
                from fpeval.converters.nuscenes_results import MISSING_VELOCITY

                raise InputError("<predictions>", MISSING_VELOCITY, field="velocity")
            return dataset_from_source(source, gt, "<predictions>")[0]
        path = Path(source)
        if path.suffix.lower() == ".json":
            from fpeval.converters.nuscenes_results import read_results

            return read_results(path, gt, options["allow_missing_samples"])
        if is_framework_pickle(path):
            return read_framework_pickle(path, gt)
        return dataset.load(path)  # every array validated, the quaternions the metric does not use included

    def evaluate(self, pred: Dataset, gt: Dataset, options: Mapping[str, Any],
                 sources: tuple[str, str], progress: Progress | None = None) -> ScoreResult:
        from fpeval.metrics.nuscenes import evaluate, load_config

        cfg = load_config(options["config"])
        if progress is not None:
            progress.start("scoring", len(cfg.class_names), "classes")
        result = evaluate(
            gt, pred, cfg, allow_missing_samples=options["allow_missing_samples"],
            gt_source=sources[1], pred_source=sources[0], workers=options["workers"], progress=advance_of(progress),
        )
        pr = {
            f"{c}:{th}": {"precision": np.asarray(md.precision), "recall": np.asarray(md.recall),
                          "confidence": np.asarray(md.confidence)}
            for (c, th), md in result.metric_data.items()
        }
        notes = []
        unreported = unreported_classes_note(pred, tuple(cfg.class_names))
        if unreported:
            notes.append(unreported)
        outside = _scores_outside_unit(pred)
        if outside:
            notes.append(outside)
        if result.all_empty:
            side = "predictions" if result.counts["pred"]["total"] == 0 else "ground truth"
            notes.append(f"warning: no boxes at all in the {side} (the devkit raises 'Invalid box type: None' "
                         "here; fpeval reports mAP 0, NDS 0)")
        return ScoreResult("nuscenes", result.summary(), pr, per_frame_counts(gt, pred), dict(options),
                           raw=result, notes=notes)

    def write_outputs(self, result: ScoreResult, options: Mapping[str, Any]) -> list[Path]:
        if options["details_out"] is None:
            return []
        with atomic_output(options["details_out"], "w") as handle:
            handle.write(dumps_strict(result.raw.details()) + "\n")
        return [options["details_out"]]

    def report(self, result: ScoreResult) -> list[ReportTable]:
        from fpeval.metrics.nuscenes.config import TP_METRIC_LABELS, TP_METRICS

        raw = result.raw
        head = [("mAP", _fmt(raw.mean_ap, 4))]
        head += [(TP_METRIC_LABELS[m], _fmt(err, 4)) for m, err in raw.tp_errors.items()]
        head += [("NDS", _fmt(raw.nd_score, 4)), ("Eval time", f"{raw.eval_time:.1f}s")]
        aps = raw.mean_dist_aps
        per = tuple(
            (name, _fmt(aps[name], 3), *[_fmt(raw.label_tp_errors[name][m], 3) for m in TP_METRICS])
            for name in raw.cfg.class_names
        )
        c = raw.counts
        result.notes.append(
            f"GT boxes {c['gt']['kept']} of {c['gt']['total']} kept by the filters; "
            f"predictions {c['pred']['kept']} of {c['pred']['total']}"
        )
        return [
            ReportTable("nuScenes detection (devkit 1.2.0 rules)", ("metric", "value"), tuple(head), show_header=False),
            ReportTable("Per-class results", ("Object Class", "AP", "ATE", "ASE", "AOE", "AVE", "AAE"), per),
        ]

    # ---- per-frame matching (pictures) --------------------------------------------------
    def _statuses(self, pred: Dataset, gt: Dataset, cutoff: float, options: Mapping[str, Any]):
        from fpeval.metrics.nuscenes import load_config
        from fpeval.metrics.nuscenes.frames import box_matches

        m = box_matches(gt, pred, load_config(options.get("config")))
        above = pred.score >= cutoff
        matched_above = m.gt_match >= 0
        matched_above[matched_above] = above[m.gt_match[matched_above]]
        gt_status = np.where(~m.gt_keep, "ignored", np.where(matched_above, "tp", "fn"))
        pred_status = np.where(~m.pred_keep, "ignored", np.where(~above, "below", np.where(m.pred_match >= 0, "tp", "fp")))
        gt_match = np.where(matched_above, m.gt_match, -1)
        pred_match = np.where(above, m.pred_match, -1)
        rule = f"centre distance < {m.dist_th:g} m; greedy in descending score"
        return rule, gt_status, gt_match, pred_status, pred_match

    def frame_errors(self, pred: Dataset, gt: Dataset, cutoff: float,
                     options: Mapping[str, Any]) -> dict[str, np.ndarray]:
        _, gt_status, _, pred_status, _ = self._statuses(pred, gt, cutoff, options)
        ids = per_frame_counts(gt, pred)["frame_id"]
        row = {fid: i for i, fid in enumerate(ids.tolist())}

        def per_frame(ds: Dataset, flags: np.ndarray) -> np.ndarray:
            frame_rows = np.array([row[f] for f in ds.frame_id.tolist()], dtype=np.int64)
            box_row = np.repeat(frame_rows, np.diff(ds.frame_offsets))
            return np.bincount(box_row[flags], minlength=len(ids)).astype(np.int64)

        return {"frame_id": ids, "tp": per_frame(pred, pred_status == "tp"), "fp": per_frame(pred, pred_status == "fp"),
                "fn": per_frame(gt, gt_status == "fn")}

    def match_frames(self, pred: Dataset, gt: Dataset, frame_ids: list[str], cutoff: float,
                     options: Mapping[str, Any]) -> list[FrameMatch]:
        rule, gt_status, gt_match, pred_status, pred_match = self._statuses(pred, gt, cutoff, options)
        level = np.ones(gt.num_boxes, dtype=np.int64)
        return [frame_match_of(gt, pred, fid, cutoff, rule, gt_status, gt_match, level, pred_status, pred_match)
                for fid in frame_ids]


def _scores_outside_unit(pred: Dataset) -> str | None:
    """A warning when prediction scores leave [0, 1]: the devkit ranks them as given (so fpeval
    does too, for the same numbers), but a real detector's scores are probabilities."""
    score = np.asarray(pred.score)
    bad = (score < 0) | (score > 1)
    if not bad.any():
        return None
    return (f"warning: {int(bad.sum())} of {score.size} prediction scores are outside [0, 1] "
            f"(min {float(score.min()):.6g}, max {float(score.max()):.6g}; a missing detection_score reads as -1); "
            "the devkit ranks them as given and so does fpeval")
