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
from pathlib import Path
from typing import Any

import numpy as np

from fpeval import dataset
from fpeval.dataset import Dataset
from fpeval.engine.inference import InferRun
from fpeval.errors import InputError
from fpeval.protocols import ScoreResult
from fpeval.protocols.base import BoxStatus, Progress, Source

PathLike = str | os.PathLike[str]

__all__ = ["Evaluator", "InferRun", "ScoreResult", "convert", "diff", "export", "infer", "infer_run", "plot_curves", "read", "report",
           "score", "track", "view"]

#: The default score cutoff of the pictures: predictions below it are left out of a frame view.
DEFAULT_SCORE_MIN = 0.3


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
    infos: PathLike | None = None,
    box_convention: str | None = None,
    **options: Any,
) -> Dataset:
    """Read any input fpeval reads into a validated :class:`Dataset`.

    What the input is comes from its content (:func:`fpeval.protocols.sniff.sniff`, the suffix
    is not trusted), and the protocol owning that kind reads it:

    * an fpeval ``.npz``;
    * Waymo: Objects ``.bin`` file(s), v1 ``.tfrecord`` segment(s) or folders of them, a v2
      parquet folder (``kind`` settles an ambiguous Objects file: ``"gt"`` or ``"pred"``);
    * a nuScenes dataroot (``version`` / ``split`` choose the tables and the split's samples;
      default: the one version it holds, else v1.0-trainval, and its evaluation split: val,
      mini_val or test);
    * a nuScenes results ``.json`` (needs ``gt``, the split's ground truth);
    * a Det3D / official FastPillars ``prediction.pkl`` or an OpenPCDet ``result.pkl`` (needs
      ``gt``; read without torch, plain pickle or ``torch.save``; ``framework`` ``"det3d"`` /
      ``"openpcdet"`` (any file name), else told apart by content; ``classes``: the model's
      class order, default the shipped model config's);
    * an mmdetection3d ``results.pkl`` (0.x / 1.x; needs ``gt``; ``infos``: the info pickle the
      test ran on, ``box_convention`` ``"0.x"`` / ``"1.x"`` of a 0.x-layout file);
    * an info pickle (Det3D nuScenes infos, mmdetection3d v1 / v2 nuScenes infos, v2 Waymo
      infos): the ground truth / inference split it describes (``box_convention`` of v1
      ``gt_boxes``); ``gt`` may be one too;
    * any kind a registered protocol declares (``options``: its ``read_options``).

    ``warnings`` collects notes (e.g. dropped TYPE_UNKNOWN objects); ``progress(n)`` is called as
    units (files, records or MiB) are read.
    """
    from fpeval import protocols
    from fpeval.protocols.sniff import sniff_all

    paths = [Path(source)] if isinstance(source, (str, os.PathLike)) else [Path(p) for p in source]
    if not paths:
        raise InputError(None, "nothing to read: no path given")
    for p in paths:
        if not p.exists():
            raise InputError(str(p), "no such file or folder")
    first = paths[0]
    found = None if len(paths) == 1 and first.is_file() and framework is not None else sniff_all(paths)
    if found is not None and found.kind == "checkpoint" and gt is not None:
        found = None  # a pickle the sniffer could not read as predictions: the reader says why
    if found is not None and found.kind == "dataset":
        if len(paths) > 1:
            raise InputError(str(paths[1]), "one fpeval .npz at a time (fpeval merge joins several)")
        ds = dataset.load(first)
        if kind is not None and ds.meta.kind != kind:
            raise InputError(str(first), f"holds kind '{ds.meta.kind}', expected '{kind}'", field="meta.kind")
        return ds
    if found is not None and found.kind == "info_pickle":
        from fpeval.converters.framework_infos import info_dataset

        return info_dataset(first, box_convention)
    description = "a framework prediction pickle" if found is None or found.protocol is None else found.description
    if found is not None and found.protocol is None and found.kind != "prediction_pickle":
        raise InputError(str(first), f"is a {found.description}: not a dataset (fpeval reads fpeval .npz, "
                                     "a protocol's own files and framework prediction pickles)")
    gt_ds = None
    if found is None or found.needs_gt:
        if gt is None:
            raise InputError(str(first), f"{description} is read against its ground truth: pass gt=")
        from fpeval.converters.framework_infos import load_split

        gt_ds = load_split(gt)  # a Dataset, an fpeval .npz or an info pickle
    gt_path = None if gt is None or isinstance(gt, Dataset) else str(gt)
    if found is None or found.kind == "prediction_pickle":
        from fpeval.converters import prediction_pickles

        return prediction_pickles.read(first, gt_ds, classes, gt_path, framework, infos=infos, box_convention=box_convention)
    proto = protocols.get(found.protocol)
    named = {"version": version, "split": split, "allow_missing_samples": allow_missing_samples}
    named = {k: v for k, v in named.items() if v is not None}  # None: the protocol's own default
    accepted = {o.name for o in proto.read_options}
    unknown = sorted(set(options) - accepted)
    if unknown:
        raise TypeError(f"read option '{unknown[0]}' does not apply to {found.description} "
                        f"(its options: {', '.join(sorted(accepted)) or 'none'})")
    opts = {k: v for k, v in named.items() if k in accepted} | options
    return proto.read(paths, found.kind, role=kind, gt=gt_ds, gt_path=gt_path, progress=progress, warnings=warnings,
                      **opts)


