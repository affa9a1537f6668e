"""The Waymo Open Dataset 3D detection metrics (AP / APH at LEVEL_1 / LEVEL_2), without TensorFlow.

Reproduces ``waymo_open_dataset.metrics.ops.py_metrics_ops.detection_metrics`` of package 1.6.7
with the community config (metrics/configs/waymo_detection.json); docs/waymo_metrics.md says
what is computed and where fpeval's choices lie.

* :func:`evaluate` scores two fpeval datasets (``kind='pred'`` against ``kind='gt'``): GT
  preprocessing (0-point GT dropped, difficulty rule, SIGN dropped), frames joined by frame id.
* :func:`evaluate_arrays` is the op's own interface: already-preprocessed arrays with int64
  frame ids, as the op takes them (used by the parity tests).

Both return a :class:`WaymoResult` (plain data: lists, dicts, numpy arrays).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from fpeval.dataset import Dataset
from fpeval.errors import InputError
from fpeval.metrics.waymo.ap import average_precision, legacy_average_precision, precision_recall
from fpeval.metrics.waymo.config import WaymoConfig, load_config
from fpeval.metrics.waymo.measurements import (
    FN1,
    FN2,
    FP,
    TP,
    candidate_pairs,
    frame_measurements,
    heading_accuracy,
    ordered_sum_ha,
    quantized_weight,
)

__all__ = [
    "BreakdownEntry", "ScoringInputs", "WaymoResult", "evaluate", "evaluate_arrays", "evaluate_inputs",
    "prepare", "prepare_arrays", "resolve_difficulty", "slim", "warm_up",
]

DIFFICULTY_RULES = ("official", "centerpoint")
BREAKDOWNS = ("none", "range")
FRAME_CHUNK = 2048  # frames per kernel call: bounds the per-frame buffers and float64 copies


@dataclass
class BreakdownEntry:
    """One breakdown entry of the op (one shard at one difficulty level).

    ``name`` is the op's name (``OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1``, ``RANGE_TYPE_VEHICLE_[0, 30)_LEVEL_2``);
    arrays are (K,) per score cutoff: precision / recall / precision_ha float32, tp / fp / fn int64.
    """

    name: str
    generator: str
    class_name: str
    shard: str
    level: int
    ap: float
    aph: float
    precision: np.ndarray
    recall: np.ndarray
    precision_ha: np.ndarray
    tp: np.ndarray
    fp: np.ndarray
    fn: np.ndarray


@dataclass
class WaymoResult:
    entries: list[BreakdownEntry]
    score_cutoffs: np.ndarray
    counts: dict[str, object] = field(default_factory=dict)
    options: dict[str, object] = field(default_factory=dict)

    def entry(self, name: str) -> BreakdownEntry:
        for e in self.entries:
            if e.name == name:
                return e
        raise KeyError(name)

    def table(self, generator: str = "OBJECT_TYPE", shard: str = "") -> dict[str, dict[str, dict[str, float]]]:
        """{class: {"LEVEL_k": {"AP", "APH"}}} plus "ALL_NS" (the mean of the classes)."""
        out: dict[str, dict[str, dict[str, float]]] = {}
        for e in self.entries:
            if e.generator == generator and e.shard == shard:
                out.setdefault(e.class_name, {})[f"LEVEL_{e.level}"] = {"AP": e.ap, "APH": e.aph}
        if out:
            all_ns: dict[str, dict[str, float]] = {}
            classes = list(out)
            for level in out[classes[0]]:
                all_ns[level] = {
                    key: float(np.mean([out[c][level][key] for c in classes])) for key in ("AP", "APH")
                }
            out["ALL_NS"] = all_ns
        return out

    def to_json(self) -> dict[str, object]:
        """The ``fpeval score --json`` document."""
        breakdowns: dict[str, object] = {}
        for e in self.entries:
            if e.generator != "OBJECT_TYPE":
                key = f"{e.generator}_{e.shard}"
                if key not in breakdowns:
                    breakdowns[key] = self.table(e.generator, e.shard)
        return {"protocol": "waymo", "metrics": self.table(), "breakdowns": breakdowns, "counts": self.counts}

    def pr_arrays(self) -> dict[str, np.ndarray]:
        """Arrays for ``--pr-out``: one row per breakdown entry, one column per cutoff."""
        return {
            "names": np.array([e.name for e in self.entries]),
            "score_cutoffs": self.score_cutoffs,
            "ap": np.array([e.ap for e in self.entries], dtype=np.float64),
            "aph": np.array([e.aph for e in self.entries], dtype=np.float64),
            "precision": np.stack([e.precision for e in self.entries]),
            "recall": np.stack([e.recall for e in self.entries]),
            "precision_ha": np.stack([e.precision_ha for e in self.entries]),
            "tp": np.stack([e.tp for e in self.entries]),
            "fp": np.stack([e.fp for e in self.entries]),
            "fn": np.stack([e.fn for e in self.entries]),
        }


# ---- the op's interface ----------------------------------------------------------------------
@dataclass
class ScoringInputs:
    """Op-style arrays of the evaluated classes, grouped by frame (stable: input order is kept
    inside a frame). Frame f's GT are rows ``g_off[f]:g_off[f+1]``, its predictions
    ``p_off[f]:p_off[f+1]``; frames are in the op's merge order (ascending frame id).

    Boxes are float32 (N, 7) [x, y, z, l, w, h, heading], the precision the op receives.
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
) -> ScoringInputs:
    """Group op-style arrays by frame and keep the evaluated classes (see :func:`evaluate_arrays`)."""
    cfg = config or load_config()
    reported = cfg.reported_type_ids()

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

    g_off, g_box, g_type, g_level = by_frame(g_keep, g_fid, g_box, g_type, g_level)
    p_off, p_box, p_type, score, nlz = by_frame(p_keep, p_fid, p_box, p_type, score, nlz)
    return ScoringInputs(g_box=g_box, g_type=g_type.astype(np.int8), g_level=g_level, g_off=g_off,
                         p_box=p_box, p_type=p_type.astype(np.int8), p_score=score, p_nlz=nlz, p_off=p_off)


