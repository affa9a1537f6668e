"""Scenario builders for the Waymo metric tests (known answers and oracle parity).

A scene is a list of frames; each frame a list of boxes given as dicts
``{"box": [x, y, z, l, w, h, yaw], "cls": "VEHICLE", "points": 100, "difficulty": 0, "score": 0.9}``.
:func:`gt_dataset` / :func:`pred_dataset` turn them into fpeval datasets; the generated
families (:func:`parity_cases`) combine fpeval.synthetic with hand-made hard cases.
"""

from __future__ import annotations

import numpy as np

from fpeval.dataset import Dataset, Meta, make_dataset
from fpeval.synthetic import (
    WAYMO_CLASS_NAMES,
    SceneSpec,
    synthetic_ground_truth,
    synthetic_predictions,
)

CLS = {n: i for i, n in enumerate(WAYMO_CLASS_NAMES)}


def _dataset(kind: str, frames: list[list[dict]], frame_ids: list[str] | None = None) -> Dataset:
    ids = frame_ids or [f"ctx_{1000 + i}" for i in range(len(frames))]
    rows = [b for fr in frames for b in fr]
    box_frame = np.array([i for i, fr in enumerate(frames) for _ in fr], dtype=np.int64)
    b7 = np.array([b["box"] for b in rows], dtype=np.float64).reshape(-1, 7)
    boxes = {
        "center": b7[:, :3], "size": b7[:, 3:6], "yaw": b7[:, 6],
        "label": np.array([CLS[b.get("cls", "VEHICLE")] for b in rows], dtype=np.int16),
    }
    if kind == "gt":
        boxes["num_points"] = np.array([b.get("points", 100) for b in rows], dtype=np.int32)
        boxes["difficulty"] = np.array([b.get("difficulty", 0) for b in rows], dtype=np.int8)
    else:
        boxes["score"] = np.array([b.get("score", 0.9) for b in rows], dtype=np.float64)
    meta = Meta(kind=kind, dataset="waymo", box_frame="ego", class_names=WAYMO_CLASS_NAMES,
                allow_zero_size=True)
    return make_dataset(meta, frames={"frame_id": np.array(ids)}, boxes=boxes, box_frame=box_frame)


def gt_dataset(frames: list[list[dict]], frame_ids: list[str] | None = None) -> Dataset:
    return _dataset("gt", frames, frame_ids)


def pred_dataset(frames: list[list[dict]], frame_ids: list[str] | None = None) -> Dataset:
    return _dataset("pred", frames, frame_ids)


def box(x=10.0, y=0.0, z=1.0, l=4.0, w=2.0, h=1.5, yaw=0.0, **kw) -> dict:  # noqa: E741
    return {"box": [x, y, z, l, w, h, yaw], **kw}


# ---- generated families ------------------------------------------------------------------------
def _synthetic(seed: int, frames: int = 30, **kw) -> tuple[Dataset, Dataset]:
    spec = SceneSpec(frames=frames, seed=seed, **kw)
    gt = synthetic_ground_truth(spec)
    return gt, synthetic_predictions(gt, spec)


def _with_boxes(ds: Dataset, **cols) -> Dataset:
    b = dict(ds.boxes)
    b.update(cols)
    return make_dataset(ds.meta, frames=ds.frames, boxes=b, frame_offsets=ds.frame_offsets)


def crowd(seed: int, frames: int = 8, n_gt: int = 120, n_pred: int = 400) -> tuple[Dataset, Dataset]:
    """Pedestrians packed on a small square: big CAN components, many near-equal IoUs."""
    rng = np.random.default_rng(seed)
    g_frames, p_frames = [], []
    for _ in range(frames):
        g = [box(*rng.uniform(-6, 6, 2), 0.9, *(np.array([0.8, 0.7, 1.7]) * rng.uniform(0.9, 1.1, 3)),
                 rng.uniform(-np.pi, np.pi), cls="PEDESTRIAN", points=int(rng.integers(0, 60)),
                 difficulty=int(rng.choice([0, 0, 0, 2]))) for _ in range(n_gt)]
        p = []
        for _ in range(n_pred):
            src = g[int(rng.integers(len(g)))]["box"]
            bx = list(np.array(src) + np.r_[rng.normal(0, 0.15, 3), rng.normal(0, 0.05, 3), rng.normal(0, 0.3)])
            p.append({"box": bx, "cls": "PEDESTRIAN", "score": float(np.round(rng.uniform(0, 1), 2))})
        g_frames.append(g)
        p_frames.append(p)
    return gt_dataset(g_frames), pred_dataset(p_frames)


