"""Every box of every frame marked by the KITTI matching at one score cutoff (for pictures).

The matching is the port's second pass (:func:`fpeval.metrics.kitti.algo.accumulate`) at
threshold = cutoff, for one metric (default 3D), difficulty (moderate) and overlap set
(standard), each evaluated class in turn; boxes of other types, ignored GT (neighbour class,
too small / occluded / truncated, DontCare) and ignored detections are marked ignored.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fpeval.metrics.kitti.config import KittiConfig
from fpeval.metrics.kitti.data import KittiBoxes
from fpeval.metrics.kitti.evaluate import class_flags, pairs_for


@dataclass
class BoxMarks:
    """Per-row marks: ``gt_status`` (G,) ``tp``/``fn``/``ignored``; ``gt_match`` (G,) detection
    row or -1; ``dt_status`` (D,) ``tp``/``fp``/``below``/``ignored``; ``dt_match`` (D,)."""

    gt_status: np.ndarray
    gt_match: np.ndarray
    dt_status: np.ndarray
    dt_match: np.ndarray
    rule: str


def mark_boxes(gt: KittiBoxes, dt: KittiBoxes, cfg: KittiConfig, iou_mode: str, cutoff: float,
               metric: str = "3d", difficulty: str = "moderate", overlap_set: str = "standard") -> BoxMarks:
    floor = min(cfg.overlaps[overlap_set][metric])
    pair_off, pair_dt, pair_val, _ = pairs_for(metric, gt, dt, iou_mode, None if metric != "3d" else
                                               pairs_for("bev", gt, dt, iou_mode)[3], floor)
    flags = class_flags(gt, dt, cfg)
    gt_status = np.full(len(gt.names), "ignored", dtype="<U7")
    dt_status = np.where(dt.score < cutoff, "below", "ignored").astype("<U7")
    gt_match = np.full(len(gt.names), -1, dtype=np.int64)
    dt_match = np.full(len(dt.names), -1, dtype=np.int64)
    for cls in cfg.classes:
        ig_gt, ig_dt = flags[(cls, difficulty)]
        mo = cfg.min_overlap(overlap_set, metric, cls)
        own = (np.char.lower(dt.names.astype(str)) == cls.lower()) & (ig_dt == 0) & (dt.score >= cutoff)
        assigned = np.zeros(len(dt.names), dtype=bool)
        for f in range(gt.num_frames):
            for g in range(gt.offsets[f], gt.offsets[f + 1]):
                if ig_gt[g] == -1:
                    continue
                best, max_ov, took_ig = -1, 0.0, False
                for p in range(pair_off[g], pair_off[g + 1]):
                    d = pair_dt[p]
                    if ig_dt[d] == -1 or assigned[d] or dt.score[d] < cutoff:
                        continue
                    v = pair_val[p]
                    if v > mo and (v > max_ov or took_ig) and ig_dt[d] == 0:
                        best, max_ov, took_ig = d, v, False
                    elif v > mo and best < 0 and ig_dt[d] == 1:
                        best, took_ig = d, True
                if best < 0:
                    if ig_gt[g] == 0:
                        gt_status[g] = "fn"
                    continue
                assigned[best] = True
                if ig_gt[g] == 0 and ig_dt[best] == 0:
                    gt_status[g], dt_status[best] = "tp", "tp"
                    gt_match[g], dt_match[best] = best, g
        dt_status[own & ~assigned] = "fp"
    rule = f"{metric} overlap > {', '.join(f'{c} {cfg.min_overlap(overlap_set, metric, c):g}' for c in cfg.classes)}; " \
           f"{difficulty} difficulty; largest overlap per GT"
    return BoxMarks(gt_status, gt_match, dt_status, dt_match, rule)
