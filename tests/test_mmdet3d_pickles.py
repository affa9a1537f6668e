"""mmdetection3d results / info pickles and Det3D infos, read without torch or the frameworks.

Results pickles are written by tests/pickle_writers.py the way ``mmengine.dump`` writes them
(protocol 2, tensors through torch's reduce, the box class by reference + its ``__dict__``); the
reference results_nusc.json / Objects .bin are written here by mmdetection3d's own conversion
rules (``output_to_nusc_box`` + ``lidar_nusc_box_to_global`` + the attribute rule of
``NuScenesMetric._format_lidar_bbox``; ``Prediction2Waymo.parse_objects_from_origin``), written
independently of fpeval's converter.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import re

import numpy as np
import pytest

import fpeval
from fpeval import dataset
from fpeval.errors import InputError
from tests.fuzz_inputs import run
from tests.model_twins import quat_matrix
from tests.pickle_writers import fake_torch, mmdet3d_results

MM_NUS = ("car", "truck", "trailer", "bus", "construction_vehicle", "bicycle", "motorcycle", "pedestrian", "traffic_cone", "barrier")
# nuscenes-devkit detection_cvpr_2019 class_range (what lidar_nusc_box_to_global filters by)
CLASS_RANGE = {"car": 50, "truck": 50, "bus": 50, "trailer": 50, "construction_vehicle": 50, "pedestrian": 40,
               "motorcycle": 40, "bicycle": 40, "traffic_cone": 30, "barrier": 30}
DEFAULT_ATTRIBUTE = {"car": "vehicle.parked", "pedestrian": "pedestrian.moving", "trailer": "vehicle.parked",
                     "truck": "vehicle.parked", "bus": "vehicle.moving", "motorcycle": "cycle.without_rider",
                     "construction_vehicle": "vehicle.parked", "bicycle": "cycle.without_rider", "barrier": "", "traffic_cone": ""}


@pytest.fixture(scope="module")
def nus(tmp_path_factory):
    from fpeval.converters.nuscenes_tables import convert_tables
    from fpeval.synthetic_nuscenes import NuScenesSpec, write_dataroot

    d = tmp_path_factory.mktemp("nus")
    write_dataroot(d / "root", NuScenesSpec(scenes={"mini_val": 2}, samples_per_scene=4, annotations_per_sample=12,
                                            version="v1.0-mini", seed=4, write_points=True, points_per_cloud=300))
    gt = convert_tables(d / "root", "v1.0-mini", "mini_val")
    dataset.save(gt, d / "gt.npz")
    return gt, d / "gt.npz", d / "root"


def _metrics(result):
    doc = dict(result.metrics)
    doc.pop("eval_time", None)
    return doc


def _assert_same_metrics(a, b, tol=1e-12):
    """Equal documents; numbers within ``tol`` (the official writer composes lidar -> ego -> global
    rotations as quaternions, fpeval as one matrix: last-bit differences in the TP errors)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_same_metrics(a[k], b[k], tol)
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, abs=tol, nan_ok=True)
    else:
        assert a == b


def _to_lidar(gt, f):
    """GT boxes of frame f in its lidar frame: centre, (l, w, h), yaw, velocity, mmdet3d labels."""
    sl = gt.frame_boxes(f)
    t = np.linalg.inv(gt.frames["ego_pose"][f] @ gt.frames["lidar_to_ego"][f])
    r = t[:3, :3]
    c = gt.boxes["center"][sl] @ r.T + t[:3, 3]
    m = np.einsum("ij,njk->nik", r, np.stack([quat_matrix(q) for q in gt.boxes["rotation"][sl]])) if len(c) else np.zeros((0, 3, 3))
    yaw = np.arctan2(m[:, 1, 0], m[:, 0, 0])
    v = gt.boxes["velocity"][sl]  # NaN (unknown) stays NaN, as the devkit's box_velocity gives it to the infos
    vl = (np.c_[v, np.zeros(len(v))] @ r.T)[:, :2]
    labels = np.array([MM_NUS.index(gt.meta.class_names[lab]) for lab in gt.boxes["label"][sl]], dtype=np.int64)
    return c, gt.boxes["size"][sl], yaw, vl, labels


def _mm_frames(gt, seed=0, convention="1.x"):
    """mmdetection3d LiDAR-box predictions (float32 tensors) from the GT with noise, plus two far
    boxes per frame (a pedestrian at 45 m: beyond its 40 m class range; a car at 45 m: kept)."""
    rng = np.random.default_rng(seed)
    out = []
    for f in range(gt.num_frames):
        c, s, yaw, v, labels = _to_lidar(gt, f)
        v = np.nan_to_num(v)
        c = c + rng.normal(0, 0.2, c.shape)
        far = np.array([[45.0, 3.0, 0.0], [45.0, -3.0, 0.0]])
        c = np.concatenate([c, far])
        s = np.concatenate([s, [[0.8, 0.7, 1.8], [4.5, 1.9, 1.6]]])
        yaw = np.concatenate([yaw, [0.3, -2.0]])
        v = np.concatenate([v, [[0.1, 0.0], [3.0, 0.5]]])
        labels = np.concatenate([labels, [MM_NUS.index("pedestrian"), MM_NUS.index("car")]])
        bottom = c.copy()
        bottom[:, 2] -= s[:, 2] / 2
        if convention == "1.x":
            t = np.c_[bottom, s, yaw, v]
        else:  # 0.x: dims (w, l, h), yaw_0x with -yaw_0x - pi/2 = yaw
            t = np.c_[bottom, s[:, [1, 0, 2]], -yaw - np.pi / 2, v]
        out.append({"tensor": t.astype(np.float32), "scores": rng.uniform(0.05, 1, len(t)).astype(np.float32),
                    "labels": labels, "sample_idx": f, "lidar_path": f"./data/nuscenes/{gt.frames['lidar_path'][f]}"})
    return out


