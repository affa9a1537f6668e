"""Waymo metric inputs: fpeval datasets or op-style arrays -> :class:`ScoringInputs`.

GT preprocessing (0-point GT dropped, the difficulty rule, types outside the reported classes
dropped) and the frame join happen here; the arrays that leave are what the op receives.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from fpeval.dataset import Dataset
from fpeval.errors import InputError
from fpeval.metrics.waymo.config import WaymoConfig, load_config
from fpeval.protocol_data import WAYMO_CONTEXT_STATS

DIFFICULTY_RULES = ("official", "centerpoint")



@dataclass
class ScoringInputs:
    """Op-style arrays of the evaluated classes, grouped by frame (stable: input order is kept
    inside a frame). Frame f's GT are rows ``g_off[f]:g_off[f+1]``, its predictions
    ``p_off[f]:p_off[f+1]``; frames are in the op's merge order (ascending frame id).

    Boxes are float32 (N, 7) [x, y, z, l, w, h, heading], the precision the op receives.
    ``g_speed``: (M, 2) float32 [speed_x, speed_y] of the GT (the op's ``ground_truth_speed``;
    0 where unknown), or None (all 0, as the op's Python entry passes without speeds).
    ``frame_context``: per frame position, (F,) str context values (``time_of_day``,
    ``location``, ``weather``; '' = unknown) when the GT has them.
    """

    g_box: np.ndarray
    g_type: np.ndarray
    g_level: np.ndarray
    g_off: np.ndarray
    p_box: np.ndarray
    p_type: np.ndarray
    p_score: np.ndarray
    p_nlz: np.ndarray
    p_off: np.ndarray
    counts: dict[str, object] = field(default_factory=dict)
    g_speed: np.ndarray | None = None
    frame_context: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.g_off) - 1


def prepare_arrays(
    gt_bbox: np.ndarray,
    gt_type: np.ndarray,
    gt_frame_id: np.ndarray,
    gt_difficulty: np.ndarray,
    pred_bbox: np.ndarray,
    pred_type: np.ndarray,
    pred_frame_id: np.ndarray,
    pred_score: np.ndarray,
    pred_overlap_nlz: np.ndarray | None = None,
    config: WaymoConfig | None = None,
    gt_speed: np.ndarray | None = None,
    include_sign: bool = False,
) -> ScoringInputs:
    """Group op-style arrays by frame and keep the evaluated classes (see :func:`evaluate_arrays`);
    SIGN too with ``include_sign`` (ONE_SHARD holds it)."""
    cfg = config or load_config()
    reported = kept_type_ids(cfg, include_sign)

    def side(bbox, types, frame_id):
        bbox = np.asarray(bbox, dtype=np.float32).reshape(-1, 7)
        types = np.asarray(types).reshape(-1)
        frame_id = np.asarray(frame_id).reshape(-1)
        if frame_id.dtype.kind not in "iu":
            frame_id = frame_id.astype(np.int64)
        return bbox, types, np.isin(types, reported), frame_id

    g_box, g_type, g_keep, g_fid = side(gt_bbox, gt_type, gt_frame_id)
    p_box, p_type, p_keep, p_fid = side(pred_bbox, pred_type, pred_frame_id)
    g_level = np.asarray(gt_difficulty).reshape(-1).astype(np.int8)
    score = np.asarray(pred_score, dtype=np.float32).reshape(-1)
    nlz = np.zeros(len(p_box), dtype=bool) if pred_overlap_nlz is None else np.asarray(pred_overlap_nlz, dtype=bool).reshape(-1)

    def sorted_ids(fid):
        return len(fid) < 2 or bool((fid[1:] >= fid[:-1]).all())

    if sorted_ids(g_fid) and sorted_ids(p_fid):
        def uniq(f):
            return f[np.concatenate([[True], f[1:] != f[:-1]])] if len(f) else f
        frames = np.union1d(uniq(g_fid), uniq(p_fid))
    else:
        frames = np.union1d(g_fid, p_fid)  # ascending: the op's std::set<int64> order

    def by_frame(keep, fid, *cols):
        if keep.all() and sorted_ids(fid):
            sorted_fid = fid  # already grouped by frame: no copies
        else:
            idx = np.flatnonzero(keep)
            order = idx[np.argsort(fid[idx], kind="stable")]
            sorted_fid = fid[order]
            cols = tuple(c[order] for c in cols)
        if len(frames) and frames[0] == 0 and frames[-1] == len(frames) - 1:
            pos = sorted_fid  # ids are already frame positions
        else:
            pos = np.searchsorted(frames, sorted_fid)
        offs = np.concatenate([[0], np.cumsum(np.bincount(pos, minlength=len(frames)))]).astype(np.int64)
        return (offs, *cols)

    speed = None
    if gt_speed is not None:  # the op: speed (0, 0) unless both speed_x and speed_y are known
        speed = np.asarray(gt_speed, dtype=np.float32).reshape(-1, 2)
        speed = np.where(np.isnan(speed).any(axis=1, keepdims=True), np.float32(0), speed)
    if speed is None:
        g_off, g_box, g_type, g_level = by_frame(g_keep, g_fid, g_box, g_type, g_level)
    else:
        g_off, g_box, g_type, g_level, speed = by_frame(g_keep, g_fid, g_box, g_type, g_level, speed)
    p_off, p_box, p_type, score, nlz = by_frame(p_keep, p_fid, p_box, p_type, score, nlz)
    return ScoringInputs(g_box=g_box, g_type=g_type.astype(np.int8), g_level=g_level, g_off=g_off,
                         p_box=p_box, p_type=p_type.astype(np.int8), p_score=score, p_nlz=nlz, p_off=p_off,
                         g_speed=speed)


def kept_type_ids(cfg: WaymoConfig, include_sign: bool = False) -> np.ndarray:
    """(T,) int64 Waymo types the inputs keep: the reported classes, then SIGN if asked."""
    ids = cfg.reported_type_ids()
    sign = cfg.type_id("SIGN")
    if include_sign and sign not in ids:
        ids = np.concatenate([ids, [sign]]).astype(np.int64)
    return ids


WAYMO_TYPES = {name: i for i, name in enumerate(load_config().type_names)}  # Label.Type ids



def _types(ds: Dataset, path: str | None) -> np.ndarray:
    names = ds.meta.class_names
    unknown = [n for n in names if n.upper() not in WAYMO_TYPES]
    if unknown:
        raise InputError(path, f"class '{unknown[0]}' is not a Waymo type (expected {', '.join(list(WAYMO_TYPES)[1:])})", field="meta.class_names")
    lut = np.array([WAYMO_TYPES[n.upper()] for n in names], dtype=np.int8)
    return lut[ds.label]


def resolve_difficulty(raw: np.ndarray, num_points: np.ndarray, rule: str = "official", level2_max_points: int = 5) -> np.ndarray:
    """GT level (1 or 2) per box. ``official``: the label if non-zero, else LEVEL_2 if
    num_points <= 5 else LEVEL_1 (OpenPCDet and compute_detection_metrics_main). ``centerpoint``:
    the points rule for every box (det3d writes GT without the label)."""
    by_points = np.where(np.asarray(num_points) <= level2_max_points, 2, 1)
    if rule == "official":
        raw = np.asarray(raw).astype(np.int64)
        return np.where(raw != 0, raw, by_points).astype(np.int64)
    if rule == "centerpoint":
        return by_points.astype(np.int64)
    raise ValueError(f"difficulty rule must be one of {DIFFICULTY_RULES}")


# Box columns :func:`prepare` reads; a caller may drop the others first (see slim()).
SCORING_COLUMNS = ("center", "size", "yaw", "label", "score", "num_points", "difficulty", "overlap_nlz", "velocity")
#: Per-frame context columns (``context.stats`` of v1 / v2 Waymo GT) the frame-context breakdowns read.
CONTEXT_COLUMNS = WAYMO_CONTEXT_STATS



def slim(ds: Dataset) -> Dataset:
    """The same dataset with only the box columns scoring reads (the rest can be freed)."""
    return replace(ds, boxes={k: v for k, v in ds.boxes.items() if k in SCORING_COLUMNS},
                   frames={k: v for k, v in ds.frames.items() if k == "frame_id" or k in CONTEXT_COLUMNS})


def _boxes32(ds: Dataset, keep: np.ndarray) -> np.ndarray:
    """(n, 7) float32 [x, y, z, l, w, h, yaw] of the kept rows, without a float64 (N, 7) copy."""
    every = bool(keep.all())
    out = np.empty((ds.num_boxes if every else int(keep.sum()), 7), dtype=np.float32)
    for c, (name, col) in enumerate([("center", 0), ("center", 1), ("center", 2), ("size", 0), ("size", 1), ("size", 2)]):
        values = ds.boxes[name][:, col]
        out[:, c] = values if every else values[keep]  # one column at a time: small temporaries
    out[:, 6] = ds.yaw if every else ds.yaw[keep]
    return out


def evaluated_gt(gt: Dataset, difficulty_rule: str = "official", config: WaymoConfig | None = None,
                 gt_path: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The GT preprocessing of :func:`prepare`, per GT row: ``(type, level, reported, keep)``.

    type: (G,) int8 Waymo Label.Type; level: (G,) int64 resolved 1 / 2; reported: (G,) bool a
    reported class; keep: (G,) bool evaluated (reported and more than the dropped points).
    """
    cfg = config or load_config()
    g_type = _types(gt, gt_path)
    pts = gt.boxes["num_points"].astype(np.int64)
    unknown_pts = pts < 0
    if unknown_pts.any():
        row = int(np.flatnonzero(unknown_pts)[0])
        raise InputError(gt_path, "num_points is unknown (-1): the Waymo metric needs num_lidar_points_in_box to drop 0-point GT and resolve LEVEL_2", field="num_points", row=row)
    raw = gt.boxes["difficulty"].astype(np.int64)
    bad = (raw < 0) | (raw > 2)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InputError(gt_path, f"difficulty {raw[row]} is not 0 (unlabelled), 1 or 2", field="difficulty", row=row)
    level = resolve_difficulty(raw, pts, difficulty_rule, cfg.level2_max_points)
    reported = np.isin(g_type, cfg.reported_type_ids())
    return g_type, level, reported, reported & (pts > cfg.drop_num_points_at_most)


def prepare(
    gt: Dataset,
    pred: Dataset,
    difficulty_rule: str = "official",
    config: WaymoConfig | None = None,
    gt_path: str | None = None,
    pred_path: str | None = None,
    include_sign: bool = False,
) -> ScoringInputs:
    """Check two fpeval datasets and turn them into :class:`ScoringInputs` (InputError if bad).

    GT: the community rule (0-point GT dropped, difficulty by ``difficulty_rule``), SIGN dropped
    unless ``include_sign`` (ONE_SHARD). GT speed from the ``velocity`` column (NaN -> 0, the
    op's rule for an object without speed); frame context from the GT's context columns.
    Frames are joined by frame id: GT frames in file order, then frames only predictions have.
    The result no longer refers to the datasets, so a caller may free them before scoring.
    """
    cfg = config or load_config()
    if gt.meta.kind != "gt":
        raise InputError(gt_path, f"expected ground truth (kind 'gt'), got kind '{gt.meta.kind}'", field="meta.kind")
    if pred.meta.kind != "pred":
        raise InputError(pred_path, f"expected predictions (kind 'pred'), got kind '{pred.meta.kind}': a ground-truth file given as predictions?", field="meta.kind")
    g_type, level, reported, g_keep = evaluated_gt(gt, difficulty_rule, cfg, gt_path)
    kept = kept_type_ids(cfg, include_sign)
    if include_sign:
        g_keep = np.isin(g_type, kept) & (gt.boxes["num_points"].astype(np.int64) > cfg.drop_num_points_at_most)
    p_type = _types(pred, pred_path)
    pts = gt.boxes["num_points"].astype(np.int64)

    score = pred.score
    bad = ~np.isfinite(score) | (score < 0) | (score > 1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InputError(pred_path, f"score {score[row]} is outside [0, 1]", field="score", row=row)
    p_keep = np.isin(p_type, kept)
    p_reported = np.isin(p_type, cfg.reported_type_ids())

    # Frames: GT frames in file order, then frames only predictions have; ids are positions.
    index = {fid: i for i, fid in enumerate(gt.frame_id.tolist())}
    extra = [fid for fid in pred.frame_id.tolist() if fid not in index]
    for fid in extra:
        index[fid] = len(index)
    pred_frame_pos = np.array([index[f] for f in pred.frame_id.tolist()], dtype=np.int32)
    g_frame = np.repeat(np.arange(gt.num_frames, dtype=np.int32), np.diff(gt.frame_offsets))
    p_frame = np.repeat(pred_frame_pos, np.diff(pred.frame_offsets))
    nlz = pred.boxes.get("overlap_nlz")
    velocity = gt.boxes.get("velocity")

    inputs = prepare_arrays(
        _boxes32(gt, g_keep), g_type[g_keep], g_frame[g_keep], level[g_keep],
        _boxes32(pred, p_keep), p_type[p_keep], p_frame[p_keep], score[p_keep],
        None if nlz is None else nlz[p_keep], config=cfg,
        gt_speed=None if velocity is None else velocity[g_keep], include_sign=include_sign,
    )
    n_all = len(index)
    for name in CONTEXT_COLUMNS:
        if name in gt.frames:
            col = np.full(n_all, "", dtype=object)
            col[:gt.num_frames] = np.asarray(gt.frames[name]).astype(str)
            inputs.frame_context[name] = col.astype(str)
    # Frames without any evaluated box add nothing; the op-style arrays only know frames with
    # boxes, so pad the offsets to every frame of the union (harmless, and counts stay honest).
    inputs = _pad_frames(inputs, g_frame[g_keep], p_frame[p_keep], len(index))
    per_class: dict[str, dict[str, int]] = {}
    for name in cfg.reported_types:
        t = cfg.type_id(name)
        g = g_keep & (g_type == t)
        per_class[name] = {
            "gt_level_1": int((g & (level <= 1)).sum()),
            "gt_level_2": int(g.sum()),
            "predictions": int((p_reported & (p_type == t)).sum()),
        }
    inputs.counts = {
        "frames_ground_truth": int(gt.num_frames),
        "frames_only_in_predictions": int(len(extra)),
        "gt_dropped_zero_points": int((reported & (pts <= cfg.drop_num_points_at_most)).sum()),
        "gt_not_evaluated_type": int((~reported).sum()),
        "predictions_not_evaluated_type": int((~p_reported).sum()),
        "per_class": per_class,
    }
    return inputs


def _pad_frames(inputs: ScoringInputs, g_frame: np.ndarray, p_frame: np.ndarray, n_frames: int) -> ScoringInputs:
    """Offsets over all ``n_frames`` frame positions (prepare_arrays knows only frames with boxes)."""
    def offs(frame):
        return np.concatenate([[0], np.cumsum(np.bincount(frame, minlength=n_frames))]).astype(np.int64)

    inputs.g_off = offs(g_frame)
    inputs.p_off = offs(p_frame)
    return inputs

