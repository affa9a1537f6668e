"""One inference run, whatever the engine: what :func:`fpeval.infer_run` and ``fpeval infer`` call.

``engine="local"`` without a work directory runs every frame in this process, in order;
otherwise frames run in chunks on the engine (:mod:`fpeval.engine.run`). The dataset-specific
parts come in as arguments (the engine imports no protocol): ``clouds``, where a split's frame
inputs are read (a protocol's :meth:`~fpeval.protocols.base.ScoringProtocol.model_inputs`).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fpeval import dataset
from fpeval.dataset import Dataset

PathLike = str | os.PathLike[str]


@dataclass
class InferRun:
    """What an inference run returns: the predictions, the loaded model's name, the local run's
    :class:`~fpeval.model.infer.RunStats` (``engine="local"`` without a work directory) or the
    chunked run's :class:`~fpeval.engine.run.RunSummary`, and (``dump_raw=True``) the first
    frame's raw tensors and final det3d boxes (``infer --dump-raw``)."""

    preds: Dataset
    model: str
    stats: Any = None
    summary: Any = None
    raw: dict[str, Any] = field(default_factory=dict)


def load_model(weights: Path, config: str | None, backend: str, conv_algo: str | None = None) -> Any:
    """The backend loaded once (``conv_algo`` checked by :func:`fpeval.model.backends.backend_options`)."""
    from fpeval.errors import InputError
    from fpeval.model import backends

    options = backends.backend_options(backend, conv_algo)
    if not weights.exists():
        raise InputError(str(weights), "no such weights file", field="weights")
    return backends.load(backend, weights, config, **options)


def run_inference(
    weights: PathLike,
    *,
    points: PathLike | Sequence[PathLike] | None = None,
    dataset_gt: Dataset | PathLike | None = None,
    dataroot: PathLike | None = None,
    config: str | None = None,
    backend: str = "numpy",
    conv_algo: str | None = None,
    nsweeps: int = 10,
    limit: int | None = None,
    shard: tuple[int, int] | None = None,
    on_frame: Callable[[int], None] | None = None,
    engine: Any = "local",
    scheduler: str | None = None,
    workers: int | None = None,
    chunk_frames: int | None = None,
    workdir: PathLike | None = None,
    resume: bool = False,
    progress: Callable[[Any], None] | None = None,
    source: str | None = None,
    connect_timeout: float | None = None,
    model: Any = None,
    dump_raw: bool = False,
    clouds: Callable[[Dataset, Path, Any, int], Any] | None = None,
    dataset_name: str | None = None,
    point_columns: str | None = None,
) -> InferRun:
    """See :func:`fpeval.api.infer_run` (``clouds``: the split's input factory, from its protocol;
    ``dataset_name``: the split in messages, default its path or ``meta.source``; ``point_columns``:
    what each column of the ``points`` files is, :mod:`fpeval.model.point_columns`)."""
    from fpeval.model.infer import infer_dataset, infer_point_files, point_frame_ids, select_frames
    from fpeval.model.inputs import list_point_files

    if (points is None) == (dataset_gt is None):
        raise ValueError("give exactly one of points= or dataset_gt=")
    if dataset_gt is not None and dataroot is None:
        raise ValueError("dataset_gt= needs dataroot= (the folder its lidar paths are relative to)")
    if point_columns is not None:
        if points is None:
            raise ValueError("point_columns= describes the points= files; a split's frames are read as its loader does")
        from fpeval.model.point_columns import parse_point_columns

        point_columns = str(parse_point_columns(point_columns))  # a bad spec fails before the model loads
    chunked = not (isinstance(engine, str) and engine == "local" and workdir is None and not resume)
    if chunked and dump_raw:
        raise ValueError("dump_raw= runs in one process: engine='local' without workdir= / resume=")
    net = model if model is not None else load_model(Path(weights), config, backend, conv_algo)
    source = source or f"fpeval.infer --backend {backend} --weights {Path(weights).name} (model {net.cfg.name})"
    if points is not None:
        items = [points] if isinstance(points, (str, os.PathLike)) else list(points)
        all_files = list_point_files([Path(p) for p in items])
        rows = select_frames(len(all_files), limit, shard)
        files = [all_files[int(r)] for r in rows]
    else:
        gt = dataset_gt if isinstance(dataset_gt, Dataset) else dataset.load(dataset_gt)
        rows = select_frames(gt.num_frames, limit, shard)
        gt_name = dataset_name or (gt.meta.source if isinstance(dataset_gt, Dataset) else str(dataset_gt))
    if not chunked:
        if points is not None:
            preds, results, stats = infer_point_files(net, files, on_frame, dump_raw, source, point_columns=point_columns)
        else:
            inputs = clouds(gt, Path(dataroot), net.cfg, nsweeps) if clouds is not None else None
            preds, results, stats = infer_dataset(net, gt, Path(dataroot), rows, nsweeps, on_frame, dump_raw, source, gt_name,
                                                  inputs)
        raw = dict(results[0].raw) if dump_raw and results else {}
        return InferRun(preds, net.cfg.name, stats=stats, raw=raw)

    from fpeval.engine import make_engine
    from fpeval.engine.base import DEFAULT_CHUNK_FRAMES
    from fpeval.engine.infer_chunks import InferJob
    from fpeval.engine.run import run_inference as run_chunks
    from fpeval.engine.workdir import file_sha256

    job_args: dict[str, Any] = {"weights": str(Path(weights).resolve()), "weights_sha256": file_sha256(weights),
                                "backend": backend, "config": config, "source": source,
                                "backend_options": () if conv_algo is None else (("conv_algo", conv_algo),)}
    if points is not None:
        job = InferJob(mode="points", point_columns=point_columns, **job_args)
        frame_ids, run_files, run_rows = point_frame_ids(files), [str(Path(f).resolve()) for f in files], None
    else:
        if isinstance(dataset_gt, Dataset):
            raise ValueError("a chunked run reads the split on its workers: pass dataset_gt as a path")
        job = InferJob(mode="dataset", dataset_path=str(Path(dataset_gt).resolve()), dataset_sha256=file_sha256(dataset_gt),
                       dataset_name=gt_name, dataroot=str(Path(dataroot).resolve()), nsweeps=nsweeps, clouds=clouds,
                       **job_args)
        frame_ids, run_files, run_rows = [str(f) for f in gt.frame_id[rows]], None, [int(r) for r in rows]
    run_engine, owned = make_engine(engine, scheduler, workers, connect_timeout)
    temp = None
    if workdir is None:
        import tempfile

        temp = tempfile.mkdtemp(prefix="fpeval-infer-")
        workdir = Path(temp) / "work"
    try:
        preds, summary = run_chunks(job, run_engine, frame_ids, workdir, rows=run_rows, files=run_files,
                                    chunk_frames=chunk_frames or DEFAULT_CHUNK_FRAMES, resume=resume, on_progress=progress)
    finally:
        if owned:
            run_engine.close()
    if temp is not None:
        import shutil

        shutil.rmtree(temp, ignore_errors=True)
    return InferRun(preds, net.cfg.name, summary=summary)
