"""Oracle runner (nuscenes-devkit venv): the devkit's view of a dataroot's ground truth.

    python nuscenes_gt_runner.py DATAROOT VERSION SPLIT OUT.npz [--sweeps 9]

Writes, in the devkit's own order:
* per GT box of ``load_gt(nusc, split, DetectionBox)`` (``all`` order): sample token, translation,
  size (w, l, h), rotation, velocity, num_pts, detection / attribute name, ego_translation (as
  ``add_center_dist`` sets it), ``quaternion_yaw``, and whether the box's centre lies in a bike
  rack of its sample (the devkit's ``points_in_box`` test used by ``filter_eval_boxes``);
* per sample of the split: token, timestamp, scene name, LIDAR_TOP key-frame path, ego pose and
  lidar calibration as devkit ``transform_matrix``;
* the det3d / CenterPoint sweep chain (``_fill_trainval_infos`` in nusc_common.py), written out
  here with pyquaternion and the devkit's ``transform_matrix``: follow ``prev`` from the key
  frame; ``reduce(np.dot, [ref_from_car, car_from_global, global_from_car, car_from_current])``;
  ``time_lag = ref_time - 1e-6 * ts``. det3d pads the list to nsweeps - 1 by repeating entries;
  only the real sweeps are written (the padding is the model's business).
If ``load_gt`` raises, writes ``{"error": message}`` as OUT.json instead and exits 0.
"""

from __future__ import annotations

import json
import sys
from functools import reduce

import numpy as np
from nuscenes import NuScenes
from nuscenes.eval.common.loaders import (
    add_center_dist,
    get_samples_of_custom_split,
    load_gt,
    load_gt_of_sample_tokens,
)
from nuscenes.eval.common.utils import quaternion_yaw
from nuscenes.eval.detection.data_classes import DetectionBox
from nuscenes.utils.data_classes import Box
from nuscenes.utils.geometry_utils import points_in_box, transform_matrix
from nuscenes.utils.splits import is_predefined_split
from pyquaternion import Quaternion


