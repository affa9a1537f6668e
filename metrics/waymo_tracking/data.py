"""Waymo tracking inputs: two fpeval datasets -> :class:`TrackingInputs` (what the op receives).

GT: the evaluated classes, 0-point boxes dropped (the community rule of the detection metric and
FastPillars' GT export); predictions: the evaluated classes. Frames are grouped into sequences
by context name and ordered by timestamp (the op: ``std::set`` of sequence ids, then ascending
frame ids); inside a frame boxes are grouped by class, input order kept. Track ids become dense
integers per sequence and side (the op keys its maps by the id string; a bijection keeps every
decision).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from fpeval.dataset import Dataset
from fpeval.errors import InputError
from fpeval.metrics.waymo_tracking.config import TYPE_NAMES, TrackingConfig, load_config

DIFFICULTY_RULES = ("op", "official")
BREAKDOWNS = ("none", "range")
RANGE_EDGES_M = (30.0, 50.0)  # the op's BreakdownGeneratorRange (3D distance of the box centre)
RANGE_SHARDS = ("[0, 30)", "[30, 50)", "[50, +inf)")


@dataclass
class TrackingInputs:
    """Arrays grouped by (frame, class): block ``b = frame * C + class`` holds GT rows
    ``g_off[b]:g_off[b+1]`` and prediction rows ``p_off[b]:p_off[b+1]``. Frames are in sequence
    order then timestamp order; sequence ``s`` has frames ``seq_off[s]:seq_off[s+1]``.

    Boxes (N, 7) float64 [x, y, z, l, w, h, heading] holding float32 values (what the op gets); ``g_oid`` / ``p_oid`` dense per-sequence
    track ids (0 .. ``seq_gids[s]`` - 1); ``g_level`` (G,) int8 the tracking difficulty (0 =
    unset, as the op has it: a miss at every level).
    """

    n_classes: int
    seq_names: list[str]
    seq_off: np.ndarray
    seq_gids: np.ndarray
    seq_pids: np.ndarray
    frame_ids: list[str]
    g_box: np.ndarray
    g_type: np.ndarray
    g_oid: np.ndarray
    g_level: np.ndarray
    g_off: np.ndarray
    p_box: np.ndarray
    p_type: np.ndarray
    p_score: np.ndarray
    p_nlz: np.ndarray
    p_oid: np.ndarray
    p_off: np.ndarray
    counts: dict[str, object] = field(default_factory=dict)
    g_rows: np.ndarray | None = None
    p_rows: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return (len(self.g_off) - 1) // self.n_classes


def frame_keys(ds: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """(context name (F,) str, timestamp (F,) int64) per frame: the frame columns, else the id."""
    ts = ds.frames["timestamp_us"].astype(np.int64).copy()
    if "context_name" in ds.frames and bool((ds.frames["context_name"] != "").all()) and bool((ts != 0).all()):
        return ds.frames["context_name"].astype(str), ts
    ids = ds.frame_id.tolist()
    ctx = ds.frames["context_name"].tolist() if "context_name" in ds.frames else [""] * len(ids)
    for f, fid in enumerate(ids):
        if ctx[f] and ts[f]:
            continue
        head, sep, tail = fid.rpartition("_")
        if sep and tail.isdigit():
            ctx[f] = ctx[f] or head
            ts[f] = ts[f] or int(tail)
        else:
            ctx[f] = ctx[f] or fid
    return np.array(ctx, dtype=str) if ctx else np.zeros(0, dtype="<U1"), ts


def _types(ds: Dataset, path: str | None) -> np.ndarray:
    upper = [n.upper() for n in ds.meta.class_names]
    bad = [n for n in upper if n not in TYPE_NAMES[1:]]
    if bad:
        raise InputError(path, f"class '{bad[0]}' is not a Waymo type", field="meta.class_names")
    lut = np.array([TYPE_NAMES.index(n) for n in upper] or [0], dtype=np.int8)
    return lut[ds.label.astype(np.int64)] if ds.num_boxes else np.zeros(0, dtype=np.int8)


@njit(cache=True)
def _gather_boxes(center: np.ndarray, size: np.ndarray, yaw: np.ndarray, rows: np.ndarray) -> np.ndarray:  # pragma: no cover - numba
    """(N, 3), (N, 3), (N,) float64 columns, (M,) int64 rows -> (M, 7) [x, y, z, l, w, h, heading]
    of those rows rounded to float32 (to nearest, as ``astype``; what the op receives) and held
    in float64, the IoU kernels' type, in one pass."""
    out = np.empty((len(rows), 7), dtype=np.float64)
    for k in range(len(rows)):
        r = rows[k]
        for j in range(3):
            out[k, j] = np.float32(center[r, j])
            out[k, 3 + j] = np.float32(size[r, j])
        out[k, 6] = np.float32(yaw[r])
    return out


