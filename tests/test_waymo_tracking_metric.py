"""The Waymo tracking metric's kernel against its plain-Python twin, and the metric's own rules.

The twin (tests/waymo_mot_twin.py, written from mot.cc) runs one MOT per sequence, class, cutoff
and level on the prepared inputs; every per-cutoff measurement must equal the numba kernel's.
Small frames keep the twin's exhaustive matching cheap; both difficulty rules are exercised (the
'detection' one is beyond the op: only the twin checks it).
"""

from __future__ import annotations

import numpy as np
import pytest

from fpeval.metrics.waymo_tracking import evaluate_inputs, load_config, prepare, to_metrics
from fpeval.metrics.waymo_tracking.data import dense_ids
from fpeval.metrics.waymo_tracking.evaluate import _edges
from fpeval.synthetic_tracks import SegmentSpec, synthetic_segments, tracked_predictions
from tests.waymo_mot_twin import mot_sequence


def _twin_measurements(inputs, cfg):
    ep_off, e_g, e_iou, e_w = _edges(inputs, cfg, 0)
    edge = {}
    for p in range(len(inputs.p_box)):
        for e in range(ep_off[p], ep_off[p + 1]):
            edge[(p, int(e_g[e]))] = (int(e_w[e]), float(e_iou[e]))
    cutoffs = cfg.score_cutoffs()
    n_cls = inputs.n_classes
    out = {}
    for c, name in enumerate(cfg.reported_types):
        for level in cfg.levels:
            fields = {k: np.zeros(len(cutoffs), dtype=np.float64) for k in
                      ("num_misses", "num_fps", "num_mismatches", "num_matches", "num_objects_gt", "matching_cost")}
            for k, cut in enumerate(cutoffs):
                for s in range(len(inputs.seq_names)):
                    frames = []
                    for f in range(inputs.seq_off[s], inputs.seq_off[s + 1]):
                        b = f * n_cls + c
                        gts = [(g, f"g{inputs.g_oid[g]}", int(inputs.g_level[g])) for g in range(inputs.g_off[b], inputs.g_off[b + 1])]
                        pds = [(p, f"p{inputs.p_oid[p]}", bool(inputs.p_nlz[p])) for p in range(inputs.p_off[b], inputs.p_off[b + 1])
                               if inputs.p_score[p] >= cut]
                        frames.append((gts, pds))
                    m = mot_sequence(frames, level, lambda p, g: (p, g) in edge, lambda p, g: edge[(p, g)][0],
                                     lambda p, g: edge[(p, g)][1])
                    for key, v in m.items():
                        fields[key][k] += v
            out[(name, level)] = fields
    return out


@pytest.mark.parametrize("seed,rule", [(0, "op"), (1, "official"), (2, "official")])
def test_kernel_equals_the_twin(seed, rule):
    gt, _ = synthetic_segments(SegmentSpec(segments=2, frames=12, objects=5, zero_point_rate=0.1, seed=seed))
    diff = gt.boxes["difficulty"].copy()
    diff[::3] = 2
    from dataclasses import replace

    gt = replace(gt, boxes={**gt.boxes, "difficulty": diff})
    tp = tracked_predictions(gt, seed=seed, switch_rate=0.2, fragment_rate=0.1, false_tracks=1.0, noise=0.2)
    ids = tp.boxes["track_id"].copy()
    ids[::7] = ids[0]  # duplicate ids in some frames: the first one of the subset counts
    nlz = np.zeros(tp.num_boxes, bool)
    nlz[::6] = True
    tp = replace(tp, boxes={**tp.boxes, "track_id": ids, "overlap_nlz": nlz})
    cfg = load_config()
    inputs = prepare(gt, tp, cfg, difficulty_rule=rule)
    ours = evaluate_inputs(inputs, cfg).measurements
    twin = _twin_measurements(inputs, cfg)
    levels_differ = False
    for (name, level), fields in twin.items():
        mine = ours[name][f"LEVEL_{level}"]
        for key, values in fields.items():
            np.testing.assert_array_equal(np.asarray(mine[key], dtype=np.float64), values, err_msg=f"{name} L{level} {key}")
        levels_differ |= rule == "official" and not np.array_equal(ours[name]["LEVEL_1"]["num_misses"], ours[name]["LEVEL_2"]["num_misses"])
    assert rule == "op" or levels_differ
    assert sum(f["num_mismatches"].sum() for f in twin.values()) > 0


