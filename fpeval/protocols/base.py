"""What a protocol is: everything specific to one dataset and its task, behind one interface.

A protocol (Waymo detection, nuScenes detection, KITTI, a tracking task...) is one module holding
one :class:`ScoringProtocol` subclass, named once in :data:`fpeval.protocols.REGISTRY` (or by an
entry point of the ``fpeval.protocols`` group, or :func:`fpeval.protocols.register` at run time).
The rest of fpeval never says a dataset's name: it asks the protocol. What a protocol owns:

============================  ===============================================================
files                         :attr:`~ScoringProtocol.file_kinds` and :meth:`~ScoringProtocol.sniff`
                              (what a file is, by content: the one sniffer,
                              :func:`fpeval.protocols.sniff.sniff`, asks every protocol),
                              :meth:`~ScoringProtocol.read` (any of its kinds -> Dataset: ``read``,
                              ``convert``, ``score``), :meth:`~ScoringProtocol.summarize_file`
                              (``inspect``), :meth:`~ScoringProtocol.export` (official formats)
the .npz format               :attr:`~ScoringProtocol.datasets`: :class:`DatasetSpec` s (its
                              ``meta.dataset`` names, extra schema columns, score rule, the frame
                              its point files are in), registered into :mod:`fpeval.dataset`
classes                       :meth:`~ScoringProtocol.class_names` / ``attribute_names``
points                        :meth:`~ScoringProtocol.frame_points` (pictures) and
                              :meth:`~ScoringProtocol.model_inputs` (inference), and
                              :meth:`~ScoringProtocol.finish_predictions` (model boxes -> the
                              dataset's predictions: attributes, meta)
scoring                       :attr:`~ScoringProtocol.options` (typed; ``fpeval score`` builds its
                              flags from them), :meth:`~ScoringProtocol.load`,
                              :meth:`~ScoringProtocol.evaluate`, :meth:`~ScoringProtocol.accumulator`
                              (``fpeval.Evaluator``), :meth:`~ScoringProtocol.write_outputs`
reporting                     :meth:`~ScoringProtocol.report` (tables), :meth:`~ScoringProtocol.per_class`
                              (the per-class table ``diff`` compares), :attr:`~ScoringProtocol.pictures`
                              (its curve pictures, a ``"module:function"`` under :mod:`fpeval.plots`:
                              protocols never import plots), :attr:`~ScoringProtocol.report_options`,
                              :meth:`~ScoringProtocol.match_frames` / :meth:`~ScoringProtocol.frame_errors`
                              (BEV marks), :attr:`FrameMatch.levels`
start-up                      :attr:`~ScoringProtocol.kernels` (:class:`fpeval.warmup.KernelGroup` s:
                              ``fpeval warmup`` and the first-run notice) and
                              :meth:`~ScoringProtocol.kernel_groups` (those scoring given inputs needs)
command line                  :attr:`~ScoringProtocol.cli_modules` (hand-written verbs); without them
                              ``fpeval convert NAME`` / ``fpeval export NAME`` are built from
                              :attr:`~ScoringProtocol.read_options` / ``export_options``
============================  ===============================================================

Every method has a default that works for a protocol whose files are fpeval .npz plus the kinds
it declares, so a small protocol (see ``tests/toy_protocol.py``) writes only ``sniff``, ``read``,
``export`` and ``evaluate``. Nothing here prints or imports typer / rich / matplotlib.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np

from fpeval.dataset import Dataset, DatasetSpec

__all__ = [
    "COMMON_OPTIONS", "STATUS_DTYPE", "Accumulator", "BoxStatus", "DatasetSpec", "FileKind", "FrameMatch", "OptionSpec", "Progress",
    "ReportTable", "ScoreResult", "ScoringProtocol", "Source",
]


class BoxStatus(str, Enum):
    """What the per-frame matching says of one box (:class:`FrameMatch`); members are ``str``,
    so the status arrays (``STATUS_DTYPE``) hold their plain values and compare equal to them."""

    TP = "tp"            # matched
    FP = "fp"            # a prediction above the cutoff matching nothing
    FN = "fn"            # an evaluated GT box matching nothing
    IGNORED = "ignored"  # not evaluated (the metric's filters, a no-label zone)
    BELOW = "below"      # a prediction under the score cutoff
    GT = "gt"            # a GT box drawn without predictions
    PRED = "pred"        # a prediction drawn without a ground truth (nothing to match)

    def __str__(self) -> str:
        return self.value


#: dtype of the status arrays (the longest value, "ignored", fits)
STATUS_DTYPE = "<U7"


class Progress(Protocol):
    """Where a long step reports how far it is (the CLI draws a bar from it)."""

    def start(self, description: str, total: int, unit: str) -> None: ...

    def advance(self, n: int = 1) -> None: ...


def advance_of(progress: Progress | None) -> Callable[[int], None] | None:
    return None if progress is None else progress.advance
# What fpeval.score accepts for one side: a path, a loaded Dataset, or a dict of NumPy arrays.
Source = str | Path | Dataset | Mapping[str, Any]


@dataclass(frozen=True)
class OptionSpec:
    """One option of a protocol, declared once: the CLI flag and the API keyword come from it.

    ``type`` is one of ``bool``, ``int``, ``float``, ``str`` (with ``choices``) or ``Path``; ``metavar`` is
    what ``--help`` shows for a value; ``output`` marks a file the option makes fpeval write;
    ``multiple``: a ``str`` option with ``choices`` that takes several of them, as a comma list
    (``"range,velocity"``) or, from Python, a list; the value is the canonical comma string.
    """

    name: str
    type: type
    default: Any
    help: str
    choices: tuple[str, ...] = ()
    metavar: str | None = None
    output: bool = False
    multiple: bool = False

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def coerce(self, value: Any, protocol: str) -> Any:
        """``value`` as this option's type; ``ValueError`` naming the option otherwise."""
        if value is None:
            if self.type in (bool, int, float) or (self.type is str and self.default is not None):
                raise ValueError(f"{protocol} option '{self.name}' cannot be None")
            return None
        if self.type is bool:
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError(f"{protocol} option '{self.name}' must be True or False, got {value!r}")
            return bool(value)
        if self.type is int:
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{protocol} option '{self.name}' must be an integer, got {value!r}")
            return int(value)
        if self.type is float:
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ValueError(f"{protocol} option '{self.name}' must be a number, got {value!r}")
            return float(value)
        if self.type is Path:
            if not isinstance(value, (str, Path)):
                raise ValueError(f"{protocol} option '{self.name}' must be a path, got {value!r}")
            return Path(value)
        value = getattr(value, "value", value)  # an Enum member
        if self.multiple:
            items = value.split(",") if isinstance(value, str) else list(value) if isinstance(value, (list, tuple)) else None
            if items is None:
                raise ValueError(f"{protocol} option '{self.name}' must be a comma list or a list, got {value!r}")
            out: list[str] = []
            for item in (str(getattr(i, "value", i)).strip() for i in items):
                if not item:
                    continue
                if self.choices and item not in self.choices:
                    raise ValueError(f"{protocol} option '{self.name}': unknown value {item!r} "
                                     f"(choose from {', '.join(self.choices)}, comma-separated)")
                if item not in out:
                    out.append(item)
            return ",".join(out)
        if self.choices and value not in self.choices:
            raise ValueError(f"{protocol} option '{self.name}' must be one of {', '.join(self.choices)}, got {value!r}")
        return str(value)