def score(
    preds: Source,
    gt: Source,
    protocol: str | None = None,
    *,
    classes: Sequence[str] | str | None = None,
    progress: Progress | None = None,
    task: str | None = None,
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
    ``--json`` document. ``task``: ``"detection"`` or ``"tracking"`` for a file that can be
    both (default: predictions with track ids are scored as tracking).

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
    return protocols.score(preds, gt, protocol, progress, task=task, **options)


class Evaluator:
    """Scores predictions that arrive in batches of frames (a training loop's validation)::

        ev = fpeval.Evaluator("gt.npz")            # or a Dataset; protocol / options as for score
        for batch in loader:
            ev.update(model_predictions(batch))    # a predictions Dataset, per-box arrays, or a file
        result = ev.compute()                      # the ScoreResult fpeval.score gives

    ``compute()`` gives the numbers :func:`score` gives on the concatenation of every batch (in
    update order; a frame may come once). Memory: the ground truth plus what the protocol's
    accumulator keeps (:meth:`~fpeval.protocols.base.ScoringProtocol.accumulator`; by default
    the columns its metric reads of each batch). Every protocol goes through the same interface.
    ``protocol`` forces one (default: the ground truth's); ``options`` are :func:`score`'s
    (output options are written by ``compute``).
    """

    def __init__(self, gt: Source, protocol: str | None = None, **options: Any) -> None:
        from fpeval import protocols

        self.protocol = protocols.get(protocol) if protocol is not None else protocols.for_ground_truth(gt)
        try:
            self.options = self.protocol.resolve_options(options)
        except ValueError as exc:
            raise TypeError(str(exc)) from None
        self.gt = self.protocol.load_gt(gt, self.options)
        self._accumulator = self.protocol.accumulator(self.gt, self.options)
        self._frames: set[str] = set()
        self._empty: Dataset | None = None  # per-box batches: where the frames no batch names come from

    def update(self, preds: Source, frames: Sequence[str] = ()) -> None:
        """Add a batch of predicted frames (validated as :func:`score` validates them).

        Per-box arrays (the dict form of :mod:`fpeval.arrays`) cover the frames their
        ``frame_id`` names, and ``frames`` (frames of the batch without boxes); the GT frames
        no batch covered are added without boxes at :meth:`compute`, as :func:`score` does."""
        from collections.abc import Mapping

        from fpeval import arrays

        ds = self.protocol.load_pred(preds, self.gt, self.options)
        if isinstance(preds, Mapping) and not arrays.is_members(preds):
            named = set(np.asarray(preds["frame_id"]).astype(str).tolist()) | {str(f) for f in frames}
            covered = np.isin(ds.frame_id, sorted(named))
            if self._empty is None:
                self._empty = _frames_of(ds, ~covered)
            ds = _frames_of(ds, covered)
        ids = set(ds.frame_id.tolist())
        again = sorted(ids & self._frames)
        if again:
            raise InputError(ds.meta.source or "<predictions>", f"frame '{again[0]}' was given in an earlier update()",
                             field="frame_id")
        self._frames |= ids
        self._accumulator.update(ds)

    def compute(self, progress: Progress | None = None) -> ScoreResult:
        """The score of every batch so far (more updates may follow, of other frames)."""
        if self._empty is not None:
            rest = np.isin(self._empty.frame_id, sorted(self._frames), invert=True)
            if rest.any():
                self.update(_frames_of(self._empty, rest))
        result = self._accumulator.compute(progress)
        self.protocol.write_outputs(result, self.options)
        return result


def _frames_of(ds: Dataset, keep: np.ndarray) -> Dataset:
    """The frames of ``ds`` where ``keep`` ((F,) bool) holds, with their boxes (no sweeps / racks)."""
    from dataclasses import replace

    rows = ds.box_frame_index()
    boxes = {k: v[keep[rows]] for k, v in ds.boxes.items()}
    counts = np.diff(ds.frame_offsets)[keep]
    empty = np.zeros(int(keep.sum()) + 1, dtype=np.int64)
    return replace(ds, frames={k: v[keep] for k, v in ds.frames.items()}, boxes=boxes,
                   frame_offsets=dataset.offsets_from_counts(counts), sweeps={k: v[:0] for k, v in ds.sweeps.items()},
                   sweep_offsets=empty, racks={k: v[:0] for k, v in ds.racks.items()}, rack_offsets=empty.copy())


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
           **options: Any) -> list[Path]:
    """Write an fpeval dataset in its official format, as its protocol does: e.g. a Waymo
    Objects ``.bin`` (sharded past ``max_shard_bytes``) or a nuScenes results JSON (``gt``:
    samples without boxes written as ``[]``). ``options``: the protocol's ``export_options``.
    Returns the files written."""
    from fpeval import protocols
    from fpeval.protocols.base import resolve

    ds = preds if isinstance(preds, Dataset) else dataset.load(preds)
    name = ds.meta.source or "<predictions>" if isinstance(preds, Dataset) else str(preds)
    proto = protocols.for_dataset(ds.meta.dataset, name)
    try:
        opts = resolve(proto.export_options, options, proto.name)
    except ValueError as exc:
        raise TypeError(str(exc)) from None
    gt_ds = gt if isinstance(gt, Dataset) or gt is None else dataset.load(gt)
    return proto.export(ds, Path(output), gt=gt_ds, name=name, **opts)


