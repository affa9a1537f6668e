"""The FastPillars / CenterPoint Waymo tracker, reproduced: detections -> ``track_id`` per box.

What ``tools/waymo_tracking/test.py`` + ``tracker.py`` (StiphyJay/FastPillars @ 1dcdcba, the same
files as tianweiy/CenterPoint) do, step by step (docs/waymo_tracking.md):

* Frames: per segment (context name), in timestamp order; the tracker and its id counter are
  reset at the first frame of every segment, so ids are ``"1"``, ``"2"``, ... within a segment.
  ``time_lag`` is ``1e-6 * t_us - 1e-6 * t_us_previous`` seconds (0 on a segment's first frame).
* Boxes to the global frame with the frame's vehicle pose (``transform_box``: the centre by
  ``R @ c + t``, the velocity ``(vx, vy, 0)`` by ``R``; the same ``np.einsum`` calls).
* Only VEHICLE, PEDESTRIAN, CYCLIST are tracked (other classes are dropped from the output).
* A detection is projected back by its velocity, ``ct - v * time_lag`` (float32), and compared
  with every track's last centre (float32): Euclidean distance in the ground plane. A pair is
  allowed when the classes agree and the distance is at most the class's ``max_dist``
  (VEHICLE 0.8, PEDESTRIAN 0.4, CYCLIST 0.6 m, float32).
* Greedy matching in detection order (the input order of the frame's boxes, not by score):
  each detection takes the nearest free track (the first one on a tie).
* A matched detection continues its track whatever its score; an unmatched one opens a new track
  when ``score > score_thresh`` (0.75; compared in float64 as NumPy 1.x did), else it is dropped.
* An unmatched track is kept, without output, while its age (frames since it was last seen, 1 when
  seen) is below ``max_age`` (3), its centre moved forward each frame by its last ``v * time_lag``.
* A frame without any tracked-class detection ends every track (the official clears the tracks
  on an empty frame; on a frame whose boxes are all of other classes the official code fails).
* Output per frame, in the official order: matched detections (detection order), then new tracks.

Unknown velocity (NaN: FastPillars' Waymo config has no velocity head) is taken as 0, so the
gating is on the distance alone; :func:`track` says so in its notes.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
from numba import njit

from fpeval.dataset import Dataset
from fpeval.errors import InputError

TRACKED = ("VEHICLE", "PEDESTRIAN", "CYCLIST")
DEFAULT_MAX_DIST = {"VEHICLE": 0.8, "PEDESTRIAN": 0.4, "CYCLIST": 0.6}
DEFAULT_MAX_AGE = 3
DEFAULT_SCORE_THRESH = 0.75

__all__ = ["DEFAULT_MAX_AGE", "DEFAULT_MAX_DIST", "DEFAULT_SCORE_THRESH", "TRACKED", "frame_order", "greedy_tracks",
           "global_motion", "track", "warm_up"]


@njit(cache=True)
def greedy_tracks(det_off: np.ndarray, reset: np.ndarray, det32: np.ndarray, ct: np.ndarray, trk: np.ndarray,
                  label: np.ndarray, score: np.ndarray, max_d: np.ndarray, max_age: int,
                  score_thresh: float) -> tuple[np.ndarray, np.ndarray]:
    """The tracker's frame loop over frames already in tracking order.

    det_off: (F+1,) int64 CSR of the frames' detections; reset: (F,) bool, first frame of a
    segment; det32: (N, 2) float32 ``ct + float32(trk)`` (the back-projected centre);
    ct: (N, 2) float64 global centre; trk: (N, 2) float64 ``-v * time_lag``; label: (N,) int64
    tracked-class index; score: (N,) float64; max_d: (N,) float32 the class's gate.
    Returns ``track_id`` (N,) int64 (0: dropped) and ``rank`` (N,) int64, the position of the
    box in its frame's output (matched first, then new tracks).
    """
    n = det32.shape[0]
    out_id = np.zeros(n, dtype=np.int64)
    rank = np.full(n, -1, dtype=np.int64)
    cap = n + 1
    # Two track buffers (current, next): last centre, offset, class, id, age.
    t_ct = np.zeros((2, cap, 2), dtype=np.float64)
    t_trk = np.zeros((2, cap, 2), dtype=np.float64)
    t_lab = np.zeros((2, cap), dtype=np.int64)
    t_id = np.zeros((2, cap), dtype=np.int64)
    t_age = np.zeros((2, cap), dtype=np.int64)
    cur = 0
    m = 0
    id_count = 0
    taken = np.zeros(cap, dtype=np.bool_)
    match_of = np.full(n, -1, dtype=np.int64)
    for f in range(det_off.shape[0] - 1):
        a, b = det_off[f], det_off[f + 1]
        if reset[f]:
            m = 0
            id_count = 0
        if b == a:  # no detection: the tracks end
            m = 0
            continue
        tr32 = np.empty((m, 2), dtype=np.float32)
        for j in range(m):
            tr32[j, 0] = np.float32(t_ct[cur, j, 0])
            tr32[j, 1] = np.float32(t_ct[cur, j, 1])
        for j in range(m):
            taken[j] = False
        for i in range(a, b):
            best = -1
            best_d = np.float32(0.0)
            for j in range(m):
                if taken[j] or t_lab[cur, j] != label[i]:
                    continue
                dx = tr32[j, 0] - det32[i, 0]
                dy = tr32[j, 1] - det32[i, 1]
                d = np.sqrt(dx * dx + dy * dy)
                if d > max_d[i]:
                    continue
                if best < 0 or d < best_d:
                    best = j
                    best_d = d
            match_of[i] = best
            if best >= 0:
                taken[best] = True
        nxt = 1 - cur
        k = 0
        for i in range(a, b):  # matched: continue the track
            j = match_of[i]
            if j >= 0:
                out_id[i] = t_id[cur, j]
                rank[i] = k
                t_ct[nxt, k, 0] = ct[i, 0]
                t_ct[nxt, k, 1] = ct[i, 1]
                t_trk[nxt, k, 0] = trk[i, 0]
                t_trk[nxt, k, 1] = trk[i, 1]
                t_lab[nxt, k] = label[i]
                t_id[nxt, k] = t_id[cur, j]
                t_age[nxt, k] = 1
                k += 1
        for i in range(a, b):  # unmatched and confident: a new track
            if match_of[i] < 0 and score[i] > score_thresh:
                id_count += 1
                out_id[i] = id_count
                rank[i] = k
                t_ct[nxt, k, 0] = ct[i, 0]
                t_ct[nxt, k, 1] = ct[i, 1]
                t_trk[nxt, k, 0] = trk[i, 0]
                t_trk[nxt, k, 1] = trk[i, 1]
                t_lab[nxt, k] = label[i]
                t_id[nxt, k] = id_count
                t_age[nxt, k] = 1
                k += 1
        for j in range(m):  # unmatched tracks: kept (not output) while young, moved forward
            if not taken[j] and t_age[cur, j] < max_age:
                t_ct[nxt, k, 0] = t_ct[cur, j, 0] + t_trk[cur, j, 0] * -1.0
                t_ct[nxt, k, 1] = t_ct[cur, j, 1] + t_trk[cur, j, 1] * -1.0
                t_trk[nxt, k, 0] = t_trk[cur, j, 0]
                t_trk[nxt, k, 1] = t_trk[cur, j, 1]
                t_lab[nxt, k] = t_lab[cur, j]
                t_id[nxt, k] = t_id[cur, j]
                t_age[nxt, k] = t_age[cur, j] + 1
                k += 1
        cur = nxt
        m = k
    return out_id, rank


def warm_up() -> None:
    """Compile (or load) :func:`greedy_tracks` with the argument types of a real call."""
    two = np.zeros((1, 2))
    greedy_tracks(np.array([0, 1], dtype=np.int64), np.ones(1, dtype=bool), two.astype(np.float32), two, two.copy(),
                  np.zeros(1, dtype=np.int64), np.ones(1), np.ones(1, dtype=np.float32), 3, 0.5)


def _frame_keys(ds: Dataset, source: str | None) -> tuple[list[str], np.ndarray]:
    """(context name, timestamp in microseconds) per frame: the frame columns, else the frame id."""
    ids = ds.frame_id.tolist()
    ctx = ds.frames["context_name"].tolist() if "context_name" in ds.frames else [""] * len(ids)
    ts = ds.frames["timestamp_us"].astype(np.int64).copy()
    for f, fid in enumerate(ids):
        if ctx[f] and ts[f]:
            continue
        head, sep, tail = fid.rpartition("_")
        if not sep or not tail.isdigit():
            raise InputError(source, f"frame '{fid}' has no context_name / timestamp_us and its id is not "
                                     "'{context_name}_{timestamp_micros}'", field="frame_id", row=f)
        ctx[f] = ctx[f] or head
        ts[f] = ts[f] or int(tail)
    return ctx, ts


def frame_order(ctx: list[str], ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tracking order: segments in order of first appearance, frames by timestamp (stable).

    Returns ``order`` (F,) int64 frame rows and ``reset`` (F,) bool (first frame of a segment).
    """
    seg_of: dict[str, int] = {}
    seg = np.array([seg_of.setdefault(c, len(seg_of)) for c in ctx], dtype=np.int64)
    order = np.lexsort((ts, seg)).astype(np.int64)
    s = seg[order]
    reset = np.ones(len(order), dtype=bool)
    reset[1:] = s[1:] != s[:-1]
    return order, reset


