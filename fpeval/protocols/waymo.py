"""The Waymo Open Dataset detection protocol: AP / APH at LEVEL_1 / LEVEL_2 (op 1.6.7)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fpeval import dataset
from fpeval.atomic import atomic_output
from fpeval.dataset import Dataset
from fpeval.errors import InputError, MissingExtraError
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


def _check_side(ds: Dataset, source: str, expected_kind: str) -> Dataset:
    if ds.meta.dataset != "waymo":
        raise InputError(source, f"dataset is '{ds.meta.dataset}', expected 'waymo'", field="meta.dataset")
    if ds.meta.kind != expected_kind:
        what = "ground truth" if expected_kind == "gt" else "predictions"
        hint = " (a ground-truth file given as predictions?)" if expected_kind == "pred" else " (predictions given as ground truth?)"
        raise InputError(source, f"expected {what} (kind '{expected_kind}'), got kind '{ds.meta.kind}'{hint}", field="meta.kind")
    return ds


def is_waymo_source(path: Path, role: str) -> bool:
    """A Waymo file or folder this protocol reads for ``role`` (not an fpeval .npz): Objects
    ``.bin`` for either side; for ground truth also ``.tfrecord`` segments, v2 parquet folders
    and folders of segments or shards (what ``convert waymo``, ``view`` and ``report`` read)."""
    if path.is_dir():
        if role != "gt":
            return False
        from fpeval.converters.waymo_parquet import find_v2_root

        return find_v2_root(path) is not None or any(
            q.is_file() and (".tfrecord" in q.name or q.suffix == ".bin") for q in path.iterdir())
    if path.suffix.lower() == ".bin":
        return True
    if role != "gt" or dataset.is_fpeval_file(path):
        return False
    from fpeval.converters.waymo_tfrecord import is_tfrecord

    return ".tfrecord" in path.name or (path.suffix == ".parquet" and path.parent.name == "lidar_box") or is_tfrecord(path)


def read_side(path: Path, expected_kind: str) -> Dataset:
    """An fpeval .npz, or any Waymo source (converted in memory); checks its kind."""
    if expected_kind == "gt" and is_waymo_source(path, "gt") and path.suffix.lower() != ".bin":
        from fpeval.converters.waymo_sources import classify, read_sources

        ds = read_sources(classify([path]), kind="gt")
    elif path.suffix.lower() == ".bin":
        try:
            from fpeval.converters.waymo_objects import read_objects
        except ImportError as exc:
            raise MissingExtraError("protobuf", "waymo", f"reading {path.name} ({exc})") from None
        # The side's role settles an ambiguous file; a clear file of the other kind is an error.
        ds = read_objects([path], kind=expected_kind)
        dataset.validate(ds, str(path))
    else:
        ds = dataset.load(path)
    return _check_side(ds, str(path), expected_kind)


def _percent_table(title: str, table: Mapping[str, Any]) -> ReportTable:
    """Percent with two decimals, the way papers report them."""
    levels = ("LEVEL_1", "LEVEL_2")
    columns = ("class", *(f"{lv} {m}" for lv in levels for m in ("AP", "APH")))
    rows = tuple(
        (cls, *(f"{100 * v[lv][m]:.2f}" for lv in levels for m in ("AP", "APH"))) for cls, v in table.items()
    )
    return ReportTable(title, columns, rows)


class WaymoProtocol(ScoringProtocol):
    name = "waymo"
    title = "Waymo Open Dataset 3D detection (AP / APH, LEVEL_1 / LEVEL_2)"
    datasets = ("waymo",)
    options = (
        OptionSpec("breakdown", str, "none", "Also report the official range shards [0,30), [30,50), [50,inf).",
                   choices=("none", "range")),
        OptionSpec("difficulty_rule", str, "official",
                   "'official' keeps labelled LEVEL_2; 'centerpoint' applies the points rule to every box, as det3d's GT export does.",
                   choices=("official", "centerpoint")),
        OptionSpec("legacy_ap", bool, False, "The AP integration of packages <= 1.3 (used by older papers)."),
        OptionSpec("pr_out", Path, None, "Write precision / recall / TP / FP / FN per cutoff to this .npz.",
                   metavar="PATH", output=True),
        OptionSpec("config", Path, None, "A metrics config JSON (default: the community config, waymo_detection.json).",
                   metavar="PATH"),
    )

    def kernel_groups(self, preds: Source, gt: Source) -> list[str]:
        bins = any(isinstance(s, (str, Path)) and Path(s).suffix.lower() == ".bin" for s in (preds, gt))
        return ["waymo", "waymo_read"] if bins else ["waymo"]

    def claims(self, path: Path, role: str) -> bool:
        if role == "pred" and is_framework_pickle(path):
            return True  # a Det3D / OpenPCDet pickle, read against the GT
        return is_waymo_source(path, role)  # Objects files hold either side; segments / v2 folders GT

    def load(self, preds: Source, gt: Source, options: Mapping[str, Any]) -> tuple[Dataset, Dataset]:
        """Both files at once (decompression releases the GIL) while numba loads its kernels."""
        from concurrent.futures import ThreadPoolExecutor

        from fpeval.metrics.waymo import slim, warm_up

        if not isinstance(preds, (str, Path)) or is_framework_pickle(preds):  # these predictions need the GT
            gt_ds = self.load_gt(gt, options)
            return slim(self.load_pred(preds, gt_ds, options)), slim(gt_ds)
        with ThreadPoolExecutor(max_workers=2) as pool:
            gt_future = pool.submit(self.load_gt, gt, options)
            pred_future = pool.submit(self.load_pred, preds, None, options)
            warm_up()
            gt_ds = slim(gt_future.result())
            pred_ds = slim(pred_future.result())
        return pred_ds, gt_ds

    def load_gt(self, source: Source, options: Mapping[str, Any]) -> Dataset:
        if isinstance(source, (str, Path)):
            return read_side(Path(source), "gt")
        ds, name = dataset_from_source(source, None, "<ground truth>")
        return _check_side(ds, name, "gt")

    def load_pred(self, source: Source, gt: Dataset | None, options: Mapping[str, Any]) -> Dataset:
        if is_framework_pickle(source) and gt is not None:
            return _check_side(read_framework_pickle(source, gt), str(source), "pred")
        if isinstance(source, (str, Path)):
            return read_side(Path(source), "pred")
        ds, name = dataset_from_source(source, gt, "<predictions>")
        return _check_side(ds, name, "pred")

    def evaluate(self, pred: Dataset, gt: Dataset, options: Mapping[str, Any],
                 sources: tuple[str, str], progress: Progress | None = None) -> ScoreResult:
        from fpeval.metrics.waymo import evaluate_inputs, load_config, prepare

        cfg = load_config(options["config"])
        per_frame = per_frame_counts(gt, pred)
        inputs = prepare(gt, pred, difficulty_rule=options["difficulty_rule"], config=cfg,
                         gt_path=sources[1], pred_path=sources[0])
        if progress is not None:
            progress.start("scoring", inputs.n_frames, "frames")
        result = evaluate_inputs(inputs, breakdown=options["breakdown"], legacy_ap=options["legacy_ap"],
                                 config=cfg, progress=advance_of(progress), workers=options["workers"])
        result.options = {k: options[k] for k in ("breakdown", "difficulty_rule", "legacy_ap")}
        arrays = result.pr_arrays()
        pr = {
            str(name): {key: arrays[key][i] for key in ("precision", "recall", "precision_ha", "tp", "fp", "fn")}
            | {"score_cutoffs": arrays["score_cutoffs"]}
            for i, name in enumerate(arrays["names"].tolist())
        }
        note = unreported_classes_note(pred, tuple(cfg.reported_types))
        return ScoreResult("waymo", result.to_json(), pr, per_frame, dict(options), raw=result,
                           notes=[note] if note else [])

    def write_outputs(self, result: ScoreResult, options: Mapping[str, Any]) -> list[Path]:
        if options["pr_out"] is None:
            return []
        with atomic_output(options["pr_out"]) as handle:
            np.savez_compressed(handle, **result.raw.pr_arrays())
        return [options["pr_out"]]

    def report(self, result: ScoreResult) -> list[ReportTable]:
        opts = result.options
        integration = "packages <= 1.3 (--legacy-ap)" if opts["legacy_ap"] else "packages >= 1.4"
        doc = result.metrics
        tables = [_percent_table(
            f"Waymo 3D detection, OBJECT_TYPE, difficulty rule '{opts['difficulty_rule']}', AP integration of {integration}",
            doc["metrics"],
        )]
        tables += [_percent_table(name, table) for name, table in doc["breakdowns"].items()]
        c = doc["counts"]
        result.notes.append(
            f"{c['frames']} frames ({c['frames_only_in_predictions']} only in predictions), "
            f"{c['gt_boxes']} GT boxes ({c['gt_dropped_zero_points']} 0-point GT dropped), {c['predictions']} predictions"
        )
        return tables

    # ---- per-frame matching (pictures) --------------------------------------------------
    def frame_errors(self, pred: Dataset, gt: Dataset, cutoff: float,
                     options: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """FN counts every evaluated GT (LEVEL_2); ``fn_level_1`` only the LEVEL_1 ones."""
        from fpeval.metrics.waymo import load_config, prepare
        from fpeval.metrics.waymo.frames import FN1, FN2, FP, TP, frame_errors

        cfg = load_config(options.get("config"))
        inputs = prepare(gt, pred, difficulty_rule=options.get("difficulty_rule", "official"), config=cfg)
        counts = frame_errors(inputs, cutoff, cfg, options.get("workers", 0))
        ids = per_frame_counts(gt, pred)["frame_id"]
        return {"frame_id": ids, "tp": counts[:, TP], "fp": counts[:, FP], "fn": counts[:, FN2],
                "fn_level_1": counts[:, FN1]}

    def match_frames(self, pred: Dataset, gt: Dataset, frame_ids: list[str], cutoff: float,
                     options: Mapping[str, Any]) -> list[FrameMatch]:
        from fpeval.metrics.waymo import load_config, prepare
        from fpeval.metrics.waymo.frames import input_rows, match_frame

        cfg = load_config(options.get("config"))
        rule = options.get("difficulty_rule", "official")
        inputs = prepare(gt, pred, difficulty_rule=rule, config=cfg)
        g_rows, p_rows, level = input_rows(gt, pred, rule, cfg)
        position = {fid: i for i, fid in enumerate(per_frame_counts(gt, pred)["frame_id"].tolist())}
        gt_status = np.full(gt.num_boxes, "ignored", dtype="<U7")
        pred_status = np.full(pred.num_boxes, "ignored", dtype="<U7")
        gt_match = np.full(gt.num_boxes, -1, dtype=np.int64)
        pred_match = np.full(pred.num_boxes, -1, dtype=np.int64)
        thresholds = ", ".join(f"{name.lower()} {cfg.iou_thresholds[cfg.type_id(name)]:g}" for name in cfg.reported_types)
        out = []
        for fid in frame_ids:
            f = position[fid]
            ga, gb, pa, pb = inputs.g_off[f], inputs.g_off[f + 1], inputs.p_off[f], inputs.p_off[f + 1]
            gm, pm = match_frame(inputs, f, cutoff, cfg)
            g_here, p_here = g_rows[ga:gb], p_rows[pa:pb]
            gt_status[g_here] = np.where(gm >= 0, "tp", "fn")
            gt_match[g_here] = np.where(gm >= 0, p_here[np.maximum(gm, 0)] if len(p_here) else -1, -1)
            score32 = inputs.p_score[pa:pb]
            above = ~np.isnan(score32) & (np.float32(cutoff) <= score32)
            in_nlz = inputs.p_nlz[pa:pb]  # unmatched in a no-label zone: not a false positive
            pred_status[p_here] = np.where(pm >= 0, "tp", np.where(~above, "below", np.where(in_nlz, "ignored", "fp")))
            pred_match[p_here] = np.where(pm >= 0, g_here[np.maximum(pm, 0)] if len(g_here) else -1, -1)
            out.append(frame_match_of(gt, pred, fid, cutoff, f"3D IoU >= {thresholds}; Hungarian per class",
                                      gt_status, gt_match, level, pred_status, pred_match))
        return out
