"""Datasets -> the devkit's tracks: filtered, scores averaged per track, holes interpolated.

The devkit's ``create_tracks`` (``loaders.py``), as arrays:

1. both sides are filtered as for detection (``filter_eval_boxes``: class range on the xy ego
   distance, ``num_pts != 0``, bicycles / motorcycles in bike racks), GT boxes of non-tracking
   classes dropped;
2. predictions: each box's ``tracking_score`` becomes its track's mean score (``np.mean`` over
   the track's kept boxes in time order, per scene and ``tracking_id``), before interpolation;
3. both sides: a track missing from samples between its first and last one gets a box there,
   ``(1 - r) * left + r * right`` with ``r = (t_right - t) / (t_right - t_left)`` (the devkit's
   ``right_ratio``, which weights the right box by the *left* distance: kept as it is), for the
   xy centre and the score; such boxes are appended to their sample's list in the order of their
   track's first appearance. Interpolated boxes are not filtered again.

Samples of a scene are in timestamp order; scenes in the GT's order (the devkit walks a set of
scene tokens, whose order changes only the summation order of MOTP's distances).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fpeval.dataset import Dataset
from fpeval.errors import InputError
from fpeval.metrics.nuscenes.data import EvalArrays
from fpeval.metrics.nuscenes.filters import keep_mask, rack_corners
from fpeval.metrics.nuscenes_tracking.config import TrackingConfig


@dataclass
class Tracks:
    """One side's boxes after filtering and interpolation, ordered as the devkit's lists.

    Rows sorted by ``frame`` (row in the evaluation's frame order), then list order.

    frame:  (N,) int64   evaluation frame (scenes in order, samples in time order)
    cls:    (N,) int64   index into ``cfg.class_names``
    track:  (N,) int64   track number (unique over scenes: (scene, tracking_id))
    xy:     (N, 2) float64 global centre
    score:  (N,) float64 (GT: -1.0; predictions: the track's mean, interpolated)
    interpolated: (N,) bool
    """

    frame: np.ndarray
    cls: np.ndarray
    track: np.ndarray
    xy: np.ndarray
    score: np.ndarray
    interpolated: np.ndarray

    def __len__(self) -> int:
        return int(len(self.frame))


@dataclass
class FrameTable:
    """The evaluation's frames: scene by scene, each in timestamp order.

    gt_row: (F,) int64 the GT dataset's frame row of each evaluation frame
    scene:  (F,) int64 scene number; timestamp_us: (F,) int64
    scene_names: (S,) str
    """

    gt_row: np.ndarray
    scene: np.ndarray
    timestamp_us: np.ndarray
    scene_names: np.ndarray

    def __len__(self) -> int:
        return int(len(self.gt_row))


def frame_table(gt: Dataset, source: str | None = None) -> FrameTable:
    """Frames of ``gt`` grouped by scene (first-appearance order), each in timestamp order."""
    if "scene_name" not in gt.frames or (gt.frames["scene_name"] == "").any():
        raise InputError(source, "tracking evaluation needs each sample's scene_name (convert the tables again)",
                         field="scene_name")
    names, first, inverse = np.unique(gt.frames["scene_name"], return_index=True, return_inverse=True)
    rank = np.empty(len(names), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(names))
    scene = rank[inverse.reshape(-1)]
    ts = gt.frames["timestamp_us"].astype(np.int64)
    order = np.lexsort((np.arange(gt.num_frames), ts, scene))
    return FrameTable(gt_row=order, scene=scene[order], timestamp_us=ts[order],
                      scene_names=names[np.argsort(first, kind="stable")])


def _num_pts(ds: Dataset) -> np.ndarray:
    b = ds.boxes
    if ds.meta.kind == "gt":
        lidar = b["num_points"].astype(np.int64)
        radar = b["num_radar_points"].astype(np.int64)
        n = np.maximum(lidar, 0) + np.maximum(radar, 0)
        n[(lidar < 0) & (radar < 0)] = -1
        return n
    n = b["num_points"].astype(np.int64)
    if "num_points_given" in b:
        n = np.where(b["num_points_given"], n, -1)
    return n


def _kept(ds: Dataset, frame_of_row: np.ndarray, cfg: TrackingConfig, gt: Dataset, frames: FrameTable,
          source: str | None) -> tuple[np.ndarray, np.ndarray]:
    """(rows kept, their class index) of ``ds`` after the class map and ``filter_eval_boxes``.

    ``frame_of_row``: (F_ds,) evaluation frame of each of ds's frames (-1: not evaluated)."""
    names = list(cfg.class_names)
    cmap = np.array([names.index(n) if n in names else -1 for n in ds.meta.class_names] or [-1], dtype=np.int64)
    cls = cmap[ds.label.astype(np.int64)] if ds.num_boxes else np.zeros(0, dtype=np.int64)
    if ds.meta.kind == "pred" and (cls < 0).any():
        r = int(np.flatnonzero(cls < 0)[0])
        f = int(np.searchsorted(ds.frame_offsets, r, side="right") - 1)
        raise InputError(source, f"sample {ds.frame_id[f]} box {r - int(ds.frame_offsets[f])}: class "
                         f"'{ds.meta.class_names[int(ds.label[r])]}' is not a tracking class", field="label", row=r)
    eframe = frame_of_row[ds.box_frame_index()] if ds.num_boxes else np.zeros(0, dtype=np.int64)
    ego = gt.frames["ego_pose"][frames.gt_row, :3, 3].astype(np.float64)
    rack_counts = np.diff(gt.rack_offsets)[frames.gt_row]
    rack_offsets = np.concatenate([[0], np.cumsum(rack_counts)]).astype(np.int64)
    rack_rows = np.concatenate([np.arange(gt.rack_offsets[r], gt.rack_offsets[r + 1]) for r in frames.gt_row]
                               or [np.zeros(0, np.int64)]).astype(np.int64)
    rk = gt.racks
    corners = (rack_corners(rk["rack_center"][rack_rows], rk["rack_size"][rack_rows], rk["rack_rotation"][rack_rows])
               if len(rack_rows) else np.zeros((0, 3, 8)))
    arr = EvalArrays(sample=np.where(cls >= 0, eframe, -1), cls=np.maximum(cls, 0), center=ds.center.astype(np.float64),
                     size=ds.size, yaw=ds.yaw, velocity=ds.boxes["velocity"], attribute=np.full(ds.num_boxes, -1),
                     score=ds.score, num_pts=_num_pts(ds))
    keep = keep_mask(arr, cfg, ego, corners, rack_offsets) & (cls >= 0)
    rows = np.flatnonzero(keep)
    return rows, cls[rows]


def _interpolate(frame: np.ndarray, track: np.ndarray, xy: np.ndarray, score: np.ndarray, order: np.ndarray,
                 ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Interpolated boxes of the holes of every track.

    Inputs per kept box (any order): evaluation frame, track, xy, score, list position ``order``;
    ``ts``: (F,) timestamps. Returns (frame, track, xy, score, rank) of the new boxes, ``rank`` the
    first-appearance rank of their track (their order within a sample)."""
    by = np.lexsort((order, frame, track))
    f, t = frame[by], track[by]
    first = np.ones(len(by), dtype=bool)
    first[1:] = t[1:] != t[:-1]
    starts = np.flatnonzero(first)
    # rank of each track by its first box (frame, list order)
    first_key = np.lexsort((order[by][starts], f[starts]))
    rank_of_track = np.empty(int(track.max()) + 1 if len(track) else 0, dtype=np.int64)
    rank_of_track[t[starts][first_key]] = np.arange(len(starts))
    gap = np.flatnonzero(~first[1:] & (f[1:] - f[:-1] > 1))  # box gap -> next box gap + 1
    if not len(gap):
        z = np.zeros(0, dtype=np.int64)
        return z, z, np.zeros((0, 2)), np.zeros(0), z
    left, right = by[gap], by[gap + 1]
    n_missing = f[gap + 1] - f[gap] - 1
    li = np.repeat(left, n_missing)
    ri = np.repeat(right, n_missing)
    step = np.arange(int(n_missing.sum())) - np.repeat(np.cumsum(n_missing) - n_missing, n_missing) + 1
    q = frame[li] + step
    t_right, t_left, t_q = ts[frame[ri]], ts[frame[li]], ts[q]
    r = (t_right - t_q).astype(np.float64) / (t_right - t_left).astype(np.float64)
    new_xy = (1.0 - r)[:, None] * xy[li] + r[:, None] * xy[ri]
    new_score = (1.0 - r) * score[li] + r * score[ri]
    return q, track[li], new_xy, new_score, rank_of_track[track[li]]


def _mean_scores(track: np.ndarray, frame: np.ndarray, order: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Each box's track mean score (``np.mean`` over the track's boxes in time then list order)."""
    by = np.lexsort((order, frame, track))
    t = track[by]
    bounds = np.flatnonzero(np.concatenate([[True], t[1:] != t[:-1], [True]]))
    s = np.ascontiguousarray(score[by])
    means = np.empty(len(bounds) - 1)
    lengths = np.diff(bounds)
    single = lengths == 1
    means[single] = s[bounds[:-1][single]]
    for k in np.flatnonzero(~single).tolist():
        means[k] = np.mean(s[bounds[k]:bounds[k + 1]])
    out = np.empty(len(score))
    out[by] = np.repeat(means, lengths)
    return out


def build_tracks(ds: Dataset, frame_of_row: np.ndarray, cfg: TrackingConfig, gt: Dataset, frames: FrameTable,
                 source: str | None = None) -> tuple[Tracks, int]:
    """One side's :class:`Tracks` and how many boxes the filters kept (before interpolation)."""
    rows, cls = _kept(ds, frame_of_row, cfg, gt, frames, source)
    eframe = frame_of_row[ds.box_frame_index()[rows]] if len(rows) else np.zeros(0, dtype=np.int64)
    order = rows - ds.frame_offsets[ds.box_frame_index()[rows]] if len(rows) else np.zeros(0, dtype=np.int64)
    tid = ds.boxes["track_id"][rows]
    if len(rows) and (tid == "").any():
        r = int(rows[np.flatnonzero(tid == "")[0]])
        f = int(np.searchsorted(ds.frame_offsets, r, side="right") - 1)
        raise InputError(source, f"sample {ds.frame_id[f]} box {r - int(ds.frame_offsets[f])}: no track_id "
                         f"({'the GT needs instance tokens' if ds.meta.kind == 'gt' else 'make tracks with fpeval track'})",
                         field="track_id", row=r)
    scene = frames.scene[eframe] if len(rows) else np.zeros(0, dtype=np.int64)
    _, tid_int = np.unique(tid, return_inverse=True)
    key = scene.astype(np.int64) * (int(tid_int.max()) + 1 if len(rows) else 1) + tid_int.reshape(-1)
    _, track = np.unique(key, return_inverse=True)
    track = track.reshape(-1).astype(np.int64)
    xy = ds.center[rows, :2].astype(np.float64)
    if ds.meta.kind == "gt":
        score = np.full(len(rows), -1.0)
    else:
        score = _mean_scores(track, eframe, order, ds.score[rows].astype(np.float64)) if len(rows) else np.zeros(0)
    q, qt, qxy, qs, rank = _interpolate(eframe, track, xy, score, order, frames.timestamp_us)
    qcls = np.zeros(len(q), dtype=np.int64)
    if len(q):
        cls_of_track = np.empty(int(track.max()) + 1, dtype=np.int64)
        cls_of_track[track] = cls  # one class per track (the reader refuses ids reused across classes)
        qcls = cls_of_track[qt]
    all_frame = np.concatenate([eframe, q])
    interp = np.concatenate([np.zeros(len(rows), dtype=bool), np.ones(len(q), dtype=bool)])
    key2 = np.concatenate([order, rank])
    by = np.lexsort((key2, interp, all_frame))
    return Tracks(frame=all_frame[by], cls=np.concatenate([cls, qcls])[by], track=np.concatenate([track, qt])[by],
                  xy=np.concatenate([xy, qxy])[by], score=np.concatenate([score, qs])[by], interpolated=interp[by]), len(rows)
