"""The nuScenes detection protocol: mAP, TP errors and NDS (nuscenes-devkit 1.2.0)."""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fpeval import dataset
from fpeval.atomic import atomic_output
from fpeval.dataset import Column, Dataset, DatasetSpec
from fpeval.errors import InputError
from fpeval.jsonio import dumps_strict
from fpeval.protocols.base import BoxStatus as S
from fpeval.protocols.base import (
    FileKind,
    FrameMatch,
    OptionSpec,
    Progress,
    ReportTable,
    ScoreResult,
    ScoringProtocol,
    Source,
    advance_of,
    frame_match_of,
    per_frame_counts,
    read_framework_pickle,
    unreported_classes_note,
)
from fpeval.protocols.frame_filter import (
    FRAMES_CHOICES,
    FRAMES_HELP,
    frames_note,
    frames_with_predictions,
)
from fpeval.protocols.sources import dataset_from_source
from fpeval.warmup import KernelGroup

#: the results meta of lidar-only predictions (what fpeval infer writes)
RESULTS_META = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}


_RESULTS_KEY = re.compile(rb'"results"\s*:')


def _versions(folder: Path) -> list[str]:
    """Version folders of a dataroot: those holding ``sample.json``."""
    try:
        return sorted(p.name for p in folder.iterdir() if p.is_dir() and (p / "sample.json").is_file())
    except OSError:
        return []


def _range(values: np.ndarray) -> list[float] | None:
    values = values[np.isfinite(values)]
    return [float(values.min()), float(values.max())] if values.size else None


