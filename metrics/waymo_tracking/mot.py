"""The op's MOT accumulation (``mot.cc``) for every sequence, class shard and score cutoff.

For each (sequence, cutoff) and class, frames in order: the prediction subset is the class's
predictions with ``score >= cutoff`` (float32), a later prediction with an id already in the
subset is ignored (the op's ``pd_map`` keeps the first); then

1. every mapping ``gt -> pd`` of M_{t-1} whose GT and prediction are both present and that can
   match (IoU >= the type's threshold) is kept (``InitializeNewMapping``);
2. the rest are matched by the op's Hungarian matcher (maximum total quantised IoU among the
   pairs that can match), solved per connected component of the can-match graph;
3. unmatched predictions not in a no-label zone are FPs; unmatched GT are misses at level L if
   their tracking difficulty is <= L (the op leaves it unset: always), else they leave the GT
   count; a new pair (o, h) is a mismatch if o was mapped to another h in M_{t-1}, and again
   if h was mapped to an o' that is not in this frame (``ComputeNumMismatches``);
4. M_t: the new pairs, old mappings whose prediction moved to another GT evicted.

MOTP's cost ``sum(1 - IoU)`` is accumulated in double as the op does; with IoU thresholds
>= 0.5 every term is a multiple of 2^-24, so the sum is exact in any order (the op's order is a
hash map's).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from fpeval.metrics.matching import max_weight_matching

# Integer counters per (sequence, class, cutoff): then misses and objects per level.
FP, MISMATCH, MATCH = 0, 1, 2
N_FIXED = 3


@njit(cache=True)
def _find(parent, a):
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


@njit(cache=True)
def _components(pa, pb, ga, n_p, n_g, in_sub, used_p, used_g, ep_off, e_g, e_iou, e_w, deg, parent, head, nxt,
                comp_p, comp_g, pair_g, pair_p, n_pairs, cost, c):
    """Step 2 for the components with more than one pair: the op's Hungarian per component.
    Returns the new number of pairs (appended to pair_g / pair_p)."""
    nn = n_p + n_g
    for i in range(nn):
        parent[i] = i
        head[i] = -1
    for p in range(pa, pb):
        if in_sub[p - pa] and not used_p[p - pa]:
            for e in range(ep_off[p], ep_off[p + 1]):
                gl = e_g[e] - ga
                if not used_g[gl]:
                    ra, rb = _find(parent, p - pa), _find(parent, n_p + gl)
                    if ra != rb:
                        parent[ra] = rb
    for i in range(nn - 1, -1, -1):  # bucket the nodes with edges by component root
        if deg[i] > 0:
            r = _find(parent, i)
            nxt[i] = head[r]
            head[r] = i
    for r in range(nn):
        if head[r] < 0:
            continue
        cp, cg = 0, 0
        i = head[r]
        while i >= 0:
            if i < n_p:
                comp_p[cp] = pa + i
                cp += 1
            else:
                comp_g[cg] = ga + i - n_p
                cg += 1
            i = nxt[i]
        w = np.zeros((cp, cg), dtype=np.int64)
        iou = np.zeros((cp, cg), dtype=np.float32)
        for a in range(cp):
            p = comp_p[a]
            for e in range(ep_off[p], ep_off[p + 1]):
                for j in range(cg):
                    if comp_g[j] == e_g[e]:
                        w[a, j] = e_w[e]
                        iou[a, j] = e_iou[e]
        match = max_weight_matching(w)
        for a in range(cp):
            j = match[a]
            if j >= 0 and w[a, j] > 0:
                p, g = comp_p[a], comp_g[j]
                used_p[p - pa] = True
                used_g[g - ga] = True
                pair_g[n_pairs] = g
                pair_p[n_pairs] = p
                n_pairs += 1
                cost[c] = cost[c] + 1.0 - np.float64(iou[a, j])
    return n_pairs


@njit(cache=True)
def _sequence_mot(s, k, n_cls, seq_off, n_gid, n_pid, g_off, g_oid, g_level, p_off, p_oid, p_kmax, p_nlz,
                  ep_off, e_g, e_iou, e_w, levels, counts, cost, max_p, max_g):
    """One (sequence, cutoff): counts[c, :] and cost[c] for every class c (buffers sized by the
    largest frame block, ``max_p`` predictions and ``max_g`` GT)."""
    n_lv = levels.shape[0]
    gt_pd = np.empty(n_gid, dtype=np.int64)
    pd_gt = np.empty(n_pid, dtype=np.int64)
    pd_stamp = np.empty(n_pid, dtype=np.int64)
    pd_local = np.empty(n_pid, dtype=np.int64)
    g_stamp = np.empty(n_gid, dtype=np.int64)
    newg_stamp = np.empty(n_gid, dtype=np.int64)
    n_nodes = max_p + max_g
    in_sub = np.zeros(max_p, dtype=np.bool_)
    used_p = np.zeros(max_p, dtype=np.bool_)
    used_g = np.zeros(max_g, dtype=np.bool_)
    deg = np.zeros(n_nodes, dtype=np.int64)
    only = np.zeros(max_p, dtype=np.int64)
    parent = np.zeros(n_nodes, dtype=np.int64)
    head = np.zeros(n_nodes, dtype=np.int64)
    nxt = np.zeros(n_nodes, dtype=np.int64)
    cap = min(max_p, max_g) + 1
    pair_g = np.empty(cap, dtype=np.int64)
    pair_p = np.empty(cap, dtype=np.int64)
    comp_p = np.empty(max_p + 1, dtype=np.int64)
    comp_g = np.empty(max_g + 1, dtype=np.int64)
    miss = np.zeros(n_lv, dtype=np.int64)
    above = np.zeros(n_lv, dtype=np.int64)
    for c in range(n_cls):
        gt_pd[:] = -1
        pd_gt[:] = -1
        pd_stamp[:] = -1
        g_stamp[:] = -1
        newg_stamp[:] = -1
        for f in range(seq_off[s], seq_off[s + 1]):
            b = f * n_cls + c
            ga, gb, pa, pb = g_off[b], g_off[b + 1], p_off[b], p_off[b + 1]
            n_p, n_g = pb - pa, gb - ga
            if n_p == 0 and n_g == 0:
                continue
            n_sub = 0
            for p in range(pa, pb):  # the subset: score >= cutoff, first of each id
                i = p - pa
                used_p[i] = False
                in_sub[i] = False
                if p_kmax[p] >= k:
                    pid = p_oid[p]
                    if pd_stamp[pid] != f:
                        pd_stamp[pid] = f
                        pd_local[pid] = p
                        in_sub[i] = True
                        n_sub += 1
            n_pairs = 0
            for g in range(ga, gb):  # 1. mappings of M_{t-1} still valid
                gid = g_oid[g]
                g_stamp[gid] = f
                used_g[g - ga] = False
                deg[n_p + g - ga] = 0
                pid = gt_pd[gid]
                if pid >= 0 and pd_stamp[pid] == f:
                    p = pd_local[pid]
                    for e in range(ep_off[p], ep_off[p + 1]):
                        if e_g[e] == g:
                            used_g[g - ga] = True
                            used_p[p - pa] = True
                            pair_g[n_pairs] = g
                            pair_p[n_pairs] = p
                            n_pairs += 1
                            cost[c] = cost[c] + 1.0 - np.float64(e_iou[e])
                            break
            n_kept = n_pairs
            if n_sub > n_kept and n_g > n_kept:  # 2. the rest: maximum-weight matching
                for p in range(pa, pb):
                    i = p - pa
                    deg[i] = 0
                    if in_sub[i] and not used_p[i]:
                        for e in range(ep_off[p], ep_off[p + 1]):
                            gl = e_g[e] - ga
                            if not used_g[gl]:
                                deg[i] += 1
                                deg[n_p + gl] += 1
                                only[i] = e
                complex_left = False
                for i in range(n_p):  # components of one pair: matched directly
                    if deg[i] == 1:
                        e = only[i]
                        gl = e_g[e] - ga
                        if deg[n_p + gl] == 1:
                            used_p[i] = True
                            used_g[gl] = True
                            deg[i] = 0
                            deg[n_p + gl] = 0
                            pair_g[n_pairs] = ga + gl
                            pair_p[n_pairs] = pa + i
                            n_pairs += 1
                            cost[c] = cost[c] + 1.0 - np.float64(e_iou[e])
                        else:
                            complex_left = True
                    elif deg[i] > 1:
                        complex_left = True
                if complex_left:
                    n_pairs = _components(pa, pb, ga, n_p, n_g, in_sub, used_p, used_g, ep_off, e_g, e_iou, e_w, deg,
                                          parent, head, nxt, comp_p, comp_g, pair_g, pair_p, n_pairs, cost, c)
            # 3. Counts.
            fp = 0
            for i in range(n_p):
                if in_sub[i] and not used_p[i] and not p_nlz[pa + i]:
                    fp += 1
            counts[c, FP] += fp
            for li in range(n_lv):
                miss[li] = 0
                above[li] = 0
            for g in range(ga, gb):
                if not used_g[g - ga]:
                    for li in range(n_lv):
                        if g_level[g] <= levels[li]:
                            miss[li] += 1
                        else:
                            above[li] += 1
            for li in range(n_lv):
                counts[c, N_FIXED + li] += miss[li]
                counts[c, N_FIXED + n_lv + li] += n_g - above[li]
            counts[c, MATCH] += n_pairs
            if n_pairs == n_kept:
                continue  # M_t = M_{t-1} on these pairs: nothing changes
            for q in range(n_kept, n_pairs):
                gid, pid = g_oid[pair_g[q]], p_oid[pair_p[q]]
                if gt_pd[gid] >= 0 and gt_pd[gid] != pid:
                    counts[c, MISMATCH] += 1
                old = pd_gt[pid]
                if old >= 0 and g_stamp[old] != f:
                    counts[c, MISMATCH] += 1
            # 4. M_t.
            for q in range(n_pairs):
                newg_stamp[g_oid[pair_g[q]]] = f
            for q in range(n_pairs):
                old = pd_gt[p_oid[pair_p[q]]]
                if old >= 0 and newg_stamp[old] != f:  # evicted: its prediction moved on
                    gt_pd[old] = -1
            for q in range(n_pairs):
                gid = g_oid[pair_g[q]]
                old_p = gt_pd[gid]
                if old_p >= 0 and pd_gt[old_p] == gid:
                    pd_gt[old_p] = -1
            for q in range(n_pairs):
                gid, pid = g_oid[pair_g[q]], p_oid[pair_p[q]]
                gt_pd[gid] = pid
                pd_gt[pid] = gid


@njit(cache=True, parallel=True)
def mot_counts(n_cls, n_cut, seq_off, seq_gids, seq_pids, g_off, g_oid, g_level, p_off, p_oid, p_kmax, p_nlz,
               ep_off, e_g, e_iou, e_w, levels):
    """Counts (S, C, K, 3 + 2L) int64 [FP, MISMATCH, MATCH, misses per level, objects per level]
    and the MOTP cost (S, C, K) float64, per sequence, class and cutoff.

    p_kmax: (P,) int64 the last cutoff index a prediction passes (-1: none); ep_off: (P+1,) CSR
    of the can-match pairs by prediction, e_g / e_iou (float32) / e_w (quantised) per pair;
    levels: (L,) int64 difficulty levels.
    """
    n_seq = seq_off.shape[0] - 1
    n_lv = levels.shape[0]
    max_p, max_g = 1, 1
    for b in range(p_off.shape[0] - 1):
        max_p = max(max_p, p_off[b + 1] - p_off[b])
        max_g = max(max_g, g_off[b + 1] - g_off[b])
    counts = np.zeros((n_seq, n_cls, n_cut, N_FIXED + 2 * n_lv), dtype=np.int64)
    cost = np.zeros((n_seq, n_cls, n_cut), dtype=np.float64)
    for t in prange(n_seq * n_cut):
        s = t // n_cut
        k = t % n_cut
        cnt = np.zeros((n_cls, N_FIXED + 2 * n_lv), dtype=np.int64)
        cst = np.zeros(n_cls, dtype=np.float64)
        _sequence_mot(s, k, n_cls, seq_off, max(seq_gids[s], 1), max(seq_pids[s], 1), g_off, g_oid, g_level, p_off,
                      p_oid, p_kmax, p_nlz, ep_off, e_g, e_iou, e_w, levels, cnt, cst, max_p, max_g)
        for c in range(n_cls):
            cost[s, c, k] = cst[c]
            for j in range(N_FIXED + 2 * n_lv):
                counts[s, c, k, j] = cnt[c, j]
    return counts, cost
