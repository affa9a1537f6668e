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

The op runs one MOT per cutoff (101 of them). :func:`mot_counts` runs them together, frame by
frame, and does the work of a frame once per *distinct* (mapping, subset): cutoffs whose
mappings M_{t-1} are equal form a group (a range of cutoffs), and a frame splits a group only
at a cutoff where its subset changes, i.e. just above the score of one of the frame's
predictions. Each group's first cutoff (its leader) holds the group's mapping and is run;
groups whose mappings become equal again merge (a count of differing entries between
neighbouring groups is kept at every write). The result is the op's per-cutoff MOT, measured
by :func:`mot_counts_per_cutoff`, which runs each cutoff on its own (the tests compare them).

MOTP's cost ``sum(1 - IoU)`` is accumulated in double as the op does; with IoU thresholds
>= 0.5 every term is a multiple of 2^-24, so the sum is exact in any order (the op's order is a
hash map's) and per-frame sums can be spread over a group's range of cutoffs; below 0.5 the
per-cutoff driver keeps the sum in frame order.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fpeval.borrowed import borrowed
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
                comp_p, comp_g, pair_g, pair_p, n_pairs, cost, ci):
    """Step 2 for the components with more than one pair: the op's Hungarian per component.
    Returns the new number of pairs (appended to pair_g / pair_p); adds 1 - IoU to cost[ci]."""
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
                cost[ci] = cost[ci] + 1.0 - np.float64(iou[a, j])
    return n_pairs


@njit(cache=True, inline="always")
def _set(state, row, e, val, prev_row, next_row, n_diff):
    """``state[row, e] = val``, keeping ``n_diff`` (entries differing from the neighbouring
    groups' rows: n_diff[row] from prev_row's, n_diff[next_row] from row's) true; -1: none."""
    old = state[row, e]
    if old == val:
        return
    if prev_row >= 0:
        nb = state[prev_row, e]
        n_diff[row] += np.int64(val != nb) - np.int64(old != nb)
    if next_row >= 0:
        nb = state[next_row, e]
        n_diff[next_row] += np.int64(val != nb) - np.int64(old != nb)
    state[row, e] = val


@njit(cache=True)
def _buffers(n_gid, n_pid, max_p, max_g, n_lv):
    """Scratch of one MOT task: per-id stamps, per-box flags, graph and pair buffers."""
    n_nodes = max_p + max_g
    cap = min(max_p, max_g) + 1
    return (np.full(n_pid, -1, np.int64), np.empty(n_pid, np.int64), np.full(n_gid, -1, np.int64), np.full(n_gid, -1, np.int64),
            np.zeros(max_p, np.bool_), np.zeros(max_p, np.bool_), np.zeros(max_g, np.bool_), np.zeros(n_nodes, np.int64),
            np.zeros(max_p, np.int64), np.zeros(n_nodes, np.int64), np.zeros(n_nodes, np.int64), np.zeros(n_nodes, np.int64),
            np.empty(max_p + 1, np.int64), np.empty(max_g + 1, np.int64), np.empty(cap, np.int64), np.empty(cap, np.int64),
            np.zeros(n_lv, np.int64), np.zeros(n_lv, np.int64))


@njit(cache=True, inline="always")
def _box_arrays(g_oid, g_level, p_oid, p_kmax, p_nlz, ep_off, e_g, e_iou, e_w, levels):
    """The per-box inputs of :func:`_frame` as one tuple, without reference counts (the caller
    holds the arrays for the whole call; fpeval.borrowed)."""
    return (borrowed(g_oid), borrowed(g_level), borrowed(p_oid), borrowed(p_kmax), borrowed(p_nlz), borrowed(ep_off),
            borrowed(e_g), borrowed(e_iou), borrowed(e_w), borrowed(levels))


