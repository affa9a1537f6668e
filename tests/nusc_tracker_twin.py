"""An independent plain-Python twin of the official nuScenes tracker (tests only).

Written from FastPillars' ``tools/nusc_tracking/pub_test.py`` / ``pub_tracker.py`` (CenterPoint's
for ``--hungarian``) as they read: lists of per-box dicts, the frame loop of ``pub_test.main``,
one ``step`` per sample. fpeval's tracker (``fpeval.tracking.nuscenes``) works on arrays; the two
must give the same ids. ``assign`` is the min-cost assignment used under ``hungarian`` (SciPy's
``linear_sum_assignment`` where it is installed, e.g. the oracle venv, or :func:`brute_force_lsap`).

Also runnable in an oracle venv (SciPy): ``python nusc_tracker_twin.py in.json out.json`` with a
list of ``{"frames": [{"token", "timestamp", "first"}], "results": {token: [box]}, "hungarian",
"max_age"}``; out.json is the list of their ``{"results": ...}``.
"""

from __future__ import annotations

import itertools
import json
import sys

import numpy as np

NAMES = ["bicycle", "bus", "car", "motorcycle", "pedestrian", "trailer", "truck"]
GATES = {"car": 4, "truck": 4, "bus": 5.5, "trailer": 3, "pedestrian": 1, "motorcycle": 13, "bicycle": 3}


def brute_force_lsap(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every assignment of min(N, M) pairs tried; the cheapest (first found on ties; only for
    cases whose optimum is unique)."""
    n, m = cost.shape
    best, best_pairs = None, None
    if n <= m:
        for cols in itertools.permutations(range(m), n):
            s = sum(cost[i, c] for i, c in enumerate(cols))
            if best is None or s < best:
                best, best_pairs = s, (list(range(n)), list(cols))
    else:
        for rows in itertools.permutations(range(n), m):
            s = sum(cost[r, j] for j, r in enumerate(rows))
            if best is None or s < best:
                pairs = sorted(zip(rows, range(m), strict=True))
                best, best_pairs = s, ([p[0] for p in pairs], [p[1] for p in pairs])
    return np.array(best_pairs[0], dtype=np.int64), np.array(best_pairs[1], dtype=np.int64)


def greedy(dist: np.ndarray) -> np.ndarray:
    matched = []
    if dist.shape[1] == 0:
        return np.array(matched, np.int32).reshape(-1, 2)
    for i in range(dist.shape[0]):
        j = dist[i].argmin()
        if dist[i][j] < 1e16:
            dist[:, j] = 1e18
            matched.append([i, j])
    return np.array(matched, np.int32).reshape(-1, 2)


class Tracker:
    def __init__(self, hungarian=False, max_age=0, assign=None):
        self.hungarian, self.max_age, self.assign = hungarian, max_age, assign
        self.reset()

    def reset(self):
        self.id_count = 0
        self.tracks = []

    def step(self, results, time_lag):
        if len(results) == 0:
            self.tracks = []
            return []
        dets_in = []
        for det in results:
            if det["detection_name"] not in NAMES:
                continue
            det["ct"] = np.array(det["translation"][:2])
            det["tracking"] = np.array(det["velocity"][:2]) * -1 * time_lag
            det["label_preds"] = NAMES.index(det["detection_name"])
            dets_in.append(det)
        results = dets_in
        if not results:  # the official code raises IndexError here; fpeval: an empty frame
            self.tracks = []
            return []
        n, m = len(results), len(self.tracks)
        dets = np.array([d["ct"] + d["tracking"].astype(np.float32) for d in results], np.float32)
        item_cat = np.array([d["label_preds"] for d in results], np.int32)
        track_cat = np.array([t["label_preds"] for t in self.tracks], np.int32)
        max_diff = np.array([GATES[d["detection_name"]] for d in results], np.float32)
        tracks = np.array([t["ct"] for t in self.tracks], np.float32)
        if len(tracks) > 0:
            dist = np.sqrt(((tracks.reshape(1, -1, 2) - dets.reshape(-1, 1, 2)) ** 2).sum(axis=2))
            invalid = ((dist > max_diff.reshape(n, 1)) + (item_cat.reshape(n, 1) != track_cat.reshape(1, m))) > 0
            dist = dist + invalid * 1e18
            if self.hungarian:
                dist[dist > 1e18] = 1e18
                matched = np.array(self.assign(dist.copy())).transpose()
            else:
                matched = greedy(dist.copy())
        else:
            matched = np.array([], np.int32).reshape(-1, 2)
        unmatched_dets = [d for d in range(dets.shape[0]) if d not in matched[:, 0]]
        unmatched_tracks = [d for d in range(tracks.shape[0]) if d not in matched[:, 1]]
        if self.hungarian:
            matches = []
            for mm in matched:
                if dist[mm[0], mm[1]] > 1e16:
                    unmatched_dets.append(mm[0])
                else:
                    matches.append(mm)
            matches = np.array(matches).reshape(-1, 2)
        else:
            matches = matched
        ret = []
        for mm in matches:
            t = results[mm[0]]
            t["tracking_id"] = self.tracks[mm[1]]["tracking_id"]
            t["age"] = 1
            t["active"] = self.tracks[mm[1]]["active"] + 1
            ret.append(t)
        for i in unmatched_dets:
            t = results[i]
            self.id_count += 1
            t["tracking_id"] = self.id_count
            t["age"] = 1
            t["active"] = 1
            ret.append(t)
        for i in unmatched_tracks:
            t = self.tracks[i]
            if t["age"] < self.max_age:
                t["age"] += 1
                t["active"] = 0
                t["ct"] = t["ct"] + t["tracking"] * -1
                ret.append(t)
        self.tracks = ret
        return ret


def run(frames: list[dict], predictions: dict[str, list[dict]], hungarian=False, max_age=3, assign=None) -> dict:
    """pub_test.main: ``frames`` in the sample-table order, each ``{token, timestamp (s), first}``."""
    tracker = Tracker(hungarian=hungarian, max_age=max_age, assign=assign)
    out = {}
    last = None
    for fr in frames:
        if fr["first"]:
            tracker.reset()
            last = fr["timestamp"]
        lag = fr["timestamp"] - last
        last = fr["timestamp"]
        outputs = tracker.step(predictions[fr["token"]], lag)
        out[fr["token"]] = [
            {"sample_token": fr["token"], "translation": it["translation"], "size": it["size"], "rotation": it["rotation"],
             "velocity": it["velocity"], "tracking_id": str(it["tracking_id"]), "tracking_name": it["detection_name"],
             "tracking_score": it["detection_score"]}
            for it in outputs if it["active"] != 0
        ]
    return out


if __name__ == "__main__":
    from scipy.optimize import linear_sum_assignment

    with open(sys.argv[1]) as fh:
        docs = json.load(fh)
    out = [{"results": run(d["frames"], d["results"], d["hungarian"], d["max_age"], assign=linear_sum_assignment)}
           for d in docs]
    with open(sys.argv[2], "w") as fh:
        json.dump(out, fh)
