"""``fpeval demo`` step: a synthetic nuScenes dataroot converted, a results JSON round-tripped.

Files left in the demo folder for later steps (the nuScenes scoring step reads them):
``nuscenes_dataroot/`` (v1.0-mini tables), ``nuscenes_gt.npz`` (mini_val ground truth),
``nuscenes_results.json`` (noisy predictions, official format) and ``nuscenes_pred.npz``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from fpeval import dataset
from fpeval.demo.section import DemoSection, command_line
from fpeval.synthetic_nuscenes import (
    NuScenesSpec,
    ResultsSpec,
    synthetic_results,
    write_dataroot,
    write_results,
)


def step_nuscenes_convert(workdir: Path) -> DemoSection:
    """Generate v1.0-mini-like tables, convert mini_val, make a results JSON, convert and export it."""
    from fpeval.converters.nuscenes_results import read_results, results_document
    from fpeval.converters.nuscenes_tables import convert_tables

    root = workdir / "nuscenes_dataroot"
    spec = NuScenesSpec(version="v1.0-mini", scenes={"mini_val": 2, "mini_train": 2}, samples_per_scene=20,
                        annotations_per_sample=40, seed=11, grouped_annotations=False)
    counts = write_dataroot(root, spec)
    t = time.perf_counter()
    gt = convert_tables(root, spec.version, "mini_val")
    convert_s = time.perf_counter() - t
    gt_path = workdir / "nuscenes_gt.npz"
    dataset.save(gt, gt_path)
    results_path = workdir / "nuscenes_results.json"
    write_results(results_path, synthetic_results(gt, ResultsSpec(seed=11, false_positives=20, num_pts="some")))
    preds = read_results(results_path, gt)
    pred_path = workdir / "nuscenes_pred.npz"
    dataset.save(preds, pred_path)
    back = workdir / "nuscenes_results_export.json"
    write_results(back, results_document(preds, gt))
    lossless = back.read_bytes() == results_path.read_bytes()
    nan_vel = int(np.isnan(gt.boxes["velocity"][:, 0]).sum())
    rows = [
        ["tables (all splits)", f"{counts['sample']} samples, {counts['sample_annotation']} annotations, {counts['sample_data']} sample_data"],
        ["GT mini_val", f"{gt.num_frames} samples, {gt.num_boxes} boxes ({nan_vel} NaN velocities, {int(gt.boxes['in_bike_rack'].sum())} in bike racks)"],
        ["sweeps per sample", f"{np.diff(gt.sweep_offsets).min()}..{np.diff(gt.sweep_offsets).max()}"],
        ["conversion", f"{convert_s * 1000:.0f} ms"],
        ["results JSON", f"{preds.num_frames} samples, {preds.num_boxes} boxes"],
        ["export == original JSON", "byte-identical" if lossless else "DIFFERENT"],
    ]
    return DemoSection(
        name="nuscenes_convert",
        title="nuScenes tables -> fpeval GT; results JSON -> npz -> results JSON",
        columns=["what", "value"],
        rows=rows,
        notes=["Generated tables load in the official devkit; the converter reads them without it."],
        files={"nuscenes_dataroot": str(root), "nuscenes_gt": str(gt_path), "nuscenes_results": str(results_path),
               "nuscenes_pred": str(pred_path)},
        commands=[command_line("convert", "nuscenes", root, "--version", spec.version, "--split", "mini_val", "-o", gt_path),
                  command_line("convert", "nuscenes-results", results_path, "--gt", gt_path, "-o", pred_path)],
        metrics={"gt_boxes": gt.num_boxes, "pred_boxes": preds.num_boxes, "lossless_export": lossless},
    )
