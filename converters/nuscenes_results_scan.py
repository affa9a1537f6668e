"""The results JSON's box lists straight into columns: one numba pass over the mapped bytes.

:func:`scan_groups` reads the box lists of a batch of samples (their byte spans, found by the
structural scan in :mod:`fpeval.converters.nuscenes_results`) into arrays without building a
Python object per box. It takes only the layout the official writers produce (``json.dump``
of a dict per box: any key order, any whitespace, no escapes in strings) and the devkit's
value rules; anything else (an unknown or repeated key, a string with an escape, ``null``,
``Infinity``, a value of the wrong type, a sample token that is not its key, an unknown class)
makes it return None, and the caller reads the batch with its checking decoder, which either
accepts it the same way or names the box and field. So this is a speed-up, never a second
set of rules: tests compare it column by column with the checking decoder.

Numbers are rounded exactly as ``json.loads`` rounds them (:mod:`fpeval.converters.decimal_float`;
the few it cannot decide in the kernel are converted by Python's ``float`` afterwards).
"""

from __future__ import annotations

import mmap

import numba
import numpy as np

from fpeval.borrowed import borrowed
from fpeval.converters.decimal_float import (
    DEFERRED,
    EXACT_POW10,
    INVALID,
    OK_BITS,
    POW10_HI,
    POW10_LO,
    parse_json_number,
)

# the box keys, in the order of the kernel's key numbers; the first seven are required
KEYS = ("sample_token", "translation", "size", "rotation", "velocity", "detection_name", "attribute_name",
        "detection_score", "num_pts", "ego_translation")
REQUIRED_MASK = (1 << 7) - 1
# float columns of ``values``: translation 0-2, size 3-5, rotation 6-9, velocity 10-11,
# score 12, ego_translation 13-15 (the kernel's key branches write these)
SCORE_COL = 12
N_VALUES = 16
# integer columns: label, attribute (-1 for ''), num_pts, flags
FLAG_SCORE, FLAG_PTS, FLAG_EGO = 1, 2, 4
MIN_BOX_BYTES = 100  # the shortest box with the seven required keys is longer than this

OK = 0
BAIL = 1  # unusual input: the checking decoder takes the batch


