"""Torch-free reading of official Det3D checkpoints: a restricted unpickler, no code ever runs.

:func:`read_state_dict` accepts

* a ``torch.save`` zip checkpoint (torch >= 1.6): ``<archive>/data.pkl`` + ``<archive>/data/<key>``;
* a legacy (pre-1.6, or ``_use_new_zipfile_serialization=False``) checkpoint: magic number,
  protocol version and sys-info pickles, the object pickle, the sorted storage keys, then each
  storage as an int64 element count followed by its raw bytes.

The checkpoint pickle is read by :class:`_RestrictedUnpickler`, which resolves only the globals a
state dict needs (docs/model.md lists them) and refuses every other global *by name, before it is
imported or called*: a checkpoint never runs code. Tensors become NumPy arrays without torch.
Checking the state dict against a config and fusing it is :mod:`fpeval.model.fusion`.
"""

from __future__ import annotations

import io
import os
import pickle
import struct
import zipfile
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from fpeval.errors import InputError

LEGACY_MAGIC_NUMBER = 0x1950A86A20F9469CFC6C
LEGACY_PROTOCOL_VERSION = 1001


class CheckpointError(InputError):
    """A checkpoint (or model.npz) that cannot be read, is unsafe, or does not fit the config."""


# --------------------------------------------------------------------------------------------
# restricted unpickler
# --------------------------------------------------------------------------------------------

_STORAGE_DTYPES = {
    "FloatStorage": "f4",
    "DoubleStorage": "f8",
    "HalfStorage": "f2",
    "LongStorage": "i8",
    "IntStorage": "i4",
}
_NUMPY_SCALAR_DTYPES = {"b1", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "f2", "f4", "f8"}


@dataclass(frozen=True)
class _StorageType:
    name: str
    dtype: str


class _Storage:
    """A storage referenced by a persistent id; its bytes are read on demand."""

    def __init__(self, key: str, dtype: str, numel: int) -> None:
        self.key, self.dtype, self.numel = key, dtype, numel


class _TensorRef:
    """A tensor to be materialised once the storages are known (legacy storages follow the pickle)."""

    def __init__(self, storage: _Storage, offset: int, size: tuple, stride: tuple) -> None:
        self.storage, self.offset, self.size, self.stride = storage, offset, size, stride


def _rebuild_tensor_v2(storage: Any, storage_offset: Any, size: Any, stride: Any, requires_grad: Any = False,
                       backward_hooks: Any = None, metadata: Any = None) -> _TensorRef:
    if not isinstance(storage, _Storage):
        raise pickle.UnpicklingError("tensor without a storage")
    size, stride = tuple(size), tuple(stride)
    if not all(isinstance(v, int) and v >= 0 for v in (storage_offset, *size, *stride)) or len(size) != len(stride):
        raise pickle.UnpicklingError("tensor with an invalid size / stride / offset")
    return _TensorRef(storage, storage_offset, size, stride)


def _rebuild_parameter(data: Any, requires_grad: Any = False, backward_hooks: Any = None) -> Any:
    return data


class _NumpyDtype:
    """Stand-in for ``numpy.dtype`` in optimizer hyper-parameters: numeric types only."""

    def __init__(self, name: Any, align: Any = False, copy: Any = False) -> None:
        if name not in _NUMPY_SCALAR_DTYPES:
            raise pickle.UnpicklingError(f"numpy dtype {name!r} is not allowed")
        self.name = name
        self.byteorder = "<"

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) > 1 and state[1] in ("<", ">", "|", "="):
            self.byteorder = state[1]


def _numpy_scalar(dtype: Any, data: Any = None) -> Any:
    """Stand-in for ``numpy.core.multiarray.scalar``: a numeric NumPy scalar from raw bytes."""
    if not isinstance(dtype, _NumpyDtype) or not isinstance(data, bytes):
        raise pickle.UnpicklingError("numpy scalar with unexpected arguments")
    order = "<" if dtype.byteorder in ("|", "=") else dtype.byteorder
    arr = np.frombuffer(data, dtype=np.dtype(order + dtype.name))
    if arr.size != 1:
        raise pickle.UnpicklingError("numpy scalar of the wrong size")
    return arr[0].item()


