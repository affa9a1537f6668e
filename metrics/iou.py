"""Rotated 3D / BEV box IoU with the Waymo Open Dataset op's rules, in numba, float64 throughout.

Box layout everywhere: ``boxes: (N, 7) float64 [x, y, z, l, w, h, yaw]``. ``l`` lies along the
heading (``yaw`` is the angle of the length axis from +x, counter-clockwise), ``w`` across it,
``z`` is the box centre. float32 inputs are widened to float64 exactly, as the op does.

Behaviour follows ``metrics/iou.cc : ComputeIoU`` / ``ComputeIoU3d`` / ``ComputeIoU2d`` of the
official op (spec §4.3, §2.6):

* a dimension ``<= 0.01`` or ``>= 1e6`` of either box gives 0. For BEV, as in the op's TYPE_2D
  path, only ``l`` and ``w`` take part in the ``<= 0.01`` test while ``h`` still takes part in
  the ``>= 1e6`` test (so BEV ignores a NaN, zero or negative ``h``, and ``z`` entirely);
* NaN / inf in any other field give 0 (the op never crashed on them and gave 0);
* 3D: z intervals ``[zc - h/2, zc + h/2]`` that do not overlap or only touch give 0;
* the intersection polygon's area is 0 when ``|2 * area| <= 1e-10``; a union ``<= 1e-6``
  gives 0; the ratio is clamped to [0, 1].

The BEV intersection is computed in the frame of one of the two boxes (its centre at the
origin, its axes along x / y), so city-scale coordinates lose nothing and that box's edges are
exact. Which box gives the frame is fixed by a lexicographic comparison of the two rows, which
makes ``iou(a, b)`` and ``iou(b, a)`` bit-identical.
"""

from __future__ import annotations

import math
import os

import numpy as np
from numba import njit

__all__ = [
    "MIN_BOX_DIM",
    "MAX_BOX_DIM",
    "iou_3d_aligned",
    "iou_3d_indexed",
    "iou_bev_aligned",
    "iou_3d_matrix",
    "iou_bev_matrix",
    "iou_3d_sparse",
    "iou_bev_sparse",
    "iou_pairs_by_frame",
]

# iou.cc : kMinBoxDim, kMaxBoxDim, kEpsilon (union threshold); polygon2d.h : kEpsilon (area).
MIN_BOX_DIM = 0.01
MAX_BOX_DIM = 1e6
_MIN_UNION = 1e-6
_MIN_TWICE_AREA = 1e-10

# Relative / absolute slack for the bounding-circle pruning, so that a pair is only ever
# skipped when it is disjoint by a wide margin: the exact kernel would return 0 for it anyway.
_CIRCLE_SLACK = 1e-9
_WINDOW_SLACK_REL = 1e-8
_WINDOW_SLACK_ABS = 1e-6

# A convex quadrilateral clipped by 4 half-planes has at most 8 vertices; a little headroom.
_MAX_VERTS = 16


# --------------------------------------------------------------------------------------------
# kernels
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _is_finite(v: float) -> bool:
    # NaN and +-inf give NaN here; much cheaper in numba than math.isfinite.
    return (v - v) == 0.0


@njit(cache=True)
def _dim_ok(d: float) -> bool:
    # Written as a positive test so that NaN fails it.
    return (d > MIN_BOX_DIM) & (d < MAX_BOX_DIM)


@njit(cache=True)
def _values_valid(
    x: float, y: float, z: float, length: float, width: float, height: float, yaw: float,
    is_3d: bool,
) -> bool:
    """Whether a box can have a nonzero IoU with anything under the op's rules."""
    ok = _is_finite(x) & _is_finite(y) & _is_finite(yaw) & _dim_ok(length) & _dim_ok(width)
    if is_3d:
        return ok & _is_finite(z) & _dim_ok(height)
    # ComputeIoU's huge-box gate looks at the height for every box type; NaN passes it there.
    return ok & (not (height >= MAX_BOX_DIM))