@njit(cache=True, inline="always")
def _borrowed_buffers(buffers):
    """:func:`_buffers`' arrays without reference counts (the caller holds the tuple)."""
    (pd_stamp, pd_local, g_stamp, newg_stamp, in_sub, used_p, used_g, deg, only, parent, head, nxt, comp_p, comp_g,
     pair_g, pair_p, miss, above) = buffers
    return (borrowed(pd_stamp), borrowed(pd_local), borrowed(g_stamp), borrowed(newg_stamp), borrowed(in_sub),
            borrowed(used_p), borrowed(used_g), borrowed(deg), borrowed(only), borrowed(parent), borrowed(head),
            borrowed(nxt), borrowed(comp_p), borrowed(comp_g), borrowed(pair_g), borrowed(pair_p), borrowed(miss),
            borrowed(above))


@njit(cache=True)
def _group_buffers(n_cut, n_fields):
    """Scratch of :func:`_cutoff_groups`: per-cutoff difference sums (counts, cost), one frame's
    counts and cost, and the groups: leader flags, the linked list of leaders, the differing
    entries of each leader from the previous one, split marks."""
    return (np.zeros((n_cut + 1, n_fields), np.int64), np.zeros(n_cut + 1, np.float64), np.zeros(n_fields, np.int64),
            np.zeros(1, np.float64), np.zeros(n_cut + 1, np.bool_), np.zeros(n_cut + 1, np.int64),
            np.zeros(n_cut + 1, np.int64), np.zeros(n_cut + 1, np.int64), np.zeros(n_cut + 1, np.bool_))


@njit(cache=True, inline="always")
def _reset_stamps(bufs):
    """Clear the per-id stamps of :func:`_buffers` (the callers' stamps count from 1 again)."""
    bufs[0][:] = -1  # pd_stamp
    bufs[2][:] = -1  # g_stamp
    bufs[3][:] = -1  # newg_stamp


@njit(cache=True, inline="always")
def _open_block(f, c, n_cls, g_off, p_off, g_oid, g_stamp, frame):
    """(ga, gb, pa, pb) of frame f's block of class c, its GT ids stamped with ``frame``."""
    b = f * n_cls + c
    ga, gb, pa, pb = g_off[b], g_off[b + 1], p_off[b], p_off[b + 1]
    for g in range(ga, gb):
        g_stamp[g_oid[g]] = frame
    return ga, gb, pa, pb