def track(
    preds: Dataset | PathLike,
    *,
    gt: Dataset | PathLike | None = None,
    output: PathLike | None = None,
    notes: list[str] | None = None,
    **options: Any,
) -> Dataset:
    """Give every prediction a ``track_id`` with the official tracker of its dataset.

    ``preds``: a predictions :class:`Dataset` or anything :func:`read` reads (an fpeval .npz, a
    Waymo Objects .bin, a nuScenes results .json, a Det3D ``prediction.pkl``; the last two need
    ``gt``). ``gt``: the split's ground truth: each frame's scene and timestamp when the
    predictions lack them, Waymo vehicle poses. ``options`` are the tracker's (nuScenes:
    ``hungarian=False``, ``max_age=3``; Waymo: ``max_age=3``, ``score_thresh=0.75``,
    ``max_dist={"VEHICLE": 0.8, ...}``); one it does not take is a ``TypeError``. ``output``: also
    write the tracks (.npz, or the dataset's official format by its suffix, e.g. a Waymo .bin),
    atomically. ``notes`` collects remarks (e.g. frames the official tracker would crash on).
    Returns the tracks dataset.
    """
    from fpeval import tracking

    gt_ds = None
    if gt is not None:
        gt_ds = gt if isinstance(gt, Dataset) else read(gt, kind="gt")
    if isinstance(preds, Dataset):
        ds, name = preds, preds.meta.source or "<predictions>"
    else:
        ds, name = read(preds, kind="pred", gt=gt_ds), str(preds)
    run = tracking.TrackingRun()
    out = tracking.run(ds, source=name, gt=gt_ds, run=run, **options)
    if notes is not None:
        notes.extend(run.notes)
    if output is not None:
        if Path(output).suffix.lower() == ".npz":
            dataset.save(out, output)
        else:
            export(out, output)
    return out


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
    ``dataset_gt``: a Dataset, an fpeval .npz or an info pickle (Det3D / mmdetection3d nuScenes
    infos: the split the official ``dist_test.py`` runs from; a chunked run needs the .npz).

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
    dump_raw: bool = False,
    dataset_name: str | None = None,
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
    skip loading it again here. ``dump_raw=True`` (a local run): ``InferRun.raw`` holds the first
    frame's raw tensors and final det3d boxes (``fpeval infer --dump-raw``). ``dataset_name``:
    how messages name ``dataset_gt`` (default: its path, or its ``meta.source``).
    ``point_columns``: what each column of the ``points`` files is (:func:`infer`).

    The split's protocol says where its frame inputs come from
    (:meth:`~fpeval.protocols.base.ScoringProtocol.model_inputs`) and finishes the predictions
    (:meth:`~fpeval.protocols.base.ScoringProtocol.finish_predictions`); the engine runs them
    (:mod:`fpeval.engine.inference`).
    """
    from fpeval.engine.inference import run_inference

    proto = gt_ds = None
    info = dataset_gt is not None and not isinstance(dataset_gt, Dataset) and Path(dataset_gt).suffix.lower() in (".pkl", ".pickle")
    if dataset_gt is not None:
        if info:  # a Det3D / mmdetection3d info pickle: the split the official dist_test.py runs from
            from fpeval.converters.framework_infos import load_split

            if not (isinstance(engine, str) and engine == "local" and workdir is None and not resume):
                raise InputError(str(dataset_gt), "a chunked run reads the split from an fpeval .npz on its workers: "
                                                  "convert the info pickle first (fpeval convert infos INFOS.pkl -o split.npz)")
            gt_ds = load_split(dataset_gt)
            dataset_name = dataset_name or str(dataset_gt)
        else:
            gt_ds = dataset_gt if isinstance(dataset_gt, Dataset) else dataset.load(dataset_gt)
        proto = _protocol_of_dataset(gt_ds)
    run = run_inference(weights, points=points, dataset_gt=gt_ds if isinstance(dataset_gt, Dataset) or info else dataset_gt,
                        dataroot=dataroot, config=config, backend=backend, conv_algo=conv_algo, nsweeps=nsweeps, limit=limit,
                        shard=shard, on_frame=on_frame, engine=engine, scheduler=scheduler, workers=workers,
                        chunk_frames=chunk_frames, workdir=workdir, resume=resume, progress=progress, source=source,
                        connect_timeout=connect_timeout, model=model, dump_raw=dump_raw, dataset_name=dataset_name,
                        clouds=None if proto is None else proto.model_inputs, point_columns=point_columns)
    if proto is not None:
        run.preds = proto.finish_predictions(run.preds, gt_ds)
    return run


def _protocol_of_dataset(ds: Dataset) -> Any:
    """The protocol of ``ds``'s ``meta.dataset``, or None for ``custom`` data."""
    from fpeval import protocols

    if ds.meta.dataset == dataset.CUSTOM.name:
        return None
    return protocols.for_dataset(ds.meta.dataset, ds.meta.source or None)


