"""Generated KITTI cases that exercise each rule of the evaluation, and their oracle file.

A case is ``(gt, dt)`` :class:`~fpeval.metrics.kitti.data.KittiBoxes` in the camera frame.
Frames hold Cars / Vans / Trucks / Pedestrians / Persons sitting / Cyclists / DontCare regions
with 2D heights on both sides of the 40 / 25 px limits (and exactly on them), occlusion 0-3,
truncation on both sides of 0.15 / 0.3 / 0.5; detections are jittered copies (overlaps on both
sides of 0.25 / 0.5 / 0.7), duplicates, score ties, false positives inside DontCare regions,
low detections of another class (the port's "ignored whatever the class" rule), and boxes of
classes that are not evaluated.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fpeval.metrics.kitti.data import KittiBoxes, make_boxes

#: (class, l, h, w) typical sizes, metres
SIZES = {"Car": (3.9, 1.5, 1.6), "Van": (5.0, 2.2, 1.9), "Truck": (10.0, 3.2, 2.5), "Pedestrian": (0.8, 1.75, 0.6),
         "Person_sitting": (0.8, 1.3, 0.6), "Cyclist": (1.8, 1.7, 0.6), "Tram": (15.0, 3.5, 2.6)}
HEIGHTS_PX = (18.0, 24.0, 25.0, 26.0, 39.0, 40.0, 41.0, 60.0, 90.0, 150.0)
TRUNCATIONS = (0.0, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6)


def _gt_frame(rng: np.random.Generator, n: int, n_dc: int):
    names = rng.choice(["Car", "Car", "Car", "Van", "Truck", "Pedestrian", "Pedestrian", "Person_sitting",
                        "Cyclist", "Cyclist"], n)
    cam = np.zeros((n, 7))
    # spread on a grid so that most boxes do not touch each other
    slots = rng.permutation(64)[:n]
    cam[:, 0] = (slots % 8) * 4.0 - 14 + rng.uniform(-0.5, 0.5, n)
    cam[:, 2] = (slots // 8) * 6.0 + 6 + rng.uniform(-0.5, 0.5, n)
    cam[:, 1] = rng.uniform(1.4, 1.9, n)
    for i, name in enumerate(names):
        length, h, w = SIZES[str(name)]
        cam[i, 3:6] = np.array([length, h, w]) * rng.uniform(0.9, 1.1, 3)
    cam[:, 6] = rng.uniform(-np.pi, np.pi, n)
    height = rng.choice(HEIGHTS_PX, n)
    x1 = rng.uniform(0, 1000, n)
    y1 = rng.uniform(100, 200, n)
    bbox = np.stack([x1, y1, x1 + height * rng.uniform(0.8, 2.5, n), y1 + height], axis=1)
    alpha = cam[:, 6] - np.arctan2(cam[:, 0], cam[:, 2])
    truncated = rng.choice(TRUNCATIONS, n)
    occluded = rng.integers(0, 4, n)
    if n_dc:
        dc_x = rng.uniform(0, 1000, n_dc)
        dc_y = rng.uniform(100, 200, n_dc)
        dc_bbox = np.stack([dc_x, dc_y, dc_x + rng.uniform(30, 120, n_dc), dc_y + rng.uniform(20, 60, n_dc)], axis=1)
        names = np.concatenate([names, ["DontCare"] * n_dc])
        cam = np.concatenate([cam, np.tile([-1000.0, -1000.0, -1000.0, -1.0, -1.0, -1.0, -10.0], (n_dc, 1))])
        bbox = np.concatenate([bbox, dc_bbox])
        alpha = np.concatenate([alpha, np.full(n_dc, -10.0)])
        truncated = np.concatenate([truncated, np.full(n_dc, -1.0)])
        occluded = np.concatenate([occluded, np.full(n_dc, -1)])
    return names, cam, bbox, alpha, truncated, occluded


def _dt_frame(rng: np.random.Generator, names, cam, bbox, alpha, n_fp: int):
    real = names != "DontCare"
    idx = np.flatnonzero(real)
    take = idx[rng.random(len(idx)) < 0.85]
    take = np.concatenate([take, rng.choice(take, min(len(take), 2))]) if len(take) else take  # duplicates
    d_names = names[take].copy()
    flip = rng.random(len(take)) < 0.08
    d_names[flip] = rng.choice(["Car", "Pedestrian", "Cyclist", "Van"], int(flip.sum()))
    d_cam = cam[take].copy()
    # jitter: some exact, some small (IoU ~0.7-0.9), some large (around 0.25 / 0.5)
    scale = rng.choice([0.0, 0.05, 0.15, 0.3, 0.5], len(take))[:, None]
    d_cam[:, [0, 2]] += rng.normal(0, 1, (len(take), 2)) * scale * d_cam[:, [5, 3]].mean(axis=1, keepdims=True)
    d_cam[:, 1] += rng.normal(0, 1, len(take)) * scale[:, 0] * 0.5
    d_cam[:, 3:6] *= 1 + rng.normal(0, 1, (len(take), 3)) * scale * 0.3
    d_cam[:, 6] += rng.normal(0, 1, len(take)) * scale[:, 0]
    d_bbox = bbox[take] + rng.normal(0, 1, (len(take), 4)) * scale * 20
    d_alpha = alpha[take] + rng.normal(0, 0.3, len(take))
    # false positives: free boxes, some inside DontCare regions, some low of any class
    fp_names = rng.choice(["Car", "Pedestrian", "Cyclist", "Car", "Truck"], n_fp)
    fp_cam = np.zeros((n_fp, 7))
    fp_cam[:, 0] = rng.uniform(-15, 15, n_fp)
    fp_cam[:, 2] = rng.uniform(5, 50, n_fp)
    fp_cam[:, 1] = rng.uniform(1.4, 1.9, n_fp)
    fp_cam[:, 3:6] = np.array([SIZES[str(n)] for n in fp_names]).reshape(n_fp, 3)
    fp_cam[:, 6] = rng.uniform(-np.pi, np.pi, n_fp)
    h = rng.choice(HEIGHTS_PX, n_fp)
    fx = rng.uniform(0, 1000, n_fp)
    fy = rng.uniform(100, 200, n_fp)
    fp_bbox = np.stack([fx, fy, fx + h * 1.5, fy + h], axis=1)
    dc = np.flatnonzero(~real)
    if len(dc) and n_fp:
        inside = rng.random(n_fp) < 0.4
        for k in np.flatnonzero(inside):
            r = bbox[rng.choice(dc)]
            w, hh = (r[2] - r[0]) * rng.uniform(0.3, 0.9), (r[3] - r[1]) * rng.uniform(0.3, 0.9)
            fp_bbox[k] = [r[0] + 2, r[1] + 2, r[0] + 2 + w, r[1] + 2 + hh]
    fp_alpha = rng.uniform(-np.pi, np.pi, n_fp)
    d_names = np.concatenate([d_names, fp_names])
    d_cam = np.concatenate([d_cam, fp_cam])
    d_bbox = np.concatenate([d_bbox, fp_bbox])
    d_alpha = np.concatenate([d_alpha, fp_alpha])
    n = len(d_names)
    score = np.round(rng.uniform(0.05, 1.0, n), 2)  # rounded: ties
    order = rng.permutation(n)
    return d_names[order], d_cam[order], d_bbox[order], d_alpha[order], score[order]


def make_case(seed: int, frames: int = 8, gt_per_frame: int = 10, fp_per_frame: int = 6,
              dont_care: int = 2) -> tuple[KittiBoxes, KittiBoxes]:
    """One generated case: ``(gt, dt)`` over ``frames`` frames (frame 0 always has boxes)."""
    rng = np.random.default_rng(seed)
    g_parts: list[tuple] = []
    d_parts: list[tuple] = []
    for f in range(frames):
        n = 0 if (f % 7 == 3) else int(rng.integers(max(1, gt_per_frame // 2), gt_per_frame + 1))
        g = _gt_frame(rng, n, int(rng.integers(0, dont_care + 1)) if n else 0)
        g_parts.append(g)
        d_parts.append(_dt_frame(rng, *g[:4], n_fp=int(rng.integers(0, fp_per_frame + 1))))
    return _stack(g_parts, gt=True), _stack(d_parts, gt=False)


def _stack(parts: list[tuple], gt: bool) -> KittiBoxes:
    counts = [len(p[0]) for p in parts]
    off = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def cat(i, shape):
        arrs = [np.asarray(p[i]).reshape(-1, *shape) for p in parts]
        return np.concatenate(arrs) if arrs else np.zeros((0, *shape))

    if gt:
        return make_boxes(off, cat(0, ()).astype(str), cat(2, (4,)), cat(3, ()), cat(1, (7,)),
                          truncated=cat(4, ()), occluded=cat(5, ()).astype(np.int64))
    return make_boxes(off, cat(0, ()).astype(str), cat(2, (4,)), cat(3, ()), cat(1, (7,)), score=cat(4, ()))


def as_detections(gt: KittiBoxes, seed: int = 0) -> KittiBoxes:
    """The GT as detections (DontCare left out), each with a distinct score: the self test."""
    keep = gt.names != "DontCare"
    g = gt.select(keep)
    score = np.random.default_rng(seed).permutation(len(g.names)) / max(len(g.names), 1) + 0.001
    return make_boxes(g.offsets, g.names, g.bbox, g.alpha, g.cam, score=score)


def oracle_arrays(name: str, gt: KittiBoxes, dt: KittiBoxes) -> dict[str, np.ndarray]:
    """The runner's arrays of one case (dimensions as mmdet3d's annos: l, h, w)."""
    out = {}
    for side, b in (("gt", gt), ("dt", dt)):
        out[f"{name}/{side}_offsets"] = b.offsets
        out[f"{name}/{side}_name"] = b.names.astype("<U16")
        out[f"{name}/{side}_truncated"] = b.truncated
        out[f"{name}/{side}_occluded"] = b.occluded
        out[f"{name}/{side}_alpha"] = b.alpha
        out[f"{name}/{side}_bbox"] = b.bbox
        out[f"{name}/{side}_dimensions"] = b.cam[:, 3:6]
        out[f"{name}/{side}_location"] = b.cam[:, 0:3]
        out[f"{name}/{side}_rotation_y"] = b.cam[:, 6]
    out[f"{name}/dt_score"] = dt.score
    return out


def write_oracle_cases(path: Path, cases: dict[str, tuple[KittiBoxes, KittiBoxes]]) -> None:
    arrays: dict[str, np.ndarray] = {"cases": np.array(list(cases), dtype="<U64")}
    for name, (gt, dt) in cases.items():
        arrays.update(oracle_arrays(name, gt, dt))
    np.savez(path, **arrays)
