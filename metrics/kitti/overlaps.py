"""Overlaps of detections with ground truth within each frame: 2D image boxes, BEV and 3D.

Every function returns the nonzero overlaps as sparse pairs ``(gt_rows, dt_rows, values)``
(global box rows, sorted by GT row then detection row), which is all the matching reads: a
pair with a zero (or NaN) overlap never passes ``overlap > min_overlap``.

Two modes for BEV / 3D (2D boxes are float64 in both, as in the port):

* ``exact``: float64 rotated-rectangle intersection (:func:`fpeval.metrics.iou.iou_pairs_by_frame`,
  the polygon clipped exactly; identical boxes give 1);
* ``legacy``: kitti-object-eval-python's float32 kernel (:mod:`.legacy_iou`) and its 3D step
  (the BEV intersection times the height overlap over the union, rounded to float32).

Camera boxes are ``(N, 7) [x, y, z, l, h, w, ry]``: ``y`` the bottom (camera y points down),
``ry`` about the camera y axis.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fpeval.metrics.iou import iou_3d_aligned, iou_pairs_by_frame
from fpeval.metrics.kitti.legacy_iou import legacy_pairs

MODES = ("exact", "legacy")
#: relative / absolute slack of the bounding-circle test that skips far pairs in legacy mode
#: (a pair it skips is disjoint by far more than float32 rounding, so the port gives it 0)
_LEGACY_SLACK_REL = 1e-3
_LEGACY_SLACK_ABS = 1e-2


@njit(cache=True, nogil=True)
def _image_pairs_kernel(dt: np.ndarray, dt_off: np.ndarray, gt: np.ndarray, gt_off: np.ndarray, floor: float):
    cap = max(16, 4 * (dt.shape[0] + gt.shape[0]))
    g_rows = np.empty(cap, dtype=np.int64)
    d_rows = np.empty(cap, dtype=np.int64)
    vals = np.empty(cap, dtype=np.float64)
    n = 0
    for f in range(gt_off.shape[0] - 1):
        for k in range(gt_off[f], gt_off[f + 1]):
            q_area = (gt[k, 2] - gt[k, 0]) * (gt[k, 3] - gt[k, 1])
            for d in range(dt_off[f], dt_off[f + 1]):
                iw = min(dt[d, 2], gt[k, 2]) - max(dt[d, 0], gt[k, 0])
                if iw > 0:
                    ih = min(dt[d, 3], gt[k, 3]) - max(dt[d, 1], gt[k, 1])
                    if ih > 0:
                        ua = (dt[d, 2] - dt[d, 0]) * (dt[d, 3] - dt[d, 1]) + q_area - iw * ih
                        value = iw * ih / ua
                        if value > floor:
                            if n == cap:
                                cap *= 2
                                g_rows = np.concatenate((g_rows, np.empty(cap - n, dtype=np.int64)))
                                d_rows = np.concatenate((d_rows, np.empty(cap - n, dtype=np.int64)))
                                vals = np.concatenate((vals, np.empty(cap - n, dtype=np.float64)))
                            g_rows[n] = k
                            d_rows[n] = d
                            vals[n] = value
                            n += 1
    return g_rows[:n], d_rows[:n], vals[:n]


def image_pairs(dt_bbox: np.ndarray, dt_off: np.ndarray, gt_bbox: np.ndarray,
                gt_off: np.ndarray, floor: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2D IoUs above ``floor`` (the port's ``image_box_overlap``, float64, no +1 pixel).

    ``dt_bbox`` (D, 4) / ``gt_bbox`` (G, 4) float64 ``[x1, y1, x2, y2]``; offsets (F+1,) int64.
    """
    return _image_pairs_kernel(np.ascontiguousarray(dt_bbox, dtype=np.float64), np.asarray(dt_off, np.int64),
                               np.ascontiguousarray(gt_bbox, dtype=np.float64), np.asarray(gt_off, np.int64),
                               float(floor))


