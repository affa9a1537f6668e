"""``fpeval demo`` step: a small synthetic nuScenes dataroot converted and scored.

Generates a v1.0-mini-style dataroot (two mini_val scenes) and a noisy results JSON, converts
both to fpeval .npz (``convert nuscenes`` / ``convert nuscenes-results``) and scores them with
the devkit-identical metric, showing mAP, the TP errors and NDS per class.
"""

from __future__ import annotations

from pathlib import Path

from fpeval import dataset
from fpeval.demo import DemoSection


def step_nuscenes(workdir: Path) -> DemoSection:
    from converters.nuscenes_results import read_results
    from converters.nuscenes_tables import convert_tables
    from fpeval.synthetic_nuscenes import (
        NuScenesSpec,
        ResultsSpec,
        synthetic_results,
        write_dataroot,
        write_results,
    )
    from metrics.nuscenes import evaluate
    from metrics.nuscenes.config import TP_METRICS

    root = workdir / "nuscenes_dataroot"
    write_dataroot(root, NuScenesSpec(version="v1.0-mini", scenes={"mini_val": 2}, samples_per_scene=10, annotations_per_sample=30, seed=3))
    gt = convert_tables(root, "v1.0-mini", "mini_val")
    gt_path, results_path, pred_path = workdir / "nuscenes_gt.npz", workdir / "nuscenes_results.json", workdir / "nuscenes_pred.npz"
    dataset.save(gt, gt_path)
    write_results(results_path, synthetic_results(gt, ResultsSpec(seed=4)))
    pred = read_results(results_path, gt)
    dataset.save(pred, pred_path)
    result = evaluate(gt, dataset.load(pred_path))
    aps = result.mean_dist_aps
    rows = [[name, f"{aps[name]:.3f}", *(f"{result.label_tp_errors[name][m]:.3f}" for m in TP_METRICS)] for name in result.cfg.class_names]
    errors = ", ".join(f"{m} {v:.3f}" for m, v in result.tp_errors.items())
    return DemoSection(
        name="nuscenes",
        title="nuScenes detection metric (devkit 1.2.0 rules) on a synthetic mini_val",
        columns=["class", "AP", "ATE", "ASE", "AOE", "AVE", "AAE"],
        rows=rows,
        notes=[f"mAP {result.mean_ap:.4f}  NDS {result.nd_score:.4f}  ({errors})",
               f"{gt.num_frames} samples, {gt.num_boxes} GT boxes, {pred.num_boxes} predictions; "
               f"same as: fpeval score {results_path.name} {gt_path.name}"],
        files={"gt": str(gt_path), "results": str(results_path), "pred": str(pred_path)},
        metrics={"mean_ap": result.mean_ap, "nd_score": result.nd_score},
    )
