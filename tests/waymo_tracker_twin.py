"""An independent twin of the official FastPillars / CenterPoint Waymo tracker, for tests only.

Written from ``tools/waymo_tracking/test.py`` and ``tracker.py`` (StiphyJay/FastPillars @ 1dcdcba)
in their own shape: per-frame lists of detection dicts, ``transform_box`` to the global frame, a
``PubTracker``-like object with ``step_centertrack``, greedy assignment on a dense distance
matrix with the 1e18 sentinels, frames sorted by ``seq_id * 1000 + frame_id`` and the tracker
reset at frame 0 of each sequence. Differences from the official, both deliberate and shared
with fpeval: a frame whose detections are all of untracked classes is treated as empty (the
official raises IndexError there), and unknown (NaN) velocities are given as 0 by the caller.
"""

from __future__ import annotations

import copy

import numpy as np

NAMES = ["VEHICLE", "PEDESTRIAN", "CYCLIST"]


def greedy_assignment(dist):
    matched = []
    if dist.shape[1] == 0:
        return np.array(matched, np.int32).reshape(-1, 2)
    for i in range(dist.shape[0]):
        j = dist[i].argmin()
        if dist[i][j] < 1e16:
            dist[:, j] = 1e18
            matched.append([i, j])
    return np.array(matched, np.int32).reshape(-1, 2)


class TwinTracker:
    def __init__(self, max_age, max_dist, score_thresh):
        self.max_age = max_age
        self.max_dist = max_dist
        self.score_thresh = score_thresh
        self.reset()

    def reset(self):
        self.id_count = 0
        self.tracks = []

    def step(self, results, time_lag):
        results = [d for d in results if d["detection_name"] in NAMES]
        if len(results) == 0:
            self.tracks = []
            return []
        for det in results:
            det["ct"] = np.array(det["translation"][:2])
            det["tracking"] = np.array(det["velocity"][:2]) * -1 * time_lag
            det["label_preds"] = NAMES.index(det["detection_name"])
        n, m = len(results), len(self.tracks)
        dets = np.array([d["ct"] + d["tracking"].astype(np.float32) for d in results], np.float32)
        item_cat = np.array([d["label_preds"] for d in results], np.int32)
        track_cat = np.array([t["label_preds"] for t in self.tracks], np.int32)
        max_diff = np.array([self.max_dist[d["detection_name"]] for d in results], np.float32)
        tracks = np.array([t["ct"] for t in self.tracks], np.float32)
        if len(tracks) > 0:
            dist = np.sqrt(((tracks.reshape(1, -1, 2) - dets.reshape(-1, 1, 2)) ** 2).sum(axis=2))
            invalid = ((dist > max_diff.reshape(n, 1)) + (item_cat.reshape(n, 1) != track_cat.reshape(1, m))) > 0
            dist = dist + invalid * 1e18
            matched = greedy_assignment(copy.deepcopy(dist))
        else:
            matched = np.array([], np.int32).reshape(-1, 2)
        unmatched_dets = [d for d in range(dets.shape[0]) if d not in matched[:, 0]]
        unmatched_tracks = [d for d in range(tracks.shape[0]) if d not in matched[:, 1]]
        ret = []
        for mm in matched:
            t = results[mm[0]]
            t["tracking_id"] = self.tracks[mm[1]]["tracking_id"]
            t["age"] = 1
            t["active"] = self.tracks[mm[1]]["active"] + 1
            ret.append(t)
        for i in unmatched_dets:
            t = results[i]
            if float(t["score"]) > self.score_thresh:  # NumPy 1.x: float32 scalar vs Python float in float64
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


def transform_box(box, pose):
    center = np.einsum("...ij,...nj->...ni", pose[..., 0:3, 0:3], box[..., 0:3]) + np.expand_dims(pose[..., 0:3, 3], axis=-2)
    velocity = box[..., [6, 7]]
    velocity = np.concatenate([velocity, np.zeros((velocity.shape[0], 1))], axis=-1)
    velocity = np.einsum("...ij,...nj->...ni", pose[..., 0:3, 0:3], velocity)[..., [0, 1]]
    return np.concatenate([center, box[..., 3:6], velocity, box[..., -1:]], axis=-1)


def twin_track(preds, poses=None, max_age=3, max_dist=None, score_thresh=0.75, extra_frames=()):
    """{frame_id: [(box row, tracking id), ...] in output order} for an fpeval predictions Dataset.

    ``poses``: {frame_id: (4, 4)} (default: the dataset's ego_pose); ``extra_frames``: (frame_id,
    context, timestamp_us) of frames with no predictions (the GT's frames the predictions lack).
    Boxes are given to the official code as float32 (n, 9) arrays, as the model's output is.
    """
    max_dist = max_dist or {"VEHICLE": 0.8, "PEDESTRIAN": 0.4, "CYCLIST": 0.6}
    names = [n.upper() for n in preds.meta.class_names]
    infos = []
    for f, fid in enumerate(preds.frame_id.tolist()):
        ctx = str(preds.frames["context_name"][f]) if "context_name" in preds.frames else fid.rsplit("_", 1)[0]
        ts = int(preds.frames["timestamp_us"][f]) or int(fid.rsplit("_", 1)[1])
        infos.append((fid, ctx or fid.rsplit("_", 1)[0], ts, f))
    infos += [(fid, ctx, ts, -1) for fid, ctx, ts in extra_frames]
    seqs = {}
    for _fid, ctx, _ts, _f in infos:
        seqs.setdefault(ctx, len(seqs))
    by_seq = {}
    for item in infos:
        by_seq.setdefault(item[1], []).append(item)
    ranked = []
    for ctx, items in by_seq.items():
        for frame_id, item in enumerate(sorted(items, key=lambda x: x[2])):
            ranked.append((seqs[ctx] * 1000 + frame_id, frame_id, item))
    ranked.sort(key=lambda x: x[0])
    tracker = TwinTracker(max_age, max_dist, score_thresh)
    out = {}
    last = None
    for _key, frame_id, (fid, _ctx, ts, f) in ranked:
        timestamp = 1e-6 * ts
        if frame_id == 0:
            tracker.reset()
            last = timestamp
        time_lag = timestamp - last
        last = timestamp
        if f < 0:
            tracker.step([], time_lag)
            continue
        sl = preds.frame_boxes(f)
        rows = np.arange(sl.start, sl.stop)
        box = np.zeros((len(rows), 9), np.float32)
        box[:, 0:3] = preds.center[rows]
        box[:, 3:6] = preds.size[rows]
        vel = preds.boxes["velocity"][rows]
        box[:, 6:8] = np.where(np.isfinite(vel), vel, 0.0)
        box[:, 8] = preds.yaw[rows]
        pose = poses[fid] if poses is not None else preds.frames["ego_pose"][f]
        g = transform_box(box, pose)
        scores = preds.score[rows].astype(np.float32)
        dets = [{"translation": g[i, :3], "velocity": g[i, [6, 7]], "detection_name": names[preds.label[r]],
                 "score": scores[i], "box_id": int(r)} for i, r in enumerate(rows.tolist())]
        outputs = tracker.step(dets, time_lag)
        out[fid] = [(o["box_id"], o["tracking_id"]) for o in outputs if o["active"] != 0]
    return out