def test_to_metrics_rules():
    cut = np.array([0.0, 0.5, 1.0], dtype=np.float32)
    base = {"num_misses": np.array([2, 2, 10]), "num_fps": np.array([3, 1, 0]), "num_mismatches": np.array([0, 0, 0]),
            "num_matches": np.array([8, 8, 0]), "num_objects_gt": np.array([10, 10, 10]),
            "matching_cost": np.array([1.0, 2.0, 0.0])}
    m = to_metrics(base, cut)
    assert m["score_cutoff"] == 0.5 and m["MOTA"] == pytest.approx(0.7, abs=1e-7) and m["MOTP"] == 0.25
    tie = dict(base, num_fps=np.array([1, 1, 0]))
    assert to_metrics(tie, cut)["score_cutoff"] == 0.0  # the lower cutoff wins a tie
    bad = dict(base, num_fps=np.array([30, 30, 30]))
    assert to_metrics(bad, cut) == {"MOTA": 0.0, "MOTP": 0.0, "miss": 0.0, "mismatch": 0.0, "fp": 0.0, "score_cutoff": 0.0}
    none = dict(base, num_objects_gt=np.array([0, 0, 0]))
    assert to_metrics(none, cut)["MOTA"] == 0.0


def test_dense_ids_survive_a_hash_collision(monkeypatch):
    from fpeval.metrics.waymo_tracking import data

    seq = np.array([0, 0, 1, 1, 0])
    ids = np.array(["a", "b", "a", "a", "a"])
    oid, n = dense_ids(seq, ids, 2)
    assert n.tolist() == [2, 1] and oid[0] == oid[4] != oid[1] and oid[2] == oid[3]
    # every string one hash: the numbering falls back to sorting the strings, the table compares them
    monkeypatch.setattr(data, "_string_hash", lambda codes, rows: np.zeros(len(rows), dtype=np.uint64))
    monkeypatch.setattr(data, "_table_weights", lambda width: np.zeros(width, dtype=np.uint32))
    oid2, n2 = dense_ids(seq, ids, 2)
    assert n2.tolist() == [2, 1] and oid2[0] == oid2[4] != oid2[1] and oid2[2] == oid2[3]
    np.testing.assert_array_equal(oid2, _dense_ids_twin(seq, ids, 2, by_string=True)[0])


def _string_hash_twin(strings: np.ndarray) -> np.ndarray:
    """NumPy twin of data._string_hash: the polynomial hash vectorised over characters."""
    arr = np.ascontiguousarray(strings)
    width = arr.dtype.itemsize // 4
    h = np.zeros(len(arr), dtype=np.uint64)
    codes = arr.view(np.uint32).reshape(len(arr), width)
    with np.errstate(over="ignore"):
        for j in range(width):
            h = h * np.uint64(1_000_003) + codes[:, j].astype(np.uint64)
    return h


