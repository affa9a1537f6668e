"""The devkit's ``filter_eval_boxes``, applied alike to ground truth and predictions.

Per box, all three must hold to keep it (the devkit applies them one after the other; as each is
a per-box predicate the order does not change the result):

1. ``ego_dist < class_range[class]`` (strict), ``ego_dist`` = xy norm of the global-frame
   difference between the box centre and the ego translation of the sample's LIDAR_TOP key frame;
2. ``num_pts != 0`` (GT: lidar + radar; predictions: -1 unless the results gave ``num_pts``);
3. bicycle / motorcycle boxes whose centre lies inside any bike rack of the sample (the devkit's
   inclusive ``points_in_box``) are removed.
"""

from __future__ import annotations

import numpy as np

from fpeval.metrics.nuscenes.config import BIKE_CLASSES, DetectionConfig
from fpeval.metrics.nuscenes.data import EvalArrays, rotation_matrices


def ego_distance(center: np.ndarray, ego_translation: np.ndarray) -> np.ndarray:
    """(N, >=2) box centres, (N, >=2) ego translations -> (N,) xy distance, as ``EvalBox.ego_dist``.

    The devkit forms ``translation - pose`` per axis and takes ``sqrt(sum(d[:2] ** 2))``.
    """
    dx = center[:, 0] - ego_translation[:, 0]
    dy = center[:, 1] - ego_translation[:, 1]
    return np.sqrt(dx**2 + dy**2)


def range_mask(boxes: EvalArrays, ego_translation: np.ndarray, cfg: DetectionConfig) -> np.ndarray:
    """(N,) bool: inside the class range (strict). ``ego_translation``: (S, 3) per sample.

    Boxes outside the evaluated samples (``sample`` -1) are out.
    """
    max_dist = np.array([cfg.class_range[c] for c in cfg.class_names], dtype=np.float64)
    inside = boxes.sample >= 0
    if not len(ego_translation):
        return np.zeros(len(boxes), dtype=bool)
    rows = np.where(inside, boxes.sample, 0)
    dx = boxes.center[:, 0] - ego_translation[:, 0][rows]
    dy = boxes.center[:, 1] - ego_translation[:, 1][rows]
    return (np.sqrt(dx**2 + dy**2) < max_dist[boxes.cls]) & inside


def rack_corners(rack_center: np.ndarray, rack_size: np.ndarray, rack_rotation: np.ndarray) -> np.ndarray:
    """(R, 3) centres, (R, 3) [l, w, h], (R, 4) quaternions -> (R, 3, 8) devkit ``Box.corners()``."""
    length, width, height = rack_size[:, 0], rack_size[:, 1], rack_size[:, 2]
    xs = np.array([1, 1, 1, 1, -1, -1, -1, -1], dtype=np.float64)
    ys = np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=np.float64)
    zs = np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=np.float64)
    local = np.stack([(length / 2)[:, None] * xs, (width / 2)[:, None] * ys, (height / 2)[:, None] * zs], axis=1)
    rot = rotation_matrices(rack_rotation)
    return np.einsum("rij,rjk->rik", rot, local) + rack_center[:, :, None]


def points_in_racks(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """(P, 3) points, (P, 3, 8) the corners of the rack each point is tested against -> (P,) bool.

    The devkit's ``points_in_box``: project ``p - c0`` on the three box edges from corner 0 and
    test ``0 <= proj <= |edge|^2`` (inclusive).
    """
    p1 = corners[:, :, 0]
    edges = (corners[:, :, 4] - p1, corners[:, :, 1] - p1, corners[:, :, 3] - p1)
    v = points - p1
    inside = np.ones(len(points), dtype=bool)
    for e in edges:
        proj = np.einsum("pi,pi->p", e, v)
        inside &= (proj >= 0) & (proj <= np.einsum("pi,pi->p", e, e))
    return inside


def bike_rack_mask(
    boxes: EvalArrays, cfg: DetectionConfig, rack_corner_table: np.ndarray, rack_offsets: np.ndarray
) -> np.ndarray:
    """(N,) bool: True for bicycle / motorcycle boxes whose centre is inside a rack of their sample.

    ``rack_corner_table``: (R, 3, 8) corners of all racks; ``rack_offsets``: (S+1,) CSR over the
    evaluation samples.
    """
    bike_ids = [cfg.class_names.index(c) for c in BIKE_CLASSES if c in cfg.class_names]
    in_rack = np.zeros(len(boxes), dtype=bool)
    candidates = np.flatnonzero(np.isin(boxes.cls, bike_ids) & (boxes.sample >= 0))
    if not len(candidates) or not len(rack_corner_table):
        return in_rack
    start = rack_offsets[boxes.sample[candidates]]
    count = rack_offsets[boxes.sample[candidates] + 1] - start
    pair_box = np.repeat(candidates, count)
    if not len(pair_box):
        return in_rack
    # rack rows of every (box, rack) pair: start of the box's racks + position within them
    first_pair = np.repeat(np.cumsum(count) - count, count)
    pair_rack = np.repeat(start, count) + (np.arange(len(pair_box)) - first_pair)
    hit = points_in_racks(boxes.center[pair_box], rack_corner_table[pair_rack])
    in_rack[pair_box[hit]] = True
    return in_rack


def keep_mask(
    boxes: EvalArrays,
    cfg: DetectionConfig,
    ego_translation: np.ndarray,
    rack_corner_table: np.ndarray,
    rack_offsets: np.ndarray,
) -> np.ndarray:
    """(N,) bool: the boxes ``filter_eval_boxes`` keeps.

    The rack test runs here for both sides against the ground truth file's racks (the GT file's
    precomputed ``in_bike_rack`` column is not trusted blindly: one code path for both sides).
    """
    keep = range_mask(boxes, ego_translation, cfg) & (boxes.num_pts != 0)
    return keep & ~bike_rack_mask(boxes, cfg, rack_corner_table, rack_offsets)
