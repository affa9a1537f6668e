"""What a user calls from Python: ``read``, ``score``, ``convert``, ``export``, ``infer``, ``diff``,
and the pictures: ``plot_curves``, ``view``, ``report``.

Every function takes paths, :class:`~fpeval.dataset.Dataset` objects or (for scoring) plain
dicts of NumPy arrays, validates them as the CLI does and raises
:class:`~fpeval.errors.FpevalError` (one readable message) for bad input. Nothing here prints;
long steps report through an optional ``progress`` object (``start(description, total, unit)``
and ``advance(n)``). The CLI is a thin layer over these functions.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fpeval import dataset
from fpeval.dataset import Dataset
from fpeval.errors import InputError
from fpeval.protocols import ScoreResult
from fpeval.protocols.base import Progress, Source

PathLike = str | os.PathLike[str]

__all__ = ["InferRun", "ScoreResult", "convert", "diff", "export", "infer", "infer_run", "plot_curves", "read", "report",
           "score", "view"]

#: The default score cutoff of the pictures: predictions below it are left out of a frame view.
DEFAULT_SCORE_MIN = 0.3


def _is_nuscenes_dataroot(path: Path) -> bool:
    return path.is_dir() and any((child / "sample.json").is_file() for child in path.iterdir() if child.is_dir())


def read(
    source: PathLike | Sequence[PathLike],
    kind: str | None = None,
    *,
    gt: Dataset | PathLike | None = None,
    version: str | None = None,
    split: str | None = None,
    allow_missing_samples: bool = False,
    classes: Sequence[str] | None = None,
    framework: str | None = None,
    warnings: list[str] | None = None,
    progress: Callable[[int], None] | None = None,
) -> Dataset:
    """Read any input fpeval reads into a validated :class:`Dataset`.

    * an fpeval ``.npz``;
    * Waymo: Objects ``.bin`` file(s), v1 ``.tfrecord`` segment(s) or folders of them, a v2
      parquet folder (``kind`` settles an ambiguous Objects file: ``"gt"`` or ``"pred"``);
    * a nuScenes dataroot (``version`` / ``split`` choose the tables and the split's samples;
      default: the one version it holds, else v1.0-trainval, and its evaluation split: val,
      mini_val or test);
    * a nuScenes results ``.json`` (needs ``gt``, the split's ground truth);
    * a Det3D / official FastPillars ``prediction.pkl`` or an OpenPCDet ``result.pkl`` (needs
      ``gt``; read without torch, plain pickle or ``torch.save``; ``framework`` ``"det3d"`` /
      ``"openpcdet"`` (any file name), else a ``.pkl`` / ``.pickle`` told apart by content;
      ``classes``: the model's class order, default the shipped model config's).

    ``warnings`` collects notes (e.g. dropped TYPE_UNKNOWN objects); ``progress(n)`` is called as
    units (files, records or MiB) are read.
    """
    paths = [Path(source)] if isinstance(source, (str, os.PathLike)) else [Path(p) for p in source]
    if not paths:
        raise InputError(None, "nothing to read: no path given")
    for p in paths:
        if not p.exists():
            raise InputError(str(p), "no such file or folder")
    first = paths[0]
    if len(paths) == 1 and first.is_file() and dataset.is_fpeval_file(first):
        ds = dataset.load(first)
        if kind is not None and ds.meta.kind != kind:
            raise InputError(str(first), f"holds kind '{ds.meta.kind}', expected '{kind}'", field="meta.kind")
        return ds
    if len(paths) == 1 and first.suffix.lower() == ".json":
        from fpeval.converters.nuscenes_results import read_results

        if gt is None:
            raise InputError(str(first), "a nuScenes results JSON is read against its ground truth: pass gt=")
        gt_ds = gt if isinstance(gt, Dataset) else dataset.load(gt)
        return read_results(first, gt_ds, allow_missing_samples=allow_missing_samples,
                            gt_path=None if isinstance(gt, Dataset) else str(gt))
    if len(paths) == 1 and first.is_file() and (framework is not None or first.suffix.lower() in (".pkl", ".pickle")):
        from fpeval.converters import prediction_pickles

        if gt is None:
            raise InputError(str(first), "a framework prediction pickle is read against its ground truth: pass gt=")
        gt_ds = gt if isinstance(gt, Dataset) else dataset.load(gt)
        return prediction_pickles.read(first, gt_ds, classes, None if isinstance(gt, Dataset) else str(gt), framework)
    if len(paths) == 1 and _is_nuscenes_dataroot(first):
        from fpeval.converters import nuscenes_tables

        version, split = nuscenes_tables.default_version_split(first, version, split)
        return nuscenes_tables.convert_tables(first, version, split, progress=progress)
    from fpeval.converters.waymo_sources import classify, read_sources

    return read_sources(classify(paths), kind=kind, progress=progress, warnings=warnings)


def score(
    preds: Source,
    gt: Source,
    protocol: str | None = None,
    *,
    classes: Sequence[str] | str | None = None,
    progress: Progress | None = None,
    **options: Any,
) -> ScoreResult:
    """Score ``preds`` against ``gt`` with the official metrics of their dataset.

    ``preds`` / ``gt``: paths (what ``fpeval score`` takes), :class:`Dataset` objects, or dicts
    of NumPy arrays: the members of an fpeval .npz (``meta`` included), or for predictions the
    per-box form of :mod:`fpeval.arrays` (``frame_id``, ``boxes``, ``score``, ``label``...).
    ``protocol`` forces ``"waymo"`` or ``"nuscenes"`` (default: recognised from the inputs).
    ``options`` are the protocol's own (the CLI's flags with underscores: ``breakdown="range"``,
    ``legacy_ap=True``, ``pr_out="pr.npz"``, ``details_out=...``, ``config=...``, ``workers=2``);
    an option of another protocol is a ``TypeError``. The result's ``metrics`` is the CLI's
    ``--json`` document.

    ``classes``: what the class numbers of a per-box dict's ``label`` mean, the model's class
    list (e.g. ``["VEHICLE", "PEDESTRIAN", "CYCLIST"]``) or a model config by name or YAML
    (``"waymo_fastpillars_6631"``: its class list); boxes are then mapped to the GT's classes by
    name. Without it (and without a ``classes`` key in the dict) numbers index the GT's own
    class list, and ``notes`` warns when predictions land on classes the metric does not
    report. ``label`` may also hold the names themselves.
    """
    from fpeval import protocols

    if classes is not None:
        from collections.abc import Mapping

        from fpeval import arrays

        if not isinstance(preds, Mapping) or arrays.is_members(preds):
            raise TypeError("classes= names what a per-box dict's 'label' numbers mean; these predictions carry "
                            "their class names")
        if isinstance(classes, (str, os.PathLike)):
            from fpeval.model.config import load_config

            classes = load_config(classes).class_names
        preds = {**preds, "classes": arrays.class_list(classes, "classes=")}
    return protocols.score(preds, gt, protocol, progress, **options)


def convert(source: PathLike | Sequence[PathLike], output: PathLike, kind: str | None = None,
            **read_options: Any) -> Dataset:
    """:func:`read` ``source`` and write it as an fpeval .npz (atomically); returns the dataset.
    ``output`` is checked before ``source`` is read (an unwritable folder fails at once)."""
    from fpeval.atomic import check_writable

    check_writable(output)
    ds = read(source, kind, **read_options)
    dataset.save(ds, output)
    return ds


def export(preds: Dataset | PathLike, output: PathLike, *, gt: Dataset | PathLike | None = None,
           max_shard_bytes: float = 1.5e9) -> list[Path]:
    """Write an fpeval dataset in its official format: a Waymo Objects ``.bin`` (sharded past
    ``max_shard_bytes``) or a nuScenes results JSON (``gt``: samples without boxes written as
    ``[]``). Returns the files written."""
    ds = preds if isinstance(preds, Dataset) else dataset.load(preds)
    name = ds.meta.source or "<predictions>" if isinstance(preds, Dataset) else str(preds)
    if ds.meta.dataset == "waymo":
        from fpeval.converters.waymo_objects import write_objects

        return list(write_objects(ds, Path(output), max_bytes=max_shard_bytes))
    if ds.meta.dataset == "nuscenes":
        from fpeval.converters import nuscenes_results

        gt_ds = gt if isinstance(gt, Dataset) or gt is None else dataset.load(gt)
        nuscenes_results.write_results(nuscenes_results.results_document(ds, gt_ds, name=name), output)
        return [Path(output)]
    raise InputError(name, f"no official format for dataset '{ds.meta.dataset}'", field="meta.dataset")


def infer(
    weights: PathLike,
    *,
    points: PathLike | Sequence[PathLike] | None = None,
    dataset_gt: Dataset | PathLike | None = None,
    dataroot: PathLike | None = None,
    config: str | None = None,
    backend: str = "numpy",
    conv_algo: str | None = None,
    nsweeps: int = 10,
    limit: int | None = None,
    shard: tuple[int, int] | None = None,
    on_frame: Callable[[int], None] | None = None,
    engine: Any = "local",
    point_columns: str | None = None,
    **engine_options: Any,
) -> Dataset:
    """Run FastPillars on point files (``points``) or on the frames of a converted split
    (``dataset_gt`` + ``dataroot``, as the official loader builds them); returns predictions.

    ``weights``: an official checkpoint (``.pth``, train or deploy form) or an exported
    model.npz; ``config``: a model YAML or shipped config name; ``backend``: a registered model
    backend (:mod:`fpeval.model.backends`); ``conv_algo``: the numpy backend's 3x3 conv
    algorithm, ``auto`` (the default: per layer), ``im2col`` or ``winograd``. ``shard=(k, n)`` runs the k-th
    (1-based) of n blocks of frames. ``point_columns``: what each column of the ``points``
    files is, e.g. ``"x,y,z,intensity,time"`` or ``"x,y,z,tanh(intensity),elongation,nlz"``
    (:mod:`fpeval.model.point_columns`; default: the official loaders' rules). ``engine``: ``"local"`` (this process), ``"dask"`` (a
    ``LocalCluster``, or ``scheduler="tcp://HOST:8786"``), a ``distributed.Client`` or an
    :class:`fpeval.engine.base.Engine`; ``engine_options`` are :func:`infer_run`'s
    (``scheduler``, ``workers``, ``chunk_frames``, ``workdir``, ``resume``, ``progress``).
    """
    return infer_run(weights, points=points, dataset_gt=dataset_gt, dataroot=dataroot, config=config, backend=backend,
                     conv_algo=conv_algo, nsweeps=nsweeps, limit=limit, shard=shard, on_frame=on_frame, engine=engine,
                     point_columns=point_columns, **engine_options).preds


@dataclass
class InferRun:
    """What :func:`infer_run` returns: the predictions, the loaded model's name, the local run's
    :class:`~fpeval.model.infer.RunStats` (``engine="local"`` without a work directory) or the
    chunked run's :class:`~fpeval.engine.run.RunSummary`."""

    preds: Dataset
    model: str
    stats: Any = None
    summary: Any = None


