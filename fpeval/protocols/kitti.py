"""The KITTI 3D object detection protocol: 2D / BEV / 3D AP and AOS, R11 and R40, without CUDA.

Ground truth: an fpeval .npz from ``fpeval convert kitti`` (or a KITTI ``training/`` folder).
Predictions: an fpeval .npz, a folder of KITTI result files, an OpenPCDet / mmdetection3d KITTI
results pickle, or LiDAR boxes (the model's output, a dict of arrays): LiDAR boxes get their
camera box, 2D box and alpha from the GT's calibration as OpenPCDet's writer does.
``--kitti-iou exact`` (default) scores with float64 rotated overlaps, ``legacy`` with the
float32 kernel of the python port (published numbers; see docs/kitti.md).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fpeval import dataset
from fpeval.atomic import atomic_output
from fpeval.dataset import Column, Dataset, DatasetSpec
from fpeval.errors import InputError
from fpeval.jsonio import dumps_strict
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
)
from fpeval.protocols.sources import dataset_from_source
from fpeval.warmup import KernelGroup

PICKLES = (".pkl", ".pickle")

#: the KITTI dataset's columns (written by the KITTI converters; docs/format.md)
KITTI = DatasetSpec(
    "kitti",
    frame_columns={
        "kitti_P2": Column("float64", (3, 4), np.nan, "KITTI calib P2: rectified camera 2 projection", required=False),
        "kitti_R0_rect": Column("float64", (3, 3), np.nan, "KITTI calib R0_rect: rectifying rotation", required=False),
        "kitti_Tr_velo_to_cam": Column("float64", (3, 4), np.nan, "KITTI calib Tr_velo_to_cam: LiDAR -> camera 0",
                                       required=False),
        "image_shape": Column("int64", (2,), -1, "KITTI image height, width in pixels; -1 = unknown", required=False),
    },
    box_columns={
        "kitti_truncated": Column("float64", (), -1.0, "KITTI label: truncation 0..1 (-1 DontCare)", required=False),
        "kitti_occluded": Column("int8", (), -1, "KITTI label: occlusion 0 visible .. 3 unknown (-1 DontCare)",
                                 required=False),
        "kitti_alpha": Column("float64", (), -10.0, "KITTI label: observation angle, radians (-10 = none)", required=False),
        "kitti_bbox": Column("float64", (4,), np.nan, "KITTI label: 2D box x1, y1, x2, y2 in image 2, pixels",
                             required=False),
        "kitti_dimensions": Column("float64", (3,), np.nan, "KITTI label: height, width, length, metres (the file's order)",
                                   required=False),
        "kitti_location": Column("float64", (3,), np.nan,
                                 "KITTI label: bottom centre x, y, z in the rectified camera frame, metres", required=False),
        "kitti_rotation_y": Column("float64", (), np.nan, "KITTI label: rotation about the camera y axis, radians",
                                   required=False),
    },
    scores_in_unit_interval=False,
    points_frame="lidar",
)


def _fmt(v: float) -> str:
    return "nan" if v != v else f"{v:.2f}"


def is_kitti_root(path: Path) -> bool:
    """A KITTI ``training/`` folder: ``label_2/`` and ``calib/`` inside."""
    return path.is_dir() and (path / "label_2").is_dir() and (path / "calib").is_dir()


def is_results_folder(path: Path) -> bool:
    """A folder holding ``*.txt`` result files (and no ``label_2/``)."""
    return path.is_dir() and not is_kitti_root(path) and any(path.glob("*.txt"))


class KittiProtocol(ScoringProtocol):
    name = "kitti"
    title = "KITTI 3D object detection (2D / BEV / 3D AP, AOS; R11 and R40)"
    short_title = "KITTI"
    datasets = (KITTI,)
    pictures = "fpeval.plots.kitti:kitti_pr"
    cli_modules = ("fpeval.cli.kitti_convert",)
    file_kinds = (
        FileKind("kitti_training", "KITTI object folder (label_2/ + calib/)", roles=("gt",), folder=True),
        FileKind("kitti_results", "folder of KITTI result files (<frame>.txt with scores)", roles=("pred",),
                 needs_gt=True, folder=True, dataset_summary=False),
    )
    read_options = (
        OptionSpec("split", str, None, "KITTI folder: train / val / trainval / test (ImageSets) or a file of ids.",
                   metavar="NAME|FILE"),
    )
    kernels = (
        KernelGroup("kitti", "KITTI metric (2D / BEV / 3D overlaps, exact and legacy; matching)",
                    ("fpeval.metrics.kitti.overlaps", "fpeval.metrics.kitti.legacy_iou", "fpeval.metrics.kitti.algo",
                     "fpeval.metrics.iou"),
                    ("fpeval.metrics.kitti.overlaps:warm_up", "fpeval.metrics.kitti.algo:warm_up"), 25.0),
    )
    options = (
        OptionSpec("kitti_iou", str, "exact", "BEV / 3D overlaps: exact (float64) or legacy (the python port's float32 "
                   "kernel, as published numbers).", choices=("exact", "legacy")),
        OptionSpec("kitti_config", Path, None, "A KITTI config JSON (default: kitti_detection).", metavar="PATH"),
        OptionSpec("curves_out", Path, None, "Write every precision / recall / AOS curve (JSON).", metavar="PATH",
                   output=True),
    )

    # ---- inputs -------------------------------------------------------------------------
    def class_names(self) -> tuple[str, ...]:
        from fpeval.protocol_data import kitti_detection

        return tuple(kitti_detection()["type_names"])

    def sniff(self, path: Path, head: bytes) -> str | None:
        if is_kitti_root(path):
            return "kitti_training"
        if is_results_folder(path):
            return "kitti_results"
        return None

    def warm_up(self) -> threading.Thread:
        def run() -> None:
            from fpeval.metrics.kitti.algo import warm_up

            warm_up()

        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        return thread

    def read(self, paths, kind, *, role=None, gt=None, gt_path=None, progress=None, warnings=None,
             split: str | None = None, **options: Any) -> Dataset:
        """A KITTI ``training/`` folder (``split``) or a folder of result files (against ``gt``)."""
        if len(paths) != 1:
            raise InputError(str(paths[1]), "one KITTI folder at a time")
        return self._read_path(Path(paths[0]), "gt" if kind == "kitti_training" else "pred", gt, split=split)

    def summarize_file(self, path: Path, kind: str, role: str | None = None) -> dict[str, Any]:
        """``inspect`` of a result folder (read without the GT): files, detections per type,
        score range; a ``training/`` folder is read and summarised as a Dataset."""
        if kind != "kitti_results":
            from fpeval.summary import summarize

            return summarize(self._read_path(Path(path), "gt"))
        from fpeval.converters.kitti_labels import parse_label_lines

        files = sorted(Path(path).glob("*.txt"))
        types: dict[str, int] = {}
        scores = []
        for f in files:
            rows = parse_label_lines(str(f), f.read_text(), with_score=True)
            for name in rows["name"].tolist():
                types[name] = types.get(name, 0) + 1
            scores.append(rows["score"])
        s = np.concatenate(scores) if scores else np.zeros(0)
        s = s[np.isfinite(s)]
        return {"files": len(files), "empty_files": sum(1 for f in files if not f.read_text().strip()),
                "detections": int(sum(types.values())), "types": dict(sorted(types.items())),
                "score_range": [float(s.min()), float(s.max())] if s.size else None}

    def _read_path(self, p: Path, role: str, gt: Dataset | None = None, split: str | None = None) -> Dataset:
        if not p.exists():
            raise InputError(str(p), "no such file or folder")
        if role == "gt":
            if p.is_dir() and not is_kitti_root(p):
                raise InputError(str(p), "is a folder but not a KITTI training/ folder (label_2/ and calib/)")
            if is_kitti_root(p):
                from fpeval.converters.kitti_labels import read_kitti

                return read_kitti(p, split)
            return dataset.load(p)
        if gt is None:
            raise InputError(str(p), "KITTI predictions are read against the ground truth: give the GT")
        if p.is_dir():
            from fpeval.converters.kitti_results import read_results

            return read_results(p, gt)
        if not dataset.is_fpeval_file(p) and (p.suffix.lower() in PICKLES or _is_pickle(p)):
            from fpeval.converters.kitti_annos import read_annos_pkl

            return read_annos_pkl(p, gt)
        return dataset.load(p)

    def load_gt(self, source: Source, options: Mapping[str, Any]) -> Dataset:
        if isinstance(source, (str, Path)):
            gt, name = self._read_path(Path(source), "gt"), str(source)
        else:
            gt, name = dataset_from_source(source, None, "<ground truth>")
        if gt.meta.kind != "gt" or gt.meta.dataset != "kitti":
            raise InputError(name, f"GT must be KITTI ground truth (kind 'gt'), got {gt.meta.dataset} '{gt.meta.kind}'",
                             field="meta")
        return gt

    def load_pred(self, source: Source, gt: Dataset, options: Mapping[str, Any]) -> Dataset:
        if isinstance(source, (str, Path)):
            pred, name = self._read_path(Path(source), "pred", gt), str(source)
        else:
            pred, name = dataset_from_source(source, gt, "<predictions>")
        if pred.meta.kind != "pred":
            raise InputError(name, f"expected predictions (kind 'pred'), got kind '{pred.meta.kind}'", field="meta.kind")
        return self.finish_predictions(pred, gt, name)

    def finish_predictions(self, preds: Dataset, gt: Dataset, name: str = "<predictions>") -> Dataset:
        """LiDAR predictions (no ``kitti_*`` camera columns) completed from the GT's calibration."""
        from fpeval.converters.kitti_results import with_camera_columns

        out, notes = with_camera_columns(preds, gt, name)
        if notes:
            out = out.with_meta(extra={**out.meta.extra, "notes": notes})
        return out

    def export(self, ds: Dataset, output: Path, *, gt: Dataset | None = None, name: str | None = None,
               **options: Any) -> list[Path]:
        """KITTI submission files: one ``<frame_id>.txt`` per frame in folder ``output``."""
        from fpeval.converters.kitti_results import write_results

        return write_results(ds, output, gt, name or ds.meta.source or None)

    # ---- scoring ------------------------------------------------------------------------
    def _inputs(self, pred: Dataset, gt: Dataset, options: Mapping[str, Any]):
        from fpeval.metrics.kitti import from_dataset, load_config

        extra = sorted(set(pred.frame_id.tolist()) - set(gt.frame_id.tolist()))
        if extra and pred.num_boxes:
            counts = dict(zip(pred.frame_id.tolist(), np.diff(pred.frame_offsets).tolist(), strict=True))
            with_boxes = [f for f in extra if counts[f]]
            if with_boxes:
                raise InputError(pred.meta.source or "<predictions>",
                                 f"frame '{with_boxes[0]}' is not a frame of the ground truth", field="frame_id")
        cfg = load_config(options.get("kitti_config"))
        pred = self.finish_predictions(pred, gt, pred.meta.source or "<predictions>")  # LiDAR-only batches
        ids = gt.frame_id
        return cfg, from_dataset(gt, ids, gt.meta.source or "<ground truth>"), \
            from_dataset(pred, ids, pred.meta.source or "<predictions>")

    def evaluate(self, pred: Dataset, gt: Dataset, options: Mapping[str, Any],
                 sources: tuple[str, str], progress: Progress | None = None) -> ScoreResult:
        from fpeval.metrics.kitti import evaluate_boxes

        cfg, g, d = self._inputs(pred, gt, options)
        if progress is not None:
            progress.start("scoring", 3 * len(cfg.classes), "classes")
        result = evaluate_boxes(g, d, cfg, options["kitti_iou"], advance_of(progress))
        pr = {":".join(k): {"precision": v["precision"], "recall": v["recall"], "aos": v["aos"],
                            "thresholds": v["thresholds"]} for k, v in result.curves.items()}
        notes = list(pred.meta.extra.get("notes", [])) if isinstance(pred.meta.extra.get("notes"), list) else []
        if options["kitti_iou"] == "legacy":
            notes.append("KITTI: legacy IoU (the python port's float32 rotated overlap, identical boxes below 1): "
                         "numbers comparable with published ones, not exact overlaps")
        if not result.compute_aos:
            notes.append("KITTI: no AOS (the predictions have no alpha, or the GT's first box has alpha -10)")
        few = [f"{c} {dname}" for (c, dname), n in result.num_valid_gt.items() if 0 < n < cfg.num_sample_points - 1]
        if few:
            notes.append(f"KITTI: fewer than {cfg.num_sample_points - 1} evaluated GT boxes for {', '.join(few[:4])}"
                         f"{'...' if len(few) > 4 else ''}: the port's points index thresholds, so AP stays below 100 "
                         "even for perfect predictions")
        summary = result.summary()
        return ScoreResult("kitti", summary, pr, per_frame_counts(gt, pred), dict(options), raw=result, notes=notes)

    def write_outputs(self, result: ScoreResult, options: Mapping[str, Any]) -> list[Path]:
        if options["curves_out"] is None:
            return []
        doc = {k: {n: np.asarray(a).tolist() for n, a in v.items()} for k, v in result.pr.items()}
        with atomic_output(options["curves_out"], "w") as handle:
            handle.write(dumps_strict(doc) + "\n")
        return [options["curves_out"]]

    def report(self, result: ScoreResult) -> list[ReportTable]:
        raw = result.raw
        tables = []
        metrics = ["bbox", "bev", "3d"] + (["aos"] if raw.compute_aos else [])
        label = {"bbox": "2D bbox", "bev": "BEV", "3d": "3D", "aos": "AOS"}
        for which in ("AP_R40", "AP_R11"):
            rows = []
            for oset in raw.cfg.overlap_sets:
                for cls in raw.cfg.classes:
                    mo = "/".join(f"{raw.cfg.min_overlap(oset, m, cls):g}" for m in ("bbox", "bev", "3d"))
                    for m in metrics:
                        rows.append((f"{cls} @{mo}", label[m],
                                     *[_fmt(raw.ap[(m, cls, oset, d)][which]) for d in raw.cfg.difficulties]))
            tables.append(ReportTable(f"KITTI {which} ({raw.iou_mode} IoU)", ("class @overlaps", "metric",
                                      *raw.cfg.difficulties), tuple(rows)))
        return tables

    # ---- per-frame matching (pictures) --------------------------------------------------
    def _marks(self, pred: Dataset, gt: Dataset, cutoff: float, options: Mapping[str, Any]):
        from fpeval.metrics.kitti.frames import mark_boxes

        cfg, g, d = self._inputs(pred, gt, options)
        marks = mark_boxes(g, d, cfg, options.get("kitti_iou", "exact"), cutoff)
        # rows of the evaluation order -> dataset rows (GT order is the dataset's; predictions
        # are re-ordered by GT frame)
        p_index = pred.frame_index()
        p_rows = np.concatenate([np.arange(pred.frame_offsets[p_index[f]], pred.frame_offsets[p_index[f] + 1])
                                 for f in gt.frame_id.tolist() if f in p_index] or [np.zeros(0, dtype=np.int64)])
        pred_status = np.full(pred.num_boxes, "ignored", dtype="<U7")
        pred_match = np.full(pred.num_boxes, -1, dtype=np.int64)
        pred_status[p_rows] = marks.dt_status
        pred_match[p_rows] = marks.dt_match
        gt_match = np.where(marks.gt_match >= 0, p_rows[np.maximum(marks.gt_match, 0)] if len(p_rows) else -1, -1)
        return marks.rule, marks.gt_status, gt_match, pred_status, pred_match

    def frame_errors(self, pred: Dataset, gt: Dataset, cutoff: float,
                     options: Mapping[str, Any]) -> dict[str, np.ndarray]:
        _, gt_status, _, pred_status, _ = self._marks(pred, gt, cutoff, options)
        ids = per_frame_counts(gt, pred)["frame_id"]
        row = {fid: i for i, fid in enumerate(ids.tolist())}

        def per_frame(ds: Dataset, flags: np.ndarray) -> np.ndarray:
            rows = np.array([row[f] for f in ds.frame_id.tolist()], dtype=np.int64)
            return np.bincount(np.repeat(rows, np.diff(ds.frame_offsets))[flags], minlength=len(ids)).astype(np.int64)

        return {"frame_id": ids, "tp": per_frame(pred, pred_status == "tp"), "fp": per_frame(pred, pred_status == "fp"),
                "fn": per_frame(gt, gt_status == "fn")}

    def match_frames(self, pred: Dataset, gt: Dataset, frame_ids: list[str], cutoff: float,
                     options: Mapping[str, Any]) -> list[FrameMatch]:
        rule, gt_status, gt_match, pred_status, pred_match = self._marks(pred, gt, cutoff, options)
        level = np.ones(gt.num_boxes, dtype=np.int64)
        return [frame_match_of(gt, pred, fid, cutoff, rule, gt_status, gt_match, level, pred_status, pred_match)
                for fid in frame_ids]


def _is_pickle(path: Path) -> bool:
    from fpeval import filetype

    return path.is_file() and filetype.guess(filetype.read_head(path, 64)) in ("pickle", "zip")
