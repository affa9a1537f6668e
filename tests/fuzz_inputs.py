"""Small valid inputs of every format fpeval reads, written at test time (no committed blobs),
and the helpers the fuzz tests share: the in-process CLI runner and the one-line checks."""

from __future__ import annotations

import pickle
import traceback
from pathlib import Path

import numpy as np

from fpeval import dataset
from tests.waymo_lidar_data import dbl as f64  # the protobuf writers, shared
from tests.waymo_lidar_data import ld
from tests.waymo_lidar_data import vint as vi


def run(capsys, *args: object) -> tuple[int, str, str]:
    """``fpeval ARGS`` in-process; an exception escaping the entry point is returned as exit
    code -1 with its traceback on stderr (a crash, never a valid outcome)."""
    from fpeval.cli import main

    capsys.readouterr()
    try:
        main([str(a) for a in args])
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # noqa: BLE001 - a crash is what the fuzzers look for
        out, err = capsys.readouterr()
        return -1, out, err + traceback.format_exc()
    out, err = capsys.readouterr()
    return code, out, err


def make_frame(ctx: str = "seg", ts: int = 5, n_labels: int = 1, pose: np.ndarray | None = None) -> bytes:
    """A Waymo Frame (context, timestamp, pose, laser_labels) by its official field numbers."""
    pose = np.eye(4) if pose is None else pose
    transform = b"".join(f64(1, float(v)) for v in pose.ravel())
    labels = b""
    for k in range(n_labels):
        box = b"".join(f64(i + 1, v) for i, v in enumerate((1.0 + k, 2.0, 0.5, 2.0, 4.0, 1.5, 0.1)))
        labels += ld(6, ld(1, box) + vi(3, 1) + ld(4, f"id{k}".encode()) + vi(7, 10))
    return ld(1, ld(1, ctx.encode())) + vi(2, ts) + ld(3, transform) + labels + ld(4, b"\xff" * 64)


def make_scenario() -> bytes:
    """A Waymo motion ``Scenario`` (scenario.proto): timestamps_seconds = 1 (repeated double),
    tracks = 2, scenario_id = 5, sdc_track_index = 6, current_time_index = 10."""
    track = vi(1, 7) + vi(2, 1) + ld(3, f64(1, 1.0) + f64(2, 2.0))
    return f64(1, 0.0) + f64(1, 0.1) + ld(2, track) + ld(5, b"abcdef0123456789") + vi(6, 0) + vi(10, 1)


def write_members(path: Path, members: dict[str, np.ndarray]) -> None:
    """An npz of ``members`` as given (no validation)."""
    with open(path, "wb") as fh:
        np.savez(fh, **members)


def members_of(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned",))


def evil_pickle() -> bytes:
    return pickle.dumps({"x": _Evil()})


def build_inputs(d: Path) -> dict[str, Path]:
    """Good inputs of every format in ``d``."""
    from fpeval.converters.nuscenes_results import read_results
    from fpeval.converters.nuscenes_tables import convert_tables
    from fpeval.converters.waymo_objects import write_objects
    from fpeval.converters.waymo_tfrecord import tfrecord_frame
    from fpeval.demo.model import seeded_weights
    from fpeval.model.config import load_config
    from fpeval.model.weights_npz import export_fused
    from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions
    from fpeval.synthetic_nuscenes import (
        NuScenesSpec,
        ResultsSpec,
        synthetic_results,
        write_dataroot,
        write_results,
    )

    f: dict[str, Path] = {}
    spec = SceneSpec(frames=3, gt_per_frame=4, pred_per_frame=6, seed=5)
    gt = synthetic_ground_truth(spec)
    f["gt"], f["pred"], f["objects"] = d / "gt.npz", d / "pred.npz", d / "pred.bin"
    dataset.save(gt, f["gt"])
    dataset.save(synthetic_predictions(gt, spec), f["pred"])
    write_objects(dataset.load(f["pred"]), f["objects"])
    f["tfrecord"] = d / "seg.tfrecord"
    f["tfrecord"].write_bytes(b"".join(tfrecord_frame(make_frame("seg", 5 + k, 2)) for k in range(2)))

    f["dataroot"] = d / "nuscenes"
    nspec = NuScenesSpec(version="v1.0-mini", scenes={"mini_val": 1, "mini_train": 1}, samples_per_scene=2,
                         annotations_per_sample=4, sweeps=2, seed=2)
    write_dataroot(f["dataroot"], nspec)
    ngt = convert_tables(f["dataroot"], "v1.0-mini", "mini_val", parallel=False)
    f["nus_gt"], f["nus_results"], f["nus_pred"] = d / "nus_gt.npz", d / "nus_results.json", d / "nus_pred.npz"
    dataset.save(ngt, f["nus_gt"])
    write_results(f["nus_results"], synthetic_results(ngt, ResultsSpec(seed=2)))
    dataset.save(read_results(f["nus_results"], ngt), f["nus_pred"])

    f["det3d_pkl"], f["pcdet_pkl"] = d / "prediction.pkl", d / "result.pkl"
    f["det3d_pkl"].write_bytes(pickle.dumps({str(t): {"box3d_lidar": np.array([[1, 2, 0, 2, 4, 1.5, 0, 0, 0.1]], np.float32),
                                                     "scores": np.array([0.5], np.float32),
                                                     "label_preds": np.array([0], np.int64)} for t in ngt.frame_id}))
    f["pcdet_pkl"].write_bytes(pickle.dumps([{"name": np.array(["Vehicle"]), "score": np.array([0.5], np.float32),
                                              "boxes_lidar": np.array([[1, 2, 0, 4, 2, 1.5, 0.1]], np.float32),
                                              "frame_id": "x", "metadata": {"context_name": str(gt.frames["context_name"][0]),
                                                                            "timestamp_micros": int(gt.frames["timestamp_us"][0])}}]))
    from tests.pickle_writers import mmdet3d_results

    f["mmdet3d_pkl"], f["infos_pkl"] = d / "results.pkl", d / "infos.pkl"
    f["mmdet3d_pkl"].write_bytes(mmdet3d_results([{"tensor": np.array([[1, 2, 0, 4, 2, 1.5, 0.1, 0, 0]], np.float32),
                                                   "scores": np.array([0.5]), "labels": np.array([0]), "sample_idx": i,
                                                   "lidar_path": str(ngt.frames["lidar_path"][i])} for i in range(ngt.num_frames)]))
    f["infos_pkl"].write_bytes(pickle.dumps([{"lidar_path": f"data/nuScenes/{ngt.frames['lidar_path'][i]}", "token": str(t),
                                              "sweeps": [], "ref_from_car": np.eye(4), "car_from_global": np.eye(4),
                                              "timestamp": 1.5 + i, "gt_boxes": np.array([[1, 2, 0, 2, 4, 1.5, 0, 0, 0.1]]),
                                              "gt_names": np.array(["car"])} for i, t in enumerate(ngt.frame_id)]))
    cfg = load_config("tiny")
    f["model"] = d / "model.npz"
    export_fused(f["model"], seeded_weights(cfg), cfg)
    f["checkpoint"] = d / "ckpt.pth"
    f["checkpoint"].write_bytes(pickle.dumps({"state_dict": {"w": np.zeros(3, np.float32)}}))
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform(-20, 20, (400, 3)), rng.uniform(0, 255, (400, 1)), np.zeros((400, 1))], 1)
    f["points_bin"], f["points_npy"] = d / "scan.bin", d / "scan.npy"
    pts.astype(np.float32).tofile(f["points_bin"])
    np.save(f["points_npy"], pts[:, :4].astype(np.float32))
    return f
