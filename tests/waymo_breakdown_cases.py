"""Generated cases for the Waymo breakdown generators (VELOCITY, SIZE, ONE_SHARD, ALL_BUT_SIGN,
frame context), built to sit on each rule's edges; used against the op and by the unit tests.

* speeds exactly on the float constants 0.2 / 1 / 3 / 10 m/s and one float32 step either side,
  along x, along y and split over both; unknown (NaN) speeds;
* boxes whose largest side is exactly 7 m, one float32 step below / above, on each axis;
* predictions between two GT of different speeds (IoU with both >= 0.01 but below the match
  threshold), exact IoU ties between two GT (the later GT wins), IoU right around 0.01, and
  predictions matched to one GT while overlapping another;
* SIGN boxes among the others (ONE_SHARD holds them, ALL_BUT_SIGN leaves them out).
"""

from __future__ import annotations

import numpy as np

from fpeval.dataset import Dataset, make_dataset
from tests.waymo_cases import _synthetic, _with_boxes, box, gt_dataset, pred_dataset

SIZES = {"VEHICLE": (4.5, 2.0, 1.7), "PEDESTRIAN": (0.9, 0.8, 1.8), "CYCLIST": (1.8, 0.7, 1.7), "SIGN": (0.6, 0.1, 0.8)}
EDGES = (0.2, 1.0, 3.0, 10.0)


