"""Generated detections for the tracker tests: datasets and the same data as pub_test.py inputs.

Each scene has objects moving at constant velocity, detected with noise, missed now and then,
with clutter, objects of non-tracking classes, near-gate distances, equal costs (ties), empty
frames and frames of non-tracking classes only; timestamps ~0.5 s apart with jitter.
"""

from __future__ import annotations

import numpy as np

from fpeval.dataset import Meta, make_dataset
from fpeval.protocol_data import nuscenes_detection

CLASSES = tuple(nuscenes_detection()["class_names"])


def scenes(seed: int, n_scenes: int = 3, n_frames: int = 12, n_objects: int = 8, ties: bool = False,
           empty_frames: bool = True):
    """A predictions Dataset (global frame, scene_name + timestamp_us per frame)."""
    rng = np.random.default_rng(seed)
    frame_ids, scene_names, stamps = [], [], []
    rows: list[dict] = []
    counts = []
    for s in range(n_scenes):
        t0 = 1_533_000_000_000_000 + s * 10**9
        k = rng.integers(0, len(CLASSES), n_objects)
        pos = rng.uniform(-40, 40, (n_objects, 2)) + 600.0
        vel = rng.normal(0, 4, (n_objects, 2)) * (k[:, None] < 4)  # vehicles move faster
        vel[k == 5] = rng.normal(0, 1, (int((k == 5).sum()), 2))
        if ties:
            pos = np.round(pos)
            vel = np.round(vel)
        t = t0
        for f in range(n_frames):
            t += 500_000 + (0 if ties else int(rng.integers(-20_000, 20_000)))
            frame_ids.append(f"s{s}f{f:03d}")
            scene_names.append(f"scene-{s:04d}")
            stamps.append(t)
            n = 0
            mode = rng.random()
            if empty_frames and f > 2 and mode < 0.06:
                counts.append(0)
                continue
            if empty_frames and f > 2 and mode < 0.1:  # only non-tracking classes
                for _ in range(2):
                    rows.append({"c": pos[0] + rng.normal(0, 1, 2), "v": [0.0, 0.0], "l": CLASSES.index("barrier"),
                                 "s": float(rng.random())})
                counts.append(2)
                continue
            dt = 0.5
            pos = pos + vel * dt
            for o in range(n_objects):
                if rng.random() < 0.15:
                    continue  # missed
                noise = 0.0 if ties else rng.normal(0, 0.3, 2)
                vnoise = 0.0 if ties else rng.normal(0, 0.3, 2)
                rows.append({"c": pos[o] + noise, "v": vel[o] + vnoise, "l": int(k[o]), "s": float(rng.random())})
                n += 1
                if rng.random() < 0.1:  # a duplicate detection nearby
                    rows.append({"c": pos[o] + (0.5 if ties else rng.normal(0, 0.8, 2)), "v": vel[o], "l": int(k[o]),
                                 "s": float(rng.random())})
                    n += 1
            for _ in range(int(rng.integers(0, 3))):  # clutter
                rows.append({"c": pos.mean(0) + rng.normal(0, 20, 2), "v": rng.normal(0, 2, 2),
                             "l": int(rng.integers(0, len(CLASSES))), "s": float(rng.random())})
                n += 1
            counts.append(n)
    n = len(rows)
    center = np.zeros((n, 3))
    center[:, :2] = [r["c"] for r in rows] if n else np.zeros((0, 2))
    center[:, 2] = 1.0
    size = np.tile([4.5, 1.9, 1.6], (n, 1))
    yaw = rng.uniform(-np.pi, np.pi, n)
    meta = Meta(kind="pred", dataset="nuscenes", box_frame="global", class_names=CLASSES)
    frames = {"frame_id": np.array(frame_ids), "scene_name": np.array(scene_names),
              "timestamp_us": np.array(stamps, dtype=np.int64)}
    boxes = {"center": center, "size": size, "yaw": yaw,
             "velocity": np.array([r["v"] for r in rows], dtype=np.float64).reshape(n, 2),
             "label": np.array([r["l"] for r in rows], dtype=np.int16), "score": np.array([r["s"] for r in rows])}
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    ds = make_dataset(meta, frames, boxes, frame_offsets=offsets)
    return ds


def pub_test_inputs(ds, shuffle_scenes: int | None = None) -> tuple[list[dict], dict[str, list[dict]]]:
    """frames_meta.json's frames (sample-table order: scene by scene, in time) and the results
    dict of detection boxes, from a predictions Dataset."""
    order = np.lexsort((ds.frames["timestamp_us"], ds.frames["scene_name"]))
    frames = []
    prev_scene = None
    for f in order.tolist():
        sc = str(ds.frames["scene_name"][f])
        frames.append({"token": str(ds.frame_id[f]), "timestamp": int(ds.frames["timestamp_us"][f]) * 1e-6,
                       "first": sc != prev_scene})
        prev_scene = sc
    b = ds.boxes
    results = {}
    for f, tok in enumerate(ds.frame_id.tolist()):
        lo, hi = int(ds.frame_offsets[f]), int(ds.frame_offsets[f + 1])
        results[tok] = [{"sample_token": tok, "translation": b["center"][i].tolist(), "size": b["size"][i].tolist(),
                         "rotation": [1.0, 0.0, 0.0, 0.0], "velocity": b["velocity"][i].tolist(),
                         "detection_name": CLASSES[int(b["label"][i])], "detection_score": float(b["score"][i]),
                         "_row": i}
                        for i in range(lo, hi)]
    return frames, results
