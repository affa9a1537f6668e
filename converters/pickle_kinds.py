"""What a framework pickle is, from the object the restricted unpickler gave: the one place.

Each kind is a layout some framework writes; :func:`kind_of` answers by structure, never by the
file name. Predictions are read against a ground truth (:mod:`fpeval.converters.prediction_pickles`),
info pickles are ground truth / the inference dataset (:mod:`fpeval.converters.framework_infos`).
"""

from __future__ import annotations

import numpy as np

from fpeval.converters import (
    det3d_infos,
    det3d_predictions,
    mmdet3d_infos,
    mmdet3d_results,
    openpcdet_results,
)

#: kind -> what it is (``fpeval inspect``)
KINDS = {
    "det3d_predictions": "Det3D / FastPillars prediction.pkl (tools/dist_test.py): token -> outputs",
    "openpcdet_results": "OpenPCDet result.pkl (tools/test.py): list of per-frame dicts",
    "mmdet3d_results_0.x": "mmdetection3d 0.x results.pkl (tools/test.py --out): list of {'pts_bbox': {...}}",
    "mmdet3d_results_1.x": "mmdetection3d 1.x results.pkl (tools/test.py --out): list of {'pred_instances_3d', metainfo}",
    "mmdet3d_infos_v1": "mmdetection3d v1 info pickle (0.x create_data): {'infos', 'metadata'}",
    "mmdet3d_infos_v2": "mmdetection3d v2 info pickle (1.x create_data / update_infos_to_v2): {'metainfo', 'data_list'}",
    "det3d_infos": "Det3D / FastPillars info pickle (tools/create_data.py): list of {'lidar_path', 'token', 'sweeps', ...}",
}
PREDICTION_KINDS = ("det3d_predictions", "openpcdet_results", "mmdet3d_results_0.x", "mmdet3d_results_1.x")
INFO_KINDS = ("mmdet3d_infos_v1", "mmdet3d_infos_v2", "det3d_infos")


def kind_of(obj: object) -> str | None:
    """The :data:`KINDS` key of an unpickled object, or None."""
    if isinstance(obj, dict) and obj and det3d_predictions.is_prediction_pkl(obj):
        return "det3d_predictions"
    lay = mmdet3d_infos.layout(obj)
    if lay is not None:
        return f"mmdet3d_infos_{lay}"
    lay = mmdet3d_results.layout(obj)
    if lay is not None:
        return f"mmdet3d_results_{lay}"
    if det3d_infos.is_infos(obj):
        return "det3d_infos"
    if isinstance(obj, list) and obj and openpcdet_results.is_result_pkl(obj):
        return "openpcdet_results"
    return None


def looks_like_state_dict(obj: object) -> bool:
    """A dict of arrays (tensors), or a checkpoint dict holding one (``state_dict`` / ``model``)."""
    if not isinstance(obj, dict) or not obj:
        return False
    if any(k in obj for k in ("state_dict", "model", "model_state")):
        return True
    return all(isinstance(v, np.ndarray) for v in obj.values())


def describe(obj: object) -> str:
    """A short account of an unpickled object's structure, for the line that refuses it."""
    if isinstance(obj, dict):
        keys = ", ".join(map(str, list(obj)[:6]))
        return f"a dict with keys {keys}{', ...' if len(obj) > 6 else ''}"
    if isinstance(obj, list):
        inner = f" of {type(obj[0]).__name__}" if obj else ""
        keys = f" (keys {', '.join(map(str, list(obj[0])[:6]))})" if obj and isinstance(obj[0], dict) else ""
        return f"a list of {len(obj)}{inner}{keys}"
    return f"a {type(obj).__name__}"
