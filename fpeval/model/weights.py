"""Torch-free FastPillars weights: read official Det3D checkpoints, fold BN, re-parameterise RepVGG.

Inputs accepted by :func:`load_model_weights`:

* a ``torch.save`` zip checkpoint (torch >= 1.6): ``<archive>/data.pkl`` + ``<archive>/data/<key>``;
* a legacy (pre-1.6, or ``_use_new_zipfile_serialization=False``) checkpoint: magic number,
  protocol version and sys-info pickles, the object pickle, the sorted storage keys, then each
  storage as an int64 element count followed by its raw bytes;
* an fpeval ``model.npz`` written by :func:`export_fused`.

The checkpoint pickle is read by :class:`_RestrictedUnpickler`, which resolves only the globals a
state dict needs (docs/model.md lists them) and refuses every other global *by name, before it is
imported or called*: a checkpoint never runs code. Tensors become NumPy arrays without torch.

The result is the "fused weights" dict of the model contract (docs/model.md): every BatchNorm
folded, every RepVGG unit re-parameterised into one 3x3 conv with bias, float32, keyed by the
official deploy-form names. :func:`fused_key_shapes` gives the exact key list of a config.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import struct
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from fpeval.atomic import atomic_output
from fpeval.errors import InputError
from fpeval.model.config import ModelConfig, config_from_json

FUSED_FORMAT = "fpeval-fastpillars-fused"
FUSED_VERSION = 1
LEGACY_MAGIC_NUMBER = 0x1950A86A20F9469CFC6C
LEGACY_PROTOCOL_VERSION = 1001
BN_PARAMS = ("weight", "bias", "running_mean", "running_var")


class CheckpointError(InputError):
    """A checkpoint (or model.npz) that cannot be read, is unsafe, or does not fit the config."""


# --------------------------------------------------------------------------------------------
# layout of the network, as state-dict prefixes (shared by the loader and the forward)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RepUnit:
    """One RepVGGBlock (3x3, padding 1): ``prefix`` of its state-dict keys, channels, stride.
    ``has_identity``: the identity-BN branch exists (Cin == Cout and stride 1)."""

    prefix: str
    in_channels: int
    out_channels: int
    stride: int

    @property
    def has_identity(self) -> bool:
        return self.in_channels == self.out_channels and self.stride == 1


@dataclass(frozen=True)
class ConvBN:
    """A conv (or ConvTranspose / Linear) followed by a BatchNorm, folded into one layer.

    ``weight_shape`` in torch layout; ``has_bias``: the conv itself has a bias (head convs);
    ``bn`` = the BN's key prefix; ``bn_eps``; ``out_axis`` = the weight axis of the output
    channels (1 for ConvTranspose, 0 otherwise)."""

    key: str
    weight_shape: tuple[int, ...]
    has_bias: bool
    bn: str
    bn_eps: float
    out_axis: int = 0


def rep_units(cfg: ModelConfig) -> list[RepUnit]:
    """Every backbone Rep unit in execution order."""
    units = []
    cin = cfg.mape.channels
    for st in cfg.backbone.stages:
        units.append(RepUnit(f"backbone.{st.name}_first_block.0", cin, st.channels, st.stride))
        for b in range(st.blocks):
            for c in ("conv1", "conv2"):
                units.append(RepUnit(f"backbone.{st.name}.{b}.{c}", st.channels, st.channels, 1))
        cin = st.channels
    return units


def neck_layers(cfg: ModelConfig) -> dict[str, list[ConvBN]]:
    """RPNV2 layers per Sequential (``deblock_4``, ``block_5``, ``deblock_5``, ``block_4``),
    each a list of conv+BN in execution order (ZeroPad2d(1) + conv p0 == conv p1)."""
    n = cfg.neck
    eps = n.bn_eps
    c4 = cfg.backbone.stages[-2].channels
    c5 = cfg.backbone.stages[-1].channels

    def block(name: str, cin: int, cout: int, layers: int) -> list[ConvBN]:
        # index 0 = ZeroPad2d, then (conv, BN, act) triples: convs at 1, 4, 7, ..., BNs at 2, 5, ...
        out = [ConvBN(f"neck.{name}.1", (cout, cin, 3, 3), False, f"neck.{name}.2", eps)]
        for j in range(layers):
            i = 4 + 3 * j
            out.append(ConvBN(f"neck.{name}.{i}", (cout, cout, 3, 3), False, f"neck.{name}.{i + 1}", eps))
        return out

    return {
        "deblock_4": [ConvBN("neck.deblock_4.1", (n.deblock4_channels, c4, 3, 3), False, "neck.deblock_4.2", eps)],
        "block_5": block("block_5", c5, n.block5_channels, n.block5_layers),
        "deblock_5": [ConvBN("neck.deblock_5.0", (n.block5_channels, n.deblock5_channels, 2, 2), False,
                             "neck.deblock_5.1", eps, out_axis=1)],
        "block_4": block("block_4", n.out_channels, n.out_channels, n.block4_layers),
    }


def head_layers(cfg: ModelConfig) -> tuple[ConvBN, list[dict[str, tuple[ConvBN, str, tuple[int, ...]]]]]:
    """``(shared conv, per task {branch: (hidden conv+BN, final conv key, final weight shape)})``."""
    h = cfg.head
    shared = ConvBN("bbox_head.shared_conv.0", (h.shared_channels, cfg.neck.out_channels, 3, 3), True,
                    "bbox_head.shared_conv.1", h.shared_bn_eps)
    tasks = []
    for t in range(len(h.tasks)):
        branches = {}
        for name, ch in h.task_branches(t):
            p = f"bbox_head.tasks.{t}.{name}"
            hidden = ConvBN(f"{p}.0", (h.head_channels, h.shared_channels, 3, 3), True, f"{p}.1", h.bn_eps)
            branches[name] = (hidden, f"{p}.3", (ch, h.head_channels, 3, 3))
        tasks.append(branches)
    return shared, tasks


def _mape_layers(cfg: ModelConfig) -> tuple[ConvBN, str, tuple[int, int]]:
    c = cfg.mape.channels
    p = "backbone.pillar_pooling1"
    mlp = ConvBN(f"{p}.shared_mlps.0", (c, cfg.input.mape_in_features), False, f"{p}.shared_mlps.1", cfg.mape.bn_eps)
    return mlp, f"{p}.score_fn.0", (c, c)


def fused_key_shapes(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    """Key -> shape of every fused weight, in forward order (the model contract)."""
    out: dict[str, tuple[int, ...]] = {}

    def add(key: str, wshape: tuple[int, ...], out_axis: int = 0) -> None:
        out[f"{key}.weight"] = wshape
        out[f"{key}.bias"] = (wshape[out_axis],)

    mlp, score, score_shape = _mape_layers(cfg)
    add(mlp.key, mlp.weight_shape)
    add(score, score_shape)
    for u in rep_units(cfg):
        add(f"{u.prefix}.rbr_reparam", (u.out_channels, u.in_channels, 3, 3))
    for layers in neck_layers(cfg).values():
        for layer in layers:
            add(layer.key, layer.weight_shape, layer.out_axis)
    shared, tasks = head_layers(cfg)
    add(shared.key, shared.weight_shape)
    for branches in tasks:
        for hidden, final, fshape in branches.values():
            add(hidden.key, hidden.weight_shape)
            add(final, fshape)
    return out


def _bn_keys(prefix: str, channels: int) -> dict[str, tuple[int, ...]]:
    return {f"{prefix}.{k}": (channels,) for k in BN_PARAMS}


def source_key_shapes(cfg: ModelConfig, deploy_units: set[str] | None = None) -> dict[str, tuple[int, ...]]:
    """Key -> shape of the official state dict (without ``num_batches_tracked``).

    Rep units whose prefix is in ``deploy_units`` are expected in deploy form (``rbr_reparam``),
    all others in train form. ``None`` = all train form; pass ``{u.prefix for u in
    rep_units(cfg)}`` for the deploy form.
    """
    deploy_units = deploy_units or set()
    out: dict[str, tuple[int, ...]] = {}
    mlp, score, score_shape = _mape_layers(cfg)
    out[f"{score}.weight"] = score_shape
    out[f"{score}.bias"] = (score_shape[0],)
    out[f"{mlp.key}.weight"] = mlp.weight_shape
    out.update(_bn_keys(mlp.bn, mlp.weight_shape[0]))
    for u in rep_units(cfg):
        p = u.prefix
        if p in deploy_units:
            out[f"{p}.rbr_reparam.weight"] = (u.out_channels, u.in_channels, 3, 3)
            out[f"{p}.rbr_reparam.bias"] = (u.out_channels,)
            continue
        if u.has_identity:
            out.update(_bn_keys(f"{p}.rbr_identity", u.in_channels))
        out[f"{p}.rbr_dense.conv.weight"] = (u.out_channels, u.in_channels, 3, 3)
        out.update(_bn_keys(f"{p}.rbr_dense.bn", u.out_channels))
        out[f"{p}.rbr_1x1.conv.weight"] = (u.out_channels, u.in_channels, 1, 1)
        out.update(_bn_keys(f"{p}.rbr_1x1.bn", u.out_channels))
    for layers in neck_layers(cfg).values():
        for layer in layers:
            out[f"{layer.key}.weight"] = layer.weight_shape
            out.update(_bn_keys(layer.bn, layer.weight_shape[layer.out_axis]))
    shared, tasks = head_layers(cfg)
    out[f"{shared.key}.weight"] = shared.weight_shape
    out[f"{shared.key}.bias"] = (shared.weight_shape[0],)
    out.update(_bn_keys(shared.bn, shared.weight_shape[0]))
    for branches in tasks:
        for hidden, final, fshape in branches.values():
            out[f"{hidden.key}.weight"] = hidden.weight_shape
            out[f"{hidden.key}.bias"] = (hidden.weight_shape[0],)
            out.update(_bn_keys(hidden.bn, hidden.weight_shape[0]))
            out[f"{final}.weight"] = fshape
            out[f"{final}.bias"] = (fshape[0],)
    return out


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


# --------------------------------------------------------------------------------------------
# checking against the config, folding, re-parameterising
# --------------------------------------------------------------------------------------------


def _names(keys: list[str], n: int = 3) -> str:
    shown = ", ".join(keys[:n])
    return shown + (f", ... ({len(keys)} in all)" if len(keys) > n else "")


def check_state_dict(path: str, sd: dict[str, np.ndarray], cfg: ModelConfig) -> set[str]:
    """Check ``sd`` against the keys/shapes ``cfg`` implies; return the Rep units in deploy form.

    Raises one :class:`CheckpointError` naming the shape mismatches, missing or unexpected keys.
    ``num_batches_tracked`` entries of expected BNs are allowed and ignored.
    """
    units = rep_units(cfg)
    deploy = {u.prefix for u in units if f"{u.prefix}.rbr_reparam.weight" in sd}
    expected = source_key_shapes(cfg, deploy)
    bn_prefixes = {k.rsplit(".", 1)[0] for k in expected if k.endswith(".running_var")}
    mismatched = [k for k, shape in expected.items() if k in sd and tuple(sd[k].shape) != shape]
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected
                  and not (k.endswith(".num_batches_tracked") and k.rsplit(".", 1)[0] in bn_prefixes)]
    hint = f" (is '{cfg.name}' the right config for this checkpoint?)"
    if mismatched:
        k = mismatched[0]
        more = f"; {len(mismatched)} shape mismatches in all" if len(mismatched) > 1 else ""
        raise CheckpointError(path, f"shape {tuple(sd[k].shape)} but config '{cfg.name}' expects {expected[k]}{more}{hint}", field=k)
    if missing:
        raise CheckpointError(path, f"{len(missing)} missing keys: {_names(missing)}{hint}")
    if unexpected:
        raise CheckpointError(path, f"{len(unexpected)} unexpected keys: {_names(unexpected)}{hint}")
    for k in expected:
        if sd[k].dtype.kind != "f":
            raise CheckpointError(path, f"expected a floating-point tensor, got {sd[k].dtype}", field=k)
    return deploy


def _f32(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=np.float32)


def fuse_bn_official(kernel: np.ndarray, bn: dict[str, np.ndarray], eps: float) -> tuple[np.ndarray, np.ndarray]:
    """RepVGG ``_fuse_bn_tensor`` in float32 and the official order of operations (spec section 5):
    ``std = sqrt(var + eps)``, ``t = gamma / std``, kernel ``K * t``, bias ``beta - mean * gamma / std``."""
    gamma, beta = _f32(bn["weight"]), _f32(bn["bias"])
    mean, var = _f32(bn["running_mean"]), _f32(bn["running_var"])
    std = np.sqrt(var + np.float32(eps))
    t = (gamma / std).reshape(-1, 1, 1, 1)
    return _f32(kernel) * t, beta - mean * gamma / std


def reparam_rep_unit(sd: dict[str, np.ndarray], unit: RepUnit, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """One 3x3 kernel + bias equal to the train-form unit's three branches (official
    ``get_equivalent_kernel_bias``, float32): dense + centre-padded 1x1 + identity."""
    p = unit.prefix

    def bn(name: str) -> dict[str, np.ndarray]:
        return {k: sd[f"{p}.{name}.{k}"] for k in BN_PARAMS}

    k3, b3 = fuse_bn_official(sd[f"{p}.rbr_dense.conv.weight"], bn("rbr_dense.bn"), eps)
    k1, b1 = fuse_bn_official(sd[f"{p}.rbr_1x1.conv.weight"], bn("rbr_1x1.bn"), eps)
    k1_padded = np.zeros_like(k3)
    k1_padded[:, :, 1, 1] = k1[:, :, 0, 0]
    kernel = k3 + k1_padded
    bias = b3 + b1
    if unit.has_identity:
        ident = np.zeros((unit.in_channels, unit.in_channels, 3, 3), dtype=np.float32)
        ident[np.arange(unit.in_channels), np.arange(unit.in_channels), 1, 1] = 1.0
        kid, bid = fuse_bn_official(ident, bn("rbr_identity"), eps)
        kernel = kernel + kid
        bias = bias + bid
    return _f32(kernel), _f32(bias)


def fold_bn(weight: np.ndarray, bias: np.ndarray | None, bn: dict[str, np.ndarray], eps: float,
            out_axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Fold an eval-mode BN into the preceding conv / conv-transpose / linear, in float64, then
    round once to float32: ``W' = W * t`` along ``out_axis``, ``b' = (b - mean) * t + beta`` with
    ``t = gamma / sqrt(var + eps)``."""
    gamma, beta = bn["weight"].astype(np.float64), bn["bias"].astype(np.float64)
    mean, var = bn["running_mean"].astype(np.float64), bn["running_var"].astype(np.float64)
    t = gamma / np.sqrt(var + eps)
    shape = [1] * weight.ndim
    shape[out_axis] = -1
    w = weight.astype(np.float64) * t.reshape(shape)
    b0 = np.zeros_like(mean) if bias is None else bias.astype(np.float64)
    return _f32(w), _f32((b0 - mean) * t + beta)


