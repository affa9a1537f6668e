"""A plain-Python twin of the tracking metric's frame kernel (tests only).

Written from motmetrics 1.4.0 ``MOTAccumulator.update`` and the devkit's metric functions as they
read: per frame a dict of object -> last hypothesis, carry-forward matches, the whole-matrix
SciPy-style solve (``tests.test_nuscenes_tracking_algo.whole_matrix``), MISS / FP, then the
per-object event lists from which FRAG, TID, LGD, MT and ML are computed as the devkit computes
them (``df.noraw[df.noraw.OId == o]``...).
"""

from __future__ import annotations

import numpy as np


def events(frames: list[tuple[list[int], list[int], np.ndarray]], solve) -> list[tuple[int, str, int, int, float]]:
    """frames: (object ids, hypothesis ids, (G, P) distances with NaN) in order (empty frames
    skipped by the caller). Returns (frame, type, oid, hid, d) events without RAW ones."""
    last: dict[int, int] = {}
    out = []
    fid = 0
    for oids, hids, dist in frames:
        if not oids and not hids:
            continue
        dist = np.array(dist, dtype=float).reshape(len(oids), len(hids)).copy()
        om = [False] * len(oids)
        hm = [False] * len(hids)
        if oids and hids:
            for i, o in enumerate(oids):
                if o not in last:
                    continue
                js = [j for j, h in enumerate(hids) if not hm[j] and h == last[o]]
                if js and np.isfinite(dist[i, js[0]]):
                    j = js[0]
                    om[i] = hm[j] = True
                    out.append((fid, "MATCH", o, hids[j], dist[i, j]))
            for i in range(len(oids)):
                for j in range(len(hids)):
                    if om[i] or hm[j]:
                        dist[i, j] = np.nan
            for i, j in solve(dist):
                o, h = oids[i], hids[j]
                kind = "SWITCH" if o in last and last[o] != h else "MATCH"
                out.append((fid, kind, o, h, dist[i, j]))
                om[i] = hm[j] = True
                last[o] = h
        out += [(fid, "MISS", o, -1, np.nan) for i, o in enumerate(oids) if not om[i]]
        out += [(fid, "FP", -1, h, np.nan) for j, h in enumerate(hids) if not hm[j]]
        fid += 1
    return out


def metrics(ev: list[tuple[int, str, int, int, float]]) -> dict[str, float]:
    """The counts and per-object metrics of the devkit from the event list."""
    objs = sorted({e[2] for e in ev if e[1] != "FP"})
    per = {o: [e for e in ev if e[2] == o and e[1] != "FP"] for o in objs}
    frag = tid = lgd = 0
    matched = mt = ml = 0
    for o in objs:
        seq = per[o]
        types = [e[1] for e in seq]
        notmiss = [k for k, t in enumerate(types) if t != "MISS"]
        ratio = len(notmiss) / len(seq)
        mt += ratio >= 0.8
        ml += ratio < 0.2
        if not notmiss:
            continue
        matched += 1
        span = [1 if t == "MISS" else 0 for t in types[notmiss[0]:notmiss[-1] + 1]]
        frag += sum(1 for a, b in zip(span, span[1:], strict=False) if b - a == 1)
        tid += (seq[notmiss[0]][0] - seq[0][0]) * 0.5
        frames_tracked = {seq[k][0] for k in notmiss}
        gap = cur = 0
        for f in range(seq[0][0], seq[-1][0] + 1):
            if f in frames_tracked:
                gap, cur = max(gap, cur), 0
            else:
                cur += 1
        lgd += max(gap, cur) * 0.5
    return {"frames": len({e[0] for e in ev}), "match": sum(e[1] == "MATCH" for e in ev),
            "switch": sum(e[1] == "SWITCH" for e in ev), "fp": sum(e[1] == "FP" for e in ev),
            "miss": sum(e[1] == "MISS" for e in ev),
            "sum_d": sum(e[4] for e in ev if e[1] in ("MATCH", "SWITCH")), "frag": frag, "mt": mt, "ml": ml,
            "tid": tid / matched if matched else np.nan, "lgd": lgd / matched if matched else np.nan}