@njit(cache=True, inline="always")
def _frame(k, row, prev_row, next_row, run, f, ga, gb, pa, pb, boxes, gt_pd, pd_gt, n_diff, buffers, out, cost, ci):
    """One frame block (GT rows ga:gb, predictions pa:pb, frame stamp f already in g_stamp) of
    the MOT at cutoff k whose mapping M_{t-1} is ``gt_pd[row]`` / ``pd_gt[row]`` (updated to M_t
    through :func:`_set`). Adds the frame's counts to out[:] and 1 - IoU of its pairs to
    cost[ci]; ``run`` is a stamp unique to this call. ``boxes``: see :func:`_box_arrays`;
    ``buffers``: :func:`_buffers`."""
    g_oid, g_level, p_oid, p_kmax, p_nlz, ep_off, e_g, e_iou, e_w, levels = boxes
    (pd_stamp, pd_local, g_stamp, newg_stamp, in_sub, used_p, used_g, deg, only, parent, head, nxt, comp_p, comp_g,
     pair_g, pair_p, miss, above) = buffers
    n_lv = levels.shape[0]
    n_p, n_g = pb - pa, gb - ga
    n_sub = 0
    for p in range(pa, pb):  # the subset: score >= cutoff, first of each id
        i = p - pa
        used_p[i] = False
        in_sub[i] = False
        if p_kmax[p] >= k:
            pid = p_oid[p]
            if pd_stamp[pid] != run:
                pd_stamp[pid] = run
                pd_local[pid] = p
                in_sub[i] = True
                n_sub += 1
    n_pairs = 0
    for g in range(ga, gb):  # 1. mappings of M_{t-1} still valid
        used_g[g - ga] = False
        deg[n_p + g - ga] = 0
        pid = gt_pd[row, g_oid[g]]
        if pid >= 0 and pd_stamp[pid] == run:
            p = pd_local[pid]
            for e in range(ep_off[p], ep_off[p + 1]):
                if e_g[e] == g:
                    used_g[g - ga] = True
                    used_p[p - pa] = True
                    pair_g[n_pairs] = g
                    pair_p[n_pairs] = p
                    n_pairs += 1
                    cost[ci] = cost[ci] + 1.0 - np.float64(e_iou[e])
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
                    cost[ci] = cost[ci] + 1.0 - np.float64(e_iou[e])
                else:
                    complex_left = True
            elif deg[i] > 1:
                complex_left = True
        if complex_left:
            n_pairs = _components(pa, pb, ga, n_p, n_g, in_sub, used_p, used_g, ep_off, e_g, e_iou, e_w, deg,
                                  parent, head, nxt, comp_p, comp_g, pair_g, pair_p, n_pairs, cost, ci)
    # 3. Counts.
    fp = 0
    for i in range(n_p):
        if in_sub[i] and not used_p[i] and not p_nlz[pa + i]:
            fp += 1
    out[FP] += fp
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
        out[N_FIXED + li] += miss[li]
        out[N_FIXED + n_lv + li] += n_g - above[li]
    out[MATCH] += n_pairs
    if n_pairs == n_kept:
        return  # M_t = M_{t-1} on these pairs: nothing changes
    for q in range(n_kept, n_pairs):
        gid, pid = g_oid[pair_g[q]], p_oid[pair_p[q]]
        if gt_pd[row, gid] >= 0 and gt_pd[row, gid] != pid:
            out[MISMATCH] += 1
        old = pd_gt[row, pid]
        if old >= 0 and g_stamp[old] != f:
            out[MISMATCH] += 1
    # 4. M_t.
    for q in range(n_pairs):
        newg_stamp[g_oid[pair_g[q]]] = run
    for q in range(n_pairs):
        old = pd_gt[row, p_oid[pair_p[q]]]
        if old >= 0 and newg_stamp[old] != run:  # evicted: its prediction moved on
            _set(gt_pd, row, old, -1, prev_row, next_row, n_diff)
    for q in range(n_pairs):
        gid = g_oid[pair_g[q]]
        old_p = gt_pd[row, gid]
        if old_p >= 0 and pd_gt[row, old_p] == gid:
            _set(pd_gt, row, old_p, -1, prev_row, next_row, n_diff)
    for q in range(n_pairs):
        gid, pid = g_oid[pair_g[q]], p_oid[pair_p[q]]
        _set(gt_pd, row, gid, pid, prev_row, next_row, n_diff)
        _set(pd_gt, row, pid, gid, prev_row, next_row, n_diff)