#: Options every protocol takes.
COMMON_OPTIONS: tuple[OptionSpec, ...] = (
    OptionSpec("workers", int, 0, "Worker threads (0 = one per core).", metavar="N"),
)


@dataclass(frozen=True)
class ReportTable:
    """A table for people: the CLI renders it; ``rows`` are already formatted strings."""

    title: str
    columns: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    show_header: bool = True


@dataclass(frozen=True)
class FileKind:
    """One kind of file (or folder) a protocol reads, recognised by content (:meth:`ScoringProtocol.sniff`).

    * ``name``: what ``fpeval inspect`` prints as ``type`` (unique over all protocols, e.g.
      ``waymo_objects``, ``nuscenes_results``); ``description``: one line for people.
    * ``roles``: the sides it can hold, ``("gt",)``, ``("pred",)`` or both.
    * ``needs_gt``: predictions read against the ground truth (a nuScenes results JSON: sample
      tokens -> frames); :meth:`ScoringProtocol.read` then gets ``gt=``.
    * ``folder``: a folder, not a file (a nuScenes dataroot, a Waymo v2 split).
    * ``dataset_summary``: ``inspect`` reads it into a Dataset and summarises that (else the
      protocol's :meth:`ScoringProtocol.summarize_file` says what it holds).
    """

    name: str
    description: str
    roles: tuple[str, ...] = ("gt", "pred")
    needs_gt: bool = False
    folder: bool = False
    dataset_summary: bool = True


