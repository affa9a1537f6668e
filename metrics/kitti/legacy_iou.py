"""The rotated BEV overlap of kitti-object-eval-python, in float32 as its ``numba.cuda`` kernel has it.

``--kitti-iou legacy`` scores with this so that published KITTI numbers reproduce. It restates
the arithmetic of the port's ``rotate_iou.py`` (every value a float32, every operation rounded
to float32 in the port's order; cos / sin / sqrt computed in double and rounded, as numba's
CUDA simulator does under NumPy 2) so the overlaps are bit-identical to the port's. Its known
faults are kept, on purpose:

* the intersection polygon is the corners of each box inside the other plus the edge
  crossings, sorted by a pseudo-angle and triangulated as a fan, without removing duplicate
  points: identical or edge-sharing boxes count a corner twice and the area comes out wrong
  (an identical box gives an IoU below 1, the "GT scored against itself is not 100 AP" report);
* the port's buffer holds 8 points; a pair with more (identical boxes) overflows it. The CUDA
  kernel writes past it (undefined), the simulator raises; here the points are kept (a buffer
  of 24), which is one defined outcome of the undefined one;
* everything is float32, so overlaps near a threshold can fall either side of it.

Box layout: ``(N, 5) [x, z, l, w, ry]`` in the camera frame (``ry`` clockwise when positive
seen from above, the port's convention), as float32.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_F = np.float32
_HALF = np.float32(2.0)
#: points the polygon buffer holds (the port: 8; see the module doc)
MAX_POINTS = 24


@njit(cache=True, error_model="numpy")
def _corners(box: np.ndarray, out: np.ndarray) -> None:
    """Corners of one ``(5,) float32`` box into ``out`` (8,) float32: x0, y0, ..., x3, y3."""
    c = np.float32(math.cos(np.float64(box[4])))
    s = np.float32(math.sin(np.float64(box[4])))
    hx = box[2] / _HALF
    hy = box[3] / _HALF
    for i in range(4):
        lx = -hx if i < 2 else hx
        ly = -hy if (i == 0 or i == 3) else hy
        out[2 * i] = c * lx + s * ly + box[0]
        out[2 * i + 1] = -s * lx + c * ly + box[1]


@njit(cache=True, error_model="numpy")
def _inside(px: np.float32, py: np.float32, q: np.ndarray) -> bool:
    """Whether a point lies in quadrilateral ``q`` (projections on two edges, ends included)."""
    ab0 = q[2] - q[0]
    ab1 = q[3] - q[1]
    ad0 = q[6] - q[0]
    ad1 = q[7] - q[1]
    ap0 = px - q[0]
    ap1 = py - q[1]
    abab = ab0 * ab0 + ab1 * ab1
    abap = ab0 * ap0 + ab1 * ap1
    adad = ad0 * ad0 + ad1 * ad1
    adap = ad0 * ap0 + ad1 * ap1
    return abab >= abap and abap >= 0 and adad >= adap and adap >= 0


@njit(cache=True, error_model="numpy")
def _crossing(p: np.ndarray, q: np.ndarray, i: int, j: int, pts: np.ndarray, n: int) -> int:
    """Append the crossing of edge ``i`` of ``p`` and edge ``j`` of ``q`` to ``pts``; new count."""
    a0, a1 = p[2 * i], p[2 * i + 1]
    b0, b1 = p[2 * ((i + 1) % 4)], p[2 * ((i + 1) % 4) + 1]
    c0, c1 = q[2 * j], q[2 * j + 1]
    d0, d1 = q[2 * ((j + 1) % 4)], q[2 * ((j + 1) % 4) + 1]
    ba0 = b0 - a0
    ba1 = b1 - a1
    da0 = d0 - a0
    ca0 = c0 - a0
    da1 = d1 - a1
    ca1 = c1 - a1
    acd = da1 * ca0 > ca1 * da0
    bcd = (d1 - b1) * (c0 - b0) > (c1 - b1) * (d0 - b0)
    if acd == bcd:
        return n
    abc = ca1 * ba0 > ba1 * ca0
    abd = da1 * ba0 > ba1 * da0
    if abc == abd:
        return n
    dc0 = d0 - c0
    dc1 = d1 - c1
    abba = a0 * b1 - b0 * a1
    cddc = c0 * d1 - d0 * c1
    dh = ba1 * dc0 - ba0 * dc1
    dx = abba * dc0 - ba0 * cddc
    dy = abba * dc1 - ba1 * cddc
    pts[2 * n] = dx / dh
    pts[2 * n + 1] = dy / dh
    return n + 1


@njit(cache=True, error_model="numpy")
def _sort_by_angle(pts: np.ndarray, n: int, keys: np.ndarray) -> None:
    """Order the ``n`` points around their mean by the port's pseudo-angle (insertion sort)."""
    if n <= 0:
        return
    cx = np.float32(0.0)
    cy = np.float32(0.0)
    for i in range(n):
        cx += pts[2 * i]
        cy += pts[2 * i + 1]
    cx = cx / np.float32(n)
    cy = cy / np.float32(n)
    for i in range(n):
        v0 = pts[2 * i] - cx
        v1 = pts[2 * i + 1] - cy
        d = np.float32(math.sqrt(np.float64(v0 * v0 + v1 * v1)))
        v0 = v0 / d
        v1 = v1 / d
        if v1 < 0:
            v0 = np.float32(-2.0) - v0
        keys[i] = v0
    for i in range(1, n):
        if keys[i - 1] > keys[i]:
            key = keys[i]
            tx = pts[2 * i]
            ty = pts[2 * i + 1]
            j = i
            while j > 0 and keys[j - 1] > key:
                keys[j] = keys[j - 1]
                pts[2 * j] = pts[2 * j - 2]
                pts[2 * j + 1] = pts[2 * j - 1]
                j -= 1
            keys[j] = key
            pts[2 * j] = tx
            pts[2 * j + 1] = ty


