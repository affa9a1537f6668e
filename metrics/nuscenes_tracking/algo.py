"""The devkit's ``TrackingEvaluation`` as arrays: motmetrics' per-frame matching and the metrics.

Per class and score threshold, frames are visited in order (a frame with neither GT nor kept
predictions of the class is skipped and not counted). In each frame, as ``MOTAccumulator.update``
(motmetrics 1.4.0) does:

1. each GT object (in list order) matched in an earlier frame keeps its hypothesis if that one is
   present, not taken, and within ``dist_th_tp`` (centre distance < 2 m): a MATCH;
2. the remaining pairs within the threshold are assigned at minimum total distance: motmetrics'
   SciPy solver (invalid pairs replaced by ``2 * min(G, P) * (max|d| + 1) + 1``, pairs of such cost
   dropped), solved by :func:`fpeval.lsap.lsap_pairs` (SciPy's steps, so equal-cost choices agree);
   a pair is a SWITCH when the object was last matched to another hypothesis, else a MATCH;
3. the other objects are MISSes, the other hypotheses FPs.

(motmetrics' TRANSFER / ASCEND / MIGRATE events change none of the metrics the devkit reports.)
From the events, per threshold: ``num_matches`` (MATCH), ``num_switches`` (SWITCH), FP, MISS,
MOTP = sum of MATCH + SWITCH distances / (MATCH + SWITCH), and per object its frames, tracked
frames (not MISS), fragmentations (tracked -> missed transitions among its own events between its
first and last tracked one), TID (counted frames from its first frame to its first tracked one
x 0.5 s) and LGD (its longest run of counted frames without a tracked event, leading and trailing
runs included, x 0.5 s); MT / ML count objects tracked in >= 80% / < 20% of their frames. (With
interpolated GT an object is in every counted frame of its span, so these are its own misses.)

Distances are sklearn's ``euclidean_distances`` as the devkit calls it (``-2 x.y + |x|^2 + |y|^2``
with ``x.y`` from a BLAS matrix product, clipped at 0, square-rooted), computed once per frame and
class on all the class's predictions. The devkit computes them on each threshold's *subset* of
predictions, and the BLAS product's last bit depends on the matrix shape (a few elements in 10^4,
measured). Through the formula's cancellation that bit becomes ~1e-8 m at km-scale global
coordinates and ~1e-5 m where a prediction copies a GT box, i.e. MOTP off by more than 1e-9.
So each frame with a pair that can match gets its distances recomputed on each threshold's
subset, as the devkit does (equal to sklearn bit for bit, measured on 79,505 distances), once per
distinct subset (a frame's subsets are nested: the number kept names one).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from fpeval.lsap import lsap_pairs


@njit(cache=True)
def _filled(cost: np.ndarray) -> np.ndarray:
    """motmetrics' ``add_expensive_edges``: invalid (NaN) entries -> ``2 * min(G, P) * (max|d| + 1) + 1``."""
    ng, nk = cost.shape
    cmax = 0.0
    for i in range(ng):
        for j in range(nk):
            v = cost[i, j]
            if np.isfinite(v) and abs(v) > cmax:
                cmax = abs(v)
    large = float(2 * min(ng, nk)) * (cmax + 1.0) + 1.0
    fin = np.empty((ng, nk))
    for i in range(ng):
        for j in range(nk):
            v = cost[i, j]
            fin[i, j] = v if np.isfinite(v) else large
    return fin


