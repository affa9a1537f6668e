"""The Waymo Open Dataset detection protocol: AP / APH at LEVEL_1 / LEVEL_2 (op 1.6.7)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fpeval.atomic import atomic_output
from fpeval.dataset import Column, Dataset, DatasetSpec
from fpeval.errors import InputError, MissingExtraError
from fpeval.protocols.base import (
    STATUS_DTYPE,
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
    unreported_classes_note,
)
from fpeval.protocols.base import BoxStatus as S
from fpeval.protocols.frame_filter import (
    FRAMES_CHOICES,
    FRAMES_HELP,
    frames_note,
    frames_with_predictions,
)
from fpeval.warmup import KernelGroup

# --breakdown values: the generator keys of fpeval.metrics.waymo.breakdowns (and 'none').
_BREAKDOWNS = ("none", "object_type", "range", "velocity", "size", "one_shard", "all_but_sign", "time_of_day",
               "location", "weather")


def _percent_table(title: str, table: Mapping[str, Any]) -> ReportTable:
    """Percent with two decimals, the way papers report them."""
    levels = ("LEVEL_1", "LEVEL_2")
    columns = ("class", *(f"{lv} {m}" for lv in levels for m in ("AP", "APH")))
    rows = tuple(
        (cls, *(f"{100 * v[lv][m]:.2f}" for lv in levels for m in ("AP", "APH"))) for cls, v in table.items()
    )
    return ReportTable(title, columns, rows)


WAYMO = DatasetSpec(
    "waymo",
    sequence_column="context_name",
    frame_columns={
        "context_name": Column("U", (), "", "Waymo segment context name", required=False),
        "source_file": Column("U", (), "", "Waymo .tfrecord: file name of the segment holding the frame's record (relative to --dataroot)", required=False),
        "record_offset": Column("int64", (), -1, "Waymo .tfrecord: byte offset of the frame's record (its TFRecord header) in source_file; -1 = unknown", required=False),
        "time_of_day": Column("U", (), "", "Waymo context.stats.time_of_day (Day, Dawn/Dusk, Night); '' = unknown", required=False),
        "location": Column("U", (), "", "Waymo context.stats.location (location_phx, location_sf, location_other...); '' = unknown", required=False),
        "weather": Column("U", (), "", "Waymo context.stats.weather (sunny, rain...); '' = unknown", required=False),
    },
    box_columns={
        "overlap_nlz": Column("bool", (), False, "Waymo prediction overlaps a no-label zone", required=False),
        "source_index": Column("int64", (), -1, "Waymo .bin: 0-based position of the object in the source file(s) given, in order; export writes boxes in this order, so .bin -> .npz -> .bin keeps the file's object order", required=False),
    },
    scores_in_unit_interval=True,  # metrics.proto scores are probabilities
    points_frame="ego",  # Det3D's and fpeval's Waymo point files are in the vehicle frame
)


_W = "fpeval.protocols.waymo_io:"


class WaymoProtocol(ScoringProtocol):
    name = "waymo"
    title = "Waymo Open Dataset 3D detection (AP / APH, LEVEL_1 / LEVEL_2)"
    short_title = "Waymo"
    datasets = (WAYMO,)
    options = (
        OptionSpec("breakdown", str, "object_type",
                   "Breakdown generators, comma-separated as the op's breakdown_generator_ids: object_type (always), "
                   "range, velocity, size, one_shard, all_but_sign; time_of_day, location, weather (non-official, "
                   "from the GT's context.stats).",
                   choices=_BREAKDOWNS, metavar="LIST", multiple=True),
        OptionSpec("frames", str, "all", FRAMES_HELP, choices=FRAMES_CHOICES),
        OptionSpec("difficulty_rule", str, "official",
                   "'official' keeps labelled LEVEL_2; 'centerpoint' applies the points rule to every box, as det3d's GT export does.",
                   choices=("official", "centerpoint")),
        OptionSpec("legacy_ap", bool, False, "The AP integration of packages <= 1.3 (used by older papers)."),
        OptionSpec("pr_out", Path, None, "Write precision / recall / TP / FP / FN per cutoff to this .npz.",
                   metavar="PATH", output=True),
        OptionSpec("config", Path, None, "A metrics config JSON (default: the community config, waymo_detection.json).",
                   metavar="PATH"),
    )

    file_kinds = (
        FileKind("waymo_objects", "Waymo Objects .bin (protobuf)"),
        FileKind("tfrecord", "Waymo v1 .tfrecord segment", roles=("gt",)),
        FileKind("waymo_v2", "Waymo v2 parquet folder (lidar_box/)", roles=("gt",), folder=True),
    )
    read_options = (
        OptionSpec("verify_crc", bool, True, ".tfrecord: check the CRC32C of every record."),
    )
    export_options = (
        OptionSpec("max_shard_bytes", float, 1.5e9, "Start a new .bin shard past this many bytes.", metavar="BYTES"),
    )
    kernels = (
        KernelGroup("waymo", "Waymo metric (candidate pairs, 3D IoU, matching, measurements)",
                    ("fpeval.metrics.iou", "fpeval.metrics.matching", "fpeval.metrics.waymo.measurements"),
                    (_W + "warm_measurements", _W + "warm_pairs"), 15.0, background=True),
        KernelGroup("waymo_read", "Waymo Objects .bin decoder", ("fpeval.converters.waymo_objects_wire",),
                    (_W + "warm_read",), 5.0),
        KernelGroup("waymo_write", "Waymo Objects .bin encoder", ("fpeval.converters.waymo_objects_wire",),
                    (_W + "warm_write",), 4.0),
        KernelGroup("tfrecord", "TFRecord CRC32C", ("fpeval.converters.waymo_tfrecord",), (_W + "warm_tfrecord",), 1.0),
        KernelGroup("waymo_points", "Waymo range images -> points", ("fpeval.converters.waymo_range_images",),
                    (_W + "warm_points",), 3.0),
    )
    pictures = "fpeval.plots.curves:waymo_pictures"
    report_options = {"breakdown": "range"}
    cli_modules = ("fpeval.cli.waymo_convert",)

    def class_names(self) -> tuple[str, ...]:
        from fpeval.protocol_data import waymo_class_names

        return waymo_class_names()

    # ---- files ------------------------------------------------------------------------------
    def sniff(self, path: Path, head: bytes) -> str | None:
        from fpeval.converters.waymo_sniff import content_type

        return {"objects": "waymo_objects", "tfrecord": "tfrecord", "v2": "waymo_v2"}.get(content_type(path, head))

    def read(self, paths, kind, *, role=None, gt=None, gt_path=None, progress=None, warnings=None,
             verify_crc: bool = True, **options: Any) -> Dataset:
        """Objects .bin file(s) (``role`` settles an ambiguous file), .tfrecord segments or a v2 folder."""
        try:
            from fpeval.converters.waymo_sources import classify, read_sources
        except ImportError as exc:
            raise MissingExtraError("protobuf", "waymo", f"reading {Path(paths[0]).name} ({exc})") from None
        return read_sources(classify(paths), kind=role, progress=progress, warnings=warnings, verify_crc=verify_crc)

    def export(self, ds: Dataset, output: Path, *, gt: Dataset | None = None, name: str | None = None,
               max_shard_bytes: float = 1.5e9, **options: Any) -> list[Path]:
        """An Objects .bin (sharded past ``max_shard_bytes``, in ``source_index`` order)."""
        from fpeval.converters.waymo_objects import write_objects

        return list(write_objects(ds, Path(output), max_bytes=max_shard_bytes))

    # ---- points ------------------------------------------------------------------------------
    def frame_points(self, gt: Dataset, row: int, *, points: Path | None = None,
                     dataroot: Path | None = None) -> np.ndarray | None:
        """A frame converted from a ``.tfrecord`` is decoded from its segment under ``dataroot``
        (as ``infer --dataset`` does); otherwise the frame's point file (vehicle frame)."""
        if points is None and dataroot is not None:
            from fpeval.protocols.waymo_io import segment_points

            pts = segment_points(gt, row, Path(dataroot))
            if pts is not None:
                return pts
        return super().frame_points(gt, row, points=points, dataroot=dataroot)

    def inference_kernel_groups(self) -> list[str]:
        return ["waymo_points"]  # range images decoded from the segments

    def model_inputs(self, gt: Dataset, dataroot: Path, cfg: Any, nsweeps: int) -> Any:
        from fpeval.protocols.waymo_io import dataset_clouds

        return dataset_clouds(gt, Path(dataroot), cfg, nsweeps)

    # ---- scoring ------------------------------------------------------------------------------
    def kernel_groups(self, preds: Source, gt: Source) -> list[str]:
        from fpeval.protocols.sniff import sniff

        bins = any(isinstance(s, (str, Path)) and sniff(s).kind == "waymo_objects" for s in (preds, gt))
        return ["waymo", "waymo_read"] if bins else ["waymo"]

    def check_side(self, ds: Dataset, name: str, role: str) -> Dataset:
        if ds.meta.dataset != "waymo":
            raise InputError(name, f"dataset is '{ds.meta.dataset}', expected 'waymo'", field="meta.dataset")
        if ds.meta.kind != role:
            what = "ground truth" if role == "gt" else "predictions"
            hint = " (a ground-truth file given as predictions?)" if role == "pred" else " (predictions given as ground truth?)"
            raise InputError(name, f"expected {what} (kind '{role}'), got kind '{ds.meta.kind}'{hint}", field="meta.kind")
        return ds

    def load(self, preds: Source, gt: Source, options: Mapping[str, Any]) -> tuple[Dataset, Dataset]:
        """Both files at once (decompression releases the GIL) while numba loads its kernels."""
        from concurrent.futures import ThreadPoolExecutor

        from fpeval import warmup
        from fpeval.metrics.waymo import slim
        from fpeval.protocols.sniff import sniff

        if not isinstance(preds, (str, Path)) or sniff(preds).read_against_gt:  # these predictions need the GT
            gt_ds = self.load_gt(gt, options)
            return slim(self.load_pred(preds, gt_ds, options)), slim(gt_ds)
        with ThreadPoolExecutor(max_workers=2) as pool:
            gt_future = pool.submit(self.load_gt, gt, options)
            pred_future = pool.submit(self.load_pred, preds, None, options)
            warmup.load(["waymo"])  # the metric's kernels, here while the files are read
            gt_ds = slim(gt_future.result())
            pred_ds = slim(pred_future.result())
        return pred_ds, gt_ds

    def slim_predictions(self, preds: Dataset) -> Dataset:
        from fpeval.metrics.waymo import slim

        return slim(preds)

    def evaluate(self, pred: Dataset, gt: Dataset, options: Mapping[str, Any],
                 sources: tuple[str, str], progress: Progress | None = None) -> ScoreResult:
        from fpeval.metrics.waymo import evaluate_inputs, load_config, prepare
        from fpeval.metrics.waymo.breakdowns import needs_sign, parse_breakdown

        cfg = load_config(options["config"])
        keys = parse_breakdown(options["breakdown"])
        notes = []
        subset = None
        if options["frames"] == "with-predictions":
            gt, pred, subset = frames_with_predictions(gt, pred)
            notes.append(frames_note(subset))
        per_frame = per_frame_counts(gt, pred)
        inputs = prepare(gt, pred, difficulty_rule=options["difficulty_rule"], config=cfg,
                         gt_path=sources[1], pred_path=sources[0], include_sign=needs_sign(keys))
        notes += _breakdown_notes(keys, gt, inputs)
        if progress is not None:
            progress.start("scoring", inputs.n_frames, "frames")
        result = evaluate_inputs(inputs, breakdown=keys, legacy_ap=options["legacy_ap"],
                                 config=cfg, progress=advance_of(progress), workers=options["workers"])
        result.options = {k: options[k] for k in ("difficulty_rule", "legacy_ap", "frames")} | {"breakdown": ",".join(keys)}
        arrays = result.pr_arrays()
        pr = {
            str(name): {key: arrays[key][i] for key in ("precision", "recall", "precision_ha", "tp", "fp", "fn")}
            | {"score_cutoffs": arrays["score_cutoffs"]}
            for i, name in enumerate(arrays["names"].tolist())
        }
        doc = result.to_json()
        if subset is not None:
            doc["frames"] = {"rule": "with-predictions", "official": False, **subset}
            doc["non_official"] = [*doc.get("non_official", []), "frames with-predictions"]
        c = doc["counts"]
        notes.append(f"{c['frames']} frames ({c['frames_only_in_predictions']} only in predictions), "
                     f"{c['gt_boxes']} GT boxes ({c['gt_dropped_zero_points']} 0-point GT dropped), {c['predictions']} predictions")
        note = unreported_classes_note(pred, tuple(cfg.reported_types))
        if note:
            notes.append(note)
        return ScoreResult("waymo", doc, pr, per_frame, dict(options), raw=result, notes=notes)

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
        subset = " [NON-OFFICIAL: only the GT frames with predictions]" if opts.get("frames") == "with-predictions" else ""
        tables = [_percent_table(
            f"Waymo 3D detection, OBJECT_TYPE, difficulty rule '{opts['difficulty_rule']}', AP integration of {integration}{subset}",
            doc["metrics"],
        )]
        tables += _breakdown_tables(result.raw, subset)
        return tables

    def per_class(self, doc: Mapping[str, Any]) -> dict[tuple[str, str], float]:
        """``AP`` / ``APH`` per class and difficulty level (``("VEHICLE", "LEVEL_2 APH")``)."""
        out: dict[tuple[str, str], float] = {}
        for cls, levels in doc.get("metrics", {}).items():
            for level, values in levels.items():
                for name, v in values.items():
                    out[(cls, f"{level} {name}")] = float("nan") if v is None else float(v)
        return out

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
        gt_status = np.full(gt.num_boxes, S.IGNORED, dtype=STATUS_DTYPE)
        pred_status = np.full(pred.num_boxes, S.IGNORED, dtype=STATUS_DTYPE)
        gt_match = np.full(gt.num_boxes, -1, dtype=np.int64)
        pred_match = np.full(pred.num_boxes, -1, dtype=np.int64)
        thresholds = ", ".join(f"{name.lower()} {cfg.iou_thresholds[cfg.type_id(name)]:g}" for name in cfg.reported_types)
        out = []
        for fid in frame_ids:
            f = position[fid]
            ga, gb, pa, pb = inputs.g_off[f], inputs.g_off[f + 1], inputs.p_off[f], inputs.p_off[f + 1]
            gm, pm = match_frame(inputs, f, cutoff, cfg)
            g_here, p_here = g_rows[ga:gb], p_rows[pa:pb]
            gt_status[g_here] = np.where(gm >= 0, S.TP, S.FN)
            gt_match[g_here] = np.where(gm >= 0, p_here[np.maximum(gm, 0)] if len(p_here) else -1, -1)
            score32 = inputs.p_score[pa:pb]
            above = ~np.isnan(score32) & (np.float32(cutoff) <= score32)
            in_nlz = inputs.p_nlz[pa:pb]  # unmatched in a no-label zone: not a false positive
            pred_status[p_here] = np.where(pm >= 0, S.TP, np.where(~above, S.BELOW, np.where(in_nlz, S.IGNORED, S.FP)))
            pred_match[p_here] = np.where(pm >= 0, g_here[np.maximum(pm, 0)] if len(g_here) else -1, -1)
            out.append(frame_match_of(gt, pred, fid, cutoff, f"3D IoU >= {thresholds}; Hungarian per class",
                                      gt_status, gt_match, level, pred_status, pred_match, levels=("LEVEL_1", "LEVEL_2")))
        return out