@njit(cache=True, nogil=True)
def dont_care_hits(dt_bbox: np.ndarray, dt_off: np.ndarray, dc_bbox: np.ndarray, dc_off: np.ndarray,
                   min_overlap: float) -> np.ndarray:
    """(D,) bool: whether a detection covers a DontCare region of its frame by more than
    ``min_overlap`` (intersection over the detection's own area, the port's criterion 0)."""
    out = np.zeros(dt_bbox.shape[0], dtype=np.bool_)
    for f in range(dt_off.shape[0] - 1):
        for d in range(dt_off[f], dt_off[f + 1]):
            area = (dt_bbox[d, 2] - dt_bbox[d, 0]) * (dt_bbox[d, 3] - dt_bbox[d, 1])
            for c in range(dc_off[f], dc_off[f + 1]):
                iw = min(dt_bbox[d, 2], dc_bbox[c, 2]) - max(dt_bbox[d, 0], dc_bbox[c, 0])
                if iw > 0:
                    ih = min(dt_bbox[d, 3], dc_bbox[c, 3]) - max(dt_bbox[d, 1], dc_bbox[c, 1])
                    if ih > 0 and iw * ih / area > min_overlap:
                        out[d] = True
                        break
    return out


def _to_iou_layout(cam: np.ndarray) -> np.ndarray:
    """Camera boxes -> ``metrics.iou``'s ``[x, y, z, l, w, h, yaw]`` with the camera (x, z)
    plane as x, y, up = -y_cam (so the box spans [-y, -y + h]) and yaw = -ry (the port rotates
    clockwise by ry)."""
    x, y, z, length, h, w, ry = (cam[:, i] for i in range(7))
    return np.stack([x, z, -y + h / 2.0, length, w, h, -ry], axis=1)