def _dense_ids_twin(seq: np.ndarray, ids: np.ndarray, n_seq: int, by_string: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Twin of data.dense_ids: the keys ranked by (sequence, polynomial hash), or by (sequence,
    string) when two strings of a sequence share a hash (or ``by_string``)."""
    seq = np.asarray(seq, dtype=np.int64)
    h = _string_hash_twin(ids)
    pairs = {(int(s), str(i)) for s, i in zip(seq, ids, strict=True)}
    hashes = {}
    for s, i in pairs:
        hashes.setdefault((s, int(h[list(ids).index(i)])), set()).add(i)
    by_string = by_string or any(len(v) > 1 for v in hashes.values())
    number = {}
    for s in range(n_seq):
        keys = sorted((i for t, i in pairs if t == s),
                      key=(lambda i: i) if by_string else (lambda i: int(h[list(ids).index(i)])))
        number.update({(s, i): k for k, i in enumerate(keys)})
    oid = np.array([number[(int(s), str(i))] for s, i in zip(seq, ids, strict=True)], dtype=np.int64)
    return oid, np.array([sum(1 for t, _ in pairs if t == s) for s in range(n_seq)], dtype=np.int64)


def test_string_hash_kernel_equals_its_twin_and_dense_ids_number_like_sorting():
    from fpeval.metrics.waymo_tracking import data

    rng = np.random.default_rng(4)
    ids = np.array(["".join(rng.choice(list("abcXYZ019_-"), size=rng.integers(0, 30))) for _ in range(3000)])
    rows = rng.permutation(len(ids))[:2000]
    np.testing.assert_array_equal(data._string_hash(data._codes(ids), np.arange(len(ids))), _string_hash_twin(ids))
    np.testing.assert_array_equal(data._string_hash(data._codes(ids), rows), _string_hash_twin(ids[rows]))
    seq = rng.integers(0, 5, len(ids))
    oid, n = dense_ids(seq, ids, 5)
    for s in range(5):  # per sequence: equal strings <-> equal numbers, numbers 0 .. n - 1
        rows = seq == s
        _, want = np.unique(ids[rows], return_inverse=True)
        got = oid[rows]
        assert n[s] == len(np.unique(ids[rows])) and set(got.tolist()) == set(range(n[s]))
        pairs = set(zip(want.tolist(), got.tolist(), strict=True))
        assert len(pairs) == n[s]  # a bijection between the strings and the numbers
    small = rng.permutation(len(ids))[:300]  # the twin is quadratic
    twin_oid, twin_n = _dense_ids_twin(seq[small], ids[small], 5)
    oid, n = dense_ids(seq[small], ids[small], 5)
    np.testing.assert_array_equal(oid, twin_oid)  # the numbers of sorting by (sequence, hash)
    np.testing.assert_array_equal(n, twin_n)


def _first_keys_twin(codes: np.ndarray, rows: np.ndarray, seq_rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plain-Python twin of data._first_keys: a dict per sequence, keys numbered as first met."""
    key, first, key_off = [], [], [0]
    for s in range(len(seq_rows) - 1):
        number: dict[tuple[int, ...], int] = {}
        for k in range(seq_rows[s], seq_rows[s + 1]):
            text = tuple(codes[rows[k]].tolist())
            if text not in number:
                number[text] = len(first)
                first.append(k)
            key.append(number[text])
        key_off.append(len(first))
    return np.array(key, dtype=np.int64), np.array(first, dtype=np.int64), np.array(key_off, dtype=np.int64)


@pytest.mark.parametrize("weights", ["table", "zero", "one"])  # "zero": every row one hash; "one": anagrams collide
def test_first_keys_kernel_equals_its_twin(weights):
    from fpeval.metrics.waymo_tracking import data

    rng = np.random.default_rng(7)
    cases = [(np.array([], dtype="<U3"), [0]), (np.array([], dtype="<U3"), [0, 0, 0]), (np.array(["a"]), [0, 1]),
             (np.array(["a", "a", "a"]), [0, 3]), (np.array(["ab", "ba", "ab", "b", "", "a"]), [0, 2, 2, 6]),
             (np.zeros(4, dtype="<U0"), [0, 1, 4])]
    for _ in range(40):
        n = int(rng.integers(1, 400))
        alphabet = rng.choice(list("abz09-\u00e9\u4e2d"), size=int(rng.integers(1, 5)))
        ids = np.array(["".join(rng.choice(alphabet, size=rng.integers(0, 6))) for _ in range(n)])
        cuts = np.sort(rng.integers(0, n + 1, size=int(rng.integers(0, 6))))
        cases.append((ids, [0, *cuts.tolist(), n]))
    for ids, seq_rows in cases:
        codes = data._codes(ids)
        rows = rng.permutation(len(ids)).astype(np.int64)
        seq_rows = np.array(seq_rows, dtype=np.int64)
        w = {"table": data._table_weights(codes.shape[1]), "zero": np.zeros(codes.shape[1], np.uint32),
             "one": np.ones(codes.shape[1], np.uint32)}[weights]
        got = data._first_keys(w, codes, rows, seq_rows)
        want = _first_keys_twin(codes, rows, seq_rows)
        for g, t in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, t)
            assert g.dtype == np.int64


def _group_rows_twin(frame_offsets, fpos, shard, n_cls, n_blocks):
    """NumPy twin of data._group_rows: a stable argsort of the kept rows' blocks."""
    box_pos = np.repeat(fpos, np.diff(frame_offsets))
    rows = np.flatnonzero(shard >= 0)
    block = box_pos[rows] * n_cls + shard[rows]
    srt = np.argsort(block, kind="stable")
    off = np.concatenate([[0], np.cumsum(np.bincount(block, minlength=n_blocks))]).astype(np.int64)
    return rows[srt], off


def test_group_rows_kernel_equals_its_twin():
    from fpeval.metrics.waymo_tracking import data

    rng = np.random.default_rng(11)
    for trial in range(60):
        n_frames, n_cls = int(rng.integers(0, 12)), int(rng.integers(1, 5))
        counts = rng.integers(0, 9, n_frames) if trial % 7 else np.zeros(n_frames, np.int64)
        frame_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        n = int(frame_offsets[-1])
        shard = rng.integers(-1, n_cls, n).astype(np.int64)
        if trial % 5 == 0:
            shard[:] = -1  # nothing kept
        fpos = rng.permutation(n_frames).astype(np.int64)
        got = data._group_rows(frame_offsets, fpos, shard, n_cls, n_frames * n_cls)
        want = _group_rows_twin(frame_offsets, fpos, shard, n_cls, n_frames * n_cls)
        for g, t in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, t)
            assert g.dtype == np.int64


