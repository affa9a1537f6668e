"""Torch-free reading of official Det3D checkpoints: a restricted unpickler, no code ever runs.

:func:`read_state_dict` accepts

* a ``torch.save`` zip checkpoint (torch >= 1.6): ``<archive>/data.pkl`` + ``<archive>/data/<key>``;
* a legacy (pre-1.6, or ``_use_new_zipfile_serialization=False``) checkpoint: magic number,
  protocol version and sys-info pickles, the object pickle, the sorted storage keys, then each
  storage as an int64 element count followed by its raw bytes.

The checkpoint pickle is read by :class:`fpeval.torchpickle.RestrictedUnpickler`, which resolves
only the globals a state dict needs (:data:`ALLOWED_GLOBALS`, listed in docs/model.md) and refuses
every other global *by name, before it is imported or called*: a checkpoint never runs code. Tensors become NumPy arrays without torch.
Checking the state dict against a config and fusing it is :mod:`fpeval.model.fusion`.
"""

from __future__ import annotations

import io
import os
import zipfile
from collections.abc import Callable
from typing import Any

import numpy as np

from fpeval.errors import InputError
from fpeval.torchpickle import (
    CHECKPOINT_GLOBALS,
    LEGACY_MAGIC_NUMBER,
    LEGACY_PROTOCOL_VERSION,
    Storage,
    TensorRef,
    UnsafePickleError,
    materialise,
    open_zip,
    read_legacy,
    read_zip,
)

__all__ = ["ALLOWED_GLOBALS", "LEGACY_MAGIC_NUMBER", "LEGACY_PROTOCOL_VERSION", "CheckpointError",
           "UnsafePickleError", "read_state_dict"]

#: Every global a Det3D FastPillars checkpoint may reference (spec section 11.2); the restricted
#: unpickler itself lives in the leaf :mod:`fpeval.torchpickle` (shared with the prediction readers).
ALLOWED_GLOBALS = CHECKPOINT_GLOBALS


class CheckpointError(InputError):
    """A checkpoint (or model.npz) that cannot be read, is unsafe, or does not fit the config."""


def _read_zip_checkpoint(path: str, zf: zipfile.ZipFile, names: list[str]) -> tuple[Any, Callable[[Storage], np.ndarray]]:
    return read_zip(path, zf, names, CheckpointError)


def _read_legacy_checkpoint(path: str, f: io.BufferedReader) -> tuple[Any, Callable[[Storage], np.ndarray]]:
    return read_legacy(path, f, os.fstat(f.fileno()).st_size, CheckpointError, allowed=CHECKPOINT_GLOBALS)


def read_state_dict(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The state dict of a torch checkpoint as NumPy arrays (``module.`` prefix stripped).

    Accepts the Det3D layout ``{"meta", "state_dict", ...}`` or a bare state dict, in the zip or
    the legacy format. Only the state dict's storages are read (the optimizer's are skipped).
    """
    p = str(path)
    try:
        with open(p, "rb") as f:
            archive = open_zip(p, f, CheckpointError)
            if archive is not None:
                zf, names = archive
                with zf:
                    obj, read = _read_zip_checkpoint(p, zf, names)
                    return _extract_state_dict(p, obj, read)
            if f.read(1) == b"\x80":
                f.seek(0)
                obj, read = _read_legacy_checkpoint(p, f)  # type: ignore[arg-type]
                return _extract_state_dict(p, obj, read)
    except zipfile.BadZipFile as exc:
        raise CheckpointError(p, f"truncated or corrupt zip ({exc})") from None
    except FileNotFoundError:
        raise CheckpointError(p, "no such file") from None
    except IsADirectoryError:
        raise CheckpointError(p, "is a directory, not a checkpoint") from None
    raise CheckpointError(p, "not a checkpoint: neither a torch zip / legacy file nor an fpeval model.npz")


def _extract_state_dict(path: str, obj: Any, read: Callable[[Storage], np.ndarray]) -> dict[str, np.ndarray]:
    if isinstance(obj, dict) and "state_dict" in obj:
        sd = obj["state_dict"]
    else:
        sd = obj
    if not isinstance(sd, dict) or not sd:
        raise CheckpointError(path, "no state dict found (expected {'state_dict': ...} or a bare OrderedDict of tensors)")
    keys = list(sd)
    if not all(isinstance(k, str) for k in keys):
        raise CheckpointError(path, "state dict keys are not all strings")
    strip = keys[0].startswith("module.")  # as Det3D's load_checkpoint: decided by the first key
    out: dict[str, np.ndarray] = {}
    cache: dict[int, np.ndarray] = {}
    for k, v in sd.items():
        name = k[7:] if strip and k.startswith("module.") else k
        if not isinstance(v, TensorRef):
            raise CheckpointError(path, f"state dict entry is a {type(v).__name__}, not a tensor", field=name)
        out[name] = materialise(path, name, v, read, cache, CheckpointError)
    return out