def evaluate_arrays(
    gt_bbox: np.ndarray,
    gt_type: np.ndarray,
    gt_frame_id: np.ndarray,
    gt_difficulty: np.ndarray,
    pred_bbox: np.ndarray,
    pred_type: np.ndarray,
    pred_frame_id: np.ndarray,
    pred_score: np.ndarray,
    pred_overlap_nlz: np.ndarray | None = None,
    breakdown: str = "none",
    legacy_ap: bool = False,
    config: WaymoConfig | None = None,
    progress: Callable[[int], None] | None = None,
) -> WaymoResult:
    """Score op-style arrays: bbox (N, 7) [x, y, z, l, w, h, heading] (used as float32),
    type (N,) Waymo Label.Type, frame_id (N,) int64, GT difficulty (M,) resolved (1 / 2; 0 counts
    as LEVEL_1 as in the op), score (N,) (used as float32), overlap_nlz (N,) bool.

    Objects of types outside the reported classes (UNKNOWN, SIGN) are ignored, as they are under
    OBJECT_TYPE (SIGN forms its own shard there, which does not touch the others). Frames are the
    union of both sides' ids, merged in ascending id order as the op does.
    """
    inputs = prepare_arrays(gt_bbox, gt_type, gt_frame_id, gt_difficulty, pred_bbox, pred_type,
                            pred_frame_id, pred_score, pred_overlap_nlz, config)
    return evaluate_inputs(inputs, breakdown=breakdown, legacy_ap=legacy_ap, config=config, progress=progress)