def _codecs_encode(text: Any, encoding: Any = "utf-8") -> bytes:
    """Stand-in for ``_codecs.encode``: protocol-2 pickles write bytes as latin-1 text."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError("_codecs.encode with unexpected arguments")
    return text.encode("latin1")


# Every global a Det3D FastPillars checkpoint may reference (spec section 11.2). Anything else is
# refused by name in find_class: it is never imported, so it can never run.
ALLOWED_GLOBALS: dict[tuple[str, str], Any] = {
    ("collections", "OrderedDict"): OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    **{("torch", name): _StorageType(name, dt) for name, dt in _STORAGE_DTYPES.items()},
    ("numpy.core.multiarray", "scalar"): _numpy_scalar,
    ("numpy._core.multiarray", "scalar"): _numpy_scalar,
    ("numpy", "dtype"): _NumpyDtype,
    ("_codecs", "encode"): _codecs_encode,
}


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle names a global outside :data:`ALLOWED_GLOBALS`."""

    def __init__(self, module: str, name: str) -> None:
        self.global_name = f"{module}.{name}"
        super().__init__(self.global_name)


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: Any, storages: dict[str, _Storage], legacy: bool) -> None:
        super().__init__(file, encoding="latin1")
        self.storages = storages
        self.legacy = legacy

    def find_class(self, module: str, name: str) -> Any:
        try:
            return ALLOWED_GLOBALS[(module, name)]
        except KeyError:
            raise UnsafePickleError(module, name) from None

    def persistent_load(self, pid: Any) -> Any:
        if not isinstance(pid, tuple) or not pid or pid[0] != "storage":
            raise pickle.UnpicklingError(f"unsupported persistent id {str(pid)[:40]!r}")
        if self.legacy:
            if len(pid) != 6:
                raise pickle.UnpicklingError("malformed storage id")
            _, stype, key, _location, numel, view = pid
            if view is not None:
                raise pickle.UnpicklingError("storage views (pre-1.0 torch) are not supported")
        else:
            if len(pid) != 5:
                raise pickle.UnpicklingError("malformed storage id")
            _, stype, key, _location, numel = pid
        if not isinstance(stype, _StorageType) or not isinstance(numel, int) or numel < 0:
            raise pickle.UnpicklingError("malformed storage id")
        key = str(key)
        st = self.storages.get(key)
        if st is None:
            st = self.storages[key] = _Storage(key, stype.dtype, numel)
        return st


# --------------------------------------------------------------------------------------------
# checkpoint containers
# --------------------------------------------------------------------------------------------


def _unpickle(path: str, data: bytes | io.BufferedIOBase, storages: dict[str, _Storage], legacy: bool) -> Any:
    stream = io.BytesIO(data) if isinstance(data, bytes) else data
    try:
        return _RestrictedUnpickler(stream, storages, legacy).load()
    except UnsafePickleError as exc:
        raise CheckpointError(path, f"refused: the pickle references the global '{exc.global_name}', which a "
                                    "state dict never needs (a checkpoint must not run code)") from None
    except (pickle.UnpicklingError, EOFError, TypeError, ValueError, AttributeError, IndexError,
            KeyError, struct.error, RecursionError, UnicodeDecodeError, OverflowError) as exc:
        raise CheckpointError(path, f"not a readable torch checkpoint ({type(exc).__name__}: {str(exc)[:80]})") from None


def _read_zip_checkpoint(path: str, zf: zipfile.ZipFile, names: list[str]) -> tuple[Any, Callable[[_Storage], np.ndarray]]:
    pkl = [n for n in names if n.endswith("data.pkl") and n.count("/") == 1]
    if len(pkl) != 1:
        raise CheckpointError(path, "not a torch checkpoint: no '<archive>/data.pkl' in the zip")
    root = pkl[0][: -len("data.pkl")]
    byteorder = "little"
    if f"{root}byteorder" in names:
        byteorder = zf.read(f"{root}byteorder").decode("ascii", "replace").strip()
        if byteorder not in ("little", "big"):
            raise CheckpointError(path, f"unknown byteorder record {byteorder!r}")
    storages: dict[str, _Storage] = {}
    obj = _unpickle(path, zf.read(pkl[0]), storages, legacy=False)
    order = "<" if byteorder == "little" else ">"

    def read(st: _Storage) -> np.ndarray:
        name = f"{root}data/{st.key}"
        try:
            raw = zf.read(name)
        except KeyError:
            raise CheckpointError(path, f"storage record '{name}' is missing") from None
        need = st.numel * np.dtype(st.dtype).itemsize
        if len(raw) < need:
            raise CheckpointError(path, f"storage record '{name}' is truncated ({len(raw)} of {need} bytes)")
        return np.frombuffer(raw, dtype=np.dtype(order + st.dtype), count=st.numel)

    return obj, read


