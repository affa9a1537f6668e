"""Trackers: detections of a split -> the same detections with a ``track_id`` per box.

:data:`TRACKERS` maps a ``meta.dataset`` name to the tracker written for it (``"module:function"``,
imported on first use); each is ``function(preds: Dataset, **options) -> Dataset`` and returns
predictions carrying ``track_id`` (str of an int). :func:`track` dispatches on the predictions'
dataset; ``fpeval track`` (cli/track.py) and ``fpeval.track`` call it. This package imports
:mod:`fpeval.dataset` and the other leaves only.
"""

from __future__ import annotations

import importlib
from typing import Any

from fpeval.dataset import Dataset
from fpeval.errors import InputError

__all__ = ["TRACKERS", "names", "track", "tracker_for"]

TRACKERS: dict[str, str] = {
    "waymo": "fpeval.tracking.waymo:track",
}


def names() -> list[str]:
    """The datasets a tracker is registered for."""
    return list(TRACKERS)


def tracker_for(dataset_name: str, source: str | None = None) -> Any:
    """The tracking function registered for ``dataset_name``; ``InputError`` if there is none."""
    target = TRACKERS.get(dataset_name)
    if target is None:
        raise InputError(source, f"no tracker for dataset '{dataset_name}' (trackers: {', '.join(TRACKERS)})",
                         field="meta.dataset")
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def track(preds: Dataset, **options: Any) -> Dataset:
    """Track ``preds`` with the tracker of its ``meta.dataset`` (options: that tracker's keywords)."""
    return tracker_for(preds.meta.dataset, preds.meta.source or None)(preds, **options)
