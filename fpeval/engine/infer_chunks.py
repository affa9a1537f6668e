"""One chunk of inference, as a worker runs it: the model and the split loaded once per process.

:func:`run_chunk` is the function an engine maps over the chunks. It gets paths, never arrays:
the worker reads the weights, the split and the point files itself (a shared filesystem, as
clusters have), and keeps the loaded model in a per-process cache keyed by the weights' sha256,
so a worker loads it once whatever the number of chunks it runs.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fpeval.dataset import Dataset
from fpeval.errors import FpevalError

#: ``clouds(gt, dataroot, cfg, nsweeps) -> CloudSource | None``: where a split's inputs come from
#: (the API passes :func:`fpeval.api.dataset_clouds`, which reads Waymo segments).
CloudsFactory = Callable[[Dataset, Path, Any, int], Any]


@dataclass(frozen=True)
class InferJob:
    """What every chunk of a run shares (small: paths and names; travels with each task).

    ``mode``: ``"points"`` (one frame per point file) or ``"dataset"`` (frames of a converted
    split at ``dataset_path``, inputs under ``dataroot``). ``source``: the predictions'
    ``meta.source``. ``weights_sha256`` keys the per-process model cache.
    """

    weights: str
    weights_sha256: str
    backend: str
    config: str | None
    mode: str
    source: str
    dataset_path: str | None = None
    dataset_sha256: str | None = None
    dataset_name: str = "<ground truth>"
    dataroot: str | None = None
    nsweeps: int = 10
    clouds: CloudsFactory | None = None
    backend_options: tuple[tuple[str, str], ...] = ()  # e.g. (("conv_algo", "winograd"),): they change the bits
    point_columns: str | None = None  # what each column of the point files is (--point-columns)


@dataclass
class ChunkResult:
    """A finished chunk: its predictions and statistics, or the one-line message of the bad
    input that stopped it (returned, not raised, so that the engine does not retry it)."""

    preds: Dataset | None
    stats: dict[str, Any] = field(default_factory=dict)
    error: str | None = None


_MODELS: dict[tuple, Any] = {}
_SPLITS: dict[tuple, Dataset] = {}
_LOADS = {"model": 0, "split": 0}


def cached_backend(job: InferJob):
    """The job's model, loaded on this process's first chunk only (one entry kept)."""
    from fpeval.model import backends

    key = (job.backend, job.weights_sha256, job.config, job.backend_options)
    if key not in _MODELS:
        _MODELS.clear()
        _MODELS[key] = backends.load(job.backend, job.weights, job.config, **dict(job.backend_options))
        _LOADS["model"] += 1
    return _MODELS[key]


def _cached_split(job: InferJob) -> Dataset:
    from fpeval import dataset

    key = (job.dataset_path, job.dataset_sha256)
    if key not in _SPLITS:
        _SPLITS.clear()
        _SPLITS[key] = dataset.load(job.dataset_path)
        _LOADS["split"] += 1
    return _SPLITS[key]


def run_chunk(job: InferJob, index: int, rows: Sequence[int], files: Sequence[str] | None = None,
              frame_ids: Sequence[str] | None = None) -> ChunkResult:
    """Run chunk ``index``: frames ``rows`` of the split, or the point ``files`` (with their
    run-wide ``frame_ids``). Bad input comes back as ``ChunkResult.error``."""
    from fpeval.model.infer import infer_dataset, infer_point_files

    t0 = time.perf_counter()
    try:
        net = cached_backend(job)
        if job.mode == "points":
            preds, _, stats = infer_point_files(net, [Path(f) for f in files or ()], None, False, job.source,
                                                frame_ids=list(frame_ids) if frame_ids is not None else None,
                                                point_columns=job.point_columns)
        else:
            gt = _cached_split(job)
            root = Path(job.dataroot or ".")
            clouds = job.clouds(gt, root, net.cfg, job.nsweeps) if job.clouds is not None else None
            preds, _, stats = infer_dataset(net, gt, root, np.asarray(rows, dtype=np.int64), job.nsweeps, None, False,
                                            job.source, job.dataset_name, clouds)
    except FpevalError as exc:
        return ChunkResult(None, {"index": index, "pid": os.getpid()}, str(exc))
    doc = {"index": index, "frames": stats.frames, "boxes": stats.boxes, "dropped_points": stats.dropped_points,
           "frames_with_dropped": stats.frames_with_dropped, "times": dict(stats.times),
           "notes": dict(stats.notes), "note_counts": dict(stats.note_counts),
           "seconds": time.perf_counter() - t0, "pid": os.getpid(), "model_loads": _LOADS["model"]}
    return ChunkResult(preds, doc)