def _mat_to_quat(m):
    w = np.sqrt(max(0.0, 1 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + m[0, 0] - m[1, 1] - m[2, 2])) / 2, m[2, 1] - m[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - m[0, 0] + m[1, 1] - m[2, 2])) / 2, m[0, 2] - m[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - m[0, 0] - m[1, 1] + m[2, 2])) / 2, m[1, 0] - m[0, 1])
    return [float(w), float(x), float(y), float(z)]


def _official_results_json(gt, frames, convention="1.x"):
    """results_nusc.json as mmdetection3d's NuScenesMetric writes it from the same predictions."""
    results = {}
    for f, fr in enumerate(frames):
        t = fr["tensor"]
        gravity = t[:, :3].copy()
        gravity[:, 2] = t[:, 2] + t[:, 5] * np.float32(0.5)  # BaseInstance3DBoxes.gravity_center (float32)
        if convention == "1.x":
            wlh, yaw = t[:, [4, 3, 5]].astype(np.float64), t[:, 6].astype(np.float64)
        else:
            wlh, yaw = t[:, 3:6].astype(np.float64), -t[:, 6].astype(np.float64) - np.pi / 2
        l2e, e2g = gt.frames["lidar_to_ego"][f], gt.frames["ego_pose"][f]
        annos = []
        for i in range(len(t)):
            c, s = np.cos(yaw[i]), np.sin(yaw[i])
            orient = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
            center = gravity[i].astype(np.float64)
            vel = np.array([t[i, 7], t[i, 8], 0.0], dtype=np.float64)
            center, orient, vel = l2e[:3, :3] @ center + l2e[:3, 3], l2e[:3, :3] @ orient, l2e[:3, :3] @ vel
            name = MM_NUS[int(fr["labels"][i])]
            if np.linalg.norm(center[:2]) > CLASS_RANGE[name]:
                continue
            center, orient, vel = e2g[:3, :3] @ center + e2g[:3, 3], e2g[:3, :3] @ orient, e2g[:3, :3] @ vel
            if np.sqrt(vel[0] ** 2 + vel[1] ** 2) > 0.2:
                attr = {"car": "vehicle.moving", "construction_vehicle": "vehicle.moving", "bus": "vehicle.moving",
                        "truck": "vehicle.moving", "trailer": "vehicle.moving", "bicycle": "cycle.with_rider",
                        "motorcycle": "cycle.with_rider"}.get(name, DEFAULT_ATTRIBUTE[name])
            else:
                attr = {"pedestrian": "pedestrian.standing", "bus": "vehicle.stopped"}.get(name, DEFAULT_ATTRIBUTE[name])
            annos.append({"sample_token": str(gt.frame_id[f]), "translation": center.tolist(), "size": wlh[i].tolist(),
                          "rotation": _mat_to_quat(orient), "velocity": vel[:2].tolist(), "detection_name": name,
                          "detection_score": float(fr["scores"][i]), "attribute_name": attr})
        results[str(gt.frame_id[f])] = annos
    return {"meta": {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False},
            "results": results}


# ---- results pickles: nuScenes ------------------------------------------------------------------
@pytest.mark.parametrize("version", ["1.x", "0.x"])
def test_results_pkl_scores_like_mmdet3d_results_json(nus, tmp_path, capsys, version):
    gt, gt_path, _ = nus
    frames = _mm_frames(gt, seed=1, convention=version)
    pkl = tmp_path / "results.pkl"
    pkl.write_bytes(mmdet3d_results(frames, version=version))
    (tmp_path / "results_nusc.json").write_text(json.dumps(_official_results_json(gt, frames, version)))
    official = fpeval.score(tmp_path / "results_nusc.json", gt_path)
    assert official.metrics["mean_ap"] > 0.2
    got = fpeval.score(pkl, gt_path)
    assert any(n.startswith("predictions: ") and "class range" in n for n in got.notes)  # the writer's rule, said
    assert got.metrics["mean_ap"] == official.metrics["mean_ap"]  # the matching is exact
    _assert_same_metrics(_metrics(got), _metrics(official))
    code, out, err = run(capsys, "convert", "mmdet3d", pkl, "--gt", gt_path, "-o", tmp_path / "p.npz", "--json")
    assert code == 0, err
    doc = json.loads(out)
    ref = [a for f in gt.frame_id.tolist() for a in _official_results_json(gt, frames, version)["results"][f]]
    assert doc["boxes"] == len(ref) < sum(len(f["scores"]) for f in frames) - gt.num_frames  # far pedestrians out
    assert any("class range" in n for n in doc["notes"])
    assert (version == "0.x") == any("0.x box convention" in n for n in doc["notes"])
    preds = dataset.load(tmp_path / "p.npz")
    # the same boxes as the official file, box for box
    np.testing.assert_allclose(preds.boxes["center"], [a["translation"] for a in ref], atol=1e-9)
    np.testing.assert_allclose(preds.boxes["size"], np.array([a["size"] for a in ref])[:, [1, 0, 2]], atol=1e-9)


def test_results_pkl_frames_by_lidar_path_token_and_sample_idx(nus, tmp_path):
    gt, gt_path, _ = nus
    frames = _mm_frames(gt, seed=2)[::-1]  # file order differs from the GT's
    by_path = fpeval.read(_dump(tmp_path / "a.pkl", frames), gt=gt_path)
    np.testing.assert_array_equal(by_path.frame_id, gt.frame_id[::-1])
    tok = [{**{k: v for k, v in f.items() if k != "lidar_path"}, "token": str(gt.frame_id[f["sample_idx"]])} for f in frames]
    np.testing.assert_array_equal(fpeval.read(_dump(tmp_path / "b.pkl", tok), gt=gt_path).frame_id, gt.frame_id[::-1])
    only_idx = [{k: v for k, v in f.items() if k != "lidar_path"} for f in frames]
    with pytest.raises(InputError, match=r"\[0\]: not a frame of the ground truth \(frame keys: sample_idx\).*--infos"):
        fpeval.read(_dump(tmp_path / "c.pkl", only_idx), gt=gt_path)
    infos = tmp_path / "infos.pkl"
    infos.write_bytes(pickle.dumps(_v2_infos(gt), protocol=2))
    got = fpeval.read(tmp_path / "c.pkl", gt=gt_path, infos=infos)
    np.testing.assert_array_equal(got.frame_id, gt.frame_id[::-1])
    np.testing.assert_array_equal(got.boxes["center"], by_path.boxes["center"])


