"""Run the official Waymo tracking metrics op (package 1.6.7, TF2 eager) on batched cases.

Usage (oracle venv python): waymo_tracking_runner.py CASES.npz OUT.json

CASES.npz holds ``n_cases`` and, per case i, arrays ``c{i}__{name}``: pred_bbox (N, 7) float32,
pred_type uint8, pred_score float32, pred_frame_id int64, pred_sequence_id str,
pred_object_id int64, pred_overlap_nlz bool, gt_bbox (M, 7), gt_type, gt_frame_id,
gt_sequence_id, gt_object_id, gt_difficulty uint8, and ``c{i}__range`` (0/1): whether to add the
RANGE breakdown. The config is compute_tracking_metrics_main's (OBJECT_TYPE [+ RANGE], levels 1
and 2, Hungarian, IoU 0.7 / 0.5 / 0.5, 3D boxes, cutoffs i * 0.01 and 1.0). OUT.json: a list with,
per case, the breakdown names and the op's mota, motp, miss, mismatch, fp, score_cutoff per
breakdown, plus the op's wall and CPU time in seconds.
"""

import json
import os
import sys
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402
from google.protobuf import text_format  # noqa: E402
from waymo_open_dataset.metrics.ops import py_metrics_ops  # noqa: E402
from waymo_open_dataset.metrics.python import config_util_py  # noqa: E402
from waymo_open_dataset.protos import metrics_pb2  # noqa: E402


def build_config(with_range):
    config = metrics_pb2.Config()
    gens = ["OBJECT_TYPE"] + (["RANGE"] if with_range else [])
    text = "".join(f"breakdown_generator_ids: {g}\ndifficulties {{ levels: 1 levels: 2 }}\n" for g in gens)
    text += (
        "matcher_type: TYPE_HUNGARIAN\n"
        "iou_thresholds: 0.0\niou_thresholds: 0.7\niou_thresholds: 0.5\n"
        "iou_thresholds: 0.5\niou_thresholds: 0.5\nbox_type: TYPE_3D\n"
    )
    text_format.Merge(text, config)
    for x in range(0, 100):
        config.score_cutoffs.append(x * 0.01)
    config.score_cutoffs.append(1.0)
    return config


def run_case(arrays, prefix):
    def get(name):
        return arrays[f"{prefix}__{name}"]

    def t(name, dtype):
        return tf.convert_to_tensor(get(name).astype(dtype))

    config = build_config(bool(get("range")))
    t0 = time.perf_counter()
    c0 = time.process_time()
    out = py_metrics_ops.tracking_metrics(
        prediction_bbox=tf.convert_to_tensor(get("pred_bbox").astype(np.float32).reshape(-1, 7)),
        prediction_type=t("pred_type", np.uint8),
        prediction_score=t("pred_score", np.float32),
        prediction_frame_id=t("pred_frame_id", np.int64),
        prediction_sequence_id=tf.convert_to_tensor(get("pred_sequence_id").astype(str).astype(object), dtype=tf.string),
        prediction_object_id=t("pred_object_id", np.int64),
        prediction_overlap_nlz=t("pred_overlap_nlz", bool),
        ground_truth_bbox=tf.convert_to_tensor(get("gt_bbox").astype(np.float32).reshape(-1, 7)),
        ground_truth_type=t("gt_type", np.uint8),
        ground_truth_frame_id=t("gt_frame_id", np.int64),
        ground_truth_sequence_id=tf.convert_to_tensor(get("gt_sequence_id").astype(str).astype(object), dtype=tf.string),
        ground_truth_object_id=t("gt_object_id", np.int64),
        ground_truth_difficulty=t("gt_difficulty", np.uint8),
        config=config.SerializeToString(),
    )
    seconds = time.perf_counter() - t0
    cpu_seconds = time.process_time() - c0  # all threads of the op
    mota, motp, miss, mismatch, fp, cutoff, _bd = [np.asarray(x) for x in out]
    return {
        "names": config_util_py.get_breakdown_names_from_config(config),
        "mota": mota.astype(float).tolist(),
        "motp": motp.astype(float).tolist(),
        "miss": miss.astype(float).tolist(),
        "mismatch": mismatch.astype(float).tolist(),
        "fp": fp.astype(float).tolist(),
        "score_cutoff": cutoff.astype(float).tolist(),
        "op_seconds": seconds,
        "op_cpu_seconds": cpu_seconds,
    }


def main():
    src, dst = sys.argv[1], sys.argv[2]
    with np.load(src) as npz:
        arrays = {k: npz[k] for k in npz.files}
    results = [run_case(arrays, f"c{i}") for i in range(int(arrays["n_cases"]))]
    with open(dst, "w") as fh:
        json.dump(results, fh)


if __name__ == "__main__":
    main()