def fuse_state_dict(sd: dict[str, np.ndarray], cfg: ModelConfig, path: str = "<state dict>") -> dict[str, np.ndarray]:
    """Checked official state dict (train or deploy form, or a mix per unit) -> fused weights."""
    deploy = check_state_dict(path, sd, cfg)
    out: dict[str, np.ndarray] = {}

    def bn(prefix: str) -> dict[str, np.ndarray]:
        return {k: sd[f"{prefix}.{k}"] for k in BN_PARAMS}

    def fold(layer: ConvBN) -> None:
        w, b = fold_bn(sd[f"{layer.key}.weight"], sd.get(f"{layer.key}.bias") if layer.has_bias else None,
                       bn(layer.bn), layer.bn_eps, layer.out_axis)
        out[f"{layer.key}.weight"], out[f"{layer.key}.bias"] = w, b

    mlp, score, _ = _mape_layers(cfg)
    fold(mlp)
    out[f"{score}.weight"], out[f"{score}.bias"] = _f32(sd[f"{score}.weight"]), _f32(sd[f"{score}.bias"])
    for u in rep_units(cfg):
        k = f"{u.prefix}.rbr_reparam"
        if u.prefix in deploy:
            out[f"{k}.weight"], out[f"{k}.bias"] = _f32(sd[f"{k}.weight"]), _f32(sd[f"{k}.bias"])
        else:
            out[f"{k}.weight"], out[f"{k}.bias"] = reparam_rep_unit(sd, u, cfg.backbone.bn_eps)
    for layers in neck_layers(cfg).values():
        for layer in layers:
            fold(layer)
    shared, tasks = head_layers(cfg)
    fold(shared)
    for branches in tasks:
        for hidden, final, _ in branches.values():
            fold(hidden)
            out[f"{final}.weight"], out[f"{final}.bias"] = _f32(sd[f"{final}.weight"]), _f32(sd[f"{final}.bias"])
    order = fused_key_shapes(cfg)
    return {k: np.ascontiguousarray(out[k]) for k in order}