def _op_boxes(ds: Dataset, rows: np.ndarray) -> np.ndarray:
    """(M, 7) float64 boxes of ``rows`` ((M,) int64) of ``ds``, float32 values (twin:
    tests/test_waymo_tracking_metric.py)."""
    c = np.ascontiguousarray  # no copy of a file's columns; one compiled layout for the kernel
    return _gather_boxes(c(ds.center), c(ds.size), c(ds.yaw), c(rows, dtype=np.int64))


def _codes(strings: np.ndarray) -> np.ndarray:
    """(N, W) uint32 code points of fixed-width unicode strings (zero-padded), a view where possible."""
    arr = np.ascontiguousarray(strings.astype(str) if strings.dtype.kind != "U" else strings)
    width = arr.dtype.itemsize // 4
    return arr.view(np.uint32).reshape(len(arr), width) if width else np.zeros((len(arr), 0), np.uint32)


@njit(cache=True)
def _hash_rows(codes: np.ndarray, rows: np.ndarray) -> np.ndarray:  # pragma: no cover - numba
    """(N, W) uint32, (M,) int64 -> (M,) uint64 polynomial hash of rows ``rows`` of ``codes``
    (``h = h * 1_000_003 + code point``, wrapping), read in place."""
    w = codes.shape[1]
    out = np.empty(len(rows), dtype=np.uint64)
    mult = np.uint64(1_000_003)
    for k in range(len(rows)):
        r = rows[k]
        h = np.uint64(0)
        for j in range(w):
            h = h * mult + np.uint64(codes[r, j])
        out[k] = h
    return out


