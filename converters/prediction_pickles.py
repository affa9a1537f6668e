"""A framework's prediction pickle -> fpeval predictions: Det3D ``prediction.pkl`` (a dict of
token -> outputs) or OpenPCDet ``result.pkl`` (a list of per-frame dicts), told apart by content."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from fpeval.converters import det3d_predictions, openpcdet_results
from fpeval.converters.framework_pickles import check_gt, load_pickle
from fpeval.dataset import Dataset, validate
from fpeval.errors import InputError

FRAMEWORKS = ("det3d", "openpcdet")
SUFFIXES = (".pkl", ".pickle")


def read(path: str | Path, gt: Dataset, class_names: Sequence[str] | None = None, gt_path: str | None = None,
         framework: str | None = None) -> Dataset:
    """Read ``path`` against ``gt``; ``framework`` (``"det3d"`` / ``"openpcdet"``) or by content."""
    p = str(path)
    check_gt(gt, gt_path)
    if framework is not None and framework not in FRAMEWORKS:
        raise ValueError(f"framework must be one of {', '.join(FRAMEWORKS)}, got {framework!r}")
    name = {"det3d": "Det3D prediction.pkl", "openpcdet": "OpenPCDet result.pkl"}.get(framework or "", "prediction pickle")
    obj = load_pickle(p, name)
    if framework is None:
        if det3d_predictions.is_prediction_pkl(obj) and not isinstance(obj, list):
            framework = "det3d"
        elif openpcdet_results.is_result_pkl(obj):
            framework = "openpcdet"
        else:
            raise InputError(p, f"neither a Det3D prediction.pkl (dict of token -> {{'box3d_lidar', 'scores', 'label_preds'}}) "
                                f"nor an OpenPCDet result.pkl (list of {{'name', 'score', 'boxes_lidar', 'frame_id'}}), got a {type(obj).__name__}")
    reader = det3d_predictions.read_prediction_pkl if framework == "det3d" else openpcdet_results.read_result_pkl
    ds = reader(p, gt, class_names, gt_path, obj=obj)
    validate(ds, p)  # the format's value rules, naming the pickle
    return ds