@njit(cache=True)
def _box_valid(boxes: np.ndarray, i: int, is_3d: bool) -> bool:
    return _values_valid(
        boxes[i, 0], boxes[i, 1], boxes[i, 2], boxes[i, 3], boxes[i, 4], boxes[i, 5],
        boxes[i, 6], is_3d,
    )


@njit(cache=True)
def _circle_radius(length: float, width: float) -> float:
    return 0.5 * math.sqrt(length * length + width * width)


@njit(cache=True)
def _circles_apart(dx: float, dy: float, radius_sum: float) -> bool:
    # Shared by the per-pair kernel and the sparse pruning so both skip exactly the same pairs.
    return dx * dx + dy * dy > radius_sum * radius_sum * (1.0 + _CIRCLE_SLACK)


@njit(cache=True, inline="always")
def _clip_side(verts: np.ndarray, src: int, n: int, axis: int, sign: float, bound: float) -> int:
    """Sutherland–Hodgman step: keep the part of polygon ``verts[src]`` with
    ``sign * coord <= bound`` and write it to ``verts[1 - src]``; returns its vertex count.

    ``verts`` is (2, 2, _MAX_VERTS): two ping-pong polygons of x and y rows, so no array is
    rebound per step (rebinding costs reference counting in numba). ``coord`` is x for
    ``axis == 0`` and y otherwise. Points exactly on the line count as inside. A crossing point
    gets its on-line coordinate set to ``sign * bound`` exactly, so clipped edges of the result
    lie exactly on the frame box's edges. Inlined (a single call site) so that the buffer is
    not reference-counted per call.
    """
    dst = 1 - src
    m = 0
    on_line = sign * bound
    prev_x = verts[src, 0, n - 1]
    prev_y = verts[src, 1, n - 1]
    prev_d = bound - sign * (prev_x if axis == 0 else prev_y)
    for k in range(n):
        cur_x = verts[src, 0, k]
        cur_y = verts[src, 1, k]
        cur_d = bound - sign * (cur_x if axis == 0 else cur_y)
        # Opposite strict signs: the crossing lies strictly inside the edge, and prev_d - cur_d
        # cannot cancel, so t is well conditioned however nearly parallel the edge is.
        if (prev_d < 0.0 and cur_d > 0.0) or (prev_d > 0.0 and cur_d < 0.0):
            t = prev_d / (prev_d - cur_d)
            if axis == 0:
                verts[dst, 0, m] = on_line
                verts[dst, 1, m] = prev_y + t * (cur_y - prev_y)
            else:
                verts[dst, 0, m] = prev_x + t * (cur_x - prev_x)
                verts[dst, 1, m] = on_line
            m += 1
        if cur_d >= 0.0:
            verts[dst, 0, m] = cur_x
            verts[dst, 1, m] = cur_y
            m += 1
        prev_x = cur_x
        prev_y = cur_y
        prev_d = cur_d
    return m


