"""Torch-free reading of pickles that hold torch tensors or NumPy arrays: a restricted unpickler.

Shared by the checkpoint reader (:mod:`fpeval.model.checkpoint`) and the converters of framework
prediction files (Det3D ``prediction.pkl``, OpenPCDet ``result.pkl``). No code in a file ever
runs: :class:`RestrictedUnpickler` resolves only the globals of an explicit table (each mapped to an
fpeval stand-in) and refuses every other global *by name, before it is imported or called*.

Containers (:func:`load`):

* a ``torch.save`` zip (torch >= 1.6): ``<archive>/data.pkl`` + ``<archive>/data/<key>``;
* a legacy ``torch.save`` file (magic number, protocol version, sys info, the object pickle, the
  storage keys, then each storage as an int64 element count and its raw bytes);
* a plain ``pickle.dump`` file. Torch tensors pickled by plain pickle go through
  ``Tensor.__reduce_ex__``: ``torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)``
  with each storage inline as ``torch.storage._load_from_bytes(<a legacy torch.save of it>)``.

Tensors become NumPy arrays from their storages (offset, size and stride honoured); NumPy arrays
pickled by NumPy (``_reconstruct`` + ``__setstate__``, or ``_frombuffer`` under protocol 5) are
rebuilt from their raw bytes, numeric / bool / fixed-width string dtypes only (never ``object``).
"""

from __future__ import annotations

import io
import pickle
import pickletools
import re
import struct
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from fpeval.errors import InputError

LEGACY_MAGIC_NUMBER = 0x1950A86A20F9469CFC6C
LEGACY_PROTOCOL_VERSION = 1001

ErrorFactory = Callable[..., InputError]

# --------------------------------------------------------------------------------------------
# stand-ins
# --------------------------------------------------------------------------------------------

CHECKPOINT_STORAGE_DTYPES = {
    "FloatStorage": "f4",
    "DoubleStorage": "f8",
    "HalfStorage": "f2",
    "LongStorage": "i8",
    "IntStorage": "i4",
}
PREDICTION_STORAGE_DTYPES = {
    **CHECKPOINT_STORAGE_DTYPES,
    "ShortStorage": "i2",
    "CharStorage": "i1",
    "ByteStorage": "u1",
    "BoolStorage": "b1",
}
_NUMPY_SCALAR_DTYPES = {"b1", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "f2", "f4", "f8"}
_NUMPY_ARRAY_DTYPES = _NUMPY_SCALAR_DTYPES | {"?", "bool", "int8", "int16", "int32", "int64", "uint8", "uint16",
                                             "uint32", "uint64", "float16", "float32", "float64"}
_STRING_DTYPE = re.compile(r"^[US]\d+$")


@dataclass(frozen=True)
class StorageType:
    name: str
    dtype: str


class Storage:
    """A storage: referenced by a persistent id (bytes read on demand) or inline (``data`` set)."""

    def __init__(self, key: str, dtype: str, numel: int, data: np.ndarray | None = None) -> None:
        self.key, self.dtype, self.numel, self.data = key, dtype, numel, data


class TensorRef:
    """A tensor to be materialised once the storages are known (legacy storages follow the pickle)."""

    def __init__(self, storage: Storage, offset: int, size: tuple, stride: tuple) -> None:
        self.storage, self.offset, self.size, self.stride = storage, offset, size, stride


def _rebuild_tensor_v2(storage: Any, storage_offset: Any, size: Any, stride: Any, requires_grad: Any = False,
                       backward_hooks: Any = None, metadata: Any = None) -> TensorRef:
    if not isinstance(storage, Storage):
        raise pickle.UnpicklingError("tensor without a storage")
    size, stride = tuple(size), tuple(stride)
    if not all(isinstance(v, int) and v >= 0 for v in (storage_offset, *size, *stride)) or len(size) != len(stride):
        raise pickle.UnpicklingError("tensor with an invalid size / stride / offset")
    return TensorRef(storage, storage_offset, size, stride)