def _table(words: list[bytes] | tuple[bytes, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenated bytes (uint8) and offsets (int64, len + 1) of ``words``."""
    offsets = np.zeros(len(words) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(w) for w in words])
    return np.frombuffer(b"".join(words), dtype=np.uint8).copy(), offsets


@numba.njit(cache=True, nogil=True, inline="always")
def _skip_ws(buf: np.ndarray, i: int, n: int) -> int:
    while i < n and (buf[i] == 32 or buf[i] == 10 or buf[i] == 13 or buf[i] == 9):
        i += 1
    return i


@numba.njit(cache=True, nogil=True, inline="always")
def _string_end(buf: np.ndarray, i: int, n: int) -> int:
    """Index of the closing quote of the string whose content starts at ``i``; -1 for an escape,
    a control character or no end (all left to the checking decoder)."""
    while i < n:
        c = buf[i]
        if c == 34:
            return i
        if c == 92 or c < 32:
            return -1
        i += 1
    return -1


@numba.njit(cache=True, nogil=True, inline="always")
def _find(buf: np.ndarray, a: int, b: int, table: np.ndarray, offsets: np.ndarray) -> int:
    """Index of buf[a:b] in the word table, or -1."""
    size = b - a
    for k in range(len(offsets) - 1):
        lo = offsets[k]
        if offsets[k + 1] - lo != size:
            continue
        same = True
        for t in range(size):
            if buf[a + t] != table[lo + t]:
                same = False
                break
        if same:
            return k
    return -1


@numba.njit(cache=True, nogil=True, inline="always")
def _integer(buf: np.ndarray, i: int, n: int) -> tuple[int, int]:
    """(end, value) of a JSON integer of at most 18 digits at ``i``; end -1 otherwise."""
    j = i
    neg = False
    if j < n and buf[j] == 45:
        neg = True
        j += 1
    start = j
    v = 0
    while j < n and 48 <= buf[j] <= 57:
        v = v * 10 + int(buf[j] - 48)
        j += 1
    d = j - start
    if d == 0 or d > 18 or (d > 1 and buf[start] == 48):
        return -1, 0
    if j < n and (buf[j] == 46 or buf[j] == 101 or buf[j] == 69):
        return -1, 0  # 3.0 or 1e2: int() of a float, the checking decoder's case
    return j, -v if neg else v


@numba.njit(cache=True, nogil=True)
def scan_box_lists(buf, starts, ends, tok_buf, tok_off, key_buf, key_off, class_buf, class_off,
                   attr_buf, attr_off, max_boxes, values, bits, ints, counts, deferred,
                   pow_hi, pow_lo, exact):
    """Read the box lists buf[starts[s]:ends[s]] of samples s (token tok_buf[tok_off[s]:...]).

    buf: (n,) uint8 file bytes; values: (cap, 16) float64 and bits: the same memory as uint64;
    ints: (cap, 4) int64 [label, attribute, num_pts, flags]; counts: (samples,) int64 boxes per
    sample; deferred: (capd, 4) int64 [row, column, start, end] of numbers for Python's float.
    Returns (status, boxes, deferred numbers); status BAIL on anything unusual.
    """
    # the helpers below take these arrays thousands of times per batch: no reference counting
    buf, tok_buf, key_buf, class_buf, attr_buf = (borrowed(buf), borrowed(tok_buf), borrowed(key_buf),
                                                  borrowed(class_buf), borrowed(attr_buf))
    key_off, class_off, attr_off, tok_off = borrowed(key_off), borrowed(class_off), borrowed(attr_off), borrowed(tok_off)
    values, bits, ints, deferred = borrowed(values), borrowed(bits), borrowed(ints), borrowed(deferred)
    pow_hi, pow_lo, exact = borrowed(pow_hi), borrowed(pow_lo), borrowed(exact)
    cap = values.shape[0]
    row = 0
    n_def = 0
    for s in range(len(starts)):
        i = starts[s] + 1  # past '['
        stop = ends[s]
        first_row = row
        i = _skip_ws(buf, i, stop)
        if i < stop and buf[i] == 93:
            counts[s] = 0
            continue
        while True:
            i = _skip_ws(buf, i, stop)
            if i >= stop or buf[i] != 123:
                return BAIL, row, n_def
            if row >= cap:
                return BAIL, row, n_def
            for c in range(values.shape[1]):
                values[row, c] = 0.0
            ints[row, 0] = -1
            ints[row, 1] = -2
            ints[row, 2] = -1
            ints[row, 3] = 0
            seen = 0
            i = _skip_ws(buf, i + 1, stop)
            if i < stop and buf[i] == 125:
                return BAIL, row, n_def  # an empty box: missing fields
            while True:
                if i >= stop or buf[i] != 34:
                    return BAIL, row, n_def
                ke = _string_end(buf, i + 1, stop)
                if ke < 0:
                    return BAIL, row, n_def
                key = _find(buf, i + 1, ke, key_buf, key_off)
                if key < 0 or (seen >> key) & 1:
                    return BAIL, row, n_def  # unknown or repeated key
                seen |= 1 << key
                i = _skip_ws(buf, ke + 1, stop)
                if i >= stop or buf[i] != 58:
                    return BAIL, row, n_def
                i = _skip_ws(buf, i + 1, stop)
                if key == 0 or key == 5 or key == 6:  # strings
                    if i >= stop or buf[i] != 34:
                        return BAIL, row, n_def
                    se = _string_end(buf, i + 1, stop)
                    if se < 0:
                        return BAIL, row, n_def
                    if key == 0:
                        a = tok_off[s]
                        size = tok_off[s + 1] - a
                        if se - (i + 1) != size:
                            return BAIL, row, n_def
                        for t in range(size):
                            if buf[i + 1 + t] != tok_buf[a + t]:
                                return BAIL, row, n_def
                    elif key == 5:
                        label = _find(buf, i + 1, se, class_buf, class_off)
                        if label < 0:
                            return BAIL, row, n_def
                        ints[row, 0] = label
                    else:
                        if se == i + 1:
                            ints[row, 1] = -1
                        else:
                            attr = _find(buf, i + 1, se, attr_buf, attr_off)
                            if attr < 0:
                                return BAIL, row, n_def
                            ints[row, 1] = attr
                    i = se + 1
                elif key == 8:
                    end, p = _integer(buf, i, stop)
                    if end < 0:
                        return BAIL, row, n_def
                    ints[row, 2] = p
                    ints[row, 3] |= FLAG_PTS
                    i = end
                else:  # numbers: the score bare, the vectors in brackets
                    bracket = key != 7
                    if key == 7:
                        col, width = SCORE_COL, 1
                        ints[row, 3] |= FLAG_SCORE
                    elif key == 1:
                        col, width = 0, 3
                    elif key == 2:
                        col, width = 3, 3
                    elif key == 3:
                        col, width = 6, 4
                    elif key == 4:
                        col, width = 10, 2
                    else:
                        col, width = 13, 3
                        ints[row, 3] |= FLAG_EGO
                    if bracket:
                        if i >= stop or buf[i] != 91:
                            return BAIL, row, n_def
                        i = _skip_ws(buf, i + 1, stop)
                    for k in range(width):
                        if k > 0:
                            i = _skip_ws(buf, i, stop)
                            if i >= stop or buf[i] != 44:
                                return BAIL, row, n_def
                            i = _skip_ws(buf, i + 1, stop)
                        if key == 4 and i + 2 < stop and buf[i] == 78 and buf[i + 1] == 97 and buf[i + 2] == 78:
                            values[row, col + k] = np.nan  # velocity's NaN token
                            i += 3
                            continue
                        # the one place a number is parsed (parse_json_number is inlined: once)
                        status, end, v, b = parse_json_number(buf, i, stop, pow_hi, pow_lo, exact)
                        if status == INVALID:
                            return BAIL, row, n_def
                        if status == DEFERRED:
                            if n_def >= deferred.shape[0]:
                                return BAIL, row, n_def
                            deferred[n_def, 0] = row
                            deferred[n_def, 1] = col + k
                            deferred[n_def, 2] = i
                            deferred[n_def, 3] = end
                            n_def += 1
                        elif status == OK_BITS:
                            bits[row, col + k] = b
                        else:
                            values[row, col + k] = v
                        i = end
                    if bracket:
                        i = _skip_ws(buf, i, stop)
                        if i >= stop or buf[i] != 93:
                            return BAIL, row, n_def
                        i += 1
                i = _skip_ws(buf, i, stop)
                if i < stop and buf[i] == 44:
                    i = _skip_ws(buf, i + 1, stop)
                    continue
                if i < stop and buf[i] == 125:
                    i += 1
                    break
                return BAIL, row, n_def
            if (seen & REQUIRED_MASK) != REQUIRED_MASK:
                return BAIL, row, n_def  # a required key is missing
            if (ints[row, 3] & FLAG_SCORE) == 0:
                values[row, SCORE_COL] = -1.0  # the devkit's default score
            row += 1
            i = _skip_ws(buf, i, stop)
            if i < stop and buf[i] == 44:
                i += 1
                continue
            if i < stop and buf[i] == 93 and i + 1 == stop:
                break
            return BAIL, row, n_def
        counts[s] = row - first_row
        if counts[s] > max_boxes:
            return BAIL, row, n_def
    return OK, row, n_def


class ScanTables:
    """The word tables the kernel compares against (keys, classes, attributes)."""

    def __init__(self, class_names: list[str], attribute_names: list[str]) -> None:
        self.keys = _table([k.encode() for k in KEYS])
        self.classes = _table([c.encode() for c in class_names])
        self.attributes = _table([a.encode() for a in attribute_names])


def scan_groups(raw: bytes | mmap.mmap, spans: list[tuple[int, int]], tokens: list[str], tables: ScanTables,
                max_boxes: int) -> tuple[dict[str, np.ndarray], list[int]] | None:
    """(columns, boxes per sample) of the samples ``tokens`` whose box lists are raw[a:b], or None.

    Columns: center / wlh / rotation (N, 3 / 3 / 4) float64, velocity (N, 2) float64 (NaN kept),
    score (N,) float64 (-1 where not given), label / attribute / num_points (N,) int64 (attribute
    -1 for '', num_points -1 where not given), given (N,) bool (num_pts given). None when
    anything is unusual, including values the format refuses (the checking decoder names them).
    """
    buf = np.frombuffer(raw, dtype=np.uint8)
    try:
        starts = np.fromiter((a for a, _ in spans), np.int64, len(spans))
        ends = np.fromiter((b for _, b in spans), np.int64, len(spans))
        cap = int((ends - starts).sum()) // MIN_BOX_BYTES + 1
        tok_buf, tok_off = _table([t.encode() for t in tokens])
        values = np.empty((cap, N_VALUES), dtype=np.float64)
        ints = np.empty((cap, 4), dtype=np.int64)
        counts = np.zeros(len(spans), dtype=np.int64)
        deferred = np.empty((cap // 8 + 64, 4), dtype=np.int64)
        status, n, n_def = scan_box_lists(
            buf, starts, ends, tok_buf, tok_off, *tables.keys, *tables.classes, *tables.attributes, max_boxes,
            values, values.view(np.uint64), ints, counts, deferred, POW10_HI, POW10_LO, EXACT_POW10)
        if status != OK or n == 0:
            return None
        for r, c, a, b in deferred[:n_def].tolist():
            values[r, c] = float(raw[a:b])  # json.loads' rounding, for the few the kernel defers
    finally:
        del buf
    values = values[:n]
    ints = ints[:n]
    center, wlh, rotation, velocity = values[:, 0:3], values[:, 3:6], values[:, 6:10], values[:, 10:12]
    score = values[:, SCORE_COL]
    flags = ints[:, 3]
    ego = values[flags & FLAG_EGO != 0, 13:16]
    if not (np.isfinite(center).all() and np.isfinite(wlh).all() and np.isfinite(rotation).all()
            and not np.isinf(velocity).any() and (wlh >= 0).all() and (rotation != 0).any(axis=1).all()
            and np.isfinite(score).all() and np.isfinite(ego).all()):
        return None
    cols = {"center": np.ascontiguousarray(center), "wlh": np.ascontiguousarray(wlh),
            "rotation": np.ascontiguousarray(rotation), "velocity": np.ascontiguousarray(velocity),
            "label": ints[:, 0].copy(), "attribute": ints[:, 1].copy(), "score": score.copy(),
            "num_points": ints[:, 2].copy(), "given": flags & FLAG_PTS != 0}
    return cols, counts.tolist()
