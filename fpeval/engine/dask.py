"""Dask distributed as an engine: an embedded ``LocalCluster`` or a running scheduler.

Tasks are submitted once each with an explicit key (``pure=False``) and collected as they
finish. A worker lost mid-task has its task re-run by the scheduler (up to
``distributed.scheduler.allowed-failures`` times); an unexpected exception in a task is re-run
``retries`` times. Every attempt logs a worker event, so re-runs are counted whatever caused
them. ``distributed`` is imported only here, inside the functions.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
import uuid
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from fpeval.engine.base import EngineStatus, Task
from fpeval.errors import FpevalError, MissingExtraError

#: Thread counts a worker process gets (BLAS, numba, the tiled convs), set before it imports numpy.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS", "FPEVAL_CONV_THREADS")
DEFAULT_RETRIES = 2
CONNECT_TIMEOUT_S = 10.0
_POLL_S = 0.5


def _distributed():
    try:
        import distributed
    except ImportError:
        raise MissingExtraError("distributed", "dask", "--engine dask") from None
    return distributed


def worker_threads(n_workers: int) -> int:
    """BLAS / numba threads per worker: this machine's cores shared out, at least 1."""
    return max(1, (os.cpu_count() or 1) // max(1, n_workers))


def local_cluster(n_workers: int | None = None):
    """A ``LocalCluster`` of ``n_workers`` processes (default: one per core) on 127.0.0.1, one
    task at a time each, BLAS / numba threads = cores / workers, no dashboard."""
    distributed = _distributed()
    n = n_workers or os.cpu_count() or 1
    env = {name: str(worker_threads(n)) for name in THREAD_VARIABLES}
    # A terminal's Ctrl-C reaches the whole process group: the client handles it (keeps the work
    # directory, closes the cluster), so the worker processes are started with SIGINT ignored
    # (inherited, and Python then installs no KeyboardInterrupt handler of its own in them).
    with _sigint_ignored():
        # no dashboard; the scheduler's small HTTP server (health, metrics) on a free loopback port
        return distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                        dashboard_address=None, silence_logs=logging.ERROR, env=env,
                                        scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"})


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, before)


class _UnsetFutureOnInterrupt(logging.Filter):
    """Drops the one error ``distributed.utils.sync`` logs when Ctrl-C lands before its coroutine
    has made a future: its ``cancel`` callback reads the unset variable (a NameError on the event
    loop's thread, logged by tornado with a traceback). The interrupt itself is handled by the
    CLI; this record would be a traceback on the user's terminal for nothing."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return not (isinstance(exc, NameError) and "'future'" in str(exc) and "sync.<locals>.cancel" in record.getMessage())


def _quiet_interrupts() -> None:
    log = logging.getLogger("tornado.application")
    if not any(isinstance(f, _UnsetFutureOnInterrupt) for f in log.filters):
        log.addFilter(_UnsetFutureOnInterrupt())


def _sigint_plugin():
    """A WorkerPlugin that ignores SIGINT in each worker process (also one the nanny restarts)."""
    distributed = _distributed()

    class IgnoreSigint(distributed.WorkerPlugin):
        name = "fpeval-ignore-sigint"

        def setup(self, worker) -> None:
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, signal.SIG_IGN)

    return IgnoreSigint()


def _attempt(topic: str, key: str, fn: Callable[..., Any], *args: Any) -> Any:
    """Run on a worker: log the attempt (for the retry count), then the task."""
    from distributed import get_worker

    try:
        get_worker().log_event(topic, {"key": key, "pid": os.getpid()})
    except ValueError:  # not on a worker (a synchronous test scheduler)
        pass
    return fn(*args)


class DaskEngine:
    """Tasks on a Dask cluster. Build it with :meth:`connect` (a scheduler address, or none for
    an embedded ``LocalCluster``) or from a ``distributed.Client`` you already hold."""

    name = "dask"

    def __init__(self, client: Any, cluster: Any = None, retries: int = DEFAULT_RETRIES) -> None:
        self.client = client
        self.cluster = cluster
        self.retries = retries
        self.status = EngineStatus(workers=len(client.nthreads()), retries=0)
        _quiet_interrupts()

    @classmethod
    def connect(cls, scheduler: str | None = None, workers: int | None = None,
                connect_timeout: float = CONNECT_TIMEOUT_S, retries: int = DEFAULT_RETRIES) -> DaskEngine:
        """Connect to ``scheduler`` (``tcp://HOST:8786``) within ``connect_timeout`` seconds, or
        start a ``LocalCluster`` of ``workers`` processes. An unreachable scheduler is one
        :class:`FpevalError` line."""
        distributed = _distributed()
        if scheduler is None:
            cluster = local_cluster(workers)
            client = distributed.Client(cluster)
            client.register_plugin(_sigint_plugin())  # workers the nanny restarts ignore Ctrl-C too
            return cls(client, cluster, retries)
        try:
            client = distributed.Client(scheduler, timeout=connect_timeout)
        except (OSError, TimeoutError, ValueError) as exc:
            reason = " ".join(str(exc).split()) or type(exc).__name__
            raise FpevalError(f"cannot reach the Dask scheduler at {scheduler} within {connect_timeout:g} s ({reason[:160]})") from None
        return cls(client, None, retries)

    def map(self, fn: Callable[..., Any], tasks: Sequence[Task]) -> Iterator[tuple[str, Any]]:
        distributed = _distributed()
        run = uuid.uuid4().hex[:12]
        topic = f"fpeval-attempt-{run}"
        futures = {self.client.submit(_attempt, topic, t.key, fn, *t.args, key=f"{t.key}-{run}", retries=self.retries,
                                      pure=False): t.key for t in tasks}
        pending = set(futures)
        try:
            while pending:
                try:
                    done, pending = distributed.wait(pending, timeout=_POLL_S, return_when="FIRST_COMPLETED")
                except (TimeoutError, distributed.TimeoutError):
                    done = set()
                self._refresh(topic)
                for fut in done:
                    try:
                        result = fut.result()
                    except distributed.KilledWorker as exc:
                        raise FpevalError(f"{futures[fut]}: every worker that ran it died ({' '.join(str(exc).split())[:200]}); "
                                          "the chunks finished so far are kept") from None
                    fut.release()
                    yield futures[fut], result
            self._refresh(topic)
        finally:
            for fut in pending:
                fut.cancel()

    def _refresh(self, topic: str) -> None:
        attempts = Counter(msg["key"] for _, msg in self.client.get_events(topic))
        self.status.retries = sum(n - 1 for n in attempts.values() if n > 1)
        self.status.workers = len(self.client.nthreads())

    def addresses(self) -> list[str]:
        """The scheduler's and every worker's (and nanny's) address."""
        info = self.client.scheduler_info(n_workers=-1)
        out = [info["address"]]
        for addr, worker in info["workers"].items():
            out.append(addr)
            if worker.get("nanny"):
                out.append(worker["nanny"])
        return out

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()