@dataclass
class ScoreResult:
    """What :func:`fpeval.score` returns.

    * ``metrics``: the ``fpeval score --json`` document of the protocol (strict JSON once NaN is
      mapped to null, which :meth:`to_json` does not do: it returns plain Python values).
    * ``pr``: per-class precision / recall arrays, ``{curve name: {array name: (K,) array}}``
      (Waymo: one curve per breakdown entry, e.g. ``OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2``;
      nuScenes: one per ``"class:dist_th"``).
    * ``per_frame``: ``frame_id`` (F,) str and ``gt`` / ``pred`` (F,) int64 box counts over the
      union of the frames of both sides (GT frames first, in their order).
    * ``raw``: the protocol's own result object (``WaymoResult``, ``DetectionResult``).
    * ``notes``: remarks a person should see (e.g. "no boxes at all in the predictions").
    """

    protocol: str
    metrics: dict[str, Any]
    pr: dict[str, dict[str, np.ndarray]]
    per_frame: dict[str, np.ndarray]
    options: dict[str, Any]
    raw: Any = None
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """The CLI's ``--json`` document."""
        return self.metrics


@dataclass
class FrameMatch:
    """Every box of one frame marked by the protocol's own matching at a score cutoff.

    * ``gt_rows`` (G,) int64: the frame's rows of the ground truth (all its boxes, in order);
      ``gt_status`` (G,) str, :class:`BoxStatus` values ``"tp"`` / ``"fn"`` / ``"ignored"`` (not
      evaluated: the metric's filters drop it) / ``"gt"`` (no predictions given); ``gt_match`` (G,) int64 the
      prediction row matched (-1: none); ``gt_level`` (G,) int64 difficulty (Waymo 1 / 2,
      else 1).
    * ``pred_rows`` (P,) int64, ``pred_status`` (P,) str ``"tp"`` / ``"fp"`` / ``"below"``
      (score under the cutoff) / ``"ignored"`` (not evaluated, e.g. Waymo no-label zone);
      ``pred_match`` (P,) int64 the GT row matched (-1: none).
    * ``rule``: the matching in words, for legends.
    * ``levels``: names of the difficulty levels ``gt_level`` counts in (Waymo ``("LEVEL_1",
      "LEVEL_2")``); empty when the protocol has none. The BEV view dashes GT boxes above the
      first level and says how many FN are at the first.
    """

    frame_id: str
    cutoff: float
    rule: str
    gt_rows: np.ndarray
    gt_status: np.ndarray
    gt_match: np.ndarray
    gt_level: np.ndarray
    pred_rows: np.ndarray
    pred_status: np.ndarray
    pred_match: np.ndarray
    levels: tuple[str, ...] = ()

    @property
    def counts(self) -> dict[str, int]:
        """``{"tp", "fp", "fn"}`` of the frame (Waymo: FN at LEVEL_2, i.e. every evaluated GT)."""
        return {"tp": int((self.pred_status == BoxStatus.TP).sum()), "fp": int((self.pred_status == BoxStatus.FP).sum()),
                "fn": int((self.gt_status == BoxStatus.FN).sum())}


