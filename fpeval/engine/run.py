"""A chunked inference run: plan -> engine -> chunk files in the work directory -> one merged Dataset.

The merge is :func:`fpeval.dataset.concatenate` (what ``fpeval merge`` does) over the chunks in
plan order, so the result does not depend on the number of workers, the chunk size or the order
in which chunks finished: it equals the single-process run array for array (and byte for byte
once saved).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from fpeval.dataset import Dataset, concatenate
from fpeval.engine.base import DEFAULT_CHUNK_FRAMES, Engine, Task, plan_chunks
from fpeval.engine.infer_chunks import InferJob, run_chunk
from fpeval.engine.workdir import WorkDir, chunk_name
from fpeval.errors import FpevalError


@dataclass
class RunProgress:
    """Where a run is: frames and chunks done (of the total), workers alive, re-run attempts,
    seconds since this invocation started."""

    frames_done: int
    frames_total: int
    chunks_done: int
    chunks_total: int
    workers: int
    retries: int
    elapsed: float


@dataclass
class RunSummary:
    """What a chunked run did (the ``--json`` summary of ``fpeval infer --engine``).

    ``chunks_done_before``: finished chunks found in the work directory (``--resume``);
    ``chunks_computed``: chunks run by this invocation; ``retries``: attempts re-run (a lost
    worker or an unexpected exception); ``chunk_seconds``: time spent inside the chunk function
    (the engine's overhead is ``seconds * workers - chunk_seconds``); ``model_loads``: per worker
    process id, how many times it loaded the model (1 when weights travel once).
    """

    engine: str
    workers: int
    workdir: str
    chunk_frames: int
    chunks: int
    chunks_done_before: int
    chunks_computed: int
    retries: int
    frames: int
    boxes: int
    dropped_points: int
    frames_with_dropped: int
    seconds: float
    chunk_seconds: float
    times: dict[str, float] = field(default_factory=dict)
    model_loads: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)  # remarks on the inputs, one per kind

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def run_inference(job: InferJob, engine: Engine, frame_ids: Sequence[str], workdir: str | Path, *,
                  rows: Sequence[int] | None = None, files: Sequence[str] | None = None,
                  chunk_frames: int = DEFAULT_CHUNK_FRAMES, resume: bool = False,
                  on_progress: Callable[[RunProgress], None] | None = None) -> tuple[Dataset, RunSummary]:
    """Run ``job`` over its frames in chunks on ``engine``; the merged predictions and a summary.

    ``frame_ids``: the run's frames in output order (the manifest names them); ``rows``: their
    rows in the split (dataset mode) or ``files``: their point files (points mode).
    ``workdir``: finished chunks are kept there; ``resume``: take up the chunks it already holds
    (a work directory of another run is refused). Raises :class:`FpevalError` for bad input met
    in a chunk; on ``KeyboardInterrupt`` the work directory holds every chunk finished so far.
    """
    t0 = time.perf_counter()
    plan = plan_chunks(len(frame_ids), chunk_frames) or [(0, 0)]
    run = _manifest_run(job, frame_ids, chunk_frames)
    wd = WorkDir.open(workdir, run, len(plan), resume)
    before = wd.done()
    frames_done = sum(hi - lo for i, (lo, hi) in enumerate(plan) if i in before)
    tasks = []
    for i, (lo, hi) in enumerate(plan):
        if i in before:
            continue
        if job.mode == "points":
            args = (job, i, list(range(lo, hi)), list(files[lo:hi]), list(frame_ids[lo:hi]))
        else:
            args = (job, i, [int(r) for r in rows[lo:hi]])
        tasks.append(Task(chunk_name(i), args, hi - lo))
    weight = {t.key: t.weight for t in tasks}

    def report(chunks_done: int) -> None:
        if on_progress is not None:
            on_progress(RunProgress(frames_done, len(frame_ids), chunks_done, len(plan), engine.status.workers,
                                    engine.status.retries, time.perf_counter() - t0))

    done = len(before)
    report(done)
    results = engine.map(run_chunk, tasks)
    try:
        for key, result in results:
            if result.error is not None:
                raise FpevalError(result.error)
            wd.write_chunk(int(key.split("-")[1]), result.preds, result.stats)
            done += 1
            frames_done += weight[key]
            report(done)
    finally:
        close = getattr(results, "close", None)
        if close is not None:  # a generator: cancels what is left
            close()
    parts = [wd.load_chunk(i) for i in range(len(plan))]
    merged = parts[0] if len(parts) == 1 else concatenate(parts, [str(wd.path / chunk_name(i)) for i in range(len(plan))])
    stats = [wd.chunk_stats(i) for i in range(len(plan))]
    times: dict[str, float] = {}
    loads: dict[str, int] = {}
    for s in stats:
        for k, v in s["times"].items():
            times[k] = times.get(k, 0.0) + v
    for s in stats:
        if int(s["index"]) not in before:
            loads[str(s["pid"])] = max(loads.get(str(s["pid"]), 0), int(s["model_loads"]))
    summary = RunSummary(
        engine=engine.name, workers=engine.status.workers, workdir=str(wd.path), chunk_frames=chunk_frames,
        chunks=len(plan), chunks_done_before=len(before), chunks_computed=len(tasks), retries=engine.status.retries,
        frames=sum(s["frames"] for s in stats), boxes=sum(s["boxes"] for s in stats),
        dropped_points=sum(s["dropped_points"] for s in stats), frames_with_dropped=sum(s["frames_with_dropped"] for s in stats),
        seconds=time.perf_counter() - t0, chunk_seconds=sum(float(s["seconds"]) for s in stats if int(s["index"]) not in before),
        times=times, model_loads=loads)
    from fpeval.model.infer import RunStats

    notes = RunStats()
    for s in stats:
        notes.add_notes(s.get("notes", {}), s.get("note_counts", {}))
    summary.warnings = notes.warnings()
    return merged, summary


def _manifest_run(job: InferJob, frame_ids: Sequence[str], chunk_frames: int) -> dict[str, Any]:
    """What decides the output of ``job``: the manifest's ``run`` (the weights by content)."""
    from fpeval import __version__

    clouds = None if job.clouds is None else f"{job.clouds.__module__}.{job.clouds.__qualname__}"
    return {"fpeval_version": __version__, "mode": job.mode, "weights_sha256": job.weights_sha256,
            "backend": job.backend, "backend_options": dict(job.backend_options), "config": job.config, "source": job.source, "dataset": job.dataset_path,
            "dataset_sha256": job.dataset_sha256, "dataroot": job.dataroot, "nsweeps": job.nsweeps, "point_columns": job.point_columns,
            "clouds": clouds, "chunk_frames": chunk_frames, "frames": len(frame_ids), "frame_ids": [str(f) for f in frame_ids]}