@njit(cache=True)
def _valid_part(cost: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> tuple[int, float]:
    """(number of valid pairs, sum of their costs) of an assignment."""
    k = 0
    s = 0.0
    for t in range(len(rows)):
        v = cost[rows[t], cols[t]]
        if np.isfinite(v):
            k += 1
            s += v
    return k, s


@njit(cache=True)
def _find(parent: np.ndarray, a: int) -> int:
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


@njit(cache=True)
def assign_valid(cost: np.ndarray) -> np.ndarray:
    """The valid pairs motmetrics' SciPy solver picks on ``cost`` ((G, P), NaN = may not pair).

    SciPy on the filled matrix returns an assignment whose valid pairs are a maximum-cardinality,
    then minimum-cost matching of the valid edges (the fill is large enough for that). When that
    matching is unique it is the union of each connected component's, so components are solved
    alone (a single row or column: its smallest edge). Where a component's optimum might not be
    unique (an exactly equal edge for a single row / column, or another matching of the same size
    within 1e-9 of the cost), the whole matrix is solved instead, as motmetrics does, so the
    equal-cost choice is SciPy's. Returns (K, 2) int64 [row, col] pairs, rows ascending.
    """
    ng, nk = cost.shape
    parent = np.arange(ng + nk)
    n_valid = 0
    for i in range(ng):
        for j in range(nk):
            if np.isfinite(cost[i, j]):
                n_valid += 1
                a = _find(parent, i)
                b = _find(parent, ng + j)
                if a != b:
                    parent[a] = b
    out = np.empty((min(ng, nk), 2), dtype=np.int64)
    if n_valid == 0:
        return out[:0]
    root_r = np.empty(ng, dtype=np.int64)
    root_c = np.empty(nk, dtype=np.int64)
    for i in range(ng):
        root_r[i] = _find(parent, i)
    for j in range(nk):
        root_c[j] = _find(parent, ng + j)
    n = 0
    fallback = False
    done = np.zeros(ng + nk, dtype=np.bool_)
    for i0 in range(ng):
        root = root_r[i0]
        if done[root]:
            continue
        done[root] = True
        rr = np.flatnonzero(root_r == root)
        cc = np.flatnonzero(root_c == root)
        if len(cc) == 0:
            continue  # a row without valid edges
        if len(rr) == 1 or len(cc) == 1:
            bi = -1
            bj = -1
            best = np.inf
            tie = False
            for a in rr:
                for b in cc:
                    v = cost[a, b]
                    if not np.isfinite(v):
                        continue
                    if v < best:
                        best = v
                        bi = a
                        bj = b
                        tie = False
                    elif v == best:
                        tie = True
            if tie:
                fallback = True
                break
            out[n, 0] = bi
            out[n, 1] = bj
            n += 1
            continue
        sub = np.empty((len(rr), len(cc)))
        for a in range(len(rr)):
            for b in range(len(cc)):
                sub[a, b] = cost[rr[a], cc[b]]
        r1, c1 = lsap_pairs(_filled(sub))
        k1, s1 = _valid_part(sub, r1, c1)
        for t in range(len(r1)):  # another matching of the same size and (about) the same cost?
            if not np.isfinite(sub[r1[t], c1[t]]):
                continue
            alt = sub.copy()
            alt[r1[t], c1[t]] = np.nan
            r2, c2 = lsap_pairs(_filled(alt))
            k2, s2 = _valid_part(alt, r2, c2)
            if k2 == k1 and abs(s2 - s1) <= 1e-9 * max(1.0, abs(s1)):
                fallback = True
                break
        if fallback:
            break
        for t in range(len(r1)):
            if np.isfinite(sub[r1[t], c1[t]]):
                out[n, 0] = rr[r1[t]]
                out[n, 1] = cc[c1[t]]
                n += 1
    if fallback:
        rows, cols = lsap_pairs(_filled(cost))
        n = 0
        for t in range(len(rows)):
            if np.isfinite(cost[rows[t], cols[t]]):
                out[n, 0] = rows[t]
                out[n, 1] = cols[t]
                n += 1
        return out[:n]
    res = out[:n]
    return res[np.argsort(res[:, 0], kind="mergesort")]


@njit(cache=True)
def match_frames(g_off: np.ndarray, g_obj: np.ndarray, p_off: np.ndarray, p_hyp: np.ndarray, p_score: np.ndarray,
                 p_keep: np.ndarray, d_off: np.ndarray, d_flat: np.ndarray, n_obj: int, n_hyp: int,
                 collect: bool):
    """Events of one class at one threshold.

    g_off (F+1,) / g_obj (G,) int64: each frame's GT objects; p_off (F+1,) / p_hyp (P,) int64,
    p_score (P,) float64, p_keep (P,) bool: each frame's predictions and which pass the
    threshold; d_off (F+1,) int64 / d_flat: each frame's (G_f, P_f) row-major distances (NaN:
    may not match). Returns ``counts`` (6,) int64 [frames, match, switch, fp, miss, 0], ``sum_d``,
    per object ``freq``, ``tracked``, ``frag``, ``tid_frames``, ``lgd_frames`` (n_obj,) int64,
    and the scores of MATCHed predictions (``collect``).
    """
    last = np.full(n_obj, -1, dtype=np.int64)
    freq = np.zeros(n_obj, dtype=np.int64)
    tracked = np.zeros(n_obj, dtype=np.int64)
    frag = np.zeros(n_obj, dtype=np.int64)
    tid = np.zeros(n_obj, dtype=np.int64)
    run = np.zeros(n_obj, dtype=np.int64)
    lgd = np.zeros(n_obj, dtype=np.int64)
    in_gap = np.zeros(n_obj, dtype=np.bool_)
    first_f = np.full(n_obj, -1, dtype=np.int64)
    last_f = np.full(n_obj, -1, dtype=np.int64)
    counts = np.zeros(6, dtype=np.int64)
    sum_d = 0.0
    scores = np.empty(len(p_hyp) if collect else 0)
    n_scores = 0
    n_frames = len(g_off) - 1
    for f in range(n_frames):
        g0 = g_off[f]
        ng = g_off[f + 1] - g0
        p0 = p_off[f]
        np_all = p_off[f + 1] - p0
        kept = np.empty(np_all, dtype=np.int64)
        nk = 0
        for j in range(np_all):
            if p_keep[p0 + j]:
                kept[nk] = j
                nk += 1
        if ng == 0 and nk == 0:
            continue
        counts[0] += 1
        omask = np.zeros(ng, dtype=np.bool_)
        hmask = np.zeros(nk, dtype=np.bool_)
        status = np.zeros(ng, dtype=np.int64)  # 0 miss, 1 tracked
        if ng > 0 and nk > 0:
            dist = np.empty((ng, nk))
            base = d_off[f]
            for i in range(ng):
                for j in range(nk):
                    dist[i, j] = d_flat[base + i * np_all + kept[j]]
            # 1. carry forward earlier correspondences
            for i in range(ng):
                o = g_obj[g0 + i]
                hp = last[o]
                if hp < 0:
                    continue
                jj = -1
                for j in range(nk):
                    if not hmask[j] and p_hyp[p0 + kept[j]] == hp:
                        jj = j
                        break
                if jj < 0:
                    continue
                d = dist[i, jj]
                if np.isfinite(d):
                    omask[i] = True
                    hmask[jj] = True
                    status[i] = 1
                    counts[1] += 1
                    sum_d += d
                    if collect:
                        scores[n_scores] = p_score[p0 + kept[jj]]
                        n_scores += 1
            # 2. the rest at minimum total distance (motmetrics' scipy solver)
            cost = dist.copy()
            for i in range(ng):
                for j in range(nk):
                    if omask[i] or hmask[j]:
                        cost[i, j] = np.nan
            pairs = assign_valid(cost)
            for k in range(len(pairs)):
                i = pairs[k, 0]
                j = pairs[k, 1]
                d = cost[i, j]
                o = g_obj[g0 + i]
                h = p_hyp[p0 + kept[j]]
                if last[o] >= 0 and last[o] != h:
                    counts[2] += 1
                else:
                    counts[1] += 1
                    if collect:
                        scores[n_scores] = p_score[p0 + kept[j]]
                        n_scores += 1
                sum_d += d
                omask[i] = True
                hmask[j] = True
                status[i] = 1
                last[o] = h
        # 3. / 4. misses and false positives
        for i in range(ng):
            if not omask[i]:
                counts[4] += 1
        for j in range(nk):
            if not hmask[j]:
                counts[3] += 1
        # per-object event sequences (frame ids: the counted frames; the devkit's TID and LGD
        # count frames between an object's events too, FRAG only its own events)
        fid = counts[0] - 1
        for i in range(ng):
            o = g_obj[g0 + i]
            freq[o] += 1
            absent = 0 if first_f[o] < 0 else fid - last_f[o] - 1
            if first_f[o] < 0:
                first_f[o] = fid
            last_f[o] = fid
            if status[i] == 1:
                if tracked[o] == 0:
                    tid[o] = fid - first_f[o]
                if in_gap[o]:
                    frag[o] += 1
                    in_gap[o] = False
                tracked[o] += 1
                run[o] += absent
                if run[o] > lgd[o]:
                    lgd[o] = run[o]
                run[o] = 0
            else:
                run[o] += absent + 1
                if run[o] > lgd[o]:
                    lgd[o] = run[o]
                if tracked[o] > 0:
                    in_gap[o] = True
    return counts, sum_d, freq, tracked, frag, tid, lgd, scores[:n_scores]


#: a pair this close to the matching threshold (m) may fall on either side of it in another shape
_EDGE_M = 1e-6


@dataclass
class ClassFrames:
    """One class's frames, as :func:`match_frames` takes them (F frames, G objects, P predictions).

    ``gt_xy`` (G, 2) / ``pr_xy`` (P, 2) float64 centres and ``near`` (K,) int64, the frames with a
    pair that can match, whose distances :meth:`run` recomputes on the kept subset.
    """

    g_off: np.ndarray
    g_obj: np.ndarray
    p_off: np.ndarray
    p_hyp: np.ndarray
    p_score: np.ndarray
    d_off: np.ndarray
    d_flat: np.ndarray
    n_obj: int
    n_hyp: int
    gt_xy: np.ndarray
    pr_xy: np.ndarray
    near: np.ndarray
    dist_th: float
    _subsets: dict = field(default_factory=dict, repr=False)

    def run(self, threshold: float | None):
        keep = np.ones(len(self.p_hyp), dtype=bool) if threshold is None else self.p_score >= threshold
        saved = self._subset_distances(keep)
        try:
            return match_frames(self.g_off, self.g_obj, self.p_off, self.p_hyp, self.p_score, keep, self.d_off,
                                self.d_flat, self.n_obj, self.n_hyp, threshold is None)
        finally:
            for f, block in saved:
                self.d_flat[self.d_off[f]:self.d_off[f + 1]] = block

    def _subset_distances(self, keep: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """Write the kept subset's own distances into the near frames (the devkit's shapes);
        return the overwritten blocks, for :meth:`run` to restore."""
        saved = []
        for f in self.near.tolist():
            p0, p1 = int(self.p_off[f]), int(self.p_off[f + 1])
            kept = keep[p0:p1]
            if kept.all() or not kept.any():
                continue
            g0, g1 = int(self.g_off[f]), int(self.g_off[f + 1])
            block = self.d_flat[self.d_off[f]:self.d_off[f + 1]]
            saved.append((f, block.copy()))
            key = (f, int(kept.sum()))
            sub = self._subsets.get(key)
            if sub is None:
                sub = sklearn_distances(self.gt_xy[g0:g1], self.pr_xy[p0:p1][kept])
                sub[sub >= self.dist_th] = np.nan
                self._subsets[key] = sub
            view = block.reshape(g1 - g0, p1 - p0)
            view[:, kept] = sub
        return saved


def sklearn_distances(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(G, 2), (P, 2) float64 -> (G, P): ``sklearn.metrics.pairwise.euclidean_distances``' dense
    float64 path, the same NumPy calls (``einsum`` row norms, a matrix product, in-place sums)."""
    xx = np.einsum("ij,ij->i", x, x)[:, np.newaxis]
    yy = np.einsum("ij,ij->i", y, y)[np.newaxis, :]
    d = -2 * (x @ y.T)
    d += xx
    d += yy
    np.maximum(d, 0, out=d)
    return np.sqrt(d, out=d)


def class_frames(n_frames: int, gt_frame: np.ndarray, gt_track: np.ndarray, gt_xy: np.ndarray,
                 pr_frame: np.ndarray, pr_track: np.ndarray, pr_xy: np.ndarray, pr_score: np.ndarray,
                 dist_th: float) -> ClassFrames:
    """Build :class:`ClassFrames` from one class's boxes (each side sorted by frame, list order)."""
    g_off = np.concatenate([[0], np.cumsum(np.bincount(gt_frame, minlength=n_frames))]).astype(np.int64)
    p_off = np.concatenate([[0], np.cumsum(np.bincount(pr_frame, minlength=n_frames))]).astype(np.int64)
    _, g_obj = np.unique(gt_track, return_inverse=True)
    _, p_hyp = np.unique(pr_track, return_inverse=True)
    ng = np.diff(g_off)
    npr = np.diff(p_off)
    sizes = ng * npr
    d_off = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    d_flat = np.empty(int(d_off[-1]))
    near = []
    for f in np.flatnonzero(sizes).tolist():
        d = sklearn_distances(gt_xy[g_off[f]:g_off[f + 1]], pr_xy[p_off[f]:p_off[f + 1]])
        if d.min() < dist_th + _EDGE_M:
            near.append(f)
        d[d >= dist_th] = np.nan
        d_flat[d_off[f]:d_off[f + 1]] = d.ravel()
    return ClassFrames(g_off, g_obj.reshape(-1).astype(np.int64), p_off, p_hyp.reshape(-1).astype(np.int64),
                       np.ascontiguousarray(pr_score, dtype=np.float64), d_off, d_flat,
                       int(g_obj.max()) + 1 if len(g_obj) else 0, int(p_hyp.max()) + 1 if len(p_hyp) else 0,
                       np.ascontiguousarray(gt_xy, dtype=np.float64), np.ascontiguousarray(pr_xy, dtype=np.float64),
                       np.array(near, dtype=np.int64), float(dist_th))


def threshold_metrics(out, alpha: float = 1.0) -> dict[str, float]:
    """The devkit's per-threshold metrics (``MOT_METRIC_MAP`` values) from :func:`match_frames`."""
    counts, sum_d, freq, tracked, frag, tid, lgd, _ = out
    n_frames, n_match, n_switch, n_fp, n_miss = (int(v) for v in counts[:5])
    present = freq > 0
    num_objects = int(freq[present].sum())
    num_detections = n_match + n_switch
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = tracked[present] / freq[present]
    ratio = np.where(np.isnan(ratio), 0.0, ratio)
    matched = tracked[present] > 0
    n_tracks = int(matched.sum())
    recall_m = n_match / num_objects
    nominator = (n_miss + n_switch + n_fp) - (1 - recall_m) * num_objects
    denominator = recall_m * num_objects
    motar = np.nan if denominator == 0 else float(np.maximum(0, 1 - alpha * nominator / denominator))
    mota = float(np.maximum(0, 1.0 - (n_miss + n_switch + n_fp) / num_objects))
    motp = np.nan if num_detections == 0 else sum_d / num_detections
    tid_v = np.nan if n_tracks == 0 else float(np.sum(tid[present][matched] * 0.5)) / n_tracks
    lgd_v = np.nan if n_tracks == 0 or not present.any() else float(np.sum(lgd[present][matched] * 0.5)) / n_tracks
    with np.errstate(divide="ignore", invalid="ignore"):
        recall = np.true_divide(num_detections, num_objects)
        faf = n_fp / n_frames * 100 if n_frames else np.nan
    return {
        "gt": float(num_objects), "tp": float(n_match), "motar": motar, "mota": mota, "motp": float(motp),
        "faf": float(faf), "mt": float((ratio >= 0.8).sum()), "ml": float((ratio < 0.2).sum()), "fp": float(n_fp),
        "fn": float(n_miss), "ids": float(n_switch), "frag": float(frag[present].sum()), "recall": float(recall),
        "tid": float(tid_v), "lgd": float(lgd_v),
    }


def compute_thresholds(scores: np.ndarray, gt_box_count: int, min_recall: float,
                       num_thresholds: int) -> tuple[list[float], list[float]]:
    """The devkit's ``compute_thresholds``: score thresholds for recalls ``linspace(min_recall, 1)``
    (NaN where not reached), both lists from recall 1 down."""
    if len(scores) == 0:
        return [np.nan] * num_thresholds, [np.nan] * num_thresholds
    scores = np.array(scores)
    scores.sort()
    scores = scores[::-1]
    tps = np.array(range(1, len(scores) + 1))
    rec = tps / gt_box_count
    max_recall_achieved = np.max(rec)
    rec_interp = np.linspace(min_recall, 1, num_thresholds).round(12)
    thresholds = np.interp(rec_interp, rec, scores, right=0)
    thresholds[rec_interp > max_recall_achieved] = np.nan
    thresholds = list(thresholds.tolist())
    rec_interp = list(rec_interp.tolist())
    thresholds.reverse()
    rec_interp.reverse()
    return thresholds, rec_interp


def warm_up() -> None:
    """Compile / load the kernels (a tiny call of each)."""
    z = np.zeros(2, dtype=np.int64)
    match_frames(np.array([0, 1]), np.zeros(1, np.int64), np.array([0, 1]), np.zeros(1, np.int64), np.zeros(1),
                 np.ones(1, dtype=bool), z, np.zeros(1), 1, 1, True)
