"""The built-in end-to-end run on generated data (``fpeval demo``): no downloads.

Each step takes the working folder and returns a :class:`DemoSection` (a titled table plus
notes); the CLI renders them. Steps are plain functions listed in :data:`STEPS`, so each part
of fpeval adds its own.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from fpeval import dataset
from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions


@dataclass
class DemoSection:
    """One step's result: ``columns`` x ``rows`` table, free-text ``notes``, files written."""

    name: str
    title: str
    columns: list[str]
    rows: list[list[object]]
    notes: list[str] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)
    metrics: dict[str, object] = field(default_factory=dict)


DemoStep = Callable[[Path], DemoSection]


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
    )


def run_demo(workdir: Path, steps: list[DemoStep] | None = None, on_step: Callable[[DemoSection], None] | None = None) -> list[DemoSection]:
    """Run every demo step in ``workdir`` (created if needed); return their sections."""
    workdir.mkdir(parents=True, exist_ok=True)
    sections = []
    for step in steps or STEPS:
        section = step(workdir)
        sections.append(section)
        if on_step is not None:
            on_step(section)
    return sections


# Steps live in their own modules, which import DemoSection from here: hence imports at the end.
from fpeval.demo_model import step_model  # noqa: E402  (the NumPy FastPillars, tiny config)
from fpeval.demo_nuscenes import step_nuscenes  # noqa: E402  (nuScenes metric)
from fpeval.demo_nuscenes_convert import step_nuscenes_convert  # noqa: E402  (nuScenes tables -> npz)
from fpeval.demo_waymo import step_waymo  # noqa: E402  (Waymo metric)

STEPS: list[DemoStep] = [step_format, step_waymo, step_nuscenes_convert, step_nuscenes, step_model]