def infer_run(
    weights: PathLike,
    *,
    points: PathLike | Sequence[PathLike] | None = None,
    dataset_gt: Dataset | PathLike | None = None,
    dataroot: PathLike | None = None,
    config: str | None = None,
    backend: str = "numpy",
    conv_algo: str | None = None,
    nsweeps: int = 10,
    limit: int | None = None,
    shard: tuple[int, int] | None = None,
    on_frame: Callable[[int], None] | None = None,
    engine: Any = "local",
    scheduler: str | None = None,
    workers: int | None = None,
    chunk_frames: int | None = None,
    workdir: PathLike | None = None,
    resume: bool = False,
    progress: Callable[[Any], None] | None = None,
    source: str | None = None,
    connect_timeout: float | None = None,
    model: Any = None,
    point_columns: str | None = None,
) -> InferRun:
    """:func:`infer` with the run's statistics; the engine options:

    ``engine="local"`` without ``workdir`` / ``resume`` runs every frame in this process, in
    order (``on_frame(n)`` as frames finish). Otherwise frames run in chunks of ``chunk_frames``
    (default 8) on the engine, each finished chunk kept in ``workdir`` (default: a temporary
    folder, removed after the run) with a manifest of the run's inputs; ``resume=True`` runs
    only the chunks ``workdir`` lacks. ``progress(RunProgress)`` is called as chunks finish.
    A chunked run reads the split from its path on the workers (``dataset_gt`` must be a path
    there). The predictions equal the local run's, array for array, whatever the engine.
    ``model``: the backend already loaded from ``weights`` (with ``config`` / ``conv_algo``), to
    skip loading it again here.
    """
    from fpeval.model.infer import infer_dataset, infer_point_files, point_frame_ids, select_frames
    from fpeval.model.inputs import list_point_files

    if (points is None) == (dataset_gt is None):
        raise ValueError("give exactly one of points= or dataset_gt=")
    if dataset_gt is not None and dataroot is None:
        raise ValueError("dataset_gt= needs dataroot= (the folder its lidar paths are relative to)")
    if point_columns is not None:
        if points is None:
            raise ValueError("point_columns= describes the points= files; a split's frames are read as its loader does")
        from fpeval.model.point_columns import parse_point_columns

        point_columns = str(parse_point_columns(point_columns))  # a bad spec fails before the model loads
    net = model if model is not None else _load_model(Path(weights), config, backend, conv_algo)
    source = source or f"fpeval.infer --backend {backend} --weights {Path(weights).name} (model {net.cfg.name})"
    if points is not None:
        items = [points] if isinstance(points, (str, os.PathLike)) else list(points)
        all_files = list_point_files([Path(p) for p in items])
        rows = select_frames(len(all_files), limit, shard)
        files = [all_files[int(r)] for r in rows]
    else:
        gt = dataset_gt if isinstance(dataset_gt, Dataset) else dataset.load(dataset_gt)
        rows = select_frames(gt.num_frames, limit, shard)
        gt_name = gt.meta.source if isinstance(dataset_gt, Dataset) else str(dataset_gt)
    chunked = not (isinstance(engine, str) and engine == "local" and workdir is None and not resume)
    if not chunked:
        if points is not None:
            preds, _, stats = infer_point_files(net, files, on_frame, False, source, point_columns=point_columns)
        else:
            clouds = dataset_clouds(gt, Path(dataroot), net.cfg, nsweeps)
            preds, _, stats = infer_dataset(net, gt, Path(dataroot), rows, nsweeps, on_frame, False, source, gt_name, clouds)
        return InferRun(preds, net.cfg.name, stats=stats)

    from fpeval.engine.base import DEFAULT_CHUNK_FRAMES
    from fpeval.engine.infer_chunks import InferJob
    from fpeval.engine.run import run_inference
    from fpeval.engine.workdir import file_sha256

    job_args: dict[str, Any] = {"weights": str(Path(weights).resolve()), "weights_sha256": file_sha256(weights),
                                "backend": backend, "config": config, "source": source,
                                "backend_options": () if conv_algo is None else (("conv_algo", conv_algo),)}
    if points is not None:
        job = InferJob(mode="points", point_columns=point_columns, **job_args)
        frame_ids, run_files, run_rows = point_frame_ids(files), [str(Path(f).resolve()) for f in files], None
    else:
        if isinstance(dataset_gt, Dataset):
            raise ValueError("a chunked run reads the split on its workers: pass dataset_gt as a path")
        job = InferJob(mode="dataset", dataset_path=str(Path(dataset_gt).resolve()), dataset_sha256=file_sha256(dataset_gt),
                       dataset_name=gt_name, dataroot=str(Path(dataroot).resolve()), nsweeps=nsweeps, clouds=dataset_clouds,
                       **job_args)
        frame_ids, run_files, run_rows = [str(f) for f in gt.frame_id[rows]], None, [int(r) for r in rows]
    run_engine, owned = _engine(engine, scheduler, workers, connect_timeout)
    temp = None
    if workdir is None:
        import tempfile

        temp = tempfile.mkdtemp(prefix="fpeval-infer-")
        workdir = Path(temp) / "work"
    try:
        preds, summary = run_inference(job, run_engine, frame_ids, workdir, rows=run_rows, files=run_files,
                                       chunk_frames=chunk_frames or DEFAULT_CHUNK_FRAMES, resume=resume, on_progress=progress)
    finally:
        if owned:
            run_engine.close()
    if temp is not None:
        import shutil

        shutil.rmtree(temp, ignore_errors=True)
    return InferRun(preds, net.cfg.name, summary=summary)


