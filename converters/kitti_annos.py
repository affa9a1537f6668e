"""KITTI detections in a pickle of "annos" dicts -> fpeval predictions (no torch).

OpenPCDet's ``result.pkl`` on KITTI (``KittiDataset.generate_prediction_dicts``) and
mmdetection3d's KITTI-format results (``KittiMetric.format_results`` / ``bbox2result_kitti``)
are both a list of per-frame dicts of NumPy arrays: ``name``, ``alpha``, ``bbox`` (N, 4),
``dimensions`` (N, 3) **l, h, w** (not the label file's h, w, l), ``location`` (N, 3),
``rotation_y``, ``score``, plus ``frame_id`` (OpenPCDet, ``'000123'``) or ``sample_idx``
(mmdetection3d, ``123``). A list of dicts with only ``boxes_lidar`` (N, 7) ``[x, y, z, dx, dy,
dz, heading]``, ``name`` and ``score`` (a LiDAR detector's plain arrays) is read too, and so is
a Det3D ``prediction.pkl`` on KITTI: a dict of frame id -> ``{"box3d_lidar" (N, 7|9) [x, y, z,
w, l, h, (vx, vy,) rot], "scores", "label_preds"}`` (labels index ``classes``, default Car,
Pedestrian, Cyclist: Det3D's KITTI class order); their camera fields are derived by the
protocol from the GT's calibration. Read through fpeval's restricted unpickler
(:mod:`fpeval.torchpickle`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from fpeval import torchpickle
from fpeval.converters.kitti_calib import calib_of_frame, camera_to_lidar
from fpeval.dataset import Dataset, make_dataset, validate
from fpeval.errors import InputError

CAMERA_KEYS = ("name", "alpha", "bbox", "dimensions", "location", "rotation_y", "score")


#: Det3D's KITTI class order (what ``label_preds`` index unless told otherwise)
DET3D_KITTI_CLASSES = ("Car", "Pedestrian", "Cyclist")


def is_det3d_dict(obj: object) -> bool:
    """A Det3D prediction.pkl: frame id -> ``{"box3d_lidar", "scores", "label_preds"}``."""
    return (isinstance(obj, Mapping) and len(obj) > 0
            and all(isinstance(v, Mapping) and "box3d_lidar" in v and "scores" in v for v in obj.values()))


def is_annos_pkl(obj: object) -> bool:
    """A list of per-frame dicts with KITTI camera fields or ``boxes_lidar``, and a frame key;
    or a Det3D dict of frames (:func:`is_det3d_dict`)."""
    if is_det3d_dict(obj):
        return True
    return (isinstance(obj, list) and len(obj) > 0 and all(isinstance(v, Mapping) for v in obj)
            and all(("frame_id" in v or "sample_idx" in v) and ("location" in v or "boxes_lidar" in v) for v in obj))


def _from_det3d(path: str, obj: Mapping, classes: tuple[str, ...]) -> list[dict[str, Any]]:
    """A Det3D dict as the list-of-frames form (``boxes_lidar`` in OpenPCDet's layout)."""
    from fpeval.det3d_boxes import det3d_to_fpeval

    out = []
    for key, det in obj.items():
        where = f"[{str(key)[:40]}]"
        boxes = _arr(path, det, "box3d_lidar", where, None if np.size(det["box3d_lidar"]) == 0 else
                     np.shape(det["box3d_lidar"])[-1], "float")
        if boxes.size and boxes.shape[1] not in (7, 9):
            raise InputError(path, f"shape {boxes.shape}, expected (N, 7) or (N, 9)", field=f"{where}.box3d_lidar")
        labels = np.asarray(det.get("label_preds", np.zeros(0)), dtype=np.int64).reshape(-1)
        if len(labels) and ((labels < 0) | (labels >= len(classes))).any():
            k = int(np.flatnonzero((labels < 0) | (labels >= len(classes)))[0])
            raise InputError(path, f"label {labels[k]} outside 0..{len(classes) - 1} ({', '.join(classes)})",
                             field=f"{where}.label_preds", row=k)
        if boxes.size:
            center, size, yaw, _ = det3d_to_fpeval(boxes)
            lidar = np.concatenate([center, size, yaw[:, None]], axis=1)
        else:
            lidar = np.zeros((0, 7))
        out.append({"frame_id": f"{int(key):06d}" if isinstance(key, (int, np.integer)) else str(key),
                    "name": np.array([classes[i] for i in labels.tolist()], dtype=str),
                    "score": det["scores"], "boxes_lidar": lidar})
    return out


def _arr(path: str, det: Mapping, key: str, where: str, width: int | None, kind: str) -> np.ndarray:
    value = det[key]
    arr = np.asarray(value)
    if kind == "str":
        return arr.astype(str).reshape(-1) if arr.size else np.zeros(0, dtype=str)
    if arr.size == 0:
        return np.zeros((0,) if width is None else (0, width))
    if arr.dtype.kind not in "biuf":
        raise InputError(path, f"dtype {arr.dtype} is not numeric", field=f"{where}.{key}")
    arr = arr.astype(np.float64)
    if (width is None and arr.ndim != 1) or (width is not None and (arr.ndim != 2 or arr.shape[1] != width)):
        raise InputError(path, f"shape {arr.shape}, expected (N,{'' if width is None else f' {width}'})", field=f"{where}.{key}")
    if not np.isfinite(arr).all():
        row = int(np.flatnonzero(~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1))[0])
        raise InputError(path, "must be finite", field=f"{where}.{key}", row=row)
    return arr