def duplicates(seed: int, exact_gt: bool = False) -> tuple[Dataset, Dataset]:
    """Exact copies of predictions (same box, flipped heading, other score) and, optionally, of GT."""
    gt, pred = _synthetic(seed, frames=20, gt_per_frame=30, pred_per_frame=60)
    rng = np.random.default_rng(seed)
    b = {k: v.copy() for k, v in pred.boxes.items()}
    n = pred.num_boxes
    dup = rng.random(n) < 0.4
    frame = pred.box_frame_index()
    extra = {k: v[dup] for k, v in b.items()}
    extra["yaw"] = extra["yaw"] + np.pi * (rng.random(int(dup.sum())) < 0.5)
    extra["score"] = np.where(rng.random(int(dup.sum())) < 0.5, extra["score"], rng.uniform(0, 1, int(dup.sum())))
    boxes = {k: np.concatenate([b[k], extra[k]]) for k in b}
    pred2 = make_dataset(pred.meta, frames=pred.frames, boxes=boxes, box_frame=np.concatenate([frame, frame[dup]]))
    if exact_gt:
        g = gt.boxes
        gdup = rng.random(gt.num_boxes) < 0.3
        gframe = gt.box_frame_index()
        gboxes = {k: np.concatenate([v, v[gdup]]) for k, v in g.items()}
        gboxes["difficulty"][len(gdup):] = 2 * (rng.random(int(gdup.sum())) < 0.5)
        gt = make_dataset(gt.meta, frames=gt.frames, boxes=gboxes, box_frame=np.concatenate([gframe, gframe[gdup]]))
    return gt, pred2


def score_ties(seed: int, values=(0.5,)) -> tuple[Dataset, Dataset]:
    gt, pred = _synthetic(seed, frames=20, gt_per_frame=40, pred_per_frame=80, duplicate_rate=0.3)
    rng = np.random.default_rng(seed)
    score = rng.choice(np.asarray(values, dtype=np.float64), size=pred.num_boxes)
    return gt, _with_boxes(pred, score=score)


def cutoff_scores(seed: int) -> tuple[Dataset, Dataset]:
    """Scores exactly on the float32 cutoffs (and 0, 1)."""
    gt, pred = _synthetic(seed, frames=20, gt_per_frame=40, pred_per_frame=80)
    rng = np.random.default_rng(seed)
    cut = np.concatenate([np.arange(100) * 0.01, [1.0]]).astype(np.float32).astype(np.float64)
    return gt, _with_boxes(pred, score=rng.choice(cut, size=pred.num_boxes))


def extreme_sizes(seed: int) -> tuple[Dataset, Dataset]:
    """Tiny (<= 1 cm), huge (>= 1e6 and 60 m) boxes mixed into a normal scene, detected exactly."""
    gt, pred = _synthetic(seed, frames=15, gt_per_frame=30, pred_per_frame=60)
    rng = np.random.default_rng(seed)
    gs = gt.boxes["size"].copy()
    pick = rng.random(gt.num_boxes)
    gs[pick < 0.05, rng.integers(0, 3)] = 0.01
    gs[(pick >= 0.05) & (pick < 0.08), 0] = 0.005
    gs[(pick >= 0.08) & (pick < 0.1)] = [60.0, 30.0, 10.0]
    gs[(pick >= 0.1) & (pick < 0.12), 2] = 1e6
    gt = _with_boxes(gt, size=gs)
    copies = {k: gt.boxes[k] for k in ("center", "size", "yaw", "label")}
    copies["score"] = rng.uniform(0.2, 1.0, gt.num_boxes)
    frame = gt.box_frame_index()
    boxes = {k: np.concatenate([copies[k], pred.boxes[k]]) for k in copies}
    pred = make_dataset(pred.meta, frames=pred.frames, boxes=boxes,
                        box_frame=np.concatenate([frame, pred.box_frame_index()]))
    return gt, pred


