"""Datasets from plain dicts of NumPy arrays: what a training loop or a notebook holds.

Two forms are accepted, and both are validated as a file is (one :class:`FormatError` naming
the source, array and first bad row):

* **members**: the arrays of an fpeval ``.npz`` by their on-disk names, ``meta`` included (a
  JSON string or a dict), e.g. ``dict(np.load("gt.npz"))``.
* **per-box predictions**, given with the ground truth they are scored against:

  ====================  ===========================================================  ========
  key                   array                                                        required
  ====================  ===========================================================  ========
  ``frame_id``          (N,) str: the GT frame of each box                           yes
  ``boxes``             (N, 7) float [x, y, z, l, w, h, yaw] in the GT's box frame   yes
  ``score``             (N,) float in [0, 1]                                         yes
  ``label``             (N,) int index into ``classes`` (default: the GT's class       one
                        names), or (N,) str class names; or ``name`` (N,) str
  ``classes``           (C,) str: the class list ``label`` indexes (the model's)     no
  ``velocity``          (N, 2) float vx, vy (nuScenes)                               no
  ``attribute``         (N,) int index, or ``attribute_name`` (N,) str (nuScenes)    no
  ``overlap_nlz``       (N,) bool (Waymo)                                            no
  ====================  ===========================================================  ========

  Class numbers are only meaningful against a class list: a model's is rarely the GT's (a
  Waymo FastPillars model has VEHICLE, PEDESTRIAN, CYCLIST; a Waymo GT VEHICLE, PEDESTRIAN,
  SIGN, CYCLIST), so give ``classes`` (``fpeval.score(..., classes=...)`` takes the model's list
  or its config name), or names. Boxes are then mapped to the GT's classes by name.

  The predictions cover every GT frame (a frame without rows has no predictions). Frames come
  in order of first appearance, then the GT frames without rows; boxes keep their order within
  a frame (as in a results JSON, that order breaks nuScenes score ties).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from fpeval import dataset
from fpeval.dataset import Dataset, Meta
from fpeval.errors import FormatError

PREDICTION_KEYS = ("frame_id", "boxes", "score", "label", "name", "classes", "velocity", "attribute", "attribute_name",
                   "overlap_nlz")


def is_members(arrays: Mapping[str, Any]) -> bool:
    """True for the members form (it carries ``meta``)."""
    return "meta" in arrays


def from_members(arrays: Mapping[str, Any], source: str = "<arrays>") -> Dataset:
    """A dataset from the arrays of an fpeval .npz (``meta`` as JSON text or a dict)."""
    members = {k: np.asarray(v) for k, v in arrays.items() if k != "meta"}
    meta = arrays["meta"]
    if isinstance(meta, Mapping):
        text = json.dumps(dict(meta))
    else:
        meta_arr = np.asarray(meta)
        if meta_arr.dtype.kind != "U" or meta_arr.ndim != 0:
            raise FormatError(source, "must be a JSON string (or a dict)", field="meta")
        text = str(meta_arr)
    return dataset.from_members(Meta.from_json(text, source), members, source)


def _column(arrays: Mapping[str, Any], key: str, source: str, n: int | None, trailing: tuple[int, ...],
            kind: str) -> np.ndarray:
    arr = np.asarray(arrays[key])
    if n is not None and (arr.ndim != 1 + len(trailing) or len(arr) != n or arr.shape[1:] != trailing):
        want = ", ".join(["N", *map(str, trailing)])
        raise FormatError(source, f"shape {arr.shape}, expected ({want}) with N = {n}", field=key)
    if kind == "number" and arr.dtype.kind not in "biuf":
        raise FormatError(source, f"dtype {arr.dtype} is not numeric", field=key)
    if kind == "int" and arr.dtype.kind not in "iu":
        raise FormatError(source, f"dtype {arr.dtype} is not an integer type", field=key)
    if kind == "bool" and arr.dtype.kind != "b":
        raise FormatError(source, f"dtype {arr.dtype} is not bool", field=key)
    if kind == "str" and arr.dtype.kind not in "UO":
        raise FormatError(source, f"dtype {arr.dtype} is not a string type", field=key)
    return arr


def _names_to_index(names: np.ndarray, known: tuple[str, ...], source: str, key: str) -> np.ndarray:
    lookup = {n: i for i, n in enumerate(known)}
    out = np.empty(len(names), dtype=np.int16)
    for i, name in enumerate(names.tolist()):
        if name not in lookup:
            raise FormatError(source, f"unknown name '{name}' (known: {', '.join(known)})", field=key, row=i)
        out[i] = lookup[name]
    return out


def class_list(classes: Any, source: str) -> tuple[str, ...]:
    """``classes`` (a sequence of str) as a tuple of names; FormatError for anything else."""
    arr = np.asarray(classes)
    if arr.ndim != 1 or arr.dtype.kind not in "UO" or not all(isinstance(c, str) and c for c in arr.tolist()):
        raise FormatError(source, "must be a list of class names (the class list 'label' indexes)", field="classes")
    names = tuple(arr.tolist())
    if len(set(names)) != len(names):
        raise FormatError(source, f"a class is named twice ({', '.join(names)})", field="classes")
    return names


def _labels(arrays: Mapping[str, Any], gt: Dataset, source: str, n: int) -> np.ndarray:
    """(N,) int16 labels into the GT's class names, from ``label`` (numbers into ``classes``,
    or names) or ``name``."""
    if "name" in arrays:
        if "classes" in arrays:
            raise FormatError(source, "'classes' names what 'label' numbers mean; 'name' needs none", field="classes")
        names = _column(arrays, "name", source, n, (), "str").astype(str)
        return _names_to_index(names, gt.meta.class_names, source, "name")
    label = np.asarray(arrays["label"])
    if label.dtype.kind in "UO":
        if "classes" in arrays:
            raise FormatError(source, "'label' holds names: 'classes' is for class numbers", field="classes")
        names = _column(arrays, "label", source, n, (), "str").astype(str)
        return _names_to_index(names, gt.meta.class_names, source, "label")
    label = _column(arrays, "label", source, n, (), "int")
    if "classes" not in arrays:
        return label.astype(np.int16)
    classes = class_list(arrays["classes"], source)
    bad = (label < 0) | (label >= len(classes))
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise FormatError(source, f"class number {int(label[row])} outside the {len(classes)} classes ({', '.join(classes)})",
                          field="label", row=row)
    known = {c: i for i, c in enumerate(gt.meta.class_names)}
    to_gt = np.array([known.get(c, -1) for c in classes], dtype=np.int16)[label.astype(np.int64)]
    if (to_gt < 0).any():
        row = int(np.flatnonzero(to_gt < 0)[0])
        raise FormatError(source, f"class '{classes[int(label[row])]}' is not one of the ground truth's "
                                  f"({', '.join(gt.meta.class_names)})", field="label", row=row)
    return to_gt


def predictions_from_arrays(arrays: Mapping[str, Any], gt: Dataset, source: str = "<predictions>") -> Dataset:
    """Predictions (kind 'pred') in the GT's dataset, frame and class names; validated."""
    unknown = sorted(set(arrays) - set(PREDICTION_KEYS))
    if unknown:
        raise FormatError(source, f"unknown key (expected {', '.join(PREDICTION_KEYS)})", field=unknown[0])
    for key in ("frame_id", "boxes", "score"):
        if key not in arrays:
            raise FormatError(source, "missing array", field=key)
    if ("label" in arrays) == ("name" in arrays):
        raise FormatError(source, "give exactly one of 'label' (class index) and 'name' (class name)", field="label")
    frame_id = _column(arrays, "frame_id", source, None, (), "str")
    if frame_id.ndim != 1:
        raise FormatError(source, f"shape {frame_id.shape}, expected (N,)", field="frame_id")
    n = len(frame_id)
    frame_id = frame_id.astype(str)
    boxes = _column(arrays, "boxes", source, n, (7,), "number").astype(np.float64)
    cols: dict[str, np.ndarray] = {
        "center": boxes[:, :3], "size": boxes[:, 3:6], "yaw": boxes[:, 6],
        "score": _column(arrays, "score", source, n, (), "number").astype(np.float64),
    }
    cols["label"] = _labels(arrays, gt, source, n)
    if "velocity" in arrays:
        cols["velocity"] = _column(arrays, "velocity", source, n, (2,), "number").astype(np.float64)
    if "attribute" in arrays and "attribute_name" in arrays:
        raise FormatError(source, "give at most one of 'attribute' and 'attribute_name'", field="attribute")
    if "attribute" in arrays:
        cols["attribute"] = _column(arrays, "attribute", source, n, (), "int").astype(np.int16)
    elif "attribute_name" in arrays:
        names = _column(arrays, "attribute_name", source, n, (), "str").astype(str)
        known = gt.meta.attribute_names
        cols["attribute"] = np.where(names == "", -1, 0).astype(np.int16)
        named = names != ""
        cols["attribute"][named] = _names_to_index(names[named], known, source, "attribute_name")
    if "overlap_nlz" in arrays:
        cols["overlap_nlz"] = _column(arrays, "overlap_nlz", source, n, (), "bool").astype(bool)

    gt_ids = gt.frame_id
    seen = dict.fromkeys(frame_id.tolist())
    ids = np.array([*seen, *(f for f in gt_ids.tolist() if f not in seen)], dtype=str)
    if len(ids) == 0:
        ids = gt_ids[:0]
    row = {f: i for i, f in enumerate(ids.tolist())}
    box_frame = np.fromiter((row[f] for f in frame_id.tolist()), dtype=np.int64, count=n)
    g = {f: i for i, f in enumerate(gt_ids.tolist())}
    take = np.array([g.get(f, -1) for f in ids.tolist()], dtype=np.int64)
    frames: dict[str, np.ndarray] = {"frame_id": ids}
    for key in ("timestamp_us", "ego_pose", "lidar_to_ego", "context_name", "scene_name"):
        if key in gt.frames:
            col = gt.frames[key][np.maximum(take, 0)] if len(gt_ids) else gt.frames[key][:0]
            if key in ("ego_pose", "lidar_to_ego"):
                col = np.where((take >= 0)[:, None, None], col, np.eye(4)) if len(col) else np.zeros((0, 4, 4))
            frames[key] = col
    meta = replace(gt.meta, kind="pred", source=source, extra={})
    ds = dataset.make_dataset(meta, frames, cols, box_frame=box_frame)
    dataset.validate(ds, source)
    return ds


def to_per_box(ds: Dataset) -> dict[str, np.ndarray]:
    """The per-box form of predictions ``ds`` (e.g. what :func:`fpeval.infer` returns), with
    ``classes``: its class list, so the class numbers keep their meaning wherever the dict goes."""
    out = {"frame_id": ds.frame_id[ds.box_frame_index()], "boxes": ds.boxes7(), "score": ds.score.copy(),
           "label": ds.label.astype(np.int64), "classes": np.array(ds.meta.class_names),
           "velocity": ds.boxes["velocity"].copy()}  # NaN where unknown, as in the file
    if ds.meta.attribute_names and "attribute" in ds.boxes:
        out["attribute"] = ds.boxes["attribute"].astype(np.int64)
    return out