def read_waymo_segments(paths: PathLike | Sequence[PathLike], **options: Any) -> Dataset:
    """Waymo v1 ``.tfrecord`` segments read one task per segment on an engine: see
    :func:`fpeval.protocols.waymo_io.read_segments` (``engine``, ``scheduler``, ``workers``,
    ``verify_crc``, ``points_dir``, ``progress``, ``warnings``)."""
    from fpeval.protocols.waymo_io import read_segments

    return read_segments(paths, **options)


def diff(reference: Any, candidate: Any, gt: Dataset | PathLike | None = None, tol: Any = None) -> Any:
    """How far ``candidate`` is from ``reference``: raw dumps (``infer --dump-raw``) tensor by
    tensor and box by box, or prediction files box by box and (with ``gt``) in the per-class
    metrics. ``tol``: a :class:`fpeval.deploy.diff.Tolerance` (default: ``fpeval diff``'s). Returns a
    :class:`fpeval.deploy.diff.DiffResult` (``tensors``, ``frames``, ``metrics``, ``within_tolerance``,
    ``worst_tensor``, ``worst_frame``, ``to_json()``)."""
    from fpeval.deploy import diff as diff_module

    return diff_module.diff(reference, candidate, gt=gt, tol=tol)


def dataset_clouds(gt: Dataset, dataroot: Path, cfg: Any, nsweeps: int = 10) -> Any:
    """Where inference on ``gt``'s frames reads its inputs, as its protocol says
    (:meth:`~fpeval.protocols.base.ScoringProtocol.model_inputs`; None: the ``lidar_path`` files)."""
    proto = _protocol_of_dataset(gt)
    return None if proto is None else proto.model_inputs(gt, Path(dataroot), cfg, nsweeps)