# --------------------------------------------------------------------------------------------
# model.npz
# --------------------------------------------------------------------------------------------

_META_KEY = "__fpeval_meta__"


def export_fused(path: str | os.PathLike[str], fused: dict[str, np.ndarray], cfg: ModelConfig,
                 source: str | None = None) -> None:
    """Write fused weights + the config as an uncompressed ``model.npz`` (atomic).

    Loading it needs only NumPy: ``np.load(path)`` gives the weights under their fused keys and
    a 0-d string ``__fpeval_meta__`` holding JSON ``{"format", "version", "config", "source"}``.
    """
    _check_fused(str(path), fused, cfg)
    meta = {"format": FUSED_FORMAT, "version": FUSED_VERSION, "config": cfg.to_dict(), "source": source}
    arrays = {k: np.ascontiguousarray(fused[k], dtype=np.float32) for k in fused_key_shapes(cfg)}
    arrays[_META_KEY] = np.array(json.dumps(meta))
    with atomic_output(path, "wb") as f:
        np.savez(f, **arrays)


def _check_fused(path: str, fused: dict[str, np.ndarray], cfg: ModelConfig) -> None:
    expected = fused_key_shapes(cfg)
    for k, shape in expected.items():
        if k not in fused:
            raise CheckpointError(path, f"missing fused weight for config '{cfg.name}'", field=k)
        if tuple(fused[k].shape) != shape:
            raise CheckpointError(path, f"shape {tuple(fused[k].shape)} but config '{cfg.name}' expects {shape}", field=k)
    extra = [k for k in fused if k not in expected]
    if extra:
        raise CheckpointError(path, f"{len(extra)} unexpected fused weights: {_names(extra)}")


