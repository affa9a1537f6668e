"""numba kernels ahead of use: which exist, whether a first run will compile them, compile them all.

fpeval's kernels are compiled by numba on their first call and cached on disk
(:mod:`fpeval.cache`); a first run therefore spends tens of seconds compiling. The kernels are
grouped by the part of fpeval that uses them (:func:`groups`: each protocol declares its own in
its ``kernels``, the model and the IoU API are here), so that

* a command can tell *before* calling kernels that the cache is cold (:func:`cold_seconds`: a
  marker file per group, written once its kernels are compiled, keyed by the numba and Python
  versions and the kernel source files; no numba import) and have them compiled behind one
  notice (:func:`prepare`, whose ``on_compile`` callback the CLI turns into a spinner);
* ``fpeval warmup`` compiles every kernel (:func:`compile_all`, with a progress callback), for
  images and CI;
* scoring loads a protocol's metric kernels on a thread while the inputs are read
  (:func:`start`, the groups marked ``background``).

One mechanism: the groups' warm functions serve all three.

Importing this module imports neither numba nor any kernel module.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from fpeval import cache


@dataclass(frozen=True)
class KernelGroup:
    """Kernel modules used together, and functions that call each of their kernels once.

    ``modules``: importable names of the modules holding the kernels; ``warm``: ``module:function``
    names that together call every kernel with the argument types of real calls (tiny inputs),
    each compiling a separate chain of kernels, so that they can run in parallel processes;
    ``estimate``: cold compile seconds on a 2-core machine (for the notice only); ``background``:
    scoring loads the group in this process on a thread while the inputs are read (:func:`start`).
    """

    name: str
    description: str
    modules: tuple[str, ...]
    warm: tuple[str, ...]
    estimate: float
    background: bool = False  # a protocol loads it on a thread while its inputs are read (start())


_W = "fpeval.warmup:"
#: the kernel groups no protocol owns; each protocol adds its own (its ``kernels``)
GENERIC_GROUPS: tuple[KernelGroup, ...] = (
    KernelGroup("iou", "sparse / matrix 3D and BEV IoU (API)", ("fpeval.metrics.iou",), (_W + "_warm_iou",), 5.0),
    KernelGroup("tracker", "trackers (greedy and SciPy-step assignment)", ("fpeval.tracking.assignment", "fpeval.lsap"),
                ("fpeval.tracking.assignment:warm_up",), 3.0),
    KernelGroup("model", "NumPy FastPillars (pillars, convolutions, NMS)",
                ("fpeval.model.pillars", "fpeval.model.layers", "fpeval.model.winograd", "fpeval.model.nms"),
                (_W + "_warm_model",), 20.0),
)


def groups() -> dict[str, KernelGroup]:
    """Every kernel group by name: the protocols' (:attr:`~fpeval.protocols.base.ScoringProtocol.kernels`,
    in registry order), then the generic ones."""
    from fpeval import protocols

    out: dict[str, KernelGroup] = {}
    for group in [g for p in protocols.all_protocols() for g in p.kernels] + list(GENERIC_GROUPS):
        if group.name in out and out[group.name] != group:
            raise ValueError(f"kernel group '{group.name}' is declared twice")
        out[group.name] = group
    return out


def __getattr__(name: str) -> object:
    if name == "GROUPS":  # the old constant: now built from the protocols
        return groups()
    raise AttributeError(f"module 'fpeval.warmup' has no attribute {name!r}")


OnCompile = Callable[[float], None]
Progress = Callable[[str, int, int], None]


# ---- cold cache detection (no numba import) -----------------------------------------------
def _source_file(module: str) -> Path | None:
    """The .py file of ``module`` without importing it (only its parent packages' specs)."""
    parent, _, leaf = module.rpartition(".")
    try:
        spec = importlib.util.find_spec(parent)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    for folder in spec.submodule_search_locations:
        path = Path(folder, *leaf.split(".")).with_suffix(".py")
        if path.is_file():
            return path
    return None


def _numba_version() -> str:
    try:
        from importlib.metadata import version

        return version("numba")
    except Exception:
        return "?"


def _stamp(group: KernelGroup) -> str:
    """What the cached machine code depends on: numba, Python, the kernel sources."""
    h = hashlib.sha1(f"{_numba_version()}|{sys.version}|{sys.platform}".encode())
    for module in group.modules:
        path = _source_file(module)
        if path is None:
            h.update(f"{module}:missing".encode())
            continue
        st = path.stat()
        h.update(f"{path}:{st.st_mtime_ns}:{st.st_size}".encode())
    return h.hexdigest()[:16]


def marker_dir() -> Path:
    """Markers live inside numba's cache folder: deleting that folder resets them too."""
    return Path(cache.numba_cache_dir()) / "fpeval-warm"


def _marker(group: KernelGroup) -> Path:
    return marker_dir() / f"{group.name}-{_stamp(group)}.ok"


def is_warm(name: str) -> bool:
    """True once the group's kernels were compiled into the current cache folder by this code."""
    return _marker(groups()[name]).is_file()


def cold_seconds(names: Iterable[str]) -> float:
    """Estimated compile seconds of the groups whose kernels are not cached yet (0.0: all warm)."""
    table = groups()
    return sum(table[n].estimate for n in names if not is_warm(n))


def _mark(group: KernelGroup) -> None:
    folder = marker_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        for old in folder.glob(f"{group.name}-*.ok"):
            old.unlink(missing_ok=True)
        _marker(group).write_text(f"{time.time():.0f}\n")
    except OSError:
        pass  # a read-only cache folder: numba could not cache either; nothing to remember


# ---- compiling ----------------------------------------------------------------------------
def _call(target: str) -> None:
    module, _, function = target.partition(":")
    getattr(importlib.import_module(module), function)()


def _dispatchers(group: KernelGroup) -> list:
    from numba.core.registry import CPUDispatcher

    out = []
    for name in group.modules:
        module = importlib.import_module(name)
        out += [v for v in vars(module).values() if isinstance(v, CPUDispatcher) and v.__module__ == name]
    return out


def _run_elsewhere(targets: list[str]) -> subprocess.Popen:
    """A child process calling ``targets`` (same fpeval, same cache folder: the environment
    carries NUMBA_CACHE_DIR, set by :mod:`fpeval.cache`)."""
    import fpeval

    env = dict(os.environ)
    env["NUMBA_CACHE_DIR"] = cache.numba_cache_dir()
    root = os.path.dirname(os.path.dirname(os.path.abspath(fpeval.__file__)))
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    code = "import sys; from fpeval.warmup import _call; [_call(t) for t in sys.argv[1:]]"
    return subprocess.Popen([sys.executable, "-c", code, *targets], env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _compile(targets: list[str], jobs: int, strict: bool = True) -> bool:
    """Call the warm functions, spread over ``jobs`` processes (numba compiles one function at
    a time per process). This process takes the first share; the children fill the same cache,
    then this process calls their share too (loading from the cache: quick; a child's failure
    is repeated, and raised, here). ``strict=False``: failures are skipped (the real call will
    raise its own error); returns whether every call succeeded."""
    jobs = max(1, min(jobs, len(targets)))
    shares = [targets[i::jobs] for i in range(jobs)]
    children = [_run_elsewhere(share) for share in shares[1:]]
    ok = True
    try:
        for t in shares[0]:
            ok = _try_call(t, strict) and ok
    finally:
        for c in children:
            c.wait()
    for share in shares[1:]:
        for t in share:
            ok = _try_call(t, strict) and ok
    return ok


def _try_call(target: str, strict: bool) -> bool:
    if strict:
        _call(target)
        return True
    try:
        _call(target)
    except Exception:
        return False
    return True


def warm_group(name: str, jobs: int = 1) -> dict[str, object]:
    """Compile (or load from the cache) every kernel of one group; mark it warm. A summary."""
    group = groups()[name]
    t0 = time.perf_counter()
    _compile(list(group.warm), jobs)
    seconds = time.perf_counter() - t0
    _mark(group)
    kernels = _dispatchers(group)
    compiled = sum(sum(d.stats.cache_misses.values()) for d in kernels)
    return {"group": name, "seconds": round(seconds, 3), "kernels": sum(1 for d in kernels if d.signatures),
            "specialisations": sum(len(d.signatures) for d in kernels), "compiled": compiled}


def prepare(names: Iterable[str], on_compile: OnCompile | None = None, jobs: int = 0) -> float:
    """Compile the kernels of the groups that are still cold, calling ``on_compile(estimate)``
    once before (the CLI shows its notice then). The groups' warm functions run on ``jobs``
    processes (0 = one per core). Returns the seconds spent (0.0 when all warm: nothing is
    imported then; kernels load from the cache on first use as usual)."""
    cold = [n for n in names if not is_warm(n)]
    if not cold:
        return 0.0
    table = groups()
    if on_compile is not None:
        on_compile(sum(table[n].estimate for n in cold) / max(1, min(jobs or _cpus(), 2)) * 1.2)
    t0 = time.perf_counter()
    targets = list(dict.fromkeys(t for n in cold for t in table[n].warm))
    if _compile(targets, jobs or _cpus(), strict=False):
        for n in cold:
            _mark(table[n])
    return time.perf_counter() - t0


def compile_all(names: Iterable[str] | None = None, progress: Progress | None = None, jobs: int = 1) -> dict[str, object]:
    """Compile every kernel of ``names`` (default: all groups); ``progress(group, done, total)``
    after each group; each group's warm functions run on ``jobs`` processes (0 = one per
    core). Returns a summary: groups, kernels, specialisations compiled here, seconds, cache
    folder."""
    table = groups()
    chosen = list(names) if names is not None else list(table)
    for n in chosen:
        if n not in table:
            raise ValueError(f"unknown kernel group {n!r} (known: {', '.join(table)})")
    t0 = time.perf_counter()
    done = []
    for i, n in enumerate(chosen):
        done.append(warm_group(n, jobs or _cpus()))
        if progress is not None:
            progress(n, i + 1, len(chosen))
    return {
        "cache_dir": cache.numba_cache_dir(),
        "jobs": jobs or _cpus(),
        "seconds": round(time.perf_counter() - t0, 3),
        "kernels": sum(g["kernels"] for g in done),
        "specialisations": sum(g["specialisations"] for g in done),
        "compiled": sum(g["compiled"] for g in done),
        "groups": done,
    }


# ---- loading in this process ---------------------------------------------------------------
def load(names: Iterable[str]) -> None:
    """Call the warm functions of the groups ``names`` here: their kernels load from the cache
    (or compile) now rather than at the first real call. Failures are skipped: the real call
    raises its own error."""
    table = groups()
    for target in dict.fromkeys(t for n in names for t in table[n].warm):
        _try_call(target, strict=False)


def start(names: Iterable[str]) -> threading.Thread | None:
    """:func:`load` the ``background`` groups among ``names`` on a daemon thread (None if there
    are none): numba's start-up then overlaps with reading the inputs (zlib, JSON, protobuf)."""
    table = groups()
    chosen = [n for n in names if table[n].background]
    if not chosen:
        return None
    thread = threading.Thread(target=load, args=(chosen,), daemon=True, name="fpeval-warm-up")
    thread.start()
    return thread


# ---- warm functions: every kernel once, with the argument types of real calls ---------------
def _warm_iou() -> None:
    import numpy as np

    from fpeval.metrics import iou

    box = np.array([[10.0, 0.0, 1.0, 4.0, 2.0, 1.5, 0.0], [10.5, 0.0, 1.0, 4.0, 2.0, 1.5, 0.1]])
    iou.iou_3d_sparse(box, box)
    iou.iou_bev_aligned(box, box)
    iou.iou_3d_indexed(box, box, np.array([0, 1]), np.array([1, 1]), 1)


def _warm_model() -> None:
    import numpy as np

    from fpeval.demo.model import DEMO_CONFIG, demo_scene, seeded_weights
    from fpeval.model.backends.numpy import NumpyBackend
    from fpeval.model.config import load_config
    from fpeval.model.infer import infer_point_files

    cfg = load_config(DEMO_CONFIG)
    points, _, _ = demo_scene(cfg)
    with tempfile.TemporaryDirectory(prefix="fpeval-warmup-") as tmp:
        cloud = os.path.join(tmp, "scene.npy")
        np.save(cloud, points)
        infer_point_files(NumpyBackend(cfg, seeded_weights(cfg)), [Path(cloud)])