def _string_hash(codes: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(M,) uint64 polynomial hash of the strings ``codes[rows]`` ((N, W) uint32 code points,
    (M,) int64 rows; twin: tests/test_waymo_tracking_metric.py)."""
    return _hash_rows(codes, rows)


def _table_weights(width: int) -> np.ndarray:
    """(W,) uint32 odd weights of :func:`_first_keys`' hash (a fixed seed: runs agree)."""
    return np.random.default_rng(0x7AB1E).integers(0, 1 << 32, width, dtype=np.uint32) | np.uint32(1)


@njit(cache=True)
def _first_keys(weights: np.ndarray, codes: np.ndarray, rows: np.ndarray,
                seq_rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover - numba
    """Number the distinct (sequence, string) keys of the strings ``codes[rows]`` ((N, W) uint32
    code points, (M,) int64 rows, read in place): an open-addressing hash table per sequence,
    sequence ``s`` holding positions ``seq_rows[s]:seq_rows[s+1]`` ((S+1,) int64).

    Returns ``key`` (M,) int64, keys numbered in order of first appearance, sequence after
    sequence; ``first`` (D,) int64 the position of each key's first row; ``key_off`` (S+1,) int64,
    the keys of sequence ``s`` being ``key_off[s]:key_off[s+1]``. The table's hash is the weighted
    sum of the code points mod 2^32 (``weights`` (W,) uint32): independent 32-bit products the
    compiler vectorises. Exact whatever the weights (all zero: every row collides): a hit
    compares the code points."""
    m, w = len(rows), codes.shape[1]
    key = np.empty(m, dtype=np.int64)
    first = np.empty(m, dtype=np.int64)  # at most a key per row; only the front is ever touched
    key_hash = np.empty(m, dtype=np.uint32)
    key_off = np.zeros(len(seq_rows), dtype=np.int64)
    longest = 0
    for s in range(len(seq_rows) - 1):
        longest = max(longest, seq_rows[s + 1] - seq_rows[s])
    table = np.empty(4 * longest + 2, dtype=np.int64)  # one, reused: a power of 2 >= 2 * rows fits
    fib = np.uint32(0x9E3779B9)  # Fibonacci hashing: the product's top bits mix all of h
    n_keys = 0
    for s in range(len(seq_rows) - 1):
        lo, hi = seq_rows[s], seq_rows[s + 1]
        bits = 1
        while (1 << bits) < 2 * (hi - lo):  # at most half full: short probes
            bits += 1
        mask = (1 << bits) - 1
        table[:mask + 1] = -1
        for k in range(lo, hi):
            r = rows[k]
            h = np.uint32(0)
            for j in range(w):  # numba widens uint32 arithmetic to 64 bits: truncated at each step
                h = np.uint32(h + np.uint32(codes[r, j] * weights[j]))
            slot = np.int64(np.uint32(h * fib) >> np.uint32(32 - bits))
            while True:
                t = table[slot]
                if t < 0:  # a new key
                    table[slot] = n_keys
                    first[n_keys] = k
                    key_hash[n_keys] = h
                    key[k] = n_keys
                    n_keys += 1
                    break
                if key_hash[t] == h:
                    r0 = rows[first[t]]
                    diff = np.uint32(0)
                    for j in range(w):  # no early exit: a loop the compiler vectorises
                        diff |= codes[r0, j] ^ codes[r, j]
                    if diff == 0:
                        key[k] = t
                        break
                slot = (slot + 1) & mask
        key_off[s + 1] = n_keys
    return key, first[:n_keys].copy(), key_off


def _dense_ids_of_rows(ids: np.ndarray, rows: np.ndarray, seq_rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`dense_ids` of the strings ``ids[rows]`` ((N,) unicode, (M,) int64), sequence ``s``
    holding positions ``seq_rows[s]:seq_rows[s+1]`` ((S+1,) int64): ``(oid (M,) int64, n_ids (S,))``.

    The numbers are those of sorting the keys by (sequence, polynomial hash), or by (sequence,
    string) when two strings of a sequence share that hash; only the (D,) distinct keys (their
    first rows) are hashed so and sorted."""
    codes = _codes(ids)
    key, first, key_off = _first_keys(_table_weights(codes.shape[1]), codes, rows, seq_rows)
    n_ids = np.diff(key_off)
    key_seq = np.repeat(np.arange(len(n_ids), dtype=np.int64), n_ids)
    h = _string_hash(codes, rows[first])
    srt = np.lexsort((h, key_seq))  # keys stay grouped by sequence
    if ((h[srt][1:] == h[srt][:-1]) & (key_seq[srt][1:] == key_seq[srt][:-1])).any():  # a hash collision
        srt = np.lexsort((ids[rows[first]], key_seq))
    rank = np.empty(len(first), dtype=np.int64)
    rank[srt] = np.arange(len(first), dtype=np.int64) - key_off[key_seq]
    return rank[key], n_ids


def dense_ids(seq: np.ndarray, ids: np.ndarray, n_seq: int) -> tuple[np.ndarray, np.ndarray]:
    """Dense integer ids per sequence: ``(oid (N,) int64 in 0 .. n_ids[s] - 1, n_ids (S,))``.

    Equal (sequence, id string) pairs get equal numbers, different ones different numbers (the
    strings are hashed into a table per sequence that compares them on a hit)."""
    n = len(ids)
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(n_seq, dtype=np.int64)
    seq = np.ascontiguousarray(seq, dtype=np.int64)
    ids = ids if ids.dtype.kind == "U" else ids.astype(str)  # once: the code-point views below are free
    order = np.argsort(seq, kind="stable")  # the rows of each sequence together, in input order
    seq_rows = np.concatenate([[0], np.cumsum(np.bincount(seq, minlength=n_seq))]).astype(np.int64)
    oid_sorted, n_ids = _dense_ids_of_rows(ids, order, seq_rows)
    oid = np.empty(n, dtype=np.int64)
    oid[order] = oid_sorted
    return oid, n_ids


@njit(cache=True)
def _group_rows(frame_offsets: np.ndarray, fpos: np.ndarray, shard: np.ndarray, n_cls: int,
                n_blocks: int) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - numba
    """The kept rows grouped by block ``fpos[frame] * n_cls + shard``, input order kept in a block
    (a stable counting sort: two passes, no comparison sort).

    ``frame_offsets`` (F+1,) int64 the rows of each file frame; ``fpos`` (F,) int64 its position;
    ``shard`` (N,) int64 each row's shard in 0 .. n_cls - 1, -1 = not kept. Returns ``rows`` (M,)
    int64 and ``off`` (n_blocks+1,) int64, block ``b`` holding ``rows[off[b]:off[b+1]]``."""
    off = np.zeros(n_blocks + 1, dtype=np.int64)
    for f in range(len(fpos)):
        base = fpos[f] * n_cls + 1
        for r in range(frame_offsets[f], frame_offsets[f + 1]):
            if shard[r] >= 0:
                off[base + shard[r]] += 1
    for b in range(n_blocks):
        off[b + 1] += off[b]
    fill = off[:-1].copy()
    rows = np.empty(off[n_blocks], dtype=np.int64)
    for f in range(len(fpos)):
        base = fpos[f] * n_cls
        for r in range(frame_offsets[f], frame_offsets[f + 1]):
            if shard[r] >= 0:
                b = base + shard[r]
                rows[fill[b]] = r
                fill[b] += 1
    return rows, off


@njit(cache=True)
def _first_repeat(off: np.ndarray, oid: np.ndarray, n_ids: int) -> int:  # pragma: no cover - numba
    """Position of the row to report for an id twice in one block (``off`` (B+1,) int64 blocks,
    ``oid`` (M,) int64 ids in 0 .. n_ids - 1), -1 if none: in the first block holding a repeat,
    the second row of the smallest repeated id (what sorting by (block, id) reports first)."""
    seen = np.full(n_ids, -1, dtype=np.int64)  # the block an id was last seen in
    for b in range(len(off) - 1):
        repeat = False
        for k in range(off[b], off[b + 1]):
            repeat |= seen[oid[k]] == b
            seen[oid[k]] = b
        if repeat:
            for k in range(off[b], off[b + 1]):
                seen[oid[k]] = -2  # not met yet in this pass
            best, at = n_ids, -1
            for k in range(off[b], off[b + 1]):
                o = oid[k]
                if seen[o] == -2:
                    seen[o] = -3  # met once
                elif seen[o] == -3:
                    seen[o] = -4  # its second row: later ones are not
                    if o < best:
                        best, at = o, k
            return at
    return -1


def has_track_ids(ds: Dataset) -> bool:
    """Whether a predictions dataset carries track ids (every box a non-empty ``track_id``)."""
    ids = ds.boxes.get("track_id")
    return ids is not None and ds.num_boxes > 0 and bool((ids != "").all())


def _range_bin(ds: Dataset) -> np.ndarray:
    """(N,) int64 range shard of every box: 0 below 30 m, 1 below 50 m, else 2 (double, as Hypot3)."""
    c = ds.center.astype(np.float32).astype(np.float64)
    r = np.sqrt(c[:, 0] * c[:, 0] + c[:, 1] * c[:, 1] + c[:, 2] * c[:, 2])
    return np.where(r < RANGE_EDGES_M[0], 0, np.where(r < RANGE_EDGES_M[1], 1, 2)).astype(np.int64)


def prepare(gt: Dataset, pred: Dataset, config: TrackingConfig | None = None, difficulty_rule: str = "op",
            gt_path: str | None = None, pred_path: str | None = None, breakdown: str = "none") -> TrackingInputs:
    """Check two fpeval datasets and turn them into :class:`TrackingInputs` (InputError if bad).

    ``breakdown="range"``: the shards are (class, range) pairs, ``3 * class + range bin``, each
    box in the shard of its own centre's distance (the op's RANGE generator), GT and predictions
    independently."""
    cfg = config or load_config()
    if difficulty_rule not in DIFFICULTY_RULES:
        raise ValueError(f"difficulty_rule must be one of {DIFFICULTY_RULES}")
    if breakdown not in BREAKDOWNS:
        raise ValueError(f"breakdown must be one of {BREAKDOWNS}")
    if gt.meta.kind != "gt":
        raise InputError(gt_path, f"expected ground truth (kind 'gt'), got kind '{gt.meta.kind}'", field="meta.kind")
    if pred.meta.kind != "pred":
        raise InputError(pred_path, f"expected predictions (kind 'pred'), got kind '{pred.meta.kind}'", field="meta.kind")
    reported = cfg.reported_type_ids()
    n_types = len(reported)
    n_cls = n_types * (3 if breakdown == "range" else 1)
    cls_of_type = np.full(len(TYPE_NAMES), -1, dtype=np.int64)
    cls_of_type[reported] = np.arange(n_types)

    g_type = _types(gt, gt_path)
    p_type = _types(pred, pred_path)
    pts = gt.boxes["num_points"].astype(np.int64)
    g_rep = cls_of_type[g_type] >= 0
    if (g_rep & (pts < 0)).any():
        row = int(np.flatnonzero(g_rep & (pts < 0))[0])
        raise InputError(gt_path, "num_points is unknown (-1): needed to drop 0-point GT", field="num_points", row=row)
    g_keep = g_rep & (pts > cfg.drop_num_points_at_most)
    p_keep = cls_of_type[p_type] >= 0
    score = pred.score
    bad = ~np.isfinite(score) | (score < 0) | (score > 1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InputError(pred_path, f"score {score[row]} is outside [0, 1]", field="score", row=row)
    for ds, keep, path, what in ((gt, g_keep, gt_path, "ground truth"), (pred, p_keep, pred_path, "predictions")):
        ids = ds.boxes["track_id"]
        empty = keep & (ids == "")
        if empty.any():
            hint = " (run `fpeval track` on the detections first)" if what == "predictions" else ""
            raise InputError(path, f"{what} box without a track id (object.id){hint}", field="track_id",
                             row=int(np.flatnonzero(empty)[0]))

    # Frames: the union, by frame id; sequences by context name (sorted, as the op's std::set).
    g_ctx, g_ts = frame_keys(gt)
    p_ctx, p_ts = frame_keys(pred)
    all_ids = np.concatenate([gt.frame_id.astype(str), pred.frame_id.astype(str)])
    u_ids, first, inverse = np.unique(all_ids, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    u_ctx = np.concatenate([g_ctx.astype(str), p_ctx.astype(str)])[first] if len(first) else np.zeros(0, dtype="<U1")
    u_ts = np.concatenate([g_ts, p_ts])[first]
    n_frames = len(u_ids)
    seq_names_arr, f_seq = np.unique(u_ctx, return_inverse=True)
    seq_names = seq_names_arr.tolist()
    f_seq = f_seq.reshape(-1).astype(np.int64)
    order = np.lexsort((u_ts, f_seq))  # frame position -> union index
    pos = np.empty(n_frames, dtype=np.int64)
    pos[order] = np.arange(n_frames)
    seq_off = np.concatenate([[0], np.cumsum(np.bincount(f_seq, minlength=len(seq_names)))]).astype(np.int64)
    frame_ids = u_ids[order].tolist()
    frame_union = {"gt": inverse[:gt.num_frames], "pred": inverse[gt.num_frames:]}

    def side(ds: Dataset, keep: np.ndarray, types: np.ndarray, role: str):
        shard = np.where(keep, cls_of_type[types], -1)
        if breakdown == "range":
            shard = np.where(keep, 3 * shard + _range_bin(ds), -1)
        rows, off = _group_rows(np.asarray(ds.frame_offsets, dtype=np.int64), pos[frame_union[role]], shard, n_cls,
                                n_frames * n_cls)
        # Frames are in sequence order, so each sequence's rows are one run of the grouped rows.
        oid, n_ids = _dense_ids_of_rows(ds.boxes["track_id"], rows, off[seq_off * n_cls])
        return rows, off, oid, n_ids

    g_rows, g_off, g_oid, seq_gids = side(gt, g_keep, g_type, "gt")
    p_rows, p_off, p_oid, seq_pids = side(pred, p_keep, p_type, "pred")
    # The op refuses (LOG(FATAL)) two GT with one id in a frame's class shard.
    if len(g_rows) > 1:
        at = _first_repeat(g_off, g_oid, int(g_oid.max()) + 1)
        if at >= 0:
            row = int(g_rows[at])
            raise InputError(gt_path, f"track id '{gt.boxes['track_id'][row]}' twice in one frame", field="track_id", row=row)
    if difficulty_rule == "op":
        g_level = np.zeros(len(g_rows), dtype=np.int8)
    else:
        raw = gt.boxes["difficulty"].astype(np.int64)[g_rows]
        g_level = np.where(raw != 0, raw, np.where(pts[g_rows] <= 5, 2, 1)).astype(np.int8)
    nlz = pred.boxes.get("overlap_nlz")
    per_class = {}
    for name in cfg.reported_types:
        t = TYPE_NAMES.index(name)
        per_class[name] = {"gt": int((g_keep & (g_type == t)).sum()), "predictions": int((p_keep & (p_type == t)).sum())}
    counts = {
        "sequences": len(seq_names), "frames": n_frames, "gt_boxes": int(g_keep.sum()), "predictions": int(p_keep.sum()),
        "gt_dropped_zero_points": int((g_rep & (pts <= cfg.drop_num_points_at_most)).sum()),
        "gt_not_evaluated_type": int((~g_rep).sum()), "predictions_not_evaluated_type": int((~p_keep).sum()),
        "per_class": per_class,
    }
    return TrackingInputs(
        n_classes=n_cls, seq_names=seq_names, seq_off=seq_off, seq_gids=seq_gids, seq_pids=seq_pids, frame_ids=frame_ids,
        g_box=_op_boxes(gt, g_rows), g_type=g_type[g_rows], g_oid=g_oid, g_level=g_level, g_off=g_off,
        p_box=_op_boxes(pred, p_rows), p_type=p_type[p_rows], p_score=score[p_rows].astype(np.float32),
        p_nlz=(np.zeros(len(p_rows), bool) if nlz is None else nlz[p_rows].astype(bool)), p_oid=p_oid, p_off=p_off,
        counts=counts, g_rows=g_rows, p_rows=p_rows,
    )