def is_fused_npz(path: str | os.PathLike[str]) -> bool:
    """True for an fpeval model.npz (a zip whose members are .npy files incl. the meta record)."""
    try:
        with zipfile.ZipFile(path) as zf:
            return f"{_META_KEY}.npy" in zf.namelist()
    except (zipfile.BadZipFile, OSError):
        return False


def load_fused_npz(path: str | os.PathLike[str]) -> tuple[dict[str, np.ndarray], ModelConfig]:
    """Read a model.npz written by :func:`export_fused`: ``(fused weights, its config)``."""
    p = str(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            if _META_KEY not in z.files:
                raise CheckpointError(p, f"not an fpeval model.npz (no {_META_KEY} record)")
            meta = json.loads(str(z[_META_KEY][()]))
            arrays = {k: z[k] for k in z.files if k != _META_KEY}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, json.JSONDecodeError) as exc:
        raise CheckpointError(p, f"unreadable model.npz ({type(exc).__name__}: {str(exc)[:80]})") from None
    if not isinstance(meta, dict) or meta.get("format") != FUSED_FORMAT:
        raise CheckpointError(p, "not an fpeval model.npz (wrong format record)", field=_META_KEY)
    if meta.get("version") != FUSED_VERSION:
        raise CheckpointError(p, f"model.npz version {meta.get('version')!r} is not supported (expected {FUSED_VERSION})")
    cfg = config_from_json(json.dumps(meta.get("config")), source=f"{p}:{_META_KEY}")
    _check_fused(p, arrays, cfg)
    for k, a in arrays.items():
        if a.dtype != np.float32:
            raise CheckpointError(p, f"expected float32, got {a.dtype}", field=k)
    return {k: arrays[k] for k in fused_key_shapes(cfg)}, cfg


