"""Rotated BEV IoU and greedy NMS exactly as the official pcdet kernel computes them.

Why not :mod:`fpeval.metrics.iou`: the official NMS IoU (``iou3d_nms_kernel.cu`` ``box_overlap`` /
``iou_bev``, spec section 9) is not the exact geometric overlap. It admits corners that lie
within a 1 cm margin outside the other box, finds edge crossings with a strict sign test and
a bounding-box pre-check, sorts the polygon by ``atan2`` with a bubble sort, and divides by
``max(union, 1e-8)``, all in float32. The metric IoU is exact float64 geometry with Waymo's
degenerate-box rules. NMS decisions must follow the official numerics, so this module mirrors
the kernel operation by operation in float32.

Boxes here are in the pcdet convention: (N, 7) float32 ``[x, y, z, dx, dy, dz, heading]``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_F = np.float32


@njit(cache=True)
def _cross3(p1x, p1y, p2x, p2y, p0x, p0y):
    return (p1x - p0x) * (p2y - p0y) - (p2x - p0x) * (p1y - p0y)


@njit(cache=True)
def _in_box(box, px, py):
    """check_in_box2d: the point rotated by -heading about the centre, 1 cm margin, strict <."""
    margin = np.float32(1e-2)
    two = np.float32(2.0)
    angle_cos = np.float32(math.cos(-box[6]))
    angle_sin = np.float32(math.sin(-box[6]))
    rot_x = (px - box[0]) * angle_cos + (py - box[1]) * (-angle_sin)
    rot_y = (px - box[0]) * angle_sin + (py - box[1]) * angle_cos
    return abs(rot_x) < box[3] / two + margin and abs(rot_y) < box[4] / two + margin


@njit(cache=True)
def _corners(box, out):
    """Corners (x1,y1), (x2,y1), (x2,y2), (x1,y2) of the axis-aligned box, rotated about the centre; out (5, 2)."""
    two = np.float32(2.0)
    dx_half = box[3] / two
    dy_half = box[4] / two
    x1 = box[0] - dx_half
    y1 = box[1] - dy_half
    x2 = box[0] + dx_half
    y2 = box[1] + dy_half
    out[0, 0] = x1
    out[0, 1] = y1
    out[1, 0] = x2
    out[1, 1] = y1
    out[2, 0] = x2
    out[2, 1] = y2
    out[3, 0] = x1
    out[3, 1] = y2
    c = np.float32(math.cos(box[6]))
    s = np.float32(math.sin(box[6]))
    for k in range(4):
        px = out[k, 0] - box[0]
        py = out[k, 1] - box[1]
        nx = px * c + py * (-s) + box[0]
        ny = px * s + py * c + box[1]
        out[k, 0] = nx
        out[k, 1] = ny
    out[4, 0] = out[0, 0]
    out[4, 1] = out[0, 1]


@njit(cache=True)
def _intersection(p1x, p1y, p0x, p0y, q1x, q1y, q0x, q0y, ans):
    """The kernel's ``intersection(p1, p0, q1, q0, ans)``: 1 and the crossing point, or 0."""
    # fast exclusion: check_rect_cross(p0, p1, q0, q1), inclusive
    if not (min(p0x, p1x) <= max(q0x, q1x) and min(q0x, q1x) <= max(p0x, p1x)
            and min(p0y, p1y) <= max(q0y, q1y) and min(q0y, q1y) <= max(p0y, p1y)):
        return 0
    s1 = _cross3(q0x, q0y, p1x, p1y, p0x, p0y)
    s2 = _cross3(p1x, p1y, q1x, q1y, p0x, p0y)
    s3 = _cross3(p0x, p0y, q1x, q1y, q0x, q0y)
    s4 = _cross3(q1x, q1y, p1x, p1y, q0x, q0y)
    if not (s1 * s2 > 0 and s3 * s4 > 0):
        return 0
    s5 = _cross3(q1x, q1y, p1x, p1y, p0x, p0y)
    if abs(s5 - s1) > np.float32(1e-8):
        ans[0] = (s5 * q0x - s1 * q1x) / (s5 - s1)
        ans[1] = (s5 * q0y - s1 * q1y) / (s5 - s1)
    else:
        a0 = p0y - p1y
        b0 = p1x - p0x
        c0 = p0x * p1y - p1x * p0y
        a1 = q0y - q1y
        b1 = q1x - q0x
        c1 = q0x * q1y - q1x * q0y
        d = a0 * b1 - a1 * b0
        ans[0] = (b0 * c1 - b1 * c0) / d
        ans[1] = (a1 * c0 - a0 * c1) / d
    return 1


