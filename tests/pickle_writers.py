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


# ---- mmdetection3d ------------------------------------------------------------------------------
MMDET3D_BOX_MODULES = {"1.x": "mmdet3d.structures.bbox_3d", "0.x": "mmdet3d.core.bbox.structures"}


@contextmanager
def fake_mmdet3d(version: str = "1.x") -> Iterator[types.SimpleNamespace]:
    """Stand-in mmdetection3d box modules (inside :func:`fake_torch`): ``LiDARInstance3DBoxes``,
    ``CameraInstance3DBoxes`` pickle as mmdetection3d's do (``object.__reduce_ex__``: the class by
    reference, ``NEWOBJ``, the ``__dict__`` ``{box_dim, with_yaw, tensor}`` by ``BUILD``);
    ``Box3DMode`` is an ``IntEnum`` (pickled as ``Box3DMode(value)``)."""
    import enum

    pkg = MMDET3D_BOX_MODULES[version]
    names = {"lidar_box3d": "LiDARInstance3DBoxes", "cam_box3d": "CameraInstance3DBoxes", "depth_box3d": "DepthInstance3DBoxes"}
    mods: dict[str, types.ModuleType] = {}
    parts = pkg.split(".")
    for i in range(1, len(parts) + 1):
        mods[".".join(parts[:i])] = types.ModuleType(".".join(parts[:i]))
    classes = {}
    for mod, cls_name in names.items():
        m = types.ModuleType(f"{pkg}.{mod}")

        def init(self, tensor, box_dim=7, with_yaw=True):
            self.box_dim, self.with_yaw, self.tensor = box_dim, with_yaw, tensor
        cls = type(cls_name, (), {"__init__": init, "__module__": f"{pkg}.{mod}"})
        setattr(m, cls_name, cls)
        mods[f"{pkg}.{mod}"] = m
        classes[cls_name] = cls
    mode_mod = types.ModuleType(f"{pkg}.box_3d_mode")
    box_mode = enum.IntEnum("Box3DMode", {"LIDAR": 0, "CAM": 1, "DEPTH": 2})
    box_mode.__module__ = f"{pkg}.box_3d_mode"
    mode_mod.Box3DMode = box_mode
    mods[f"{pkg}.box_3d_mode"] = mode_mod
    saved = {k: sys.modules.get(k) for k in mods}
    sys.modules.update(mods)
    try:
        yield types.SimpleNamespace(Box3DMode=box_mode, **classes)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def mmdet3d_results(frames: list[dict], version: str = "1.x", box_class: str = "LiDARInstance3DBoxes") -> bytes:
    """``mmengine.dump(results, 'results.pkl')`` (``pickle`` protocol 2) of per-sample results.

    ``frames``: dicts with ``tensor`` (N, 7|9) float32 (mmdetection3d LiDAR boxes), ``scores``,
    ``labels`` and the metainfo to carry (``sample_idx``, ``lidar_path``, ``token``,
    ``context_name``, ``timestamp``). 1.x: ``Det3DDataSample.to_dict()`` entries as
    ``DumpResults`` keeps them (metainfo + ``pred_instances_3d`` + an empty ``pred_instances``);
    0.x: ``[{'pts_bbox': {'boxes_3d', 'scores_3d', 'labels_3d'}}]`` (``single_gpu_test``).
    """
    with fake_torch(), fake_mmdet3d(version) as mm:
        cls = getattr(mm, box_class)
        out = []
        for f in frames:
            t = np.asarray(f["tensor"], dtype=np.float32)
            boxes = cls(FakeTensor(t), box_dim=t.shape[1], with_yaw=True)
            inst = {"bboxes_3d" if version == "1.x" else "boxes_3d": boxes,
                    "scores_3d": FakeTensor(np.asarray(f["scores"], dtype=np.float32)),
                    "labels_3d": FakeTensor(np.asarray(f["labels"], dtype=np.int64))}
            if version == "1.x":
                entry = {k: f[k] for k in ("sample_idx", "lidar_path", "token", "context_name", "timestamp") if k in f}
                entry.update({"box_type_3d": cls, "box_mode_3d": mm.Box3DMode.LIDAR, "num_pts_feats": 5, "flip": False,
                              "pcd_rotation": FakeTensor(np.eye(3, dtype=np.float32)), "pcd_scale_factor": 1.0,
                              "transformation_3d_flow": ["R", "S", "T"], "axis_align_matrix": np.eye(4),
                              "pred_instances_3d": inst, "pred_instances": {}})
                out.append(entry)
            else:
                out.append({"pts_bbox": inst})
        return pickle.dumps(out, protocol=2)
