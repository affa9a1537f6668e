"""KITTI inputs as typed arrays: what the matching reads of each box.

The metric works in the camera frame of the label files: the 2D box, alpha, truncation,
occlusion and the camera box ``[x, y, z, l, h, w, ry]`` (``y`` the bottom of the box). fpeval
datasets keep them in the ``kitti_*`` box columns (written by the KITTI converters, or derived
from LiDAR boxes through the frame's calibration by the protocol); :func:`from_dataset` reads
them in the order of a given frame list.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from fpeval.dataset import Dataset
from fpeval.errors import InputError

#: box columns the metric needs on each side (``kitti_truncated`` / ``kitti_occluded`` GT only)
CAMERA_COLUMNS = ("kitti_bbox", "kitti_alpha", "kitti_location", "kitti_dimensions", "kitti_rotation_y")


@dataclass(frozen=True)
class KittiBoxes:
    """One side, frames in evaluation order; box rows of frame ``f`` are ``offsets[f]:offsets[f+1]``.

    * ``names`` (N,) str label types; ``bbox`` (N, 4) float64 ``[x1, y1, x2, y2]`` pixels;
      ``alpha`` (N,) float64 observation angle (-10 = none);
    * ``cam`` (N, 7) float64 ``[x, y, z, l, h, w, ry]`` camera frame, metres / radians;
    * ``score`` (N,) float64 (NaN for GT); ``truncated`` (N,) float64; ``occluded`` (N,) int64;
    * ``label`` (N,) int64 / ``label_names``: when given, ``names == label_names[label]`` (a
      dataset's labels: the metric then compares integers, not strings).
    """

    offsets: np.ndarray
    names: np.ndarray
    bbox: np.ndarray
    alpha: np.ndarray
    cam: np.ndarray
    score: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    label: np.ndarray | None = None
    label_names: tuple[str, ...] = ()

    @property
    def num_frames(self) -> int:
        return len(self.offsets) - 1

    def select(self, keep: np.ndarray) -> KittiBoxes:
        """The boxes where ``keep`` ((N,) bool) holds, frames unchanged."""
        before = np.concatenate([[0], np.cumsum(keep, dtype=np.int64)])
        return KittiBoxes(before[self.offsets], self.names[keep], self.bbox[keep], self.alpha[keep],
                          self.cam[keep], self.score[keep], self.truncated[keep], self.occluded[keep],
                          None if self.label is None else self.label[keep], self.label_names)


def make_boxes(offsets: np.ndarray, names: np.ndarray, bbox: np.ndarray, alpha: np.ndarray, cam: np.ndarray,
               score: np.ndarray | None = None, truncated: np.ndarray | None = None,
               occluded: np.ndarray | None = None) -> KittiBoxes:
    n = len(names)
    return KittiBoxes(
        offsets=np.asarray(offsets, dtype=np.int64), names=np.asarray(names).astype(str),
        bbox=np.asarray(bbox, dtype=np.float64).reshape(n, 4), alpha=np.asarray(alpha, dtype=np.float64),
        cam=np.asarray(cam, dtype=np.float64).reshape(n, 7),
        score=np.full(n, np.nan) if score is None else np.asarray(score, dtype=np.float64),
        truncated=np.zeros(n) if truncated is None else np.asarray(truncated, dtype=np.float64),
        occluded=np.zeros(n, dtype=np.int64) if occluded is None else np.asarray(occluded, dtype=np.int64),
    )


def camera_boxes(location: np.ndarray, dimensions_hwl: np.ndarray, rotation_y: np.ndarray) -> np.ndarray:
    """(N, 7) ``[x, y, z, l, h, w, ry]`` from the label file's location, ``h w l`` dimensions and ry."""
    h, w, length = dimensions_hwl[:, 0], dimensions_hwl[:, 1], dimensions_hwl[:, 2]
    return np.concatenate([location, np.stack([length, h, w], axis=1), rotation_y[:, None]], axis=1)


def from_dataset(ds: Dataset, frame_ids: np.ndarray, source: str) -> KittiBoxes:
    """The boxes of ``ds`` in the order of ``frame_ids`` (absent frames are empty)."""
    missing = [c for c in CAMERA_COLUMNS if c not in ds.boxes]
    if missing and ds.num_boxes:
        raise InputError(source, "has no KITTI camera columns (convert it with 'fpeval convert kitti', "
                         "or give LiDAR boxes with the GT's calibration)", field=missing[0])
    if len(frame_ids) == ds.num_frames and np.array_equal(frame_ids, ds.frame_id):
        rows = np.arange(ds.num_boxes, dtype=np.int64)  # the same frames in the same order
        offsets = ds.frame_offsets.astype(np.int64)
    else:
        index = ds.frame_index()
        rows_list = []
        counts = np.zeros(len(frame_ids), dtype=np.int64)
        for i, fid in enumerate(frame_ids.tolist()):
            f = index.get(fid)
            if f is None:
                continue
            s, e = int(ds.frame_offsets[f]), int(ds.frame_offsets[f + 1])
            rows_list.append(np.arange(s, e, dtype=np.int64))
            counts[i] = e - s
        rows = np.concatenate(rows_list) if rows_list else np.zeros(0, dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    whole = len(rows) == ds.num_boxes and (len(rows) == 0 or (rows[0] == 0 and (np.diff(rows) == 1).all()))
    label = (ds.label if whole else ds.label[rows]).astype(np.int64)
    names = np.asarray(ds.meta.class_names, dtype=str)[label] if len(rows) else np.zeros(0, dtype=str)
    n = len(rows)
    b = ds.boxes

    def col(name: str, shape: tuple[int, ...], fill: float) -> np.ndarray:
        if name not in b:
            return np.full((n, *shape), fill)
        return b[name] if whole else b[name][rows]

    cam = camera_boxes(col("kitti_location", (3,), 0.0), col("kitti_dimensions", (3,), 0.0),
                       col("kitti_rotation_y", (), 0.0))
    out = make_boxes(offsets, names, col("kitti_bbox", (4,), 0.0), col("kitti_alpha", (), -10.0), cam,
                     score=col("score", (), np.nan), truncated=col("kitti_truncated", (), 0.0),
                     occluded=col("kitti_occluded", (), 0).astype(np.int64))
    return replace(out, label=label, label_names=tuple(ds.meta.class_names))