def _breakdown_tables(raw: Any, subset: str) -> list[ReportTable]:
    """One table per generator beyond OBJECT_TYPE; a row is the op's shard name without the
    generator's prefix (``TYPE_VEHICLE_[0, 30)`` of ``RANGE_TYPE_VEHICLE_[0, 30)``)."""
    levels = ("LEVEL_1", "LEVEL_2")
    columns = ("shard", *(f"{lv} {m}" for lv in levels for m in ("AP", "APH")))
    rows: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
    official: dict[str, bool] = {}
    stripped: set[str] = set()
    for e in raw.entries:
        if e.generator == "OBJECT_TYPE":
            continue
        row = e.shard_name[len(e.generator) + 1:] or e.shard_name
        if row != e.shard_name:
            stripped.add(e.generator)
        rows.setdefault(e.generator, {}).setdefault(row, {})[f"LEVEL_{e.level}"] = {"AP": e.ap, "APH": e.aph}
        official[e.generator] = e.official
    tables = []
    for gen, shards in rows.items():
        label = "" if official[gen] else " [NON-OFFICIAL: the op declares it but does not implement it; fpeval shards by the frame's context.stats]"
        named = f" (entries {gen}_<shard>_LEVEL_k)" if gen in stripped else ""
        tables.append(ReportTable(f"Waymo {gen} breakdown{named}{label}{subset}", columns, tuple(
            (name, *(f"{100 * v[lv][m]:.2f}" if lv in v else "-" for lv in levels for m in ("AP", "APH")))
            for name, v in shards.items())))
    return tables


