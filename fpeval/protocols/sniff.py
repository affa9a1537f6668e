"""What a file (or folder) is, by content: the one answer ``read``, ``convert``, ``inspect``,
``score``, ``view``, ``report`` and ``diff`` share.

:func:`sniff` answers a :class:`Sniffed`: a generic kind fpeval itself reads (an fpeval
``dataset`` .npz, a fused ``model`` .npz, a torch ``checkpoint``, a framework
``prediction_pickle``, a plain ``npz`` of arrays, ``points``) or one of a protocol's
:attr:`~fpeval.protocols.base.ScoringProtocol.file_kinds`, as that protocol's
:meth:`~fpeval.protocols.base.ScoringProtocol.sniff` says. The order:

1. exact container signatures: a zip holding ``meta.npy`` (``dataset``) or
   ``__fpeval_meta__.npy`` (``model``); a ``.npy`` array (``points``); a pickle or torch zip
   (``prediction_pickle`` when it holds a Det3D / OpenPCDet prediction structure, else
   ``checkpoint``);
2. every protocol's ``sniff``, in registry order (the first that answers wins; a protocol's
   test must be strict: e.g. Waymo's Objects test chains the first 1000 protobuf records to
   the end of the file);
3. the weak fallbacks: another zip of ``.npy`` members (``npz``), raw float32 x 5 points
   (size a multiple of 20 bytes).

The suffix is never trusted. Answers are cached by (path, size, mtime).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from fpeval import filetype
from fpeval.errors import InputError

#: the generic kinds, and what each is
GENERIC_KINDS = {
    "dataset": "fpeval .npz (ground truth or predictions)",
    "model": "fused model.npz (fpeval export-weights)",
    "npz": "npz archive of arrays (e.g. infer --dump-raw)",
    "checkpoint": "torch checkpoint (.pth, zip or legacy pickle)",
    "prediction_pickle": "framework predictions (Det3D prediction.pkl / OpenPCDet result.pkl / mmdetection3d results.pkl)",
    "info_pickle": "framework info pickle (Det3D / mmdetection3d infos): ground truth and the inference dataset",
    "points": "point cloud (.bin float32 x 5, or .npy N x C)",
}
#: pickles (and torch zips): a prediction pickle, or one the reader must look at to say why not
PICKLE_KINDS = ("prediction_pickle", "checkpoint", "info_pickle")
#: how many first bytes a protocol's sniff sees
HEAD_BYTES = 1 << 16
POINT_BIN_BYTES = 20  # nuScenes .bin: float32 x, y, z, intensity, ring


@dataclass(frozen=True)
class Sniffed:
    """What :func:`sniff` found: ``kind`` (a generic kind or a protocol's file kind), the
    ``protocol`` owning it (None for generic kinds), its description, the sides it can hold,
    whether it is read against the ground truth, and whether it is a folder."""

    path: Path
    kind: str
    protocol: str | None
    description: str
    roles: tuple[str, ...] = ()
    needs_gt: bool = False
    folder: bool = False

    @property
    def read_against_gt(self) -> bool:
        """Predictions read against the ground truth: a kind that needs it, or any pickle (a
        framework prediction pickle; for another pickle the pickle reader says what is wrong)."""
        return self.needs_gt or self.kind in PICKLE_KINDS


_CACHE: dict[tuple[str, int, int], Sniffed] = {}


def forget() -> None:
    """Drop cached answers (the registry changed)."""
    _CACHE.clear()


def _generic(path: Path, kind: str) -> Sniffed:
    roles = {"dataset": ("gt", "pred"), "prediction_pickle": ("pred",), "info_pickle": ("gt",)}.get(kind, ())
    return Sniffed(path, kind, None, GENERIC_KINDS[kind], roles, needs_gt=kind == "prediction_pickle")


def _of_protocol(path: Path, head: bytes) -> Sniffed | None:
    from fpeval import protocols

    for proto in protocols.all_protocols():
        name = proto.sniff(path, head)
        if name is not None:
            k = proto.file_kind(name)
            return Sniffed(path, k.name, proto.name, k.description, tuple(k.roles), k.needs_gt, k.folder)
    return None


def framework_of_pickle(path: Path) -> tuple[str | None, object]:
    """``(kind, object)`` of a pickle through the restricted unpickler: the
    :data:`fpeval.converters.pickle_kinds.KINDS` key (the one place that tells the layouts
    apart), None when it is no framework file (a checkpoint, or a pickle it refuses)."""
    from fpeval.converters.framework_pickles import load_pickle
    from fpeval.converters.pickle_kinds import kind_of

    try:
        obj = load_pickle(str(path), "pickle")
    except InputError:
        return None, None
    return kind_of(obj), obj


def _pickle(path: Path) -> Sniffed:
    from fpeval.converters.pickle_kinds import (
        INFO_KINDS,
        PREDICTION_KINDS,
        describe,
        looks_like_state_dict,
    )

    kind, obj = framework_of_pickle(path)
    if kind in PREDICTION_KINDS:
        return _generic(path, "prediction_pickle")
    if kind in INFO_KINDS:
        from fpeval.converters.framework_infos import info_dataset

        info_dataset(path, obj=obj)  # built now from the object in hand: the GT loader then finds it
        return _generic(path, "info_pickle")
    if obj is not None and not looks_like_state_dict(obj):
        raise InputError(str(path), f"a pickle fpeval does not read ({describe(obj)}): not a framework prediction or "
                                    "info pickle fpeval knows, nor a checkpoint")
    return _generic(path, "checkpoint")


def sniff(path: str | os.PathLike[str]) -> Sniffed:
    """What ``path`` is, by content (see the module docstring). InputError naming the file
    when it is missing, empty, or nothing fpeval or a registered protocol reads."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise InputError(str(p), "no such file or folder") from None
    except PermissionError:
        raise InputError(str(p), "permission denied") from None
    key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    found = _CACHE.get(key)
    if found is None:
        found = _sniff(p, st.st_size)
        _CACHE[key] = found
    return found if found.path == p else Sniffed(p, *(getattr(found, f) for f in
                                                       ("kind", "protocol", "description", "roles", "needs_gt", "folder")))


def _sniff(p: Path, size: int) -> Sniffed:
    if p.is_dir():
        found = _of_protocol(p, b"")
        if found is not None:
            return found
        from fpeval import protocols

        wanted = [k.description for pr in protocols.all_protocols() for k in pr.file_kinds if k.folder]
        raise InputError(str(p), f"a folder fpeval does not read (not {' nor '.join(wanted) or 'a folder any protocol reads'})")
    head = filetype.read_head(p, HEAD_BYTES)
    kind = filetype.guess(head)
    if kind == "empty":
        raise InputError(str(p), "empty file")
    if kind == "npy":
        return _generic(p, "points")
    if kind == "pickle":
        return _pickle(p)
    names: list[str] = []
    if kind == "zip":
        import zipfile

        try:
            with zipfile.ZipFile(p) as zf:
                names = zf.namelist()
        except (zipfile.BadZipFile, OSError) as exc:
            raise InputError(str(p), f"not a readable zip archive ({exc})") from None
        if "meta.npy" in names:
            return _generic(p, "dataset")
        if "__fpeval_meta__.npy" in names:
            return _generic(p, "model")
        if any(n.endswith("data.pkl") for n in names):
            return _pickle(p)
    found = _of_protocol(p, head)
    if found is not None:
        return found
    if kind == "zip":
        if names and all(n.endswith(".npy") for n in names):
            return _generic(p, "npz")
        raise InputError(str(p), "a zip archive fpeval does not read (no .npy members, no torch data.pkl)")
    if kind == "json":
        raise InputError(str(p), "JSON, but not a file fpeval reads (no protocol recognises it)")
    if kind == "text":
        raise InputError(str(p), "text, not a file fpeval reads")
    if size % POINT_BIN_BYTES == 0:
        return _generic(p, "points")
    raise InputError(str(p), f"binary data fpeval does not recognise ({size} bytes: not an npz, nor a file a protocol "
                             f"reads, nor float32 x 5 points)")


def sniff_all(paths: list[Path]) -> Sniffed:
    """The one kind of several paths read together (e.g. Waymo shards); InputError when they differ."""
    if not paths:
        raise InputError(None, "nothing to read: no path given")
    first = sniff(paths[0])
    for p in paths[1:]:
        other = sniff(p)
        if (other.kind, other.protocol) != (first.kind, first.protocol):
            raise InputError(str(p), f"is {other.description} but {paths[0]} is {first.description}: read them separately")
    return first
