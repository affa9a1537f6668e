"""Oracle runner: the OFFICIAL waymo_open_dataset protos (and TensorFlow's TFRecord writer).

Runs in the waymo oracle venv (never imported by fpeval or its tests). Modes:

  descriptors OUT.json
      {message: {field: [number, type, label]}} of the official descriptors fpeval mirrors.
  write OUT_DIR SEED
      Official writers on generated data: gt.bin and pred.bin (metrics_pb2.Objects; and
      *_known.bin without the TYPE_UNKNOWN objects), two
      .tfrecord segments of dataset_pb2.Frame (laser_labels plus camera images, range images,
      camera labels and no-label zones fpeval must skip), and expected.npz / expected_tf.npz
      holding every value written, in file order.
  parse OUT.json BIN...
      Parse Objects files with the official metrics_pb2.Objects; dump every object's fields
      (only those present) as JSON (floats keep their exact value through repr).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
from waymo_open_dataset import dataset_pb2, label_pb2  # noqa: E402
from waymo_open_dataset.protos import metrics_pb2  # noqa: E402

MIRRORED = {
    "Label": label_pb2.Label.DESCRIPTOR,
    "Label.Box": label_pb2.Label.Box.DESCRIPTOR,
    "Label.Metadata": label_pb2.Label.Metadata.DESCRIPTOR,
    "Object": metrics_pb2.Object.DESCRIPTOR,
    "Objects": metrics_pb2.Objects.DESCRIPTOR,
    "Transform": dataset_pb2.Transform.DESCRIPTOR,
    "LaserCalibration": dataset_pb2.LaserCalibration.DESCRIPTOR,
    "Context": dataset_pb2.Context.DESCRIPTOR,
    "Context.Stats": dataset_pb2.Context.Stats.DESCRIPTOR,
    "Frame": dataset_pb2.Frame.DESCRIPTOR,
}
TYPE_NAMES = {1: "double", 2: "float", 3: "int64", 5: "int32", 8: "bool", 9: "string", 11: "message", 12: "bytes", 14: "enum"}
LABEL_NAMES = {1: "optional", 2: "required", 3: "repeated"}



def rigid_from(v: np.ndarray) -> np.ndarray:
    """A rigid 4x4 transform (row major, 16 values) made from 16 random numbers ``v``: a
    rotation about z by ``v[0]`` rad and the translation ``100 * v[[3, 7, 11]]`` m (a real pose;
    the random draws are the same as before, so the other values written do not change)."""
    c, s = np.cos(v[0]), np.sin(v[0])
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = 100 * np.asarray(v)[[3, 7, 11]]
    return m.ravel()

def descriptors(out: str) -> None:
    doc = {
        name: {f.name: [f.number, TYPE_NAMES.get(f.type, str(f.type)), LABEL_NAMES[f.label]] for f in d.fields}
        for name, d in MIRRORED.items()
    }
    Path(out).write_text(json.dumps(doc, indent=1, sort_keys=True))


def _labels(rng: np.random.Generator, n: int, gt: bool) -> dict[str, np.ndarray]:
    v = {
        "box": np.column_stack([rng.uniform(-80, 80, n), rng.uniform(-80, 80, n), rng.uniform(-2, 3, n),
                                rng.uniform(0.3, 12, n), rng.uniform(0.3, 4, n), rng.uniform(0.5, 4, n),
                                rng.uniform(-np.pi, np.pi, n)]),
        "type": rng.choice([0, 1, 2, 3, 4], size=n, p=[0.05, 0.5, 0.25, 0.1, 0.1]),
        "id": np.array([f"obj-{rng.integers(1 << 40):x}" for _ in range(n)]),
        "has_speed": rng.random(n) < 0.7,
        "speed": rng.normal(0, 5, (n, 2)),
    }
    if gt:
        v["difficulty"] = rng.choice([0, 1, 2], size=n, p=[0.6, 0.1, 0.3])
        v["num_points"] = rng.choice([0, 1, 3, 5, 6, 40, 1000, 20000], size=n)
    else:
        v["score"] = rng.random(n)
        v["overlap_nlz"] = rng.random(n) < 0.1
    return v


def _fill_label(lab, v: dict[str, np.ndarray], i: int, gt: bool) -> None:
    b = v["box"][i]
    lab.box.center_x, lab.box.center_y, lab.box.center_z = float(b[0]), float(b[1]), float(b[2])
    lab.box.length, lab.box.width, lab.box.height = float(b[3]), float(b[4]), float(b[5])
    lab.box.heading = float(b[6])
    lab.type = int(v["type"][i])
    lab.id = str(v["id"][i])
    if v["has_speed"][i]:
        lab.metadata.speed_x, lab.metadata.speed_y = float(v["speed"][i, 0]), float(v["speed"][i, 1])
    if gt:
        if v["difficulty"][i]:
            lab.detection_difficulty_level = int(v["difficulty"][i])
        lab.num_lidar_points_in_box = int(v["num_points"][i])


def write(out_dir: str, seed: str) -> None:
    import tensorflow as tf

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(int(seed))
    expected: dict[str, np.ndarray] = {}
    for kind, gt in (("gt", True), ("pred", False)):
        n = 600
        v = _labels(rng, n, gt)
        contexts = np.array([f"segment-{k:04d}_with_camera_labels" for k in rng.integers(0, 3, n)])
        stamps = 1_550_000_000_000_000 + rng.integers(0, 5, n) * 100_000
        if gt:  # ground truth comes frame by frame
            order = np.lexsort((stamps, contexts))
            contexts, stamps = contexts[order], stamps[order]
        objs = metrics_pb2.Objects()
        for i in range(n):
            o = objs.objects.add()
            _fill_label(o.object, v, i, gt)
            if not gt:
                o.score = float(v["score"][i])
                if v["overlap_nlz"][i]:
                    o.overlap_with_nlz = True
            o.context_name = str(contexts[i])
            o.frame_timestamp_micros = int(stamps[i])
        (out / f"{kind}.bin").write_bytes(objs.SerializeToString())
        known = metrics_pb2.Objects()  # the same without TYPE_UNKNOWN (which fpeval drops)
        known.objects.extend([o for o in objs.objects if o.object.type != 0])
        (out / f"{kind}_known.bin").write_bytes(known.SerializeToString())
        for k, a in v.items():
            expected[f"{kind}_{k}"] = a
        expected[f"{kind}_context"] = contexts
        expected[f"{kind}_timestamp"] = stamps
        if not gt:  # what a float32 field holds
            expected["pred_score_f32"] = v["score"].astype(np.float32).astype(np.float64)
    np.savez(out / "expected.npz", **expected)

    tf_expected: dict[str, list] = {k: [] for k in ("frame_context", "frame_timestamp", "frame_pose", "frame_top_extrinsic", "frame_labels",
                                                    "frame_time_of_day", "frame_location", "frame_weather")}
    labels_all: list[dict[str, np.ndarray]] = []
    for seg in range(2):
        name = f"segment-{1000 + seg}_0000_with_camera_labels"
        path = out / f"seg{seg}.tfrecord"
        with tf.io.TFRecordWriter(str(path)) as writer:
            for k in range(3):
                f = dataset_pb2.Frame()
                f.context.name = name
                cam = f.context.camera_calibrations.add()
                cam.name = 1
                cam.intrinsic.extend(rng.random(9).tolist())
                top = f.context.laser_calibrations.add()
                top.name = dataset_pb2.LaserName.TOP
                ext = rigid_from(rng.normal(size=16))
                top.extrinsic.transform.extend(ext.tolist())
                side = f.context.laser_calibrations.add()
                side.name = dataset_pb2.LaserName.FRONT
                side.extrinsic.transform.extend(rng.normal(size=16).tolist())
                f.timestamp_micros = 1_560_000_000_000_000 + seg * 10_000_000 + k * 100_000
                stats = ("", "", "") if k == 2 else (["Day", "Dawn/Dusk"][k], f"location_{seg}", ["sunny", "rain"][seg])
                if k != 2:  # the last frame of a segment has no stats
                    f.context.stats.time_of_day, f.context.stats.location, f.context.stats.weather = stats
                    count = f.context.stats.laser_object_counts.add()  # not read by fpeval
                    count.type, count.count = 1, 7
                pose = rigid_from(rng.normal(size=16))
                f.pose.transform.extend(pose.tolist())
                img = f.images.add()
                img.name = dataset_pb2.CameraName.FRONT
                img.image = b"\xff\xd8\xff\xe0" + rng.bytes(150_000)  # a "JPEG": must be skipped
                img.pose.transform.extend(rng.normal(size=16).tolist())
                laser = f.lasers.add()
                laser.name = dataset_pb2.LaserName.TOP
                laser.ri_return1.range_image_compressed = rng.bytes(200_000)
                laser.ri_return2.range_image_compressed = rng.bytes(100_000)
                n = int(rng.integers(0, 40)) if k != 1 else 0  # one frame without labels
                v = _labels(rng, n, True)
                for i in range(n):
                    _fill_label(f.laser_labels.add(), v, i, True)
                cl = f.camera_labels.add()
                cl.name = 1
                cl.labels.add().box.center_x = 5.0
                nlz = f.no_label_zones.add()
                nlz.x.extend([0.0, 1.0, 1.0])
                nlz.y.extend([0.0, 0.0, 1.0])
                writer.write(f.SerializeToString())
                tf_expected["frame_context"].append(name)
                tf_expected["frame_timestamp"].append(f.timestamp_micros)
                tf_expected["frame_pose"].append(pose.reshape(4, 4))
                tf_expected["frame_top_extrinsic"].append(ext.reshape(4, 4))
                tf_expected["frame_labels"].append(n)
                for key, value in zip(("frame_time_of_day", "frame_location", "frame_weather"), stats, strict=True):
                    tf_expected[key].append(value)
                labels_all.append(v)
    keys = labels_all[0].keys()
    flat = {f"label_{k}": np.concatenate([v[k] for v in labels_all]) for k in keys}
    flat["label_box"] = flat["label_box"].reshape(-1, 7)
    flat["label_speed"] = flat["label_speed"].reshape(-1, 2)
    np.savez(out / "expected_tf.npz", **{k: np.asarray(v) for k, v in tf_expected.items()}, **flat)


def parse(out: str, *bins: str) -> None:
    rows = []
    for path in bins:
        objs = metrics_pb2.Objects()
        objs.ParseFromString(Path(path).read_bytes())
        for o in objs.objects:
            lab = o.object
            row = {
                "fields": sorted(
                    [f"object.{f.name}" for f, _ in lab.ListFields()]
                    + [f"object.box.{f.name}" for f, _ in lab.box.ListFields()]
                    + [f"object.metadata.{f.name}" for f, _ in lab.metadata.ListFields()]
                    + [f.name for f, _ in o.ListFields() if f.name != "object"]
                ),
                "box": [lab.box.center_x, lab.box.center_y, lab.box.center_z, lab.box.length, lab.box.width, lab.box.height, lab.box.heading],
                "type": lab.type, "id": lab.id, "score": o.score, "overlap_with_nlz": o.overlap_with_nlz,
                "context_name": o.context_name, "frame_timestamp_micros": o.frame_timestamp_micros,
                "detection_difficulty_level": lab.detection_difficulty_level,
                "num_lidar_points_in_box": lab.num_lidar_points_in_box,
                "speed": [lab.metadata.speed_x, lab.metadata.speed_y],
            }
            rows.append(row)
    Path(out).write_text(json.dumps(rows))


if __name__ == "__main__":
    mode, *args = sys.argv[1:]
    {"descriptors": descriptors, "write": write, "parse": parse}[mode](*args)