def _read_legacy_checkpoint(path: str, f: io.BufferedReader) -> tuple[Any, Callable[[_Storage], np.ndarray]]:
    empty: dict[str, _Storage] = {}
    magic = _unpickle(path, f, empty, legacy=True)
    if magic != LEGACY_MAGIC_NUMBER:
        raise CheckpointError(path, "not a torch checkpoint (no legacy magic number)")
    version = _unpickle(path, f, empty, legacy=True)
    if version != LEGACY_PROTOCOL_VERSION:
        raise CheckpointError(path, f"unsupported legacy torch protocol version {version!r}")
    sys_info = _unpickle(path, f, empty, legacy=True)
    little = not (isinstance(sys_info, dict) and sys_info.get("little_endian") is False)
    storages: dict[str, _Storage] = {}
    obj = _unpickle(path, f, storages, legacy=True)
    keys = _unpickle(path, f, empty, legacy=True)
    if not isinstance(keys, list) or any(str(k) not in storages for k in keys):
        raise CheckpointError(path, "legacy checkpoint: storage key list does not match the pickle")
    order = "<" if little else ">"
    # Each storage: int64 element count, then the raw bytes. Record offsets; read on demand.
    offsets: dict[str, tuple[int, int]] = {}
    pos = f.tell()
    size = os.fstat(f.fileno()).st_size
    for k in keys:
        st = storages[str(k)]
        f.seek(pos)
        head = f.read(8)
        if len(head) != 8:
            raise CheckpointError(path, f"legacy checkpoint is truncated (storage {k})")
        (numel,) = struct.unpack(order + "q", head)
        nbytes = numel * np.dtype(st.dtype).itemsize
        if numel < st.numel or pos + 8 + nbytes > size:
            raise CheckpointError(path, f"legacy checkpoint is truncated (storage {k})")
        offsets[st.key] = (pos + 8, numel)
        pos += 8 + nbytes

    def read(st: _Storage) -> np.ndarray:
        start, numel = offsets[st.key]
        f.seek(start)
        raw = f.read(numel * np.dtype(st.dtype).itemsize)
        return np.frombuffer(raw, dtype=np.dtype(order + st.dtype), count=numel)

    return obj, read


def _materialise(path: str, key: str, ref: _TensorRef, read: Callable[[_Storage], np.ndarray],
                 cache: dict[str, np.ndarray]) -> np.ndarray:
    flat = cache.get(ref.storage.key)
    if flat is None:
        flat = cache[ref.storage.key] = read(ref.storage)
    if any(s == 0 for s in ref.size):
        return np.zeros(ref.size, dtype=flat.dtype.newbyteorder("="))
    last = ref.offset + sum((n - 1) * s for n, s in zip(ref.size, ref.stride, strict=True))
    if last >= flat.size:
        raise CheckpointError(path, "tensor exceeds its storage", field=key)
    view = np.lib.stride_tricks.as_strided(
        flat[ref.offset:], shape=ref.size, strides=tuple(s * flat.itemsize for s in ref.stride), writeable=False)
    return np.array(view, dtype=flat.dtype.newbyteorder("="), order="C")


def read_state_dict(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The state dict of a torch checkpoint as NumPy arrays (``module.`` prefix stripped).

    Accepts the Det3D layout ``{"meta", "state_dict", ...}`` or a bare state dict, in the zip or
    the legacy format. Only the state dict's storages are read (the optimizer's are skipped).
    """
    p = str(path)
    try:
        with open(p, "rb") as f:
            head = f.read(4)
            f.seek(0)
            if head == b"PK\x03\x04":
                try:
                    zf = zipfile.ZipFile(f)
                    names = zf.namelist()
                except (zipfile.BadZipFile, OSError, EOFError) as exc:
                    raise CheckpointError(p, f"truncated or corrupt zip ({exc})") from None
                with zf:
                    obj, read = _read_zip_checkpoint(p, zf, names)
                    return _extract_state_dict(p, obj, read)
            if head[:1] == b"\x80":
                obj, read = _read_legacy_checkpoint(p, f)  # type: ignore[arg-type]
                return _extract_state_dict(p, obj, read)
    except zipfile.BadZipFile as exc:
        raise CheckpointError(p, f"truncated or corrupt zip ({exc})") from None
    except FileNotFoundError:
        raise CheckpointError(p, "no such file") from None
    except IsADirectoryError:
        raise CheckpointError(p, "is a directory, not a checkpoint") from None
    raise CheckpointError(p, "not a checkpoint: neither a torch zip / legacy file nor an fpeval model.npz")


def _extract_state_dict(path: str, obj: Any, read: Callable[[_Storage], np.ndarray]) -> dict[str, np.ndarray]:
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
    cache: dict[str, np.ndarray] = {}
    for k, v in sd.items():
        name = k[7:] if strip and k.startswith("module.") else k
        if not isinstance(v, _TensorRef):
            raise CheckpointError(path, f"state dict entry is a {type(v).__name__}, not a tensor", field=name)
        out[name] = _materialise(path, name, v, read, cache)
    return out