def read_waymo_segments(
    paths: PathLike | Sequence[PathLike],
    *,
    engine: Any = "dask",
    scheduler: str | None = None,
    workers: int | None = None,
    verify_crc: bool = True,
    points_dir: PathLike | None = None,
    progress: Callable[[int], None] | None = None,
    warnings: list[str] | None = None,
) -> Dataset:
    """Waymo v1 ``.tfrecord`` segments (files or folders) read one task per segment on an
    engine (``"dask"``, ``"local"``, a ``distributed.Client`` or an fpeval Engine), joined in
    file order: the same Dataset as :func:`read` (``fpeval convert waymo`` without
    ``--engine``). ``points_dir``: each segment's task also writes its frames' points there
    (``<frame_id>.npy``) and ``lidar_path`` names them. ``progress(n)``: bytes of segments done.
    """
    from fpeval.converters import waymo_tfrecord
    from fpeval.converters.waymo_range_images import write_point_files
    from fpeval.engine.base import Task

    items = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    files = waymo_tfrecord.expand_sources(items)
    if not files:
        raise InputError(None, "no input files given")
    names = [str(f) for f in files]
    sizes = {f"segment-{i:05d}": f.stat().st_size if f.is_file() else 0 for i, f in enumerate(files)}
    run_engine, owned = _engine(engine, scheduler, workers, None)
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


