"""Synthetic Waymo-like scenes: ground truth plus noisy predictions, for the demo, tests and benches.

Everything is drawn from one ``numpy.random.Generator`` so a seed reproduces a set exactly.
Boxes are in the ego (vehicle) frame, as Waymo labels are. Waymo files use
``class_names = WAYMO_CLASS_NAMES`` so that the Waymo ``Label.Type`` is ``label + 1``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fpeval.dataset import Dataset, Meta, make_dataset
from fpeval.protocol_data import waymo_class_names

WAYMO_CLASS_NAMES = waymo_class_names()

# Per class: (share of objects, mean [l, w, h], relative size spread, centre height).
_CLASS_SHAPES = {
    0: (0.62, (4.6, 2.0, 1.7), 0.12, 0.9),  # VEHICLE
    1: (0.30, (0.9, 0.8, 1.75), 0.15, 0.9),  # PEDESTRIAN
    3: (0.08, (1.8, 0.75, 1.7), 0.12, 0.9),  # CYCLIST
}


@dataclass(frozen=True)
class SceneSpec:
    """How a synthetic set looks. Counts are per frame means."""

    frames: int = 20
    gt_per_frame: float = 60.0
    pred_per_frame: float = 200.0
    extent: float = 75.0
    detect_rate: float = 0.85
    center_noise: float = 0.15
    heading_flip_rate: float = 0.05
    duplicate_rate: float = 0.05
    labelled_level2_rate: float = 0.1
    seed: int = 0


def _frame_ids(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    contexts = np.array([f"synthetic-{seed:04d}-{i // 200:04d}" for i in range(n)])
    timestamps = 1_500_000_000_000_000 + np.arange(n, dtype=np.int64) * 100_000
    ids = np.array([f"{c}_{t}" for c, t in zip(contexts, timestamps, strict=True)])
    return ids, contexts, timestamps


def synthetic_ground_truth(spec: SceneSpec) -> Dataset:
    """Waymo-like ground truth: vehicles, pedestrians and cyclists around the ego vehicle.

    Point counts fall with distance (some boxes get 0 or <= 5 points), a share of boxes carries
    the raw LEVEL_2 label, and objects are spread over ``±extent`` metres.
    """
    rng = np.random.default_rng(spec.seed)
    counts = rng.poisson(spec.gt_per_frame, size=spec.frames)
    n = int(counts.sum())
    classes = np.array(list(_CLASS_SHAPES))
    shares = np.array([v[0] for v in _CLASS_SHAPES.values()])
    label = rng.choice(classes, size=n, p=shares / shares.sum())
    mean = np.array([_CLASS_SHAPES[c][1] for c in label])
    spread = np.array([_CLASS_SHAPES[c][2] for c in label])[:, None]
    size = mean * np.exp(rng.normal(0.0, spread, size=(n, 3)))
    center = np.column_stack([
        rng.uniform(-spec.extent, spec.extent, n),
        rng.uniform(-spec.extent, spec.extent, n),
        np.array([_CLASS_SHAPES[c][3] for c in label]) + rng.normal(0, 0.2, n),
    ])
    yaw = rng.uniform(-np.pi, np.pi, n)
    dist = np.hypot(center[:, 0], center[:, 1])
    expected_points = 4000.0 * size.prod(axis=1) / np.maximum(dist, 3.0) ** 1.5
    num_points = rng.poisson(expected_points).astype(np.int32)
    difficulty = np.where(rng.random(n) < spec.labelled_level2_rate, 2, 0).astype(np.int8)
    velocity = rng.normal(0, 2.0, size=(n, 2)) * (label == 0)[:, None]
    ids, contexts, timestamps = _frame_ids(spec.frames, spec.seed)
    meta = Meta(kind="gt", dataset="waymo", box_frame="ego", class_names=WAYMO_CLASS_NAMES,
                source=f"fpeval.synthetic seed={spec.seed}")
    return make_dataset(
        meta,
        frames={"frame_id": ids, "timestamp_us": timestamps, "context_name": contexts},
        boxes={
            "center": center, "size": size, "yaw": yaw, "velocity": velocity, "label": label,
            "num_points": num_points, "difficulty": difficulty,
            "track_id": np.array([f"obj{i}" for i in range(n)]),
        },
        frame_offsets=np.concatenate([[0], np.cumsum(counts)]),
    )


def synthetic_predictions(gt: Dataset, spec: SceneSpec) -> Dataset:
    """Noisy detections of ``gt``: missed boxes, jitter, heading flips, duplicates, false positives.

    Detections of near, well-sampled boxes get higher scores, so the PR curve is informative.
    The total per frame is topped up with low-score false positives to ``pred_per_frame``.
    """
    rng = np.random.default_rng(spec.seed + 1_000_003)
    frame_of = gt.box_frame_index()
    dist = np.hypot(gt.center[:, 0], gt.center[:, 1])
    detected = rng.random(gt.num_boxes) < spec.detect_rate * np.clip(1.2 - dist / 100.0, 0.2, 1.0)
    idx = np.flatnonzero(detected)
    dup = idx[rng.random(len(idx)) < spec.duplicate_rate]
    src = np.concatenate([idx, dup])
    m = len(src)
    center = gt.center[src] + rng.normal(0, spec.center_noise, (m, 3)) * np.array([1, 1, 0.5])
    size = gt.size[src] * np.exp(rng.normal(0, 0.05, (m, 3)))
    yaw = gt.yaw[src] + rng.normal(0, 0.05, m) + np.pi * (rng.random(m) < spec.heading_flip_rate)
    quality = np.exp(-np.linalg.norm(center - gt.center[src], axis=1)) * np.clip(1 - dist[src] / 120, 0.1, 1)
    score = np.clip(0.3 + 0.65 * quality + rng.normal(0, 0.08, m), 0.0, 1.0)
    label = gt.label[src]
    frames = frame_of[src]
    # False positives fill each frame up to the requested prediction count.
    per_frame = np.bincount(frames, minlength=gt.num_frames)
    want = rng.poisson(spec.pred_per_frame, gt.num_frames)
    n_fp = np.maximum(want - per_frame, 0)
    k = int(n_fp.sum())
    classes = np.array(list(_CLASS_SHAPES))
    fp_label = rng.choice(classes, size=k, p=[0.5, 0.35, 0.15])
    fp_size = np.array([_CLASS_SHAPES[c][1] for c in fp_label]) * np.exp(rng.normal(0, 0.15, (k, 3)))
    fp_center = np.column_stack([
        rng.uniform(-spec.extent, spec.extent, k), rng.uniform(-spec.extent, spec.extent, k),
        rng.normal(0.9, 0.3, k),
    ])
    fp = {
        "center": fp_center, "size": fp_size, "yaw": rng.uniform(-np.pi, np.pi, k),
        "label": fp_label, "score": rng.beta(1.2, 6.0, k),
    }
    boxes = {
        "center": np.concatenate([center, fp["center"]]),
        "size": np.concatenate([size, fp["size"]]),
        "yaw": np.concatenate([yaw, fp["yaw"]]),
        "label": np.concatenate([label, fp["label"]]),
        "score": np.round(np.concatenate([score, fp["score"]]), 4).astype(np.float32).astype(np.float64),
    }
    box_frame = np.concatenate([frames, np.repeat(np.arange(gt.num_frames), n_fp)])
    # Shuffle within frames so predictions are not sorted by anything.
    order = rng.permutation(len(box_frame))
    meta = Meta(kind="pred", dataset=gt.meta.dataset, box_frame=gt.meta.box_frame,
                class_names=gt.meta.class_names, source=f"fpeval.synthetic predictions seed={spec.seed}")
    frames_cols = {k: v for k, v in gt.frames.items()}
    return make_dataset(
        meta, frames=frames_cols, boxes={k: v[order] for k, v in boxes.items()},
        box_frame=box_frame[order],
    )