# ---- pictures ---------------------------------------------------------------------------------
def plot_curves(result: ScoreResult, directory: PathLike) -> list[Path]:
    """The curve pictures of a scored run as PNGs in ``directory`` (created); returns their paths.

    The protocol draws them (its ``pictures``): Waymo ``waymo_pr.png`` (+ ``waymo_pr_range.png``
    when scored with ``breakdown="range"``), drawn from the ``pr_out`` arrays; nuScenes
    ``nuscenes_pr.png``, ``nuscenes_tp.png``, ``nuscenes_summary.png``, drawn from the
    ``details_out`` curves. Needs ``fpeval[plot]``.
    """
    from fpeval import protocols
    from fpeval.plots.curves import plot_result

    if protocols.get(result.protocol).pictures is None:
        raise InputError(None, f"the {result.protocol} protocol draws no curve pictures")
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
    return protocols.for_dataset(gt.meta.dataset, gt.meta.source or None)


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
                 protocol: str | None = None) -> np.ndarray | None:
    """(N, C) float32 LiDAR points of frame ``row`` in its ego (vehicle) frame, or None, as the
    dataset's protocol reads them (:meth:`~fpeval.protocols.base.ScoringProtocol.frame_points`).

    ``points``: a point file (``.bin`` nuScenes layout, ``.npy``, Det3D ``.pkl``) in the frame the
    dataset's point files are in (Waymo: vehicle; nuScenes: the key frame's LIDAR_TOP, moved by
    ``lidar_to_ego``). ``dataroot``: a Waymo frame converted from a ``.tfrecord`` is decoded from
    its segment there (as ``infer --dataset`` does); otherwise the frame's ``lidar_path`` file.
    """
    from fpeval import protocols

    proto = protocols.get(protocol) if protocol is not None else _protocol_of_dataset(gt)
    if proto is None:
        proto = protocols.base.ScoringProtocol()
    return proto.frame_points(gt, row, points=None if points is None else Path(points),
                              dataroot=None if dataroot is None else Path(dataroot))


