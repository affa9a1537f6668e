"""What is in a dataset: counts and ranges for ``fpeval inspect`` (a plain dict, JSON-ready)."""

from __future__ import annotations

from typing import Any

import numpy as np

from fpeval.dataset import Dataset


def _range(values: np.ndarray) -> list[float] | None:
    values = values[np.isfinite(values)]
    return [float(values.min()), float(values.max())] if values.size else None


def summarize(ds: Dataset) -> dict[str, Any]:
    """Counts per class, per-frame box statistics and value ranges of ``ds``."""
    m = ds.meta
    per_frame = np.diff(ds.frame_offsets)
    counts = np.bincount(ds.label.astype(np.int64), minlength=len(m.class_names))
    classes: dict[str, Any] = {}
    for c, name in enumerate(m.class_names):
        sel = ds.label == c
        entry: dict[str, Any] = {"boxes": int(counts[c])}
        if m.kind == "pred":
            entry["score_range"] = _range(ds.score[sel].astype(np.float64))
        if (ds.boxes["num_points"][sel] == 0).any():
            entry["zero_point_boxes"] = int((ds.boxes["num_points"][sel] == 0).sum())
        classes[name] = entry
    dist = np.hypot(ds.center[:, 0], ds.center[:, 1]) if ds.num_boxes else np.zeros(0)
    return {
        "kind": m.kind,
        "dataset": m.dataset,
        "box_frame": m.box_frame,
        "source": m.source,
        "format_version": m.format_version,
        "frames": ds.num_frames,
        "boxes": ds.num_boxes,
        "empty_frames": int((per_frame == 0).sum()),
        "boxes_per_frame": {
            "min": int(per_frame.min()) if ds.num_frames else 0,
            "mean": float(per_frame.mean()) if ds.num_frames else 0.0,
            "max": int(per_frame.max()) if ds.num_frames else 0,
        },
        "classes": classes,
        "score_range": _range(ds.score.astype(np.float64)) if m.kind == "pred" else None,
        "xy_distance_range": _range(dist),
        "size_range": {
            axis: _range(ds.size[:, i]) for i, axis in enumerate(("length", "width", "height"))
        },
        "unknown_velocity": int(np.isnan(ds.boxes["velocity"]).any(axis=1).sum()),
        "sweeps": int(ds.sweep_offsets[-1]),
        "bike_racks": int(ds.rack_offsets[-1]),
        "optional_columns": sorted(
            k for k in ds.boxes if k in ("rotation", "overlap_nlz", "in_bike_rack", "num_points_given")
        ),
        "extra": dict(m.extra),
    }
