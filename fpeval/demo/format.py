"""Demo step: a Waymo-like set and a noisy copy written as fpeval .npz and read back."""

from __future__ import annotations

from pathlib import Path

from fpeval import dataset
from fpeval.demo.section import DemoSection, command_line
from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions


def step_format(workdir: Path) -> DemoSection:
    """Generate a Waymo-like set and a noisy copy, save both as fpeval .npz, load them back."""
    spec = SceneSpec(frames=20, gt_per_frame=40, pred_per_frame=80, seed=7)
    gt = synthetic_ground_truth(spec)
    pred = synthetic_predictions(gt, spec)
    gt_path, pred_path = workdir / "synthetic_gt.npz", workdir / "synthetic_pred.npz"
    dataset.save(gt, gt_path)
    dataset.save(pred, pred_path)
    rows = []
    for path in (gt_path, pred_path):
        back = dataset.load(path)
        rows.append([path.name, back.meta.kind, back.num_frames, back.num_boxes, f"{path.stat().st_size / 1024:.0f} KiB"])
    return DemoSection(
        name="format",
        title="Synthetic Waymo-like scenes written and re-read as fpeval .npz",
        columns=["file", "kind", "frames", "boxes", "size"],
        rows=rows,
        files={"gt": str(gt_path), "pred": str(pred_path)},
        commands=[command_line("inspect", gt_path)],
    )
