"""Float32 convolutions through BLAS with bounded scratch memory.

Layout: every activation is channels-last with a one-cell zero border, ``(H + 2, W + 2, C)``
float32, so a 3x3 conv with padding 1 reads its input directly and writes its output into the
interior of the next padded buffer (the border is never written and stays zero).

A 3x3 conv runs over row tiles: a numba kernel copies the 9 shifted input windows of a few output
rows into a small im2col buffer ``(rows * W_out, 9 * C_in)`` that stays in cache, one sgemm
multiplies it by the ``(9 * C_in, C_out)`` weight matrix, and a second kernel adds the bias,
applies the activation and stores the tile. Scratch memory is a few MB whatever the image size
(a full-image im2col of a 720 x 720 x 64 layer would be 1.2 GB). Convolutions with very few output
channels (the head's final convs) instead multiply the whole padded input by a ``(C_in, 9 *
C_out)`` matrix and sum the 9 shifted output planes, which avoids an im2col copy per branch.

Threads: the row tiles are shared out to one worker thread per core, each running the numba
kernels (which release the GIL) and a *single-threaded* sgemm on its own scratch buffers, while
OpenBLAS's own threading is switched off for the duration. Small multi-threaded GEMMs pay a
barrier per call and collapse when the cores are shared with other processes; independent
single-threaded tiles do not, and the im2col copies run in parallel too. Worker i runs tile
blocks i, i + n, i + 2n, ... (:func:`run_blocks`, one synchronisation per layer). Handing out
blocks from a shared counter instead (FPEVAL_CONV_SCHEDULE=dynamic) was measured no faster with
a busy process on one core and 10-25 % slower without (bench/conv_threads.py, numbers in
docs/model_inference.md), and OpenBLAS's own threads 1.4-2.7x slower under load.

Activations: ``"lrelu"`` (slope 0.01, PyTorch's default), ``"relu"``, or ``None``.
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import os
import re
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from numba import njit

# Output pixels per tile: the im2col tile is TILE_PIXELS x 9 C_in floats (about 2.4 MB at
# C_in = 64, 9.4 MB at 256). Swept 512-8192 on a 2-core AVX2 host (noisy, shared): 512-1024 best.
TILE_PIXELS = 1024
# Worker threads for the tiled convs (FPEVAL_CONV_THREADS overrides; 1 = serial). Every sgemm is
# single-threaded (OpenBLAS's threads are switched off around it), so no thread count changes a bit.
CONV_THREADS = int(os.environ.get("FPEVAL_CONV_THREADS", "0")) or min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))

# "static": worker i takes blocks i, i + n, i + 2n, ...; "dynamic": workers take the next block
# from a shared counter (measured slower, kept for bench/conv_threads.py).
CONV_SCHEDULE = os.environ.get("FPEVAL_CONV_SCHEDULE", "static")

_ACT_CODES = {None: 0, "lrelu": 1, "relu": 2}


@dataclass(frozen=True)
class ConvWeights:
    """A 3x3 conv prepared for the tiled GEMM.

    ``matrix``: (9 * C_in, C_out) float32, rows ordered (dy, dx, c_in); ``bias``: (C_out,) float32.
    """

    matrix: np.ndarray
    bias: np.ndarray

    @property
    def in_channels(self) -> int:
        return self.matrix.shape[0] // 9

    @property
    def out_channels(self) -> int:
        return self.matrix.shape[1]


def prepare_conv3x3(weight: np.ndarray, bias: np.ndarray | None) -> ConvWeights:
    """weight: (C_out, C_in, 3, 3) torch layout; bias: (C_out,) or None (zeros)."""
    co, ci, kh, kw = weight.shape
    if (kh, kw) != (3, 3):
        raise ValueError(f"expected a 3x3 kernel, got {weight.shape}")
    matrix = np.ascontiguousarray(np.asarray(weight, dtype=np.float32).transpose(2, 3, 1, 0).reshape(9 * ci, co))
    b = np.zeros(co, dtype=np.float32) if bias is None else np.ascontiguousarray(bias, dtype=np.float32)
    return ConvWeights(matrix, b)


def padded_zeros(height: int, width: int, channels: int) -> np.ndarray:
    """A zero (H + 2, W + 2, C) float32 activation buffer."""
    return np.zeros((height + 2, width + 2, channels), dtype=np.float32)


def conv_out_size(n: int, stride: int) -> int:
    """Output size of a 3x3 conv with padding 1: n for stride 1, floor((n - 1) / 2) + 1 for stride 2."""
    return (n - 1) // stride + 1


class _OpenBlasThreads:
    """Get / set the thread count of the OpenBLAS that NumPy loaded (Linux; a no-op elsewhere)."""

    def __init__(self) -> None:
        self._get = self._set = None
        try:
            maps = open("/proc/self/maps").read()  # noqa: SIM115
        except OSError:
            return
        for path in sorted(set(re.findall(r"(/\S*openblas\S*\.so\S*)", maps))):
            try:
                lib = ctypes.CDLL(path)
            except OSError:
                continue
            for suffix in ("64_", ""):
                for prefix in ("scipy_openblas", "openblas"):
                    get, set_ = getattr(lib, f"{prefix}_get_num_threads{suffix}", None), getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                    if get is not None and set_ is not None:
                        self._get, self._set = get, set_
                        return

    @contextlib.contextmanager
    def limit(self, n: int) -> Iterator[None]:
        if self._get is None:
            yield
            return
        before = int(self._get())
        self._set(n)
        try:
            yield
        finally:
            self._set(before)


_BLAS: _OpenBlasThreads | None = None
_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _pool() -> tuple[ThreadPoolExecutor, _OpenBlasThreads]:
    global _BLAS, _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _BLAS = _OpenBlasThreads()
            _POOL = ThreadPoolExecutor(max_workers=CONV_THREADS, thread_name_prefix="fpeval-conv")
        return _POOL, _BLAS  # type: ignore[return-value]


def run_blocks(n_blocks: int, make_worker: Callable[[], Callable[[int], None]]) -> None:
    """Run ``work(i)`` for every block i in [0, n_blocks) on the conv threads, single-threaded
    BLAS inside (also with one thread: a multi-threaded sgemm rounds differently, and the
    distributed engine's workers run with fewer threads than a local run, so no thread count may
    change a bit); ``make_worker()`` is called once per thread and returns its ``work`` (with
    the thread's own scratch buffers). Blocks are handed out by :data:`CONV_SCHEDULE`."""
    workers = min(CONV_THREADS, n_blocks)
    pool, blas = _pool()
    if workers <= 1:
        work = make_worker()
        with blas.limit(1):
            for i in range(n_blocks):
                work(i)
        return
    counter = itertools.count()  # next() on a count is atomic under the GIL
    stop = threading.Event()  # set when the caller gives up (Ctrl-C): threads end after their block

    def loop(first: int) -> None:
        work = make_worker()
        if CONV_SCHEDULE == "static":
            for i in range(first, n_blocks, workers):
                if stop.is_set():
                    return
                work(i)
            return
        while not stop.is_set() and (i := next(counter)) < n_blocks:
            work(i)

    with blas.limit(1):
        futures = [pool.submit(loop, w) for w in range(workers)]
        try:
            for f in futures:
                f.result()
        except BaseException:
            stop.set()  # else the threads run every block left, and the process waits for them at exit
            raise


# Rows per block of the plain GEMMs (narrow convs, deconvs, MAPE). Fixed, not derived from the
# thread count, so that the result does not depend on it (see run_blocks).
GEMM_ROWS = 4096


def matmul_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` for a: (M, K) float32, b: (K, N) float32 -> (M, N) float32, as fixed blocks of
    :data:`GEMM_ROWS` rows, each a single-threaded sgemm, the blocks shared over the conv threads.
    The result does not depend on any thread count."""
    out = np.empty((a.shape[0], b.shape[1]), dtype=np.result_type(a, b))
    starts = range(0, a.shape[0], GEMM_ROWS)

    def make_worker() -> Callable[[int], None]:
        def work(i: int) -> None:
            lo = starts[i]
            np.matmul(a[lo:lo + GEMM_ROWS], b, out=out[lo:lo + GEMM_ROWS])
        return work

    run_blocks(len(starts), make_worker)
    return out


@njit(cache=True, nogil=True)
def _im2col_rows(x: np.ndarray, row0: int, rows: int, stride: int, out_width: int, col: np.ndarray) -> None:
    """col[(r * W_out + c), (dy * 3 + dx) * C + k] = x[stride * (row0 + r) + dy, stride * c + dx, k]."""
    ci = x.shape[2]
    for r in range(rows):
        y = stride * (row0 + r)
        for c in range(out_width):
            p = r * out_width + c
            xc = stride * c
            for dy in range(3):
                for dx in range(3):
                    base = (dy * 3 + dx) * ci
                    for k in range(ci):
                        col[p, base + k] = x[y + dy, xc + dx, k]


@njit(cache=True, nogil=True)
def _store_rows(tile: np.ndarray, bias: np.ndarray, act: int, out: np.ndarray, row0: int, rows: int,
                out_width: int, channel0: int) -> None:
    """out[1 + row0 + r, 1 + c, channel0 + k] = act(tile[r * W_out + c, k] + bias[k])."""
    co = tile.shape[1]
    slope = np.float32(0.01)
    for r in range(rows):
        for c in range(out_width):
            p = r * out_width + c
            for k in range(co):
                v = tile[p, k] + bias[k]
                if act == 1:
                    if v < 0:
                        v = v * slope
                elif act == 2:
                    if v < 0:
                        v = np.float32(0.0)
                out[1 + row0 + r, 1 + c, channel0 + k] = v


def conv3x3(x: np.ndarray, conv: ConvWeights, stride: int = 1, act: str | None = "lrelu",
            out: np.ndarray | None = None, channel0: int = 0) -> np.ndarray:
    """3x3 conv, padding 1, stride 1 or 2, plus bias and activation.

    x: (H + 2, W + 2, C_in) float32 with a zero border. Returns ``out``: (H_out + 2, W_out + 2,
    C_total) float32 (allocated with C_total = C_out if None); the result goes to channels
    ``channel0 : channel0 + C_out`` of its interior, so a channel concat costs nothing.
    """
    height, width = x.shape[0] - 2, x.shape[1] - 2
    if x.shape[2] != conv.in_channels:
        raise ValueError(f"conv expects {conv.in_channels} input channels, got {x.shape[2]}")
    ho, wo = conv_out_size(height, stride), conv_out_size(width, stride)
    if out is None:
        out = padded_zeros(ho, wo, conv.out_channels)
    rows = max(1, min(ho, TILE_PIXELS // wo))
    code = _ACT_CODES[act]
    starts = list(range(0, ho, rows))

    def make_worker() -> Callable[[int], None]:
        col = np.empty((rows * wo, conv.matrix.shape[0]), dtype=np.float32)
        tile = np.empty((rows * wo, conv.out_channels), dtype=np.float32)

        def work(block: int) -> None:
            row0 = starts[block]
            n = min(rows, ho - row0)
            m = n * wo
            _im2col_rows(x, row0, n, stride, wo, col)
            np.matmul(col[:m], conv.matrix, out=tile[:m])
            _store_rows(tile, conv.bias, code, out, row0, n, wo, channel0)
        return work

    run_blocks(len(starts), make_worker)
    return out


@njit(cache=True, nogil=True)
def _sum_shifted(z: np.ndarray, bias: np.ndarray, height: int, width: int, padded_width: int, co: int) -> np.ndarray:
    """out[i, j, o] = bias[o] + sum_{dy, dx} z[(i + dy) * W_p + j + dx, (dy * 3 + dx) * co + o]."""
    out = np.empty((height, width, co), dtype=np.float32)
    for i in range(height):
        for j in range(width):
            for o in range(co):
                acc = np.float32(0.0)
                for dy in range(3):
                    for dx in range(3):
                        acc += z[(i + dy) * padded_width + j + dx, (dy * 3 + dx) * co + o]
                out[i, j, o] = acc + bias[o]
    return out


def prepare_conv3x3_narrow(weight: np.ndarray, bias: np.ndarray | None) -> ConvWeights:
    """weight: (C_out, C_in, 3, 3) -> matrix (C_in, 9 * C_out), columns ordered (dy, dx, c_out)."""
    co, ci = weight.shape[:2]
    matrix = np.ascontiguousarray(np.asarray(weight, dtype=np.float32).transpose(1, 2, 3, 0).reshape(ci, 9 * co))
    b = np.zeros(co, dtype=np.float32) if bias is None else np.ascontiguousarray(bias, dtype=np.float32)
    return ConvWeights(matrix, b)


def conv3x3_narrow(x: np.ndarray, conv: ConvWeights) -> np.ndarray:
    """3x3 conv, stride 1, padding 1, no activation, for few output channels.

    x: (H + 2, W + 2, C_in) float32 with a zero border (may be a channel slice of a wider buffer).
    conv from :func:`prepare_conv3x3_narrow`. Returns (H, W, C_out) float32 (no border).
    """
    hp, wp, ci = x.shape
    co = conv.matrix.shape[1] // 9
    z = matmul_rows(x.reshape(hp * wp, ci), conv.matrix)
    # Extra zero rows so the last shifted window stays in bounds.
    return _sum_shifted(z, conv.bias, hp - 2, wp - 2, wp, co)


@dataclass(frozen=True)
class DeconvWeights:
    """A 2x2 stride-2 transposed conv: ``matrix`` (C_in, 4 * C_out) columns ordered (a, b, c_out)."""

    matrix: np.ndarray
    bias: np.ndarray

    @property
    def out_channels(self) -> int:
        return self.bias.shape[0]


def prepare_deconv2x2(weight: np.ndarray, bias: np.ndarray | None) -> DeconvWeights:
    """weight: (C_in, C_out, 2, 2) torch ConvTranspose2d layout; bias: (C_out,) or None."""
    ci, co, kh, kw = weight.shape
    if (kh, kw) != (2, 2):
        raise ValueError(f"expected a 2x2 kernel, got {weight.shape}")
    matrix = np.ascontiguousarray(np.asarray(weight, dtype=np.float32).transpose(0, 2, 3, 1).reshape(ci, 4 * co))
    b = np.zeros(co, dtype=np.float32) if bias is None else np.ascontiguousarray(bias, dtype=np.float32)
    return DeconvWeights(matrix, b)


@njit(cache=True)
def _store_deconv(y: np.ndarray, bias: np.ndarray, act: int, out: np.ndarray, height: int, width: int, channel0: int) -> None:
    """out[1 + 2i + a, 1 + 2j + b, channel0 + o] = act(y[i * W + j, (2a + b) * C_out + o] + bias[o])."""
    co = bias.shape[0]
    slope = np.float32(0.01)
    for i in range(height):
        for j in range(width):
            p = i * width + j
            for a in range(2):
                for b in range(2):
                    base = (a * 2 + b) * co
                    for o in range(co):
                        v = y[p, base + o] + bias[o]
                        if act == 1:
                            if v < 0:
                                v = v * slope
                        elif act == 2:
                            if v < 0:
                                v = np.float32(0.0)
                        out[1 + 2 * i + a, 1 + 2 * j + b, channel0 + o] = v


def deconv2x2(x: np.ndarray, deconv: DeconvWeights, act: str | None = "lrelu", out: np.ndarray | None = None,
              channel0: int = 0) -> np.ndarray:
    """ConvTranspose2d(k=2, s=2) + bias + activation: no overlap, ``out[2i+a, 2j+b] = x[i, j] @ W[:, :, a, b]``.

    x: (H + 2, W + 2, C_in) float32 padded. Returns ``out`` (2H + 2, 2W + 2, C_total) float32.
    """
    height, width, ci = x.shape[0] - 2, x.shape[1] - 2, x.shape[2]
    if out is None:
        out = padded_zeros(2 * height, 2 * width, deconv.out_channels)
    interior = np.ascontiguousarray(x[1:-1, 1:-1]).reshape(height * width, ci)
    y = matmul_rows(interior, deconv.matrix)
    _store_deconv(y, deconv.bias, _ACT_CODES[act], out, height, width, channel0)
    return out
