"""Small in-memory nuScenes-style datasets for the metric's unit tests (no dataroot needed)."""

from __future__ import annotations

import numpy as np

from fpeval.dataset import Dataset, Meta, make_dataset
from fpeval.metrics.nuscenes.config import ATTRIBUTE_NAMES, DETECTION_NAMES


def yaw_quaternion(yaw: np.ndarray) -> np.ndarray:
    """(N,) yaw -> (N, 4) [w, x, y, z] rotation about +z."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], axis=1)


def pose(x: float = 0.0, y: float = 0.0) -> np.ndarray:
    m = np.eye(4)
    m[:2, 3] = (x, y)
    return m


def make_gt(
    tokens: list[str],
    sample: np.ndarray,
    center: np.ndarray,
    label: np.ndarray,
    size: np.ndarray | None = None,
    yaw: np.ndarray | None = None,
    velocity: np.ndarray | None = None,
    attribute: np.ndarray | None = None,
    num_lidar: np.ndarray | None = None,
    num_radar: np.ndarray | None = None,
    ego_xy: np.ndarray | None = None,
    racks: dict | None = None,
    rack_sample: np.ndarray | None = None,
) -> Dataset:
    """GT boxes (any order of ``sample``: stably grouped by sample, order kept within)."""
    n = len(center)
    center = np.asarray(center, dtype=np.float64).reshape(n, 3)
    yaw = np.zeros(n) if yaw is None else np.asarray(yaw, dtype=np.float64)
    ego_xy = np.zeros((len(tokens), 2)) if ego_xy is None else np.asarray(ego_xy, dtype=np.float64)
    frames = {"frame_id": np.array(tokens), "ego_pose": np.stack([pose(*xy) for xy in ego_xy]) if tokens else np.zeros((0, 4, 4))}
    boxes = {
        "center": center,
        "size": np.tile([4.0, 2.0, 1.5], (n, 1)) if size is None else np.asarray(size, dtype=np.float64),
        "yaw": yaw,
        "rotation": yaw_quaternion(yaw),
        "velocity": np.zeros((n, 2)) if velocity is None else np.asarray(velocity, dtype=np.float64),
        "label": np.asarray(label),
        "attribute": np.full(n, -1) if attribute is None else np.asarray(attribute),
        "num_points": np.full(n, 10) if num_lidar is None else np.asarray(num_lidar),
        "num_radar_points": np.zeros(n, dtype=np.int32) if num_radar is None else np.asarray(num_radar),
    }
    rack_offsets = None
    rack_cols = None
    if racks is not None:
        rs = np.asarray(rack_sample, dtype=np.int64)
        order = np.argsort(rs, kind="stable")
        rack_cols = {k: np.asarray(v)[order] for k, v in racks.items()}
        rack_offsets = np.concatenate([[0], np.cumsum(np.bincount(rs, minlength=len(tokens)))])
    meta = Meta(kind="gt", dataset="nuscenes", box_frame="global", class_names=DETECTION_NAMES, attribute_names=ATTRIBUTE_NAMES, extra={"version": "v1.0-mini", "split": "mini_val"})
    return make_dataset(meta, frames, boxes, box_frame=np.asarray(sample, dtype=np.int64), racks=rack_cols, rack_offsets=rack_offsets)


def make_pred(
    gt: Dataset,
    tokens: list[str],
    sample: np.ndarray,
    center: np.ndarray,
    label: np.ndarray,
    score: np.ndarray,
    size: np.ndarray | None = None,
    yaw: np.ndarray | None = None,
    velocity: np.ndarray | None = None,
    attribute: np.ndarray | None = None,
    num_points: np.ndarray | None = None,
    meta_extra: dict | None = None,
) -> Dataset:
    """Predictions; frames in ``tokens`` order (the results key order), boxes in given order per sample."""
    n = len(center)
    center = np.asarray(center, dtype=np.float64).reshape(n, 3)
    yaw = np.zeros(n) if yaw is None else np.asarray(yaw, dtype=np.float64)
    row = gt.frame_index()
    frames = {"frame_id": np.array(tokens), "ego_pose": gt.frames["ego_pose"][[row[t] for t in tokens]] if tokens else np.zeros((0, 4, 4))}
    given = num_points is not None
    boxes = {
        "center": center,
        "size": np.tile([4.0, 2.0, 1.5], (n, 1)) if size is None else np.asarray(size, dtype=np.float64),
        "yaw": yaw,
        "rotation": yaw_quaternion(yaw),
        "velocity": np.zeros((n, 2)) if velocity is None else np.asarray(velocity, dtype=np.float64),
        "label": np.asarray(label),
        "score": np.asarray(score, dtype=np.float64),
        "attribute": np.full(n, -1) if attribute is None else np.asarray(attribute),
        "num_points": np.asarray(num_points) if given else np.full(n, -1),
        "num_points_given": np.full(n, given),
    }
    meta = Meta(kind="pred", dataset="nuscenes", box_frame="global", class_names=DETECTION_NAMES, attribute_names=ATTRIBUTE_NAMES, extra={"results_meta": meta_extra or {"use_lidar": True}})
    return make_dataset(meta, frames, boxes, box_frame=np.asarray(sample, dtype=np.int64))


def copy_as_prediction(gt: Dataset, score: np.ndarray | None = None, keep: np.ndarray | None = None) -> Dataset:
    """Perfect predictions: every GT box copied (optionally a subset), same sample order."""
    keep = np.ones(gt.num_boxes, bool) if keep is None else keep
    b = gt.boxes
    n = int(keep.sum())
    return make_pred(
        gt, gt.frame_id.tolist(), gt.box_frame_index()[keep], b["center"][keep], b["label"][keep],
        np.linspace(0.9, 0.1, n) if score is None else score, size=b["size"][keep], yaw=b["yaw"][keep],
        velocity=b["velocity"][keep], attribute=b["attribute"][keep],
    )


def random_scene(n_samples: int = 6, per_sample: int = 12, seed: int = 0) -> Dataset:
    """GT spread over the 10 classes within ~45 m of a moving ego, with attributes and speeds."""
    rng = np.random.default_rng(seed)
    tokens = [f"s{seed}_{i:03d}" for i in range(n_samples)]
    ego = np.stack([np.arange(n_samples) * 5.0, np.zeros(n_samples)], 1)
    sample = np.repeat(np.arange(n_samples), per_sample)
    n = len(sample)
    label = np.tile(np.arange(10), n // 10 + 1)[:n]
    rng.shuffle(label)
    r = rng.uniform(1, 28, n)
    a = rng.uniform(-np.pi, np.pi, n)
    center = np.stack([ego[sample, 0] + r * np.cos(a), r * np.sin(a), rng.normal(1, 0.2, n)], 1)
    size = np.stack([rng.uniform(0.5, 8, n), rng.uniform(0.5, 3, n), rng.uniform(1, 3, n)], 1)
    attribute = rng.integers(-1, 8, n)
    velocity = rng.normal(0, 3, (n, 2))
    return make_gt(tokens, sample, center, label, size=size, yaw=rng.uniform(-np.pi, np.pi, n), velocity=velocity, attribute=attribute, ego_xy=ego)


def drop_frame(ds: Dataset, f: int) -> Dataset:
    """``ds`` without frame ``f`` and its boxes (a sample missing from the results)."""
    keep_frames = np.arange(ds.num_frames) != f
    sub = ds.select_boxes(ds.box_frame_index() != f)
    counts = np.diff(sub.frame_offsets)[keep_frames]
    return make_dataset(sub.meta, {k: v[keep_frames] for k, v in sub.frames.items()}, sub.boxes,
                        frame_offsets=np.concatenate([[0], np.cumsum(counts)]))
