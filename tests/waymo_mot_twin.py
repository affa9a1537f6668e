"""A plain-Python twin of the op's MOT (``mot.cc`` MOT::Eval) for tests only.

Written in the C++'s shape: per frame ``pd_map`` / ``gt_map`` (id -> subset index; the first
prediction of an id wins), ``InitializeNewMapping`` over M_{t-1}, ``Match`` on the rest by an
exhaustive maximum-weight matching (small frames only; the parity test covers the op's own
Hungarian), ``ComputeNumMismatches`` and the M_t update with evictions, then the measurement
fields. Each (class, cutoff, level) runs its own MOT over a sequence's frames, as the op does.
"""

from __future__ import annotations


def _best_matching(pds, gts, weight):
    """Maximum total weight matching of pds x gts (weight(p, g) > 0 only); exhaustive."""
    best = (0, [])

    def rec(i, used, total, pairs):
        nonlocal best
        if i == len(pds):
            if total > best[0]:
                best = (total, list(pairs))
            return
        rec(i + 1, used, total, pairs)
        for g in gts:
            if g not in used:
                w = weight(pds[i], g)
                if w > 0:
                    used.add(g)
                    pairs.append((pds[i], g))
                    rec(i + 1, used, total + w, pairs)
                    pairs.pop()
                    used.discard(g)

    rec(0, set(), 0, [])
    return best[1]


def mot_sequence(frames, level, can_match, weight, iou):
    """Measurement dict of one MOT over ``frames``.

    frames: list of (gts, pds) with gts = [(key, id, tracking_level)], pds = [(key, id, nlz)]
    (already the shard's subset at the cutoff, in order); can_match(pd_key, gt_key) -> bool,
    weight(pd_key, gt_key) -> int, iou(pd_key, gt_key) -> float.
    """
    m = {"num_misses": 0, "num_fps": 0, "num_mismatches": 0, "num_matches": 0, "num_objects_gt": 0, "matching_cost": 0.0}
    gt_pd: dict[str, str] = {}
    pd_gt: dict[str, str] = {}
    for gts, pds in frames:
        pd_map: dict[str, tuple] = {}
        for p in pds:
            pd_map.setdefault(p[1], p)
        gt_map = {g[1]: g for g in gts}
        new: dict[str, str] = {}
        for gid, pid in list(gt_pd.items()):  # InitializeNewMapping
            if pid in pd_map and gid in gt_map and can_match(pd_map[pid][0], gt_map[gid][0]):
                new[gid] = pid
                m["matching_cost"] = m["matching_cost"] + 1.0 - iou(pd_map[pid][0], gt_map[gid][0])
                del pd_map[pid]
                del gt_map[gid]
        rest_p = list(pd_map.values())
        rest_g = list(gt_map.values())
        pairs = _best_matching([p[0] for p in rest_p], [g[0] for g in rest_g],
                               lambda pk, gk: weight(pk, gk) if can_match(pk, gk) else 0)
        matched_p = {pk for pk, _ in pairs}
        matched_g = {gk for _, gk in pairs}
        by_key_p = {p[0]: p for p in rest_p}
        by_key_g = {g[0]: g for g in rest_g}
        step2 = {}
        for pk, gk in pairs:
            step2[by_key_g[gk][1]] = by_key_p[pk][1]
            m["matching_cost"] = m["matching_cost"] + 1.0 - iou(pk, gk)
        fps = sum(1 for p in rest_p if p[0] not in matched_p and not p[2])
        fns = sum(1 for g in rest_g if g[0] not in matched_g and g[2] <= level)
        above = sum(1 for g in rest_g if g[0] not in matched_g and g[2] > level)
        new.update(step2)
        m["num_misses"] += fns
        m["num_fps"] += fps
        m["num_objects_gt"] += len(gts) - above
        m["num_matches"] += len(new)
        for gid, pid in new.items():  # ComputeNumMismatches
            if gid in gt_pd and gt_pd[gid] != pid:
                m["num_mismatches"] += 1
            old = pd_gt.get(pid)
            if old is not None and old not in gt_map and old not in new:
                m["num_mismatches"] += 1
        evict = []
        for gid, pid in new.items():
            gt_pd[gid] = pid
            old = pd_gt.get(pid)
            if old is not None and old not in new:
                evict.append(old)
        for gid in evict:
            gt_pd.pop(gid, None)
        pd_gt = {pid: gid for gid, pid in gt_pd.items()}
    return m
