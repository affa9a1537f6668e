"""Demo step: the Waymo metric on the synthetic predictions written by ``step_format``."""

from __future__ import annotations

import time
from pathlib import Path

from fpeval import dataset
from fpeval.demo.section import DemoSection, command_line


def step_waymo(workdir: Path) -> DemoSection:
    """Score synthetic_pred.npz against synthetic_gt.npz: AP / APH at LEVEL_1 / LEVEL_2 (percent)."""
    from fpeval import api

    gt_path, pred_path = workdir / "synthetic_gt.npz", workdir / "synthetic_pred.npz"
    gt = dataset.load(gt_path)
    pred = dataset.load(pred_path)
    t0 = time.perf_counter()
    scored = api.score(pred, gt, breakdown="range")  # what `fpeval score` and fpeval.score run
    seconds = time.perf_counter() - t0
    result = scored.raw
    table = result.table()
    rows = [
        [cls] + [f"{100 * levels[lv][key]:.2f}" for lv in ("LEVEL_1", "LEVEL_2") for key in ("AP", "APH")]
        for cls, levels in table.items()
    ]
    c = result.counts
    return DemoSection(
        name="waymo",
        title="Waymo 3D detection metric (official op 1.6.7 rules) on the synthetic predictions",
        columns=["class", "L1 AP", "L1 APH", "L2 AP", "L2 APH"],
        rows=rows,
        notes=[
            f"{c['frames']} frames, {c['gt_boxes']} GT ({c['gt_dropped_zero_points']} 0-point GT dropped), "
            f"{c['predictions']} predictions, scored in {seconds:.2f} s (OBJECT_TYPE + RANGE)",
        ],
        files={"gt": str(gt_path), "pred": str(pred_path)},
        metrics=result.to_json(),
        commands=[command_line("score", pred_path, gt_path, "--breakdown", "range")],
    )
