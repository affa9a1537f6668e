"""The protocols and how an input is matched to one.

:data:`REGISTRY` names each protocol's class as ``"module:Class"``, imported on first use (so
``fpeval --help`` does not import every metric). Adding a protocol is one module with one
:class:`~fpeval.protocols.base.ScoringProtocol` subclass and one entry here; a third-party
package adds its own through the ``fpeval.protocols`` entry-point group, and a script or test
through :func:`register`. Everything else (the .npz format's dataset names and columns, the
sniffer, ``read`` / ``convert`` / ``export``, the CLI verbs and flags, warm-up, pictures) asks
the registered protocols.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from fpeval import dataset
from fpeval.dataset import Dataset
from fpeval.errors import InputError
from fpeval.protocols.base import (
    COMMON_OPTIONS,
    OptionSpec,
    ReportTable,
    ScoreResult,
    ScoringProtocol,
    Source,
)

__all__ = [
    "COMMON_OPTIONS", "REGISTRY", "OptionSpec", "ReportTable", "ScoreResult", "ScoringProtocol",
    "all_protocols", "detect", "for_dataset", "get", "names", "register", "register_datasets", "unregister",
]

REGISTRY: dict[str, str] = {
    "waymo": "fpeval.protocols.waymo:WaymoProtocol",
    "nuscenes": "fpeval.protocols.nuscenes:NuScenesProtocol",
    "nuscenes_tracking": "fpeval.protocols.nuscenes_tracking:NuScenesTrackingProtocol",
    "waymo_tracking": "fpeval.protocols.waymo_tracking:WaymoTrackingProtocol",
    "kitti": "fpeval.protocols.kitti:KittiProtocol",
}


#: Protocols added at run time by :func:`register` (after the built-in ones and plug-ins).
_ADDED: dict[str, str] = {}


@cache
def _entry_points() -> dict[str, str]:
    from importlib.metadata import entry_points

    return {ep.name: ep.value for ep in entry_points(group="fpeval.protocols") if ep.name not in REGISTRY}


def names() -> list[str]:
    """Every protocol name: the built-in ones, those of installed plug-ins, then registered ones."""
    return list(dict.fromkeys([*REGISTRY, *_entry_points(), *_ADDED]))


def _target(name: str) -> str | None:
    return REGISTRY.get(name) or _entry_points().get(name) or _ADDED.get(name)


@cache
def get(name: str) -> ScoringProtocol:
    """The protocol called ``name``; ``InputError`` listing the known ones otherwise."""
    target = _target(name)
    if target is None:
        raise InputError(None, f"unknown protocol '{name}' (known: {', '.join(names())})")
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)()


def all_protocols() -> list[ScoringProtocol]:
    """Every registered protocol, imported (their modules are light: metric code loads lazily)."""
    return [get(name) for name in names()]


def register(name: str, target: str) -> ScoringProtocol:
    """Add the protocol ``"module:Class"`` as ``name`` at run time (the registry line, for a
    script or a test); its datasets are registered into :mod:`fpeval.dataset` at once."""
    if _target(name) not in (None, target):
        raise ValueError(f"protocol '{name}' is already registered as {_target(name)}")
    _ADDED[name] = target
    proto = get(name)
    if proto.name != name:
        raise ValueError(f"{target} calls itself '{proto.name}', registered as '{name}'")
    _register_specs(proto)
    from fpeval.protocols import sniff

    sniff.forget()
    return proto


def unregister(name: str) -> None:
    """Undo :func:`register` (a test's protocol): the protocol, its datasets and their columns."""
    target = _ADDED.pop(name, None)
    if target is None:
        raise ValueError(f"protocol '{name}' was not registered with register()")
    proto_cls = getattr(importlib.import_module(target.partition(":")[0]), target.partition(":")[2])
    for spec in proto_cls.dataset_specs():
        dataset.unregister_dataset(spec.name)
    get.cache_clear()
    from fpeval.protocols import sniff

    sniff.forget()


def _register_specs(proto: ScoringProtocol) -> None:
    for spec in proto.dataset_specs():
        dataset.register_dataset(spec)


def register_datasets() -> None:
    """Every protocol's :class:`~fpeval.dataset.DatasetSpec` into :mod:`fpeval.dataset`."""
    for proto in all_protocols():
        _register_specs(proto)


def for_dataset(name: str, source: str | None = None) -> ScoringProtocol:
    """The protocol whose :attr:`~ScoringProtocol.datasets` hold ``meta.dataset`` ``name``."""
    for proto in all_protocols():
        if name in proto.dataset_names():
            return proto
    raise InputError(source, f"no protocol for dataset '{name}' (known: {', '.join(names())})", field="meta.dataset")


def _dataset_name(source: Source) -> str | None:
    """``meta.dataset`` of an in-memory side or an fpeval .npz; None for other files."""
    if isinstance(source, Dataset):
        return source.meta.dataset
    if isinstance(source, Mapping):
        meta = source.get("meta")
        if meta is None:
            return None  # per-box predictions: they take the GT's dataset
        if isinstance(meta, Mapping):
            return str(meta.get("dataset"))
        return dataset.Meta.from_json(str(np.asarray(meta)), "<arrays>").dataset
    path = Path(source)
    if not dataset.is_fpeval_file(path):
        return None
    # Only the meta document is read here: the protocol loads (and validates) the whole file.
    try:
        with np.load(path, allow_pickle=False) as npz:
            return dataset.Meta.from_json(str(npz["meta"]), str(path)).dataset
    except Exception:
        return dataset.load(path).meta.dataset  # raises the precise FormatError


#: What to do with a file of no dataset (``meta.dataset`` 'custom': ``fpeval infer --points``
#: output, boxes in each point file's own frame, frames named after the files).
CUSTOM_HINT = {
    "pred": ("dataset 'custom' (fpeval infer --points: boxes in each point file's own frame, frames named after the "
             "files) is matched to no ground truth; to score, predict on the GT's own frames: fpeval infer --weights W "
             "--dataset GT.npz --dataroot DIR -o preds.npz (docs/model_inference.md)"),
    "gt": ("dataset 'custom' has no metric: a ground truth is scored by its dataset's protocol; convert it with "
           "fpeval convert waymo / nuscenes (docs/format.md)"),
}


def dataset_name_of(path: str | Path) -> str | None:
    """``meta.dataset`` of an fpeval .npz (only its meta is read); None for other files."""
    return _dataset_name(Path(path))


def _meta_of(source: Source) -> dataset.Meta | None:
    """The :class:`~fpeval.dataset.Meta` of a Dataset, an fpeval .npz or a dict with ``meta``."""
    try:
        if isinstance(source, Dataset):
            return source.meta
        if isinstance(source, Mapping):
            meta = source.get("meta")
            if isinstance(meta, Mapping):
                return dataset.Meta(**{k: v for k, v in meta.items() if k in dataset.Meta.__dataclass_fields__})
            return dataset.Meta.from_json(str(np.asarray(meta)), "<arrays>") if meta is not None else None
        with np.load(Path(source), allow_pickle=False) as npz:
            return dataset.Meta.from_json(str(npz["meta"]), str(source))
    except Exception:
        return None


def _for_source(source: Source, role: str) -> ScoringProtocol | None:
    if isinstance(source, (str, Path)) and not Path(source).exists():
        raise InputError(str(source), "no such file")
    ds_name = _dataset_name(source)
    if ds_name is not None:
        owners = [p for p in all_protocols() if ds_name in p.dataset_names()]
        if owners:
            # the dataset's first protocol, unless a task protocol of the same dataset claims the data
            meta = _meta_of(source)
            return next((p for p in owners[1:] if p.claims_meta(meta, role)), owners[0])
        if ds_name == dataset.CUSTOM_DATASET:
            raise InputError(_label(source, role), CUSTOM_HINT[role], field="meta.dataset")
        raise InputError(_label(source, role), f"no scoring protocol for dataset '{ds_name}' (known: {', '.join(names())})",
                         field="meta.dataset")
    if isinstance(source, (str, Path)):
        from fpeval.protocols.sniff import sniff

        found = sniff(Path(source))
        if found.kind == "info_pickle" and role == "gt":
            from fpeval.converters.framework_infos import load_split

            return for_dataset(load_split(source).meta.dataset, str(source))  # read once: the reader keeps it
        if found.protocol is not None:
            if role not in found.roles:
                what = "predictions" if role == "gt" else "ground truth"
                raise InputError(str(source), f"is {found.description}: it holds {what} only")
            return get(found.protocol)
        # a generic kind (a framework's prediction pickle): the ground truth's protocol decides
    return None


def _label(source: Source, role: str) -> str:
    if isinstance(source, (str, Path)):
        return str(source)
    return "<predictions>" if role == "pred" else "<ground truth>"


def _file_kind(source: Source) -> str | None:
    """``meta.kind`` of an fpeval .npz path (its meta alone read); None for anything else."""
    if not isinstance(source, (str, Path)) or not Path(source).is_file() or not dataset.is_fpeval_file(source):
        return None
    try:
        with np.load(source, allow_pickle=False) as npz:
            return dataset.Meta.from_json(str(npz["meta"]), str(source)).kind
    except Exception:
        return None  # the real load names the problem


def _pred_only_format(source: Source) -> bool:
    """A file only predictions come in (a results JSON, a framework pickle), as the sniffer says."""
    if not isinstance(source, (str, Path)) or not Path(source).is_file() or dataset.is_fpeval_file(source):
        return False
    from fpeval.protocols.sniff import sniff

    try:
        found = sniff(Path(source))
    except InputError:
        return False  # the real read names the problem
    return found.kind == "prediction_pickle" or (found.protocol is not None and tuple(found.roles) == ("pred",))


def _check_order(preds: Source, gt: Source) -> None:
    """The two paths given the wrong way round: say so, with the command in the right order."""
    if not isinstance(preds, (str, Path)) or not isinstance(gt, (str, Path)):
        return
    gt_is_pred = _file_kind(gt) == "pred" or _pred_only_format(gt)
    if gt_is_pred and _file_kind(preds) == "gt":
        raise InputError(None, f"the two files look swapped: {gt} holds predictions and {preds} ground truth; "
                               f"predictions come first: fpeval score {gt} {preds}")


def for_ground_truth(gt: Source) -> ScoringProtocol:
    """The protocol of a ground-truth side (a path, Dataset or dict of .npz members)."""
    found = _for_source(gt, "gt")
    if found is None:
        raise InputError(_label(gt, "gt"), f"cannot tell the dataset: expected an fpeval .npz or {_kinds_text('gt')}")
    return found


def _kinds_text(role: str) -> str:
    """The protocols' own file kinds holding ``role``, for messages."""
    kinds = [k.description for p in all_protocols() for k in p.file_kinds if role in k.roles]
    return ", ".join(kinds) or "no other file"


def _for_task(proto: ScoringProtocol, preds: Source, task: str | None, label: str) -> ScoringProtocol:
    """The protocol of ``proto``'s datasets for ``task`` (None: the one the predictions prefer)."""
    siblings = [p for p in all_protocols() if set(p.dataset_names()) & set(proto.dataset_names())]
    if task is None:
        for other in siblings:
            if other is not proto and other.task != proto.task and other.prefers(preds):
                return other
        return proto
    for other in siblings:
        if other.task == task:
            return other
    raise InputError(label, f"no {task} protocol for {', '.join(proto.dataset_names())} files "
                            f"(tasks: {', '.join(sorted({s.task for s in siblings}))})")


def detect(preds: Source, gt: Source, protocol: str | None = None, task: str | None = None) -> ScoringProtocol:
    """The protocol that scores ``preds`` against ``gt`` (``protocol`` forces one by name;
    ``task`` picks the task of the files' dataset, else the predictions decide: e.g. track ids
    make a Waymo file a tracking submission)."""
    return detect_task(preds, gt, protocol, task)[0]


def detect_task(preds: Source, gt: Source, protocol: str | None = None,
                task: str | None = None) -> tuple[ScoringProtocol, str | None]:
    """:func:`detect`, and a note when the predictions chose the task (e.g. Waymo track ids make
    the files a tracking submission): that changes what is measured, so it is said."""
    found = _detect(preds, gt, protocol)
    if protocol is not None:
        return found, None
    proto = _for_task(found, preds, task, _label(preds, "pred"))
    if proto is found or task is not None:
        return proto, None
    return proto, (f"the predictions carry track ids, so they are scored for {proto.task} "
                   f"(task='{found.task}' / --task {found.task} scores them for {found.task})")


def _detect(preds: Source, gt: Source, protocol: str | None = None) -> ScoringProtocol:
    _check_order(preds, gt)
    gt_proto = _for_source(gt, "gt")
    pred_proto = _for_source(preds, "pred")
    if protocol is not None:
        forced = get(protocol)
        for side, found, role in ((gt, gt_proto, "gt"), (preds, pred_proto, "pred")):
            if found is None or found is forced:
                continue
            if set(found.dataset_names()) & set(forced.dataset_names()):
                if role == "gt":
                    continue  # a task protocol on the GT's dataset (e.g. tracking on a nuScenes GT)
                if forced.prefers(side):
                    continue  # predictions of the dataset that carry what the forced task needs (Waymo track ids)
            where = found.locate(Path(side)) if isinstance(side, (str, Path)) else None
            raise InputError(_label(side, role), f"{where + ': ' if where else ''}holds {found.name} data, not {forced.name}")
        return forced
    if gt_proto is None:
        raise InputError(_label(gt, "gt"), f"cannot tell the dataset: expected an fpeval .npz or {_kinds_text('gt')}")
    if pred_proto is None:
        if isinstance(preds, Mapping):
            return gt_proto  # per-box predictions are scored by the GT's protocol
        if isinstance(preds, (str, Path)):
            from fpeval.protocols.sniff import PICKLE_KINDS, sniff

            if sniff(Path(preds)).kind in PICKLE_KINDS:
                return gt_proto  # read against the GT by every protocol (Det3D / OpenPCDet pickles; else the reader says why not)
        raise InputError(_label(preds, "pred"), f"cannot tell the dataset: expected .npz, {_kinds_text('pred')} or a Det3D / OpenPCDet .pkl")
    if gt_proto is not pred_proto and set(gt_proto.dataset_names()) & set(pred_proto.dataset_names()):
        return pred_proto  # a task protocol of the GT's dataset claimed the predictions
    if gt_proto is not pred_proto:
        raise InputError(_label(preds, "pred"), f"predictions are {pred_proto.name} but the ground truth is {gt_proto.name}")
    return gt_proto


def score(preds: Source, gt: Source, protocol: str | None = None, progress: Any = None,
          task: str | None = None, sources: tuple[str, str] | None = None, **options: Any) -> ScoreResult:
    """Load both sides, evaluate, write the output options' files; see :func:`fpeval.score`.

    ``sources``: what to call the two sides in messages when they are given in memory (e.g.
    the files a caller loaded them from) instead of ``<predictions>`` / ``<ground truth>``.
    """
    if sources is None:
        return _score(preds, gt, protocol, progress, task, **options)
    placeholder = {"<predictions>": sources[0], "<ground truth>": sources[1]}
    try:
        return _score(preds, gt, protocol, progress, task, **options)
    except InputError as exc:
        if exc.path not in placeholder:
            raise
        raise type(exc)(placeholder[exc.path], exc.problem, field=exc.field, row=exc.row) from None


def _score(preds: Source, gt: Source, protocol: str | None = None, progress: Any = None,
           task: str | None = None, **options: Any) -> ScoreResult:
    proto, chosen = detect_task(preds, gt, protocol, task)
    try:
        opts = proto.resolve_options(options)
    except ValueError as exc:
        raise TypeError(f"{exc}; {chosen}" if chosen else str(exc)) from None
    pred_ds, gt_ds = proto.load(preds, gt, opts)
    result = proto.evaluate(pred_ds, gt_ds, opts, (_label(preds, "pred"), _label(gt, "gt")), progress)
    if chosen:
        result.notes.append(chosen)
    result.notes.extend(reader_notes(pred_ds, gt_ds))
    proto.write_outputs(result, opts)
    return result


def reader_notes(pred: Dataset, gt: Dataset) -> list[str]:
    """What the readers of the two sides noted (``meta.extra["notes"]``: an official rule a
    framework-file reader followed, what an info pickle lacks), each named by its side."""
    return [f"{side}: {n}" for side, ds in (("predictions", pred), ("ground truth", gt))
            for n in ds.meta.extra.get("notes", []) if isinstance(n, str)]
