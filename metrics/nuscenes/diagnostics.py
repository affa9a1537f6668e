"""Non-official nuScenes diagnostics: the devkit's metric on inputs filtered by distance or size.

The devkit has no breakdown. Users ask for AP per distance and per object size (nuscenes-devkit
issues 264, 829); fpeval answers with the devkit's own evaluation (:func:`evaluate`, its
filters, matching and AP / TP / NDS rules unchanged) run once per bin on a filtered copy of the
inputs. The filter: a GT box and a prediction are kept in bin ``[a, b)`` when their own value is
in it, each side independently (as Waymo's RANGE shards), so a prediction at 19.9 m on a GT at
20.1 m is an FP in ``[0, 20)`` and the GT an FN in ``[20, 30)``.

* ``distance``: the devkit's ``ego_dist`` (xy distance of the box centre to the ego position of
  the sample) in ``[0, 20), [20, 30), [30, 40), [40, 50), [50, +inf)`` m; the devkit's class
  ranges (50 m for cars, 40 m for pedestrians, 30 m for barriers / cones...) still apply, so
  the last bins hold only the classes that reach them.
* ``size``: the largest side of the box, max(length, width, height), in ``[0, 1), [1, 2),
  [2, 4), [4, 7), [7, +inf)`` m.

mAP and NDS of a bin average over every class, as the devkit does; a class without GT in the bin
scores AP 0 there (the devkit's rule for a class without GT), so ``gt_per_class`` (GT boxes of
each class in the bin, before the devkit's own filters) says which AP values mean something.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fpeval.dataset import Dataset
from fpeval.metrics.nuscenes.config import DetectionConfig
from fpeval.metrics.nuscenes.filters import ego_distance

DIAGNOSTICS = ("distance", "size")
EDGES_M = {"distance": (20.0, 30.0, 40.0, 50.0), "size": (1.0, 2.0, 4.0, 7.0)}
FILTERS = {
    "distance": "GT and predictions kept when their own ego_dist (the devkit's xy distance to the ego position of the sample) is in the bin",
    "size": "GT and predictions kept when their own largest side max(length, width, height) is in the bin",
}


@dataclass
class DiagnosticBin:
    """One bin: its name, the filtered inputs' box counts and the devkit result on them."""

    name: str
    gt_boxes: int
    pred_boxes: int
    gt_per_class: dict[str, int]
    result: object  # DetectionResult

    def to_json(self) -> dict[str, object]:
        r = self.result
        aps = r.mean_dist_aps
        return {"bin": self.name, "gt_boxes": self.gt_boxes, "pred_boxes": self.pred_boxes, "mAP": r.mean_ap,
                "NDS": r.nd_score, "AP": {c: aps[c] for c in r.cfg.class_names}, "gt_per_class": self.gt_per_class}


def bin_names(edges: tuple[float, ...], unit: str = "m") -> list[str]:
    lows = (0.0, *edges)
    highs = (*edges, np.inf)
    return [f"[{lo:g}, {'+inf' if hi == np.inf else f'{hi:g}'}) {unit}" for lo, hi in zip(lows, highs, strict=True)]


def box_values(kind: str, ds: Dataset, ego_of_frame: np.ndarray) -> np.ndarray:
    """(N,) the diagnostic value of each box: ego distance (``ego_of_frame`` (F, 3) the ego
    translation of each of ``ds``'s frames, NaN when unknown) or largest side."""
    if kind == "distance":
        ego = ego_of_frame[ds.box_frame_index()]
        return ego_distance(ds.center, ego)
    if kind == "size":
        return ds.size.max(axis=1) if ds.num_boxes else np.zeros(0)
    raise ValueError(f"diagnostic must be one of {DIAGNOSTICS}")


def _bins(values: np.ndarray, edges: tuple[float, ...]) -> np.ndarray:
    out = np.searchsorted(np.asarray(edges, dtype=np.float64), values, side="right")
    return np.where(np.isnan(values), -1, out)


def diagnostics(gt: Dataset, pred: Dataset, kind: str, evaluate_fn, cfg: DetectionConfig,
                **evaluate_kw) -> list[DiagnosticBin]:
    """The devkit's metric (``evaluate_fn(gt, pred, cfg, **evaluate_kw)``) per bin of ``kind``."""
    edges = EDGES_M[kind]
    ego_gt = gt.frames["ego_pose"][:, :3, 3].astype(np.float64)
    index = gt.frame_index()
    rows = np.array([index.get(f, -1) for f in pred.frame_id.tolist()], dtype=np.int64)
    ego_pred = np.where(rows[:, None] >= 0, ego_gt[np.maximum(rows, 0)] if len(ego_gt) else np.nan, np.nan)
    g_bin = _bins(box_values(kind, gt, ego_gt), edges)
    p_bin = _bins(box_values(kind, pred, ego_pred), edges)
    out = []
    for b, name in enumerate(bin_names(edges)):
        g, p = gt.select_boxes(g_bin == b), pred.select_boxes(p_bin == b)
        names = np.asarray(gt.meta.class_names)[g.label] if g.num_boxes else np.zeros(0, dtype=str)
        per_class = {c: int((names == c).sum()) for c in cfg.class_names}
        out.append(DiagnosticBin(name, g.num_boxes, p.num_boxes, per_class, evaluate_fn(g, p, cfg, **evaluate_kw)))
    return out