def exact_pairs(dt_cam: np.ndarray, dt_off: np.ndarray, gt_cam: np.ndarray, gt_off: np.ndarray,
                is_3d: bool, bev: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nonzero float64 BEV (``is_3d`` False) or 3D IoUs of camera boxes sharing a frame.

    ``bev``: the BEV pairs already computed; a 3D overlap is then evaluated on those only (a
    pair with no BEV overlap has none in 3D)."""
    a, b = _to_iou_layout(gt_cam), _to_iou_layout(dt_cam)
    if is_3d and bev is not None:
        g, d, _ = bev
        v = iou_3d_aligned(a[g], b[d])
        keep = v > 0
        return g[keep], d[keep], v[keep]
    return iou_pairs_by_frame(a, gt_off, b, dt_off, is_3d)  # rows (GT) ascending, columns ascending


@njit(cache=True)
def _near_pairs(dt: np.ndarray, dt_off: np.ndarray, gt: np.ndarray, gt_off: np.ndarray,
                slack_rel: float, slack_abs: float):
    """Pairs of one frame whose BEV bounding circles meet (with slack), GT-major."""
    cap = max(16, 4 * (dt.shape[0] + gt.shape[0]))
    g_rows = np.empty(cap, dtype=np.int64)
    d_rows = np.empty(cap, dtype=np.int64)
    n = 0
    for f in range(gt_off.shape[0] - 1):
        for k in range(gt_off[f], gt_off[f + 1]):
            rk = 0.5 * np.sqrt(gt[k, 2] * gt[k, 2] + gt[k, 3] * gt[k, 3])
            for d in range(dt_off[f], dt_off[f + 1]):
                rd = 0.5 * np.sqrt(dt[d, 2] * dt[d, 2] + dt[d, 3] * dt[d, 3])
                dx = gt[k, 0] - dt[d, 0]
                dy = gt[k, 1] - dt[d, 1]
                reach = (rk + rd) * (1.0 + slack_rel) + slack_abs
                if not (dx * dx + dy * dy > reach * reach):  # NaN / inf boxes stay: the kernel decides
                    if n == cap:
                        cap *= 2
                        g_rows = np.concatenate((g_rows, np.empty(cap - n, dtype=np.int64)))
                        d_rows = np.concatenate((d_rows, np.empty(cap - n, dtype=np.int64)))
                    g_rows[n] = k
                    d_rows[n] = d
                    n += 1
    return g_rows[:n], d_rows[:n]


@njit(cache=True)
def _legacy_3d(dt: np.ndarray, gt: np.ndarray, d_rows: np.ndarray, g_rows: np.ndarray,
               inter: np.ndarray) -> np.ndarray:
    """The port's ``d3_box_overlap_kernel`` on pairs: float64 height overlap and volumes,
    the result stored in float32 as the port's ``rinc`` array is."""
    out = np.zeros(len(d_rows), dtype=np.float32)
    for p in range(len(d_rows)):
        i = d_rows[p]
        j = g_rows[p]
        r = inter[p]
        if r > 0:
            iw = min(dt[i, 1], gt[j, 1]) - max(dt[i, 1] - dt[i, 4], gt[j, 1] - gt[j, 4])
            if iw > 0:
                area1 = dt[i, 3] * dt[i, 4] * dt[i, 5]
                area2 = gt[j, 3] * gt[j, 4] * gt[j, 5]
                inc = iw * np.float64(r)
                out[p] = inc / (area1 + area2 - inc)
            else:
                out[p] = 0.0
        else:
            out[p] = r  # 0, or NaN kept as the port keeps it
    return out


def legacy_pairs_frames(dt_cam: np.ndarray, dt_off: np.ndarray, gt_cam: np.ndarray, gt_off: np.ndarray,
                        is_3d: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nonzero BEV / 3D overlaps as the port computes them (float32 kernel; values float64)."""
    cols = [0, 2, 3, 5, 6]  # x, z, l, w, ry
    dt5 = np.ascontiguousarray(dt_cam[:, cols], dtype=np.float32)
    gt5 = np.ascontiguousarray(gt_cam[:, cols], dtype=np.float32)
    g, d = _near_pairs(dt5.astype(np.float64), np.asarray(dt_off, np.int64), gt5.astype(np.float64),
                       np.asarray(gt_off, np.int64), _LEGACY_SLACK_REL, _LEGACY_SLACK_ABS)
    if is_3d:
        inter = legacy_pairs(dt5, gt5, d, g, 2)
        values = _legacy_3d(np.ascontiguousarray(dt_cam, dtype=np.float64),
                            np.ascontiguousarray(gt_cam, dtype=np.float64), d, g, inter)
    else:
        values = legacy_pairs(dt5, gt5, d, g, -1)
    values = values.astype(np.float64)
    keep = values > 0
    return g[keep], d[keep], values[keep]


def box_pairs(dt_cam: np.ndarray, dt_off: np.ndarray, gt_cam: np.ndarray, gt_off: np.ndarray,
              is_3d: bool, mode: str, bev: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """BEV / 3D pairs in ``mode`` (``exact`` or ``legacy``), GT-major (``bev``: see :func:`exact_pairs`)."""
    if mode == "legacy":
        return legacy_pairs_frames(dt_cam, dt_off, gt_cam, gt_off, is_3d)
    if mode == "exact":
        return exact_pairs(dt_cam, dt_off, gt_cam, gt_off, is_3d, bev)
    raise ValueError(f"unknown KITTI IoU mode '{mode}' (one of {', '.join(MODES)})")


def warm_up() -> None:
    """Load (compile on the first run) the overlap kernels of both modes."""
    cam = np.array([[0.0, 1.6, 10.0, 3.9, 1.5, 1.6, 0.3]])
    bbox = np.array([[10.0, 10.0, 60.0, 50.0]])
    off = np.array([0, 1], dtype=np.int64)
    image_pairs(bbox, off, bbox, off)
    dont_care_hits(bbox, off, bbox, off, 0.5)
    for is_3d in (False, True):
        for mode in MODES:
            box_pairs(cam, off, cam, off, is_3d, mode)