def _dump(path, frames, **kw):
    path.write_bytes(mmdet3d_results(frames, **kw))
    return path


def test_results_pkl_refuses_camera_boxes_and_foreign_globals(nus, tmp_path, capsys):
    gt, gt_path, _ = nus
    frames = _mm_frames(gt)
    pkl = _dump(tmp_path / "cam.pkl", [{**f, "tensor": f["tensor"][:, :7]} for f in frames], box_class="CameraInstance3DBoxes")
    code, _, err = run(capsys, "convert", "mmdet3d", pkl, "--gt", gt_path, "-o", tmp_path / "x.npz")
    assert code == 1 and "CameraInstance3DBoxes are not read" in err and "[0].pred_instances_3d.bboxes_3d" in err
    assert not (tmp_path / "x.npz").exists()

    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            import os
            return os.system, (f"touch {marker}",)

    raw = pickle.dumps([{"pred_instances_3d": {"bboxes_3d": Evil()}}], protocol=2)
    (tmp_path / "evil.pkl").write_bytes(raw)
    code, _, err = run(capsys, "score", tmp_path / "evil.pkl", gt_path)
    assert code == 1 and "refused: the pickle references the global 'posix.system'" in err
    assert not marker.exists()


def test_results_pkl_zero_count_mismatch_in_0x(nus, tmp_path):
    gt, gt_path, _ = nus
    frames = _mm_frames(gt)[:-1]
    with pytest.raises(InputError, match="0.x results hold no frame keys.*7 entries but 8 frames"):
        fpeval.read(_dump(tmp_path / "r.pkl", frames, version="0.x"), gt=gt_path)


# ---- results pickles: Waymo ---------------------------------------------------------------------
def test_waymo_results_pkl_scores_like_prediction2waymo_bin(tmp_path):
    from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions

    spec = SceneSpec(frames=6, gt_per_frame=12, pred_per_frame=20, seed=7)
    gt = synthetic_ground_truth(spec)
    dataset.save(gt, tmp_path / "gt.npz")
    preds = synthetic_predictions(gt, spec)
    names = {"VEHICLE": "Car", "PEDESTRIAN": "Pedestrian", "CYCLIST": "Cyclist"}
    keep = np.isin(np.array(preds.meta.class_names)[preds.boxes["label"]], list(names))
    frames, bin_rows = [], []
    for f in range(gt.num_frames):
        sl = np.arange(preds.frame_offsets[f], preds.frame_offsets[f + 1])
        sl = sl[keep[sl]]
        c, s, y = preds.boxes["center"][sl], preds.boxes["size"][sl], preds.boxes["yaw"][sl]
        t = np.c_[c[:, :2], c[:, 2] - s[:, 2] / 2, s, y + 2 * np.pi * (np.arange(len(y)) % 2)].astype(np.float32)
        labels = np.array([("Car", "Pedestrian", "Cyclist").index(names[preds.meta.class_names[k]]) for k in preds.boxes["label"][sl]])
        scores = preds.boxes["score"][sl].astype(np.float32)
        ctx = str(gt.frames["context_name"][f]) if "context_name" in gt.frames else str(gt.frame_id[f]).rsplit("_", 1)[0]
        frames.append({"tensor": t, "scores": scores, "labels": labels, "sample_idx": 1000000 + f,
                       "context_name": ctx, "timestamp": int(gt.frames["timestamp_us"][f])})
        # Prediction2Waymo: center_z = z + h / 2 (float32 numpy), length = dx, width = dy, heading as limited
        heading = t[:, 6] - np.floor(t[:, 6] / np.float32(2 * np.pi) + np.float32(0.5)) * np.float32(2 * np.pi)
        bin_rows.append((f, np.c_[t[:, 0], t[:, 1], t[:, 2] + t[:, 5] / 2, t[:, 3], t[:, 4], t[:, 5], heading].astype(np.float64),
                         scores.astype(np.float64), preds.boxes["label"][sl]))
    pkl = _dump(tmp_path / "results.pkl", frames)
    ref = dataset.make_dataset(
        dataclasses.replace(preds.meta, extra={}),
        frames={k: v for k, v in gt.frames.items()},
        boxes={"center": np.concatenate([r[1][:, :3] for r in bin_rows]), "size": np.concatenate([r[1][:, 3:6] for r in bin_rows]),
               "yaw": np.concatenate([r[1][:, 6] for r in bin_rows]), "score": np.concatenate([r[2] for r in bin_rows]),
               "label": np.concatenate([r[3] for r in bin_rows]).astype(np.int16)},
        frame_offsets=dataset.offsets_from_counts([len(r[2]) for r in bin_rows]))
    fpeval.export(ref, tmp_path / "official.bin")
    official = fpeval.score(tmp_path / "official.bin", tmp_path / "gt.npz")
    got = fpeval.score(pkl, tmp_path / "gt.npz")
    assert got.metrics["metrics"] == official.metrics["metrics"]
    assert official.metrics["metrics"]["VEHICLE"]["LEVEL_2"]["AP"] > 0.3