def _engine(engine: Any, scheduler: str | None, workers: int | None, connect_timeout: float | None) -> tuple[Any, bool]:
    """``(engine, owned)``: the engine to run on, and whether this call must close it."""
    if isinstance(engine, str):
        if engine == "local":
            from fpeval.engine.local import LocalEngine

            return LocalEngine(), True
        if engine == "dask":
            from fpeval.engine.dask import CONNECT_TIMEOUT_S, DaskEngine

            return DaskEngine.connect(scheduler, workers, connect_timeout or CONNECT_TIMEOUT_S), True
        raise ValueError(f"unknown engine '{engine}' (known: local, dask)")
    if type(engine).__name__ == "Client" and type(engine).__module__.startswith("distributed"):
        from fpeval.engine.dask import DaskEngine

        return DaskEngine(engine), False
    if hasattr(engine, "map") and hasattr(engine, "status"):
        return engine, False
    raise TypeError(f"engine must be 'local', 'dask', a distributed.Client or an fpeval Engine, not {type(engine).__name__}")


def diff(reference: Any, candidate: Any, gt: Dataset | PathLike | None = None, tol: Any = None) -> Any:
    """How far ``candidate`` is from ``reference``: raw dumps (``infer --dump-raw``) tensor by
    tensor and box by box, or prediction files box by box and (with ``gt``) in the per-class
    metrics. ``tol``: a :class:`fpeval.deploy.diff.Tolerance` (default: ``fpeval diff``'s). Returns a
    :class:`fpeval.deploy.diff.DiffResult` (``tensors``, ``frames``, ``metrics``, ``within_tolerance``,
    ``worst_tensor``, ``worst_frame``, ``to_json()``)."""
    from fpeval.deploy import diff as diff_module

    return diff_module.diff(reference, candidate, gt=gt, tol=tol)


