"""Typed arrays the nuScenes metric works on, built from fpeval datasets.

Ground truth and predictions become one :class:`EvalArrays` each: per box the evaluation sample
it belongs to, its class in the config's class order, the global-frame geometry the devkit uses
and its attribute. Box order is kept exactly (GT: ``sample_annotation`` table order; predictions:
results-JSON key order, then list order), because the devkit breaks ties by it.

Sizes stay in the fpeval order (length, width, height): the devkit's ``scale_iou`` is an
elementwise min / product over the three sizes, which does not depend on the axis order as long
as both sides use the same one (and ``w * l == l * w`` exactly in floating point).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fpeval.dataset import Dataset
from fpeval.errors import InputError
from fpeval.metrics.nuscenes.config import ATTRIBUTE_NAMES, DetectionConfig
from fpeval.quaternion import normalised_quaternions, quaternion_yaw, rotation_matrices  # noqa: F401  (re-exported)


@dataclass
class EvalArrays:
    """One side of the evaluation (N boxes).

    sample:    (N,) int64   row in the evaluation's sample list
    cls:       (N,) int64   index into ``cfg.class_names``
    center:    (N, 3) float64 global x, y, z
    size:      (N, 3) float64 length, width, height
    yaw:       (N,) float64 devkit ``quaternion_yaw`` of the box quaternion, as the converters
               store it (bit-identical to pyquaternion's; see converters.nuscenes_tables)
    velocity:  (N, 2) float64 global vx, vy (NaN = unknown)
    attribute: (N,) int64   index into ``ATTRIBUTE_NAMES``; -1 = '' (none)
    score:     (N,) float64 (GT: -1.0 as the devkit)
    num_pts:   (N,) int64   the devkit's ``num_pts`` (GT: lidar + radar; predictions: ``num_pts`` or -1)

    Arrays are views of the dataset's columns where possible (no copies of the big tables);
    ``sample`` is -1 for boxes outside the evaluated samples.
    """

    sample: np.ndarray
    cls: np.ndarray
    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    attribute: np.ndarray
    score: np.ndarray
    num_pts: np.ndarray

    def __len__(self) -> int:
        return int(len(self.sample))

    def yaw_at(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows),) yaw of the boxes ``rows``."""
        return self.yaw[rows]


def _class_map(names: tuple[str, ...], cfg: DetectionConfig, source: str | None) -> np.ndarray:
    """meta.class_names -> index in cfg.class_names (-1 for names the protocol does not know)."""
    order = {n: i for i, n in enumerate(cfg.class_names)}
    return np.array([order.get(n, -1) for n in names] or [-1], dtype=np.int64)


def _attribute_map(names: tuple[str, ...]) -> np.ndarray:
    """meta.attribute_names -> index in ATTRIBUTE_NAMES; a trailing entry maps -1 to -1."""
    order = {n: i for i, n in enumerate(ATTRIBUTE_NAMES)}
    return np.array([order.get(n, -2) for n in names] + [-1], dtype=np.int64)


def eval_arrays(ds: Dataset, sample_of_frame: np.ndarray, cfg: DetectionConfig, source: str | None = None) -> EvalArrays:
    """Build :class:`EvalArrays` for the boxes of ``ds``.

    ``sample_of_frame``: (F,) int64 evaluation-sample row of each frame of ``ds``, -1 for frames
    outside the evaluation (the filters drop their boxes). Boxes of classes or attributes the devkit
    does not know are bad input (the devkit asserts on them).
    """
    b = ds.boxes
    frame = ds.box_frame_index()
    sample = np.asarray(sample_of_frame, dtype=np.int64)[frame] if ds.num_frames else np.zeros(0, np.int64)
    cmap = _class_map(tuple(ds.meta.class_names), cfg, source)
    cls = cmap[b["label"]] if len(frame) else np.zeros(0, np.int64)
    bad = np.flatnonzero(cls < 0)
    if len(bad):
        row = int(bad[0])
        name = ds.meta.class_names[int(b["label"][row])]
        raise InputError(source, f"sample {ds.frame_id[frame[row]]}: class '{name}' is not a nuScenes detection class", field="label", row=row)
    amap = _attribute_map(tuple(ds.meta.attribute_names))
    attribute = amap[b["attribute"]] if len(frame) else np.zeros(0, np.int64)
    bad = np.flatnonzero(attribute == -2)
    if len(bad):
        row = int(bad[0])
        name = ds.meta.attribute_names[int(b["attribute"][row])]
        raise InputError(source, f"sample {ds.frame_id[frame[row]]}: attribute '{name}' is not a nuScenes attribute", field="attribute", row=row)

    if ds.meta.kind == "gt":
        lidar = b["num_points"].astype(np.int64)
        radar = b["num_radar_points"].astype(np.int64)
        # -1 marks an unknown count; the devkit's num_pts is lidar + radar.
        num_pts = np.maximum(lidar, 0) + np.maximum(radar, 0)
        num_pts[(lidar < 0) & (radar < 0)] = -1
        score = np.full(len(frame), -1.0)
    else:
        num_pts = b["num_points"].astype(np.int64)
        if "num_points_given" in b:
            num_pts = np.where(b["num_points_given"], num_pts, -1)
        score = b["score"].astype(np.float64, copy=False)
    return EvalArrays(
        sample=sample, cls=cls, center=b["center"].astype(np.float64, copy=False),
        size=b["size"].astype(np.float64, copy=False), yaw=b["yaw"].astype(np.float64, copy=False),
        velocity=b["velocity"].astype(np.float64, copy=False), attribute=attribute, score=score,
        num_pts=num_pts,
    )
