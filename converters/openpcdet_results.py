"""OpenPCDet ``result.pkl`` -> fpeval predictions, without torch.

What OpenPCDet writes (``tools/eval_utils/eval_utils.py``: ``pickle.dump(det_annos, f)``; the
entries come from ``DatasetTemplate.generate_prediction_dicts`` in ``pcdet/datasets/dataset.py``,
which the Waymo and nuScenes datasets use): a **list** of per-frame dicts of NumPy arrays,

* ``name`` (N,) str: ``np.array(class_names)[pred_labels - 1]`` (Waymo ``Vehicle``,
  ``Pedestrian``, ``Cyclist``; nuScenes ``car``, ...); a frame without boxes keeps the template's
  ``np.zeros(0)`` (float) for ``name``, ``score`` and ``pred_labels``;
* ``score`` (N,) float32; ``pred_labels`` (N,) int64, 1-based into the config's class names;
* ``boxes_lidar`` (N, 7) ``[x, y, z, dx, dy, dz, heading]`` (dx along the heading), (N, 9) with
  ``vx, vy`` appended when trained with speed; the vehicle frame on Waymo, the lidar frame on
  nuScenes;
* ``frame_id``: Waymo ``<tfrecord stem>_<NNN>`` (``segment-<context>_with_camera_labels_007``:
  the frame's position in its segment); nuScenes the lidar file's stem;
* ``metadata`` (when the dataset gives it): Waymo ``{'context_name', 'timestamp_micros'}``
  (newer versions), nuScenes ``{'token'}``.

Frames are matched to the GT: Waymo by ``metadata`` (``context_name + '_' + timestamp``, the GT
frame id) when present, else by ``frame_id`` (the context's frames in timestamp order, i.e. the
segment's record order); nuScenes by ``metadata['token']``, else by the lidar file stem. Classes
by ``name`` against the GT's class names (case-insensitive), or by ``pred_labels`` into
``class_names`` when names are absent. nuScenes boxes go lidar -> global as OpenPCDet's own
writer does (``boxes_lidar_to_nusenes`` + ``lidar_nusc_box_to_global``: wlh = (dy, dx, dz),
rotation = heading about z, composed with the poses) with the official attribute rule.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from fpeval.converters.framework_pickles import (
    FrameBoxes,
    WaymoFrames,
    array,
    build_predictions,
    check_gt,
    class_lookup,
    load_pickle,
    pcdet_waymo_row,
    same_length,
)
from fpeval.dataset import Dataset
from fpeval.errors import InputError

KEYS = ("score", "boxes_lidar", "frame_id")


def is_result_pkl(obj: object) -> bool:
    """A list of per-frame dicts holding ``boxes_lidar``."""
    return isinstance(obj, list) and all(isinstance(v, dict) and "boxes_lidar" in v for v in obj)


def read_result_pkl(path: str | Path, gt: Dataset, class_names: Sequence[str] | None = None,
                    gt_path: str | None = None, obj: object = None) -> Dataset:
    """Read an OpenPCDet ``result.pkl`` against its ground truth ``gt``; frames in file order.

    ``class_names``: the model's class list (what ``pred_labels - 1`` index), needed only for
    frames whose ``name`` array is missing. Errors are one line naming file, field and row.
    """
    p = str(path)
    check_gt(gt, gt_path)
    if obj is None:
        obj = load_pickle(p, "OpenPCDet result.pkl")
    if not isinstance(obj, list):
        raise InputError(p, f"expected a list of per-frame dicts (OpenPCDet tools/eval_utils), got {type(obj).__name__}")
    nuscenes = gt.meta.dataset == "nuscenes"
    lookup = class_lookup(list(class_names or ()), gt.meta.class_names)
    waymo = None if nuscenes else WaymoFrames.of(gt)
    index = gt.frame_index()
    stems = {Path(str(lp)).stem: r for r, lp in enumerate(gt.frames["lidar_path"].tolist()) if lp} if nuscenes else {}
    frames: list[FrameBoxes] = []
    seen: set[int] = set()
    for i, det in enumerate(obj):
        where = f"[{i}]"
        if not isinstance(det, Mapping):
            raise InputError(p, f"expected a per-frame dict, got {type(det).__name__}", field=where)
        for k in KEYS:
            if k not in det:
                raise InputError(p, f"missing key '{k}' (keys: {', '.join(map(str, det))})", field=where)
        meta = det.get("metadata")
        if nuscenes:
            token = meta.get("token") if isinstance(meta, Mapping) else None
            row = index.get(token) if isinstance(token, str) else None
            if row is None and isinstance(det["frame_id"], str):
                row = stems.get(det["frame_id"], index.get(det["frame_id"]))
        else:
            row = pcdet_waymo_row(waymo, det["frame_id"], meta)
        if row is None:
            raise InputError(p, f"frame '{str(det['frame_id'])[:80]}' is not a frame of the ground truth", field=f"{where}.frame_id")
        if row in seen:
            raise InputError(p, f"a second entry for ground-truth frame {gt.frame_id[row]}", field=f"{where}.frame_id")
        seen.add(row)
        boxes = array(p, det["boxes_lidar"], f"{where}.boxes_lidar", (7, 9), "float")
        scores = array(p, det["score"], f"{where}.score", None, "float")
        n = len(scores)
        if "name" in det and (n or np.size(det["name"])):
            names = array(p, det["name"], f"{where}.name", None, "str")
            same_length(p, where, score=scores, boxes_lidar=boxes, name=names)
            labels = np.empty(n, dtype=np.int16)
            for k, name in enumerate(names.tolist()):
                if name not in lookup:
                    lookup.update(class_lookup([name], gt.meta.class_names))
                if name not in lookup:
                    raise InputError(p, f"class '{name}' is not among the ground truth's classes ({', '.join(gt.meta.class_names)})",
                                     field=f"{where}.name", row=k)
                labels[k] = lookup[name]
        elif n:
            if "pred_labels" not in det or not class_names:
                raise InputError(p, "no 'name' array: pass the model's class order (--classes) to use 'pred_labels'", field=f"{where}.name")
            pred = array(p, det["pred_labels"], f"{where}.pred_labels", None, "int")
            same_length(p, where, score=scores, boxes_lidar=boxes, pred_labels=pred)
            bad = (pred < 1) | (pred > len(class_names))
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                raise InputError(p, f"label {pred[k]} outside 1..{len(class_names)} (--classes)", field=f"{where}.pred_labels", row=k)
            model = [class_names[j - 1] for j in pred.tolist()]
            missing = [c for c in model if c not in lookup]
            if missing:
                raise InputError(p, f"class '{missing[0]}' is not among the ground truth's classes", field="classes")
            labels = np.array([lookup[c] for c in model], dtype=np.int16)
        else:
            same_length(p, where, score=scores, boxes_lidar=boxes)
            labels = np.zeros(0, dtype=np.int16)
        frames.append(FrameBoxes(row, boxes, scores, labels))
    return build_predictions(p, gt, frames, "pcdet", "lidar" if nuscenes else "ego", extra={"framework": "openpcdet"})
