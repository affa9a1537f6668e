"""Run the official Waymo detection metrics op (1.6.7) on two Objects .bin files.

Usage (oracle venv python): waymo_objects_runner.py GT.bin PRED.bin GENERATORS OUT.json

The files are parsed with the official ``metrics_pb2.Objects``; the op gets the community GT
rule (0-point GT dropped; difficulty = detection_difficulty_level if set, else LEVEL_2 when
num_lidar_points_in_box <= 5, else LEVEL_1), ``ground_truth_speed`` = metadata.speed_x / y
(0 when unset), frame ids numbered by first appearance (GT first), and a config with the comma
list GENERATORS as ``breakdown_generator_ids``. OUT.json: what waymo_runner.py writes for a case.
"""

import json
import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
from waymo_open_dataset.protos import metrics_pb2  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from waymo_runner import run_case  # noqa: E402


def read(path):
    objs = metrics_pb2.Objects()
    with open(path, "rb") as fh:
        objs.ParseFromString(fh.read())
    return objs.objects


def main():
    gt_path, pred_path, gens, out = sys.argv[1:5]
    frames = {}

    def fid(o):
        return frames.setdefault((o.context_name, o.frame_timestamp_micros), len(frames))

    def box(o):
        b = o.object.box
        return [b.center_x, b.center_y, b.center_z, b.length, b.width, b.height, b.heading]

    gts = [o for o in read(gt_path) if o.object.type != 0]
    g_fid = [fid(o) for o in gts]
    keep = [o.object.num_lidar_points_in_box > 0 for o in gts]
    level = [o.object.detection_difficulty_level or (2 if o.object.num_lidar_points_in_box <= 5 else 1) for o in gts]
    speed = [[o.object.metadata.speed_x, o.object.metadata.speed_y]
             if o.object.metadata.HasField("speed_x") and o.object.metadata.HasField("speed_y") else [0.0, 0.0] for o in gts]
    preds = [o for o in read(pred_path) if o.object.type != 0]
    p_fid = [fid(o) for o in preds]
    k = np.array(keep, dtype=bool)
    arrays = {
        "c0__gt_bbox": np.array([box(o) for o in gts], dtype=np.float32).reshape(-1, 7)[k],
        "c0__gt_type": np.array([o.object.type for o in gts], dtype=np.uint8)[k],
        "c0__gt_frame_id": np.array(g_fid, dtype=np.int64)[k],
        "c0__gt_difficulty": np.array(level, dtype=np.uint8)[k],
        "c0__gt_speed": np.array(speed, dtype=np.float32).reshape(-1, 2)[k],
        "c0__pred_bbox": np.array([box(o) for o in preds], dtype=np.float32).reshape(-1, 7),
        "c0__pred_type": np.array([o.object.type for o in preds], dtype=np.uint8),
        "c0__pred_frame_id": np.array(p_fid, dtype=np.int64),
        "c0__pred_score": np.array([o.score for o in preds], dtype=np.float32),
        "c0__pred_overlap_nlz": np.array([o.overlap_with_nlz for o in preds], dtype=bool),
        "c0__generators": np.array(gens),
    }
    with open(out, "w") as fh:
        json.dump([run_case(arrays, "c0")], fh)


if __name__ == "__main__":
    main()
