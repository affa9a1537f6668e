"""Waymo evaluation: prepared inputs -> :class:`WaymoResult` (the op's breakdown entries)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from fpeval.dataset import Dataset
from fpeval.metrics.waymo.algo import GeneratorCounts, accumulate
from fpeval.metrics.waymo.ap import average_precision, legacy_average_precision, precision_recall
from fpeval.metrics.waymo.breakdowns import (
    BREAKDOWN_CHOICES,
    GENERATORS,
    needs_sign,
    parse_breakdown,
    shard_name,
)
from fpeval.metrics.waymo.config import WaymoConfig, load_config
from fpeval.metrics.waymo.data import ScoringInputs, prepare, prepare_arrays
from fpeval.metrics.waymo.measurements import FN1, FN2, FP, TP

BREAKDOWNS = BREAKDOWN_CHOICES
Breakdown = str | Sequence[str] | None


@dataclass
class BreakdownEntry:
    """One breakdown entry of the op (one shard at one difficulty level).

    ``name`` is the op's name (``OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1``, ``RANGE_TYPE_VEHICLE_[0, 30)_LEVEL_2``,
    ``ONE_SHARD_LEVEL_1``); ``generator`` the op's generator name; ``class_name`` is '' for the
    generators that are not per class (ONE_SHARD, ALL_BUT_SIGN); ``official`` False for
    fpeval's own frame-context generators. Arrays are (K,) per score cutoff: precision / recall /
    precision_ha float32, tp / fp / fn int64.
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
    official: bool = True

    @property
    def shard_name(self) -> str:
        """The op's shard name (the entry name without ``_LEVEL_k``)."""
        return self.name.rsplit("_LEVEL_", 1)[0]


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
        """{class: {"LEVEL_k": {"AP", "APH"}}} plus "ALL_NS" (the mean of the classes); for a
        generator that is not per class (ONE_SHARD, ALL_BUT_SIGN), {shard name: {"LEVEL_k": ...}}."""
        out: dict[str, dict[str, dict[str, float]]] = {}
        for e in self.entries:
            if e.generator == generator and e.shard == shard:
                out.setdefault(e.class_name or e.shard_name, {})[f"LEVEL_{e.level}"] = {"AP": e.ap, "APH": e.aph}
        if out and not GENERATORS[_KEY_OF[generator]].per_class:
            return out
        if out:
            all_ns: dict[str, dict[str, float]] = {}
            classes = list(out)
            for level in out[classes[0]]:
                all_ns[level] = {
                    key: float(np.mean([out[c][level][key] for c in classes])) for key in ("AP", "APH")
                }
            out["ALL_NS"] = all_ns
        return out

    def breakdown_tables(self) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
        """``{"RANGE_[0, 30)": table, "VELOCITY_STATIONARY": table, "ONE_SHARD": table, ...}``:
        one :meth:`table` per (generator, sub-shard) beyond OBJECT_TYPE, in the op's order."""
        out: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
        for e in self.entries:
            if e.generator != "OBJECT_TYPE":
                key = f"{e.generator}_{e.shard}" if e.shard else e.generator
                if key not in out:
                    out[key] = self.table(e.generator, e.shard)
        return out

    def to_json(self) -> dict[str, object]:
        """The ``fpeval score --json`` document: ``entries`` holds every breakdown entry under
        the op's own name (``VELOCITY_TYPE_VEHICLE_SLOW_LEVEL_2``)."""
        entries = {e.name: {"AP": e.ap, "APH": e.aph} for e in self.entries}
        doc: dict[str, object] = {"protocol": "waymo", "metrics": self.table(), "breakdowns": self.breakdown_tables(),
                                  "entries": entries, "counts": self.counts}
        unofficial = sorted({e.generator for e in self.entries if not e.official})
        if unofficial:
            doc["non_official"] = unofficial
        return doc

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
    breakdown: Breakdown = "none",
    legacy_ap: bool = False,
    config: WaymoConfig | None = None,
    progress: Callable[[int], None] | None = None,
    gt_speed: np.ndarray | None = None,
) -> WaymoResult:
    """Score op-style arrays: bbox (N, 7) [x, y, z, l, w, h, heading] (used as float32),
    type (N,) Waymo Label.Type, frame_id (N,) int64, GT difficulty (M,) resolved (1 / 2; 0 counts
    as LEVEL_1 as in the op), score (N,) (used as float32), overlap_nlz (N,) bool.

    Objects of types outside the reported classes (UNKNOWN, SIGN) are ignored, as they are under
    OBJECT_TYPE (SIGN forms its own shard there, which does not touch the others), except that
    ONE_SHARD keeps SIGN. ``gt_speed`` (M, 2) [speed_x, speed_y] is the op's
    ``ground_truth_speed`` (VELOCITY; None = zeros, as the op's Python entry). Frames are the
    union of both sides' ids, merged in ascending id order as the op does.
    """
    keys = parse_breakdown(breakdown)
    inputs = prepare_arrays(gt_bbox, gt_type, gt_frame_id, gt_difficulty, pred_bbox, pred_type,
                            pred_frame_id, pred_score, pred_overlap_nlz, config, gt_speed=gt_speed,
                            include_sign=needs_sign(keys))
    return evaluate_inputs(inputs, breakdown=breakdown, legacy_ap=legacy_ap, config=config, progress=progress)


