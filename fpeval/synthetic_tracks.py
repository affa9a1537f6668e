"""Synthetic Waymo-like segments with moving objects: tracked ground truth and detections.

For the tracking tests, benches and examples. Per segment the ego vehicle drives a gentle curve
(``ego_pose`` per frame); objects move at constant velocity in the global frame, are born and
die within the segment, and carry a GT ``track_id`` (``"{segment}-{k}"``). Detections are the
visible objects with jitter (centre, velocity in the vehicle frame), misses and false positives;
their values are float32 numbers, as a model's output is. ``tracked_predictions`` gives the
detections track ids with deliberate identity switches, fragments and false tracks (to exercise
the tracking metric without running a tracker).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fpeval.dataset import Dataset, Meta, make_dataset
from fpeval.protocol_data import waymo_class_names

WAYMO_CLASS_NAMES = waymo_class_names()
_SHAPES = {0: ((4.6, 2.0, 1.7), 8.0), 1: ((0.9, 0.8, 1.75), 1.4), 3: ((1.8, 0.75, 1.7), 4.0)}  # mean size, speed


@dataclass(frozen=True)
class SegmentSpec:
    """How a synthetic tracking split looks (objects alive per frame on average)."""

    segments: int = 2
    frames: int = 20
    objects: int = 12
    extent: float = 40.0
    detect_rate: float = 0.9
    center_noise: float = 0.08
    velocity_noise: float = 0.3
    false_positives: float = 2.0
    zero_point_rate: float = 0.05
    seed: int = 0


def _f32(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=np.float32).astype(np.float64)


def synthetic_segments(spec: SegmentSpec) -> tuple[Dataset, Dataset]:
    """(ground truth, detections) of ``spec.segments`` segments of ``spec.frames`` frames at 10 Hz.

    Both share the frame table (frame id, context name, timestamp, ego pose); boxes are in the
    vehicle frame. Detections have no ``track_id`` (run a tracker, or see
    :func:`tracked_predictions`).
    """
    rng = np.random.default_rng(spec.seed)
    frame_cols: dict[str, list] = {"frame_id": [], "timestamp_us": [], "context_name": [], "ego_pose": []}
    gt: dict[str, list] = {k: [] for k in ("frame", "center", "size", "yaw", "velocity", "label", "num_points", "track_id")}
    det: dict[str, list] = {k: [] for k in ("frame", "center", "size", "yaw", "velocity", "label", "score")}
    classes = np.array(list(_SHAPES))
    f_row = 0
    for s in range(spec.segments):
        ctx = f"synthetic-track-{spec.seed:04d}-{s:04d}"
        t0 = 1_600_000_000_000_000 + s * 10_000_000_000 + int(rng.integers(0, 1000))
        n_obj = max(1, int(spec.objects * 1.5))
        label = rng.choice(classes, size=n_obj, p=[0.6, 0.3, 0.1])
        size = np.array([_SHAPES[c][0] for c in label]) * np.exp(rng.normal(0, 0.08, (n_obj, 3)))
        speed = np.array([_SHAPES[c][1] for c in label]) * rng.uniform(0.0, 1.2, n_obj)
        heading = rng.uniform(-np.pi, np.pi, n_obj)
        vel = np.column_stack([np.cos(heading), np.sin(heading)]) * speed[:, None]
        start = rng.uniform(-spec.extent, spec.extent, (n_obj, 2))
        birth = rng.integers(-spec.frames // 2, spec.frames, n_obj)
        life = rng.integers(3, max(4, spec.frames + 1), n_obj)
        z = 0.9 + rng.normal(0, 0.1, n_obj)
        ego_speed, ego_turn = rng.uniform(0, 10), rng.normal(0, 0.05)
        for f in range(spec.frames):
            ts = t0 + f * 100_000 + int(rng.integers(-200, 200))
            t = f * 0.1
            yaw_e = ego_turn * t
            pose = np.eye(4)
            pose[:2, :2] = [[np.cos(yaw_e), -np.sin(yaw_e)], [np.sin(yaw_e), np.cos(yaw_e)]]
            pose[:3, 3] = [ego_speed * t, 0.3 * ego_speed * t * ego_turn, 0.0]
            frame_cols["frame_id"].append(f"{ctx}_{ts}")
            frame_cols["timestamp_us"].append(ts)
            frame_cols["context_name"].append(ctx)
            frame_cols["ego_pose"].append(pose)
            alive = np.flatnonzero((birth <= f) & (f < birth + life))
            rot = pose[:3, :3]
            for k in alive.tolist():
                g = np.array([*(start[k] + vel[k] * t), z[k]])
                local = rot.T @ (g - pose[:3, 3])
                v_local = (rot.T @ np.array([*vel[k], 0.0]))[:2]
                yaw = heading[k] - yaw_e
                pts = 0 if rng.random() < spec.zero_point_rate else int(rng.poisson(400 / max(np.hypot(*local[:2]), 3.0)))
                gt["frame"].append(f_row)
                gt["center"].append(local)
                gt["size"].append(size[k])
                gt["yaw"].append(yaw)
                gt["velocity"].append(v_local)
                gt["label"].append(label[k])
                gt["num_points"].append(pts)
                gt["track_id"].append(f"{ctx}-{k}")
                if rng.random() < spec.detect_rate:
                    det["frame"].append(f_row)
                    det["center"].append(local + rng.normal(0, spec.center_noise, 3) * [1, 1, 0.3])
                    det["size"].append(size[k] * np.exp(rng.normal(0, 0.03, 3)))
                    det["yaw"].append(yaw + rng.normal(0, 0.03))
                    det["velocity"].append(v_local + rng.normal(0, spec.velocity_noise, 2))
                    det["label"].append(label[k])
                    det["score"].append(np.clip(rng.normal(0.8, 0.12), 0.05, 1.0))
            for _ in range(int(rng.poisson(spec.false_positives))):
                c = int(rng.choice(classes))
                det["frame"].append(f_row)
                det["center"].append([*rng.uniform(-spec.extent, spec.extent, 2), 0.9])
                det["size"].append(np.array(_SHAPES[c][0]))
                det["yaw"].append(rng.uniform(-np.pi, np.pi))
                det["velocity"].append(rng.normal(0, 1.0, 2))
                det["label"].append(c)
                det["score"].append(rng.uniform(0.05, 0.9))
            f_row += 1
    frames = {"frame_id": np.array(frame_cols["frame_id"]), "timestamp_us": np.array(frame_cols["timestamp_us"], dtype=np.int64),
              "context_name": np.array(frame_cols["context_name"]), "ego_pose": np.array(frame_cols["ego_pose"])}

    def table(cols: dict[str, list], with_ids: bool) -> dict[str, np.ndarray]:
        n = len(cols["frame"])
        out = {
            "center": _f32(np.reshape(cols["center"], (n, 3))), "size": _f32(np.reshape(cols["size"], (n, 3))),
            "yaw": _f32(np.reshape(cols["yaw"], n)), "velocity": _f32(np.reshape(cols["velocity"], (n, 2))),
            "label": np.asarray(cols["label"], dtype=np.int16).reshape(n),
        }
        if with_ids:
            out["num_points"] = np.asarray(cols["num_points"], dtype=np.int32).reshape(n)
            out["track_id"] = np.array(cols["track_id"]) if n else np.zeros(0, dtype="<U1")
        else:
            out["score"] = _f32(np.round(np.reshape(cols["score"], n), 4))
        return out

    gt_meta = Meta(kind="gt", dataset="waymo", box_frame="ego", class_names=WAYMO_CLASS_NAMES,
                   source=f"fpeval.synthetic_tracks seed={spec.seed}")
    gt_ds = make_dataset(gt_meta, frames=frames, boxes=table(gt, True), box_frame=np.asarray(gt["frame"], dtype=np.int64))
    det_meta = Meta(kind="pred", dataset="waymo", box_frame="ego", class_names=WAYMO_CLASS_NAMES,
                    source=f"fpeval.synthetic_tracks detections seed={spec.seed}")
    det_ds = make_dataset(det_meta, frames=frames, boxes=table(det, False), box_frame=np.asarray(det["frame"], dtype=np.int64))
    return gt_ds, det_ds


def tracked_predictions(gt: Dataset, seed: int = 0, detect_rate: float = 0.85, switch_rate: float = 0.05,
                        fragment_rate: float = 0.05, false_tracks: float = 1.0, noise: float = 0.15) -> Dataset:
    """Predictions with track ids made from ``gt``: jittered boxes of detected GT, their id from
    the GT id through per-object switches (two objects swap ids from a frame on) and fragments
    (a fresh id from a frame on), plus short false tracks. Ids are str of ints per segment."""
    rng = np.random.default_rng(seed + 7_000_001)
    frame_of = gt.box_frame_index()
    ctx = gt.frames["context_name"]
    keep = rng.random(gt.num_boxes) < detect_rate
    rows = np.flatnonzero(keep)
    ids = np.empty(len(rows), dtype=object)
    mapping: dict[tuple[str, str], int] = {}
    next_id: dict[str, int] = {}
    for i, r in enumerate(rows.tolist()):
        c = str(ctx[frame_of[r]])
        key = (c, str(gt.boxes["track_id"][r]))
        if key not in mapping or rng.random() < fragment_rate:
            next_id[c] = next_id.get(c, 0) + 1
            mapping[key] = next_id[c]
        if rng.random() < switch_rate:  # swap with another object's id in the same segment
            others = [k for k in mapping if k[0] == c and k != key]
            if others:
                o = others[int(rng.integers(len(others)))]
                mapping[key], mapping[o] = mapping[o], mapping[key]
        ids[i] = mapping[key]
    # Within a frame an id must be unique (the op drops the later duplicates): fix collisions.
    seen: set[tuple[int, int]] = set()
    for i, r in enumerate(rows.tolist()):
        f = int(frame_of[r])
        if (f, ids[i]) in seen:
            c = str(ctx[f])
            next_id[c] = next_id.get(c, 0) + 1
            ids[i] = next_id[c]
        seen.add((f, ids[i]))
    m = len(rows)
    center = gt.center[rows] + rng.normal(0, noise, (m, 3)) * [1, 1, 0.3]
    size = gt.size[rows] * np.exp(rng.normal(0, 0.04, (m, 3)))
    yaw = gt.yaw[rows] + rng.normal(0, 0.05, m)
    score = np.clip(rng.normal(0.7, 0.2, m), 0.01, 1.0)
    label = gt.label[rows]
    box_frame = frame_of[rows]
    # False tracks: a few consecutive frames of an unmatched box.
    extra_c, extra_s, extra_y, extra_l, extra_f, extra_i, extra_sc = [], [], [], [], [], [], []
    for f in range(gt.num_frames):
        for _ in range(int(rng.poisson(false_tracks / 3))):
            c = str(ctx[f])
            next_id[c] = next_id.get(c, 0) + 1
            p = np.array([*rng.uniform(-40, 40, 2), 0.9])
            lab = int(rng.choice([0, 1, 3]))
            for g in range(f, min(f + 3, gt.num_frames)):
                if str(ctx[g]) != c:
                    break
                extra_c.append(p)
                extra_s.append(_SHAPES[lab][0])
                extra_y.append(0.3)
                extra_l.append(lab)
                extra_f.append(g)
                extra_i.append(next_id[c])
                extra_sc.append(rng.uniform(0.05, 0.6))
    k = len(extra_f)
    boxes = {
        "center": _f32(np.concatenate([center, np.reshape(extra_c, (k, 3))])),
        "size": _f32(np.concatenate([size, np.reshape(extra_s, (k, 3))])),
        "yaw": _f32(np.concatenate([yaw, np.reshape(extra_y, k)])),
        "label": np.concatenate([label, np.asarray(extra_l, dtype=np.int16)]),
        "score": _f32(np.round(np.concatenate([score, np.reshape(extra_sc, k)]), 4)),
        "track_id": np.array([str(v) for v in [*ids.tolist(), *extra_i]]) if m + k else np.zeros(0, dtype="<U1"),
    }
    frames = np.concatenate([box_frame, np.asarray(extra_f, dtype=np.int64)])
    order = rng.permutation(len(frames))
    boxes = {key: v[order] for key, v in boxes.items()}
    meta = Meta(kind="pred", dataset="waymo", box_frame=gt.meta.box_frame, class_names=gt.meta.class_names,
                source=f"fpeval.synthetic_tracks tracks seed={seed}")
    frame_table = {key: gt.frames[key] for key in ("frame_id", "timestamp_us", "context_name", "ego_pose")}
    return make_dataset(meta, frames=frame_table, boxes=boxes, box_frame=frames[order])
