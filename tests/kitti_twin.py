"""Plain NumPy + shapely twin of fpeval's KITTI metric in exact mode, used only by the tests.

It shares no code with ``metrics/kitti``: dense per-frame overlaps (BEV footprints intersected
by GEOS in float64), the two matching passes written as loops over every detection, and the
accumulation run at every threshold for every frame (no reuse between thresholds).
"""

from __future__ import annotations

import numpy as np
import shapely

from fpeval.metrics.kitti.data import KittiBoxes


def _footprint(b: np.ndarray) -> shapely.Polygon:
    x, z, length, w, ry = b[0], b[2], b[3], b[5], b[6]
    c, s = np.cos(ry), np.sin(ry)
    pts = []
    for lx, lz in ((-length / 2, -w / 2), (-length / 2, w / 2), (length / 2, w / 2), (length / 2, -w / 2)):
        pts.append((x + c * lx + s * lz, z - s * lx + c * lz))
    return shapely.Polygon(pts)


def overlaps(metric: str, dt: np.ndarray, gt: np.ndarray, dt_bbox: np.ndarray, gt_bbox: np.ndarray) -> np.ndarray:
    """(D, G) overlaps of one frame."""
    out = np.zeros((len(dt), len(gt)))
    for i in range(len(dt)):
        for j in range(len(gt)):
            if metric == "bbox":
                a, b = dt_bbox[i], gt_bbox[j]
                iw = min(a[2], b[2]) - max(a[0], b[0])
                ih = min(a[3], b[3]) - max(a[1], b[1])
                if iw > 0 and ih > 0:
                    out[i, j] = iw * ih / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - iw * ih)
                continue
            if gt[j, 3] <= 0 or dt[i, 3] <= 0:
                continue
            inter = _footprint(dt[i]).intersection(_footprint(gt[j])).area
            if metric == "bev":
                union = dt[i, 3] * dt[i, 5] + gt[j, 3] * gt[j, 5] - inter
            else:
                hov = min(dt[i, 1], gt[j, 1]) - max(dt[i, 1] - dt[i, 4], gt[j, 1] - gt[j, 4])
                if hov <= 0:
                    continue
                inter = inter * hov
                union = dt[i, 3] * dt[i, 4] * dt[i, 5] + gt[j, 3] * gt[j, 4] * gt[j, 5] - inter
            out[i, j] = inter / union if union > 1e-6 else 0.0
    return out


def _flags(gt_names, gt_bbox, occ, trunc, dt_names, dt_bbox, cls, neighbour, di):
    min_h, max_o, max_t = (40, 25, 25)[di], (0, 1, 2)[di], (0.15, 0.3, 0.5)[di]
    ig_gt = []
    for k in range(len(gt_names)):
        name = gt_names[k].lower()
        hard = occ[k] > max_o or trunc[k] > max_t or gt_bbox[k, 3] - gt_bbox[k, 1] <= min_h
        if name == cls.lower() and not hard:
            ig_gt.append(0)
        elif (neighbour and name == neighbour.lower()) or name == cls.lower():
            ig_gt.append(1)
        else:
            ig_gt.append(-1)
    ig_dt = []
    for k in range(len(dt_names)):
        if abs(dt_bbox[k, 3] - dt_bbox[k, 1]) < min_h:
            ig_dt.append(1)
        else:
            ig_dt.append(0 if dt_names[k].lower() == cls.lower() else -1)
    return ig_gt, ig_dt


def _match(ov, ig_gt, ig_dt, score, min_ov, thresh, second):
    """``(tp_scores, tp, fn, assigned, tp_pairs)`` of one frame."""
    assigned = [False] * len(ig_dt)
    tps, pairs, fn = [], [], 0
    for g in range(len(ig_gt)):
        if ig_gt[g] == -1:
            continue
        best, best_score, best_ov, took_ig = -1, -1e7, 0.0, False
        for d in range(len(ig_dt)):
            if ig_dt[d] == -1 or assigned[d] or (second and score[d] < thresh):
                continue
            v = ov[d, g]
            if not second:
                if v > min_ov and score[d] > best_score:
                    best, best_score = d, score[d]
            elif v > min_ov and (v > best_ov or took_ig) and ig_dt[d] == 0:
                best, best_ov, took_ig = d, v, False
            elif v > min_ov and best < 0 and ig_dt[d] == 1:
                best, took_ig = d, True
        if best < 0:
            fn += ig_gt[g] == 0
            continue
        assigned[best] = True
        if ig_gt[g] == 0 and ig_dt[best] == 0:
            tps.append(score[best])
            pairs.append((g, best))
    return tps, len(tps), fn, assigned, pairs