def _first_repeat_twin(off: np.ndarray, oid: np.ndarray) -> int:
    """NumPy twin of data._first_repeat: sort by (block, id), the second row of the first pair."""
    block = np.repeat(np.arange(len(off) - 1), np.diff(off))
    key = block * (int(oid.max()) + 1) + oid
    srt = np.argsort(key, kind="stable")
    dup = np.flatnonzero(key[srt][1:] == key[srt][:-1])
    return int(srt[dup[0] + 1]) if len(dup) else -1


def test_first_repeat_kernel_equals_its_twin():
    from fpeval.metrics.waymo_tracking import data

    rng = np.random.default_rng(12)
    cases = [(np.array([0, 1]), np.array([0])), (np.array([0, 2]), np.array([0, 0])),
             (np.array([0, 4, 8]), np.array([3, 1, 3, 1, 2, 2, 0, 0])),  # two repeats in block 0: the smaller id's
             (np.array([0, 0, 3, 3, 5]), np.array([2, 0, 1, 1, 1])), (np.array([0, 3, 6]), np.array([0, 1, 2, 2, 1, 2]))]
    found = set()
    for _ in range(200):
        counts = rng.integers(0, 6, int(rng.integers(1, 8)))
        off = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        if off[-1] == 0:
            continue
        cases.append((off, rng.integers(0, int(rng.integers(1, 12)), int(off[-1]))))
    for off, oid in cases:
        off, oid = off.astype(np.int64), oid.astype(np.int64)
        want = _first_repeat_twin(off, oid)
        assert data._first_repeat(off, oid, int(oid.max()) + 1) == want, (off.tolist(), oid.tolist())
        found.add(want >= 0)
    assert found == {True, False}


def test_gathered_boxes_equal_their_twin():
    from fpeval.metrics.waymo_tracking import data

    gt, _ = synthetic_segments(SegmentSpec(segments=1, frames=3, objects=4, seed=5))
    rng = np.random.default_rng(5)
    for rows in (np.zeros(0, np.int64), np.array([2]), rng.integers(0, gt.num_boxes, 50), np.arange(gt.num_boxes)[::-1]):
        want = np.empty((len(rows), 7), dtype=np.float32)  # the twin: float64 gathers, then rounded
        want[:, 0:3] = gt.center[rows]
        want[:, 3:6] = gt.size[rows]
        want[:, 6] = gt.yaw[rows]
        got = data._op_boxes(gt, rows)
        assert got.dtype == np.float64 and got.shape == (len(rows), 7)  # float32 values, widened
        np.testing.assert_array_equal(got, want.astype(np.float64))


def _kernel_args(inputs, cfg):
    ep_off, e_g, e_iou, e_w = _edges(inputs, cfg, 0)
    cutoffs = cfg.score_cutoffs()
    p_kmax = np.searchsorted(cutoffs, inputs.p_score, side="right").astype(np.int64) - 1
    return (inputs.n_classes, len(cutoffs), inputs.seq_off, inputs.seq_gids, inputs.seq_pids, inputs.g_off, inputs.g_oid,
            inputs.g_level.astype(np.int64), inputs.p_off, inputs.p_oid, p_kmax, inputs.p_nlz, ep_off, e_g, e_iou, e_w,
            np.asarray(cfg.levels, dtype=np.int64))


def _grouping_cases():
    from dataclasses import replace

    from fpeval.tracking.waymo import track

    for seed in range(6):
        spec = SegmentSpec(segments=2 + seed % 2, frames=30 + 10 * seed, objects=6 + 4 * seed, false_positives=1.0 + seed,
                           zero_point_rate=0.05 * (seed % 3), seed=40 + seed)
        gt, det = synthetic_segments(spec)
        tp = tracked_predictions(gt, seed=seed, detect_rate=0.6 + 0.06 * seed, switch_rate=0.04 * seed,
                                 fragment_rate=0.03 * (5 - seed), false_tracks=0.5 * seed, noise=0.05 + 0.04 * seed)
        if seed % 2:  # duplicate ids inside frames and no-label-zone predictions
            ids = tp.boxes["track_id"].copy()
            ids[::5] = ids[1]
            nlz = np.zeros(tp.num_boxes, bool)
            nlz[::4] = True
            tp = replace(tp, boxes={**tp.boxes, "track_id": ids, "overlap_nlz": nlz})
        yield f"tracks {seed}", gt, tp
        yield f"tracker {seed}", gt, track(det, max_age=1 + seed % 3, score_thresh=0.1 * seed)