@njit(cache=True)
def _cutoff_groups(s, c, n_cls, n_cut, seq_off, g_off, g_oid, g_level, p_off, p_oid, p_kmax, p_nlz, ep_off, e_g, e_iou,
                   e_w, levels, gt_pd, pd_gt, buffers, group_buffers, counts, cost):
    """The MOTs of sequence s, class c at every cutoff, run by groups of cutoffs with equal
    mappings (module docstring). counts (K, 3 + 2L) and cost (K,) receive the result.

    gt_pd (K, n_gid) / pd_gt (K, n_pid) int64: the mapping of each group, in its leader's row;
    buffers: :func:`_buffers`, group_buffers: :func:`_group_buffers` (the caller holds both).
    """
    boxes = _box_arrays(g_oid, g_level, p_oid, p_kmax, p_nlz, ep_off, e_g, e_iou, e_w, levels)
    bufs = _borrowed_buffers(buffers)
    _reset_stamps(bufs)  # none may survive from another class
    g_stamp = bufs[2]
    seq_off, g_off, p_off, p_kmax = borrowed(seq_off), borrowed(g_off), borrowed(p_off), borrowed(p_kmax)
    g_oid, gt_pd, pd_gt, counts, cost = borrowed(g_oid), borrowed(gt_pd), borrowed(pd_gt), borrowed(counts), borrowed(cost)
    d_counts, d_cost, frame_counts, frame_cost, is_lead, lead_next, lead_prev, n_diff, split = group_buffers
    d_counts, d_cost, frame_counts, frame_cost = borrowed(d_counts), borrowed(d_cost), borrowed(frame_counts), borrowed(frame_cost)
    is_lead, lead_next, lead_prev, n_diff, split = (borrowed(is_lead), borrowed(lead_next), borrowed(lead_prev), borrowed(n_diff),
                                                    borrowed(split))
    n_fields = counts.shape[1]
    d_counts[:, :] = 0  # per-cutoff sums as differences
    d_cost[:] = 0.0
    is_lead[:] = False
    lead_next[:] = n_cut
    lead_prev[:] = -1
    n_diff[:] = 0  # leader k: entries differing from the previous leader's
    split[:] = False
    is_lead[0] = True
    gt_pd[0, :] = -1
    pd_gt[0, :] = -1
    tick = 0
    for f in range(seq_off[s], seq_off[s + 1]):
        frame = tick + 1
        ga, gb, pa, pb = _open_block(f, c, n_cls, g_off, p_off, g_oid, g_stamp, frame)
        if pb == pa and gb == ga:
            continue
        tick = frame
        n_split = 0
        for p in range(pa, pb):  # the subset changes between cutoffs kk - 1 and kk
            kk = p_kmax[p] + 1
            if 0 < kk < n_cut and not is_lead[kk] and not split[kk]:
                split[kk] = True
                n_split += 1
        if n_split:
            cur = 0
            for k in range(1, n_cut):
                if is_lead[k]:
                    cur = k
                elif split[k]:  # a new group: k and above, with cur's mapping so far
                    split[k] = False
                    gt_pd[k, :] = gt_pd[cur, :]
                    pd_gt[k, :] = pd_gt[cur, :]
                    after = lead_next[cur]
                    lead_next[cur] = k
                    lead_prev[k] = cur
                    lead_next[k] = after
                    lead_prev[after] = k
                    n_diff[k] = 0
                    is_lead[k] = True
                    cur = k
                    n_split -= 1
                    if n_split == 0:
                        break
        lead = 0
        while lead < n_cut:  # each group's frame, run once at its leader's cutoff
            after = lead_next[lead]
            next_row = after if after < n_cut else -1
            tick += 1
            frame_counts[:] = 0
            frame_cost[0] = 0.0
            _frame(lead, lead, lead_prev[lead], next_row, tick, frame, ga, gb, pa, pb, boxes, gt_pd, pd_gt, n_diff, bufs,
                   frame_counts, frame_cost, 0)
            for j in range(n_fields):
                d_counts[lead, j] += frame_counts[j]
                d_counts[after, j] -= frame_counts[j]
            d_cost[lead] += frame_cost[0]
            d_cost[after] -= frame_cost[0]
            lead = after
        lead = lead_next[0]
        while lead < n_cut:  # groups whose mappings became equal merge
            after = lead_next[lead]
            if n_diff[lead] == 0:
                before = lead_prev[lead]
                lead_next[before] = after
                lead_prev[after] = before
                is_lead[lead] = False
            lead = after
    run_counts = np.zeros(n_fields, dtype=np.int64)
    run_cost = 0.0
    for k in range(n_cut):
        run_cost += d_cost[k]
        cost[k] = run_cost
        for j in range(n_fields):
            run_counts[j] += d_counts[k, j]
            counts[k, j] = run_counts[j]


@njit(cache=True)
def _one_cutoff(s, k, n_cls, seq_off, g_off, g_oid, g_level, p_off, p_oid, p_kmax, p_nlz, ep_off, e_g, e_iou, e_w,
                levels, gt_pd, pd_gt, buffers, counts, cost):
    """The MOT of sequence s at cutoff k on its own, for every class c: counts[c, :], cost[c]
    (the op's way; cost summed in frame order)."""
    boxes = _box_arrays(g_oid, g_level, p_oid, p_kmax, p_nlz, ep_off, e_g, e_iou, e_w, levels)
    bufs = _borrowed_buffers(buffers)
    _reset_stamps(bufs)  # none may survive from another cutoff
    g_stamp = bufs[2]
    seq_off, g_off, p_off, g_oid = borrowed(seq_off), borrowed(g_off), borrowed(p_off), borrowed(g_oid)
    gt_pd, pd_gt, counts, cost = borrowed(gt_pd), borrowed(pd_gt), borrowed(counts), borrowed(cost)
    n_diff = gt_pd[0, :1]  # unused: one MOT has no neighbouring groups (rows -1)
    tick = 0
    for c in range(n_cls):
        gt_pd[0, :] = -1
        pd_gt[0, :] = -1
        for f in range(seq_off[s], seq_off[s + 1]):
            frame = tick + 1
            ga, gb, pa, pb = _open_block(f, c, n_cls, g_off, p_off, g_oid, g_stamp, frame)
            if pb == pa and gb == ga:
                continue
            tick = frame + 1
            _frame(k, 0, -1, -1, tick, frame, ga, gb, pa, pb, boxes, gt_pd, pd_gt, n_diff, bufs, counts[c], cost, c)