def _edge_speeds(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 2) float64 speeds on / around the VELOCITY edges (float32 values), some NaN."""
    out = np.empty((n, 2))
    for i in range(n):
        e = np.float32(rng.choice(EDGES))
        mag = float(rng.choice([e, np.nextafter(e, np.float32(0)), np.nextafter(e, np.float32(100)), e]))
        kind = rng.integers(0, 5)
        if kind == 0:
            out[i] = (mag, 0.0)
        elif kind == 1:
            out[i] = (0.0, -mag)
        elif kind == 2:
            out[i] = (0.6 * mag, 0.8 * mag)  # |v| = mag up to rounding
        elif kind == 3:
            out[i] = rng.uniform(-12, 12, 2)
        else:
            out[i] = (np.nan, np.nan) if rng.random() < 0.5 else (np.nan, 1.0)
    return out.astype(np.float32).astype(np.float64)


def _with_speed(gt: Dataset, speed: np.ndarray) -> Dataset:
    return _with_boxes(gt, velocity=speed)


def velocity_edges(seed: int) -> tuple[Dataset, Dataset]:
    """A realistic scene whose GT speeds sit on the VELOCITY edges."""
    gt, pred = _synthetic(seed, frames=20, gt_per_frame=40, pred_per_frame=90, duplicate_rate=0.2)
    rng = np.random.default_rng(seed)
    return _with_speed(gt, _edge_speeds(rng, gt.num_boxes)), pred


def cross_shard_overlaps(seed: int) -> tuple[Dataset, Dataset]:
    """GT side by side with different speeds and predictions straddling them (see module doc)."""
    rng = np.random.default_rng(seed)
    g_frames, p_frames, speeds = [], [], []
    for _ in range(16):
        g, p = [], []
        for _ in range(10):
            cls = str(rng.choice(["VEHICLE", "PEDESTRIAN", "CYCLIST"]))
            length, width, height = SIZES[cls]
            c = np.array([rng.uniform(-60, 60), rng.uniform(-60, 60), 1.0])
            gap = length * rng.choice([1.0, 1.1, 1.3])
            a = box(*c, length, width, height, 0.0, cls=cls, points=int(rng.integers(1, 30)),
                    difficulty=int(rng.choice([0, 0, 2])))
            b = box(c[0] + gap, c[1], c[2], length, width, height, 0.0, cls=cls, points=int(rng.integers(1, 30)))
            g += [a, b]
            speeds += [[rng.choice([0.0, 0.5, 2.0, 5.0, 20.0]), 0.0], [rng.choice([0.0, 0.5, 2.0, 5.0, 20.0]), 0.0]]
            s = float(np.round(rng.uniform(0, 1), 2))
            kind = rng.integers(0, 5)
            if kind == 0:  # exactly between the two: equal IoU with both, the later GT wins
                p.append(box(c[0] + gap / 2, c[1], c[2], length, width, height, 0.0, cls=cls, score=s))
            elif kind == 1:  # mostly on a, a little on b
                p.append(box(c[0] + gap * rng.uniform(0.55, 0.9), c[1], c[2], length, width, height, 0.0, cls=cls, score=s))
            elif kind == 2:  # matched to a, touching b
                p.append(box(c[0] + 0.05, c[1], c[2], length * 1.2, width, height, 0.0, cls=cls, score=s))
            elif kind == 3:  # IoU near 0.01 with b only
                d = length * (1 - 0.0101) / (1 + 0.0101) * rng.choice([0.999, 1.0, 1.001])
                p.append(box(c[0] + gap + d, c[1], c[2], length, width, height, 0.0, cls=cls, score=s))
            else:  # two predictions: one matched, one duplicate overlapping both
                p.append(box(c[0], c[1], c[2], length, width, height, 0.05, cls=cls, score=s))
                p.append(box(c[0] + gap * 0.5, c[1] + 0.1, c[2], length, width, height, 0.0, cls=cls,
                             score=float(np.round(rng.uniform(0, 1), 2))))
        g_frames.append(g)
        p_frames.append(p)
    gt = gt_dataset(g_frames)
    return _with_speed(gt, np.array(speeds, dtype=np.float64)), pred_dataset(p_frames)


def size_edges(seed: int) -> tuple[Dataset, Dataset]:
    """Vehicles whose largest side is 7 m exactly or one float32 step away, on each axis, and
    predictions jittered across the edge (a small prediction on a large GT)."""
    rng = np.random.default_rng(seed)
    seven = np.float32(7.0)
    g_frames, p_frames = [], []
    for _ in range(20):
        g, p = [], []
        for _ in range(20):
            edge = float(rng.choice([seven, np.nextafter(seven, np.float32(0)), np.nextafter(seven, np.float32(20)),
                                     np.float32(rng.uniform(5, 12))]))
            dims = [float(rng.uniform(1.5, 3.0)), float(rng.uniform(1.5, 2.5)), float(rng.uniform(1.5, 3.5))]
            dims[int(rng.integers(0, 3))] = edge
            c = [rng.uniform(-70, 70), rng.uniform(-70, 70), rng.uniform(0, 2)]
            cls = "VEHICLE" if rng.random() < 0.8 else str(rng.choice(["PEDESTRIAN", "CYCLIST"]))
            g.append(box(*c, *dims, rng.uniform(-np.pi, np.pi), cls=cls, points=int(rng.integers(1, 40))))
            if rng.random() < 0.85:
                pd = list(dims)
                axis = int(np.argmax(dims))
                pd[axis] = float(rng.choice([edge, float(np.nextafter(seven, np.float32(0))), float(seven),
                                             edge * rng.uniform(0.97, 1.03)]))
                jit = rng.normal(0, 0.1, 3)
                p.append(box(*(np.array(c) + jit), *pd, g[-1]["box"][6] + rng.normal(0, 0.1), cls=cls,
                             score=float(rng.uniform(0, 1))))
        g_frames.append(g)
        p_frames.append(p)
    return gt_dataset(g_frames), pred_dataset(p_frames)


def signs_mixed(seed: int) -> tuple[Dataset, Dataset]:
    """A scene with SIGN GT and predictions, some on top of other classes' boxes."""
    gt, pred = _synthetic(seed, frames=15, gt_per_frame=30, pred_per_frame=70)
    rng = np.random.default_rng(seed)
    sign = 2  # index of SIGN in WAYMO_CLASS_NAMES
    gl = gt.label.copy()
    gl[rng.random(gt.num_boxes) < 0.15] = sign
    pl = pred.label.copy()
    pl[rng.random(pred.num_boxes) < 0.15] = sign
    gt = _with_boxes(gt, label=gl)
    # Sign predictions exactly on some vehicle GT (another type: IoU 0 in the op, never a match).
    frame = gt.box_frame_index()
    pick = np.flatnonzero((gl != sign) & (rng.random(gt.num_boxes) < 0.2))
    extra = {"center": gt.boxes["center"][pick], "size": gt.boxes["size"][pick], "yaw": gt.boxes["yaw"][pick],
             "label": np.full(len(pick), sign, dtype=np.int16), "score": rng.uniform(0, 1, len(pick))}
    boxes = {k: np.concatenate([pred.boxes[k] if k != "label" else pl, extra[k]]) for k in extra}
    pred = make_dataset(pred.meta, frames=pred.frames, boxes=boxes,
                        box_frame=np.concatenate([pred.box_frame_index(), frame[pick]]))
    return _with_speed(gt, _edge_speeds(rng, gt.num_boxes)), pred