def _box_array(center: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """(n, 9) [x, y, z, w, l, h, vx, vy, rot] as the official holds it (float32 when the values
    are float32 numbers, as the model's output is); only centre and velocity are filled."""
    box = np.zeros((len(center), 9), dtype=np.float64)
    box[:, 0:3] = center
    box[:, 6:8] = velocity
    as32 = box.astype(np.float32)
    return as32 if np.array_equal(as32.astype(np.float64), box) else box


def global_motion(box: np.ndarray, pose: np.ndarray, time_lag: float) -> tuple[np.ndarray, np.ndarray]:
    """``ct`` (n, 2) float64 global centre and ``tracking`` (n, 2) float64 ``-v_global * time_lag``
    of one frame's boxes (the official ``transform_box`` + ``step_centertrack`` arithmetic).

    box: (n, 9) from :func:`_box_array`; pose: (4, 4) float64 box frame -> global.
    """
    center = np.einsum("...ij,...nj->...ni", pose[..., 0:3, 0:3], box[..., 0:3]) + np.expand_dims(pose[..., 0:3, 3], axis=-2)
    velocity = np.concatenate([box[..., [6, 7]], np.zeros((box.shape[0], 1))], axis=-1)
    velocity = np.einsum("...ij,...nj->...ni", pose[..., 0:3, 0:3], velocity)[..., [0, 1]]
    return center[:, :2], velocity * -1 * time_lag


def _poses(preds: Dataset, gt: Dataset | None, source: str | None, notes: list[str]) -> np.ndarray:
    """(F, 4, 4) box frame -> global per prediction frame."""
    frame = preds.meta.box_frame
    n = preds.num_frames
    if frame == "global":
        return np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    pose = preds.frames["ego_pose"].copy()
    eye = np.eye(4)
    missing = np.all(pose == eye, axis=(1, 2))
    if missing.all() and gt is not None:
        index = gt.frame_index()
        rows = np.array([index.get(f, -1) for f in preds.frame_id.tolist()], dtype=np.int64)
        found = rows >= 0
        pose[found] = gt.frames["ego_pose"][rows[found]]
        if frame == "lidar":
            calib = preds.frames["lidar_to_ego"].copy()
            calib[found] = gt.frames["lidar_to_ego"][rows[found]]
        if (~found).any():
            notes.append(f"{int((~found).sum())} prediction frame(s) are not in the ground truth: tracked without a pose there")
        missing = ~found | np.all(pose == eye, axis=(1, 2))
    elif frame == "lidar":
        calib = preds.frames["lidar_to_ego"]
    if missing.all():
        notes.append("no vehicle poses (identity): boxes tracked in their own frame; give the ground truth converted "
                     "from the segments (--gt) for the official global-frame tracking")
    if frame == "lidar":
        has_calib = ~np.all(calib == eye, axis=(1, 2))
        pose = np.where(has_calib[:, None, None], pose @ calib, pose)
    return pose


def track(
    preds: Dataset,
    *,
    source: str | None = None,
    gt: Dataset | None = None,
    run: Any = None,
    max_age: int = DEFAULT_MAX_AGE,
    score_thresh: float = DEFAULT_SCORE_THRESH,
    max_dist: dict[str, float] | None = None,
) -> Dataset:
    """Track Waymo predictions as the official FastPillars / CenterPoint tracker does.

    ``gt``: a ground truth whose frames give the vehicle poses (a ``.bin`` has none) and the
    frames of each segment the predictions lack (empty frames: they end every track).
    ``max_dist``: per-class gate in metres (default VEHICLE 0.8, PEDESTRIAN 0.4, CYCLIST 0.6).
    ``run``: a :class:`fpeval.tracking.TrackingRun` to fill (scenes, frames, tracks, ``notes`` for
    a person; the notes are also kept in ``meta.extra.tracking``). ``source``: the name for messages.
    Returns the predictions of the tracked classes that the tracker outputs, in its order per
    frame, with ``track_id`` set; frames are those of ``preds``, unchanged.
    """
    source = source or preds.meta.source or None
    if preds.meta.kind != "pred":
        raise InputError(source, f"expected predictions (kind 'pred'), got kind '{preds.meta.kind}'", field="meta.kind")
    if isinstance(max_age, bool) or not isinstance(max_age, (int, np.integer)) or max_age < 0:
        raise InputError(None, f"must be an integer >= 0, got {max_age!r}", field="max_age")
    if not isinstance(score_thresh, (int, float, np.floating)) or not np.isfinite(score_thresh):
        raise InputError(None, f"must be a finite number, got {score_thresh!r}", field="score_thresh")
    dist = dict(DEFAULT_MAX_DIST)
    for name, value in (max_dist or {}).items():
        key = str(name).upper()
        if key not in dist:
            raise InputError(None, f"'{name}' is not a tracked class ({', '.join(TRACKED)})", field="max_dist")
        if not isinstance(value, (int, float, np.floating)) or not np.isfinite(value) or value < 0:
            raise InputError(None, f"{key}: must be a finite distance >= 0 in metres, got {value!r}", field="max_dist")
        dist[key] = float(value)
    if gt is not None and gt.meta.dataset != preds.meta.dataset:
        raise InputError(gt.meta.source or None, f"dataset is '{gt.meta.dataset}', the predictions are '{preds.meta.dataset}'",
                         field="meta.dataset")
    notes: list[str] = []
    names = [n.upper() for n in preds.meta.class_names]
    lut = np.array([TRACKED.index(n) if n in TRACKED else -1 for n in names] or [-1], dtype=np.int64)
    cls = lut[preds.label.astype(np.int64)] if preds.num_boxes else np.zeros(0, dtype=np.int64)
    untracked = int((cls < 0).sum())
    if untracked:
        notes.append(f"{untracked} detection(s) of classes other than {', '.join(TRACKED)} dropped (not tracked)")

    ctx, ts = _frame_keys(preds, source)
    pose = _poses(preds, gt, source, notes)
    # The segments' frames the predictions lack (from the GT) are empty frames of the sequence.
    rows = list(range(preds.num_frames))
    if gt is not None:
        have = set(preds.frame_id.tolist())
        g_ctx, g_ts = _frame_keys(gt, gt.meta.source or None)
        segs = set(ctx)
        extra = [f for f, fid in enumerate(gt.frame_id.tolist()) if fid not in have and g_ctx[f] in segs]
        ctx = ctx + [g_ctx[f] for f in extra]
        ts = np.concatenate([ts, g_ts[extra]]) if extra else ts
        rows += [-1] * len(extra)
    order, reset = frame_order(ctx, ts)

    velocity = preds.boxes["velocity"]
    unknown_v = ~np.isfinite(velocity)
    if unknown_v.any():
        notes.append(f"{int(unknown_v.any(axis=1).sum())} detection(s) without a velocity: taken as 0 "
                     "(no motion compensation; the official tracker needs a velocity head)")
        velocity = np.where(unknown_v, 0.0, velocity)

    # Detections in tracking order: frames in ``order``, tracked classes, input order inside.
    det_rows: list[np.ndarray] = []
    counts = np.zeros(len(order), dtype=np.int64)
    cts: list[np.ndarray] = []
    trks: list[np.ndarray] = []
    last_t = 0.0
    for k, f in enumerate(order.tolist()):
        t = 1e-6 * int(ts[f])
        if reset[k]:
            last_t = t
        time_lag = t - last_t
        last_t = t
        r = rows[f]
        if r < 0:
            continue
        sl = preds.frame_boxes(r)
        idx = np.arange(sl.start, sl.stop, dtype=np.int64)
        idx = idx[cls[idx] >= 0]
        if not len(idx):
            continue
        ct, trk = global_motion(_box_array(preds.center[idx], velocity[idx]), pose[r], time_lag)
        det_rows.append(idx)
        cts.append(ct)
        trks.append(trk)
        counts[k] = len(idx)
    det_off = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    if det_rows:
        det_idx = np.concatenate(det_rows)
        ct = np.concatenate(cts)
        trk = np.concatenate(trks)
    else:
        det_idx = np.zeros(0, dtype=np.int64)
        ct = trk = np.zeros((0, 2))
    det32 = (ct + trk.astype(np.float32)).astype(np.float32)
    label = cls[det_idx]
    gates = np.array([dist[n] for n in TRACKED], dtype=np.float32)
    out_id, rank = greedy_tracks(det_off, reset, det32, ct, trk, label, preds.score[det_idx].astype(np.float64),
                                 gates[label], int(max_age), float(score_thresh))

    # The output: per prediction frame, the kept boxes in the tracker's order.
    kept = out_id > 0
    rows_kept = det_idx[kept]
    frame_of = preds.box_frame_index()[rows_kept]
    sort = np.lexsort((rank[kept], frame_of))
    rows_out = rows_kept[sort]
    ids_out = out_id[kept][sort].astype(str)
    boxes = {k: v[rows_out] for k, v in preds.boxes.items()}
    boxes["track_id"] = ids_out if len(ids_out) else np.zeros(0, dtype="<U1")
    offsets = np.concatenate([[0], np.cumsum(np.bincount(frame_of, minlength=preds.num_frames))]).astype(np.int64)
    options: dict[str, Any] = {"max_age": int(max_age), "score_thresh": float(score_thresh), "max_dist": dist}
    n_tracks = len(set(zip(np.asarray(ctx)[:preds.num_frames][frame_of].tolist(), out_id[kept].tolist(), strict=True)))
    extra = dict(preds.meta.extra)
    extra["tracking"] = {"tracker": "fastpillars_waymo", "options": options, "notes": list(notes), "tracks": n_tracks}
    if run is not None:
        run.scenes = len(set(ctx))
        run.frames = preds.num_frames
        run.tracks = n_tracks
        run.notes.extend(notes)
    meta = replace(preds.meta, extra=extra)
    return replace(preds, meta=meta, boxes=boxes, frame_offsets=offsets)
