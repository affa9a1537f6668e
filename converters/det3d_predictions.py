"""Det3D / official FastPillars ``prediction.pkl`` -> fpeval predictions, without torch.

What ``tools/dist_test.py`` writes (Det3D as in tianweiy/CenterPoint and StiphyJay/FastPillars):
``pickle.dump(predictions, f)`` of a dict **token -> output**, one output per frame as the
head's ``predict`` returns it with every tensor moved to the CPU: ``box3d_lidar`` (N, 9) on
nuScenes / (N, 7) on Waymo, float32, det3d order ``[x, y, z, w, l, h, (vx, vy,) rot]`` in the
lidar frame (nuScenes) or the vehicle frame (Waymo); ``scores`` (N,) float32; ``label_preds``
(N,) int64 indexing the flattened task class list; ``metadata`` (``token``, ``num_point_features``,
``image_prefix`` as a ``pathlib`` path). The tensors are pickled by plain ``pickle``: each as
``torch._utils._rebuild_tensor_v2`` over a storage inlined as ``torch.storage._load_from_bytes``
(a legacy ``torch.save`` of the storage). A ``torch.save`` of the same dict (zip or legacy) is
read too.

Mapping (as the official writers): nuScenes tokens are sample tokens; boxes go lidar -> ego ->
global through the GT frame's ``lidar_to_ego`` and ``ego_pose`` (velocity rotated with them), yaw
``-rot - pi/2`` composed with the poses, attributes by the official rule. Waymo tokens are
``seq_{i}_frame_{j}.pkl``: segment ``i`` of the sorted segment list (the GT's context names,
sorted), frame ``j`` of it in timestamp order; boxes stay in the vehicle frame. Labels index the
model's class order (``class_names``, default: the shipped model config of the GT's dataset) and
map to the GT's classes by name.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from fpeval.converters.framework_pickles import (
    FrameBoxes,
    WaymoFrames,
    array,
    build_predictions,
    check_gt,
    load_pickle,
    model_label_map,
    same_length,
)
from fpeval.dataset import Dataset
from fpeval.det3d_boxes import shipped_model_classes
from fpeval.errors import InputError

KEYS = ("box3d_lidar", "scores", "label_preds")
SHIPPED_CONFIG = {"nuscenes": "nuscenes_fastpillars_6631", "waymo": "waymo_fastpillars_6631"}
_WAYMO_TOKEN = re.compile(r"^seq_(\d+)_frame_(\d+)(?:\.pkl)?$")


def is_prediction_pkl(obj: object) -> bool:
    """A dict whose values are per-frame dicts holding ``box3d_lidar``."""
    return isinstance(obj, dict) and all(isinstance(v, dict) and "box3d_lidar" in v for v in obj.values())


def read_prediction_pkl(path: str | Path, gt: Dataset, class_names: Sequence[str] | None = None,
                        gt_path: str | None = None, obj: object = None) -> Dataset:
    """Read a Det3D ``prediction.pkl`` against its ground truth ``gt``; frames in file order.

    Errors (one line: file, field, row): unreadable or refused pickle; not a dict of per-frame
    dicts; a missing key; a wrong shape, dtype or a non-finite value; a label outside the model's
    classes; a token that is not a frame of the GT.
    """
    p = str(path)
    check_gt(gt, gt_path)
    if obj is None:
        obj = load_pickle(p, "Det3D prediction.pkl")
    if not isinstance(obj, dict):
        raise InputError(p, f"expected a dict of token -> per-frame outputs (Det3D tools/dist_test.py), got {type(obj).__name__}")
    model = tuple(class_names) if class_names else shipped_model_classes(SHIPPED_CONFIG[gt.meta.dataset])
    source = "--classes" if class_names else f"shipped config {SHIPPED_CONFIG[gt.meta.dataset]}"
    lab_map = model_label_map(p, model, gt.meta.class_names, source)
    nuscenes = gt.meta.dataset == "nuscenes"
    index = gt.frame_index()
    waymo = None if nuscenes else WaymoFrames.of(gt)
    frames: list[FrameBoxes] = []
    seen: set[int] = set()
    for token, out in obj.items():
        where = f"[{token!r}]" if not isinstance(token, str) else f"[{token}]"
        if not isinstance(out, Mapping):
            raise InputError(p, f"expected the frame's output dict, got {type(out).__name__}", field=where)
        for k in KEYS:
            if k not in out:
                raise InputError(p, f"missing key '{k}' (keys: {', '.join(map(str, out))})", field=where)
        row = _frame_row(token, index, waymo)
        if row is None:
            hint = " (nuScenes: a sample token of the split)" if nuscenes else " (Waymo: seq_<segment>_frame_<frame>.pkl over the GT's sorted contexts)"
            raise InputError(p, f"token is not a frame of the ground truth{hint}", field=where)
        if row in seen:
            raise InputError(p, f"a second output for ground-truth frame {gt.frame_id[row]}", field=where)
        seen.add(row)
        boxes = array(p, out["box3d_lidar"], f"{where}.box3d_lidar", (9, 7), "float")
        scores = array(p, out["scores"], f"{where}.scores", None, "float")
        labels = array(p, out["label_preds"], f"{where}.label_preds", None, "int")
        same_length(p, where, box3d_lidar=boxes, scores=scores, label_preds=labels)
        bad = (labels < 0) | (labels >= len(model))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise InputError(p, f"label {labels[k]} outside the model's {len(model)} classes ({source})", field=f"{where}.label_preds", row=k)
        frames.append(FrameBoxes(row, boxes, scores, lab_map[labels]))
    return build_predictions(p, gt, frames, "det3d", "lidar" if nuscenes else "ego",
                             extra={"model_classes": list(model), "framework": "det3d"})


def _frame_row(token: object, index: Mapping[str, int], waymo: WaymoFrames | None) -> int | None:
    if not isinstance(token, str):
        return None
    if waymo is None:
        return index.get(token)
    m = _WAYMO_TOKEN.match(token)
    if m is None:
        return index.get(token)
    seg, pos = int(m[1]), int(m[2])
    if seg >= len(waymo.contexts):
        return None
    return waymo.at(waymo.contexts[seg], pos)