def _breakdown_notes(keys: tuple[str, ...], gt: Dataset, inputs: Any) -> list[str]:
    """What a person should know about the breakdowns asked for (surprising official rules)."""
    from fpeval.metrics.waymo.breakdowns import GENERATORS

    notes = []
    if "velocity" in keys:
        vel = gt.boxes.get("velocity")
        unknown = 0 if vel is None else int(np.isnan(vel).any(axis=1).sum())
        notes.append(
            "VELOCITY is a ground-truth-only breakdown (the op's rule): predictions take part in every speed "
            "shard of their type and are never sharded by their own speed; an unmatched prediction is an FP in "
            "a shard unless its largest-IoU (>= 0.01) GT is in another shard")
        if vel is None or unknown:
            notes.append(f"VELOCITY: {'all' if vel is None else unknown} GT boxes have no speed and count as "
                         "speed 0 (STATIONARY), as the op does for an object without metadata.speed_x/y")
    if "one_shard" in keys:
        notes.append("ONE_SHARD holds SIGN boxes too, as in the op")
    for key in keys:
        gen = GENERATORS[key]
        if gen.frame_field is None:
            continue
        col = inputs.frame_context.get(gen.frame_field)
        if col is None:
            notes.append(f"{gen.op_name}: the GT has no per-frame '{gen.frame_field}' (convert from .tfrecord / "
                         "v2 parquet to keep context.stats); no shards")
        else:
            missing = int((col == "").sum())
            notes.append(f"{gen.op_name} is non-official (declared in breakdown.proto, not implemented by the op): "
                         f"every box of a frame takes the frame's context.stats.{gen.frame_field}"
                         + (f"; {missing} frames without a value (frames only in predictions among them) are in "
                            "no shard" if missing else ""))
    return notes
