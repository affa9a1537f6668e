"""Waymo evaluation: prepared inputs -> :class:`WaymoResult` (the op's breakdown entries)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from fpeval.dataset import Dataset
from fpeval.metrics.waymo.algo import accumulate
from fpeval.metrics.waymo.ap import average_precision, legacy_average_precision, precision_recall
from fpeval.metrics.waymo.config import WaymoConfig, load_config
from fpeval.metrics.waymo.data import ScoringInputs, prepare, prepare_arrays
from fpeval.metrics.waymo.measurements import FN1, FN2, FP, TP

BREAKDOWNS = ("none", "range")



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
    n_classes = len(cfg.reported_types)
    gens = [("OBJECT_TYPE", n_classes, [""])]
    if breakdown == "range":
        gens.append(("RANGE", 3 * n_classes, list(cfg.range_shard_names)))
    counts, sum_ha, n_pairs = accumulate(inputs, gens, cfg, progress, workers)
    n_frames = inputs.n_frames
    entries = breakdown_entries(counts, sum_ha, gens, cfg, legacy_ap)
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
    return WaymoResult(entries=entries, score_cutoffs=cfg.score_cutoffs(), counts=counts_doc,
                       options={"breakdown": breakdown, "legacy_ap": legacy_ap})


def breakdown_entries(counts: list[np.ndarray], sum_ha: list[np.ndarray], gens: list[tuple[str, int, list[str]]],
                      cfg: WaymoConfig, legacy_ap: bool) -> list[BreakdownEntry]:
    """One entry per (generator, shard, level): precision / recall at every cutoff and AP / APH."""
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
    return entries


def warm_up() -> None:
    """Load every numba kernel of the metric from the cache (or compile it) on a tiny input.

    The CLI calls this while the input files are read in other threads, so that numba's start-up
    overlaps with decompression."""
    box = np.array([[10.0, 0.0, 1.0, 4.0, 2.0, 1.5, 0.0]])
    two = np.repeat(box, 2, axis=0)
    evaluate_arrays(two, [1, 1], [0, 0], [1, 2], np.repeat(box, 3, axis=0), [1, 1, 2], [0, 0, 1],
                    [0.9, 0.5, 0.3], breakdown="range")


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