def dataset_clouds(gt: Dataset, dataroot: Path, cfg: Any, nsweeps: int = 10, verify_crc: bool = True):
    """The model inputs of a Waymo split converted from ``.tfrecord`` segments, or None.

    Frames with ``source_file`` / ``record_offset`` whose segment is under ``dataroot`` are read
    straight from it (seek to the record, decode only the lasers:
    :mod:`fpeval.converters.waymo_range_images`); otherwise the frame's ``lidar_path`` file
    under ``dataroot`` is read (e.g. the ``.npy`` files of ``fpeval convert waymo --points``).
    Points are in the vehicle frame. None for other splits (the model's own file loader).
    """
    if gt.meta.dataset != "waymo" or "record_offset" not in gt.frames:
        return None
    from fpeval.converters.waymo_range_images import segment_frame_points
    from fpeval.model.infer import CloudSource, dataset_cloud
    from fpeval.model.inputs import fit_columns

    def load(row: int):
        src, offset, fid = str(gt.frames["source_file"][row]), int(gt.frames["record_offset"][row]), str(gt.frame_id[row])
        segment = dataroot / src
        if src and offset >= 0 and segment.is_file():
            pts = segment_frame_points(segment, offset, fid, verify_crc).model_input()
            return fit_columns(pts, cfg.input.point_features, f"{segment}: frame {fid}")
        if str(gt.frames["lidar_path"][row]):
            return dataset_cloud(gt, row, dataroot, cfg, nsweeps)
        raise InputError(str(segment), f"frame {fid}: no such segment under the dataroot, and the frame has no lidar_path",
                         field="source_file", row=row)

    return CloudSource(load, "ego")


def _load_model(weights: Path, config: str | None, backend: str, conv_algo: str | None = None):
    from fpeval.model import backends

    if not weights.exists():
        raise InputError(str(weights), "no such weights file", field="weights")
    options = {} if conv_algo is None else {"conv_algo": conv_algo}
    if options and backend != "numpy":
        raise ValueError(f"conv_algo= is an option of the numpy backend, not of '{backend}'")
    if conv_algo is not None and conv_algo not in ("auto", "im2col", "winograd"):
        raise ValueError(f"conv_algo must be auto, im2col or winograd, got '{conv_algo}'")
    return backends.load(backend, weights, config, **options)


# ---- pictures ---------------------------------------------------------------------------------
def plot_curves(result: ScoreResult, directory: PathLike) -> list[Path]:
    """The curve pictures of a scored run as PNGs in ``directory`` (created); returns their paths.

    Waymo: ``waymo_pr.png`` (+ ``waymo_pr_range.png`` when scored with ``breakdown="range"``),
    drawn from the ``pr_out`` arrays; nuScenes: ``nuscenes_pr.png``, ``nuscenes_tp.png``,
    ``nuscenes_summary.png``, drawn from the ``details_out`` curves. Needs ``fpeval[plot]``.
    """
    from fpeval.plots.curves import plot_result

    return [f.path for f in plot_result(result, directory)]


def _gt_side(gt: Dataset | PathLike) -> tuple[Dataset, str]:
    if isinstance(gt, Dataset):
        dataset.validate(gt, gt.meta.source or "<ground truth>")
        return gt, gt.meta.source or "<ground truth>"
    ds = read(gt, kind="gt")
    return ds, str(gt)


def _protocol_of(gt: Dataset, preds: Any, protocol: str | None):
    from fpeval import protocols

    if preds is not None:
        return protocols.detect(preds, gt, protocol)
    if protocol is not None:
        return protocols.get(protocol)
    for name in protocols.names():
        if gt.meta.dataset in protocols.get(name).datasets:
            return protocols.get(name)
    raise InputError(gt.meta.source or None, f"no scoring protocol for dataset '{gt.meta.dataset}'", field="meta.dataset")


def _empty_predictions(gt: Dataset) -> Dataset:
    """Every GT frame, no box: a frame view without predictions marks what the metric evaluates."""
    meta = dataset.Meta(kind="pred", dataset=gt.meta.dataset, box_frame=gt.meta.box_frame, class_names=gt.meta.class_names,
                        attribute_names=gt.meta.attribute_names, source="<no predictions>")
    frames = {k: gt.frames[k] for k in ("frame_id", "timestamp_us", "ego_pose", "lidar_to_ego")}
    return dataset.make_dataset(meta, frames=frames, boxes={"center": np.zeros((0, 3)), "size": np.ones((0, 3)),
                                                            "yaw": np.zeros(0), "label": np.zeros(0, np.int16),
                                                            "score": np.zeros(0)},
                                frame_offsets=np.zeros(gt.num_frames + 1, dtype=np.int64))


