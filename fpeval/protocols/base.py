"""What a scoring protocol is: its options, how it reads its inputs, evaluates and reports.

A protocol (Waymo, nuScenes, ...) is one module holding one :class:`ScoringProtocol` subclass,
named once in :data:`fpeval.protocols.REGISTRY`. The CLI builds ``fpeval score``'s flags from
:attr:`ScoringProtocol.options`, rejects the flags of another protocol, and renders
:meth:`ScoringProtocol.report` as tables; the Python API (:func:`fpeval.score`) calls the same
methods. Nothing here prints or imports typer / rich.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np

from fpeval.dataset import Dataset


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

    ``type`` is one of ``bool``, ``int``, ``str`` (with ``choices``) or ``Path``; ``metavar`` is
    what ``--help`` shows for a value; ``output`` marks a file the option makes fpeval write.
    """

    name: str
    type: type
    default: Any
    help: str
    choices: tuple[str, ...] = ()
    metavar: str | None = None
    output: bool = False

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def coerce(self, value: Any, protocol: str) -> Any:
        """``value`` as this option's type; ``ValueError`` naming the option otherwise."""
        if value is None:
            if self.type in (bool, int) or (self.type is str and self.default is not None):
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
        if self.type is Path:
            if not isinstance(value, (str, Path)):
                raise ValueError(f"{protocol} option '{self.name}' must be a path, got {value!r}")
            return Path(value)
        value = getattr(value, "value", value)  # an Enum member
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
      ``gt_status`` (G,) str ``"tp"`` / ``"fn"`` / ``"ignored"`` (not evaluated: the metric's
      filters drop it) / ``"gt"`` (no predictions given); ``gt_match`` (G,) int64 the
      prediction row matched (-1: none); ``gt_level`` (G,) int64 difficulty (Waymo 1 / 2,
      else 1).
    * ``pred_rows`` (P,) int64, ``pred_status`` (P,) str ``"tp"`` / ``"fp"`` / ``"below"``
      (score under the cutoff) / ``"ignored"`` (not evaluated, e.g. Waymo no-label zone);
      ``pred_match`` (P,) int64 the GT row matched (-1: none).
    * ``rule``: the matching in words, for legends.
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

    @property
    def counts(self) -> dict[str, int]:
        """``{"tp", "fp", "fn"}`` of the frame (Waymo: FN at LEVEL_2, i.e. every evaluated GT)."""
        return {"tp": int((self.pred_status == "tp").sum()), "fp": int((self.pred_status == "fp").sum()),
                "fn": int((self.gt_status == "fn").sum())}


class ScoringProtocol:
    """Base of every protocol; subclasses set the class attributes and the four methods.

    * ``name``: registry key and the name users type (``--protocol``, ``protocol=``).
    * ``datasets``: the ``meta.dataset`` values of fpeval files this protocol scores.
    * ``options``: its own options (:data:`COMMON_OPTIONS` are added by :meth:`all_options`).
    """

    name: ClassVar[str]
    title: ClassVar[str]
    datasets: ClassVar[tuple[str, ...]]
    options: ClassVar[tuple[OptionSpec, ...]] = ()

    # ---- inputs -------------------------------------------------------------------------
    def claims(self, path: Path, role: str) -> bool:
        """Whether a file that is not an fpeval .npz is one of this protocol's own formats for
        ``role`` (``"gt"`` or ``"pred"``)."""
        return False

    def kernel_groups(self, preds: Source, gt: Source) -> list[str]:
        """The :mod:`fpeval.warmup` kernel groups scoring these inputs compiles (for the
        first-run notice)."""
        return []

    def warm_up(self) -> Any:
        """Start loading the kernels in the background (returns something with ``join()``)."""
        return None

    def load(self, preds: Source, gt: Source, options: Mapping[str, Any]) -> tuple[Dataset, Dataset]:
        """``(predictions, ground truth)``: GT first (predictions may need it), kernels warming meanwhile."""
        warm = self.warm_up()
        gt_ds = self.load_gt(gt, options)
        pred_ds = self.load_pred(preds, gt_ds, options)
        if warm is not None:
            warm.join()
        return pred_ds, gt_ds

    def load_gt(self, source: Source, options: Mapping[str, Any]) -> Dataset:
        raise NotImplementedError

    def load_pred(self, source: Source, gt: Dataset, options: Mapping[str, Any]) -> Dataset:
        raise NotImplementedError

    # ---- scoring and reporting ----------------------------------------------------------
    def evaluate(self, pred: Dataset, gt: Dataset, options: Mapping[str, Any],
                 sources: tuple[str, str], progress: Progress | None = None) -> ScoreResult:
        raise NotImplementedError

    def write_outputs(self, result: ScoreResult, options: Mapping[str, Any]) -> list[Path]:
        """Write the files the output options ask for; returns their paths."""
        return []

    def report(self, result: ScoreResult) -> list[ReportTable]:
        return []

    # ---- per-frame matching (pictures) --------------------------------------------------
    def frame_errors(self, pred: Dataset, gt: Dataset, cutoff: float,
                     options: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """TP / FP / FN of every frame at score ``cutoff``: ``frame_id`` (F,) str and ``tp``,
        ``fp``, ``fn`` (F,) int64, frames as :func:`per_frame_counts` orders them."""
        raise NotImplementedError(f"the {self.name} protocol has no per-frame matching")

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
        specs = {o.name: o for o in cls.all_options()}
        unknown = sorted(set(given) - set(specs))
        if unknown:
            raise ValueError(
                f"option '{unknown[0]}' does not apply to the {cls.name} protocol "
                f"(its options: {', '.join(sorted(specs))})"
            )
        return {name: spec.coerce(given.get(name, spec.default), cls.name) for name, spec in specs.items()}


#: Suffixes of the framework prediction pickles (Det3D ``prediction.pkl``, OpenPCDet ``result.pkl``)
#: that every protocol reads against its ground truth.
PICKLE_SUFFIXES = (".pkl", ".pickle")


def is_framework_pickle(source: Source) -> bool:
    return isinstance(source, (str, Path)) and Path(source).suffix.lower() in PICKLE_SUFFIXES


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
    extra = np.setdiff1d(pred.frame_id, gt_ids)
    extra = pred.frame_id[np.isin(pred.frame_id, extra)]  # keep the predictions' order
    ids = np.concatenate([gt_ids, extra]) if len(extra) else gt_ids
    row = {fid: i for i, fid in enumerate(ids.tolist())}

    def counts(ds: Dataset) -> np.ndarray:
        out = np.zeros(len(ids), dtype=np.int64)
        rows = np.fromiter((row[f] for f in ds.frame_id.tolist()), dtype=np.int64, count=ds.num_frames)
        np.add.at(out, rows, np.diff(ds.frame_offsets))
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
                   pred_status: np.ndarray, pred_match: np.ndarray) -> FrameMatch:
    """One frame's :class:`FrameMatch`, cut from per-row arrays over the whole datasets."""
    g, p = frame_rows(gt, frame_id), frame_rows(pred, frame_id)
    return FrameMatch(frame_id=frame_id, cutoff=float(cutoff), rule=rule, gt_rows=g, gt_status=gt_status[g],
                      gt_match=gt_match[g], gt_level=gt_level[g], pred_rows=p, pred_status=pred_status[p],
                      pred_match=pred_match[p])
