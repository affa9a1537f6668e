"""PR and TP-error curves of a scored run, drawn from the arrays the metric writes.

Each protocol names the function drawing its pictures (its ``pictures``); the Waymo and
nuScenes ones are here:

* Waymo: the ``--pr-out`` arrays (:meth:`WaymoResult.pr_arrays`): precision and the heading-
  weighted precision against recall at every score cutoff, per class and level; with
  ``--breakdown range`` one more picture with a panel per class and range shard.
* nuScenes: the ``--details-out`` curves (``metrics_details.json``, :meth:`DetectionResult.details`),
  as nuscenes-devkit's ``render.py`` draws them: PR per class at each distance threshold, the TP
  errors against recall per class at the TP threshold, and a summary of AP and TP errors per class.

Every curve's line carries a gid (``"<curve name>|<array>"``), so the arrays a picture holds can be
read back from it (:attr:`~fpeval.plots.canvas.PlotFile.drawn`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fpeval.plots.canvas import PlotFile, new_figure, save

TICKS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
LEVEL_COLOURS = {1: "#1f77b4", 2: "#d95f02"}
_OBJECT = re.compile(r"^OBJECT_TYPE_TYPE_(?P<cls>.+)_LEVEL_(?P<level>\d)$")
_RANGE = re.compile(r"^RANGE_TYPE_(?P<cls>.+?)_(?P<shard>\[.*\))_LEVEL_(?P<level>\d)$")


def _pr_axes(ax: Any, title: str) -> None:
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xticks(TICKS)
    ax.set_yticks(TICKS)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_title(title, fontsize=11)
    ax.grid(True, alpha=0.3)


def _waymo_entries(pr: Mapping[str, np.ndarray]) -> list[dict[str, Any]]:
    out = []
    for i, name in enumerate(np.asarray(pr["names"]).tolist()):
        m = _OBJECT.match(name) or _RANGE.match(name)
        if m is None:
            continue
        out.append({"name": name, "row": i, "cls": m["cls"], "shard": m.groupdict().get("shard") or "",
                    "level": int(m["level"])})
    return out


def _waymo_curve(ax: Any, pr: Mapping[str, np.ndarray], e: dict[str, Any], label_prefix: str = "",
                 ha_note: str = " (heading-weighted)") -> None:
    i = e["row"]
    colour = LEVEL_COLOURS.get(e["level"], "k")
    recall = pr["recall"][i]
    ax.plot(recall, pr["precision"][i], color=colour, lw=1.8, gid=f"{e['name']}|precision",
            label=f"{label_prefix}AP {100 * pr['ap'][i]:.2f}")
    ax.plot(recall, pr["precision_ha"][i], color=colour, lw=1.4, ls="--", gid=f"{e['name']}|precision_ha",
            label=f"{label_prefix}APH {100 * pr['aph'][i]:.2f}{ha_note}")


def waymo_pr(pr: Mapping[str, np.ndarray], path: str | Path) -> PlotFile:
    """Precision (solid) and heading-weighted precision (dashed) against recall, one panel per
    class (rows) and level (columns). ``pr``: the ``--pr-out`` arrays."""
    entries = [e for e in _waymo_entries(pr) if not e["shard"]]
    classes = list(dict.fromkeys(e["cls"] for e in entries))
    levels = sorted({e["level"] for e in entries})
    fig = new_figure(4.6 * len(levels), 3.7 * len(classes) + 0.6)
    axes = _subplots(fig, len(classes), len(levels))
    for e in entries:
        ax = axes[classes.index(e["cls"])][levels.index(e["level"])]
        _waymo_curve(ax, pr, e)
        _pr_axes(ax, f"{e['cls']}  LEVEL_{e['level']}")
        ax.legend(loc="lower left", fontsize=9)
    fig.suptitle("Waymo PR curves (one point per score cutoff)", fontsize=13)
    return save(fig, path, "Waymo precision / recall per class and level")


def waymo_pr_range(pr: Mapping[str, np.ndarray], path: str | Path) -> PlotFile | None:
    """The range breakdown: one panel per class (rows) and range shard (columns), both levels in
    each (blue LEVEL_1, orange LEVEL_2; dashed heading-weighted). None without range entries."""
    entries = [e for e in _waymo_entries(pr) if e["shard"]]
    if not entries:
        return None
    classes = list(dict.fromkeys(e["cls"] for e in entries))
    shards = list(dict.fromkeys(e["shard"] for e in entries))
    fig = new_figure(4.4 * len(shards), 3.7 * len(classes) + 0.6)
    axes = _subplots(fig, len(classes), len(shards))
    for e in entries:
        ax = axes[classes.index(e["cls"])][shards.index(e["shard"])]
        _waymo_curve(ax, pr, e, f"L{e['level']} ", "")
        _pr_axes(ax, f"{e['cls']}  range {e['shard']} m")
    for row in axes:
        for ax in row:
            ax.legend(loc="lower left", fontsize=8)
    fig.suptitle("Waymo PR curves by range (blue LEVEL_1, orange LEVEL_2; dashed: heading-weighted)", fontsize=13)
    return save(fig, path, "Waymo precision / recall per class and range shard")


# ---- nuScenes ---------------------------------------------------------------------------------
TP_PRETTY = {"trans_err": "Trans.", "scale_err": "Scale", "orient_err": "Orient.", "vel_err": "Vel.", "attr_err": "Attr."}
TP_UNITS = {"trans_err": "m", "scale_err": "1-IOU", "orient_err": "rad.", "vel_err": "m/s", "attr_err": "1-acc."}
LEGEND_HEADROOM = 1.7  # above the devkit's 1.1 x the largest error: room for the legend over the curves
TP_SHORT = {"trans_err": "ATE", "scale_err": "ASE", "orient_err": "AOE", "vel_err": "AVE", "attr_err": "AAE"}


def _subplots(fig: Any, rows: int, cols: int, top_in: float = 0.75, **kw: Any) -> Any:
    """A grid of axes with fixed margins (inches): cheaper than tight_layout, which draws twice."""
    w, h = fig.get_size_inches()
    return fig.subplots(rows, cols, squeeze=False, gridspec_kw={
        "left": 0.75 / w, "right": 1 - 0.25 / w, "bottom": 0.6 / h, "top": 1 - top_in / h,
        "hspace": 0.42, "wspace": 0.28, **kw})


def _grid(n: int) -> tuple[int, int]:
    cols = min(5, n)
    return (n + cols - 1) // cols, cols


def _nan(v: float) -> bool:
    return v != v


def nuscenes_pr(details: Mapping[str, Mapping[str, list[float]]], summary: Mapping[str, Any], path: str | Path) -> PlotFile:
    """Precision against recall per class, one curve per distance threshold (devkit
    ``class_pr_curve``), with the min-recall / min-precision lines AP is computed above.
    ``details``: the ``--details-out`` document; ``summary``: ``metrics_summary.json``."""
    cfg = summary["cfg"]
    classes = list(summary["label_aps"])
    rows, cols = _grid(len(classes))
    fig = new_figure(3.9 * cols, 3.5 * rows + 0.6)
    axes = _subplots(fig, rows, cols).ravel()
    for ax, name in zip(axes, classes, strict=False):
        for th in cfg["dist_ths"]:
            key = f"{name}:{th}"
            md = details[key]
            ap = summary["label_aps"][name][str(th)]
            ax.plot(md["recall"], md["precision"], lw=1.6, gid=f"{key}|precision", label=f"{th:g} m: AP {100 * ap:.1f}")
        ax.axvline(cfg["min_recall"], ls="--", color=(0, 0, 0, 0.35), lw=1)
        ax.axhline(cfg["min_precision"], ls="--", color=(0, 0, 0, 0.35), lw=1)
        _pr_axes(ax, f"{name}  (mean AP {100 * summary['mean_dist_aps'][name]:.1f})")
        ax.legend(loc="lower left", fontsize=8, title="dist. threshold", title_fontsize=8)
    for ax in axes[len(classes):]:
        ax.set_visible(False)
    fig.suptitle(f"nuScenes PR curves per class (dashed: min recall {cfg['min_recall']:g}, "
                 f"min precision {cfg['min_precision']:g})", fontsize=13)
    return save(fig, path, "nuScenes precision / recall per class and distance threshold")


def _max_recall_ind(confidence: np.ndarray) -> int:
    nz = np.nonzero(confidence)[0]
    return int(nz[-1]) if len(nz) else 0


def nuscenes_tp(details: Mapping[str, Mapping[str, list[float]]], summary: Mapping[str, Any], path: str | Path) -> PlotFile:
    """The five TP errors against recall per class at the TP threshold, up to the largest recall
    reached (devkit ``class_tp_curve``: legend with the class's error and unit, ``n/a`` where the
    devkit sets it NaN)."""
    cfg = summary["cfg"]
    th = cfg["dist_th_tp"]
    classes = list(summary["label_aps"])
    rows, cols = _grid(len(classes))
    fig = new_figure(3.9 * cols, 3.5 * rows + 0.6)
    axes = _subplots(fig, rows, cols).ravel()
    min_recall_ind = round(100 * cfg["min_recall"])
    for ax, name in zip(axes, classes, strict=False):
        key = f"{name}:{th}"
        md = {k: np.asarray(v, dtype=np.float64) for k, v in details[key].items()}
        last = _max_recall_ind(md["confidence"])
        valid = [m for m in TP_PRETTY if not _nan(summary["label_tp_errors"][name][m])]
        ylimit = 1.0
        if min_recall_ind <= last and valid:
            ylimit = max(float(np.max(md[m][min_recall_ind:last + 1])) for m in valid) * 1.1
        for m in TP_PRETTY:
            err = summary["label_tp_errors"][name][m]
            if _nan(err):
                label = f"{TP_PRETTY[m]}: n/a"
                x = y = np.zeros(0)
            elif min_recall_ind > last:
                label = f"{TP_PRETTY[m]}: nan"
                x = y = np.zeros(0)
            else:
                label = f"{TP_PRETTY[m]}: {err:.2f} ({TP_UNITS[m]})"
                x, y = md["recall"][:last + 1], md[m][:last + 1]
            ax.plot(x, y, lw=1.6, gid=f"{key}|{m}", label=label)
        ax.axvline(md["recall"][last], ls="-.", color=(0, 0, 0, 0.35), lw=1)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, max(ylimit, 1e-3) * LEGEND_HEADROOM)
        ax.set_xlabel("recall")
        ax.set_ylabel("error")
        ax.set_title(name, fontsize=11)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper center", fontsize=7.5, ncol=2, columnspacing=0.8, handlelength=1.5)
    for ax in axes[len(classes):]:
        ax.set_visible(False)
    fig.suptitle(f"nuScenes TP errors against recall at {th:g} m (dash-dot: largest recall reached)", fontsize=13)
    return save(fig, path, "nuScenes TP errors against recall per class")


def nuscenes_summary(summary: Mapping[str, Any], path: str | Path) -> PlotFile:
    """AP (mean over thresholds) and the five TP errors per class, as bars with their values."""
    classes = list(summary["label_aps"])
    panels = [("AP", {c: summary["mean_dist_aps"][c] for c in classes}, "#1b9e77")]
    panels += [(f"{TP_SHORT[m]} ({TP_UNITS[m]})", {c: summary["label_tp_errors"][c][m] for c in classes}, "#7570b3")
               for m in TP_PRETTY]
    fig = new_figure(2.6 * len(panels) + 0.3 + 0.085 * max(len(c) for c in classes), 0.42 * len(classes) + 1.6)
    axes = fig.subplots(1, len(panels), sharey=True, squeeze=False, gridspec_kw={
        "left": (0.3 + 0.085 * max(len(c) for c in classes)) / fig.get_size_inches()[0], "right": 0.98, "bottom": 0.45 / fig.get_size_inches()[1],
        "top": 1 - 0.9 / fig.get_size_inches()[1], "wspace": 0.12})[0]
    y = np.arange(len(classes))
    for ax, (title, values, colour) in zip(axes, panels, strict=True):
        v = np.array([values[c] for c in classes], dtype=np.float64)
        shown = np.where(np.isnan(v), 0.0, v)
        ax.barh(y, shown, color=colour, alpha=0.85, height=0.7)
        top = max(1.0, float(np.nanmax(v)) if np.isfinite(v).any() else 1.0)
        for yi, val in zip(y, v, strict=True):
            ax.text(0.02 * top if np.isnan(val) else val + 0.02 * top, yi, "n/a" if np.isnan(val) else f"{val:.3f}",
                    va="center", fontsize=8)
        ax.set_xlim(0, top * 1.3)
        ax.set_title(title, fontsize=11)
        ax.grid(True, axis="x", alpha=0.3)
    axes[0].set_yticks(y, classes)
    axes[0].invert_yaxis()
    fig.suptitle(f"nuScenes per class: mAP {summary['mean_ap']:.4f}, NDS {summary['nd_score']:.4f} "
                 "(AP: higher is better; TP errors: lower is better)", fontsize=13)
    return save(fig, path, "nuScenes AP and TP errors per class")


# ---- the protocols' pictures (named by their ``pictures``), and one call for a result ------------
def waymo_pictures(result: Any, directory: str | Path) -> list[PlotFile]:
    """``waymo_pr.png`` (+ ``waymo_pr_range.png`` with the range breakdown), from the ``pr_out`` arrays."""
    out = Path(directory)
    pr = result.raw.pr_arrays()  # exactly what --pr-out writes
    files = [waymo_pr(pr, out / "waymo_pr.png")]
    ranged = waymo_pr_range(pr, out / "waymo_pr_range.png")
    return files + ([ranged] if ranged is not None else [])


def nuscenes_pictures(result: Any, directory: str | Path) -> list[PlotFile]:
    """``nuscenes_pr.png``, ``nuscenes_tp.png``, ``nuscenes_summary.png``, from the ``details_out`` curves."""
    out = Path(directory)
    details = result.raw.details()  # exactly what --details-out writes
    summary = result.metrics
    return [nuscenes_pr(details, summary, out / "nuscenes_pr.png"),
            nuscenes_tp(details, summary, out / "nuscenes_tp.png"),
            nuscenes_summary(summary, out / "nuscenes_summary.png")]


def plot_result(result: Any, directory: str | Path) -> list[PlotFile]:
    """Every curve picture of a :class:`~fpeval.protocols.ScoreResult` into ``directory``, drawn
    by the function its protocol names (:attr:`~fpeval.protocols.base.ScoringProtocol.pictures`,
    ``"module:function"``); ``ValueError`` for a protocol without pictures."""
    import importlib

    from fpeval import protocols

    target = protocols.get(result.protocol).pictures
    if target is None:
        raise ValueError(f"no curve pictures for the {result.protocol} protocol")
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    module, _, function = target.partition(":")
    return list(getattr(importlib.import_module(module), function)(result, out))