def with_context(gt: Dataset, seed: int) -> Dataset:
    """The GT with per-frame ``time_of_day`` / ``location`` / ``weather`` (some frames unknown)."""
    rng = np.random.default_rng(seed)
    n = gt.num_frames
    frames = dict(gt.frames)
    frames["time_of_day"] = rng.choice(["Day", "Dawn/Dusk", "Night", ""], size=n, p=[0.5, 0.2, 0.2, 0.1])
    frames["location"] = rng.choice(["location_phx", "location_sf", "location_other"], size=n)
    frames["weather"] = rng.choice(["sunny", "rain"], size=n)
    return make_dataset(gt.meta, frames=frames, boxes=gt.boxes, frame_offsets=gt.frame_offsets)


def breakdown_cases() -> list[tuple[str, Dataset, Dataset]]:
    """(name, gt, pred) of the sweep; every GT has speeds."""
    cases = [
        ("velocity-edges-0", *velocity_edges(2000)),
        ("velocity-edges-1", *velocity_edges(2001)),
        ("cross-shard-overlaps-0", *cross_shard_overlaps(2100)),
        ("cross-shard-overlaps-1", *cross_shard_overlaps(2101)),
        ("size-edges-0", *size_edges(2200)),
        ("size-edges-1", *size_edges(2201)),
        ("signs-mixed", *signs_mixed(2300)),
    ]
    rng = np.random.default_rng(2400)
    from tests.waymo_cases import crowd, duplicates, no_label_zones, range_straddle

    for name, (gt, pred) in (("crowd", crowd(2401, frames=3, n_gt=60, n_pred=200)),
                             ("duplicates-exact-gt", duplicates(2402, exact_gt=True)),
                             ("no-label-zones", no_label_zones(2403)),
                             ("range-straddle", range_straddle(2404))):
        cases.append((name, _with_speed(gt, _edge_speeds(rng, gt.num_boxes)), pred))
    return cases


def quick_case() -> tuple[Dataset, Dataset]:
    """One small case touching every rule (the default-tier oracle check)."""
    g1, p1 = cross_shard_overlaps(2500)
    g2, p2 = size_edges(2501)
    g3, p3 = signs_mixed(2502)
    parts = [(g1, p1), (g2, p2), (g3, p3)]
    gts, preds = [], []
    for i, (g, p) in enumerate(parts):
        ids = np.array([f"q{i}_{f}" for f in range(4)])  # the first 4 frames of each
        gts.append((g, ids))
        preds.append((p, ids))
    return _concat(gts), _concat(preds)


def _concat(parts: list[tuple[Dataset, np.ndarray]]) -> Dataset:
    boxes: dict[str, list[np.ndarray]] = {}
    frames, box_frame, base = [], [], 0
    cols = set.intersection(*(set(ds.boxes) for ds, _ in parts))
    for ds, ids in parts:
        keep = ds.box_frame_index() < len(ids)
        for k in cols:
            boxes.setdefault(k, []).append(ds.boxes[k][keep])
        box_frame.append(ds.box_frame_index()[keep] + base)
        frames.append(ids)
        base += len(ids)
    if "velocity" not in cols and any("velocity" in ds.boxes for ds, _ in parts):
        boxes["velocity"] = [ds.boxes.get("velocity", np.full((ds.num_boxes, 2), np.nan))[ds.box_frame_index() < len(ids)]
                             for ds, ids in parts]
    ds0 = parts[0][0]
    return make_dataset(ds0.meta, frames={"frame_id": np.concatenate(frames)},
                        boxes={k: np.concatenate(v) for k, v in boxes.items()}, box_frame=np.concatenate(box_frame))
