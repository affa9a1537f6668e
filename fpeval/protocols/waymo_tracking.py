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
from fpeval.protocols.waymo import WaymoProtocol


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


class WaymoTrackingProtocol(WaymoProtocol):
    name = "waymo_tracking"
    title = "Waymo Open Dataset 3D tracking (MOTA / MOTP, LEVEL_1 / LEVEL_2)"
    task = "tracking"
    datasets = ("waymo",)
    options = (
        OptionSpec("breakdown", str, "none", "Also report the official range shards [0,30), [30,50), [50,inf).",
                   choices=("none", "range")),
        OptionSpec("tracking_difficulty", str, "op",
                   "'op': no tracking difficulty, as the op sets none (every GT counts at LEVEL_1 and LEVEL_2); "
                   "'detection': the GT's detection level (label, else <= 5 points is LEVEL_2) as its tracking level "
                   "(not checked against an oracle).", choices=("op", "detection")),
        OptionSpec("config", Path, None, "A metrics config JSON (default: waymo_tracking.json for tracking).",
                   metavar="PATH"),
    )

    def prefers(self, preds: Source) -> bool:
        return source_has_track_ids(preds)

    def kernel_groups(self, preds: Source, gt: Source) -> list[str]:
        bins = any(isinstance(s, (str, Path)) and Path(s).suffix.lower() == ".bin" for s in (preds, gt))
        return ["waymo", "waymo_tracking", "waymo_read"] if bins else ["waymo", "waymo_tracking"]

    def load(self, preds: Source, gt: Source, options: Mapping[str, Any]) -> tuple[Dataset, Dataset]:
        """Both files at once in threads (decompression releases the GIL) while numba loads the kernels."""
        from concurrent.futures import ThreadPoolExecutor

        from fpeval.metrics.waymo_tracking.evaluate import warm_up

        if not isinstance(preds, (str, Path)) or not isinstance(gt, (str, Path)):
            gt_ds = self.load_gt(gt, options)
            return self.load_pred(preds, gt_ds, options), gt_ds
        with ThreadPoolExecutor(max_workers=2) as pool:
            gt_future = pool.submit(self.load_gt, gt, options)
            pred_future = pool.submit(self.load_pred, preds, None, options)
            warm_up()
            return pred_future.result(), gt_future.result()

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

        c = result.metrics["counts"]
        result.notes.append(f"{c['sequences']} sequences, {c['frames']} frames, {c['gt_boxes']} GT boxes, "
                            f"{c['predictions']} predictions")
        title = f"Waymo 3D tracking, OBJECT_TYPE (percent; best-MOTA score cutoff), difficulty '{result.options['tracking_difficulty']}'"
        tables = [table(title, result.metrics["metrics"])]
        tables += [table(f"Waymo 3D tracking, {name}", t) for name, t in result.metrics["breakdowns"].items()]
        return tables

    # ---- per-frame matching (pictures): the detection protocol's, at its default rules ----
    def frame_errors(self, pred: Dataset, gt: Dataset, cutoff: float, options: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """Per-frame TP / FP / FN of the boxes as detections (the pictures mark boxes, not tracks)."""
        return super().frame_errors(pred, gt, cutoff, {"workers": options.get("workers", 0)})

    def match_frames(self, pred: Dataset, gt: Dataset, frame_ids: list[str], cutoff: float,
                     options: Mapping[str, Any]) -> list:
        return super().match_frames(pred, gt, frame_ids, cutoff, {"workers": options.get("workers", 0)})
