"""fpeval.borrowed: the same array, without numba's reference count."""

from __future__ import annotations

import numba
import numpy as np

from fpeval.borrowed import borrowed


@numba.njit
def _helper_sum(a):
    return a.sum()


@numba.njit
def _write_through_borrowed(src, out):
    b, o = borrowed(src), borrowed(out)
    total = 0.0
    for i in range(b.shape[0]):
        for j in range(b.shape[1]):
            o[i, j] = 2.0 * b[i, j]
    for i in range(b.shape[0]):
        total += _helper_sum(b[i])  # views of a borrowed array passed to a helper
    return total, b.shape, b.strides


def test_borrowed_array_reads_and_writes_the_callers_memory():
    src = np.arange(12.0).reshape(3, 4)
    strided = np.arange(24.0).reshape(3, 8)[:, ::2]  # not contiguous: strides kept
    for arr in (src, strided):
        out = np.zeros(arr.shape)
        total, shape, strides = _write_through_borrowed(np.ascontiguousarray(arr), out)
        np.testing.assert_array_equal(out, 2.0 * arr)
        assert total == arr.sum() and shape == arr.shape
        assert strides == np.ascontiguousarray(arr).strides


@numba.njit
def _strides_of(a):
    return borrowed(a).strides


def test_borrowed_keeps_the_strides_of_a_strided_argument():
    arr = np.arange(24.0).reshape(3, 8)[:, ::2]
    assert _strides_of(arr) == arr.strides
