"""The nuScenes tracking protocol: AMOTA, AMOTP, MOTA, IDS... (devkit 1.2.0 ``TrackingEval``).

A task on the nuScenes dataset: it shares the GT npz and its readers with the detection
protocol, not its metric. It claims tracking results JSON files (first box with
``tracking_name`` / ``tracking_id``) and fpeval datasets whose ``meta.extra`` holds ``tracking``
(what ``fpeval track`` writes).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fpeval import dataset
from fpeval.atomic import atomic_output
from fpeval.dataset import Dataset, Meta
from fpeval.errors import InputError
from fpeval.jsonio import dumps_strict
from fpeval.protocols.base import (
    FileKind,
    OptionSpec,
    Progress,
    ReportTable,
    ScoreResult,
    ScoringProtocol,
    Source,
    advance_of,
    per_frame_counts,
)
from fpeval.protocols.sources import dataset_from_source
from fpeval.warmup import KernelGroup

#: the summary table's metrics, in the devkit's print order
SUMMARY_ORDER = ("amota", "amotp", "recall", "motar", "gt", "mota", "motp", "mt", "ml", "faf", "tp", "fp", "fn",
                 "ids", "frag", "tid", "lgd")
TABLE_MAIN = ("amota", "amotp", "recall", "motar", "mota", "motp", "tid", "lgd")
TABLE_COUNTS = ("gt", "tp", "fp", "fn", "ids", "frag", "mt", "ml", "faf")
_INT_METRICS = ("gt", "mt", "ml", "tp", "fp", "fn", "ids", "frag")


def _fmt(name: str, value: float) -> str:
    if value != value:
        return "nan"
    if name in _INT_METRICS:
        return f"{value:.0f}"
    if name in ("tid", "lgd"):
        return f"{value:.2f}"
    if name == "faf":
        return f"{value:.1f}"
    return f"{value:.3f}"


def is_tracking_meta(meta: Meta) -> bool:
    return isinstance(meta.extra, Mapping) and "tracking" in meta.extra


class NuScenesTrackingProtocol(ScoringProtocol):
    name = "nuscenes_tracking"
    title = "nuScenes tracking (AMOTA, AMOTP, CLEAR MOT; devkit 1.2.0 rules)"
    short_title = "nuScenes tracking"
    datasets = ("nuscenes",)
    options = (
        OptionSpec("config", Path, None, "A tracking config JSON (default: tracking_nips_2019).", metavar="PATH"),
        OptionSpec("details_out", Path, None, "Write the per-class curves over the thresholds (metrics_details.json).",
                   metavar="PATH", output=True),
    )

    file_kinds = (
        FileKind("nuscenes_tracking_results", "nuScenes tracking results JSON", roles=("pred",), needs_gt=True,
                 dataset_summary=False),
    )
    kernels = (
        KernelGroup("nuscenes_tracking", "nuScenes tracking metric (motmetrics' matching, SciPy-step assignment)",
                    ("fpeval.metrics.nuscenes_tracking.algo", "fpeval.lsap"),
                    ("fpeval.metrics.nuscenes_tracking.algo:warm_up",), 4.0),
    )
    pictures = "fpeval.plots.curves:nuscenes_tracking_pictures"
    cli_modules = ("fpeval.cli.track",)  # fpeval track, fpeval export nuscenes-tracking

    def class_names(self) -> tuple[str, ...]:
        from fpeval.protocol_data import nuscenes_detection

        return tuple(nuscenes_detection()["class_names"])

    # ---- which inputs are ours --------------------------------------------------------------
    def sniff(self, path: Path, head: bytes) -> str | None:
        if path.is_dir() or head.lstrip()[:1] != b"{":
            return None
        from fpeval.converters.nuscenes_tracking_results import sniff

        return "nuscenes_tracking_results" if sniff(path) == "tracking" else None

    def read(self, paths, kind, *, role=None, gt=None, gt_path=None, progress=None, warnings=None,
             **options: Any) -> Dataset:
        from fpeval.converters.nuscenes_tracking_results import read_tracking_results

        if len(paths) != 1:
            raise InputError(str(paths[1]), "one tracking results JSON at a time")
        if gt is None:
            raise InputError(str(paths[0]), "a nuScenes tracking results JSON is read against its ground truth: pass gt=")
        return read_tracking_results(Path(paths[0]), gt)

    def summarize_file(self, path: Path, kind: str, role: str | None = None) -> dict[str, Any]:
        import json

        from fpeval.protocols.nuscenes import _results_summary

        doc = json.loads(Path(path).read_text())
        results = doc.get("results", {}) if isinstance(doc, dict) else {}
        boxes = [b for v in results.values() if isinstance(v, list) for b in v]
        ids = {(b.get("sample_token"), b.get("tracking_id")) for b in boxes if isinstance(b, dict)}
        # the detection file's keys (samples, boxes, classes, score_range: tracking names and scores) + the ids
        return _results_summary(Path(path), "tracking") | {"tracking_ids": len({t for _, t in ids})}

    def claims_meta(self, meta: Meta | None, role: str) -> bool:
        return role == "pred" and meta is not None and meta.dataset in self.dataset_names() and is_tracking_meta(meta)

    def locate(self, path: Path) -> str | None:
        if path.suffix.lower() == ".json":
            from fpeval.converters.nuscenes_tracking_results import first_box

            return f"{first_box(path)} has tracking_name / tracking_id (a tracking results file)"
        return "meta.extra.tracking is set (tracks written by fpeval track)"

    def kernel_groups(self, preds: Source, gt: Source) -> list[str]:
        return ["nuscenes_tracking"]

    def load_gt(self, source: Source, options: Mapping[str, Any]) -> Dataset:
        if isinstance(source, (str, Path)):
            gt, name = dataset.load(source), str(source)
        else:
            gt, name = dataset_from_source(source, None, "<ground truth>")
        if gt.meta.kind != "gt":
            raise InputError(name, f"GT must be a ground-truth file (kind 'gt'), got kind '{gt.meta.kind}'", field="meta")
        return gt

    def load_pred(self, source: Source, gt: Dataset, options: Mapping[str, Any]) -> Dataset:
        if not isinstance(source, (str, Path)):
            return dataset_from_source(source, gt, "<predictions>")[0]
        from fpeval.protocols.sniff import sniff

        path = Path(source)
        if sniff(path).kind == "nuscenes_tracking_results":
            from fpeval.converters.nuscenes_tracking_results import read_tracking_results

            return read_tracking_results(path, gt)
        ds = dataset.load(path)
        if not (ds.boxes["track_id"] != "").all():
            r = int(np.flatnonzero(ds.boxes["track_id"] == "")[0])
            f = int(np.searchsorted(ds.frame_offsets, r, side="right") - 1)
            raise InputError(str(path), f"sample {ds.frame_id[f]} box {r - int(ds.frame_offsets[f])}: no track_id "
                             "(a detection file: make tracks with 'fpeval track')", field="track_id", row=r)
        return ds

    # ---- scoring ----------------------------------------------------------------------------
    def evaluate(self, pred: Dataset, gt: Dataset, options: Mapping[str, Any],
                 sources: tuple[str, str], progress: Progress | None = None) -> ScoreResult:
        from fpeval.converters.nuscenes_tracking_results import check_track_ids
        from fpeval.metrics.nuscenes_tracking import evaluate, load_config

        cfg = load_config(options["config"])
        if not is_tracking_meta(pred.meta) and pred.num_boxes and "scene_name" in gt.frames:
            # in-memory tracks: the checks the JSON reader makes
            index = gt.frame_index()
            scene = np.array([gt.frames["scene_name"][index[f]] if f in index else "" for f in pred.frame_id.tolist()])
            check_track_ids(pred.boxes["track_id"], pred.label.astype(np.int64), pred.box_frame_index(), scene,
                            sources[0], pred.frame_id.tolist(), tuple(pred.meta.class_names))
        if progress is not None:
            progress.start("scoring", len(cfg.class_names), "classes")
        result = evaluate(gt, pred, cfg, gt_source=sources[1], pred_source=sources[0], progress=advance_of(progress))
        pr = {name: {k: np.asarray(v) for k, v in curves.items()} for name, curves in result.curves.items()}
        notes = []
        if result.all_empty:
            side = "predictions" if result.counts["pred"]["total"] == 0 else "ground truth"
            notes.append(f"warning: no boxes at all in the {side} (the devkit raises 'Invalid box type: None' here; "
                         "fpeval reports the numbers its rules give)")
        no_gt = [c for c in cfg.class_names if result.curves[c]["gt"].size and np.isnan(result.curves[c]["gt"]).all()]
        if no_gt:
            notes.append(f"no GT of {', '.join(no_gt)}: every metric of these classes is NaN and left out of the means")
        return ScoreResult(self.name, result.summary(), pr, per_frame_counts(gt, pred), dict(options), raw=result,
                           notes=notes)

    def write_outputs(self, result: ScoreResult, options: Mapping[str, Any]) -> list[Path]:
        if options["details_out"] is None:
            return []
        with atomic_output(options["details_out"], "w") as handle:
            handle.write(dumps_strict(result.raw.details()) + "\n")
        return [options["details_out"]]

    def report(self, result: ScoreResult) -> list[ReportTable]:
        raw = result.raw
        head = tuple((m.upper(), _fmt(m, raw.compute_metric(m))) for m in SUMMARY_ORDER)
        head += (("Eval time", f"{raw.eval_time:.1f}s"),)
        tables = []
        for title, cols in (("Per-class results", TABLE_MAIN), ("Per-class counts (at each class's best-MOTA threshold)", TABLE_COUNTS)):
            rows = tuple((c, *[_fmt(m, raw.label_metrics[m][c]) for m in cols]) for c in raw.cfg.class_names)
            tables.append(ReportTable(title, ("class", *[m.upper() for m in cols]), rows))
        c = raw.counts
        result.notes.append(
            f"GT boxes {c['gt']['kept']} of {c['gt']['total']} kept by the filters (+{c['gt']['interpolated']} "
            f"interpolated); predictions {c['pred']['kept']} of {c['pred']['total']} (+{c['pred']['interpolated']})")
        return [
            ReportTable("nuScenes tracking (devkit 1.2.0 rules)", ("metric", "value"), head, show_header=False),
            *tables,
        ]


    # ---- per-frame marks (pictures) ----------------------------------------------------------
    def _detection_marks(self):
        from fpeval.protocols.nuscenes import NuScenesProtocol

        return NuScenesProtocol(), {"config": None, "details_out": None, "allow_missing_samples": True, "workers": 0}

    def frame_errors(self, pred: Dataset, gt: Dataset, cutoff: float,
                     options: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """TP / FP / FN per frame as the detection protocol marks them (centre distance < 2 m,
        greedy by score): the pictures' view of a frame; the metric itself matches with motmetrics'
        rules over time (ids carried forward), which no single frame shows."""
        proto, opts = self._detection_marks()
        return proto.frame_errors(pred, gt, cutoff, opts)

    def match_frames(self, pred: Dataset, gt: Dataset, frame_ids: list[str], cutoff: float,
                     options: Mapping[str, Any]) -> list:
        proto, opts = self._detection_marks()
        marks = proto.match_frames(pred, gt, frame_ids, cutoff, opts)
        for m in marks:
            m.rule += "; track ids and trails of the last samples shown"
        return marks


def _npz_meta(path: Path) -> Meta | None:
    try:
        with np.load(path, allow_pickle=False) as npz:
            return Meta.from_json(str(npz["meta"]), str(path))
    except Exception:
        return None
