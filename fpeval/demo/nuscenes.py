"""``fpeval demo`` step: nuScenes scoring with the devkit-identical metric.

Scores the files the conversion step (:mod:`fpeval.demo.nuscenes_convert`) left in the demo folder
(``nuscenes_gt.npz``, ``nuscenes_results.json``); run alone, it runs that step first. Shows mAP, the TP errors and NDS per
class, and checks that the results JSON and its converted npz give the same numbers.
"""

from __future__ import annotations

from pathlib import Path

from fpeval import dataset
from fpeval.demo.section import DemoSection, command_line


def step_nuscenes(workdir: Path) -> DemoSection:
    from fpeval import api
    from fpeval.demo.nuscenes_convert import step_nuscenes_convert
    from fpeval.metrics.nuscenes.config import TP_METRICS

    gt_path, results_path, pred_path = workdir / "nuscenes_gt.npz", workdir / "nuscenes_results.json", workdir / "nuscenes_score_pred.npz"
    if not (gt_path.exists() and results_path.exists()):
        step_nuscenes_convert(workdir)
    gt = dataset.load(gt_path)
    pred = api.read(results_path, gt=gt)
    dataset.save(pred, pred_path)
    result = api.score(pred_path, gt_path).raw  # what `fpeval score` and fpeval.score run
    from_json = api.score(results_path, gt_path).raw
    same = from_json.label_aps == result.label_aps and from_json.nd_score == result.nd_score
    aps = result.mean_dist_aps
    rows = [[name, f"{aps[name]:.3f}", *(f"{result.label_tp_errors[name][m]:.3f}" for m in TP_METRICS)] for name in result.cfg.class_names]
    errors = ", ".join(f"{m} {v:.3f}" for m, v in result.tp_errors.items())
    return DemoSection(
        name="nuscenes",
        title="nuScenes detection metric (devkit 1.2.0 rules) on a synthetic mini_val",
        columns=["class", "AP", "ATE", "ASE", "AOE", "AVE", "AAE"],
        rows=rows,
        notes=[f"mAP {result.mean_ap:.4f}  NDS {result.nd_score:.4f}  ({errors})",
               f"{gt.num_frames} samples, {gt.num_boxes} GT boxes, {pred.num_boxes} predictions; results JSON and "
               f"npz give {'the same' if same else 'DIFFERENT'} numbers"],
        files={"gt": str(gt_path), "results": str(results_path), "pred": str(pred_path)},
        metrics={"mean_ap": result.mean_ap, "nd_score": result.nd_score},
        commands=[command_line("score", results_path, gt_path)],
    )