@njit(cache=True, inline="always")
def _overlap_area(
    frame_x: float, frame_y: float, frame_l: float, frame_w: float, frame_yaw: float,
    x: float, y: float, length: float, width: float, yaw: float,
    verts: np.ndarray,
) -> float:
    """Area of the overlap of two footprints, computed in the frame of the first.

    In that frame the first box is the axis-aligned rectangle ``|x| <= l/2, |y| <= w/2`` and the
    second box's rectangle is clipped against its four sides. The result's area is 0 when
    ``|2 * area| <= 1e-10``, as the op's polygon area.
    """
    half_l = 0.5 * frame_l
    half_w = 0.5 * frame_w
    cos_f = math.cos(frame_yaw)
    sin_f = math.sin(frame_yaw)
    dx = x - frame_x
    dy = y - frame_y
    cx = cos_f * dx + sin_f * dy
    cy = -sin_f * dx + cos_f * dy
    # The yaw difference itself (not products of per-box cos/sin), so equal yaws give an
    # exactly unrotated rectangle.
    dyaw = yaw - frame_yaw
    c = math.cos(dyaw)
    s = math.sin(dyaw)
    lx = 0.5 * length * c
    ly = 0.5 * length * s
    wx = -0.5 * width * s
    wy = 0.5 * width * c
    # Counter-clockwise: front-left, rear-left, rear-right, front-right.
    verts[0, 0, 0] = cx + lx + wx
    verts[0, 1, 0] = cy + ly + wy
    verts[0, 0, 1] = cx - lx + wx
    verts[0, 1, 1] = cy - ly + wy
    verts[0, 0, 2] = cx - lx - wx
    verts[0, 1, 2] = cy - ly - wy
    verts[0, 0, 3] = cx + lx - wx
    verts[0, 1, 3] = cy + ly - wy
    x_min = min(min(verts[0, 0, 0], verts[0, 0, 1]), min(verts[0, 0, 2], verts[0, 0, 3]))
    x_max = max(max(verts[0, 0, 0], verts[0, 0, 1]), max(verts[0, 0, 2], verts[0, 0, 3]))
    y_min = min(min(verts[0, 1, 0], verts[0, 1, 1]), min(verts[0, 1, 2], verts[0, 1, 3]))
    y_max = max(max(verts[0, 1, 0], verts[0, 1, 1]), max(verts[0, 1, 2], verts[0, 1, 3]))
    # Separated along one of the frame box's axes: nothing would be left after clipping.
    if x_min >= half_l or x_max <= -half_l or y_min >= half_w or y_max <= -half_w:
        return 0.0
    src = 0
    n = 4
    for side in range(4):
        axis = side >> 1
        sign = 1.0 if (side & 1) == 0 else -1.0
        bound = half_l if axis == 0 else half_w
        # A side that no corner crosses would keep every vertex: skip it. Clipping only adds
        # points between existing ones, so a later step cannot cross a side the corners did not.
        if side == 0:
            crossed = x_max > half_l
        elif side == 1:
            crossed = x_min < -half_l
        elif side == 2:
            crossed = y_max > half_w
        else:
            crossed = y_min < -half_w
        if crossed and n > 0:
            n = _clip_side(verts, src, n, axis, sign, bound)
            src = 1 - src
    if n < 3:
        return 0.0
    # Shoelace fanned from the first vertex, as the op's polygon area.
    x0 = verts[src, 0, 0]
    y0 = verts[src, 1, 0]
    twice_area = 0.0
    for k in range(1, n - 1):
        twice_area += (verts[src, 0, k] - x0) * (verts[src, 1, k + 1] - y0) - (
            verts[src, 0, k + 1] - x0
        ) * (verts[src, 1, k] - y0)
    if abs(twice_area) <= _MIN_TWICE_AREA:
        return 0.0
    return 0.5 * twice_area


