"""Plain NumPy + shapely twin of ``metrics.iou``, used only by the tests.

It shares no code with the numba kernels: corners are built in numpy (relative to box a's
centre, not rotated), the overlap comes from GEOS through ``shapely.intersection``, and the
op's degenerate-input rules are restated here from the spec (§4.3, §2.6).
"""

from __future__ import annotations

import numpy as np
import shapely

MIN_BOX_DIM = 0.01
MAX_BOX_DIM = 1e6


def bev_corners(boxes: np.ndarray, origin_xy: np.ndarray) -> np.ndarray:
    """Counter-clockwise footprint corners.

    Args:
        boxes: (N, 7) boxes ``[x, y, z, l, w, h, yaw]``.
        origin_xy: (N, 2) point subtracted from each box's centre.

    Returns:
        (N, 4, 2) corners ``c ± (l/2)(cos, sin) ± (w/2)(-sin, cos)``.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    centre = boxes[:, :2] - origin_xy
    cos = np.cos(boxes[:, 6])
    sin = np.sin(boxes[:, 6])
    along = 0.5 * boxes[:, 3, None] * np.stack([cos, sin], axis=1)
    across = 0.5 * boxes[:, 4, None] * np.stack([-sin, cos], axis=1)
    signs = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    return (
        centre[:, None, :]
        + signs[None, :, 0, None] * along[:, None, :]
        + signs[None, :, 1, None] * across[:, None, :]
    )


def _dims_ok(d: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return (d > MIN_BOX_DIM) & (d < MAX_BOX_DIM)


def _valid(boxes: np.ndarray, is_3d: bool) -> np.ndarray:
    finite = np.isfinite(boxes[:, [0, 1, 6]]).all(axis=1)
    ok = finite & _dims_ok(boxes[:, 3]) & _dims_ok(boxes[:, 4])
    if is_3d:
        return ok & np.isfinite(boxes[:, 2]) & _dims_ok(boxes[:, 5])
    with np.errstate(invalid="ignore"):
        return ok & ~(boxes[:, 5] >= MAX_BOX_DIM)


def iou_reference(a: np.ndarray, b: np.ndarray, is_3d: bool = True) -> np.ndarray:
    """IoU of row-aligned pairs by shapely.

    Args:
        a: (N, 7) boxes.
        b: (N, 7) boxes.
        is_3d: 3D IoU (True) or BEV IoU (False).

    Returns:
        (N,) float64 in [0, 1].
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    out = np.zeros(a.shape[0])
    ok = _valid(a, is_3d) & _valid(b, is_3d)
    if is_3d:
        lo = np.maximum(a[:, 2] - a[:, 5] * 0.5, b[:, 2] - b[:, 5] * 0.5)
        hi = np.minimum(a[:, 2] + a[:, 5] * 0.5, b[:, 2] + b[:, 5] * 0.5)
        with np.errstate(invalid="ignore"):
            ok &= lo < hi
        z_overlap = np.where(ok, hi - lo, 0.0)
    else:
        z_overlap = np.ones(a.shape[0])
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return out
    a_ok, b_ok = a[idx], b[idx]
    origin = a_ok[:, :2]
    poly_a = shapely.polygons(bev_corners(a_ok, origin))
    poly_b = shapely.polygons(bev_corners(b_ok, origin))
    area = shapely.area(shapely.intersection(poly_a, poly_b))
    area = np.where(np.abs(2.0 * area) <= 1e-10, 0.0, area)
    inter = area * z_overlap[idx]
    if is_3d:
        vol_a = a_ok[:, 3] * a_ok[:, 4] * a_ok[:, 5]
        vol_b = b_ok[:, 3] * b_ok[:, 4] * b_ok[:, 5]
    else:
        vol_a = a_ok[:, 3] * a_ok[:, 4]
        vol_b = b_ok[:, 3] * b_ok[:, 4]
    union = vol_a + vol_b - inter
    iou = np.where(union > 1e-6, inter / np.where(union > 1e-6, union, 1.0), 0.0)
    out[idx] = np.clip(iou, 0.0, 1.0)
    return out


def iou_reference_matrix(a: np.ndarray, b: np.ndarray, is_3d: bool = True) -> np.ndarray:
    """(M, N) pairwise IoU by shapely over all M x N pairs."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    m, n = a.shape[0], b.shape[0]
    return iou_reference(np.repeat(a, n, axis=0), np.tile(b, (m, 1)), is_3d).reshape(m, n)


def waymo_like_scene(
    rng: np.random.Generator,
    n_gt: int,
    n_pred: int,
    extent: float = 75.0,
    fp_fraction: float = 0.3,
) -> tuple[np.ndarray, np.ndarray]:
    """GT and predictions resembling a Waymo frame: vehicles and pedestrians over ±extent m,
    half of them in clusters (parking rows, crowds); predictions = jittered copies of random GT
    plus a ``fp_fraction`` share of false positives placed anywhere.

    Returns:
        (n_gt, 7) GT boxes and (n_pred, 7) predictions.
    """
    is_vehicle = rng.random(n_gt) < 0.6
    dims = np.where(
        is_vehicle[:, None],
        np.column_stack([rng.uniform(3.5, 5.5, n_gt), rng.uniform(1.7, 2.2, n_gt),
                         rng.uniform(1.4, 2.0, n_gt)]),
        np.column_stack([rng.uniform(0.4, 1.0, n_gt), rng.uniform(0.4, 1.0, n_gt),
                         rng.uniform(1.5, 1.9, n_gt)]),
    )
    n_clusters = max(1, n_gt // 15)
    cluster_centres = rng.uniform(-extent, extent, (n_clusters, 2))
    in_cluster = rng.random(n_gt) < 0.5
    xy = np.where(
        in_cluster[:, None],
        cluster_centres[rng.integers(0, n_clusters, n_gt)] + rng.normal(0.0, 4.0, (n_gt, 2)),
        rng.uniform(-extent, extent, (n_gt, 2)),
    )
    z = dims[:, 2] * 0.5 + rng.normal(0.0, 0.2, n_gt)
    yaw = rng.uniform(-np.pi, np.pi, n_gt)
    gt = np.column_stack([xy, z, dims, yaw])

    n_tp = n_pred - int(round(n_pred * fp_fraction))
    source = gt[rng.integers(0, n_gt, n_tp)]
    jitter = source.copy()
    jitter[:, :2] += rng.normal(0.0, 0.3, (n_tp, 2))
    jitter[:, 2] += rng.normal(0.0, 0.15, n_tp)
    jitter[:, 3:6] *= rng.uniform(0.85, 1.15, (n_tp, 3))
    jitter[:, 6] += rng.normal(0.0, 0.1, n_tp)
    n_fp = n_pred - n_tp
    fp_idx = rng.integers(0, n_gt, n_fp)
    fp = gt[fp_idx].copy()
    fp[:, :2] = rng.uniform(-extent, extent, (n_fp, 2))
    fp[:, 6] = rng.uniform(-np.pi, np.pi, n_fp)
    pred = np.concatenate([jitter, fp])
    return gt, pred[rng.permutation(n_pred)]