def frame_points(gt: Dataset, row: int, *, points: PathLike | None = None, dataroot: PathLike | None = None,
                 verify_crc: bool = True) -> np.ndarray | None:
    """(N, C) float32 LiDAR points of frame ``row`` in its ego (vehicle) frame, or None.

    ``points``: a point file (``.bin`` nuScenes layout, ``.npy``, Det3D ``.pkl``) in the frame the
    dataset's point files are in (Waymo: vehicle; nuScenes: the key frame's LIDAR_TOP, moved by
    ``lidar_to_ego``). ``dataroot``: a Waymo frame converted from a ``.tfrecord`` is decoded from
    its segment there (as ``infer --dataset`` does); otherwise the frame's ``lidar_path`` file.
    """
    from fpeval.model.inputs import read_point_file, transform_points

    in_ego = gt.meta.dataset == "waymo"  # Det3D's and fpeval's Waymo points are in the vehicle frame
    fid = str(gt.frame_id[row])
    if points is not None:
        pts = read_point_file(points)
    elif dataroot is not None:
        root = Path(dataroot)
        src = str(gt.frames["source_file"][row]) if "source_file" in gt.frames else ""
        offset = int(gt.frames["record_offset"][row]) if "record_offset" in gt.frames else -1
        if src and offset >= 0 and (root / src).is_file():
            from fpeval.converters.waymo_range_images import segment_frame_points

            return segment_frame_points(root / src, offset, fid, verify_crc).model_input()
        lidar = str(gt.frames["lidar_path"][row])
        if not lidar:
            raise InputError(str(root), f"frame {fid}: no segment under the dataroot and no lidar_path", field="lidar_path", row=row)
        pts = read_point_file(root / lidar)
    else:
        return None
    return pts if in_ego else transform_points(pts, gt.frames["lidar_to_ego"][row])


def _points_or_missing(gt: Dataset, row: int, points: PathLike | None, dataroot: PathLike | None,
                       next_to: str | None) -> tuple[np.ndarray | None, str | None]:
    """:func:`frame_points`, or ``(None, what is missing)`` when the frame's point source is not
    where it would be (``next_to``: the GT file the dataroot was taken from, not given)."""
    fid = str(gt.frame_id[row])
    src = str(gt.frames["source_file"][row]) if "source_file" in gt.frames else ""
    lidar = str(gt.frames["lidar_path"][row]) if "lidar_path" in gt.frames else ""
    if points is None and dataroot is None:
        if src or lidar:
            return None, f"points: give --dataroot, the folder of {src or lidar}"
        return None, "points: the file names no point file (give --points)"
    if points is None:
        root = Path(dataroot)
        has_segment = src and "record_offset" in gt.frames and (root / src).is_file()
        if not has_segment and not (lidar and (root / lidar).is_file()):
            where = f"next to {next_to}" if next_to is not None else f"under {root}"
            what = src or lidar
            if not what:
                return None, f"points: frame {fid} names no segment or point file"
            return None, f"points: {what} is not {where}" + ("; give --dataroot, the folder of the segments"
                                                             if next_to is not None else "")
    return frame_points(gt, row, points=points, dataroot=dataroot), None


def _empty_ground_truth(pred: Dataset) -> Dataset:
    """The predictions' frames without a box, as a ground truth: predictions drawn alone."""
    meta = dataset.Meta(kind="gt", dataset=pred.meta.dataset, box_frame=pred.meta.box_frame,
                        class_names=pred.meta.class_names, attribute_names=pred.meta.attribute_names,
                        source="<no ground truth>")
    frames = {k: v for k, v in pred.frames.items()}
    return dataset.make_dataset(meta, frames=frames, boxes={"center": np.zeros((0, 3)), "size": np.ones((0, 3)),
                                                            "yaw": np.zeros(0), "label": np.zeros(0, np.int16)},
                                frame_offsets=np.zeros(pred.num_frames + 1, dtype=np.int64))