def _frame_key(det: Mapping) -> str:
    if "frame_id" in det:
        return str(det["frame_id"])
    idx = det["sample_idx"]
    return f"{int(idx):06d}" if isinstance(idx, (int, np.integer)) else str(idx)


def read_annos_pkl(path: str | Path, gt: Dataset, obj: Any = None,
                   classes: tuple[str, ...] = DET3D_KITTI_CLASSES) -> Dataset:
    """Read the pickle at ``path`` against the KITTI GT ``gt`` (frames in GT order);
    ``classes``: what a Det3D file's ``label_preds`` index."""
    p = str(path)
    if obj is None:
        obj = torchpickle.load(p, InputError, what="KITTI results pickle")
    if is_det3d_dict(obj):
        obj = _from_det3d(p, obj, tuple(classes))
    if not is_annos_pkl(obj):
        raise InputError(p, "expected a list of per-frame KITTI dicts (OpenPCDet result.pkl / mmdetection3d "
                            "KITTI results: name, bbox, dimensions, location, rotation_y, score, frame_id or sample_idx)")
    index = gt.frame_index()
    lookup = {n.lower(): i for i, n in enumerate(gt.meta.class_names)}
    per_row: dict[int, dict[str, np.ndarray]] = {}
    for i, det in enumerate(obj):
        where = f"[{i}]"
        fid = _frame_key(det)
        row = index.get(fid)
        if row is None:
            raise InputError(p, f"frame '{fid[:40]}' is not a frame of the ground truth", field=f"{where}.frame_id")
        if row in per_row:
            raise InputError(p, f"a second entry for frame {fid}", field=f"{where}.frame_id")
        names = _arr(p, det, "name", where, None, "str")
        score = _arr(p, det, "score", where, None, "float")
        n = len(score)
        if len(names) != n:
            raise InputError(p, f"{len(names)} names but {n} scores", field=f"{where}.name")
        labels = np.empty(n, dtype=np.int16)
        for k, name in enumerate(names.tolist()):
            if name.lower() not in lookup:
                raise InputError(p, f"class '{name}' is not a KITTI type", field=f"{where}.name", row=k)
            labels[k] = lookup[name.lower()]
        cols: dict[str, np.ndarray] = {"label": labels, "score": score}
        if "location" in det:
            for key, width in (("alpha", None), ("bbox", 4), ("dimensions", 3), ("location", 3), ("rotation_y", None)):
                if key not in det:
                    raise InputError(p, f"missing key '{key}'", field=where)
                cols[key] = _arr(p, det, key, where, width, "float")
                if len(cols[key]) != n:
                    raise InputError(p, f"{len(cols[key])} rows but {n} scores", field=f"{where}.{key}")
            lhw = cols.pop("dimensions")
            cols["kitti_dimensions"] = lhw[:, [1, 2, 0]]  # l, h, w -> the label file's h, w, l
            for key in ("alpha", "bbox", "location", "rotation_y"):
                cols[f"kitti_{key}"] = cols.pop(key)
            calib = calib_of_frame(gt.frames, row)
            if calib is None:
                raise InputError(p, f"GT frame {fid} has no calibration", field="kitti_P2")
            cols["center"], cols["size"], cols["yaw"] = camera_to_lidar(
                cols["kitti_location"], cols["kitti_dimensions"], cols["kitti_rotation_y"], calib)
        else:
            boxes = _arr(p, det, "boxes_lidar", where, 7, "float") if n else np.zeros((0, 7))
            if len(boxes) != n:
                raise InputError(p, f"{len(boxes)} boxes but {n} scores", field=f"{where}.boxes_lidar")
            cols["center"], cols["size"], cols["yaw"] = boxes[:, :3], boxes[:, 3:6], boxes[:, 6]
        per_row[row] = cols
    with_camera = any("kitti_location" in c for c in per_row.values())
    if with_camera and not all("kitti_location" in c for c in per_row.values()):
        raise InputError(p, "some frames have camera fields and others only boxes_lidar", field="location")
    keys = list(next(iter(per_row.values())).keys()) if per_row else ["label", "score", "center", "size", "yaw"]
    counts = [len(per_row[r]["score"]) if r in per_row else 0 for r in range(gt.num_frames)]
    empty_shapes = {"kitti_bbox": (4,), "kitti_dimensions": (3,), "kitti_location": (3,), "center": (3,), "size": (3,)}
    boxes = {}
    for k in keys:
        parts = [per_row[r][k] for r in range(gt.num_frames) if r in per_row]
        boxes[k] = np.concatenate(parts) if parts else np.zeros((0, *empty_shapes.get(k, ())))
    meta = replace(gt.meta, kind="pred", source=p, extra={"format": "kitti_annos_pkl"}, allow_zero_size=False)
    ds = make_dataset(meta, frames=dict(gt.frames), boxes=boxes,
                      frame_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))
    validate(ds, p)
    return ds