def range_straddle(seed: int) -> tuple[Dataset, Dataset]:
    """GT around 30 m and 50 m (3D distance) with predictions jittered across the edges."""
    rng = np.random.default_rng(seed)
    g_frames, p_frames = [], []
    for _ in range(20):
        g, p = [], []
        for _ in range(30):
            r = rng.choice([30.0, 50.0]) + rng.normal(0, 0.3)
            a = rng.uniform(-np.pi, np.pi)
            z = rng.normal(1.0, 2.0)
            rxy = np.sqrt(max(r * r - z * z, 1.0))
            cls = str(rng.choice(["VEHICLE", "PEDESTRIAN", "CYCLIST"]))
            size = {"VEHICLE": (4.5, 2.0, 1.7), "PEDESTRIAN": (0.9, 0.8, 1.8), "CYCLIST": (1.8, 0.7, 1.7)}[cls]
            bx = [rxy * np.cos(a), rxy * np.sin(a), z, *size, rng.uniform(-np.pi, np.pi)]
            g.append({"box": bx, "cls": cls, "points": int(rng.integers(1, 50))})
            if rng.random() < 0.8:
                jit = np.r_[rng.normal(0, 0.1, 3), 0, 0, 0, rng.normal(0, 0.1)]
                p.append({"box": list(np.array(bx) + jit), "cls": cls, "score": float(rng.uniform(0, 1))})
        g_frames.append(g)
        p_frames.append(p)
    return gt_dataset(g_frames), pred_dataset(p_frames)


def type_confusion(seed: int) -> tuple[Dataset, Dataset]:
    gt, pred = _synthetic(seed, frames=20, gt_per_frame=40, pred_per_frame=80)
    rng = np.random.default_rng(seed)
    label = pred.label.copy()
    flip = rng.random(pred.num_boxes) < 0.3
    label[flip] = rng.choice([0, 1, 2, 3], size=int(flip.sum()))
    return gt, _with_boxes(pred, label=label)


def empty_and_extra_frames(seed: int) -> tuple[Dataset, Dataset]:
    """Empty GT frames, empty prediction frames, frames only in predictions, frames only in GT."""
    gt, pred = _synthetic(seed, frames=24, gt_per_frame=30, pred_per_frame=60)
    g_keep = ~np.isin(gt.box_frame_index(), [0, 5, 6])
    p_keep = ~np.isin(pred.box_frame_index(), [1, 5, 9])
    gt = gt.select_boxes(g_keep)
    pred = pred.select_boxes(p_keep)
    # Predictions of frames 20..23 move to frames GT does not have.
    ids = pred.frame_id.copy()
    ids[20:] = np.array([f"only-pred-{i}" for i in range(len(ids) - 20)])
    frames = dict(pred.frames)
    frames["frame_id"] = ids
    pred = make_dataset(pred.meta, frames=frames, boxes=pred.boxes, frame_offsets=pred.frame_offsets)
    # And GT keeps 3 frames predictions never mention.
    return gt, pred


def low_points(seed: int) -> tuple[Dataset, Dataset]:
    gt, pred = _synthetic(seed, frames=20, gt_per_frame=40, pred_per_frame=80)
    rng = np.random.default_rng(seed)
    pts = rng.choice([0, 1, 3, 5, 6, 7, 100], size=gt.num_boxes).astype(np.int32)
    diff = np.where(rng.random(gt.num_boxes) < 0.3, 2, np.where(rng.random(gt.num_boxes) < 0.1, 1, 0)).astype(np.int8)
    return _with_boxes(gt, num_points=pts, difficulty=diff), pred


def heading_flips(seed: int) -> tuple[Dataset, Dataset]:
    return _synthetic(seed, frames=25, heading_flip_rate=0.5)


def iou_edges(seed: int) -> tuple[Dataset, Dataset]:
    """Predictions shifted along the heading so IoU = (L - d) / (L + d) sits near 0.5 and 0.7."""
    rng = np.random.default_rng(seed)
    g_frames, p_frames = [], []
    for _ in range(20):
        g, p = [], []
        for i in range(20):
            cls = ["VEHICLE", "PEDESTRIAN", "CYCLIST"][i % 3]
            length = {"VEHICLE": 4.0, "PEDESTRIAN": 1.0, "CYCLIST": 2.0}[cls]
            yaw = rng.uniform(-np.pi, np.pi)
            c = np.array([rng.uniform(-40, 40), rng.uniform(-40, 40), 1.0])
            g.append(box(*c, length, 0.8, 1.6, yaw, cls=cls, points=50))
            target = rng.choice([0.5, 0.7]) + rng.choice([-1e-6, -1e-7, 0.0, 1e-7, 1e-6, -0.01, 0.01])
            d = length * (1 - target) / (1 + target)
            pc = c + d * np.array([np.cos(yaw), np.sin(yaw), 0.0])
            p.append(box(*pc, length, 0.8, 1.6, yaw + rng.normal(0, 0.2), cls=cls, score=float(rng.uniform(0, 1))))
        g_frames.append(g)
        p_frames.append(p)
    return gt_dataset(g_frames), pred_dataset(p_frames)


