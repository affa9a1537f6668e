"""Run the official Waymo detection metrics op (package 1.6.7, TF2 eager) on batched cases.

Usage (oracle venv python): waymo_runner.py CASES.npz OUT.json

CASES.npz holds ``n_cases`` and, per case i, arrays ``c{i}__{name}`` with name in gt_bbox (M, 7)
float32, gt_type uint8, gt_frame_id int64, gt_difficulty uint8 (already resolved), pred_bbox,
pred_type, pred_frame_id, pred_score float32, pred_overlap_nlz bool, and ``c{i}__range`` (0/1):
whether to add the RANGE breakdown, or ``c{i}__generators`` (a str: comma list of the op's
``Breakdown.GeneratorId`` names, in order, replacing OBJECT_TYPE [+ RANGE]); optional
``c{i}__gt_speed`` (M, 2) float32, the op's ``ground_truth_speed``. OUT.json: a list with, per case, the breakdown names, AP,
APH, precision_recall [B, K, 5] and precision_recall_ha_weighted [B, K, 2], plus the op's
wall and CPU time (all threads) in seconds.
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


def build_config(gens):
    config = metrics_pb2.Config()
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

    if f"{prefix}__generators" in arrays:
        gens = str(get("generators")).split(",")
    else:
        gens = ["OBJECT_TYPE"] + (["RANGE"] if bool(get("range")) else [])
    config = build_config(gens)
    speed = {}
    if f"{prefix}__gt_speed" in arrays:
        speed["ground_truth_speed"] = tf.convert_to_tensor(get("gt_speed").astype(np.float32).reshape(-1, 2))
    t0 = time.perf_counter()
    c0 = time.process_time()
    out = py_metrics_ops.detection_metrics(
        prediction_bbox=tf.convert_to_tensor(get("pred_bbox").astype(np.float32).reshape(-1, 7)),
        prediction_type=tf.convert_to_tensor(get("pred_type").astype(np.uint8)),
        prediction_score=tf.convert_to_tensor(get("pred_score").astype(np.float32)),
        prediction_frame_id=tf.convert_to_tensor(get("pred_frame_id").astype(np.int64)),
        prediction_overlap_nlz=tf.convert_to_tensor(get("pred_overlap_nlz").astype(bool)),
        ground_truth_bbox=tf.convert_to_tensor(get("gt_bbox").astype(np.float32).reshape(-1, 7)),
        ground_truth_type=tf.convert_to_tensor(get("gt_type").astype(np.uint8)),
        ground_truth_frame_id=tf.convert_to_tensor(get("gt_frame_id").astype(np.int64)),
        ground_truth_difficulty=tf.convert_to_tensor(get("gt_difficulty").astype(np.uint8)),
        config=config.SerializeToString(),
        **speed,
    )
    seconds = time.perf_counter() - t0
    cpu_seconds = time.process_time() - c0  # all threads of the op
    ap, aph, _apl, pr, pr_ha, _pr_l, _bd = [np.asarray(t) for t in out]
    return {
        "names": config_util_py.get_breakdown_names_from_config(config),
        "ap": ap.astype(float).tolist(),
        "aph": aph.astype(float).tolist(),
        "precision_recall": pr.astype(float).tolist(),
        "precision_recall_ha": pr_ha.astype(float).tolist(),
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