# ---- info pickles -------------------------------------------------------------------------------
def _det3d_infos(gt, prefix="data/nuScenes", nsweeps=10):
    """infos_val_10sweeps_withvelo_filter_True.pkl as nusc_common._fill_trainval_infos writes it."""
    out = []
    for f in range(gt.num_frames):
        l2e, e2g = gt.frames["lidar_to_ego"][f], gt.frames["ego_pose"][f]
        inv = lambda m: np.block([[m[:3, :3].T, (-m[:3, :3].T @ m[:3, 3])[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])  # noqa: E731
        key = f"{prefix}/{gt.frames['lidar_path'][f]}"
        sweeps = []
        for j in range(int(gt.sweep_offsets[f]), int(gt.sweep_offsets[f + 1])):
            sweeps.append({"lidar_path": f"{prefix}/{gt.sweeps['sweep_path'][j]}", "sample_data_token": f"sd{j}",
                           "transform_matrix": gt.sweeps["sweep_to_lidar"][j], "global_from_car": np.eye(4),
                           "car_from_current": np.eye(4), "time_lag": float(gt.sweeps["sweep_time_lag"][j])})
        sweeps = sweeps[: nsweeps - 1]
        while len(sweeps) < nsweeps - 1:
            if not sweeps:
                sweeps.append({"lidar_path": key, "sample_data_token": f"key{f}", "transform_matrix": None, "time_lag": 0})
            else:
                sweeps.append(sweeps[-1])
        c, s, yaw, v, labels = _to_lidar(gt, f)
        boxes = np.c_[c, s[:, [1, 0, 2]], v, -yaw - np.pi / 2]  # [x, y, z, w, l, h, vx, vy, -yaw - pi/2]
        sl = gt.frame_boxes(f)
        mask = (gt.boxes["num_points"][sl] + gt.boxes["num_radar_points"][sl]) > 0  # filter_zero=True
        boxes, labels = boxes[mask], labels[mask]

        out.append({"lidar_path": key, "cam_front_path": "x.jpg", "cam_intrinsic": np.eye(3), "token": str(gt.frame_id[f]),
                    "sweeps": sweeps, "ref_from_car": inv(l2e), "car_from_global": inv(e2g),
                    "timestamp": 1e-6 * int(gt.frames["timestamp_us"][f]),
                    "all_cams_from_lidar": [np.eye(4)], "all_cams_intrinsic": [np.eye(3)], "all_cams_path": ["c.jpg"],
                    "gt_boxes": boxes, "gt_boxes_velocity": np.c_[boxes[:, 6:8], np.zeros(len(boxes))],
                    "gt_names": np.array([MM_NUS[k] for k in labels]), "gt_boxes_token": np.array([f"a{f}_{i}" for i in range(len(boxes))])})
    return out


def _v2_infos(gt):
    """A v2 info pickle (update_infos_to_v2.update_nuscenes_infos layout) of the GT's frames."""
    data = []
    for f in range(gt.num_frames):
        c, s, yaw, v, labels = _to_lidar(gt, f)
        sl = gt.frame_boxes(f)
        key_l2e, key_e2g = gt.frames["lidar_to_ego"][f], gt.frames["ego_pose"][f]
        sweeps = []
        for j in range(int(gt.sweep_offsets[f]), int(gt.sweep_offsets[f + 1])):
            sw_e2g = key_e2g @ key_l2e @ gt.sweeps["sweep_to_lidar"][j]
            sweeps.append({"lidar_points": {"lidar_path": f"./data/nuscenes/{gt.sweeps['sweep_path'][j]}",
                                            "lidar2ego": np.eye(4).tolist(), "lidar2sensor": np.eye(4).tolist()},
                           "ego2global": sw_e2g.tolist(), "sample_data_token": f"sd{j}",
                           "timestamp": (int(gt.frames["timestamp_us"][f]) - round(gt.sweeps["sweep_time_lag"][j] * 1e6)) / 1e6})
        inst = [{"bbox_3d": [*c[i], *s[i], yaw[i]], "bbox_label": int(labels[i]), "bbox_label_3d": int(labels[i]),
                 "velocity": v[i].tolist(), "num_lidar_pts": np.int64(gt.boxes["num_points"][sl][i]),
                 "num_radar_pts": np.int64(gt.boxes["num_radar_points"][sl][i]), "bbox_3d_isvalid": np.bool_(True)}
                for i in range(len(c))]
        data.append({"sample_idx": f, "token": str(gt.frame_id[f]), "timestamp": int(gt.frames["timestamp_us"][f]) / 1e6,
                     "ego2global": key_e2g.tolist(),
                     "lidar_points": {"num_pts_feats": 5, "lidar_path": str(gt.frames["lidar_path"][f]).rsplit("/", 1)[-1],
                                      "lidar2ego": key_l2e.tolist()},
                     "lidar_sweeps": sweeps, "images": {}, "instances": inst})
    return {"metainfo": {"categories": {k: i for i, k in enumerate(MM_NUS)}, "dataset": "nuscenes", "version": "v1.0-mini",
                         "info_version": "1.1"}, "data_list": data}


def _v1_infos(gt):
    """A v1 info pickle (0.x nuscenes_converter layout: gt_boxes [x, y, z, w, l, h, -yaw - pi/2])."""
    from fpeval.det3d_boxes import rotation_to_quaternion

    infos = []
    for f in range(gt.num_frames):
        c, s, yaw, v, labels = _to_lidar(gt, f)
        sl = gt.frame_boxes(f)
        l2e, e2g = gt.frames["lidar_to_ego"][f], gt.frames["ego_pose"][f]
        sweeps = []
        for j in range(int(gt.sweep_offsets[f]), int(gt.sweep_offsets[f + 1])):
            sw_e2g = e2g @ l2e @ gt.sweeps["sweep_to_lidar"][j]
            sweeps.append({"data_path": f"./data/nuscenes/{gt.sweeps['sweep_path'][j]}", "type": "lidar", "sample_data_token": f"sd{j}",
                           "sensor2ego_translation": [0.0, 0.0, 0.0], "sensor2ego_rotation": [1.0, 0.0, 0.0, 0.0],
                           "ego2global_translation": sw_e2g[:3, 3].tolist(),
                           "ego2global_rotation": rotation_to_quaternion(sw_e2g[None, :3, :3])[0].tolist(),
                           "timestamp": int(gt.frames["timestamp_us"][f]) - round(gt.sweeps["sweep_time_lag"][j] * 1e6),
                           "sensor2lidar_rotation": np.eye(3), "sensor2lidar_translation": np.zeros(3)})
        infos.append({"lidar_path": f"./data/nuscenes/{gt.frames['lidar_path'][f]}", "token": str(gt.frame_id[f]),
                      "sweeps": sweeps, "cams": {}, "timestamp": int(gt.frames["timestamp_us"][f]),
                      "lidar2ego_translation": l2e[:3, 3].tolist(), "lidar2ego_rotation": rotation_to_quaternion(l2e[None, :3, :3])[0].tolist(),
                      "ego2global_translation": e2g[:3, 3].tolist(), "ego2global_rotation": rotation_to_quaternion(e2g[None, :3, :3])[0].tolist(),
                      "gt_boxes": np.c_[c, s[:, [1, 0, 2]], -yaw - np.pi / 2], "gt_names": np.array([MM_NUS[k] for k in labels]),
                      "gt_velocity": v, "num_lidar_pts": gt.boxes["num_points"][sl], "num_radar_pts": gt.boxes["num_radar_points"][sl],
                      "valid_flag": np.ones(len(c), bool)})
    return {"infos": infos, "metadata": {"version": "v1.0-mini"}}


@pytest.mark.parametrize("layout", ["det3d", "mmdet3d_v1", "mmdet3d_v2"])
def test_info_pickles_as_ground_truth(nus, tmp_path, capsys, layout):
    gt, gt_path, _ = nus
    obj = {"det3d": _det3d_infos, "mmdet3d_v1": _v1_infos, "mmdet3d_v2": _v2_infos}[layout](gt)
    with fake_torch():
        (tmp_path / "infos.pkl").write_bytes(pickle.dumps(obj, protocol=2 if layout != "det3d" else 4))
    code, out, err = run(capsys, "convert", "infos", tmp_path / "infos.pkl", "-o", tmp_path / "gt.npz", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["layout"] == layout and doc["frames"] == gt.num_frames and "attribute" in doc["missing"][0]
    got = dataset.load(tmp_path / "gt.npz")
    np.testing.assert_array_equal(got.frame_id, gt.frame_id)
    if layout == "det3d":  # written with filter_zero: boxes without lidar or radar points are not in it
        gt = _drop(gt, (gt.boxes["num_points"] + gt.boxes["num_radar_points"]) == 0)
    np.testing.assert_allclose(got.boxes["center"], gt.boxes["center"], atol=1e-6)
    np.testing.assert_allclose(got.boxes["size"], gt.boxes["size"], atol=1e-9)
    d = (got.boxes["yaw"] - gt.boxes["yaw"] + np.pi) % (2 * np.pi) - np.pi
    # an info holds the lidar-frame yaw only: the pitch / roll of the pose is not in it (~5e-4 rad here)
    np.testing.assert_allclose(d, 0, atol=1e-3)
    np.testing.assert_array_equal(got.boxes["label"], gt.boxes["label"])
    np.testing.assert_array_equal(got.frames["lidar_path"], gt.frames["lidar_path"])
    if layout != "det3d":
        np.testing.assert_array_equal(got.boxes["num_points"], gt.boxes["num_points"])
    # the inference side: the same sweeps, transforms and time lags as the tables' npz
    assert gt.sweep_offsets[-1] > 0
    np.testing.assert_array_equal(got.sweep_offsets, gt.sweep_offsets)
    np.testing.assert_array_equal(got.sweeps["sweep_path"], gt.sweeps["sweep_path"])
    np.testing.assert_allclose(got.sweeps["sweep_to_lidar"], gt.sweeps["sweep_to_lidar"], atol=1e-9)
    np.testing.assert_allclose(got.sweeps["sweep_time_lag"], gt.sweeps["sweep_time_lag"], atol=1e-6)
    if layout == "det3d":
        np.testing.assert_array_equal(got.sweeps["sweep_to_lidar"], gt.sweeps["sweep_to_lidar"])
        np.testing.assert_array_equal(got.sweeps["sweep_time_lag"], gt.sweeps["sweep_time_lag"])
    # scored as GT: the numbers of the tables' GT without what an info pickle cannot carry (bike
    # racks; attributes: mAAE), boxes placed exactly on a class-range boundary by the synthetic
    # split left out of both (the lidar-frame round trip moves them by 1e-13 m across it)
    bare = dataclasses.replace(gt, racks={k: v[:0] for k, v in gt.racks.items()}, rack_offsets=np.zeros_like(gt.rack_offsets))
    edge = _on_range_boundary(gt)
    preds = tmp_path / "results.pkl"
    preds.write_bytes(mmdet3d_results(_mm_frames(gt, seed=3)))
    a = fpeval.score(preds, _drop(got, edge)).metrics
    b = fpeval.score(preds, _drop(bare, edge)).metrics
    assert a["mean_ap"] == b["mean_ap"] > 0.2
    for k in ("trans_err", "scale_err"):
        assert a["tp_errors"][k] == pytest.approx(b["tp_errors"][k], abs=1e-9), k
    # an info keeps the lidar-frame yaw and (vx, vy) only: the pose's pitch / roll is not in them
    for k in ("orient_err", "vel_err"):
        assert a["tp_errors"][k] == pytest.approx(b["tp_errors"][k], abs=1e-3), k


def _on_range_boundary(gt):
    """(N,) bool: GT boxes within 1e-9 m of their class range (devkit ego distance)."""
    fr = np.repeat(np.arange(gt.num_frames), np.diff(gt.frame_offsets))
    dist = np.linalg.norm(gt.boxes["center"][:, :2] - gt.frames["ego_pose"][fr][:, :2, 3], axis=1)
    lim = np.array([CLASS_RANGE[gt.meta.class_names[k]] for k in gt.boxes["label"]])
    return np.abs(dist - lim) < 1e-9


def _drop(ds, mask):
    keep = ~mask
    fr = np.repeat(np.arange(ds.num_frames), np.diff(ds.frame_offsets))[keep]
    return dataset.make_dataset(ds.meta, ds.frames, boxes={k: v[keep] for k, v in ds.boxes.items()}, box_frame=fr,
                                sweeps=ds.sweeps, sweep_offsets=ds.sweep_offsets, racks=ds.racks, rack_offsets=ds.rack_offsets)


def test_det3d_infos_drive_inference_as_the_npz(nus, tmp_path, capsys):
    from fpeval.converters.framework_infos import load_split
    from fpeval.model.config import load_config
    from fpeval.model.infer import dataset_cloud
    from tests.test_model_forward import TINY, export_fused, random_fused

    gt, gt_path, root = nus
    assert gt.sweep_offsets[-1] > 0
    infos = tmp_path / "infos_val_10sweeps_withvelo_filter_True.pkl"
    infos.write_bytes(pickle.dumps(_det3d_infos(gt)))
    from_infos = load_split(infos)
    cfg = load_config("nuscenes_fastpillars_6631")
    for row in range(gt.num_frames):
        a = dataset_cloud(gt, row, root, cfg, 10)
        b = dataset_cloud(from_infos, row, root, cfg, 10)
        assert a.points.shape == b.points.shape and a.points.tobytes() == b.points.tobytes()
    weights = tmp_path / "tiny.npz"
    export_fused(weights, random_fused(TINY), TINY)
    code, _, err = run(capsys, "infer", "--weights", weights, "--dataset", infos, "--dataroot", root, "--nsweeps", 3, "-q",
                       "-o", tmp_path / "a.npz")
    assert code == 0, err
    code, _, err = run(capsys, "infer", "--weights", weights, "--dataset", gt_path, "--dataroot", root, "--nsweeps", 3, "-q",
                       "-o", tmp_path / "b.npz")
    assert code == 0, err
    pa, pb = dataset.load(tmp_path / "a.npz"), dataset.load(tmp_path / "b.npz")
    np.testing.assert_array_equal(pa.frame_id, pb.frame_id)
    np.testing.assert_array_equal(pa.boxes["score"], pb.boxes["score"])
    np.testing.assert_array_equal(pa.boxes["label"], pb.boxes["label"])
    np.testing.assert_array_equal(pa.boxes["size"], pb.boxes["size"])
    np.testing.assert_allclose(pa.boxes["center"], pb.boxes["center"], rtol=0, atol=1e-9)


def test_inspect_names_each_pickle(nus, tmp_path, capsys):
    from fpeval.summary import summarize_file

    gt, _, _ = nus
    files = {"results_1x.pkl": mmdet3d_results(_mm_frames(gt)), "results_0x.pkl": mmdet3d_results(_mm_frames(gt), version="0.x"),
             "v1.pkl": pickle.dumps(_v1_infos(gt), protocol=2), "v2.pkl": pickle.dumps(_v2_infos(gt), protocol=2),
             "det3d.pkl": pickle.dumps(_det3d_infos(gt))}
    want = {"results_1x.pkl": "mmdet3d_results_1.x", "results_0x.pkl": "mmdet3d_results_0.x", "v1.pkl": "mmdet3d_infos_v1",
            "v2.pkl": "mmdet3d_infos_v2", "det3d.pkl": "det3d_infos"}
    for name, raw in files.items():
        (tmp_path / name).write_bytes(raw)
        doc = summarize_file(tmp_path / name)
        assert doc["pickle_kind"] == want[name], name
        assert doc["frames"] == gt.num_frames
    code, out, _ = run(capsys, "inspect", tmp_path / "v2.pkl", "--json")
    assert code == 0 and "mmdetection3d v2 info pickle" in json.loads(out)["description"]
    # another framework's infos (OpenPCDet's): named for what it is not, never read as a checkpoint
    (tmp_path / "other.pkl").write_bytes(pickle.dumps([{"point_cloud": {"lidar_idx": "x"}, "annos": {"name": np.array(["Car"])}}]))
    code, _, err = run(capsys, "inspect", tmp_path / "other.pkl")
    assert code == 1 and "a pickle fpeval does not read (a list of 1 of dict (keys point_cloud, annos))" in err


def test_score_against_an_info_pickle_and_read_it(nus, tmp_path, capsys):
    gt, gt_path, _ = nus
    infos = tmp_path / "nuscenes_infos_val.pkl"
    infos.write_bytes(pickle.dumps(_v2_infos(gt), protocol=2))
    preds = _dump(tmp_path / "results.pkl", _mm_frames(gt, seed=4))
    code, out, err = run(capsys, "score", preds, infos, "--json")
    assert code == 0, err
    assert "ground truth: not in the info pickle, so not in the ground truth: attribute" in " ".join(err.split())
    assert json.loads(out)["mean_ap"] == fpeval.score(preds, fpeval.read(infos)).metrics["mean_ap"] > 0.2
    assert fpeval.read(infos).meta.extra["infos_layout"] == "mmdet3d_v2"
    from fpeval.converters import prediction_pickles

    with pytest.raises(InputError, match="info pickle.*not predictions"):
        prediction_pickles.read(infos, gt)


@pytest.mark.parametrize("case, needle", [
    ("box_dim", r"\[0\].pred_instances_3d.bboxes_3d: box_dim 8, expected 7 or 9"),
    ("no_yaw", "with_yaw=False"),
    ("label", r"\[0\].labels_3d row 0: label 12 outside the model's 10 classes"),
    ("nan", r"\[0\].pred_instances_3d.bboxes_3d.tensor row 0: must be finite"),
    ("infos_key", r"data_list\[1\].lidar_points: missing key 'lidar2ego'"),
    ("det3d_waymo", "Det3D Waymo infos hold no context names"),
])
def test_bad_pickles_are_one_line(nus, tmp_path, capsys, case, needle):
    gt, gt_path, _ = nus
    frames = _mm_frames(gt)
    path = tmp_path / "bad.pkl"
    if case in ("box_dim", "no_yaw", "label", "nan"):
        if case == "label":
            frames[0]["labels"] = frames[0]["labels"].copy()
            frames[0]["labels"][0] = 12
        if case == "nan":
            frames[0]["tensor"] = frames[0]["tensor"].copy()
            frames[0]["tensor"][0, 1] = np.nan
        raw = mmdet3d_results(frames)
        if case in ("box_dim", "no_yaw"):  # boxes of box_dim 8 / with_yaw False
            from tests.pickle_writers import FakeTensor, fake_mmdet3d

            with fake_torch(), fake_mmdet3d() as mm:
                t = frames[0]["tensor"]
                boxes = mm.LiDARInstance3DBoxes(FakeTensor(t), box_dim=8 if case == "box_dim" else 9, with_yaw=case != "no_yaw")
                raw = pickle.dumps([{"sample_idx": 0, "lidar_path": frames[0]["lidar_path"],
                                     "pred_instances_3d": {"bboxes_3d": boxes, "scores_3d": FakeTensor(frames[0]["scores"]),
                                                           "labels_3d": FakeTensor(frames[0]["labels"])}}], protocol=2)
        path.write_bytes(raw)
        args = ("convert", "mmdet3d", path, "--gt", gt_path, "-o", tmp_path / "out.npz")
    elif case == "infos_key":
        obj = _v2_infos(gt)
        del obj["data_list"][1]["lidar_points"]["lidar2ego"]
        path.write_bytes(pickle.dumps(obj, protocol=2))
        args = ("convert", "infos", path, "-o", tmp_path / "out.npz")
    else:
        path.write_bytes(pickle.dumps([{"path": "a.pkl", "anno_path": "b.pkl", "token": "seq_0_frame_0.pkl", "sweeps": []}]))
        args = ("convert", "infos", path, "-o", tmp_path / "out.npz")
    code, out, err = run(capsys, *args)
    assert code == 1, err
    assert len(err.strip().splitlines()) == 1 and str(path) in err
    assert re.search(needle, err), err
    assert not (tmp_path / "out.npz").exists()


@pytest.mark.oracle
@pytest.mark.slow
def test_results_pkl_written_by_real_torch(nus, tmp_path):
    from tests.oracles import run_oracle

    gt, gt_path, _ = nus
    frames = _mm_frames(gt, seed=5)
    arrays = {"n": np.array(len(frames))}
    for i, f in enumerate(frames):
        arrays |= {f"{i}_tensor": f["tensor"], f"{i}_scores": f["scores"], f"{i}_labels": f["labels"],
                   f"{i}_sample_idx": np.array(f["sample_idx"]), f"{i}_lidar_path": np.array(f["lidar_path"])}
    np.savez(tmp_path / "in.npz", **arrays)
    run_oracle("torch", "torch_pickle_runner.py", "mmdet3d", tmp_path / "in.npz", tmp_path / "torch.pkl")
    want = fpeval.read(_dump(tmp_path / "fake.pkl", frames), gt=gt_path)
    got = fpeval.read(tmp_path / "torch.pkl", gt=gt_path)
    for k in ("center", "size", "yaw", "velocity", "score", "label", "attribute"):
        np.testing.assert_array_equal(got.boxes[k], want.boxes[k], err_msg=k)
    np.testing.assert_array_equal(got.frame_id, want.frame_id)
    raw = (tmp_path / "torch.pkl").read_bytes()
    assert b"LiDARInstance3DBoxes" in raw and b"_rebuild_tensor_v2" in raw and raw[:2] == b"\x80\x02"



def _waymo_sample_idx(gt):
    """(F,) waymo_converter sample_idx: 1 <segment:03d> <frame:03d>, segments by sorted context."""
    ctx = gt.frames["context_name"].tolist()
    order = sorted(set(ctx))
    out = np.zeros(gt.num_frames, dtype=np.int64)
    for c in order:
        rows = sorted((r for r in range(gt.num_frames) if ctx[r] == c), key=lambda r: gt.frames["timestamp_us"][r])
        for pos, r in enumerate(rows):
            out[r] = 1000000 + order.index(c) * 1000 + pos
    return out


def _waymo_v2_infos(gt):
    """Waymo v2 infos as 1.x waymo_converter.py writes them (bbox_3d float32, bottom centre;
    VEHICLE / PEDESTRIAN / CYCLIST only; no difficulty)."""
    sel = ("VEHICLE", "PEDESTRIAN", "CYCLIST")
    idx = _waymo_sample_idx(gt)
    data = []
    for f in range(gt.num_frames):
        sl = gt.frame_boxes(f)
        inst = []
        for k in range(sl.start, sl.stop):
            name = gt.meta.class_names[gt.boxes["label"][k]]
            if name not in sel or gt.boxes["num_points"][k] < 1:
                continue
            c, s, y = gt.boxes["center"][k], gt.boxes["size"][k], gt.boxes["yaw"][k]
            inst.append({"bbox_3d": np.array([c[0], c[1], c[2] - s[2] / 2, s[0], s[1], s[2], y]).astype(np.float32).tolist(),
                         "bbox_label_3d": sel.index(name), "bbox_label": sel.index(name), "num_lidar_pts": int(gt.boxes["num_points"][k]),
                         "group_id": len(inst) + 1, "camera_id": 0, "bbox": [0.0, 0.0, 0.0, 0.0]})
        data.append({"sample_idx": int(idx[f]), "timestamp": int(gt.frames["timestamp_us"][f]), "context_name": str(gt.frames["context_name"][f]),
                     "ego2global": gt.frames["ego_pose"][f], "images": {}, "lidar_points": {"lidar_path": f"{idx[f]}.bin", "num_pts_feats": 6},
                     "lidar_sweeps": [], "instances": inst})
    return {"data_list": data, "metainfo": {"dataset": "waymo", "version": "waymo_v1.4", "info_version": "mmdet3d_v1.4"}}


def test_waymo_infos_and_sample_idx_frames(tmp_path, capsys):
    from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions

    spec = SceneSpec(frames=6, gt_per_frame=12, pred_per_frame=20, seed=8)
    gt = synthetic_ground_truth(spec)
    ctx = np.array(["ctx_b", "ctx_a"] * 3)  # two segments, interleaved in the file
    gt = dataclasses.replace(gt, frames={**gt.frames, "context_name": ctx,
                                         "frame_id": np.array([f"{c}_{t}" for c, t in zip(ctx, gt.frames["timestamp_us"], strict=True)])})
    dataset.save(gt, tmp_path / "gt.npz")
    infos = tmp_path / "waymo_infos_val.pkl"
    infos.write_bytes(pickle.dumps(_waymo_v2_infos(gt), protocol=2))
    code, out, err = run(capsys, "convert", "infos", infos, "-o", tmp_path / "gt_infos.npz", "--json")
    assert code == 0, err
    assert json.loads(out)["layout"] == "mmdet3d_waymo_v2" and "detection_difficulty_level" in json.loads(out)["missing"][0]
    got = dataset.load(tmp_path / "gt_infos.npz")
    np.testing.assert_array_equal(got.frame_id, gt.frame_id)
    keep = np.isin(np.array(gt.meta.class_names)[gt.boxes["label"]], ["VEHICLE", "PEDESTRIAN", "CYCLIST"]) & (gt.boxes["num_points"] > 0)
    np.testing.assert_allclose(got.boxes["center"], gt.boxes["center"][keep], atol=1e-4)
    np.testing.assert_array_equal(got.boxes["label"], gt.boxes["label"][keep])
    np.testing.assert_array_equal(got.boxes["num_points"], gt.boxes["num_points"][keep])
    # results with sample_idx only: frames by waymo_converter's numbering (sorted segments), no infos needed
    preds = synthetic_predictions(gt, spec)
    names = {"VEHICLE": 0, "PEDESTRIAN": 1, "CYCLIST": 2}
    idx = _waymo_sample_idx(gt)
    frames = []
    for f in range(gt.num_frames):
        sl = preds.frame_boxes(f)
        lab = np.array(preds.meta.class_names)[preds.boxes["label"][sl]]
        m = np.isin(lab, list(names))
        c, s, y = preds.boxes["center"][sl][m], preds.boxes["size"][sl][m], preds.boxes["yaw"][sl][m]
        frames.append({"tensor": np.c_[c[:, :2], c[:, 2] - s[:, 2] / 2, s, y].astype(np.float32),
                       "scores": preds.boxes["score"][sl][m], "labels": np.array([names[n] for n in lab[m]]), "sample_idx": int(idx[f])})
    pkl = _dump(tmp_path / "results.pkl", frames[::-1])
    a = fpeval.read(pkl, gt=tmp_path / "gt.npz")
    np.testing.assert_array_equal(a.frame_id, gt.frame_id[::-1])
    b = fpeval.read(pkl, gt=tmp_path / "gt.npz", infos=infos)  # the same through the infos' sample_idx
    np.testing.assert_array_equal(b.frame_id, a.frame_id)
    # 0.x: no keys, entry i is the i-th info (sorted segments, frames in record order)
    order = np.argsort(idx)
    c = fpeval.read(_dump(tmp_path / "r0.pkl", [frames[r] for r in order], version="0.x"), gt=tmp_path / "gt.npz",
                    box_convention="1.x")
    np.testing.assert_array_equal(c.frame_id, gt.frame_id[order])
    np.testing.assert_array_equal(c.boxes["center"], fpeval.read(_dump(tmp_path / "r1.pkl", [frames[r] for r in order]),
                                                                 gt=tmp_path / "gt.npz").boxes["center"])
    # scored against the infos GT: as against the tables' GT without SIGN, 0-point boxes and the difficulty label
    bare = _drop(gt, ~keep)
    bare = dataclasses.replace(bare, boxes={**bare.boxes, "difficulty": np.zeros(bare.num_boxes, np.int8)})
    m_infos = fpeval.score(pkl, tmp_path / "gt_infos.npz").metrics["metrics"]
    assert fpeval.score(pkl, infos).metrics["metrics"] == m_infos  # the info pickle itself as the GT
    m_bare = fpeval.score(pkl, bare).metrics["metrics"]
    for cls in ("VEHICLE", "PEDESTRIAN", "CYCLIST"):
        for lvl in ("LEVEL_1", "LEVEL_2"):
            assert m_infos[cls][lvl]["AP"] == pytest.approx(m_bare[cls][lvl]["AP"], abs=1e-6), (cls, lvl)
    assert m_bare["VEHICLE"]["LEVEL_2"]["AP"] > 0.3


def test_a_framework_file_given_to_the_wrong_reader_is_named(nus, tmp_path, capsys):
    """The issue's first tries: an info pickle to convert det3d, a results.pkl to convert openpcdet."""
    gt, gt_path, _ = nus
    infos = tmp_path / "nus_info.pkl"
    infos.write_bytes(pickle.dumps(_v2_infos(gt), protocol=2))
    code, _, err = run(capsys, "convert", "det3d", infos, "--gt", gt_path, "-o", tmp_path / "x.npz")
    assert code == 1 and "is an mmdetection3d v2 info pickle" in err and "fpeval convert infos" in err
    res = _dump(tmp_path / "results.pkl", _mm_frames(gt))
    code, _, err = run(capsys, "convert", "openpcdet", res, "--gt", gt_path, "-o", tmp_path / "x.npz")
    assert code == 1 and "is an mmdetection3d 1.x results.pkl" in err and "not an OpenPCDet result.pkl" in err and "fpeval convert mmdet3d" in err
    assert not (tmp_path / "x.npz").exists()