@pytest.mark.parametrize("breakdown,rule", [("none", "op"), ("range", "official")])
def test_cutoff_groups_equal_one_mot_per_cutoff(breakdown, rule):
    """mot_counts shares a frame's work among cutoffs with equal mappings; every count and
    cost must equal the kernel that runs each cutoff's MOT on its own."""
    from fpeval.metrics.waymo_tracking import mot

    cfg = load_config()
    shared_work = 0
    for name, gt, tp in _grouping_cases():
        inputs = prepare(gt, tp, cfg, difficulty_rule=rule, breakdown=breakdown)
        args = _kernel_args(inputs, cfg)
        counts, cost = mot.mot_counts(*args)
        want_counts, want_cost = mot.mot_counts_per_cutoff(*args)
        np.testing.assert_array_equal(counts, want_counts, err_msg=name)
        np.testing.assert_array_equal(cost, want_cost, err_msg=name)
        assert counts[..., mot.MISMATCH].sum() > 0 or "tracker" in name, name
        shared_work += int((np.diff(counts[..., mot.MATCH], axis=-1) != 0).sum())
    assert shared_work > 0  # the cutoffs do differ: the groups split and merge


def test_a_threshold_below_one_half_runs_one_mot_per_cutoff_and_equals_the_twin(monkeypatch):
    from dataclasses import replace

    from fpeval.metrics.waymo_tracking import mot

    gt, _ = synthetic_segments(SegmentSpec(segments=2, frames=12, objects=5, seed=5))
    tp = tracked_predictions(gt, seed=5, switch_rate=0.2, fragment_rate=0.1, false_tracks=1.0, noise=0.35)
    cfg = replace(load_config(), iou_thresholds=(0.0, 0.3, 0.25, 0.3, 0.3))
    calls = []
    per_cutoff = mot.mot_counts_per_cutoff
    monkeypatch.setattr(mot, "mot_counts_per_cutoff", lambda *a: calls.append(1) or per_cutoff(*a))
    inputs = prepare(gt, tp, cfg)
    ours = evaluate_inputs(inputs, cfg).measurements
    assert calls == [1]
    twin = _twin_measurements(inputs, cfg)
    for (name, level), fields in twin.items():
        for key, values in fields.items():
            np.testing.assert_array_equal(np.asarray(ours[name][f"LEVEL_{level}"][key], dtype=np.float64), values,
                                          err_msg=f"{name} L{level} {key}")
    ious = _edges(inputs, cfg, 0)[2]
    assert (ious < 0.5).any()  # pairs the default config could not match


def test_the_warm_ups_call_the_kernels_with_the_types_of_a_real_score(monkeypatch):
    """The MOT kernels run on threads from Python: the warm-ups must call them with the argument
    types of a real call, or the first score compiles after all."""
    import importlib
    from dataclasses import replace

    import numba

    from fpeval.metrics.waymo_tracking import mot

    evaluate_module = importlib.import_module("fpeval.metrics.waymo_tracking.evaluate")  # the package exports evaluate()
    seen: dict[str, list] = {}
    for name in ("_sequences_by_groups", "_sequences_per_cutoff"):
        kernel = getattr(mot, name)

        def spy(*args, _kernel=kernel, _name=name):
            seen.setdefault(_name, []).append(tuple(numba.typeof(a) for a in args))
            return _kernel(*args)
        monkeypatch.setattr(mot, name, spy)
    evaluate_module.warm_up()
    evaluate_module.warm_up_per_cutoff()
    warm = {name: set(types) for name, types in seen.items()}
    assert set(warm) == {"_sequences_by_groups", "_sequences_per_cutoff"}
    seen.clear()
    gt, _ = synthetic_segments(SegmentSpec(segments=3, frames=8, objects=5, seed=2))
    tp = tracked_predictions(gt, seed=2)
    cfg = load_config()
    for config in (cfg, replace(cfg, iou_thresholds=(0.0, 0.3, 0.3, 0.3, 0.3))):
        evaluate_inputs(prepare(gt, tp, config), config, workers=2)
    assert {name: set(types) for name, types in seen.items()} == warm
