"""Generated Waymo v2 component files (official column names and arrow types) for the tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def rigid_from(v: np.ndarray) -> np.ndarray:
    """A rigid 4x4 transform (row major, 16 values) made from 16 random numbers ``v``: a
    rotation about z by ``v[0]`` rad and the translation ``100 * v[[3, 7, 11]]`` m (a real pose;
    the random draws are the same as before, so the other values written do not change)."""
    c, s = np.cos(v[0]), np.sin(v[0])
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = 100 * np.asarray(v)[[3, 7, 11]]
    return m.ravel()

def write_v2_folder(root: Path, seed: int = 0, segments: int = 2, frames: int = 3, with_pose: bool = True,
                    with_stats: bool = False) -> dict[str, np.ndarray]:
    """Write ``root/lidar_box/*.parquet`` (+ ``vehicle_pose``, + ``stats`` whose rows skip each
    segment's last frame); return the values written, in order (``time_of_day``... per frame,
    '' for the skipped)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rng = np.random.default_rng(seed)
    (root / "lidar_box").mkdir(parents=True, exist_ok=True)
    if with_pose:
        (root / "vehicle_pose").mkdir(parents=True, exist_ok=True)
    out: dict[str, list] = {k: [] for k in ("segment", "timestamp", "id", "box", "type", "num_points", "difficulty", "speed",
                                            "frame_segment", "frame_timestamp", "pose", "time_of_day", "location", "weather")}
    if with_stats:
        (root / "stats").mkdir(parents=True, exist_ok=True)
    b = "[LiDARBoxComponent]"
    for s in range(segments):
        name = f"{1000 + s * 7}_{s:03d}_seg"
        stamps = 1_570_000_000_000_000 + s * 10_000_000 + np.arange(frames) * 100_000
        counts = rng.integers(0, 12, frames)
        counts[min(1, frames - 1)] = 0  # a frame without boxes: only vehicle_pose knows it
        n = int(counts.sum())
        ts = np.repeat(stamps, counts)
        box = np.column_stack([rng.uniform(-70, 70, (n, 2)), rng.uniform(-1, 2, n), rng.uniform(0.4, 10, (n, 3)), rng.uniform(-np.pi, np.pi, n)])
        typ = rng.choice([0, 1, 2, 3, 4], n, p=[0.05, 0.5, 0.25, 0.1, 0.1]).astype(np.int8)
        pts = rng.choice([0, 3, 5, 6, 100], n).astype(np.int64)
        diff = rng.choice([0, 2], n).astype(np.int8)
        speed = rng.normal(0, 3, (n, 2))
        ids = [f"{name}-obj{i}" for i in range(n)]
        table = pa.table({
            "key.segment_context_name": pa.array([name] * n, pa.string()),
            "key.frame_timestamp_micros": pa.array(ts, pa.int64()),
            "key.laser_object_id": pa.array(ids, pa.string()),
            f"{b}.box.center.x": box[:, 0], f"{b}.box.center.y": box[:, 1], f"{b}.box.center.z": box[:, 2],
            f"{b}.box.size.x": box[:, 3], f"{b}.box.size.y": box[:, 4], f"{b}.box.size.z": box[:, 5],
            f"{b}.box.heading": box[:, 6],
            f"{b}.type": pa.array(typ, pa.int8()),
            f"{b}.num_lidar_points_in_box": pa.array(pts, pa.int64()),
            f"{b}.num_top_lidar_points_in_box": pa.array(pts, pa.int64()),
            f"{b}.speed.x": speed[:, 0], f"{b}.speed.y": speed[:, 1], f"{b}.speed.z": np.zeros(n),
            f"{b}.acceleration.x": np.zeros(n), f"{b}.acceleration.y": np.zeros(n), f"{b}.acceleration.z": np.zeros(n),
            f"{b}.difficulty_level.detection": pa.array(diff, pa.int8()),
            f"{b}.difficulty_level.tracking": pa.array(diff, pa.int8()),
        })
        pq.write_table(table, root / "lidar_box" / f"{name}.parquet")
        poses = np.array([rigid_from(v) for v in rng.normal(size=(frames, 16))])
        if with_pose:
            ptable = pa.table({
                "key.segment_context_name": pa.array([name] * frames, pa.string()),
                "key.frame_timestamp_micros": pa.array(stamps, pa.int64()),
                "[VehiclePoseComponent].world_from_vehicle.transform": pa.array(list(poses), pa.list_(pa.float64(), 16)),
            })
            pq.write_table(ptable, root / "vehicle_pose" / f"{name}.parquet")
        if with_stats:
            tod = rng.choice(["Day", "Dawn/Dusk", "Night"], frames - 1).tolist()
            loc = [f"location_{s}"] * (frames - 1)
            wea = rng.choice(["sunny", "rain"], frames - 1).tolist()
            stable = pa.table({
                "key.segment_context_name": pa.array([name] * (frames - 1), pa.string()),
                "key.frame_timestamp_micros": pa.array(stamps[::-1][1:][::-1], pa.int64()),
                "[StatsComponent].time_of_day": tod, "[StatsComponent].location": loc, "[StatsComponent].weather": wea,
            })
            pq.write_table(stable, root / "stats" / f"{name}.parquet")
            out["time_of_day"] += tod + [""]
            out["location"] += loc + [""]
            out["weather"] += wea + [""]
        out["segment"] += [name] * n
        out["timestamp"] += ts.tolist()
        out["id"] += ids
        out["box"].append(box)
        out["type"].append(typ)
        out["num_points"].append(pts)
        out["difficulty"].append(diff)
        out["speed"].append(speed)
        out["frame_segment"] += [name] * frames
        out["frame_timestamp"] += stamps.tolist()
        out["pose"].append(poses.reshape(-1, 4, 4))
    return {k: (np.concatenate(v) if v and isinstance(v[0], np.ndarray) else np.asarray(v)) for k, v in out.items()}