def _rebuild_parameter(data: Any, requires_grad: Any = False, backward_hooks: Any = None) -> Any:
    return data


class NumpyDtype:
    """Stand-in for ``numpy.dtype``: numeric types only (checkpoints), or with ``strings`` also
    fixed-width ``U<n>`` / ``S<n>`` (prediction files). ``object`` is never allowed."""

    allowed = _NUMPY_SCALAR_DTYPES
    strings = False

    def __init__(self, name: Any, align: Any = False, copy: Any = False) -> None:
        if not isinstance(name, str) or not (name in self.allowed or (self.strings and _STRING_DTYPE.match(name))):
            raise pickle.UnpicklingError(f"numpy dtype {name!r} is not allowed")
        self.name = name
        self.byteorder = "<"

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) > 1 and state[1] in ("<", ">", "|", "="):
            self.byteorder = state[1]

    def numpy(self) -> np.dtype:
        dt = np.dtype(self.name)  # an allowed name: numeric, bool or fixed-width string
        return dt.newbyteorder("<" if self.byteorder in ("|", "=") else self.byteorder)


class _ArrayDtype(NumpyDtype):
    allowed = _NUMPY_ARRAY_DTYPES
    strings = True


def _numpy_scalar(dtype: Any, data: Any = None) -> Any:
    """Stand-in for ``numpy.core.multiarray.scalar``: a scalar from raw bytes, as a Python value."""
    if not isinstance(dtype, NumpyDtype) or not isinstance(data, bytes):
        raise pickle.UnpicklingError("numpy scalar with unexpected arguments")
    arr = np.frombuffer(data, dtype=dtype.numpy())
    if arr.size != 1:
        raise pickle.UnpicklingError("numpy scalar of the wrong size")
    return arr[0].item()