def _view_predictions(pred: Dataset, name: str, output: PathLike, frame: str | int | None, frames: int | None,
                      points: PathLike | None, dataroot: PathLike | None, score_min: float,
                      extent_m: float | None) -> dict[str, Any]:
    """Predictions alone (e.g. ``infer --points`` output): boxes and points, no matching."""
    from fpeval.plots.bev import frame_scene, render_frame
    from fpeval.protocols.base import FrameMatch, frame_rows

    if frames is not None:
        raise InputError(name, "a contact sheet ranks frames by FN + FP, which needs a ground truth: draw one frame "
                               "with --frame", field="frames")
    empty = _empty_ground_truth(pred)
    fid = _frame_of(pred, pred, frame, name)
    row = pred.frame_index()[fid]
    lidar = str(pred.frames["lidar_path"][row]) if "lidar_path" in pred.frames else ""
    if points is None and dataroot is None and lidar and Path(lidar).is_file():
        dataroot = "."  # infer --points names each frame's file as it was given
    pts, missing_points = _points_or_missing(empty, row, points, dataroot, None)
    rows = frame_rows(pred, fid)
    status = np.where(pred.score[rows] >= score_min, "pred", "below")
    none = np.zeros(0, np.int64)
    match = FrameMatch(fid, float(score_min), "", none, np.zeros(0, "<U7"), none, none, rows, status,
                       np.full(len(rows), -1, np.int64))
    missing = ["ground truth: none given (no TP / FP / FN)"] + ([missing_points] if missing_points else [])
    scene = frame_scene(empty, pred, match, pred.meta.dataset, pts, missing=missing, with_gt=False)
    render_frame(scene, output, extent_m)
    return {"output": str(output), "protocol": None, "score_min": float(score_min), "predictions": True,
            "ground_truth": False, "missing": missing,
            "frames": [{"frame_id": fid, "index": row, "tp": 0, "fp": 0, "fn": 0, "gt": 0, "pred": int(len(rows)),
                        "shown": int((status == "pred").sum()), "points": None if pts is None else int(len(pts))}]}


def _frame_of(gt: Dataset, pred: Dataset, frame: str | int, gt_name: str) -> str:
    ids = gt.frame_id.tolist()
    text = str(frame)
    if text in ids or text in pred.frame_id.tolist():
        return text
    try:
        index = int(text)
    except ValueError:
        index = None
    if index is not None and -len(ids) <= index < len(ids):
        return ids[index]
    raise InputError(gt_name, f"no frame '{text}' ({len(ids)} frames: give a frame id or an index 0..{len(ids) - 1})",
                     field="frame")


def view(gt: Dataset | PathLike, preds: Source | None = None, *, output: PathLike, frame: str | int | None = None,
         frames: int | None = None, points: PathLike | None = None, dataroot: PathLike | None = None,
         score_min: float = DEFAULT_SCORE_MIN, protocol: str | None = None, extent_m: float | None = None,
         **options: Any) -> dict[str, Any]:
    """A bird's-eye view of one frame (``frame``: id or index) or a contact sheet of the
    ``frames`` worst frames (most FN + FP at ``score_min``) as a PNG at ``output``.

    Boxes are marked TP / FP / FN by the protocol's own matching at ``score_min`` (Waymo: IoU
    with the difficulty rule, ``difficulty_rule=`` / ``config=``; nuScenes: centre distance at
    the TP threshold). ``points`` / ``dataroot``: see :func:`frame_points` (a sheet takes only
    ``dataroot``; a ``.tfrecord`` GT brings its own points). Returns the ``fpeval view --json``
    document. Needs ``fpeval[plot]``.
    """
    from fpeval.plots.bev import frame_scene, render_frame, render_sheet

    if (frame is None) == (frames is None):
        raise ValueError("give exactly one of frame= or frames=")
    if points is not None and frames is not None:
        raise ValueError("points= is one frame's file: a contact sheet (frames=) takes dataroot=")
    if preds is None:  # the one file given may be predictions: drawn alone
        alone = gt if isinstance(gt, Dataset) and gt.meta.kind == "pred" else None
        if isinstance(gt, (str, os.PathLike)) and Path(gt).is_file() and dataset.is_fpeval_file(gt):
            loaded = dataset.load(gt)
            alone = loaded if loaded.meta.kind == "pred" else None
        if alone is not None:
            name = str(gt) if not isinstance(gt, Dataset) else (gt.meta.source or "<predictions>")
            return _view_predictions(alone, name, output, frame, frames, points, dataroot, score_min, extent_m)
    gt_ds, gt_name = _gt_side(gt)
    next_to = None
    if points is None and dataroot is None and isinstance(gt, (str, os.PathLike)) and "record_offset" in gt_ds.frames:
        given = Path(gt)
        dataroot = given if given.is_dir() else given.parent  # the segments themselves hold the points
        next_to = str(gt)
    proto = _protocol_of(gt_ds, preds, protocol)
    opts = proto.resolve_options(options)
    gt_ds = proto.load_gt(gt_ds, opts)
    pred_ds = _empty_predictions(gt_ds) if preds is None else proto.load_pred(preds, gt_ds, opts)
    if frames is not None:
        errors = proto.frame_errors(pred_ds, gt_ds, score_min, opts)
        order = np.lexsort((np.arange(len(errors["frame_id"])), -(errors["fn"] + errors["fp"])))
        chosen = [str(errors["frame_id"][i]) for i in order[:max(1, int(frames))]]
    else:
        chosen = [_frame_of(gt_ds, pred_ds, frame, gt_name)]
    matches = proto.match_frames(pred_ds, gt_ds, chosen, score_min, opts)
    index = gt_ds.frame_index()
    scenes = []
    for m in matches:
        if preds is None:
            m.gt_status = np.where(m.gt_status == "fn", "gt", m.gt_status)
        pts, missing = None, None
        if m.frame_id in index:
            pts, missing = _points_or_missing(gt_ds, index[m.frame_id], points, dataroot, next_to)
        scenes.append(frame_scene(gt_ds, None if preds is None else pred_ds, m, proto.name, pts,
                                  missing=[missing] if missing else []))
    if frames is None:
        render_frame(scenes[0], output, extent_m)
    else:
        render_sheet(scenes, output, f"{proto.name}: the {len(scenes)} frames with the most FN + FP at score >= {score_min:g}")
    rows = []
    for m, sc in zip(matches, scenes, strict=True):
        rows.append({"frame_id": m.frame_id, "index": index.get(m.frame_id, -1), **sc.counts,
                     "gt": int(len(m.gt_rows)), "pred": int(len(m.pred_rows)),
                     "points": None if sc.points is None else int(len(sc.points)), "missing": list(sc.missing)})
    return {"output": str(output), "protocol": proto.name, "score_min": float(score_min),
            "predictions": preds is not None, "ground_truth": True, "frames": rows}