class ScoringProtocol:
    """Base of every protocol. A subclass sets the class attributes and overrides what its data
    needs; every method below has a default (see the module docstring for the map).

    * ``name``: registry key and the name users type (``--protocol``, ``protocol=``).
    * ``title``: one line for reports; ``short_title``: for help texts (``"Waymo"``).
    * ``datasets``: :class:`DatasetSpec` s (or plain names) of the ``meta.dataset`` values this
      protocol scores; registered into :mod:`fpeval.dataset` (names, extra columns, rules).
    * ``classes``: default of :meth:`class_names`.
    * ``options``: its scoring options (:data:`COMMON_OPTIONS` are added by :meth:`all_options`).
    * ``read_options`` / ``export_options``: keywords :meth:`read` / :meth:`export` take (the
      generic ``fpeval convert NAME`` / ``export NAME`` verbs build their flags from them).
    * ``file_kinds``: what :meth:`sniff` can answer.
    * ``kernels``: its numba kernel groups (``fpeval warmup``).
    * ``pictures``: ``"module:function"`` drawing its curve pictures, ``function(result, directory)
      -> list[fpeval.plots.canvas.PlotFile]`` (None: no curves).
    * ``report_options``: scoring options ``fpeval report`` uses unless given (Waymo: the range
      breakdown).
    * ``cli_modules``: modules under which the protocol registers hand-written verbs (e.g.
      ``fpeval.cli.waymo_convert``); empty: the generic ``convert NAME`` / ``export NAME``.
    """

    name: ClassVar[str]
    title: ClassVar[str]
    short_title: ClassVar[str] = ""
    datasets: ClassVar[tuple[DatasetSpec | str, ...]]
    classes: ClassVar[tuple[str, ...]] = ()
    options: ClassVar[tuple[OptionSpec, ...]] = ()
    read_options: ClassVar[tuple[OptionSpec, ...]] = ()
    export_options: ClassVar[tuple[OptionSpec, ...]] = ()
    file_kinds: ClassVar[tuple[FileKind, ...]] = ()
    kernels: ClassVar[tuple[Any, ...]] = ()  # fpeval.warmup.KernelGroup
    pictures: ClassVar[str | None] = None
    report_options: ClassVar[Mapping[str, Any]] = {}
    cli_modules: ClassVar[tuple[str, ...]] = ()
    #: what is scored: protocols of one dataset differ by task (``detection``, ``tracking``).
    task: ClassVar[str] = "detection"

    def prefers(self, preds: Source) -> bool:
        """Whether predictions of this protocol's datasets are for this task rather than the
        dataset's first protocol's (e.g. tracking: they carry track ids)."""
        return False

    # ---- identity and the .npz format -----------------------------------------------------
    @property
    def label(self) -> str:
        """How help texts name the protocol (``short_title``, else ``name``)."""
        return self.short_title or self.name

    @classmethod
    def dataset_specs(cls) -> tuple[DatasetSpec, ...]:
        """:attr:`datasets` as :class:`DatasetSpec` s (a plain name is a spec with no extras)."""
        return tuple(d if isinstance(d, DatasetSpec) else DatasetSpec(d) for d in cls.datasets)

    @classmethod
    def dataset_names(cls) -> tuple[str, ...]:
        return tuple(d.name for d in cls.dataset_specs())

    def class_names(self) -> tuple[str, ...]:
        """``meta.class_names`` of this protocol's datasets (from its config data)."""
        return tuple(self.classes)

    def attribute_names(self) -> tuple[str, ...]:
        """``meta.attribute_names`` of its datasets (empty: no attributes)."""
        return ()

    # ---- files: what they are, reading, inspecting, exporting -----------------------------
    def sniff(self, path: Path, head: bytes) -> str | None:
        """The :attr:`file_kinds` name of ``path`` if it is one of this protocol's formats, by
        content (``head``: its first bytes, empty for a folder); None otherwise. Cheap and
        strict: every file fpeval is given goes through every protocol's ``sniff``."""
        return None

    def file_kind(self, name: str) -> FileKind:
        for kind in self.file_kinds:
            if kind.name == name:
                return kind
        raise KeyError(f"the {self.name} protocol has no file kind '{name}'")

    def read(self, paths: Sequence[Path], kind: str, *, role: str | None = None, gt: Dataset | None = None,
             gt_path: str | None = None, progress: Callable[[int], None] | None = None,
             warnings: list[str] | None = None, **options: Any) -> Dataset:
        """Files of kind ``kind`` (all of one kind, as :func:`fpeval.protocols.sniff.sniff`
        said) -> a validated Dataset. ``role``: ``"gt"`` / ``"pred"`` when the caller knows
        the side (settles an ambiguous file); ``gt``: the ground truth, for a kind with
        ``needs_gt``; ``options``: :attr:`read_options`; ``warnings`` collects notes;
        ``progress(n)`` as units are read. Bad input: :class:`~fpeval.errors.InputError`."""
        raise NotImplementedError(f"the {self.name} protocol reads no '{kind}' files")

    def summarize_file(self, path: Path, kind: str, role: str | None = None) -> dict[str, Any]:
        """``fpeval inspect``'s keys for one of its files (after ``path``, ``type``,
        ``description``): by default the file read and summarised as a Dataset (``role``:
        ``"gt"`` / ``"pred"``, for a file whose content does not say, ``inspect --kind``)."""
        from fpeval.summary import summarize

        return summarize(self.read([path], kind, role=role))

    def export(self, ds: Dataset, output: Path, *, gt: Dataset | None = None, name: str | None = None,
               **options: Any) -> list[Path]:
        """Write ``ds`` in the dataset's official format at ``output`` (atomically); the files
        written. ``gt``: its ground truth when the format needs it; ``name``: ``ds``'s file, for
        messages; ``options``: :attr:`export_options` (resolved)."""
        from fpeval.errors import InputError

        raise InputError(ds.meta.source or None, f"the {self.name} protocol has no official format to export", field="meta.dataset")

    # ---- points and inference ---------------------------------------------------------------
    def frame_points(self, gt: Dataset, row: int, *, points: Path | None = None,
                     dataroot: Path | None = None) -> np.ndarray | None:
        """(N, C) float32 points of frame ``row`` in its ego frame, or None (no source given).

        ``points``: one point file; ``dataroot``: the frame's ``lidar_path`` under it. Files are
        in the frame :attr:`DatasetSpec.points_frame` says (``"lidar"``: moved by
        ``lidar_to_ego``)."""
        from fpeval.errors import InputError
        from fpeval.model.inputs import read_point_file, transform_points

        if points is not None:
            pts = read_point_file(points)
        elif dataroot is not None:
            lidar = str(gt.frames["lidar_path"][row])
            if not lidar:
                raise InputError(str(dataroot), f"frame {gt.frame_id[row]}: no lidar_path", field="lidar_path", row=row)
            pts = read_point_file(Path(dataroot) / lidar)
        else:
            return None
        from fpeval import dataset

        if dataset.spec(gt.meta.dataset).points_frame == "ego":
            return pts
        return transform_points(pts, gt.frames["lidar_to_ego"][row])

    def model_inputs(self, gt: Dataset, dataroot: Path, cfg: Any, nsweeps: int) -> Any:
        """Where inference on a converted split reads frame inputs: a
        :class:`fpeval.model.infer.CloudSource`, or None for the model's own ``lidar_path``
        loader (in :attr:`DatasetSpec.points_frame`). Must pickle (an engine ships it)."""
        return None

    def finish_predictions(self, preds: Dataset, gt: Dataset) -> Dataset:
        """The model's predictions on ``gt``'s frames made this dataset's (e.g. nuScenes:
        attributes from the official rule, the results meta); called once on the whole run."""
        return preds

    # ---- start-up -------------------------------------------------------------------------
    def kernel_groups(self, preds: Source, gt: Source) -> list[str]:
        """The kernel group names (:attr:`kernels`, or generic :mod:`fpeval.warmup` ones) that
        scoring these inputs compiles, for the first-run notice."""
        return [k.name for k in self.kernels]

    def inference_kernel_groups(self) -> list[str]:
        """The kernel groups reading this dataset's frame inputs for the model takes (beyond
        the model's own), for ``fpeval infer``'s first-run notice."""
        return []

    # ---- inputs of a score --------------------------------------------------------------------
    def claims_meta(self, meta: Any, role: str) -> bool:
        """Whether an fpeval dataset of one of :attr:`datasets` is this protocol's rather than the
        dataset's first protocol's (a task on the same dataset, e.g. tracks; ``meta``: its
        :class:`~fpeval.dataset.Meta`, None if unreadable)."""
        return False

    def locate(self, path: Path) -> str | None:
        """Where ``path`` shows it is this protocol's (for the one-line message when another
        protocol is forced on it), e.g. ``"sample X box 0 has tracking_name"``."""
        return None

    def claims(self, path: Path, role: str) -> bool:
        """Whether ``path`` (not an fpeval .npz) is one of this protocol's own formats for
        ``role`` (``"gt"`` or ``"pred"``): its sniffed kind is this protocol's and holds ``role``."""
        from fpeval.protocols.sniff import sniff

        found = sniff(path)
        return found.protocol == self.name and role in found.roles

    def load(self, preds: Source, gt: Source, options: Mapping[str, Any]) -> tuple[Dataset, Dataset]:
        """``(predictions, ground truth)``: GT first (predictions may need it), the metric's kernels
        loading meanwhile (:func:`fpeval.warmup.start`: the ``background`` groups of
        :meth:`kernel_groups`)."""
        from fpeval import warmup

        warm = warmup.start(self.kernel_groups(preds, gt))
        gt_ds = self.load_gt(gt, options)
        pred_ds = self.load_pred(preds, gt_ds, options)
        if warm is not None:
            warm.join()
        return pred_ds, gt_ds

    def check_side(self, ds: Dataset, name: str, role: str) -> Dataset:
        """``ds`` if it is one of this protocol's datasets of kind ``role``; InputError otherwise."""
        from fpeval.errors import InputError

        if ds.meta.dataset not in self.dataset_names():
            raise InputError(name, f"dataset is '{ds.meta.dataset}', expected {' or '.join(map(repr, self.dataset_names()))}",
                             field="meta.dataset")
        if ds.meta.kind != role:
            what = "ground truth" if role == "gt" else "predictions"
            raise InputError(name, f"expected {what} (kind '{role}'), got kind '{ds.meta.kind}'", field="meta.kind")
        return ds

    def load_gt(self, source: Source, options: Mapping[str, Any]) -> Dataset:
        """The ground truth from a path (an fpeval .npz or one of :attr:`file_kinds`), a Dataset
        or a dict of .npz members."""
        return self.check_side(*self._load_side(source, None, "gt", options), "gt")

    def load_pred(self, source: Source, gt: Dataset, options: Mapping[str, Any]) -> Dataset:
        """The predictions: a path (fpeval .npz, a framework pickle, one of :attr:`file_kinds`),
        a Dataset, or a dict (.npz members or per-box arrays, :mod:`fpeval.arrays`)."""
        return self.check_side(*self._load_side(source, gt, "pred", options), "pred")

    def _load_side(self, source: Source, gt: Dataset | None, role: str,
                   options: Mapping[str, Any]) -> tuple[Dataset, str]:
        from fpeval.protocols.sources import dataset_from_source

        if not isinstance(source, (str, Path)):
            return dataset_from_source(source, gt, "<predictions>" if role == "pred" else "<ground truth>")
        from fpeval import dataset
        from fpeval.protocols.sniff import PICKLE_KINDS, sniff

        path = Path(source)
        found = sniff(path)
        if found.kind == "dataset":
            return dataset.load(path), str(path)
        if found.kind == "info_pickle" and role == "gt":
            from fpeval.converters.framework_infos import load_split

            return load_split(path), str(path)  # the split a Det3D / mmdetection3d info pickle describes
        if found.kind in PICKLE_KINDS and role == "pred" and gt is not None:
            return read_framework_pickle(path, gt), str(path)
        if found.protocol != self.name:
            from fpeval.errors import InputError

            raise InputError(str(path), f"is {found.description}, not a {self.name} {'predictions' if role == 'pred' else 'ground truth'} file")
        read_opts = {o.name: options[o.name] for o in self.read_options if o.name in options}
        ds = self.read([path], found.kind, role=role, gt=gt, **read_opts)
        dataset.validate(ds, str(path))
        return ds, str(path)

    # ---- scoring and reporting ----------------------------------------------------------
    def evaluate(self, pred: Dataset, gt: Dataset, options: Mapping[str, Any],
                 sources: tuple[str, str], progress: Progress | None = None) -> ScoreResult:
        raise NotImplementedError

    def accumulator(self, gt: Dataset, options: Mapping[str, Any]) -> Accumulator:
        """What :class:`fpeval.Evaluator` feeds batches of predicted frames to; by default one
        that keeps the batches (only the columns :meth:`slim_predictions` keeps) and scores
        their concatenation at :meth:`Accumulator.compute`."""
        return Accumulator(self, gt, options)

    def slim_predictions(self, preds: Dataset) -> Dataset:
        """``preds`` with only what :meth:`evaluate` reads (what an accumulator keeps)."""
        return preds

    def write_outputs(self, result: ScoreResult, options: Mapping[str, Any]) -> list[Path]:
        """Write the files the output options ask for; returns their paths."""
        return []

    def report(self, result: ScoreResult) -> list[ReportTable]:
        """Tables for people. Remarks go to ``result.notes`` in :meth:`evaluate` (``report``
        may be called more than once)."""
        return []

    def per_class(self, doc: Mapping[str, Any]) -> dict[tuple[str, str], float]:
        """``{(class, metric): value}`` from a score document (``result.metrics``): what
        ``diff --gt`` and ``report`` compare. By default the document's top-level numbers
        under class ``"all"``."""
        return {("all", str(k)): _number(v) for k, v in doc.items()
                if v is None or (isinstance(v, (int, float, np.number)) and not isinstance(v, bool))}

    # ---- per-frame matching (pictures) --------------------------------------------------
    def frame_errors(self, pred: Dataset, gt: Dataset, cutoff: float,
                     options: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """TP / FP / FN of every frame at score ``cutoff``: ``frame_id`` (F,) str and ``tp``,
        ``fp``, ``fn`` (F,) int64, frames as :func:`per_frame_counts` orders them. By default
        counted from :meth:`match_frames` over every frame."""
        ids = per_frame_counts(gt, pred)["frame_id"]
        matches = self.match_frames(pred, gt, [str(f) for f in ids], cutoff, options)
        count = {k: np.array([m.counts[k] for m in matches], dtype=np.int64) for k in ("tp", "fp", "fn")}
        return {"frame_id": ids, **count}

    def match_frames(self, pred: Dataset, gt: Dataset, frame_ids: list[str], cutoff: float,
                     options: Mapping[str, Any]) -> list[FrameMatch]:
        """:class:`FrameMatch` of each frame of ``frame_ids`` at score ``cutoff``."""
        raise NotImplementedError(f"the {self.name} protocol has no per-frame matching")

    # ---- options ------------------------------------------------------------------------
    @classmethod
    def all_options(cls) -> tuple[OptionSpec, ...]:
        return COMMON_OPTIONS + tuple(cls.options)

    @classmethod
    def resolve_options(cls, given: Mapping[str, Any]) -> dict[str, Any]:
        """Defaults filled in, types checked; ``ValueError`` for an unknown or ill-typed option."""
        return resolve(cls.all_options(), given, cls.name)


def resolve(specs: Sequence[OptionSpec], given: Mapping[str, Any], owner: str) -> dict[str, Any]:
    """``given`` checked against ``specs``, defaults filled in; ``ValueError`` naming the option."""
    by_name = {o.name: o for o in specs}
    unknown = sorted(set(given) - set(by_name))
    if unknown:
        raise ValueError(
            f"option '{unknown[0]}' does not apply to the {owner} protocol "
            f"(its options: {', '.join(sorted(by_name))})"
        )
    return {name: spec.coerce(given.get(name, spec.default), owner) for name, spec in by_name.items()}


def _number(v: Any) -> float:
    return float("nan") if v is None else float(v)


class Accumulator:
    """Scores predictions that arrive in batches of frames (a training loop's validation).

    ``update(batch)`` takes a predictions Dataset (or the per-box dict of :mod:`fpeval.arrays`)
    of some frames of the ground truth; ``compute()`` returns the :class:`ScoreResult` that
    :func:`fpeval.score` gives on the concatenation of every batch. This default keeps the
    batches (slimmed by :meth:`ScoringProtocol.slim_predictions`); a protocol whose metric can
    reduce a frame to less (matched pairs, counts) returns its own from
    :meth:`ScoringProtocol.accumulator`.
    """

    def __init__(self, protocol: ScoringProtocol, gt: Dataset, options: Mapping[str, Any]) -> None:
        self.protocol, self.gt, self.options = protocol, gt, dict(options)
        self.parts: list[Dataset] = []

    def update(self, preds: Dataset) -> None:
        self.parts.append(self.protocol.slim_predictions(preds))

    def compute(self, progress: Progress | None = None) -> ScoreResult:
        from fpeval import dataset

        if not self.parts:
            raise ValueError("compute() before any update(): no predictions given")
        merged = self.parts[0] if len(self.parts) == 1 else dataset.concatenate(self.parts, check=False)
        return self.protocol.evaluate(merged, self.gt, self.options, ("<predictions>", self.gt.meta.source or "<ground truth>"),
                                      progress)


def read_framework_pickle(path: str | Path, gt: Dataset) -> Dataset:
    """A Det3D / OpenPCDet prediction pickle read against ``gt`` (boxes to its frame and classes)."""
    from fpeval.converters.prediction_pickles import read

    return read(path, gt)


def unreported_classes_note(pred: Dataset, reported: tuple[str, ...] | list[str]) -> str | None:
    """A warning when predictions land on classes the metric does not report (e.g. a Waymo
    model's class 2, CYCLIST, read as the GT's SIGN): those boxes count for nothing."""
    names = pred.meta.class_names
    counts = np.bincount(np.asarray(pred.label, dtype=np.int64), minlength=len(names)) if pred.num_boxes else []
    off = {names[c]: int(n) for c, n in enumerate(counts) if n and names[c] not in reported}
    if not off:
        return None
    k = sum(off.values())
    lead = f"all {k}" if k == pred.num_boxes else f"{k} of {pred.num_boxes}"
    return (f"warning: {lead} predictions are of classes the metric does not report "
            f"({', '.join(f'{c}: {n}' for c, n in off.items())}; it reports {', '.join(reported)}); class numbers index "
            f"the list {', '.join(names)}: for a model with other classes give names, or classes= its class list")


def per_frame_counts(gt: Dataset, pred: Dataset) -> dict[str, np.ndarray]:
    """Box counts per frame over the union of both sides' frames (GT frames first)."""
    gt_ids = gt.frame_id
    if np.array_equal(pred.frame_id, gt_ids):  # the usual case: the predictions of the GT's frames, in order
        return {"frame_id": gt_ids, "gt": np.diff(gt.frame_offsets).astype(np.int64),
                "pred": np.diff(pred.frame_offsets).astype(np.int64)}
    extra = pred.frame_id[~np.isin(pred.frame_id, gt_ids)]  # in the predictions' order
    ids = np.concatenate([gt_ids, extra]) if len(extra) else gt_ids
    order = np.argsort(ids, kind="stable")  # frame ids are unique on each side, hence in the union

    def counts(ds: Dataset) -> np.ndarray:
        out = np.zeros(len(ids), dtype=np.int64)
        out[order[np.searchsorted(ids[order], ds.frame_id)]] = np.diff(ds.frame_offsets)
        return out

    return {"frame_id": ids, "gt": counts(gt), "pred": counts(pred)}


def frame_rows(ds: Dataset, frame_id: str) -> np.ndarray:
    """(K,) int64 box rows of frame ``frame_id`` of ``ds`` (empty if the frame is absent)."""
    row = ds.frame_index().get(frame_id)
    if row is None:
        return np.zeros(0, dtype=np.int64)
    return np.arange(ds.frame_offsets[row], ds.frame_offsets[row + 1], dtype=np.int64)


def frame_match_of(gt: Dataset, pred: Dataset, frame_id: str, cutoff: float, rule: str,
                   gt_status: np.ndarray, gt_match: np.ndarray, gt_level: np.ndarray,
                   pred_status: np.ndarray, pred_match: np.ndarray, levels: tuple[str, ...] = ()) -> FrameMatch:
    """One frame's :class:`FrameMatch`, cut from per-row arrays over the whole datasets."""
    g, p = frame_rows(gt, frame_id), frame_rows(pred, frame_id)
    return FrameMatch(frame_id=frame_id, cutoff=float(cutoff), rule=rule, gt_rows=g, gt_status=gt_status[g],
                      gt_match=gt_match[g], gt_level=gt_level[g], pred_rows=p, pred_status=pred_status[p],
                      pred_match=pred_match[p], levels=levels)
