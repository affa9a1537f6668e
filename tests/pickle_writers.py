"""Framework prediction pickles written without the frameworks, byte for byte as they write them.

Det3D's ``prediction.pkl`` holds torch tensors pickled by plain ``pickle``: torch's
``Tensor.__reduce_ex__`` gives ``torch._utils._rebuild_tensor_v2(storage, offset, size, stride,
requires_grad, OrderedDict())`` and each storage reduces to ``torch.storage._load_from_bytes(b)``
where ``b`` is a legacy ``torch.save`` of the storage (magic number, protocol version, sys info,
a persistent id ``('storage', torch.FloatStorage, key, 'cpu', numel, None)``, the key list, an
int64 element count and the raw bytes). :func:`fake_torch` puts stand-in ``torch`` modules in
``sys.modules`` for the duration of a dump so that :mod:`pickle` emits exactly those opcodes
(the oracle test checks the reader on files written by real torch too).
"""

from __future__ import annotations

import io
import pickle
import struct
import sys
import types
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

LEGACY_MAGIC_NUMBER = 0x1950A86A20F9469CFC6C
_STORAGES = {np.dtype("float32"): "FloatStorage", np.dtype("float64"): "DoubleStorage", np.dtype("int64"): "LongStorage",
             np.dtype("int32"): "IntStorage", np.dtype("uint8"): "ByteStorage", np.dtype("bool"): "BoolStorage"}
_MODULES = ("torch", "torch._utils", "torch.storage")


def _stub(module: str, name: str):
    def f(*args):  # never called: only pickled by reference
        raise AssertionError("stub called")
    f.__module__, f.__qualname__, f.__name__ = module, name, name
    return f


@contextmanager
def fake_torch() -> Iterator[types.SimpleNamespace]:
    """Stand-in torch modules (for pickling by reference only); restores ``sys.modules``."""
    torch = types.ModuleType("torch")
    utils = types.ModuleType("torch._utils")
    storage = types.ModuleType("torch.storage")
    utils._rebuild_tensor_v2 = _stub("torch._utils", "_rebuild_tensor_v2")
    storage._load_from_bytes = _stub("torch.storage", "_load_from_bytes")
    types_ = {}
    for name in set(_STORAGES.values()):
        cls = type(name, (), {})
        cls.__module__ = "torch"
        setattr(torch, name, cls)
        types_[name] = cls
    torch._utils, torch.storage = utils, storage
    saved = {k: sys.modules.get(k) for k in _MODULES}
    sys.modules.update({"torch": torch, "torch._utils": utils, "torch.storage": storage})
    try:
        yield types.SimpleNamespace(utils=utils, storage=storage, types=types_)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def legacy_storage_bytes(flat: np.ndarray, key: str = "94000000000001") -> bytes:
    """``torch.save(storage, f, _use_new_zipfile_serialization=False)`` of a 1-D array."""
    torch = sys.modules["torch"]
    stype = getattr(torch, _STORAGES[flat.dtype])
    buf = io.BytesIO()
    for obj in (LEGACY_MAGIC_NUMBER, 1001, {"protocol_version": 1001, "little_endian": True,
                                             "type_sizes": {"short": 2, "int": 4, "long": 4}}):
        pickle.dump(obj, buf, protocol=2)
    marker = object()

    class _P(pickle.Pickler):
        def persistent_id(self, obj):
            return ("storage", stype, key, "cpu", int(flat.size), None) if obj is marker else None

    _P(buf, protocol=2).dump(marker)
    pickle.dump([key], buf, protocol=2)
    buf.write(struct.pack("<q", int(flat.size)))
    buf.write(np.ascontiguousarray(flat).astype(flat.dtype.newbyteorder("<")).tobytes())
    return buf.getvalue()


class FakeStorage:
    def __init__(self, flat: np.ndarray) -> None:
        self.flat = flat

    def __reduce__(self):
        return sys.modules["torch.storage"]._load_from_bytes, (legacy_storage_bytes(self.flat),)


class FakeTensor:
    """Pickles as torch pickles a CPU tensor: storage, offset, size, stride (in elements)."""

    def __init__(self, arr: np.ndarray, offset: int = 0, storage: np.ndarray | None = None,
                 stride: tuple[int, ...] | None = None) -> None:
        arr = np.asarray(arr)
        self.storage = np.ascontiguousarray(arr).ravel() if storage is None else storage
        self.size = arr.shape
        self.offset = offset
        contiguous = tuple(int(np.prod(arr.shape[i + 1:], dtype=np.int64)) for i in range(arr.ndim))
        self.stride = contiguous if stride is None else stride

    def __reduce_ex__(self, proto):
        return sys.modules["torch._utils"]._rebuild_tensor_v2, (FakeStorage(self.storage), self.offset, tuple(self.size),
                                                                 tuple(self.stride), False, OrderedDict())


def transposed_tensor(arr: np.ndarray) -> FakeTensor:
    """A non-contiguous (N, C) tensor: the transpose of a contiguous (C, N) one, at offset 3."""
    arr = np.asarray(arr)
    n, c = arr.shape
    storage = np.concatenate([np.zeros(3, arr.dtype), np.ascontiguousarray(arr.T).ravel()])
    return FakeTensor(arr, offset=3, storage=storage, stride=(1, n))


def det3d_outputs(frames: dict[str, dict[str, np.ndarray]], non_contiguous: bool = True) -> dict:
    """token -> {box3d_lidar, scores, label_preds as fake tensors, metadata} (det3d's dict)."""
    out = {}
    for i, (token, f) in enumerate(frames.items()):
        boxes = f["box3d_lidar"]
        out[token] = {
            "box3d_lidar": transposed_tensor(boxes) if non_contiguous and i % 2 and len(boxes) else FakeTensor(boxes),
            "scores": FakeTensor(f["scores"]),
            "label_preds": FakeTensor(f["label_preds"]),
            "metadata": {"image_prefix": _posix_path("data/nuScenes"), "num_point_features": 5, "token": token},
        }
    return out


def _posix_path(text: str):
    from pathlib import Path

    return Path(text)  # det3d's PointCloudDataset keeps Path(root_path) as image_prefix


def dump_det3d(path, frames: dict[str, dict[str, np.ndarray]], non_contiguous: bool = True) -> None:
    """``save_pred`` of tools/dist_test.py: ``pickle.dump(predictions, f)`` (default protocol)."""
    with fake_torch():
        data = pickle.dumps(det3d_outputs(frames, non_contiguous))
    with open(path, "wb") as fh:
        fh.write(data)