@njit(cache=True)
def box_overlap(box_a: np.ndarray, box_b: np.ndarray) -> np.float32:
    """The kernel's ``box_overlap``: polygon area of the BEV overlap, float32."""
    ca = np.empty((5, 2), dtype=np.float32)
    cb = np.empty((5, 2), dtype=np.float32)
    _corners(box_a, ca)
    _corners(box_b, cb)
    pts = np.empty((24, 2), dtype=np.float32)
    ans = np.empty(2, dtype=np.float32)
    cnt = 0
    cx = np.float32(0.0)
    cy = np.float32(0.0)
    for i in range(4):
        for j in range(4):
            if _intersection(ca[i + 1, 0], ca[i + 1, 1], ca[i, 0], ca[i, 1],
                             cb[j + 1, 0], cb[j + 1, 1], cb[j, 0], cb[j, 1], ans):
                pts[cnt, 0] = ans[0]
                pts[cnt, 1] = ans[1]
                cx += ans[0]
                cy += ans[1]
                cnt += 1
    for k in range(4):
        if _in_box(box_a, cb[k, 0], cb[k, 1]):
            cx += cb[k, 0]
            cy += cb[k, 1]
            pts[cnt, 0] = cb[k, 0]
            pts[cnt, 1] = cb[k, 1]
            cnt += 1
        if _in_box(box_b, ca[k, 0], ca[k, 1]):
            cx += ca[k, 0]
            cy += ca[k, 1]
            pts[cnt, 0] = ca[k, 0]
            pts[cnt, 1] = ca[k, 1]
            cnt += 1
    if cnt == 0:
        return np.float32(0.0)
    cx = cx / np.float32(cnt)
    cy = cy / np.float32(cnt)
    # bubble sort by atan2 around the mean (point_cmp: swap when angle(a) > angle(b))
    for j in range(cnt - 1):
        for i in range(cnt - j - 1):
            ang_a = np.float32(math.atan2(pts[i, 1] - cy, pts[i, 0] - cx))
            ang_b = np.float32(math.atan2(pts[i + 1, 1] - cy, pts[i + 1, 0] - cx))
            if ang_a > ang_b:
                tx = pts[i, 0]
                ty = pts[i, 1]
                pts[i, 0] = pts[i + 1, 0]
                pts[i, 1] = pts[i + 1, 1]
                pts[i + 1, 0] = tx
                pts[i + 1, 1] = ty
    area = np.float32(0.0)
    for k in range(cnt - 1):
        ax = pts[k, 0] - pts[0, 0]
        ay = pts[k, 1] - pts[0, 1]
        bx = pts[k + 1, 0] - pts[0, 0]
        by = pts[k + 1, 1] - pts[0, 1]
        area += ax * by - ay * bx
    return np.float32(abs(area) / np.float32(2.0))


@njit(cache=True)
def iou_bev(box_a: np.ndarray, box_b: np.ndarray) -> np.float32:
    """The kernel's ``iou_bev``: overlap / max(area_a + area_b - overlap, 1e-8), float32."""
    sa = box_a[3] * box_a[4]
    sb = box_b[3] * box_b[4]
    s = box_overlap(box_a, box_b)
    return s / max(sa + sb - s, np.float32(1e-8))


@njit(cache=True)
def iou_bev_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M, 7) x (N, 7) float32 pcdet boxes -> (M, N) float32, ``iou_bev(a[i], b[j])``."""
    out = np.empty((a.shape[0], b.shape[0]), dtype=np.float32)
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            out[i, j] = iou_bev(a[i], b[j])
    return out


@njit(cache=True)
def nms_sorted(boxes: np.ndarray, threshold: np.float32) -> np.ndarray:
    """Greedy NMS on boxes already in score order (the official ``nms_gpu``).

    boxes: (N, 7) float32 pcdet boxes. Box j is dropped when a kept earlier box i has
    ``iou_bev(boxes[i], boxes[j]) > threshold`` (strict, float32). Returns kept rows (K,) int64.
    """
    n = boxes.shape[0]
    removed = np.zeros(n, dtype=np.bool_)
    keep = np.empty(n, dtype=np.int64)
    # Bounding circles (+ a margin above the kernel's 1 cm) skip pairs whose IoU is exactly 0.
    radius = np.empty(n, dtype=np.float64)
    for i in range(n):
        radius[i] = 0.5 * math.sqrt(float(boxes[i, 3]) ** 2 + float(boxes[i, 4]) ** 2) + 0.05
    k = 0
    for i in range(n):
        if removed[i]:
            continue
        keep[k] = i
        k += 1
        for j in range(i + 1, n):
            if removed[j]:
                continue
            dx = float(boxes[i, 0]) - float(boxes[j, 0])
            dy = float(boxes[i, 1]) - float(boxes[j, 1])
            reach = radius[i] + radius[j]
            if dx * dx + dy * dy > reach * reach and threshold >= 0:
                continue
            if iou_bev(boxes[i], boxes[j]) > threshold:
                removed[j] = True
    return keep[:k]