@njit(cache=True)
def _largest_blocks(p_off, g_off):
    max_p, max_g = 1, 1
    for b in range(p_off.shape[0] - 1):
        max_p = max(max_p, p_off[b + 1] - p_off[b])
        max_g = max(max_g, g_off[b + 1] - g_off[b])
    return max_p, max_g


@njit(cache=True, nogil=True)
def _sequences_by_groups(lo, hi, n_cls, n_cut, seq_off, seq_gids, seq_pids, g_off, g_oid, g_level, p_off, p_oid, p_kmax,
                         p_nlz, ep_off, e_g, e_iou, e_w, levels, max_p, max_g, counts, cost):
    """:func:`mot_counts` of sequences lo..hi-1 into counts / cost (one thread's share)."""
    n_lv = levels.shape[0]
    for s in range(lo, hi):
        n_gid, n_pid = max(seq_gids[s], 1), max(seq_pids[s], 1)
        buffers = _buffers(n_gid, n_pid, max_p, max_g, n_lv)
        group_buffers = _group_buffers(n_cut, N_FIXED + 2 * n_lv)
        gt_pd = np.empty((n_cut, n_gid), dtype=np.int64)
        pd_gt = np.empty((n_cut, n_pid), dtype=np.int64)
        for c in range(n_cls):
            _cutoff_groups(s, c, n_cls, n_cut, seq_off, g_off, g_oid, g_level, p_off, p_oid, p_kmax, p_nlz, ep_off, e_g,
                           e_iou, e_w, levels, gt_pd, pd_gt, buffers, group_buffers, counts[s, c], cost[s, c])


@njit(cache=True, nogil=True)
def _sequences_per_cutoff(lo, hi, n_cls, n_cut, seq_off, seq_gids, seq_pids, g_off, g_oid, g_level, p_off, p_oid, p_kmax,
                          p_nlz, ep_off, e_g, e_iou, e_w, levels, max_p, max_g, counts, cost):
    """:func:`mot_counts_per_cutoff` of sequences lo..hi-1 into counts / cost."""
    n_lv = levels.shape[0]
    for s in range(lo, hi):
        n_gid, n_pid = max(seq_gids[s], 1), max(seq_pids[s], 1)
        buffers = _buffers(n_gid, n_pid, max_p, max_g, n_lv)
        gt_pd = np.empty((1, n_gid), dtype=np.int64)
        pd_gt = np.empty((1, n_pid), dtype=np.int64)
        cnt = np.zeros((n_cls, N_FIXED + 2 * n_lv), dtype=np.int64)
        cst = np.zeros(n_cls, dtype=np.float64)
        for k in range(n_cut):
            cnt[:, :] = 0
            cst[:] = 0.0
            _one_cutoff(s, k, n_cls, seq_off, g_off, g_oid, g_level, p_off, p_oid, p_kmax, p_nlz, ep_off, e_g, e_iou, e_w,
                        levels, gt_pd, pd_gt, buffers, cnt, cst)
            for c in range(n_cls):
                cost[s, c, k] = cst[c]
                for j in range(N_FIXED + 2 * n_lv):
                    counts[s, c, k, j] = cnt[c, j]