@njit(cache=True)
def _pair_iou(
    a: np.ndarray, i: int, b: np.ndarray, j: int, is_3d: bool, clamp: bool, verts: np.ndarray
) -> float:
    """IoU of ``a[i]`` and ``b[j]``; ``clamp=False`` exposes the raw ratio for tests."""
    xa, ya, za, la, wa, ha, ta = a[i, 0], a[i, 1], a[i, 2], a[i, 3], a[i, 4], a[i, 5], a[i, 6]
    xb, yb, zb, lb, wb, hb, tb = b[j, 0], b[j, 1], b[j, 2], b[j, 3], b[j, 4], b[j, 5], b[j, 6]
    if not (
        _values_valid(xa, ya, za, la, wa, ha, ta, is_3d)
        and _values_valid(xb, yb, zb, lb, wb, hb, tb, is_3d)
    ):
        return 0.0
    z_overlap = 1.0
    if is_3d:
        # Whether the intervals overlap is decided with ComputeIoU3d's own expressions, so
        # touching intervals compare exactly as in the op.
        lo = max(za - ha * 0.5, zb - hb * 0.5)
        hi = min(za + ha * 0.5, zb + hb * 0.5)
        if lo >= hi:
            return 0.0
        # The length of the overlap from the centre offset instead: hi - lo at z = 1e3 loses
        # digits, and this form gives exactly h for boxes sharing a centre (IoU(a, a) == 1).
        z_overlap = max(min(ha, hb, 0.5 * (ha + hb) - abs(za - zb)), 0.0)
    if _circles_apart(xb - xa, yb - ya, _circle_radius(la, wa) + _circle_radius(lb, wb)):
        return 0.0
    # The frame box is the lexicographically smaller row, so iou(a, b) == iou(b, a) exactly.
    b_first = False
    for k in range(7):
        if b[j, k] != a[i, k]:
            b_first = b[j, k] < a[i, k]
            break
    if b_first:
        fx, fy, fl, fw, ft, ox, oy, ol, ow, ot = xb, yb, lb, wb, tb, xa, ya, la, wa, ta
    else:
        fx, fy, fl, fw, ft, ox, oy, ol, ow, ot = xa, ya, la, wa, ta, xb, yb, lb, wb, tb
    area = _overlap_area(fx, fy, fl, fw, ft, ox, oy, ol, ow, ot, verts)
    inter = area * z_overlap
    if is_3d:
        union = la * wa * ha + lb * wb * hb - inter
    else:
        union = la * wa + lb * wb - inter
    if union <= _MIN_UNION:
        return 0.0
    iou = inter / union
    if clamp:
        iou = min(max(iou, 0.0), 1.0)
    return iou


@njit(cache=True)
def _aligned_kernel(a: np.ndarray, b: np.ndarray, is_3d: bool, clamp: bool) -> np.ndarray:
    n = a.shape[0]
    out = np.zeros(n, dtype=np.float64)
    verts = np.empty((2, 2, _MAX_VERTS))
    for k in range(n):
        out[k] = _pair_iou(a, k, b, k, is_3d, clamp, verts)
    return out


@njit(cache=True)
def _valid_rows_and_radii(boxes: np.ndarray, is_3d: bool) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the rows that can overlap anything, and their bounding-circle radii."""
    n = boxes.shape[0]
    rows = np.empty(n, dtype=np.int64)
    radii = np.empty(n, dtype=np.float64)
    count = 0
    for j in range(n):
        if _box_valid(boxes, j, is_3d):
            rows[count] = j
            radii[count] = _circle_radius(boxes[j, 3], boxes[j, 4])
            count += 1
    return rows[:count], radii[:count]


@njit(cache=True)
def _first_at_least(sorted_x: np.ndarray, value: float) -> int:
    lo = 0
    hi = sorted_x.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if sorted_x[mid] < value:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True)
def _first_above(sorted_x: np.ndarray, value: float) -> int:
    lo = 0
    hi = sorted_x.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if sorted_x[mid] <= value:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True)
def _grow_int(x: np.ndarray, capacity: int) -> np.ndarray:
    out = np.empty(capacity, dtype=np.int64)
    # An explicit loop: slice assignment costs seconds of numba compile time.
    for k in range(x.shape[0]):
        out[k] = x[k]
    return out


@njit(cache=True)
def _grow_float(x: np.ndarray, capacity: int) -> np.ndarray:
    out = np.empty(capacity, dtype=np.float64)
    for k in range(x.shape[0]):
        out[k] = x[k]
    return out


@njit(cache=True)
def _sparse_kernel(
    a: np.ndarray,
    b: np.ndarray,
    b_index: np.ndarray,
    b_x: np.ndarray,
    b_radius: np.ndarray,
    is_3d: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nonzero IoUs of ``a`` x ``b``, rows ascending, columns in x order within a row.

    ``b_index``, ``b_x``, ``b_radius``: the valid rows of ``b`` sorted by x, their x and their
    bounding-circle radii. Only b boxes inside an x-window around each a box (binary search)
    are visited, then the bounding-circle test and the exact polygon, so the cost follows the
    number of nearby pairs, not M x N.
    """
    m = a.shape[0]
    max_radius = 0.0
    for k in range(b_radius.shape[0]):
        max_radius = max(max_radius, b_radius[k])
    capacity = max(16, 4 * (m + b.shape[0]))
    rows = np.empty(capacity, dtype=np.int64)
    cols = np.empty(capacity, dtype=np.int64)
    vals = np.empty(capacity, dtype=np.float64)
    count = 0
    verts = np.empty((2, 2, _MAX_VERTS))
    for i in range(m):
        if b_index.shape[0] == 0 or not _box_valid(a, i, is_3d):
            continue
        xa = a[i, 0]
        ya = a[i, 1]
        radius_a = _circle_radius(a[i, 3], a[i, 4])
        half_window = (radius_a + max_radius) * (1.0 + _WINDOW_SLACK_REL) + _WINDOW_SLACK_ABS
        start = _first_at_least(b_x, xa - half_window)
        stop = _first_above(b_x, xa + half_window)
        for k in range(start, stop):
            j = b_index[k]
            if _circles_apart(b[j, 0] - xa, b[j, 1] - ya, radius_a + b_radius[k]):
                continue
            value = _pair_iou(a, i, b, j, is_3d, True, verts)
            if value > 0.0:
                if count == capacity:
                    capacity *= 2
                    rows = _grow_int(rows, capacity)
                    cols = _grow_int(cols, capacity)
                    vals = _grow_float(vals, capacity)
                rows[count] = i
                cols[count] = j
                vals[count] = value
                count += 1
    return rows[:count], cols[:count], vals[:count]


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------