def _points_or_missing(gt: Dataset, row: int, points: PathLike | None, dataroot: PathLike | None,
                       next_to: str | None, protocol: str | None = None) -> tuple[np.ndarray | None, str | None]:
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
    return frame_points(gt, row, points=points, dataroot=dataroot, protocol=protocol), None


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
    status = np.where(pred.score[rows] >= score_min, BoxStatus.PRED, BoxStatus.BELOW)
    none = np.zeros(0, np.int64)
    match = FrameMatch(fid, float(score_min), "", none, np.zeros(0, "<U7"), none, none, rows, status,
                       np.full(len(rows), -1, np.int64))
    missing = ["ground truth: none given (no TP / FP / FN)"] + ([missing_points] if missing_points else [])
    scene = frame_scene(empty, pred, match, pred.meta.dataset, pts, missing=missing, with_gt=False)
    render_frame(scene, output, extent_m)
    return {"output": str(output), "protocol": None, "score_min": float(score_min), "predictions": True,
            "ground_truth": False, "missing": missing,
            "frames": [{"frame_id": fid, "index": row, "tp": 0, "fp": 0, "fn": 0, "gt": 0, "pred": int(len(rows)),
                        "shown": int((status == BoxStatus.PRED).sum()), "points": None if pts is None else int(len(pts))}]}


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
            m.gt_status = np.where(m.gt_status == BoxStatus.FN, BoxStatus.GT, m.gt_status)
        pts, missing = None, None
        if m.frame_id in index:
            pts, missing = _points_or_missing(gt_ds, index[m.frame_id], points, dataroot, next_to, proto.name)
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
           pictures_dir: PathLike | None = None, score_frames: str = "all", **options: Any) -> dict[str, Any]:
    """One self-contained HTML file at ``output``: the metric tables, the curve pictures, the
    ``frames`` worst frames (most FN + FP at ``score_min``) as a table and a contact sheet, all
    images embedded. ``options``: the protocol's scoring options (Waymo defaults to
    ``breakdown="range"`` here); ``score_frames``: the scoring option ``frames``
    (``"with-predictions"``: non-official, only the GT frames with predictions). ``pictures_dir``: also keep the PNGs there (else they are drawn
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
    options = {**proto.report_options, **options}
    if score_frames != "all":
        options["frames"] = score_frames
    try:
        opts = proto.resolve_options(options)
    except ValueError as exc:
        raise TypeError(str(exc)) from None
    gt_ds = proto.load_gt(gt_ds, opts)
    pred_ds = proto.load_pred(preds, gt_ds, opts)
    result = proto.evaluate(pred_ds, gt_ds, opts, (str(preds) if isinstance(preds, (str, os.PathLike)) else "<predictions>", gt_name))
    tables = proto.report(result)
    if opts.get("frames") == "with-predictions":  # the worst frames of the scored (non-official) subset
        from fpeval.protocols.frame_filter import frames_with_predictions

        gt_ds, pred_ds, _ = frames_with_predictions(gt_ds, pred_ds)
    errors = proto.frame_errors(pred_ds, gt_ds, score_min, opts)
    order = np.lexsort((np.arange(len(errors["frame_id"])), -(errors["fn"] + errors["fp"])))[:max(0, int(frames))]
    worst = [{"frame_id": str(errors["frame_id"][i]), "tp": int(errors["tp"][i]), "fp": int(errors["fp"][i]),
              "fn": int(errors["fn"][i])} for i in order]
    with tempfile.TemporaryDirectory(prefix="fpeval-report-") as scratch:
        tmp = scratch if pictures_dir is None else str(pictures_dir)
        pictures = plot_result(result, tmp) if proto.pictures is not None else []
        if worst:
            index = gt_ds.frame_index()
            matches = proto.match_frames(pred_ds, gt_ds, [w["frame_id"] for w in worst], score_min, opts)
            scenes = [frame_scene(gt_ds, pred_ds, m, proto.name,
                                  frame_points(gt_ds, index[m.frame_id], dataroot=dataroot, protocol=proto.name)
                                  if m.frame_id in index else None)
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