def main() -> None:
    dataroot, version, split, out = sys.argv[1:5]
    nsweeps = 10
    try:
        nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
        if is_predefined_split(split):
            gt = load_gt(nusc, split, DetectionBox)
        else:
            gt = load_gt_of_sample_tokens(nusc, get_samples_of_custom_split(split, nusc), DetectionBox)
        gt = add_center_dist(nusc, gt)
    except Exception as exc:  # the converter must refuse the same inputs
        with open(out + ".json", "w") as fh:
            json.dump({"error": f"{type(exc).__name__}: {exc}"}, fh)
        return

    boxes = gt.all
    rack_cache: dict[str, list[Box]] = {}

    def racks(token: str) -> list[Box]:
        if token not in rack_cache:
            recs = [nusc.get("sample_annotation", a) for a in nusc.get("sample", token)["anns"]]
            rack_cache[token] = [Box(r["translation"], r["size"], Quaternion(r["rotation"])) for r in recs
                                 if r["category_name"] == "static_object.bicycle_rack"]
        return rack_cache[token]

    in_rack = []
    for b in boxes:
        inside = False
        if b.detection_name in ("bicycle", "motorcycle"):
            for rack in racks(b.sample_token):
                if np.sum(points_in_box(rack, np.expand_dims(np.array(b.translation), axis=1))) > 0:
                    inside = True
        in_rack.append(inside)

    arrays = {
        "box_sample": np.array([b.sample_token for b in boxes], dtype=str),
        "translation": np.array([b.translation for b in boxes], dtype=np.float64).reshape(-1, 3),
        "size": np.array([b.size for b in boxes], dtype=np.float64).reshape(-1, 3),
        "rotation": np.array([b.rotation for b in boxes], dtype=np.float64).reshape(-1, 4),
        "velocity": np.array([b.velocity for b in boxes], dtype=np.float64).reshape(-1, 2),
        "num_pts": np.array([b.num_pts for b in boxes], dtype=np.int64),
        "detection_name": np.array([b.detection_name for b in boxes], dtype=str),
        "attribute_name": np.array([b.attribute_name for b in boxes], dtype=str),
        "ego_translation": np.array([b.ego_translation for b in boxes], dtype=np.float64).reshape(-1, 3),
        "yaw": np.array([quaternion_yaw(Quaternion(b.rotation)) for b in boxes], dtype=np.float64),
        "in_rack": np.array(in_rack, dtype=bool),
    }

    samples = list(gt.sample_tokens)
    frames = {"sample": [], "timestamp": [], "scene": [], "lidar_path": [], "ego_pose": [], "lidar_to_ego": []}
    sweeps = {"frame": [], "path": [], "transform": [], "time_lag": []}
    for f, token in enumerate(samples):
        sample = nusc.get("sample", token)
        ref_sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        ref_cs = nusc.get("calibrated_sensor", ref_sd["calibrated_sensor_token"])
        ref_pose = nusc.get("ego_pose", ref_sd["ego_pose_token"])
        frames["sample"].append(token)
        frames["timestamp"].append(sample["timestamp"])
        frames["scene"].append(nusc.get("scene", sample["scene_token"])["name"])
        frames["lidar_path"].append(ref_sd["filename"])
        frames["ego_pose"].append(transform_matrix(ref_pose["translation"], Quaternion(ref_pose["rotation"])))
        frames["lidar_to_ego"].append(transform_matrix(ref_cs["translation"], Quaternion(ref_cs["rotation"])))
        # det3d nusc_common._fill_trainval_infos
        ref_time = 1e-6 * ref_sd["timestamp"]
        ref_from_car = transform_matrix(ref_cs["translation"], Quaternion(ref_cs["rotation"]), inverse=True)
        car_from_global = transform_matrix(ref_pose["translation"], Quaternion(ref_pose["rotation"]), inverse=True)
        curr = ref_sd
        n_real = 0
        while n_real < nsweeps - 1:
            if curr["prev"] == "":
                break  # det3d pads from here (key frame itself, or repeats of the last sweep)
            curr = nusc.get("sample_data", curr["prev"])
            pose = nusc.get("ego_pose", curr["ego_pose_token"])
            global_from_car = transform_matrix(pose["translation"], Quaternion(pose["rotation"]), inverse=False)
            cs = nusc.get("calibrated_sensor", curr["calibrated_sensor_token"])
            car_from_current = transform_matrix(cs["translation"], Quaternion(cs["rotation"]), inverse=False)
            tm = reduce(np.dot, [ref_from_car, car_from_global, global_from_car, car_from_current])
            sweeps["frame"].append(f)
            sweeps["path"].append(curr["filename"])
            sweeps["transform"].append(tm)
            sweeps["time_lag"].append(ref_time - 1e-6 * curr["timestamp"])
            n_real += 1

    arrays.update({
        "frame_sample": np.array(frames["sample"], dtype=str),
        "frame_timestamp": np.array(frames["timestamp"], dtype=np.int64),
        "frame_scene": np.array(frames["scene"], dtype=str),
        "frame_lidar_path": np.array(frames["lidar_path"], dtype=str),
        "frame_ego_pose": np.array(frames["ego_pose"], dtype=np.float64).reshape(-1, 4, 4),
        "frame_lidar_to_ego": np.array(frames["lidar_to_ego"], dtype=np.float64).reshape(-1, 4, 4),
        "sweep_frame": np.array(sweeps["frame"], dtype=np.int64),
        "sweep_path": np.array(sweeps["path"], dtype=str),
        "sweep_transform": np.array(sweeps["transform"], dtype=np.float64).reshape(-1, 4, 4),
        "sweep_time_lag": np.array(sweeps["time_lag"], dtype=np.float64),
    })
    np.savez(out, **arrays)


if __name__ == "__main__":
    main()
