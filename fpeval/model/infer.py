"""Frames -> predictions: run a model backend over point files or a converted split.

The backend (:mod:`fpeval.model.backends`, e.g. the NumPy forward) gives raw head outputs; the
decode and NMS here are the same for every backend.

The model detects in the lidar frame (det3d boxes ``[x, y, z, w, l, h, vx, vy, rot]``). Boxes go
to the fpeval convention (:func:`fpeval.model.decode.det3d_to_fpeval`) and then to the ground
truth's ``box_frame`` as the official nuScenes writer does (``_lidar_nusc_box_to_global``):
rotate + translate by ``lidar_to_ego``, then by ``ego_pose``; the velocity is rotated with the
box, the orientation is the composed rotation (kept as the ``rotation`` quaternion, yaw from it).
Labels map to the ground truth's ``class_names`` by name. What is specific to a dataset is not
here: the split's protocol says where frame inputs come from and finishes the predictions
(:meth:`~fpeval.protocols.base.ScoringProtocol.finish_predictions`, e.g. nuScenes' official
attributes; the API calls it). The box mapping, label map and attribute rule live in the leaf
:mod:`fpeval.det3d_boxes` (the framework-pickle converters use them too).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fpeval.dataset import CUSTOM_DATASET, Dataset, Meta, make_dataset
from fpeval.det3d_boxes import (
    boxes_to_frame,
    ego_to_box_frame,
    label_map,
    lidar_to_box_frame,
    nuscenes_attributes,
)
from fpeval.errors import InputError
from fpeval.model.backends.base import Backend
from fpeval.model.config import ModelConfig
from fpeval.model.decode import Detections, postprocess
from fpeval.model.inputs import (
    PointCloud,
    fit_columns,
    multi_sweep_cloud,
    read_point_file,
    single_frame_cloud,
)

__all__ = ["CloudSource", "FrameResult", "RunStats", "boxes_to_frame", "infer_clouds", "infer_dataset", "infer_point_files",
           "label_map", "lidar_to_box_frame", "nuscenes_attributes", "parse_shard", "point_frame_ids", "run_frame", "select_frames"]

NUSCENES_NSWEEPS = 10
RAW_TAPS = ("canvas", "x_conv4", "x_conv5", "neck")


@dataclass
class FrameResult:
    """One frame: final detections (det3d, lidar frame), raw tensors if asked, stage times,
    points inside the pillar grid, non-finite points dropped."""

    detections: Detections
    raw: dict[str, np.ndarray] = field(default_factory=dict)
    times: dict[str, float] = field(default_factory=dict)
    points_used: int = 0
    dropped_points: int = 0


@dataclass
class RunStats:
    """Totals of a run: frames, boxes, non-finite points dropped (and in how many frames)."""

    frames: int = 0
    boxes: int = 0
    dropped_points: int = 0
    frames_with_dropped: int = 0
    seconds: float = 0.0
    times: dict[str, float] = field(default_factory=dict)
    #: remarks on the inputs, once per kind: the first file's message and the number of files
    notes: dict[str, str] = field(default_factory=dict)
    note_counts: dict[str, int] = field(default_factory=dict)

    def add_notes(self, notes: dict[str, str], counts: dict[str, int] | None = None) -> None:
        for key, text in notes.items():
            self.notes.setdefault(key, text)
            self.note_counts[key] = self.note_counts.get(key, 0) + (1 if counts is None else counts[key])

    def warnings(self) -> list[str]:
        """One line per kind of remark (``"... (and 3 more files)"``)."""
        out = []
        for key, text in self.notes.items():
            more = self.note_counts.get(key, 1) - 1
            out.append(text + (f" (and {more} more file{'s' if more > 1 else ''})" if more else ""))
        return out


def run_frame(backend: Backend, cloud: PointCloud, dump_raw: bool = False) -> FrameResult:
    """Forward + post-processing of one cloud. A cloud with no point in the grid gives zero boxes.

    ``dump_raw``: also the final boxes and the raw taps ``canvas``, the last two stages, ``neck``
    and the head maps, each if the backend lists it in ``tap_names()``.
    """
    cfg = backend.cfg
    taps: list[str] = []
    if dump_raw:
        stage_taps = [f"x_{s.name}" for s in cfg.backbone.stages[-2:]]
        available = backend.tap_names()
        taps = [n for n in ("canvas", *stage_taps, "neck") if n in available] + [n for n in available if n.startswith("task")]
    fwd = backend.forward(cloud.points, taps)
    t0 = time.perf_counter()
    if fwd.num_pillars == 0:
        # No point in the grid: the canvas is all zeros and the heads see only their biases, so
        # any box would be an artefact of the weights, not a detection. Report none.
        det = Detections.empty(cfg.head.box_dim)
    else:
        det, _ = postprocess(fwd.heads, cfg)
    times = dict(fwd.times, post=time.perf_counter() - t0)
    raw = dict(fwd.taps)
    if dump_raw:
        # the contract names the last two stages x_conv4 / x_conv5 whatever the config calls them
        names = [s.name for s in cfg.backbone.stages[-2:]]
        for official, name in zip(("x_conv4", "x_conv5"), names, strict=True):
            if f"x_{name}" in raw:
                raw[official] = raw.pop(f"x_{name}")
        raw["boxes"] = det.boxes
        raw["scores"] = det.scores
        raw["labels"] = det.labels
    return FrameResult(det, raw, times, fwd.num_points_used, cloud.dropped)


@dataclass(frozen=True)
class CloudSource:
    """Where the model inputs of a converted split come from.

    ``load(row)``: the cloud of frame ``row``; ``frame``: the frame its points are in, ``"lidar"``
    (nuScenes key-frame files) or ``"ego"`` (Waymo: Det3D's points are in the vehicle frame).
    The API / CLI build one from a converter (e.g. points decoded from Waymo segments), so the
    model never imports converters.
    """

    load: Callable[[int], PointCloud]
    frame: str = "lidar"

    def to_box_frame(self, gt: Dataset, row: int) -> np.ndarray:
        """(4, 4) from the points' frame to the ground truth's ``box_frame``."""
        return ego_to_box_frame(gt, row) if self.frame == "ego" else lidar_to_box_frame(gt, row)


def points_frame(gt: Dataset) -> str:
    """The frame a split's point files are in, as its dataset's spec says
    (:attr:`fpeval.dataset.DatasetSpec.points_frame`; Waymo's: the vehicle frame, as Det3D's)."""
    from fpeval import dataset

    return dataset.spec(gt.meta.dataset).points_frame


# ---- frames and boxes -----------------------------------------------------------------------
def select_frames(n_frames: int, limit: int | None = None, shard: tuple[int, int] | None = None) -> np.ndarray:
    """Frame rows to run: the first ``limit`` (if given), then the contiguous block ``K`` of ``N``.

    ``shard = (K, N)`` with 1 <= K <= N: rows ``[floor((K-1) F / N), floor(K F / N))`` of the F
    frames left after the limit, so shards 1..N in order are the whole run in order.
    """
    rows = np.arange(n_frames if limit is None else min(limit, n_frames))
    if shard is not None:
        k, n = shard
        f = len(rows)
        rows = rows[(k - 1) * f // n: k * f // n]
    return rows


def parse_shard(text: str) -> tuple[int, int]:
    """'K/N' -> (K, N), 1 <= K <= N."""
    try:
        k_text, n_text = text.split("/")
        k, n = int(k_text), int(n_text)
    except ValueError:
        raise InputError(None, f"--shard must look like K/N (e.g. 2/4), got '{text}'", field="--shard") from None
    if not 1 <= k <= n:
        raise InputError(None, f"--shard K/N needs 1 <= K <= N, got '{text}'", field="--shard")
    return k, n


# ---- runs -----------------------------------------------------------------------------------
ProgressFn = Callable[[int], None]


def _box_table(results: list[FrameResult], transforms: list[np.ndarray], lab_map: np.ndarray,
               meta: Meta) -> tuple[dict[str, np.ndarray], np.ndarray]:
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("center", "size", "yaw", "velocity", "rotation", "label", "score")}
    counts = []
    for res, tf in zip(results, transforms, strict=True):
        b = boxes_to_frame(res.detections.boxes, tf)
        for k in ("center", "size", "yaw", "velocity", "rotation"):
            cols[k].append(b[k])
        cols["label"].append(lab_map[res.detections.labels])
        cols["score"].append(res.detections.scores.astype(np.float64))
        counts.append(len(res.detections))
    boxes = {k: np.concatenate(v) if v else None for k, v in cols.items()}
    if not results:
        boxes = {"center": np.zeros((0, 3)), "size": np.zeros((0, 3)), "yaw": np.zeros(0), "label": np.zeros(0, np.int16),
                 "score": np.zeros(0), "velocity": np.zeros((0, 2)), "rotation": np.zeros((0, 4))}
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return boxes, offsets


def infer_clouds(backend: Backend, clouds: Sequence[Callable[[], PointCloud]], on_frame: ProgressFn | None = None,
                 dump_raw: bool = False) -> tuple[list[FrameResult], RunStats]:
    """Run every cloud (given as loaders, so only one is in memory at a time)."""
    stats = RunStats()
    results = []
    t_start = time.perf_counter()
    for i, load in enumerate(clouds):
        cloud = load()
        res = run_frame(backend, cloud, dump_raw=dump_raw and i == 0)
        if i > 0:
            res.raw = {}
        results.append(res)
        stats.frames += 1
        stats.boxes += len(res.detections)
        stats.dropped_points += cloud.dropped
        stats.frames_with_dropped += int(cloud.dropped > 0)
        stats.add_notes(cloud.notes)
        for k, v in res.times.items():
            stats.times[k] = stats.times.get(k, 0.0) + v
        if on_frame is not None:
            on_frame(1)
    stats.seconds = time.perf_counter() - t_start
    return results, stats


def point_frame_ids(files: Sequence[Path]) -> list[str]:
    """The frame id of each point file: its name stem, or its path where the stem was taken."""
    ids, seen = [], set()
    for p in files:
        fid = p.stem if p.stem not in seen else str(p)
        seen.add(fid)
        ids.append(fid)
    return ids


def infer_point_files(backend: Backend, files: Sequence[Path], on_frame: ProgressFn | None = None,
                      dump_raw: bool = False, source: str = "fpeval infer",
                      frame_ids: Sequence[str] | None = None,
                      point_columns: Any = None) -> tuple[Dataset, list[FrameResult], RunStats]:
    """One frame per file; boxes stay in the lidar frame; frame_id = file name stem (made unique,
    :func:`point_frame_ids`; ``frame_ids``: given by a caller that runs a part of a longer list).
    ``point_columns``: what each column of the files is (:mod:`fpeval.model.point_columns`)."""
    cfg = backend.cfg
    if point_columns is not None:
        from fpeval.model.point_columns import parse_point_columns

        point_columns = parse_point_columns(point_columns)
    loaders = [lambda p=p: single_frame_cloud(p, cfg.input.point_features, point_columns) for p in files]
    results, stats = infer_clouds(backend, loaders, on_frame, dump_raw)
    meta = Meta(kind="pred", dataset=CUSTOM_DATASET, box_frame="lidar", class_names=tuple(cfg.class_names),
                source=source, extra={"model": cfg.name})
    ids = list(frame_ids) if frame_ids is not None else point_frame_ids(files)
    boxes, offsets = _box_table(results, [np.eye(4)] * len(results), np.arange(len(cfg.class_names), dtype=np.int16), meta)
    ds = make_dataset(meta, frames={"frame_id": np.array(ids), "lidar_path": np.array([str(p) for p in files])},
                      boxes=boxes, frame_offsets=offsets)
    return ds, results, stats


def dataset_cloud(gt: Dataset, row: int, dataroot: Path, cfg: ModelConfig, nsweeps: int) -> PointCloud:
    """The model input of frame ``row`` of a converted split (official loader semantics)."""
    key = dataroot / str(gt.frames["lidar_path"][row])
    fid = str(gt.frame_id[row])
    if not str(gt.frames["lidar_path"][row]):
        raise InputError(None, f"frame '{fid}' has no lidar_path", field="lidar_path", row=row)
    n = cfg.input.num_point_features
    if "time_lag" in cfg.input.point_features and n == 5 and key.suffix.lower() == ".bin":
        lo, hi = int(gt.sweep_offsets[row]), int(gt.sweep_offsets[row + 1])
        sweeps = [(dataroot / str(gt.sweeps["sweep_path"][j]), gt.sweeps["sweep_to_lidar"][j], float(gt.sweeps["sweep_time_lag"][j]))
                  for j in range(lo, hi)]
        return multi_sweep_cloud(key, sweeps, nsweeps)
    return fit_columns(read_point_file(key), cfg.input.point_features, str(key))


def infer_dataset(backend: Backend, gt: Dataset, dataroot: Path, rows: np.ndarray, nsweeps: int = NUSCENES_NSWEEPS,
                  on_frame: ProgressFn | None = None, dump_raw: bool = False, source: str = "fpeval infer",
                  gt_path: str = "<ground truth>", clouds: CloudSource | None = None) -> tuple[Dataset, list[FrameResult], RunStats]:
    """Run frames ``rows`` of a converted split; predictions in the split's box frame and classes.

    ``clouds``: where the inputs come from (default: the split's ``lidar_path`` files under
    ``dataroot``, see :func:`dataset_cloud`, in :func:`points_frame`).
    """
    cfg = backend.cfg
    lab_map = label_map(cfg.class_names, gt.meta.class_names, gt_path)
    if clouds is None:
        clouds = CloudSource(lambda r: dataset_cloud(gt, r, dataroot, cfg, nsweeps), points_frame(gt))
    src = clouds
    loaders = [lambda r=int(r): src.load(r) for r in rows]
    results, stats = infer_clouds(backend, loaders, on_frame, dump_raw)
    extra: dict[str, object] = {"model": cfg.name}
    for k in ("version", "split"):
        if k in gt.meta.extra:
            extra[k] = gt.meta.extra[k]
    meta = Meta(kind="pred", dataset=gt.meta.dataset, box_frame=gt.meta.box_frame, class_names=gt.meta.class_names,
                attribute_names=gt.meta.attribute_names, source=source, extra=extra)
    boxes, offsets = _box_table(results, [src.to_box_frame(gt, int(r)) for r in rows], lab_map, meta)
    frames = {k: v[rows] for k, v in gt.frames.items()}
    return make_dataset(meta, frames=frames, boxes=boxes, frame_offsets=offsets), results, stats
