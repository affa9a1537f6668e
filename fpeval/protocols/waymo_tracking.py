"""The Waymo Open Dataset tracking protocol: MOTA / MOTP / miss / mismatch / FP (op 1.6.7).

Same files as the detection protocol (fpeval .npz, Objects .bin), read by the same readers;
chosen when the predictions carry track ids (``object.id``), or with ``--task tracking``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fpeval.dataset import Dataset
from fpeval.protocols.base import (
    OptionSpec,
    Progress,
    ReportTable,
    ScoreResult,
    Source,
    per_frame_counts,
)
from fpeval.protocols.waymo import _BREAKDOWNS, WaymoProtocol
from fpeval.warmup import KernelGroup


def source_has_track_ids(source: Source) -> bool:
    """Whether predictions carry track ids: a .bin's first objects have ``object.id``, an .npz /
    a Dataset / a dict of arrays a non-empty ``track_id``. Only what is needed is read."""
    if isinstance(source, Dataset):
        ids = source.boxes.get("track_id")
        return ids is not None and bool((ids != "").any())
    if isinstance(source, Mapping):
        ids = source.get("track_id")
        return ids is not None and bool((np.asarray(ids).astype(str) != "").any())
    path = Path(source)
    if path.suffix.lower() == ".bin":
        from fpeval.converters.waymo_objects import objects_have_ids

        return objects_have_ids(path)
    from fpeval import dataset

    if not dataset.is_fpeval_file(path):
        return False
    with np.load(path, allow_pickle=False) as npz:
        return "track_id" in npz.files and bool((npz["track_id"] != "").any())


def tracking_pictures(result: Any, directory: str | Path) -> list:
    """No curve pictures: one number per class and level (the report's table says it all)."""
    return []


class WaymoTrackingProtocol(WaymoProtocol):
    """Waymo tracking: the detection protocol's files and readers (it declares the dataset, its
    file kinds and converters), its own metric, options, kernels and report."""

    name = "waymo_tracking"
    title = "Waymo Open Dataset 3D tracking (MOTA / MOTP, LEVEL_1 / LEVEL_2)"
    short_title = "Waymo tracking"
    task = "tracking"
    datasets = ("waymo",)  # a bare name: the detection protocol declares the dataset
    file_kinds = ()
    export_options = ()
    cli_modules = ("fpeval.cli.track",)  # its verb is `fpeval track`; `export waymo` writes tracks (object.id)
    pictures = "fpeval.protocols.waymo_tracking:tracking_pictures"
    report_options = {}
    kernels = (
        KernelGroup("waymo_tracking", "Waymo tracking metric (the op's MOT per sequence and class, cutoffs grouped)",
                    ("fpeval.metrics.waymo_tracking.mot", "fpeval.metrics.waymo_tracking.data"),
                    ("fpeval.metrics.waymo_tracking.evaluate:warm_up",), 28.0),
        KernelGroup("waymo_tracking_per_cutoff", "Waymo tracking metric, one MOT per cutoff (IoU thresholds below 0.5)",
                    ("fpeval.metrics.waymo_tracking.mot",), ("fpeval.metrics.waymo_tracking.evaluate:warm_up_per_cutoff",), 9.0),
        KernelGroup("waymo_track", "Waymo tracker (FastPillars' greedy frame loop)", ("fpeval.tracking.waymo",),
                    ("fpeval.tracking.waymo:warm_up",), 3.0),
    )
    options = (
        # declared as the detection protocol declares it (one --breakdown flag); the op's tracking
        # metric has the object type and range generators only: resolve_options refuses the rest
        OptionSpec("breakdown", str, "none", "Also report the official range shards [0,30), [30,50), [50,inf).",
                   choices=_BREAKDOWNS, metavar="LIST", multiple=True),
        OptionSpec("tracking_difficulty", str, "op",
                   "'op': no tracking difficulty, as the op sets none (every GT counts at LEVEL_1 and LEVEL_2); "
                   "'detection': the GT's detection level (label, else <= 5 points is LEVEL_2) as its tracking level "
                   "(not checked against an oracle).", choices=("op", "detection")),
        OptionSpec("config", Path, None, "A metrics config JSON (default: waymo_tracking.json for tracking).",
                   metavar="PATH"),
    )

    def prefers(self, preds: Source) -> bool:
        return source_has_track_ids(preds)

    def sniff(self, path: Path, head: bytes) -> str | None:
        return None  # the detection protocol recognises Waymo files; track ids choose this task

    def _load_side(self, source: Source, gt: Dataset | None, role: str, options: Mapping[str, Any]) -> tuple[Dataset, str]:
        """Files of the detection protocol's kinds are read by it (the same readers)."""
        if isinstance(source, (str, Path)):
            from fpeval import protocols
            from fpeval.protocols.sniff import sniff

            found = sniff(Path(source))
            if found.protocol is not None and found.protocol != self.name:
                owner = protocols.get(found.protocol)
                if set(owner.dataset_names()) & set(self.dataset_names()):
                    return owner._load_side(source, gt, role, options)
        return super()._load_side(source, gt, role, options)

    def kernel_groups(self, preds: Source, gt: Source) -> list[str]:
        return [*super().kernel_groups(preds, gt), "waymo_tracking"]

    def load(self, preds: Source, gt: Source, options: Mapping[str, Any]) -> tuple[Dataset, Dataset]:
        """Both files at once in threads (decompression releases the GIL) while numba loads the kernels."""
        from concurrent.futures import ThreadPoolExecutor

        from fpeval import warmup
        from fpeval.protocols.sniff import sniff

        if not isinstance(preds, (str, Path)) or not isinstance(gt, (str, Path)) or sniff(preds).read_against_gt:
            gt_ds = self.load_gt(gt, options)
            return self.load_pred(preds, gt_ds, options), gt_ds
        with ThreadPoolExecutor(max_workers=2) as pool:
            gt_future = pool.submit(self.load_gt, gt, options)
            pred_future = pool.submit(self.load_pred, preds, None, options)
            # the metric's kernels, here while the files are read (its warm-up loads the candidate
            # pairs and IoU it shares with the detection metric; the rest of that group is unused)
            warmup.load(["waymo_tracking"])
            return pred_future.result(), gt_future.result()

    def slim_predictions(self, preds: Dataset) -> Dataset:
        return preds  # track ids are needed

    @classmethod
    def resolve_options(cls, given: Mapping[str, Any]) -> dict[str, Any]:
        """As every protocol's, and ``breakdown`` reduced to the op's tracking generators:
        ``"range"`` or ``"none"`` (OBJECT_TYPE); any other generator is a ``ValueError``."""
        opts = super().resolve_options(given)
        items = {i for i in str(opts["breakdown"]).split(",") if i} - {"none", "object_type"}
        if items - {"range"}:
            raise ValueError(f"waymo_tracking option 'breakdown': the op's tracking metric has object_type and range "
                             f"only, not {', '.join(sorted(items - {'range'}))}")
        opts["breakdown"] = "range" if items else "none"
        return opts

    def evaluate(self, pred: Dataset, gt: Dataset, options: Mapping[str, Any],
                 sources: tuple[str, str], progress: Progress | None = None) -> ScoreResult:
        from fpeval.metrics.waymo_tracking import evaluate, load_config

        cfg = load_config(options["config"])
        rule = "op" if options["tracking_difficulty"] == "op" else "official"
        result = evaluate(gt, pred, cfg, difficulty_rule=rule, workers=options["workers"],
                          gt_path=sources[1], pred_path=sources[0], breakdown=options["breakdown"])
        result.options = {"tracking_difficulty": options["tracking_difficulty"], "breakdown": options["breakdown"]}
        notes = []
        if options["tracking_difficulty"] == "op":
            notes.append("LEVEL_1 = LEVEL_2: the op sets no tracking difficulty, so every GT box counts at both levels "
                         "(--tracking-difficulty detection uses the detection level)")
        c = result.counts
        if c.get("gt_dropped_zero_points"):
            notes.append(f"{c['gt_dropped_zero_points']} 0-point GT dropped (a track on them is a false positive)")
        notes.append(f"{c['sequences']} sequences, {c['frames']} frames, {c['gt_boxes']} GT boxes, {c['predictions']} predictions")
        return ScoreResult("waymo_tracking", result.to_json(), {}, per_frame_counts(gt, pred), dict(options),
                           raw=result, notes=notes)

    def write_outputs(self, result: ScoreResult, options: Mapping[str, Any]) -> list[Path]:
        return []

    def report(self, result: ScoreResult) -> list[ReportTable]:
        columns = ("class", "level", "MOTA", "MOTP", "miss", "mismatch", "FP", "cutoff")

        def table(title: str, doc: Mapping[str, Any]) -> ReportTable:
            rows = []
            for cls, levels in doc.items():
                for lv, m in levels.items():
                    rows.append((cls, lv, *(f"{100 * m[k]:.2f}" for k in ("MOTA", "MOTP", "miss", "mismatch", "fp")),
                                 f"{m['score_cutoff']:.2f}"))
            return ReportTable(title, columns, tuple(rows))

        title = f"Waymo 3D tracking, OBJECT_TYPE (percent; best-MOTA score cutoff), difficulty '{result.options['tracking_difficulty']}'"
        tables = [table(title, result.metrics["metrics"])]
        tables += [table(f"Waymo 3D tracking, {name}", t) for name, t in result.metrics["breakdowns"].items()]
        return tables

    def per_class(self, doc: Mapping[str, Any]) -> dict[tuple[str, str], float]:
        """MOTA, MOTP, miss, mismatch, fp per class and level (``("VEHICLE", "LEVEL_2 MOTA")``)."""
        out: dict[tuple[str, str], float] = {}
        for cls, levels in doc.get("metrics", {}).items():
            for level, values in levels.items():
                for name, v in values.items():
                    if name != "score_cutoff":
                        out[(cls, f"{level} {name}")] = float("nan") if v is None else float(v)
        return out

    # ---- per-frame matching (pictures): the detection protocol's, at its default rules ----
    def frame_errors(self, pred: Dataset, gt: Dataset, cutoff: float, options: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """Per-frame TP / FP / FN of the boxes as detections (the pictures mark boxes, not tracks)."""
        return super().frame_errors(pred, gt, cutoff, {"workers": options.get("workers", 0)})

    def match_frames(self, pred: Dataset, gt: Dataset, frame_ids: list[str], cutoff: float,
                     options: Mapping[str, Any]) -> list:
        return super().match_frames(pred, gt, frame_ids, cutoff, {"workers": options.get("workers", 0)})
