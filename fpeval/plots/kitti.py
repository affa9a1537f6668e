"""KITTI precision / recall curves: one panel per class and metric, one curve per difficulty.

Drawn from the protocol's ``pr`` arrays (``"metric:class:overlap_set:difficulty"`` ->
``precision`` / ``recall`` / ``aos``, the 41 points after the envelope), the way the devkit's
``evaluate_object`` plots them (``*_detection.txt`` -> ``plot/*.pdf``): recall on x, precision
on y, easy / moderate / hard. One picture per overlap set (``kitti_pr_standard.png``,
``kitti_pr_loose.png``). Lines carry gids ``"<curve name>|precision"``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from fpeval.plots.canvas import PlotFile, new_figure, save

COLOURS = {"easy": "#1b9e77", "moderate": "#d95f02", "hard": "#7570b3"}
LABELS = {"bbox": "2D box", "bev": "BEV", "3d": "3D", "aos": "AOS"}


def kitti_pr(result: Any, directory: str | Path) -> list[PlotFile]:
    """The curve pictures of a KITTI :class:`~fpeval.protocols.ScoreResult` into ``directory``."""
    summary = result.metrics
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    classes, diffs = summary["classes"], summary["difficulties"]
    metrics = ["bbox", "bev", "3d"]
    files = []
    for oset in summary["min_overlap"]:
        fig = new_figure(3.6 * len(metrics), 3.3 * len(classes) + 0.7)
        w, h = fig.get_size_inches()
        axes = fig.subplots(len(classes), len(metrics), squeeze=False, gridspec_kw={
            "left": 0.7 / w, "right": 1 - 0.2 / w, "bottom": 0.55 / h, "top": 1 - 0.75 / h,
            "hspace": 0.45, "wspace": 0.25})
        for r, cls in enumerate(classes):
            for c, metric in enumerate(metrics):
                ax = axes[r, c]
                for diff in diffs:
                    name = f"{metric}:{cls}:{oset}:{diff}"
                    arr = result.pr[name]
                    n = max(len(np.asarray(arr["thresholds"])), 1)
                    ap = summary["AP_R40"][oset][cls][metric][diff]
                    ax.plot(np.asarray(arr["recall"])[:n], np.asarray(arr["precision"])[:n], color=COLOURS.get(diff),
                            lw=1.6, gid=f"{name}|precision", label=f"{diff}: AP40 {ap:.1f}")
                mo = summary["min_overlap"][oset][metric][cls]
                ax.set_xlim(0, 1)
                ax.set_ylim(0, 1.02)
                ax.set_xlabel("recall")
                ax.set_ylabel("precision")
                ax.set_title(f"{cls} {LABELS[metric]} (overlap {mo:g})", fontsize=10)
                ax.grid(True, alpha=0.3)
                ax.legend(loc="lower left", fontsize=7)
        fig.suptitle(f"KITTI precision / recall, {oset} overlaps ({summary['iou_mode']} IoU)", fontsize=12)
        files.append(save(fig, out / f"kitti_pr_{oset}.png", f"KITTI precision / recall per class and difficulty ({oset})"))
    return files