@njit(cache=True, error_model="numpy")
def _fan_area(pts: np.ndarray, n: int) -> np.float32:
    area = np.float32(0.0)
    for i in range(n - 2):
        t = ((pts[0] - pts[2 * i + 4]) * (pts[2 * i + 3] - pts[2 * i + 5])
             - (pts[1] - pts[2 * i + 5]) * (pts[2 * i + 2] - pts[2 * i + 4])) / _HALF
        area += abs(t)
    return area


@njit(cache=True, error_model="numpy")
def legacy_overlap(query: np.ndarray, box: np.ndarray, criterion: int) -> np.float32:
    """The port's ``devRotateIoUEval(query, box, criterion)`` for two ``(5,) float32`` boxes.

    ``criterion`` -1: IoU; 0: intersection / area of ``query``; 1: / area of ``box``; else the
    intersection area itself. The port calls it with the GT box as ``query``.
    """
    p = np.empty(8, dtype=np.float32)
    q = np.empty(8, dtype=np.float32)
    pts = np.empty(2 * MAX_POINTS, dtype=np.float32)
    keys = np.empty(MAX_POINTS, dtype=np.float32)
    _corners(query, p)
    _corners(box, q)
    n = 0
    for i in range(4):
        if _inside(p[2 * i], p[2 * i + 1], q):
            pts[2 * n] = p[2 * i]
            pts[2 * n + 1] = p[2 * i + 1]
            n += 1
        if _inside(q[2 * i], q[2 * i + 1], p):
            pts[2 * n] = q[2 * i]
            pts[2 * n + 1] = q[2 * i + 1]
            n += 1
    for i in range(4):
        for j in range(4):
            n = _crossing(p, q, i, j, pts, n)
    _sort_by_angle(pts, n, keys)
    inter = _fan_area(pts, n)
    area1 = query[2] * query[3]
    area2 = box[2] * box[3]
    if criterion == -1:
        return inter / (area1 + area2 - inter)
    if criterion == 0:
        return inter / area1
    if criterion == 1:
        return inter / area2
    return inter


@njit(cache=True, error_model="numpy")
def legacy_pairs(dt: np.ndarray, gt: np.ndarray, dt_rows: np.ndarray, gt_rows: np.ndarray,
                 criterion: int) -> np.ndarray:
    """(P,) float32 ``legacy_overlap(gt[g], dt[d], criterion)`` of each pair ``(dt_rows[p], gt_rows[p])``.

    ``dt`` (D, 5) / ``gt`` (G, 5) float32 boxes ``[x, z, l, w, ry]``.
    """
    out = np.empty(len(dt_rows), dtype=np.float32)
    for k in range(len(dt_rows)):
        out[k] = legacy_overlap(gt[gt_rows[k]], dt[dt_rows[k]], criterion)
    return out
