"""Generated KITTI folders (label_2 / calib / ImageSets / image_2 headers) and result folders."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from fpeval.metrics.kitti.data import KittiBoxes

# a typical KITTI object calibration (values of the kind every training frame has)
P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]])
R0 = np.array([[0.9999239, 0.00983776, -0.007445048], [-0.009869795, 0.9999421, -0.004278459],
               [0.007402527, 0.004351614, 0.9999631]])
TR = np.array([[0.007533745, -0.9999714, -0.000616602, -0.004069766], [0.01480249, 0.0007280733, -0.9998902, -0.07631618],
               [0.9998621, 0.00752379, 0.01480755, -0.2717806]])


def calib_text(p2: np.ndarray = P2) -> str:
    fmt = lambda m: " ".join(f"{v:.12e}" for v in np.asarray(m).ravel())  # noqa: E731
    return (f"P0: {fmt(P2)}\nP1: {fmt(P2)}\nP2: {fmt(p2)}\nP3: {fmt(P2)}\nR0_rect: {fmt(R0)}\n"
            f"Tr_velo_to_cam: {fmt(TR)}\nTr_imu_to_velo: {fmt(TR)}\n")


def label_line(name, trunc, occ, alpha, bbox, cam, score=None) -> str:
    x, y, z, length, h, w, ry = cam
    s = (f"{name} {trunc:.2f} {int(occ)} {alpha:.2f} {bbox[0]:.2f} {bbox[1]:.2f} {bbox[2]:.2f} {bbox[3]:.2f} "
         f"{h:.2f} {w:.2f} {length:.2f} {x:.2f} {y:.2f} {z:.2f} {ry:.2f}")
    return s + (f" {score:.4f}" if score is not None else "") + "\n"


def png_header(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))


def write_root(root: Path, gt: KittiBoxes, split: str = "val", images: bool = True) -> list[str]:
    """``root``/training with label_2, calib (+ image_2 PNG headers) and ``root``/ImageSets/``split``.txt."""
    tr = root / "training"
    for d in ("label_2", "calib", "image_2"):
        (tr / d).mkdir(parents=True, exist_ok=True)
    ids = [f"{i:06d}" for i in range(gt.num_frames)]
    for f, fid in enumerate(ids):
        s, e = gt.offsets[f], gt.offsets[f + 1]
        lines = [label_line(gt.names[k], gt.truncated[k], gt.occluded[k], gt.alpha[k], gt.bbox[k], gt.cam[k])
                 for k in range(s, e)]
        (tr / "label_2" / f"{fid}.txt").write_text("".join(lines))
        (tr / "calib" / f"{fid}.txt").write_text(calib_text())
        if images:
            (tr / "image_2" / f"{fid}.png").write_bytes(png_header(1242, 375))
    (root / "ImageSets").mkdir(exist_ok=True)
    (root / "ImageSets" / f"{split}.txt").write_text("\n".join(ids) + "\n")
    return ids


def write_results_folder(folder: Path, dt: KittiBoxes) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for f in range(dt.num_frames):
        s, e = dt.offsets[f], dt.offsets[f + 1]
        lines = [label_line(dt.names[k], -1, -1, dt.alpha[k], dt.bbox[k], dt.cam[k], dt.score[k]) for k in range(s, e)]
        (folder / f"{f:06d}.txt").write_text("".join(lines))


def rounded(b: KittiBoxes, score_decimals: int = 4) -> KittiBoxes:
    """``b`` as the label files hold it (two decimals; scores four)."""
    return KittiBoxes(b.offsets, b.names, np.round(b.bbox, 2), np.round(b.alpha, 2), np.round(b.cam, 2),
                      np.round(b.score, score_decimals), np.round(b.truncated, 2), b.occluded)


def datasets(gt: KittiBoxes, dt: KittiBoxes):
    """``(gt, pred)`` fpeval Datasets of generated boxes (frame ids ``000000``..., the fixed calibration)."""
    from fpeval.converters.kitti_calib import Calib
    from fpeval.converters.kitti_labels import box_columns, calib_columns, type_names
    from fpeval.dataset import Meta, make_dataset

    calib = Calib(P2, R0, TR)
    names = type_names()
    ids = np.array([f"{i:06d}" for i in range(gt.num_frames)])
    frames = {"frame_id": ids, "lidar_path": np.array([f"velodyne/{i}.bin" for i in ids]),
              "image_shape": np.tile([375, 1242], (len(ids), 1)), **calib_columns([calib] * len(ids))}
    out = []
    for b, kind in ((gt, "gt"), (dt, "pred")):
        rows = {"name": b.names, "truncated": b.truncated, "occluded": b.occluded.astype(np.float64), "alpha": b.alpha,
                "bbox": b.bbox, "dimensions": b.cam[:, [4, 5, 3]], "location": b.cam[:, :3], "rotation_y": b.cam[:, 6],
                "score": b.score}
        cols = box_columns(rows, calib, names, "<generated>")
        if kind == "gt":
            cols.pop("score")
        meta = Meta(kind=kind, dataset="kitti", box_frame="lidar", class_names=names, source="<generated>",
                    allow_zero_size=bool((cols["size"] == 0).any()))
        out.append(make_dataset(meta, frames=frames, boxes=cols, frame_offsets=b.offsets))
    return out[0], out[1]
