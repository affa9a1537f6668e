"""Writes a Det3D prediction.pkl with real torch, run in the torch oracle venv (never imports fpeval).

  det3d IN.npz OUTDIR
      IN.npz holds ``tokens`` (F,) and per frame i ``{i}_box3d_lidar``, ``{i}_scores``,
      ``{i}_label_preds``. Writes, from torch tensors built from them (odd frames' boxes as a
      non-contiguous transposed view, scores as a slice at a storage offset):
      ``plain.pkl`` (``pickle.dump`` as tools/dist_test.py's save_pred), ``zip.pth``
      (``torch.save``) and ``legacy.pth`` (``torch.save(..., _use_new_zipfile_serialization=False)``).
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


if __name__ == "__main__":
    if sys.argv[1] != "det3d":
        raise SystemExit(f"unknown mode {sys.argv[1]}")
    det3d(sys.argv[2], sys.argv[3])