def _same_architecture(a: ModelConfig, b: ModelConfig) -> bool:
    """Weights depend on everything but the name and the test settings."""
    return (a.input, a.mape, a.backbone, a.neck, a.head) == (b.input, b.mape, b.backbone, b.neck, b.head)


def load_model_weights(path: str | os.PathLike[str], cfg: ModelConfig) -> dict[str, np.ndarray]:
    """Fused float32 weights for ``cfg`` from an official checkpoint or an fpeval model.npz.

    A model.npz must have been exported for the same architecture (its test settings may differ:
    ``cfg``'s are the ones used). Raises :class:`CheckpointError` (one line) for anything wrong.
    """
    p = str(path)
    if is_fused_npz(p):
        fused, stored = load_fused_npz(p)
        if not _same_architecture(stored, cfg):
            try:
                _check_fused(p, fused, cfg)
            except CheckpointError as exc:
                raise CheckpointError(p, f"exported for config '{stored.name}', which does not fit config '{cfg.name}' ({exc.problem})") from None
            for attr in ("input", "mape", "backbone", "neck", "head"):
                if getattr(stored, attr) != getattr(cfg, attr):
                    raise CheckpointError(p, f"exported for config '{stored.name}', whose '{attr}' section differs from config '{cfg.name}'")
        return fused
    return fuse_state_dict(read_state_dict(p), cfg, p)


def iter_fused_layers(fused: dict[str, np.ndarray]) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    """``(layer key, weight, bias)`` in forward order."""
    keys = [k[: -len(".weight")] for k in fused if k.endswith(".weight")]
    for k in keys:
        yield k, fused[f"{k}.weight"], fused[f"{k}.bias"]
