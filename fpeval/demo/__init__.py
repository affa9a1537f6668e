"""The built-in end-to-end run on generated data (``fpeval demo``): no downloads.

Each step is a function in its own module of this package: it takes the working folder and
returns a :class:`~fpeval.demo.section.DemoSection` (a titled table, notes, the files it kept and
fpeval commands that use them); the CLI renders them. :data:`STEPS` lists the steps in order.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from fpeval.demo.format import step_format
from fpeval.demo.model import step_model  # the NumPy FastPillars, tiny config
from fpeval.demo.nuscenes import step_nuscenes  # nuScenes metric
from fpeval.demo.nuscenes_convert import step_nuscenes_convert  # nuScenes tables -> npz
from fpeval.demo.pictures import step_pictures  # curves, a frame, the HTML report (fpeval[plot])
from fpeval.demo.section import DemoSection, DemoStep
from fpeval.demo.tracking import step_tracking  # nuScenes tracker + tracking metric
from fpeval.demo.waymo import step_waymo  # Waymo metric

STEPS: list[DemoStep] = [step_format, step_waymo, step_nuscenes_convert, step_nuscenes, step_tracking, step_pictures,
                         step_model]

__all__ = ["STEPS", "DemoSection", "DemoStep", "run_demo", "step_format", "step_model", "step_nuscenes",
           "step_nuscenes_convert", "step_pictures", "step_tracking", "step_waymo"]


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