def _results_summary(path: Path, task: str = "detection") -> dict[str, Any]:
    """``inspect``'s keys of a results JSON (``task``: detection / tracking names and scores):
    samples, boxes per class, score range."""
    import json

    try:
        doc = json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(str(path), f"not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("results"), dict):
        raise InputError(str(path), "JSON but not a nuScenes results file (no 'results' object)", field="results")
    classes: dict[str, int] = {}
    scores: list[float] = []
    boxes = 0
    for token, sample in doc["results"].items():
        if not isinstance(sample, list):
            raise InputError(str(path), "must be a list of boxes", field=f"results[{token}]")
        for i, box in enumerate(sample):
            if not isinstance(box, dict):
                raise InputError(str(path), "a box must be a JSON object", field=f"results[{token}]", row=f"box {i}")
            name = str(box.get(f"{task}_name"))
            classes[name] = classes.get(name, 0) + 1
            score = box.get(f"{task}_score")
            if isinstance(score, (int, float)):
                scores.append(float(score))
        boxes += len(sample)
    return {
        "meta": doc.get("meta"),
        "samples": len(doc["results"]),
        "boxes": boxes,
        "empty_samples": sum(1 for s in doc["results"].values() if not s),
        "classes": dict(sorted(classes.items())),
        "score_range": _range(np.asarray(scores, dtype=np.float64)),
    }


def warm_read() -> None:
    """The results JSON column scanner, with the argument types of real calls."""
    from fpeval.converters.nuscenes_results_scan import ScanTables, scan_groups
    from fpeval.converters.nuscenes_tables import detection_data

    det = detection_data()
    # bytes and read-only file maps give the kernel the same (read-only) array type
    box = (b'[{"sample_token": "t", "translation": [1.5, 2.25, 0.125], "size": [1, 2, 1], "rotation": [1, 0, 0, 0], '
           b'"velocity": [NaN, 0.5], "detection_name": "car", "detection_score": 0.33, "attribute_name": "", "num_pts": 3}]')
    scan_groups(box, [(0, len(box))], ["t"], ScanTables(det["class_names"], det["attribute_names"]), 500)

_SHORT = {"construction_vehicle": "c.veh", "traffic_cone": "cone", "motorcycle": "moto", "pedestrian": "ped",
          "bicycle": "bike", "barrier": "barr", "trailer": "trail"}


def _fmt(value: float, digits: int) -> str:
    return "nan" if value != value else f"{value:.{digits}f}"


NUSCENES = DatasetSpec(
    "nuscenes",
    sequence_column="scene_name",
    frame_columns={"scene_name": Column("U", (), "", "nuScenes scene name", required=False)},
    box_columns={
        "in_bike_rack": Column("bool", (), False, "nuScenes: centre inside a bicycle rack of its sample", required=False),
        "num_points_given": Column("bool", (), True, "nuScenes predictions: whether num_pts was present in the results JSON", required=False),
    },
    # the devkit takes any finite score; a missing detection_score reads as -1.0 (docs/nuscenes_metrics.md)
    scores_in_unit_interval=False,
    points_frame="lidar",
)


class NuScenesProtocol(ScoringProtocol):
    name = "nuscenes"
    title = "nuScenes detection (mAP, TP errors, NDS; devkit 1.2.0 rules)"
    short_title = "nuScenes"
    datasets = (NUSCENES,)
    options = (
        OptionSpec("config", Path, None, "A detection config JSON (default: detection_cvpr_2019).",
                   metavar="PATH"),
        OptionSpec("details_out", Path, None, "Write the per-class PR and TP curves (metrics_details.json).",
                   metavar="PATH", output=True),
        OptionSpec("allow_missing_samples", bool, False, "Score only the samples present in the results."),
        OptionSpec("frames", str, "all", FRAMES_HELP, choices=FRAMES_CHOICES),
        OptionSpec("diagnostics", str, "", "Non-official: the devkit's metric again per distance bin "
                   "(0-20, 20-30, 30-40, 40-50, 50+ m) and / or per size bin (largest side 0-1, 1-2, 2-4, 4-7, 7+ m) "
                   "on inputs filtered by it (comma list: distance,size).",
                   choices=("distance", "size"), metavar="LIST", multiple=True),
    )

    read_options = (
        OptionSpec("version", str, None, "Dataroot: the tables' version folder (default: the one it holds, else v1.0-trainval)."),
        OptionSpec("split", str, None, "Dataroot: the split whose samples are read (default: the version's evaluation split)."),
        OptionSpec("allow_missing_samples", bool, False, "Results JSON: read only the samples present."),
    )
    file_kinds = (
        FileKind("nuscenes_results", "nuScenes detection results JSON", roles=("pred",), needs_gt=True,
                 dataset_summary=False),
        FileKind("nuscenes_dataroot", "nuScenes dataroot (version folders of JSON tables)", roles=("gt",), folder=True,
                 dataset_summary=False),
    )
    kernels = (
        KernelGroup("nuscenes", "nuScenes metric (greedy matching)", ("fpeval.metrics.nuscenes.algo",),
                    ("fpeval.metrics.nuscenes.algo:warm_up",), 2.0, background=True),
        KernelGroup("nuscenes_read", "nuScenes results JSON column scanner", ("fpeval.converters.nuscenes_results_scan",
                    "fpeval.converters.decimal_float"), ("fpeval.protocols.nuscenes:warm_read",), 10.0,
                    background=True),
    )
    pictures = "fpeval.plots.curves:nuscenes_pictures"
    cli_modules = ("fpeval.cli.nuscenes_convert",)

    def class_names(self) -> tuple[str, ...]:
        from fpeval.protocol_data import nuscenes_detection

        return tuple(nuscenes_detection()["class_names"])

    def attribute_names(self) -> tuple[str, ...]:
        from fpeval.protocol_data import nuscenes_detection

        return tuple(nuscenes_detection()["attribute_names"])

    # ---- files ------------------------------------------------------------------------------
    def sniff(self, path: Path, head: bytes) -> str | None:
        if path.is_dir():
            return "nuscenes_dataroot" if _versions(path) else None
        # a JSON object with a "results" member in its first bytes (the meta object before it is small);
        # tracking results (tracking_name / tracking_id) belong to nuscenes_tracking
        if not (head.lstrip()[:1] == b"{" and _RESULTS_KEY.search(head)):
            return None
        from fpeval.converters.nuscenes_tracking_results import sniff as results_kind

        return None if results_kind(path) == "tracking" else "nuscenes_results"

    def locate(self, path: Path) -> str | None:
        if path.suffix.lower() == ".json":
            from fpeval.converters.nuscenes_tracking_results import first_box

            return f"{first_box(path)} has detection_name, no tracking_id (a detection results file; make tracks with fpeval track)"
        if dataset.is_fpeval_file(path):
            try:
                ds = dataset.load(path)
            except Exception:
                return None
            empty = np.flatnonzero(ds.boxes["track_id"] == "")
            if len(empty):
                r = int(empty[0])
                f = int(np.searchsorted(ds.frame_offsets, r, side="right") - 1)
                return (f"sample {ds.frame_id[f]} box {r - int(ds.frame_offsets[f])} has no track_id "
                        "(detections; make tracks with fpeval track)")
        return None

    def read(self, paths, kind, *, role=None, gt=None, gt_path=None, progress=None, warnings=None,
             version: str | None = None, split: str | None = None, allow_missing_samples: bool = False,
             **options: Any) -> Dataset:
        """A results JSON (against ``gt``) or a dataroot's ``version`` tables and ``split``."""
        if len(paths) != 1:
            raise InputError(str(paths[1]), "one nuScenes results JSON or dataroot at a time")
        path = Path(paths[0])
        if kind == "nuscenes_results":
            from fpeval.converters.nuscenes_results import read_results

            if gt is None:
                raise InputError(str(path), "a nuScenes results JSON is read against its ground truth: pass gt=")
            return read_results(path, gt, allow_missing_samples=allow_missing_samples, gt_path=gt_path)
        if role == "pred":
            raise InputError(str(path), "a nuScenes dataroot holds ground truth only (got kind pred)")
        from fpeval.converters import nuscenes_tables

        version, split = nuscenes_tables.default_version_split(path, version, split)
        return nuscenes_tables.convert_tables(path, version, split, progress=progress)

    def summarize_file(self, path: Path, kind: str, role: str | None = None) -> dict[str, Any]:
        if kind == "nuscenes_dataroot":
            return {"versions": {v: {"tables": sorted(t.stem for t in (path / v).glob("*.json")),
                                     "table_bytes": sum(t.stat().st_size for t in (path / v).glob("*.json"))}
                                 for v in _versions(path)}}
        return _results_summary(path, "detection")

    def export(self, ds: Dataset, output: Path, *, gt: Dataset | None = None, name: str | None = None,
               **options: Any) -> list[Path]:
        """A results JSON (``gt``: samples without boxes written as ``[]``)."""
        from fpeval.converters import nuscenes_results

        nuscenes_results.write_results(nuscenes_results.results_document(ds, gt, name=name or "<predictions>"), output)
        return [Path(output)]

    def finish_predictions(self, preds: Dataset, gt: Dataset) -> Dataset:
        """The model's boxes as a results file has them: attributes by the official rule
        (:func:`fpeval.det3d_boxes.nuscenes_attributes`) and the results meta (lidar only)."""
        from dataclasses import replace

        from fpeval.det3d_boxes import nuscenes_attributes

        meta = preds.meta
        boxes = dict(preds.boxes)
        if meta.attribute_names:
            boxes["attribute"] = nuscenes_attributes(meta.class_names, boxes["label"], boxes["velocity"], meta.attribute_names)
        return replace(preds.with_meta(extra={**meta.extra, "results_meta": dict(RESULTS_META)}), boxes=boxes)

    # ---- scoring ------------------------------------------------------------------------------
    def kernel_groups(self, preds: Source, gt: Source) -> list[str]:
        from fpeval.protocols.sniff import sniff

        json_in = isinstance(preds, (str, Path)) and sniff(preds).kind == "nuscenes_results"
        # the scanner first: the GT is read meanwhile, and the metric's kernels load while it scans
        return ["nuscenes_read", "nuscenes"] if json_in else ["nuscenes"]

    def load_gt(self, source: Source, options: Mapping[str, Any]) -> Dataset:
        if isinstance(source, (str, Path)) and Path(source).is_dir():
            from fpeval.converters.nuscenes_tables import convert_tables, default_version_split

            gt, name = convert_tables(source, *default_version_split(source)), str(source)
        elif isinstance(source, (str, Path)):
            from fpeval.converters.framework_infos import load_split

            gt, name = load_split(source), str(source)  # an fpeval .npz or an info pickle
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
        from fpeval.protocols.sniff import PICKLE_KINDS, sniff

        path = Path(source)
        kind = sniff(path).kind
        if kind == "nuscenes_results":
            from fpeval.converters.nuscenes_results import read_results

            return read_results(path, gt, options["allow_missing_samples"])
        if kind in PICKLE_KINDS:  # a framework pickle (for another pickle the reader says why not)
            return read_framework_pickle(path, gt)
        return dataset.load(path)  # every array validated, the quaternions the metric does not use included

    def evaluate(self, pred: Dataset, gt: Dataset, options: Mapping[str, Any],
                 sources: tuple[str, str], progress: Progress | None = None) -> ScoreResult:
        from fpeval.metrics.nuscenes import evaluate, load_config

        cfg = load_config(options["config"])
        notes = []
        subset = None
        if options["frames"] == "with-predictions":
            gt, pred, subset = frames_with_predictions(gt, pred)
            notes.append(frames_note(subset))
        if progress is not None:
            progress.start("scoring", len(cfg.class_names), "classes")
        kw = {"allow_missing_samples": options["allow_missing_samples"], "gt_source": sources[1],
              "pred_source": sources[0], "workers": options["workers"]}
        result = evaluate(gt, pred, cfg, progress=advance_of(progress), **kw)
        pr = {
            f"{c}:{th}": {"precision": np.asarray(md.precision), "recall": np.asarray(md.recall),
                          "confidence": np.asarray(md.confidence)}
            for (c, th), md in result.metric_data.items()
        }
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
        c = result.counts
        notes.append(f"GT boxes {c['gt']['kept']} of {c['gt']['total']} kept by the filters; "
                     f"predictions {c['pred']['kept']} of {c['pred']['total']}")
        doc = result.summary()
        if subset is not None:
            doc["frames"] = {"rule": "with-predictions", "official": False, **subset}
            doc["non_official"] = ["frames with-predictions"]
        kinds = [k for k in options["diagnostics"].split(",") if k]
        if kinds:
            from fpeval.metrics.nuscenes.diagnostics import FILTERS, diagnostics

            doc["diagnostics"] = {}
            for kind in kinds:
                bins = diagnostics(gt, pred, kind, evaluate, cfg, **kw)
                doc["diagnostics"][kind] = {"official": False, "filter": FILTERS[kind],
                                            "bins": [b.to_json() for b in bins]}
                notes.append(f"non-official {kind} diagnostics: the devkit's metric per bin; {FILTERS[kind]} "
                             "(each side independently), then the devkit's own filters")
            doc["non_official"] = [*doc.get("non_official", []), *(f"diagnostics {k}" for k in kinds)]
        return ScoreResult("nuscenes", doc, pr, per_frame_counts(gt, pred), dict(options),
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
        subset = " [NON-OFFICIAL: only the samples with predictions]" if result.options.get("frames") == "with-predictions" else ""
        tables = [
            ReportTable(f"nuScenes detection (devkit 1.2.0 rules){subset}", ("metric", "value"), tuple(head), show_header=False),
            ReportTable(f"Per-class results{subset}", ("Object Class", "AP", "ATE", "ASE", "AOE", "AVE", "AAE"), per),
        ]
        for kind, diag in result.metrics.get("diagnostics", {}).items():
            classes = list(raw.cfg.class_names)
            rows = tuple((b["bin"], str(b["gt_boxes"]), str(b["pred_boxes"]), _fmt(b["mAP"], 4), _fmt(b["NDS"], 4),
                          *(_fmt(b["AP"][c], 3) if b["gt_per_class"][c] else "-" for c in classes))
                         for b in diag["bins"])
            tables.append(ReportTable(
                f"nuScenes per-{kind} diagnostics [NON-OFFICIAL: the devkit's metric on inputs filtered by {kind}; "
                f"'-': no GT of the class in the bin]{subset}",
                ("bin", "GT", "pred", "mAP", "NDS", *(_SHORT.get(c, c) for c in classes)), rows))
        return tables

    def per_class(self, doc: Mapping[str, Any]) -> dict[tuple[str, str], float]:
        """``AP`` (mean over the distance thresholds) and the TP errors per class, plus ``mAP``
        and ``NDS`` under ``all``."""
        num = lambda v: float("nan") if v is None else float(v)  # noqa: E731
        out: dict[tuple[str, str], float] = {}
        for cls, v in doc.get("mean_dist_aps", {}).items():
            out[(cls, "AP")] = num(v)
        for cls, errs in doc.get("label_tp_errors", {}).items():
            for name, v in errs.items():
                out[(cls, name)] = num(v)
        out[("all", "mAP")] = num(doc.get("mean_ap"))
        out[("all", "NDS")] = num(doc.get("nd_score"))
        return out

    # ---- per-frame matching (pictures) --------------------------------------------------
    def _statuses(self, pred: Dataset, gt: Dataset, cutoff: float, options: Mapping[str, Any]):
        from fpeval.metrics.nuscenes import load_config
        from fpeval.metrics.nuscenes.frames import box_matches

        m = box_matches(gt, pred, load_config(options.get("config")))
        above = pred.score >= cutoff
        matched_above = m.gt_match >= 0
        matched_above[matched_above] = above[m.gt_match[matched_above]]
        gt_status = np.where(~m.gt_keep, S.IGNORED, np.where(matched_above, S.TP, S.FN))
        pred_status = np.where(~m.pred_keep, S.IGNORED, np.where(~above, S.BELOW, np.where(m.pred_match >= 0, S.TP, S.FP)))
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

        return {"frame_id": ids, "tp": per_frame(pred, pred_status == S.TP), "fp": per_frame(pred, pred_status == S.FP),
                "fn": per_frame(gt, gt_status == S.FN)}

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