def _codecs_encode(text: Any, encoding: Any = "utf-8") -> bytes:
    """Stand-in for ``_codecs.encode``: protocol-2 pickles write bytes as latin-1 text."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError("_codecs.encode with unexpected arguments")
    return text.encode("latin1")


def _empty_bytes(*args: Any) -> bytes:
    """Stand-in for ``bytes``: protocol-2 pickles write ``b''`` as ``__builtin__.bytes()``."""
    if args:
        raise pickle.UnpicklingError("bytes() with arguments")
    return b""


class _NdarrayType:
    """Marker for ``numpy.ndarray`` (only ever the first argument of ``_reconstruct``)."""


_NDARRAY = _NdarrayType()


class ArrayStub:
    """A NumPy array being unpickled: ``_reconstruct`` makes it, ``__setstate__`` fills it."""

    def __init__(self) -> None:
        self.array: np.ndarray | None = None

    def __setstate__(self, state: Any) -> None:
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise pickle.UnpicklingError("numpy array with an unexpected state")
        if len(state) == 5:
            state = state[1:]
        shape, dtype, fortran, raw = state
        if not isinstance(dtype, NumpyDtype):
            raise pickle.UnpicklingError("numpy array without an allowed dtype")
        if isinstance(raw, str):  # protocol 0-2 pickles of Python-2 era
            raw = raw.encode("latin1")
        if not isinstance(raw, (bytes, bytearray)):
            raise pickle.UnpicklingError("numpy array with non-raw data (object arrays are not allowed)")
        self.array = _array_from_bytes(raw, dtype.numpy(), shape, "F" if fortran else "C")


def _array_from_bytes(raw: Any, dtype: np.dtype, shape: Any, order: str) -> np.ndarray:
    shape = tuple(shape)
    if not all(isinstance(v, int) and v >= 0 for v in shape):
        raise pickle.UnpicklingError("numpy array with an invalid shape")
    n = int(np.prod(shape, dtype=np.int64)) if shape else 1
    if len(raw) != n * dtype.itemsize:
        raise pickle.UnpicklingError(f"numpy array data of {len(raw)} bytes for shape {shape} of {dtype}")
    flat = np.frombuffer(bytes(raw), dtype=dtype, count=n)
    if dtype.kind == "U" and flat.size and flat.view(dtype.byteorder + "u4" if dtype.byteorder in "<>" else "u4").max() > 0x10FFFF:
        raise pickle.UnpicklingError("numpy string array with code points beyond U+10FFFF")
    return np.array(flat.reshape(shape, order=order), dtype=dtype.newbyteorder("="), order="C")


def _reconstruct(cls: Any, shape: Any = (0,), dtype_code: Any = b"b") -> ArrayStub:
    if cls is not _NDARRAY:
        raise pickle.UnpicklingError("numpy _reconstruct of a type other than ndarray")
    return ArrayStub()


def _frombuffer(buf: Any, dtype: Any, shape: Any, order: Any) -> np.ndarray:
    """Stand-in for ``numpy.core.numeric._frombuffer`` (protocol-5 pickles, buffers in band)."""
    if isinstance(buf, pickle.PickleBuffer):
        buf = buf.raw()
    if not isinstance(buf, (bytes, bytearray, memoryview)) or not isinstance(dtype, NumpyDtype) or order not in ("C", "F"):
        raise pickle.UnpicklingError("numpy _frombuffer with unexpected arguments")
    return _array_from_bytes(bytes(buf), dtype.numpy(), shape, order)


def _path(*parts: Any) -> str:
    """Stand-in for ``pathlib.PosixPath`` / ``WindowsPath`` (Det3D metadata): the joined string."""
    if not all(isinstance(p, str) for p in parts):
        raise pickle.UnpicklingError("path with non-string parts")
    return "/".join(parts).replace("//", "/") if parts else "."


class _LoadFromBytes:
    """Stand-in for ``torch.storage._load_from_bytes``: a storage pickled inline by plain pickle."""

    def __init__(self, source: str, error: ErrorFactory, storage_dtypes: Mapping[str, str]) -> None:
        self.source, self.error, self.storage_dtypes = source, error, storage_dtypes

    def __call__(self, blob: Any) -> Storage:
        if not isinstance(blob, bytes):
            raise pickle.UnpicklingError("_load_from_bytes without bytes")
        stream = io.BytesIO(blob)
        obj, read = read_legacy(self.source, stream, len(blob), self.error, self.storage_dtypes,
                                what="tensor storage (torch.storage._load_from_bytes)",
                                why="a pickled storage never needs (a results file must not run code)")
        if not isinstance(obj, Storage):
            raise pickle.UnpicklingError("_load_from_bytes did not hold a storage")
        obj.data = read(obj)
        return obj


class PickledObject:
    """Stand-in for an allowed framework class (mmdetection3d's box types and ``Box3DMode``).

    Nothing of the framework runs: an instance pickled by ``object.__reduce_ex__`` (``NEWOBJ`` +
    ``BUILD``) keeps its state dict in :attr:`state`; an enum member pickled as ``Class(value)``
    keeps the value in :attr:`args`. The class object itself (e.g. mmdetection3d's
    ``box_type_3d`` metainfo) stays the stand-in class, named by :attr:`global_name`.
    """

    global_name = ""
    args: tuple = ()
    state: Any = None

    def __init__(self, *args: Any) -> None:
        if not all(isinstance(a, (int, str)) for a in args):
            raise pickle.UnpicklingError(f"{self.global_name}() with unexpected arguments")
        self.args = args

    def __setstate__(self, state: Any) -> None:
        if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
            raise pickle.UnpicklingError(f"{self.global_name} with an unexpected state")
        self.state = state


def _object_type(module: str, name: str) -> type[PickledObject]:
    return type(name, (PickledObject,), {"global_name": f"{module}.{name}", "__module__": __name__})


#: mmdetection3d classes a results / info pickle may reference: the box types (1.x
#: ``mmdet3d.structures.bbox_3d``, 0.x ``mmdet3d.core.bbox.structures``) and the box-mode enum.
MMDET3D_CLASSES = ("LiDARInstance3DBoxes", "CameraInstance3DBoxes", "DepthInstance3DBoxes", "Box3DMode")
_MMDET3D_MODULES = {
    "LiDARInstance3DBoxes": "lidar_box3d", "CameraInstance3DBoxes": "cam_box3d",
    "DepthInstance3DBoxes": "depth_box3d", "Box3DMode": "box_3d_mode",
}
MMDET3D_GLOBALS: dict[tuple[str, str], type[PickledObject]] = {
    (f"{pkg}.{_MMDET3D_MODULES[cls]}", cls): _object_type(f"{pkg}.{_MMDET3D_MODULES[cls]}", cls)
    for pkg in ("mmdet3d.structures.bbox_3d", "mmdet3d.core.bbox.structures") for cls in MMDET3D_CLASSES
}


def _globals(storage_dtypes: Mapping[str, str]) -> dict[tuple[str, str], Any]:
    return {("torch", name): StorageType(name, dt) for name, dt in storage_dtypes.items()}


# Every global a Det3D FastPillars checkpoint may reference (spec section 11.2).
CHECKPOINT_GLOBALS: dict[tuple[str, str], Any] = {
    ("collections", "OrderedDict"): OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    **_globals(CHECKPOINT_STORAGE_DTYPES),
    ("numpy.core.multiarray", "scalar"): _numpy_scalar,
    ("numpy._core.multiarray", "scalar"): _numpy_scalar,
    ("numpy", "dtype"): NumpyDtype,
    ("_codecs", "encode"): _codecs_encode,
}

# Every global a framework pickle may reference (Det3D prediction.pkl and infos, OpenPCDet
# result.pkl, mmdetection3d results and infos): tensors (inline storages of plain pickle, or
# torch.save containers), NumPy arrays and scalars of numpy 1 and 2, Det3D's pathlib metadata,
# mmdetection3d's box types and box-mode enum (stand-ins that only record their state). ``torch.storage._load_from_bytes`` is added per file (it needs the
# file name for its errors).
PREDICTION_GLOBALS: dict[tuple[str, str], Any] = {
    ("collections", "OrderedDict"): OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    **_globals(PREDICTION_STORAGE_DTYPES),
    **{(mod, "scalar"): _numpy_scalar for mod in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{(mod, "_reconstruct"): _reconstruct for mod in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{(mod, "_frombuffer"): _frombuffer for mod in ("numpy.core.numeric", "numpy._core.numeric")},
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): _ArrayDtype,
    ("_codecs", "encode"): _codecs_encode,
    **{(mod, "bytes"): _empty_bytes for mod in ("builtins", "__builtin__")},
    **{(mod, cls): _path for mod in ("pathlib", "pathlib._local") for cls in ("PosixPath", "WindowsPath", "PurePosixPath", "PureWindowsPath", "Path")},
    **MMDET3D_GLOBALS,
}
LOAD_FROM_BYTES = ("torch.storage", "_load_from_bytes")


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle names a global outside the allowed table."""

    def __init__(self, module: str, name: str) -> None:
        self.global_name = f"{module}.{name}"
        super().__init__(self.global_name)


class RestrictedUnpickler(pickle.Unpickler):
    """``find_class`` answers only from ``allowed``; persistent ids name torch storages."""

    def __init__(self, file: Any, storages: dict[str, Storage], legacy: bool,
                 allowed: Mapping[tuple[str, str], Any] = CHECKPOINT_GLOBALS) -> None:
        super().__init__(file, encoding="latin1")
        self.storages = storages
        self.legacy = legacy
        self.allowed = allowed

    def find_class(self, module: str, name: str) -> Any:
        try:
            return self.allowed[(module, name)]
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
        if not isinstance(stype, StorageType) or not isinstance(numel, int) or numel < 0:
            raise pickle.UnpicklingError("malformed storage id")
        key = str(key)
        st = self.storages.get(key)
        if st is None:
            st = self.storages[key] = Storage(key, stype.dtype, numel)
        return st


_PRESCAN_BYTES = 64 << 20  # pickles up to this size have their opcodes walked before loading
_READ_ERRORS = (pickle.UnpicklingError, EOFError, TypeError, ValueError, AttributeError, IndexError,
                KeyError, struct.error, RecursionError, UnicodeDecodeError, OverflowError, MemoryError)


def unpickle(path: str, data: bytes | io.IOBase, storages: dict[str, Storage], legacy: bool, error: ErrorFactory,
             allowed: Mapping[tuple[str, str], Any] = CHECKPOINT_GLOBALS, what: str = "torch checkpoint",
             why: str = "a state dict never needs (a checkpoint must not run code)") -> Any:
    """One pickle from ``data``; refused globals and unreadable bytes become ``error(path, ...)``."""
    stream = io.BytesIO(data) if isinstance(data, bytes) else data
    raw = data if isinstance(data, bytes) else None
    if isinstance(data, io.BytesIO):
        with data.getbuffer() as view:
            if view.nbytes - data.tell() <= _PRESCAN_BYTES:
                raw = bytes(view[data.tell():])
    if raw is not None and len(raw) <= _PRESCAN_BYTES:
        # A length field larger than the file (e.g. a damaged BYTEARRAY8) makes the C unpickler
        # allocate it and, on MemoryError, print a SystemError line of its own: walk the opcodes
        # first (pickletools only slices, never allocates) and refuse such a file.
        try:
            for _ in pickletools.genops(raw):
                pass
        except (ValueError, EOFError) as exc:
            raise error(path, f"not a readable {what} (truncated or corrupt: {str(exc)[:80]})") from None
    try:
        return RestrictedUnpickler(stream, storages, legacy, allowed).load()
    except UnsafePickleError as exc:
        raise error(path, f"refused: the pickle references the global '{exc.global_name}', which {why}") from None
    except InputError:
        raise
    except _READ_ERRORS as exc:
        raise error(path, f"not a readable {what} ({type(exc).__name__}: {str(exc)[:80]})") from None


# --------------------------------------------------------------------------------------------
# torch.save containers
# --------------------------------------------------------------------------------------------

StorageReader = Callable[[Storage], np.ndarray]


def read_zip(path: str, zf: zipfile.ZipFile, names: list[str], error: ErrorFactory,
             allowed: Mapping[tuple[str, str], Any] = CHECKPOINT_GLOBALS, **unpickle_kw: Any) -> tuple[Any, StorageReader]:
    """The object of a ``torch.save`` zip and a reader of its storages."""
    pkl = [n for n in names if n.endswith("data.pkl") and n.count("/") == 1]
    if len(pkl) != 1:
        raise error(path, f"not a {unpickle_kw.get('what', 'torch checkpoint')}: no '<archive>/data.pkl' in the zip")
    root = pkl[0][: -len("data.pkl")]
    byteorder = "little"
    if f"{root}byteorder" in names:
        byteorder = zf.read(f"{root}byteorder").decode("ascii", "replace").strip()
        if byteorder not in ("little", "big"):
            raise error(path, f"unknown byteorder record {byteorder!r}")
    storages: dict[str, Storage] = {}
    obj = unpickle(path, zf.read(pkl[0]), storages, False, error, allowed, **unpickle_kw)
    order = "<" if byteorder == "little" else ">"

    def read(st: Storage) -> np.ndarray:
        if st.data is not None:
            return st.data
        name = f"{root}data/{st.key}"
        try:
            raw = zf.read(name)
        except KeyError:
            raise error(path, f"storage record '{name}' is missing") from None
        need = st.numel * np.dtype(st.dtype).itemsize
        if len(raw) < need:
            raise error(path, f"storage record '{name}' is truncated ({len(raw)} of {need} bytes)")
        return np.frombuffer(raw, dtype=np.dtype(order + st.dtype), count=st.numel)

    return obj, read


def read_legacy(path: str, f: io.IOBase, size: int, error: ErrorFactory,
                storage_dtypes: Mapping[str, str] = CHECKPOINT_STORAGE_DTYPES,
                allowed: Mapping[tuple[str, str], Any] | None = None, **unpickle_kw: Any) -> tuple[Any, StorageReader]:
    """The object of a legacy ``torch.save`` stream of ``size`` bytes and a reader of its storages.

    The header pickles and the key list resolve only the storage types; the object pickle uses
    ``allowed`` (default: the storage types alone, which is all a pickled storage needs)."""
    header = _globals(storage_dtypes)
    what = unpickle_kw.get("what", "torch checkpoint")
    empty: dict[str, Storage] = {}
    magic = unpickle(path, f, empty, True, error, header, **unpickle_kw)
    if magic != LEGACY_MAGIC_NUMBER:
        raise error(path, f"not a {what} (no legacy magic number)")
    version = unpickle(path, f, empty, True, error, header, **unpickle_kw)
    if version != LEGACY_PROTOCOL_VERSION:
        raise error(path, f"unsupported legacy torch protocol version {version!r}")
    sys_info = unpickle(path, f, empty, True, error, header, **unpickle_kw)
    little = not (isinstance(sys_info, dict) and sys_info.get("little_endian") is False)
    storages: dict[str, Storage] = {}
    obj = unpickle(path, f, storages, True, error, header if allowed is None else allowed, **unpickle_kw)
    keys = unpickle(path, f, empty, True, error, header, **unpickle_kw)
    if not isinstance(keys, list) or any(str(k) not in storages for k in keys):
        raise error(path, f"legacy {what}: storage key list does not match the pickle")
    order = "<" if little else ">"
    # Each storage: int64 element count, then the raw bytes. Record offsets; read on demand.
    offsets: dict[str, tuple[int, int]] = {}
    pos = f.tell()
    for k in keys:
        st = storages[str(k)]
        f.seek(pos)
        head = f.read(8)
        if len(head) != 8:
            raise error(path, f"legacy {what} is truncated (storage {k})")
        (numel,) = struct.unpack(order + "q", head)
        nbytes = numel * np.dtype(st.dtype).itemsize
        if numel < st.numel or pos + 8 + nbytes > size:
            raise error(path, f"legacy {what} is truncated (storage {k})")
        offsets[st.key] = (pos + 8, numel)
        pos += 8 + nbytes

    def read(st: Storage) -> np.ndarray:
        if st.data is not None:
            return st.data
        start, numel = offsets[st.key]
        f.seek(start)
        raw = f.read(numel * np.dtype(st.dtype).itemsize)
        return np.frombuffer(raw, dtype=np.dtype(order + st.dtype), count=numel)

    return obj, read


def materialise(path: str, key: str, ref: TensorRef, read: StorageReader, cache: dict[int, np.ndarray],
                error: ErrorFactory) -> np.ndarray:
    """The tensor ``ref`` as a C-contiguous native-endian NumPy array (a copy)."""
    flat = cache.get(id(ref.storage))
    if flat is None:
        flat = cache[id(ref.storage)] = read(ref.storage)
    if any(s == 0 for s in ref.size):
        return np.zeros(ref.size, dtype=flat.dtype.newbyteorder("="))
    last = ref.offset + sum((n - 1) * s for n, s in zip(ref.size, ref.stride, strict=True))
    if last >= flat.size:
        raise error(path, "tensor exceeds its storage", field=key)
    view = np.lib.stride_tricks.as_strided(
        flat[ref.offset:], shape=ref.size, strides=tuple(s * flat.itemsize for s in ref.stride), writeable=False)
    return np.array(view, dtype=flat.dtype.newbyteorder("="), order="C")


# --------------------------------------------------------------------------------------------
# whole files of predictions
# --------------------------------------------------------------------------------------------


def _resolve(path: str, obj: Any, read: StorageReader, error: ErrorFactory) -> Any:
    """``obj`` with every tensor and NumPy array stub replaced by a NumPy array."""
    cache: dict[int, np.ndarray] = {}
    seen: dict[int, Any] = {}

    def walk(o: Any, where: str, depth: int) -> Any:
        if depth > 64:
            raise error(path, "nested too deeply", field=where)
        if isinstance(o, TensorRef):
            return materialise(path, where, o, read, cache, error)
        if isinstance(o, ArrayStub):
            if o.array is None:
                raise error(path, "numpy array without its data", field=where)
            return o.array
        if isinstance(o, (dict, list, tuple)):
            if id(o) in seen:
                return seen[id(o)]
            if isinstance(o, dict):
                out: Any = type(o)() if isinstance(o, OrderedDict) else {}
                seen[id(o)] = out
                for k, v in o.items():
                    out[k] = walk(v, f"{where}[{k!r}]" if where else repr(k), depth + 1)
                return out
            items = [walk(v, f"{where}[{i}]", depth + 1) for i, v in enumerate(o)]
            res = items if isinstance(o, list) else tuple(items)
            seen[id(o)] = res
            return res
        if isinstance(o, PickledObject):
            if id(o) not in seen:
                seen[id(o)] = o
                if o.state is not None:
                    o.state = walk(o.state, f"{where}.__dict__", depth + 1)
            return o
        if isinstance(o, (Storage, StorageType, NumpyDtype, _NdarrayType)):
            raise error(path, f"unexpected {type(o).__name__} object", field=where or None)
        return o

    return walk(obj, "", 0)


def open_zip(path: str, f: io.BufferedReader, error: ErrorFactory) -> tuple[zipfile.ZipFile, list[str]] | None:
    """``(archive, member names)`` when ``f`` (at offset 0) is a ``torch.save`` zip, else None
    (``f`` is left at offset 0); a zip that does not open is one ``error``."""
    head = f.read(4)
    f.seek(0)
    if head != b"PK\x03\x04":
        return None
    try:
        zf = zipfile.ZipFile(f)
        return zf, zf.namelist()
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise error(path, f"truncated or corrupt zip ({exc})") from None


def load(path: str, error: ErrorFactory, what: str = "prediction pickle") -> Any:
    """A prediction file (plain pickle, or a ``torch.save`` zip / legacy file) with tensors and
    NumPy arrays as NumPy arrays; only :data:`PREDICTION_GLOBALS` may be referenced."""
    why = f"a {what} never needs (a results file must not run code)"
    kw = {"what": what, "why": why}
    allowed = dict(PREDICTION_GLOBALS)
    allowed[LOAD_FROM_BYTES] = _LoadFromBytes(path, error, PREDICTION_STORAGE_DTYPES)
    try:
        with open(path, "rb") as f:
            archive = open_zip(path, f, error)
            if archive is not None:
                zf, names = archive
                with zf:
                    obj, read = read_zip(path, zf, names, error, allowed, **kw)
                    return _resolve(path, obj, read, error)
            data = f.read()
    except FileNotFoundError:
        raise error(path, "no such file") from None
    except IsADirectoryError:
        raise error(path, f"is a directory, not a {what}") from None
    except zipfile.BadZipFile as exc:
        raise error(path, f"truncated or corrupt zip ({exc})") from None
    if not data:
        raise error(path, f"empty file, not a {what}")
    if _is_legacy_torch(data):
        stream = io.BytesIO(data)
        obj, read = read_legacy(path, stream, len(data), error, PREDICTION_STORAGE_DTYPES, allowed, **kw)
        return _resolve(path, obj, read, error)
    stream = io.BytesIO(data)
    obj = unpickle(path, stream, {}, False, error, allowed, **kw)
    if stream.tell() != len(data):
        raise error(path, f"trailing bytes after the pickle ({len(data) - stream.tell()} bytes)")

    def no_read(st: Storage) -> np.ndarray:
        if st.data is None:
            raise error(path, "a tensor refers to a storage that is not in the file")
        return st.data

    return _resolve(path, obj, no_read, error)


def _is_legacy_torch(data: bytes) -> bool:
    """A legacy ``torch.save`` file starts with the pickled magic number (a LONG1 of 10 bytes)."""
    magic = LEGACY_MAGIC_NUMBER.to_bytes(10, "little")
    return data[:2] == b"\x80\x02" and data[2:4] == b"\x8a\x0a" and data[4:14] == magic
