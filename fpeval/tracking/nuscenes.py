"""The official nuScenes tracker of FastPillars / CenterPoint (``tools/nusc_tracking``).

``track(preds)`` gives every prediction of a tracking class a ``track_id`` the way
``pub_test.py`` + ``PubTracker.step_centertrack`` do, frame by frame:

* frames are taken per scene in timestamp order (``pub_test.py`` walks the ``sample`` table, whose
  samples are in scene and time order, and resets the tracker at a scene's first sample);
  ``time_lag`` is ``t - t_prev`` with ``t = timestamp_us * 1e-6`` seconds (0 at a scene start);
* a frame with no detection at all drops every track (``len(results) == 0``);
* only the seven tracking classes are tracked (``tracking_nips_2019``'s ``tracking_names``);
  other boxes are not output;
* each detection is projected back, ``ct = translation[:2] + float32(-velocity[:2] * time_lag)``,
  in float32; a track and a detection may match when of one class and their float32 centre
  distance is at most the class's velocity gate (car / truck 4, bus 5.5, trailer 3, pedestrian 1,
  motorcycle 13, bicycle 3 m); costs of pairs that may not match get 1e18 added;
* greedy (default): detections in input order each take the open track of smallest cost (the
  first on ties) below 1e16; ``hungarian=True``: the min-cost assignment of the costs clipped to
  1e18 (SciPy's ``linear_sum_assignment`` as CenterPoint calls it; FastPillars' copy calls
  ``linear_assignment`` without importing it), pairs above 1e16 then count as unmatched
  detections, and their tracks are dropped (they are in neither list, as in the official code);
* matched detections take the track's id (``active`` + 1), unmatched ones a new id (per scene,
  from 1, in detection order after the matched ones); unmatched tracks younger than ``max_age``
  (default 3, pub_test.py's) are kept, moved by ``-tracking`` (the projection of the frame they
  were last seen in) and not output.

Output per frame: the matched detections in assignment order, then the new ones, with
``track_id`` = str of the id (pub_test.py's ``tracking_id``). Velocity NaN propagates as NumPy
does in the official code (a NaN cost wins ``argmin`` and matches nothing); ``hungarian=True``
refuses it, as SciPy does.

A documented extension: a frame whose detections are all of non-tracking classes crashes the
official tracker (``results[0]`` of an empty list); fpeval treats it as an empty frame (every
track dropped) and says so in :attr:`TrackingRun.notes`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from fpeval.dataset import Dataset, offsets_from_counts
from fpeval.errors import InputError
from fpeval.protocol_data import nuscenes_tracking_names
from fpeval.tracking import TrackingRun
from fpeval.tracking.assignment import greedy_assignment, linear_sum_assignment

#: pub_tracker.py NUSCENE_CLS_VELOCITY_ERROR: metres a track may move between frames, per class
VELOCITY_GATES_M: dict[str, float] = {
    "car": 4, "truck": 4, "bus": 5.5, "trailer": 3, "pedestrian": 1, "motorcycle": 13, "bicycle": 3,
}
#: pub_test.py's --max_age default
DEFAULT_MAX_AGE = 3


@dataclass
class _State:
    """The tracks of the current scene (M rows), as ``PubTracker.tracks``."""

    ct: np.ndarray        # (M, 2) float64 centre
    tracking: np.ndarray  # (M, 2) float64 -velocity * time_lag of the frame last seen in
    label: np.ndarray     # (M,) int64 tracking-class index
    tid: np.ndarray       # (M,) int64 tracking id
    age: np.ndarray       # (M,) int64
    active: np.ndarray    # (M,) int64

    @classmethod
    def empty(cls) -> _State:
        z2 = np.zeros((0, 2))
        zi = np.zeros(0, dtype=np.int64)
        return cls(z2, z2, zi, zi, zi, zi)


def scene_frame_order(scene: np.ndarray, timestamp_us: np.ndarray) -> list[np.ndarray]:
    """Frame rows per scene (scenes in order of first appearance), each in timestamp order
    (stable: equal timestamps keep the file order)."""
    names, first = np.unique(scene, return_index=True)
    out = []
    for name in names[np.argsort(first, kind="stable")]:
        rows = np.flatnonzero(scene == name)
        out.append(rows[np.argsort(timestamp_us[rows], kind="stable")])
    return out


def _step(state: _State, ct: np.ndarray, trk: np.ndarray, label: np.ndarray, gate: np.ndarray,
          hungarian: bool, max_age: int, next_id: int) -> tuple[_State, np.ndarray, np.ndarray, int]:
    """One ``step_centertrack`` on N detections of tracking classes (N >= 1).

    ct, trk: (N, 2) float64; label: (N,) int64; gate: (N,) float32. Returns the new state, the
    output detections (K,) int64 (rows of the N), their ids (K,) int64 and the next free id - 1.
    """
    n, m = len(ct), len(state.ct)
    dets = (ct + trk.astype(np.float32)).astype(np.float32)
    if m:
        tracks = state.ct.astype(np.float32)
        dist = np.sqrt(((tracks.reshape(1, -1, 2) - dets.reshape(-1, 1, 2)) ** 2).sum(axis=2))
        invalid = (dist > gate.reshape(n, 1)) | (label.reshape(n, 1) != state.label.reshape(1, m))
        cost = dist + invalid * 1e18
        if hungarian:
            cost[cost > 1e18] = 1e18
            pairs = linear_sum_assignment(cost)
        else:
            pairs = greedy_assignment(cost.copy())
    else:
        pairs = np.zeros((0, 2), dtype=np.int64)
    det_taken = np.zeros(n, dtype=bool)
    det_taken[pairs[:, 0]] = True
    trk_taken = np.zeros(m, dtype=bool)
    trk_taken[pairs[:, 1]] = True
    unmatched_dets = np.flatnonzero(~det_taken)
    if hungarian and len(pairs):
        bad = cost[pairs[:, 0], pairs[:, 1]] > 1e16
        unmatched_dets = np.concatenate([unmatched_dets, pairs[bad, 0]])
        pairs = pairs[~bad]
    unmatched_trks = np.flatnonzero(~trk_taken)
    new_ids = next_id + 1 + np.arange(len(unmatched_dets), dtype=np.int64)
    out_rows = np.concatenate([pairs[:, 0], unmatched_dets]).astype(np.int64)
    out_ids = np.concatenate([state.tid[pairs[:, 1]], new_ids])
    out_active = np.concatenate([state.active[pairs[:, 1]] + 1, np.ones(len(unmatched_dets), dtype=np.int64)])
    aged = unmatched_trks[state.age[unmatched_trks] < max_age]
    new_state = _State(
        ct=np.concatenate([ct[out_rows], state.ct[aged] + state.tracking[aged] * -1]),
        tracking=np.concatenate([trk[out_rows], state.tracking[aged]]),
        label=np.concatenate([label[out_rows], state.label[aged]]),
        tid=np.concatenate([out_ids, state.tid[aged]]),
        age=np.concatenate([np.ones(len(out_rows), dtype=np.int64), state.age[aged] + 1]),
        active=np.concatenate([out_active, np.zeros(len(aged), dtype=np.int64)]),
    )
    return new_state, out_rows, out_ids, next_id + len(unmatched_dets)


def _frames_table(preds: Dataset, gt: Dataset | None, source: str | None) -> tuple[np.ndarray, np.ndarray]:
    """(F,) scene names and (F,) int64 timestamps of the prediction frames (from ``gt`` if given)."""
    if gt is not None:
        index = gt.frame_index()
        rows = np.empty(preds.num_frames, dtype=np.int64)
        for i, fid in enumerate(preds.frame_id.tolist()):
            r = index.get(fid)
            if r is None:
                raise InputError(source, f"sample {fid} is not in the ground truth", field="frame_id", row=i)
            rows[i] = r
        if "scene_name" not in gt.frames or (gt.frames["scene_name"] == "").any():
            raise InputError(gt.meta.source or None, "the tracker needs every sample's scene_name", field="scene_name")
        return gt.frames["scene_name"][rows], gt.frames["timestamp_us"][rows]
    scene = preds.frames.get("scene_name")
    if scene is None or (scene == "").any():
        raise InputError(source, "the tracker needs each sample's scene and timestamp: pass the ground truth (--gt)",
                         field="scene_name")
    return scene, preds.frames["timestamp_us"]


def track(preds: Dataset, *, gt: Dataset | None = None, hungarian: bool = False, max_age: int = DEFAULT_MAX_AGE,
          source: str | None = None, run: TrackingRun | None = None) -> Dataset:
    """Track ``preds`` (a nuScenes predictions dataset, global frame) as ``pub_test.py`` does.

    ``gt`` supplies each sample's scene and timestamp when ``preds`` has none. Returns the
    predictions of the tracked boxes (same frames; boxes of a frame in the tracker's output
    order) with ``track_id`` set and ``meta.extra["tracking"]`` recording the tracker and its
    options. ``run`` (optional) receives counts and notes.
    """
    run = run if run is not None else TrackingRun()
    if preds.meta.kind != "pred":
        raise InputError(source, f"the tracker takes predictions, got kind '{preds.meta.kind}'", field="meta.kind")
    if preds.meta.box_frame != "global":
        raise InputError(source, f"the nuScenes tracker needs boxes in the global frame, got '{preds.meta.box_frame}'",
                         field="meta.box_frame")
    if isinstance(max_age, bool) or not isinstance(max_age, (int, np.integer)):
        raise InputError(source, f"max_age must be an integer, got {max_age!r}", field="max_age")
    scene, ts = _frames_table(preds, gt, source)
    names = nuscenes_tracking_names()
    cls_of_label = np.array([names.index(n) if n in names else -1 for n in preds.meta.class_names] or [-1], dtype=np.int64)
    gate_of_cls = np.array([VELOCITY_GATES_M[n] for n in names], dtype=np.float32)
    center, velocity = preds.boxes["center"], preds.boxes["velocity"]
    box_cls = cls_of_label[preds.label.astype(np.int64)] if preds.num_boxes else np.zeros(0, dtype=np.int64)
    if hungarian:
        bad = np.flatnonzero((box_cls >= 0) & ~np.isfinite(velocity).all(axis=1))
        if len(bad):
            f = int(np.searchsorted(preds.frame_offsets, bad[0], side="right") - 1)
            raise InputError(source, f"sample {preds.frame_id[f]} box {int(bad[0] - preds.frame_offsets[f])}: "
                             "velocity is not a number; the Hungarian assignment (SciPy) refuses NaN costs",
                             field="velocity")
    n_nan = int(((box_cls >= 0) & ~np.isfinite(velocity).all(axis=1)).sum()) if preds.num_boxes else 0
    if n_nan:
        run.notes.append(
            f"{n_nan} box(es) of tracking classes have no velocity (NaN): as in the official tracker, their projected "
            "centre is NaN, and a NaN track position wins every detection's argmin without matching it")
    out_rows: list[np.ndarray] = []
    out_ids: list[np.ndarray] = []
    counts = np.zeros(preds.num_frames, dtype=np.int64)
    all_other: list[str] = []
    order = scene_frame_order(scene, ts)
    frame_out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for rows in order:
        state, last_id = _State.empty(), 0
        last_t = float(ts[rows[0]]) * 1e-6
        for f in rows.tolist():
            t = float(ts[f]) * 1e-6
            lag = t - last_t
            last_t = t
            lo, hi = int(preds.frame_offsets[f]), int(preds.frame_offsets[f + 1])
            if hi == lo:
                state = _State.empty()
                continue
            sel = lo + np.flatnonzero(box_cls[lo:hi] >= 0)
            if not len(sel):
                all_other.append(str(preds.frame_id[f]))
                state = _State.empty()
                continue
            lab = box_cls[sel]
            ct = center[sel, :2].astype(np.float64)
            trk = velocity[sel, :2].astype(np.float64) * -1 * lag
            state, rows_k, ids_k, last_id = _step(state, ct, trk, lab, gate_of_cls[lab], hungarian, int(max_age), last_id)
            frame_out[f] = (sel[rows_k], ids_k)
        run.tracks += last_id
    for f in range(preds.num_frames):
        r, i = frame_out.get(f, (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)))
        out_rows.append(r)
        out_ids.append(i)
        counts[f] = len(r)
    rows_all = np.concatenate(out_rows).astype(np.int64) if out_rows else np.zeros(0, dtype=np.int64)
    ids_all = np.concatenate(out_ids) if out_ids else np.zeros(0, dtype=np.int64)
    boxes = {k: v[rows_all] for k, v in preds.boxes.items()}
    boxes["track_id"] = ids_all.astype(str) if len(ids_all) else np.zeros(0, dtype="<U1")
    run.scenes += len(order)
    run.frames += preds.num_frames
    if all_other:
        run.notes.append(
            f"{len(all_other)} sample(s) (first {all_other[0]}) hold detections of non-tracking classes only: the official "
            "tracker crashes there (results[0] of an empty list); fpeval treats them as empty frames (every track dropped)")
    extra = dict(preds.meta.extra) if isinstance(preds.meta.extra, dict) else {}
    extra["tracking"] = {"tracker": "nuscenes", "hungarian": bool(hungarian), "max_age": int(max_age)}
    out = replace(preds, boxes=boxes, frame_offsets=offsets_from_counts(counts))
    return out.with_meta(extra=extra)