def _thresholds(scores, num_gt, n=41):
    s = sorted(scores, reverse=True)
    out, cur = [], 0.0
    for i, v in enumerate(s):
        left = (i + 1) / num_gt
        right = (i + 2) / num_gt if i < len(s) - 1 else left
        if right - cur < cur - left and i < len(s) - 1:
            continue
        out.append(v)
        cur += 1 / (n - 1.0)
    return out


def evaluate(gt: KittiBoxes, dt: KittiBoxes, classes=("Car", "Pedestrian", "Cyclist")) -> dict:
    """``{(metric, cls, overlap_set, difficulty): {"AP_R11", "AP_R40"}}`` (metric in bbox / bev / 3d / aos)."""
    sets = {"standard": {"bbox": (0.7, 0.5, 0.5), "bev": (0.7, 0.5, 0.5), "3d": (0.7, 0.5, 0.5)},
            "loose": {"bbox": (0.7, 0.5, 0.5), "bev": (0.5, 0.25, 0.25), "3d": (0.5, 0.25, 0.25)}}
    neighbours = {"Car": "Van", "Pedestrian": "Person_sitting"}
    frames = range(gt.num_frames)

    def sl(b, f):
        return slice(int(b.offsets[f]), int(b.offsets[f + 1]))

    out = {}
    aos_on = bool((dt.alpha != -10).any())
    for metric in ("bbox", "bev", "3d"):
        ovs = [overlaps(metric, dt.cam[sl(dt, f)], gt.cam[sl(gt, f)], dt.bbox[sl(dt, f)], gt.bbox[sl(gt, f)])
               for f in frames]
        for ci, cls in enumerate(classes):
            for di, diff in enumerate(("easy", "moderate", "hard")):
                fl = [_flags(gt.names[sl(gt, f)], gt.bbox[sl(gt, f)], gt.occluded[sl(gt, f)],
                             gt.truncated[sl(gt, f)], dt.names[sl(dt, f)], dt.bbox[sl(dt, f)], cls,
                             neighbours.get(cls), di) for f in frames]
                n_gt = sum(x[0].count(0) for x in fl)
                for oset, per in sets.items():
                    mo = per[metric][ci]
                    scores = []
                    for f in frames:
                        scores += _match(ovs[f], *fl[f], dt.score[sl(dt, f)], mo, 0.0, False)[0]
                    th = _thresholds(scores, n_gt) if scores else []
                    pr = np.zeros((len(th), 4))
                    for f in frames:
                        s = dt.score[sl(dt, f)]
                        ig_dt = fl[f][1]
                        bb = dt.bbox[sl(dt, f)]
                        g_names = gt.names[sl(gt, f)]
                        dcs = gt.bbox[sl(gt, f)][g_names == "DontCare"]
                        for t, thr in enumerate(th):
                            _, tp, fn, assigned, pairs = _match(ovs[f], *fl[f], s, mo, thr, True)
                            fp = 0
                            for d in range(len(s)):
                                if assigned[d] or ig_dt[d] != 0 or s[d] < thr:
                                    continue
                                covered = False
                                if metric == "bbox":
                                    for r in dcs:
                                        iw = min(bb[d, 2], r[2]) - max(bb[d, 0], r[0])
                                        ih = min(bb[d, 3], r[3]) - max(bb[d, 1], r[1])
                                        area = (bb[d, 2] - bb[d, 0]) * (bb[d, 3] - bb[d, 1])
                                        if iw > 0 and ih > 0 and iw * ih / area > mo:
                                            covered = True
                                fp += not covered
                            sim = 0.0
                            for g, d in pairs:
                                sim += (1.0 + np.cos(gt.alpha[sl(gt, f)][g] - dt.alpha[sl(dt, f)][d])) / 2.0
                            pr[t] += (tp, fp, fn, sim)
                    for key, col in ((metric, None), ("aos", 3)):
                        if key == "aos" and (metric != "bbox" or not aos_on):
                            continue
                        curve = np.zeros(41)
                        with np.errstate(invalid="ignore", divide="ignore"):
                            for t in range(len(th)):
                                num = pr[t, 0] if col is None else pr[t, 3]
                                curve[t] = num / (pr[t, 0] + pr[t, 1])
                        curve = np.array([curve[i:].max() for i in range(41)])
                        out[(key, cls, oset, diff)] = {"AP_R11": curve[0::4].sum() / 11 * 100,
                                                       "AP_R40": curve[1:].sum() / 40 * 100}
    return out