def evaluate_inputs(
    inputs: ScoringInputs,
    breakdown: str = "none",
    legacy_ap: bool = False,
    config: WaymoConfig | None = None,
    progress: Callable[[int], None] | None = None,
    workers: int = 0,
) -> WaymoResult:
    """Score prepared inputs, FRAME_CHUNK frames at a time (memory stays bounded).

    ``workers``: threads the frame kernels run on (0 = one per core); results do not depend on it.
    """
    cfg = config or load_config()
    if breakdown not in BREAKDOWNS:
        raise ValueError(f"breakdown must be one of {BREAKDOWNS}")
    cutoffs = cfg.score_cutoffs()
    n_cut = len(cutoffs)
    reported = cfg.reported_type_ids()
    type_to_class = np.full(256, -1, dtype=np.int64)
    type_to_class[reported] = np.arange(len(reported))
    gens = [("OBJECT_TYPE", len(reported), [""])]
    if breakdown == "range":
        gens.append(("RANGE", 3 * len(reported), list(cfg.range_shard_names)))
    counts = [np.zeros((n_sh, n_cut, 4), dtype=np.int64) for _, n_sh, _ in gens]
    sum_ha = [np.zeros((n_sh, n_cut), dtype=np.float32) for _, n_sh, _ in gens]
    n_frames = inputs.n_frames
    n_pairs = 0
    for f0 in range(0, n_frames, FRAME_CHUNK):
        f1 = min(n_frames, f0 + FRAME_CHUNK)
        ga, gb = inputs.g_off[f0], inputs.g_off[f1]
        pa, pb = inputs.p_off[f0], inputs.p_off[f1]
        g_off = inputs.g_off[f0:f1 + 1] - ga
        p_off = inputs.p_off[f0:f1 + 1] - pa
        g_box = inputs.g_box[ga:gb].astype(np.float64)
        p_box = inputs.p_box[pa:pb].astype(np.float64)
        g_type = inputs.g_type[ga:gb].astype(np.int64)
        p_type = inputs.p_type[pa:pb].astype(np.int64)
        g_cls, p_cls = type_to_class[g_type], type_to_class[p_type]
        g_level = inputs.g_level[ga:gb].astype(np.int64)
        score32 = inputs.p_score[pa:pb]
        # Number of cutoffs each prediction passes (score >= cutoff, float32); NaN passes none.
        kmax = np.searchsorted(cutoffs, score32, side="right").astype(np.int64)
        kmax[np.isnan(score32)] = 0
        nlz = inputs.p_nlz[pa:pb]
        e_p, e_g, e_w, e_ha, e_off = _can_pairs(p_box, p_cls, p_type, p_off, g_box, g_cls, g_off, cfg, workers)
        n_pairs += len(e_p)
        for gi, (gen, n_sh, _names) in enumerate(gens):
            if gen == "OBJECT_TYPE":
                g_shard, p_shard = g_cls, p_cls
            else:
                g_shard = 3 * g_cls + _range_bin(g_box, cfg)
                p_shard = 3 * p_cls + _range_bin(p_box, cfg)
            c, s = frame_measurements(0, f1 - f0, n_sh, n_cut, p_off, p_shard, kmax, nlz,
                                      g_off, g_shard, g_level, e_off, e_p, e_g, e_w, e_ha, workers=workers)
            counts[gi] += c.sum(axis=0, dtype=np.int64)
            ordered_sum_ha(sum_ha[gi], s)
        if progress is not None:
            progress(f1 - f0)

    entries: list[BreakdownEntry] = []
    integrate = legacy_average_precision if legacy_ap else average_precision
    args = (cfg.desired_recall_delta, cfg.recall_delta_tolerance)
    for gi, (gen, n_sh, shard_names) in enumerate(gens):
        for sh in range(n_sh):
            ci, shard = (sh, "") if gen == "OBJECT_TYPE" else (sh // 3, shard_names[sh % 3])
            cname = cfg.reported_types[ci]
            for level in cfg.levels:
                tp = counts[gi][sh, :, TP]
                fp = counts[gi][sh, :, FP]
                fn = counts[gi][sh, :, FN1 if level == 1 else FN2]
                precision, recall, precision_ha = precision_recall(tp, fp, fn, sum_ha[gi][sh])
                name = (f"OBJECT_TYPE_TYPE_{cname}_LEVEL_{level}" if gen == "OBJECT_TYPE"
                        else f"RANGE_TYPE_{cname}_{shard}_LEVEL_{level}")
                entries.append(BreakdownEntry(
                    name=name, generator=gen, class_name=cname, shard=shard, level=level,
                    ap=integrate(precision, recall, *args), aph=integrate(precision_ha, recall, *args),
                    precision=precision, recall=recall, precision_ha=precision_ha,
                    tp=tp.copy(), fp=fp.copy(), fn=fn.copy(),
                ))
    extra = dict(inputs.counts)
    counts_doc = {
        "frames": int(n_frames),
        **{k: extra.pop(k) for k in ("frames_ground_truth", "frames_only_in_predictions") if k in extra},
        "gt_boxes": int(len(inputs.g_box)),
        **{k: extra.pop(k) for k in ("gt_dropped_zero_points", "gt_not_evaluated_type") if k in extra},
        "predictions": int(len(inputs.p_box)),
        **extra,
        "pairs_can_match": int(n_pairs),
    }
    return WaymoResult(entries=entries, score_cutoffs=cutoffs, counts=counts_doc,
                       options={"breakdown": breakdown, "legacy_ap": legacy_ap})


def warm_up() -> None:
    """Load every numba kernel of the metric from the cache (or compile it) on a tiny input.

    The CLI calls this while the input files are read in other threads, so that numba's start-up
    overlaps with decompression."""
    box = np.array([[10.0, 0.0, 1.0, 4.0, 2.0, 1.5, 0.0]])
    two = np.repeat(box, 2, axis=0)
    evaluate_arrays(two, [1, 1], [0, 0], [1, 2], np.repeat(box, 3, axis=0), [1, 1, 2], [0, 0, 1],
                    [0.9, 0.5, 0.3], breakdown="range")


def _range_bin(box: np.ndarray, cfg: WaymoConfig) -> np.ndarray:
    r = np.sqrt(box[:, 0] * box[:, 0] + box[:, 1] * box[:, 1] + box[:, 2] * box[:, 2])
    near, mid = cfg.range_edges
    return np.where(r < near, 0, np.where(r < mid, 1, 2)).astype(np.int64)


def _can_pairs(p_box, p_cls, p_type, p_off, g_box, g_cls, g_off, cfg: WaymoConfig, workers: int = 0):
    """Pairs that can match: IoU (float32, as the op caches it) >= threshold of the prediction type.

    Returns pred index, gt index, quantised weight (int64), heading accuracy (float32), and the
    CSR offsets of the pairs over frames.
    """
    from fpeval.metrics.iou import iou_3d_aligned

    cand_p, cand_g = candidate_pairs(p_box, p_cls, p_off, g_box, g_cls, g_off, workers)
    if len(cand_p):
        iou32 = np.asarray(iou_3d_aligned(p_box[cand_p], g_box[cand_g]), dtype=np.float64).astype(np.float32)
    else:
        iou32 = np.zeros(0, dtype=np.float32)
    can = iou32 >= cfg.thresholds32()[p_type[cand_p]]
    e_p, e_g, iou32 = cand_p[can], cand_g[can], iou32[can]
    e_w = quantized_weight(iou32, cfg.iou_quantization)
    e_ha = heading_accuracy(p_box[e_p, 6], g_box[e_g, 6])
    n_frames = len(p_off) - 1
    frame_of_pred = np.repeat(np.arange(n_frames), np.diff(p_off))
    e_off = np.concatenate([[0], np.cumsum(np.bincount(frame_of_pred[e_p], minlength=n_frames))]).astype(np.int64)
    return e_p, e_g, e_w, e_ha, e_off


# ---- fpeval datasets -------------------------------------------------------------------------
WAYMO_TYPES = {"UNKNOWN": 0, "VEHICLE": 1, "PEDESTRIAN": 2, "SIGN": 3, "CYCLIST": 4}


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
SCORING_COLUMNS = ("center", "size", "yaw", "label", "score", "num_points", "difficulty", "overlap_nlz")


def slim(ds: Dataset) -> Dataset:
    """The same dataset with only the box columns scoring reads (the rest can be freed)."""
    return replace(ds, boxes={k: v for k, v in ds.boxes.items() if k in SCORING_COLUMNS},
                   frames={"frame_id": ds.frames["frame_id"]})


def _boxes32(ds: Dataset, keep: np.ndarray) -> np.ndarray:
    """(n, 7) float32 [x, y, z, l, w, h, yaw] of the kept rows, without a float64 (N, 7) copy."""
    every = bool(keep.all())
    out = np.empty((ds.num_boxes if every else int(keep.sum()), 7), dtype=np.float32)
    for c, (name, col) in enumerate([("center", 0), ("center", 1), ("center", 2), ("size", 0), ("size", 1), ("size", 2)]):
        values = ds.boxes[name][:, col]
        out[:, c] = values if every else values[keep]  # one column at a time: small temporaries
    out[:, 6] = ds.yaw if every else ds.yaw[keep]
    return out


def prepare(
    gt: Dataset,
    pred: Dataset,
    difficulty_rule: str = "official",
    config: WaymoConfig | None = None,
    gt_path: str | None = None,
    pred_path: str | None = None,
) -> ScoringInputs:
    """Check two fpeval datasets and turn them into :class:`ScoringInputs` (InputError if bad).

    GT: the community rule (0-point GT dropped, difficulty by ``difficulty_rule``), SIGN dropped.
    Frames are joined by frame id: GT frames in file order, then frames only predictions have.
    The result no longer refers to the datasets, so a caller may free them before scoring.
    """
    cfg = config or load_config()
    if gt.meta.kind != "gt":
        raise InputError(gt_path, f"expected ground truth (kind 'gt'), got kind '{gt.meta.kind}'", field="meta.kind")
    if pred.meta.kind != "pred":
        raise InputError(pred_path, f"expected predictions (kind 'pred'), got kind '{pred.meta.kind}': a ground-truth file given as predictions?", field="meta.kind")
    g_type = _types(gt, gt_path)
    p_type = _types(pred, pred_path)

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
    g_keep = reported & (pts > cfg.drop_num_points_at_most)

    score = pred.score
    bad = ~np.isfinite(score) | (score < 0) | (score > 1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InputError(pred_path, f"score {score[row]} is outside [0, 1]", field="score", row=row)
    p_keep = np.isin(p_type, cfg.reported_type_ids())

    # Frames: GT frames in file order, then frames only predictions have; ids are positions.
    index = {fid: i for i, fid in enumerate(gt.frame_id.tolist())}
    extra = [fid for fid in pred.frame_id.tolist() if fid not in index]
    for fid in extra:
        index[fid] = len(index)
    pred_frame_pos = np.array([index[f] for f in pred.frame_id.tolist()], dtype=np.int32)
    g_frame = np.repeat(np.arange(gt.num_frames, dtype=np.int32), np.diff(gt.frame_offsets))
    p_frame = np.repeat(pred_frame_pos, np.diff(pred.frame_offsets))
    nlz = pred.boxes.get("overlap_nlz")

    inputs = prepare_arrays(
        _boxes32(gt, g_keep), g_type[g_keep], g_frame[g_keep], level[g_keep],
        _boxes32(pred, p_keep), p_type[p_keep], p_frame[p_keep], score[p_keep],
        None if nlz is None else nlz[p_keep], config=cfg,
    )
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
            "predictions": int((p_keep & (p_type == t)).sum()),
        }
    inputs.counts = {
        "frames_ground_truth": int(gt.num_frames),
        "frames_only_in_predictions": int(len(extra)),
        "gt_dropped_zero_points": int((reported & (pts <= cfg.drop_num_points_at_most)).sum()),
        "gt_not_evaluated_type": int((~reported).sum()),
        "predictions_not_evaluated_type": int((~p_keep).sum()),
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


def evaluate(
    gt: Dataset,
    pred: Dataset,
    breakdown: str = "none",
    difficulty_rule: str = "official",
    legacy_ap: bool = False,
    config: WaymoConfig | None = None,
    gt_path: str | None = None,
    pred_path: str | None = None,
    progress: Callable[[int], None] | None = None,
    workers: int = 0,
) -> WaymoResult:
    """Score ``pred`` against ``gt`` (fpeval datasets). Raises InputError for bad input."""
    cfg = config or load_config()
    inputs = prepare(gt, pred, difficulty_rule=difficulty_rule, config=cfg, gt_path=gt_path, pred_path=pred_path)
    result = evaluate_inputs(inputs, breakdown=breakdown, legacy_ap=legacy_ap, config=cfg, progress=progress,
                             workers=workers)
    result.options = {"breakdown": breakdown, "difficulty_rule": difficulty_rule, "legacy_ap": legacy_ap}
    return result
