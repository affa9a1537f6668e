"""A framework's prediction pickle -> fpeval predictions: Det3D ``prediction.pkl`` (a dict of
token -> outputs), OpenPCDet ``result.pkl`` (a list of per-frame dicts) or mmdetection3d
``results.pkl`` (0.x / 1.x), told apart by content (:mod:`fpeval.converters.pickle_kinds`)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from fpeval.converters import det3d_predictions, mmdet3d_results, openpcdet_results
from fpeval.converters.framework_pickles import check_gt, load_pickle
from fpeval.converters.pickle_kinds import INFO_KINDS, KINDS, kind_of
from fpeval.dataset import Dataset, validate
from fpeval.errors import InputError

FRAMEWORKS = ("det3d", "openpcdet", "mmdet3d")
_FRAMEWORK_OF = {"det3d_predictions": "det3d", "openpcdet_results": "openpcdet", "mmdet3d_results_0.x": "mmdet3d",
                 "mmdet3d_results_1.x": "mmdet3d"}
SUFFIXES = (".pkl", ".pickle")


def _a(text: str) -> str:
    """``text`` with its article ("an mmdetection3d ...", "an OpenPCDet ...", "a Det3D ...")."""
    return f"{'an' if text[:1].lower() in 'aeiou' or text.startswith('mm') else 'a'} {text}"


def read(path: str | Path, gt: Dataset, class_names: Sequence[str] | None = None, gt_path: str | None = None,
         framework: str | None = None, infos: str | Path | None = None, box_convention: str | None = None) -> Dataset:
    """Read ``path`` against ``gt``; ``framework`` (``"det3d"`` / ``"openpcdet"`` / ``"mmdet3d"``)
    or by content. mmdetection3d only: ``infos`` (the info pickle the test ran on: resolves
    ``sample_idx`` and the 0.x order), ``box_convention`` (``"0.x"`` / ``"1.x"`` of a 0.x-layout file)."""
    p = str(path)
    check_gt(gt, gt_path)
    if framework is not None and framework not in FRAMEWORKS:
        raise ValueError(f"framework must be one of {', '.join(FRAMEWORKS)}, got {framework!r}")
    name = {"det3d": "Det3D prediction.pkl", "openpcdet": "OpenPCDet result.pkl",
            "mmdet3d": "mmdetection3d results.pkl"}.get(framework or "", "prediction pickle")
    obj = load_pickle(p, name)
    kind = kind_of(obj)
    if kind in INFO_KINDS:
        raise InputError(p, f"is {_a(KINDS[kind])}: ground truth / the inference dataset, not predictions "
                            "(fpeval convert infos, or give it as the GT)")
    if framework is not None and kind is not None and _FRAMEWORK_OF[kind] != framework:
        raise InputError(p, f"is {_a(KINDS[kind])}, not {_a(name)} (fpeval convert {_FRAMEWORK_OF[kind]})")
    if framework is None:
        framework = _FRAMEWORK_OF.get(kind or "")
        if framework is None:
            raise InputError(p, f"neither a Det3D prediction.pkl (dict of token -> {{'box3d_lidar', 'scores', 'label_preds'}}), "
                                f"an OpenPCDet result.pkl (list of {{'name', 'score', 'boxes_lidar', 'frame_id'}}) "
                                f"nor an mmdetection3d results.pkl (list of {{'pts_bbox'}} / {{'pred_instances_3d'}}), got a {type(obj).__name__}")
    if framework == "mmdet3d":
        from fpeval.converters.framework_infos import read_infos

        info = read_infos(str(infos)) if infos is not None else None
        ds = mmdet3d_results.read_results_pkl(p, gt, class_names, gt_path, obj=obj, infos=info.dataset if info else None,
                                              sample_idx=info.sample_idx if info else None, convention=box_convention)
    else:
        reader = det3d_predictions.read_prediction_pkl if framework == "det3d" else openpcdet_results.read_result_pkl
        ds = reader(p, gt, class_names, gt_path, obj=obj)
    validate(ds, p)  # the format's value rules, naming the pickle
    return ds
