"""Trackers: predictions in, the same predictions with ``track_id`` out.

:data:`TRACKERS` maps a ``meta.dataset`` name to its tracker as ``"module:function"``, imported
on first use; each is ``function(preds: Dataset, *, source=None, gt=None, run=None, **options)
-> Dataset`` (keyword-only options with their defaults; ``gt``: the split's ground truth, for
frame facts the predictions lack; ``run``: a :class:`TrackingRun` to fill). ``gt`` and ``run``
are passed only to a tracker that declares them. ``fpeval track`` and :func:`fpeval.track`
dispatch through :func:`run`, so a new dataset's tracker is one module and one line here. This
package is leaf-level: it imports ``fpeval.dataset`` and other leaves only.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from fpeval.dataset import Dataset
from fpeval.errors import InputError

#: keywords :func:`run` hands a tracker itself (not user options)
RUN_KEYWORDS = ("source", "gt", "run")


@dataclass
class TrackingRun:
    """What one run of a tracker did: counts and remarks for people (``notes``)."""

    scenes: int = 0
    frames: int = 0
    tracks: int = 0
    notes: list[str] = field(default_factory=list)


TRACKERS: dict[str, str] = {
    "nuscenes": "fpeval.tracking.nuscenes:track",
    "waymo": "fpeval.tracking.waymo:track",
}


def get(dataset_name: str, source: str | None = None) -> Callable[..., Dataset]:
    """The tracker of ``dataset_name``; ``InputError`` naming the known ones otherwise."""
    target = TRACKERS.get(dataset_name)
    if target is None:
        raise InputError(source, f"no tracker for dataset '{dataset_name}' (trackers: {', '.join(TRACKERS)})",
                         field="meta.dataset")
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def options_of(dataset_name: str) -> dict[str, Any]:
    """The keyword options (name -> default) the dataset's tracker takes."""
    sig = inspect.signature(get(dataset_name))
    return {n: p.default for n, p in sig.parameters.items() if p.kind is inspect.Parameter.KEYWORD_ONLY}


def run(preds: Dataset, source: str | None = None, gt: Dataset | None = None, run: TrackingRun | None = None,
        **options: Any) -> Dataset:
    """Track ``preds`` with the tracker of its ``meta.dataset``; an option that tracker does not
    take is a ``TypeError`` naming it."""
    fn = get(preds.meta.dataset, source)
    known = options_of(preds.meta.dataset)
    unknown = sorted(set(options) - set(known) | set(options) & set(RUN_KEYWORDS))
    if unknown:
        raise TypeError(f"option '{unknown[0]}' does not apply to the {preds.meta.dataset} tracker "
                        f"(its options: {', '.join(sorted(k for k in known if k not in RUN_KEYWORDS)) or 'none'})")
    given = {"source": source, "gt": gt, "run": run}
    return fn(preds, **{k: v for k, v in given.items() if k in known}, **options)
