"""matplotlib, loaded only when a picture is drawn, and the PNG files it writes.

Figures are ``matplotlib.figure.Figure`` objects on an Agg canvas, never pyplot: no global
figure state, no backend switch in the caller's process (a notebook keeps its own), and the
same pixels on every machine. Files are written atomically (:mod:`fpeval.atomic`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fpeval.atomic import atomic_output
from fpeval.errors import MissingExtraError

DPI = 100


@dataclass
class PlotFile:
    """One PNG written: ``path``, what it shows (``title``), its size in pixels, and ``drawn``:
    the (x, y) arrays of every curve, read back from the figure's lines (``{curve: {"x", "y"}}``).
    ``map_box`` (bird's-eye views): where the map is, ``{"px": (left, top, right, bottom)}`` in
    image pixels and ``{"data": (xmin, xmax, ymin, ymax)}`` in metres."""

    path: Path
    title: str
    width: int
    height: int
    drawn: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    map_box: dict[str, tuple[float, ...]] | None = None


def require_matplotlib(purpose: str = "drawing pictures") -> None:
    """Raise the one-line :class:`MissingExtraError` now if matplotlib is not installed (so a
    long scoring run does not end in that error)."""
    import importlib.util

    if importlib.util.find_spec("matplotlib") is None:
        raise MissingExtraError("matplotlib", "plot", purpose)


def new_figure(width_in: float, height_in: float) -> Any:
    """A matplotlib Figure on an Agg canvas; a one-line error naming the extra without matplotlib."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise MissingExtraError("matplotlib", "plot", "drawing pictures") from None
    fig = Figure(figsize=(width_in, height_in), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def drawn_lines(fig: Any) -> dict[str, dict[str, np.ndarray]]:
    """``{gid: {"x", "y"}}`` of every line of ``fig`` that was given a gid (the curves)."""
    out: dict[str, dict[str, np.ndarray]] = {}
    for ax in fig.axes:
        for line in ax.get_lines():
            gid = line.get_gid()
            if gid:
                out[gid] = {"x": np.asarray(line.get_xdata(), dtype=np.float64),
                            "y": np.asarray(line.get_ydata(), dtype=np.float64)}
    return out


def save(fig: Any, path: str | Path, title: str, map_axes: Any = None) -> PlotFile:
    """Write ``fig`` as a PNG at ``path`` (atomically); the :class:`PlotFile` (``map_axes``: the
    axes of a bird's-eye map, whose place is recorded)."""
    path = Path(path)
    with atomic_output(path) as handle:
        fig.savefig(handle, format="png", dpi=DPI)
    width, height = (int(round(v)) for v in fig.get_size_inches() * DPI)
    box = None
    if map_axes is not None:
        ext = map_axes.get_window_extent()  # after the draw: the equal-aspect box
        box = {"px": (ext.x0, height - ext.y1, ext.x1, height - ext.y0),
               "data": (*map_axes.get_xlim(), *map_axes.get_ylim())}
    return PlotFile(path, title, width, height, drawn_lines(fig), box)