def evaluate_inputs(
    inputs: ScoringInputs,
    breakdown: Breakdown = "none",
    legacy_ap: bool = False,
    config: WaymoConfig | None = None,
    progress: Callable[[int], None] | None = None,
    workers: int = 0,
) -> WaymoResult:
    """Score prepared inputs, FRAME_CHUNK frames at a time (memory stays bounded).

    ``breakdown``: generator keys (a comma string or a sequence, see
    :func:`~fpeval.metrics.waymo.breakdowns.parse_breakdown`); OBJECT_TYPE is always first.
    ``workers``: threads the frame kernels run on (0 = one per core); results do not depend on it.
    """
    cfg = config or load_config()
    keys = parse_breakdown(breakdown)
    by_key, n_pairs = accumulate(inputs, keys, cfg, progress, workers)
    n_frames = inputs.n_frames
    entries = breakdown_entries([by_key[k] for k in keys], cfg, legacy_ap)
    extra = dict(inputs.counts)
    reported = np.isin(inputs.g_type, cfg.reported_type_ids()), np.isin(inputs.p_type, cfg.reported_type_ids())
    counts_doc = {
        "frames": int(n_frames),
        **{k: extra.pop(k) for k in ("frames_ground_truth", "frames_only_in_predictions") if k in extra},
        "gt_boxes": int(reported[0].sum()),
        **{k: extra.pop(k) for k in ("gt_dropped_zero_points", "gt_not_evaluated_type") if k in extra},
        "predictions": int(reported[1].sum()),
        **extra,
        "pairs_can_match": int(n_pairs),
    }
    if needs_sign(keys):
        counts_doc["one_shard_sign_gt"] = int((~reported[0]).sum())
        counts_doc["one_shard_sign_predictions"] = int((~reported[1]).sum())
    return WaymoResult(entries=entries, score_cutoffs=cfg.score_cutoffs(), counts=counts_doc,
                       options={"breakdown": ",".join(keys), "legacy_ap": legacy_ap})


_KEY_OF = {g.op_name: g.key for g in GENERATORS.values()}


def breakdown_entries(generators: list[GeneratorCounts], cfg: WaymoConfig, legacy_ap: bool) -> list[BreakdownEntry]:
    """One entry per (generator, shard, level): precision / recall at every cutoff and AP / APH."""
    entries: list[BreakdownEntry] = []
    integrate = legacy_average_precision if legacy_ap else average_precision
    args = (cfg.desired_recall_delta, cfg.recall_delta_tolerance)
    for gc in generators:
        gen = GENERATORS[gc.key]
        for sh, (cname, sub) in enumerate(gc.shards):
            for level in cfg.levels:
                tp = gc.counts[sh, :, TP]
                fp = gc.counts[sh, :, FP]
                fn = gc.counts[sh, :, FN1 if level == 1 else FN2]
                precision, recall, precision_ha = precision_recall(tp, fp, fn, gc.sum_ha[sh])
                entries.append(BreakdownEntry(
                    name=f"{shard_name(gen, cname, sub)}_LEVEL_{level}", generator=gen.op_name, class_name=cname,
                    shard=sub, level=level,
                    ap=integrate(precision, recall, *args), aph=integrate(precision_ha, recall, *args),
                    precision=precision, recall=recall, precision_ha=precision_ha,
                    tp=tp.copy(), fp=fp.copy(), fn=fn.copy(), official=gen.official,
                ))
    return entries


def warm_up() -> None:
    """Load every numba kernel of the metric from the cache (or compile it) on a tiny input.

    The CLI calls this while the input files are read in other threads, so that numba's start-up
    overlaps with decompression."""
    box = np.array([[10.0, 0.0, 1.0, 4.0, 2.0, 1.5, 0.0]])
    two = np.repeat(box, 2, axis=0)
    evaluate_arrays(two, [1, 1], [0, 0], [1, 2], np.repeat(box, 3, axis=0), [1, 1, 2], [0, 0, 1],
                    [0.9, 0.5, 0.3], breakdown="range")  # VELOCITY runs the same kernels


def evaluate(
    gt: Dataset,
    pred: Dataset,
    breakdown: Breakdown = "none",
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
    keys = parse_breakdown(breakdown)
    inputs = prepare(gt, pred, difficulty_rule=difficulty_rule, config=cfg, gt_path=gt_path, pred_path=pred_path,
                     include_sign=needs_sign(keys))
    result = evaluate_inputs(inputs, breakdown=keys, legacy_ap=legacy_ap, config=cfg, progress=progress,
                             workers=workers)
    result.options = {"breakdown": ",".join(keys), "difficulty_rule": difficulty_rule, "legacy_ap": legacy_ap}
    return result

