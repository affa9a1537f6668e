"""The Waymo protocol's points and segments: frame points decoded from ``.tfrecord`` segments
(pictures, inference), segments read one task per segment on an engine, and the warm-up
functions of its kernel groups."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fpeval.dataset import Dataset
from fpeval.errors import InputError


def _segment_of(gt: Dataset, row: int, dataroot: Path) -> tuple[Path, int] | None:
    """``(segment file, record offset)`` of frame ``row`` when its segment is under ``dataroot``."""
    if "record_offset" not in gt.frames or "source_file" not in gt.frames:
        return None
    src, offset = str(gt.frames["source_file"][row]), int(gt.frames["record_offset"][row])
    if src and offset >= 0 and (dataroot / src).is_file():
        return dataroot / src, offset
    return None


def segment_points(gt: Dataset, row: int, dataroot: Path, verify_crc: bool = True) -> np.ndarray | None:
    """(N, 5) float32 points of frame ``row`` decoded from its segment under ``dataroot``
    (vehicle frame), or None when the frame has no segment there."""
    found = _segment_of(gt, row, dataroot)
    if found is None:
        return None
    from fpeval.converters.waymo_range_images import segment_frame_points

    return segment_frame_points(found[0], found[1], str(gt.frame_id[row]), verify_crc).model_input()


def dataset_clouds(gt: Dataset, dataroot: Path, cfg: Any, nsweeps: int = 10, verify_crc: bool = True):
    """The model inputs of a Waymo split converted from ``.tfrecord`` segments, or None.

    Frames with ``source_file`` / ``record_offset`` whose segment is under ``dataroot`` are read
    straight from it (seek to the record, decode only the lasers:
    :mod:`fpeval.converters.waymo_range_images`); otherwise the frame's ``lidar_path`` file
    under ``dataroot`` is read (e.g. the ``.npy`` files of ``fpeval convert waymo --points``).
    Points are in the vehicle frame. None for other splits (the model's own file loader).
    """
    if "record_offset" not in gt.frames:
        return None
    from fpeval.model.infer import CloudSource, dataset_cloud
    from fpeval.model.inputs import fit_columns

    def load(row: int):
        pts = segment_points(gt, row, dataroot, verify_crc)
        fid = str(gt.frame_id[row])
        if pts is not None:
            return fit_columns(pts, cfg.input.point_features, f"{dataroot / str(gt.frames['source_file'][row])}: frame {fid}")
        if str(gt.frames["lidar_path"][row]):
            return dataset_cloud(gt, row, dataroot, cfg, nsweeps)
        raise InputError(str(dataroot / str(gt.frames["source_file"][row])),
                         f"frame {fid}: no such segment under the dataroot, and the frame has no lidar_path",
                         field="source_file", row=row)

    return CloudSource(load, "ego")


def read_segments(
    paths: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    *,
    engine: Any = "dask",
    scheduler: str | None = None,
    workers: int | None = None,
    verify_crc: bool = True,
    points_dir: str | os.PathLike[str] | None = None,
    progress: Callable[[int], None] | None = None,
    warnings: list[str] | None = None,
) -> Dataset:
    """Waymo v1 ``.tfrecord`` segments (files or folders) read one task per segment on an
    engine (``"dask"``, ``"local"``, a ``distributed.Client`` or an fpeval Engine), joined in
    file order: the same Dataset as :func:`fpeval.read`. ``points_dir``: each segment's task
    also writes its frames' points there (``<frame_id>.npy``) and ``lidar_path`` names them.
    ``progress(n)``: bytes of segments done."""
    from fpeval.converters import waymo_tfrecord
    from fpeval.converters.waymo_range_images import write_point_files
    from fpeval.engine import make_engine
    from fpeval.engine.base import Task

    items = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    files = waymo_tfrecord.expand_sources(items)
    if not files:
        raise InputError(None, "no input files given")
    names = [str(f) for f in files]
    sizes = {f"segment-{i:05d}": f.stat().st_size if f.is_file() else 0 for i, f in enumerate(files)}
    run_engine, owned = make_engine(engine, scheduler, workers, None)
    try:
        tasks = [Task(f"segment-{i:05d}", (names, i, verify_crc), sizes[f"segment-{i:05d}"]) for i in range(len(files))]
        scans = {}
        for key, scan in run_engine.map(waymo_tfrecord.scan_segment, tasks):
            scans[key] = scan
            if progress is not None:
                progress(sizes[key])
        ds = waymo_tfrecord.join_segments(names, [scans[t.key] for t in tasks], warnings)
        if points_dir is not None:
            by_name: dict[str, Path] = {}
            for f in files:
                if f.name in by_name and by_name[f.name] != f:
                    raise InputError(str(f), f"two segments share the file name {f.name} ({by_name[f.name]}); points are written per file name")
                by_name[f.name] = f
            source = ds.frames["source_file"]
            point_tasks = []
            for i, f in enumerate(files):
                rows = source == f.name
                frames = {k: ds.frames[k][rows] for k in ("frame_id", "source_file", "record_offset")}
                point_tasks.append(Task(f"points-{i:05d}", (frames, [f], Path(points_dir), verify_crc), int(rows.sum())))
            done = dict(run_engine.map(write_point_files, point_tasks))
            ds.frames["lidar_path"] = np.concatenate([done[t.key] for t in point_tasks])
    finally:
        if owned:
            run_engine.close()
    return ds


# ---- warm functions of the Waymo kernel groups: every kernel once, real argument types ------
def warm_measurements() -> None:
    """The per-frame measurements (matching, components, Hungarian): the longest chain."""
    from fpeval.metrics.waymo.measurements import frame_measurements

    one, zero = np.ones(1, np.int64), np.zeros(1, np.int64)
    off = np.array([0, 1])
    frame_measurements(0, 1, 1, 2, off, zero, one, np.zeros(1, bool), off, zero, one, off, zero, zero,
                       np.array([900_000]), np.ones(1, np.float32), workers=1)


def warm_pairs() -> None:
    """Candidate pairs, aligned 3D IoU, quantised weights, heading accuracy, the ordered sum."""
    from fpeval.metrics.waymo.algo import can_match_pairs
    from fpeval.metrics.waymo.config import load_config
    from fpeval.metrics.waymo.measurements import ordered_sum_ha

    box = np.array([[10.0, 0.0, 1.0, 4.0, 2.0, 1.5, 0.0]])
    cls, typ, off = np.zeros(1, np.int64), np.ones(1, np.int64), np.array([0, 1])
    can_match_pairs(box, cls, typ, off, box.copy(), cls, off, load_config(), 1)
    ordered_sum_ha(np.zeros((1, 2), np.float32), np.zeros((1, 1, 2), np.float32))


def _tiny(kind: str) -> Dataset:
    from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions

    spec = SceneSpec(frames=2, gt_per_frame=3, pred_per_frame=4, seed=1)
    gt = synthetic_ground_truth(spec)
    return gt if kind == "gt" else synthetic_predictions(gt, spec)


def warm_read() -> None:
    from fpeval.converters.waymo_objects import read_objects, write_objects

    with tempfile.TemporaryDirectory(prefix="fpeval-warmup-") as tmp:
        for kind in ("gt", "pred"):
            path = os.path.join(tmp, f"{kind}.bin")
            write_objects(_tiny(kind), path, engine="protobuf")  # the runtime: no encoder kernel
            read_objects([path], kind=kind)


def warm_write() -> None:
    from fpeval.converters.waymo_objects import write_objects

    with tempfile.TemporaryDirectory(prefix="fpeval-warmup-") as tmp:
        for kind in ("gt", "pred"):
            write_objects(_tiny(kind), os.path.join(tmp, f"{kind}.bin"))


def warm_tfrecord() -> None:
    from fpeval.converters.waymo_tfrecord import crc32c

    crc32c(b"fpeval")


def warm_points() -> None:
    from fpeval.converters.waymo_range_images import range_image_points

    image = np.ones((2, 3, 4), dtype=np.float32)
    pose = np.zeros((2, 3, 6))
    for pixel_pose in (None, pose):  # side lasers, and the TOP laser with its per-pixel pose
        range_image_points(image, np.eye(4), np.array([0.1, -0.1]), pixel_pose, None if pixel_pose is None else np.eye(4))
