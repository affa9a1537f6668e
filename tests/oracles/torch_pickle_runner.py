"""Writes a Det3D prediction.pkl with real torch, run in the torch oracle venv (never imports fpeval).

  det3d IN.npz OUTDIR
      IN.npz holds ``tokens`` (F,) and per frame i ``{i}_box3d_lidar``, ``{i}_scores``,
      ``{i}_label_preds``. Writes, from torch tensors built from them (odd frames' boxes as a
      non-contiguous transposed view, scores as a slice at a storage offset):
      ``plain.pkl`` (``pickle.dump`` as tools/dist_test.py's save_pred), ``zip.pth``
      (``torch.save``) and ``legacy.pth`` (``torch.save(..., _use_new_zipfile_serialization=False)``).
  mmdet3d IN.npz OUT.pkl
      IN.npz holds ``n`` and per entry i ``{i}_tensor`` (N, 9) float32, ``{i}_scores``,
      ``{i}_labels``, ``{i}_sample_idx``, ``{i}_lidar_path``. Writes an mmdetection3d 1.x
      results.pkl as ``mmengine.dump`` does (``pickle.dump(..., protocol=2)``) of
      ``Det3DDataSample.to_dict()`` entries holding real torch tensors. mmdetection3d itself is
      not installed: a module ``mmdet3d.structures.bbox_3d.lidar_box3d`` with a plain
      ``LiDARInstance3DBoxes`` class (``__init__`` as mmdetection3d's: ``box_dim``, ``with_yaw``,
      ``tensor``) and an ``IntEnum`` ``Box3DMode`` stand in, which pickle by the same opcodes.
"""

from __future__ import annotations

import pickle
import sys
from pathlib import Path

import numpy as np
import torch


def det3d(src: str, outdir: str) -> None:
    data = np.load(src)
    out = {}
    for i, token in enumerate(data["tokens"].tolist()):
        boxes = torch.from_numpy(data[f"{i}_box3d_lidar"].copy())
        if i % 2 and len(boxes):
            boxes = boxes.t().contiguous().t()  # same values, stride (1, N)
        scores = torch.cat([torch.zeros(2, dtype=torch.float32), torch.from_numpy(data[f"{i}_scores"].copy())])[2:]
        out[token] = {"box3d_lidar": boxes, "scores": scores,
                      "label_preds": torch.from_numpy(data[f"{i}_label_preds"].copy()),
                      "metadata": {"image_prefix": Path("data/nuScenes"), "num_point_features": 5, "token": token}}
    d = Path(outdir)
    with open(d / "plain.pkl", "wb") as f:
        pickle.dump(out, f)
    torch.save(out, d / "zip.pth")
    torch.save(out, d / "legacy.pth", _use_new_zipfile_serialization=False)


def mmdet3d(src: str, out_path: str) -> None:
    import enum
    import types

    pkg = "mmdet3d.structures.bbox_3d"
    parts = pkg.split(".")
    for i in range(len(parts)):
        name = ".".join(parts[: i + 1])
        sys.modules.setdefault(name, types.ModuleType(name))
    box_mod = types.ModuleType(f"{pkg}.lidar_box3d")

    class LiDARInstance3DBoxes:
        def __init__(self, tensor, box_dim=7, with_yaw=True):
            tensor = torch.as_tensor(tensor, dtype=torch.float32)
            self.box_dim, self.with_yaw, self.tensor = box_dim, with_yaw, tensor.clone()

    LiDARInstance3DBoxes.__module__ = box_mod.__name__
    LiDARInstance3DBoxes.__qualname__ = "LiDARInstance3DBoxes"
    box_mod.LiDARInstance3DBoxes = LiDARInstance3DBoxes
    mode_mod = types.ModuleType(f"{pkg}.box_3d_mode")
    box_mode = enum.IntEnum("Box3DMode", {"LIDAR": 0, "CAM": 1, "DEPTH": 2})
    box_mode.__module__ = mode_mod.__name__
    mode_mod.Box3DMode = box_mode
    sys.modules.update({box_mod.__name__: box_mod, mode_mod.__name__: mode_mod})
    data = np.load(src)
    results = []
    for i in range(int(data["n"])):
        t = torch.from_numpy(data[f"{i}_tensor"].copy())
        boxes = LiDARInstance3DBoxes(t, box_dim=t.shape[1])
        if i % 2 and len(t):
            boxes.tensor = boxes.tensor.t().contiguous().t()  # a non-contiguous view
        results.append({"sample_idx": int(data[f"{i}_sample_idx"]), "lidar_path": str(data[f"{i}_lidar_path"]),
                        "box_type_3d": LiDARInstance3DBoxes, "box_mode_3d": box_mode.LIDAR, "num_pts_feats": 5,
                        "pcd_rotation": torch.eye(3), "flip": False,
                        "pred_instances_3d": {"bboxes_3d": boxes, "scores_3d": torch.from_numpy(data[f"{i}_scores"].copy()),
                                              "labels_3d": torch.from_numpy(data[f"{i}_labels"].copy())},
                        "pred_instances": {}})
    with open(out_path, "wb") as f:
        pickle.dump(results, f, protocol=2)


if __name__ == "__main__":
    if sys.argv[1] == "det3d":
        det3d(sys.argv[2], sys.argv[3])
    elif sys.argv[1] == "mmdet3d":
        mmdet3d(sys.argv[2], sys.argv[3])
    else:
        raise SystemExit(f"unknown mode {sys.argv[1]}")