def _on_threads(kernel, n_cls: int, n_cut: int, seq_off: np.ndarray, g_off: np.ndarray, p_off: np.ndarray, n_levels: int,
                args: tuple, workers: int) -> tuple[np.ndarray, np.ndarray]:
    """Run ``kernel`` over ranges of sequences of about equal box counts on ``workers`` threads
    (0: one per core; numba's ``parallel=True`` would do the same at twice the first compile)."""
    from concurrent.futures import ThreadPoolExecutor

    from fpeval.metrics.waymo.measurements import BLOCKS_PER_THREAD, _threads

    n_seq = len(seq_off) - 1
    counts = np.zeros((n_seq, n_cls, n_cut, N_FIXED + 2 * n_levels), dtype=np.int64)
    cost = np.zeros((n_seq, n_cls, n_cut), dtype=np.float64)
    max_p, max_g = _largest_blocks(p_off, g_off)
    threads = _threads(workers)
    frame_rows = np.asarray(g_off[seq_off * n_cls] + p_off[seq_off * n_cls], dtype=np.float64)  # rows before each sequence
    n_ranges = max(1, min(n_seq, threads * BLOCKS_PER_THREAD)) if threads > 1 else 1
    cuts = np.searchsorted(frame_rows, np.linspace(0, frame_rows[-1], n_ranges + 1)[1:-1], side="left")
    edges = np.unique(np.concatenate([[0], cuts, [n_seq]]))
    ranges = [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True) if b > a]

    def run(r: tuple[int, int]) -> None:
        kernel(r[0], r[1], n_cls, n_cut, seq_off, *args, max_p, max_g, counts, cost)

    if threads == 1 or len(ranges) <= 1:
        for r in ranges:
            run(r)
    else:
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(run, ranges))
    return counts, cost


def mot_counts(n_cls: int, n_cut: int, seq_off: np.ndarray, seq_gids: np.ndarray, seq_pids: np.ndarray, g_off: np.ndarray,
               g_oid: np.ndarray, g_level: np.ndarray, p_off: np.ndarray, p_oid: np.ndarray, p_kmax: np.ndarray,
               p_nlz: np.ndarray, ep_off: np.ndarray, e_g: np.ndarray, e_iou: np.ndarray, e_w: np.ndarray,
               levels: np.ndarray, workers: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Counts (S, C, K, 3 + 2L) int64 [FP, MISMATCH, MATCH, misses per level, objects per level]
    and the MOTP cost (S, C, K) float64, per sequence, class and cutoff, by groups of cutoffs
    (exact when every IoU of a pair that can match is >= 0.5, see the module docstring).

    p_kmax: (P,) int64 the last cutoff index a prediction passes (-1: none); ep_off: (P+1,) CSR
    of the can-match pairs by prediction, e_g / e_iou (float32) / e_w (quantised) per pair;
    levels: (L,) int64 difficulty levels. Sequences are shared out to ``workers`` threads (0:
    one per core); the result does not depend on it.
    """
    return _on_threads(_sequences_by_groups, n_cls, n_cut, seq_off, g_off, p_off, len(levels),
                       (seq_gids, seq_pids, g_off, g_oid, g_level, p_off, p_oid, p_kmax, p_nlz, ep_off, e_g, e_iou, e_w,
                        levels), workers)


def mot_counts_per_cutoff(n_cls: int, n_cut: int, seq_off: np.ndarray, seq_gids: np.ndarray, seq_pids: np.ndarray,
                          g_off: np.ndarray, g_oid: np.ndarray, g_level: np.ndarray, p_off: np.ndarray, p_oid: np.ndarray,
                          p_kmax: np.ndarray, p_nlz: np.ndarray, ep_off: np.ndarray, e_g: np.ndarray, e_iou: np.ndarray,
                          e_w: np.ndarray, levels: np.ndarray, workers: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`mot_counts` with one MOT per (sequence, cutoff), as the op runs them (any IoU
    threshold: the cost summed in frame order)."""
    return _on_threads(_sequences_per_cutoff, n_cls, n_cut, seq_off, g_off, p_off, len(levels),
                       (seq_gids, seq_pids, g_off, g_oid, g_level, p_off, p_oid, p_kmax, p_nlz, ep_off, e_g, e_iou, e_w,
                        levels), workers)