def with_signs(seed: int) -> tuple[Dataset, Dataset]:
    gt, pred = _synthetic(seed, frames=20, gt_per_frame=40, pred_per_frame=80)
    rng = np.random.default_rng(seed)
    gl = gt.label.copy()
    gl[rng.random(gt.num_boxes) < 0.1] = CLS["SIGN"]
    pl = pred.label.copy()
    pl[rng.random(pred.num_boxes) < 0.1] = CLS["SIGN"]
    return _with_boxes(gt, label=gl), _with_boxes(pred, label=pl)


def lw_swapped(seed: int) -> tuple[Dataset, Dataset]:
    gt, pred = _synthetic(seed, frames=20, gt_per_frame=40, pred_per_frame=80)
    rng = np.random.default_rng(seed)
    sw = rng.random(pred.num_boxes) < 0.5
    size = pred.boxes["size"].copy()
    size[sw, 0], size[sw, 1] = pred.boxes["size"][sw, 1], pred.boxes["size"][sw, 0]
    yaw = pred.yaw + np.where(sw, np.pi / 2, 0.0)
    return gt, _with_boxes(pred, size=size, yaw=yaw)


def no_label_zones(seed: int) -> tuple[Dataset, Dataset]:
    """A fifth of the predictions flagged overlap_nlz: unmatched, they are not FPs."""
    gt, pred = _synthetic(seed, frames=20, gt_per_frame=40, pred_per_frame=80)
    rng = np.random.default_rng(seed)
    return gt, _with_boxes(pred, overlap_nlz=rng.random(pred.num_boxes) < 0.2)


def parity_cases() -> list[tuple[str, str, Dataset, Dataset]]:
    """(name, difficulty rule, gt, pred): at least 30 generated cases for the oracle."""
    cases: list[tuple[str, Dataset, Dataset]] = []
    for seed in range(4):
        cases.append((f"realistic-{seed}", *_synthetic(100 + seed, frames=25)))
    cases.append(("realistic-dense", *_synthetic(110, frames=10, gt_per_frame=100, pred_per_frame=300)))
    cases.append(("realistic-l2-heavy", *_synthetic(111, frames=25, labelled_level2_rate=0.4)))
    cases.append(("crowd-120-400", *crowd(200, frames=2)))
    cases.append(("crowd-80-250", *crowd(201, frames=4, n_gt=80, n_pred=250)))
    cases.append(("crowd-small", *crowd(205, frames=30, n_gt=15, n_pred=50)))
    for seed in range(2):
        cases.append((f"heading-flips-{seed}", *heading_flips(300 + seed)))
    for seed in range(2):
        cases.append((f"duplicates-{seed}", *duplicates(400 + seed)))
    cases.append(("duplicates-exact-gt", *duplicates(402, exact_gt=True)))
    cases.append(("score-ties-constant", *score_ties(500, (0.5,))))
    cases.append(("score-ties-coarse", *score_ties(501, (0.1, 0.3, 0.3, 0.7, 0.9))))
    cases.append(("scores-on-cutoffs", *cutoff_scores(502)))
    for seed in range(2):
        cases.append((f"empty-and-extra-frames-{seed}", *empty_and_extra_frames(600 + seed)))
    for seed in range(2):
        cases.append((f"low-points-{seed}", *low_points(700 + seed)))
    cases.append(("extreme-sizes", *extreme_sizes(800)))
    for seed in range(2):
        cases.append((f"range-straddle-{seed}", *range_straddle(900 + seed)))
    cases.append(("type-confusion", *type_confusion(1000)))
    cases.append(("iou-edges", *iou_edges(1100)))
    cases.append(("signs", *with_signs(1200)))
    cases.append(("lw-swapped", *lw_swapped(1300)))
    cases.append(("crowd-exact-duplicates", *duplicates(1400, exact_gt=True)))
    cases.append(("realistic-sparse", *_synthetic(1500, frames=40, gt_per_frame=10, pred_per_frame=20)))
    cases.append(("no-label-zones", *no_label_zones(1600)))
    out = []
    for i, (name, gt, pred) in enumerate(cases):
        out.append((name, "official" if i % 3 else "centerpoint", gt, pred))
    return out