def report(preds: Source, gt: Dataset | PathLike, output: PathLike, *, frames: int = 6,
           score_min: float = DEFAULT_SCORE_MIN, dataroot: PathLike | None = None, protocol: str | None = None,
           pictures_dir: PathLike | None = None, **options: Any) -> dict[str, Any]:
    """One self-contained HTML file at ``output``: the metric tables, the curve pictures, the
    ``frames`` worst frames (most FN + FP at ``score_min``) as a table and a contact sheet, all
    images embedded. ``options``: the protocol's scoring options (Waymo defaults to
    ``breakdown="range"`` here). ``pictures_dir``: also keep the PNGs there (else they are drawn
    in a temporary folder). Returns the ``fpeval report --json`` document.
    """
    import tempfile

    from fpeval.plots.bev import frame_scene, render_sheet
    from fpeval.plots.curves import plot_result
    from fpeval.plots.report import write_report

    gt_ds, gt_name = _gt_side(gt)
    if dataroot is None and isinstance(gt, (str, os.PathLike)) and "record_offset" in gt_ds.frames:
        dataroot = Path(gt) if Path(gt).is_dir() else Path(gt).parent
    proto = _protocol_of(gt_ds, preds, protocol)
    if proto.name == "waymo":
        options.setdefault("breakdown", "range")
    opts = proto.resolve_options(options)
    gt_ds = proto.load_gt(gt_ds, opts)
    pred_ds = proto.load_pred(preds, gt_ds, opts)
    result = proto.evaluate(pred_ds, gt_ds, opts, (str(preds) if isinstance(preds, (str, os.PathLike)) else "<predictions>", gt_name))
    tables = proto.report(result)
    errors = proto.frame_errors(pred_ds, gt_ds, score_min, opts)
    order = np.lexsort((np.arange(len(errors["frame_id"])), -(errors["fn"] + errors["fp"])))[:max(0, int(frames))]
    worst = [{"frame_id": str(errors["frame_id"][i]), "tp": int(errors["tp"][i]), "fp": int(errors["fp"][i]),
              "fn": int(errors["fn"][i])} for i in order]
    with tempfile.TemporaryDirectory(prefix="fpeval-report-") as scratch:
        tmp = scratch if pictures_dir is None else str(pictures_dir)
        pictures = plot_result(result, tmp)
        if worst:
            index = gt_ds.frame_index()
            matches = proto.match_frames(pred_ds, gt_ds, [w["frame_id"] for w in worst], score_min, opts)
            scenes = [frame_scene(gt_ds, pred_ds, m, proto.name,
                                  frame_points(gt_ds, index[m.frame_id], dataroot=dataroot) if m.frame_id in index else None)
                      for m in matches]
            pictures.append(render_sheet(scenes, Path(tmp) / "worst_frames.png",
                                         f"the {len(scenes)} frames with the most FN + FP at score >= {score_min:g}"))
        write_report(output, title=f"fpeval report: {proto.title}",
                     facts=[("predictions", str(preds) if isinstance(preds, (str, os.PathLike)) else "<in memory>"),
                            ("ground truth", gt_name), ("protocol", proto.name),
                            ("options", ", ".join(f"{k}={v}" for k, v in result.options.items()
                                                  if v not in (None, False, 0)) or "the protocol's defaults"),
                            *[("note", n) for n in result.notes]],
                     tables=tables, pictures=pictures, worst=worst, score_min=score_min)
    return {"output": str(output), "protocol": proto.name, "images": len(pictures), "tables": len(tables),
            "pictures": [] if pictures_dir is None else [{"path": str(p.path), "title": p.title} for p in pictures],
            "worst_frames": worst, "metrics": result.to_json()}
