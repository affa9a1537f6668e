"""Running many frames (or segments): chunks of work on an engine, a resumable work directory, one merge.

* :mod:`fpeval.engine.base`: the chunk plan, the :class:`Engine` interface, progress.
* :mod:`fpeval.engine.workdir`: the manifest and the atomic chunk files, resume.
* :mod:`fpeval.engine.infer_chunks`: what one chunk of inference is (run on a worker; the model
  loaded once per process).
* :mod:`fpeval.engine.local` / :mod:`fpeval.engine.dask`: the in-process engine and Dask
  distributed (imported only when used).
* :mod:`fpeval.engine.run`: plan -> engine -> chunk files -> merged predictions.
* :mod:`fpeval.engine.inference`: one inference run, local or chunked (what ``fpeval.infer``
  and ``fpeval infer`` call); :func:`make_engine`: an engine from a name or a client.
"""

from __future__ import annotations

from typing import Any


def make_engine(engine: Any, scheduler: str | None = None, workers: int | None = None,
                connect_timeout: float | None = None) -> tuple[Any, bool]:
    """``(engine, owned)``: the engine ``engine`` names (``"local"``, ``"dask"``: a LocalCluster
    or ``scheduler``), wraps (a ``distributed.Client``) or is (an :class:`~fpeval.engine.base.Engine`),
    and whether the caller must close it."""
    if isinstance(engine, str):
        if engine == "local":
            from fpeval.engine.local import LocalEngine

            return LocalEngine(), True
        if engine == "dask":
            from fpeval.engine.dask import CONNECT_TIMEOUT_S, DaskEngine

            return DaskEngine.connect(scheduler, workers, connect_timeout or CONNECT_TIMEOUT_S), True
        raise ValueError(f"unknown engine '{engine}' (known: local, dask)")
    if type(engine).__name__ == "Client" and type(engine).__module__.startswith("distributed"):
        from fpeval.engine.dask import DaskEngine

        return DaskEngine(engine), False
    if hasattr(engine, "map") and hasattr(engine, "status"):
        return engine, False
    raise TypeError(f"engine must be 'local', 'dask', a distributed.Client or an fpeval Engine, not {type(engine).__name__}")