def _as_boxes(boxes: np.ndarray, name: str) -> np.ndarray:
    array = np.ascontiguousarray(boxes, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 7:
        raise ValueError(f"{name} must have shape (N, 7), got {array.shape}")
    return array


def _as_aligned_pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a64 = _as_boxes(a, "a")
    b64 = _as_boxes(b, "b")
    if a64.shape[0] != b64.shape[0]:
        raise ValueError(f"aligned IoU needs as many rows in a as in b: {a64.shape} vs {b64.shape}")
    return a64, b64


def iou_3d_aligned(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3D IoU of row-aligned pairs.

    Args:
        a: (N, 7) boxes ``[x, y, z, l, w, h, yaw]``.
        b: (N, 7) boxes, same layout.

    Returns:
        (N,) float64, ``out[k] = IoU3d(a[k], b[k])`` in [0, 1], never NaN.
    """
    a64, b64 = _as_aligned_pair(a, b)
    return _aligned_kernel(a64, b64, True, True)


@njit(cache=True, nogil=True)
def _indexed_kernel(a: np.ndarray, b: np.ndarray, rows_a: np.ndarray, rows_b: np.ndarray, lo: int, hi: int,
                    out: np.ndarray) -> None:
    verts = np.empty((2, 2, _MAX_VERTS))
    for k in range(lo, hi):
        out[k] = _pair_iou(a, rows_a[k], b, rows_b[k], True, True, verts)


#: pairs per thread below which :func:`iou_3d_indexed` stays on the calling thread
INDEXED_PAIRS_PER_THREAD = 50_000


def iou_3d_indexed(a: np.ndarray, b: np.ndarray, rows_a: np.ndarray, rows_b: np.ndarray, workers: int = 0) -> np.ndarray:
    """3D IoU of the pairs ``(a[rows_a[k]], b[rows_b[k]])``, without gathering the boxes.

    Args:
        a: (M, 7) boxes ``[x, y, z, l, w, h, yaw]``; b: (N, 7) boxes, same layout.
        rows_a, rows_b: (K,) int64 row indices into ``a`` and ``b``.
        workers: threads sharing the pairs (0: one per core); the result does not depend on it.

    Returns:
        (K,) float64, equal to ``iou_3d_aligned(a[rows_a], b[rows_b])`` bit for bit.
    """
    a64 = _as_boxes(a, "a")
    b64 = _as_boxes(b, "b")
    ia = np.ascontiguousarray(rows_a, dtype=np.int64)
    ib = np.ascontiguousarray(rows_b, dtype=np.int64)
    if ia.shape != ib.shape or ia.ndim != 1:
        raise ValueError(f"rows_a and rows_b must be (K,) of one length: {ia.shape} vs {ib.shape}")
    for rows, n, name in ((ia, len(a64), "rows_a"), (ib, len(b64), "rows_b")):
        if len(rows) and (rows.min() < 0 or rows.max() >= n):
            raise ValueError(f"{name} holds an index outside 0..{n - 1}")
    out = np.zeros(len(ia), dtype=np.float64)
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    threads = max(1, min(workers if workers > 0 else cpus, len(ia) // INDEXED_PAIRS_PER_THREAD))
    if threads == 1:
        _indexed_kernel(a64, b64, ia, ib, 0, len(ia), out)
        return out
    from concurrent.futures import ThreadPoolExecutor

    edges = np.linspace(0, len(ia), threads + 1).astype(np.int64)
    with ThreadPoolExecutor(threads) as pool:  # the kernel releases the GIL
        list(pool.map(lambda t: _indexed_kernel(a64, b64, ia, ib, int(edges[t]), int(edges[t + 1]), out), range(threads)))
    return out


def iou_bev_aligned(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bird's-eye-view (rotated 2D) IoU of row-aligned pairs, as the op's TYPE_2D.

    Args:
        a: (N, 7) boxes ``[x, y, z, l, w, h, yaw]``; z is ignored.
        b: (N, 7) boxes, same layout.

    Returns:
        (N,) float64, ``out[k] = IoU2d(a[k], b[k])`` in [0, 1], never NaN.
    """
    a64, b64 = _as_aligned_pair(a, b)
    return _aligned_kernel(a64, b64, False, True)


def _sparse(a: np.ndarray, b: np.ndarray, is_3d: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a64 = _as_boxes(a, "a")
    b64 = _as_boxes(b, "b")
    b_rows, b_radius = _valid_rows_and_radii(b64, is_3d)
    # Stable sort so that equal x keep input order; the final order is fixed below anyway.
    by_x = np.argsort(b64[b_rows, 0], kind="stable")
    b_rows = np.ascontiguousarray(b_rows[by_x])
    rows, cols, values = _sparse_kernel(
        a64, b64, b_rows, np.ascontiguousarray(b64[b_rows, 0]),
        np.ascontiguousarray(b_radius[by_x]), is_3d,
    )
    order = np.lexsort((cols, rows))
    return rows[order], cols[order], values[order]


def iou_3d_sparse(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nonzero 3D IoUs of all pairs of ``a`` x ``b``.

    Args:
        a: (M, 7) boxes ``[x, y, z, l, w, h, yaw]``.
        b: (N, 7) boxes, same layout.

    Returns:
        ``(rows, cols, values)``: (K,) int64 indices into ``a``, (K,) int64 indices into ``b``
        and (K,) float64 IoUs in (0, 1], one entry per pair with a nonzero IoU, sorted by row
        then column. Values equal ``iou_3d_aligned`` on the same pairs bit for bit.
    """
    return _sparse(a, b, True)


def iou_bev_sparse(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nonzero BEV IoUs of all pairs of ``a`` x ``b``; same layout as :func:`iou_3d_sparse`.

    Args:
        a: (M, 7) boxes ``[x, y, z, l, w, h, yaw]``.
        b: (N, 7) boxes, same layout.

    Returns:
        ``(rows, cols, values)`` with shapes (K,), (K,), (K,).
    """
    return _sparse(a, b, False)


def _dense_from_sparse(
    shape: tuple[int, int], sparse: tuple[np.ndarray, np.ndarray, np.ndarray]
) -> np.ndarray:
    rows, cols, values = sparse
    out = np.zeros(shape, dtype=np.float64)
    out[rows, cols] = values
    return out


def iou_3d_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise 3D IoU.

    Args:
        a: (M, 7) boxes ``[x, y, z, l, w, h, yaw]``.
        b: (N, 7) boxes, same layout.

    Returns:
        (M, N) float64, ``out[i, j] = IoU3d(a[i], b[j])``; built from :func:`iou_3d_sparse`, so
        the cost follows the number of nearby pairs.
    """
    a64 = _as_boxes(a, "a")
    b64 = _as_boxes(b, "b")
    return _dense_from_sparse((a64.shape[0], b64.shape[0]), _sparse(a64, b64, True))


def iou_bev_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise BEV IoU.

    Args:
        a: (M, 7) boxes ``[x, y, z, l, w, h, yaw]``.
        b: (N, 7) boxes, same layout.

    Returns:
        (M, N) float64, ``out[i, j] = IoU2d(a[i], b[j])``.
    """
    a64 = _as_boxes(a, "a")
    b64 = _as_boxes(b, "b")
    return _dense_from_sparse((a64.shape[0], b64.shape[0]), _sparse(a64, b64, False))


@njit(cache=True)
def _pairs_by_frame_kernel(a: np.ndarray, a_offsets: np.ndarray, b: np.ndarray, b_offsets: np.ndarray,
                           is_3d: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    capacity = max(16, 4 * (a.shape[0] + b.shape[0]))
    rows = np.empty(capacity, dtype=np.int64)
    cols = np.empty(capacity, dtype=np.int64)
    vals = np.empty(capacity, dtype=np.float64)
    count = 0
    verts = np.empty((2, 2, _MAX_VERTS))
    radius_b = np.empty(b.shape[0])
    for j in range(b.shape[0]):
        radius_b[j] = _circle_radius(b[j, 3], b[j, 4])
    for f in range(a_offsets.shape[0] - 1):
        for i in range(a_offsets[f], a_offsets[f + 1]):
            radius_a = _circle_radius(a[i, 3], a[i, 4])
            for j in range(b_offsets[f], b_offsets[f + 1]):
                # the test _pair_iou makes itself, first: most pairs of a frame are far apart
                if _circles_apart(b[j, 0] - a[i, 0], b[j, 1] - a[i, 1], radius_a + radius_b[j]):
                    continue
                value = _pair_iou(a, i, b, j, is_3d, True, verts)
                if value > 0.0:
                    if count == capacity:
                        capacity *= 2
                        rows = _grow_int(rows, capacity)
                        cols = _grow_int(cols, capacity)
                        vals = _grow_float(vals, capacity)
                    rows[count] = i
                    cols[count] = j
                    vals[count] = value
                    count += 1
    return rows[:count], cols[:count], vals[:count]


def iou_pairs_by_frame(a: np.ndarray, a_offsets: np.ndarray, b: np.ndarray, b_offsets: np.ndarray,
                       is_3d: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nonzero IoUs of the pairs of ``a`` x ``b`` that share a frame.

    Args:
        a: (M, 7) boxes ``[x, y, z, l, w, h, yaw]``, rows grouped by frame.
        a_offsets: (F+1,) int64 CSR offsets of ``a``'s frames.
        b: (N, 7) boxes, same layout; b_offsets: (F+1,) int64, the same frames.
        is_3d: 3D IoU, else BEV.

    Returns:
        ``(rows, cols, values)`` (K,) int64 / int64 / float64, rows ascending, columns
        ascending within a row; values equal :func:`iou_3d_aligned` / :func:`iou_bev_aligned`.
    """
    a64 = _as_boxes(a, "a")
    b64 = _as_boxes(b, "b")
    a_off = np.ascontiguousarray(a_offsets, dtype=np.int64)
    b_off = np.ascontiguousarray(b_offsets, dtype=np.int64)
    if a_off.shape != b_off.shape:
        raise ValueError(f"a and b need the same frames: {a_off.shape} vs {b_off.shape} offsets")
    return _pairs_by_frame_kernel(a64, a_off, b64, b_off, bool(is_3d))
