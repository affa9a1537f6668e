"""KITTI-format detections: a folder of ``<frame_id>.txt`` (label lines + score) <-> fpeval predictions.

Reading: one file per frame of the ground truth (a frame without a file has no detections; a
file of a frame the GT lacks is bad input), 16 fields a line. The camera fields are kept in
the ``kitti_*`` columns and the boxes also go to the LiDAR frame through the GT's calibration.

Writing (``fpeval export kitti``): one file per frame in the format OpenPCDet writes
(``%s -1 -1 %.4f`` + 2D box, ``h w l``, location, ry, score, four decimals), every frame of
the predictions, empty files included (the server wants all of them). Predictions without
camera columns (a LiDAR detector's output) get them from the frame's calibration first:
:func:`with_camera_columns`, OpenPCDet's ``generate_prediction_dicts``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from fpeval.atomic import _current_umask
from fpeval.converters.kitti_calib import calib_of_frame, image_boxes, lidar_alpha, lidar_to_camera
from fpeval.converters.kitti_labels import box_columns, parse_label_lines
from fpeval.dataset import Dataset, make_dataset, validate
from fpeval.errors import InputError
from fpeval.protocol_data import kitti_detection

CAMERA_COLUMNS = ("kitti_bbox", "kitti_alpha", "kitti_location", "kitti_dimensions", "kitti_rotation_y")


def _frame_calib(gt: Dataset, row: int, source: str):
    calib = calib_of_frame(gt.frames, row)
    if calib is None:
        raise InputError(source, f"frame '{gt.frame_id[row]}' has no KITTI calibration (convert the GT with "
                         "'fpeval convert kitti')", field="kitti_P2")
    return calib


def read_results(folder: str | Path, gt: Dataset) -> Dataset:
    """A folder of KITTI result files as predictions against ``gt`` (frames in GT order)."""
    base = Path(folder)
    if not base.is_dir():
        raise InputError(str(base), "not a folder of KITTI result files")
    if not any(base.glob("*.txt")):
        raise InputError(str(base), "holds no <frame_id>.txt result files")
    index = gt.frame_index()
    extra_files = sorted(p.stem for p in base.glob("*.txt") if p.stem not in index)
    if extra_files:
        raise InputError(str(base / f"{extra_files[0]}.txt"), "is not a frame of the ground truth", field="frame_id")
    names = gt.meta.class_names
    cols: dict[str, list[np.ndarray]] = {}
    counts = []
    for row, fid in enumerate(gt.frame_id.tolist()):
        p = base / f"{fid}.txt"
        text = p.read_text() if p.is_file() else ""
        rows = parse_label_lines(str(p), text, with_score=True)
        if np.isnan(rows["score"]).any():
            k = int(np.flatnonzero(np.isnan(rows["score"]))[0])
            raise InputError(str(p), "a detection needs a score (16th field)", field="score", row=k)
        b = box_columns(rows, _frame_calib(gt, row, str(p)), names, str(p))
        for k, v in b.items():
            cols.setdefault(k, []).append(v)
        counts.append(len(rows["name"]))
    boxes = {k: np.concatenate(v) for k, v in cols.items()}
    meta = replace(gt.meta, kind="pred", source=str(base), extra={"format": "kitti_results"},
                   allow_zero_size=bool((boxes["size"] == 0).any()))
    ds = make_dataset(meta, frames=dict(gt.frames), boxes=boxes,
                      frame_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))
    validate(ds, str(base))
    return ds


def with_camera_columns(pred: Dataset, gt: Dataset, source: str) -> tuple[Dataset, list[str]]:
    """``pred`` with the ``kitti_*`` camera columns derived from its LiDAR boxes where absent
    (location / dimensions / ry by the inverse calibration, the 2D box by projection clipped to
    the image, alpha as OpenPCDet); ``(dataset, notes)``."""
    if all(c in pred.boxes for c in CAMERA_COLUMNS) or pred.num_boxes == 0:
        return pred, []
    g_index = gt.frame_index()
    default_hw = tuple(kitti_detection()["default_image_shape_hw"])
    out = {c: np.zeros((pred.num_boxes, *s)) for c, s in (("kitti_bbox", (4,)), ("kitti_alpha", ()),
                                                           ("kitti_location", (3,)), ("kitti_dimensions", (3,)),
                                                           ("kitti_rotation_y", ()))}
    unknown_shape = 0
    for f, fid in enumerate(pred.frame_id.tolist()):
        sl = pred.frame_boxes(f)
        if sl.stop == sl.start:
            continue
        row = g_index.get(fid)
        if row is None:
            raise InputError(source, f"frame '{fid}' is not a frame of the ground truth", field="frame_id")
        calib = _frame_calib(gt, row, source)
        shape = tuple(int(v) for v in gt.frames["image_shape"][row]) if "image_shape" in gt.frames else (-1, -1)
        if shape[0] <= 0:
            shape = default_hw
            unknown_shape += 1
        center, size, yaw = pred.center[sl], pred.size[sl], pred.yaw[sl]
        loc, dims, ry = lidar_to_camera(center, size, yaw, calib)
        out["kitti_location"][sl] = loc
        out["kitti_dimensions"][sl] = dims
        out["kitti_rotation_y"][sl] = ry
        out["kitti_bbox"][sl] = image_boxes(loc, dims, ry, calib, shape)
        out["kitti_alpha"][sl] = lidar_alpha(center, ry)
    notes = [f"KITTI: camera boxes, 2D boxes and alpha of the {pred.num_boxes} LiDAR predictions derived through "
             "the GT's calibration (OpenPCDet's generate_prediction_dicts)"]
    if unknown_shape:
        notes.append(f"KITTI: {unknown_shape} frames have no image size (no image_2/ at conversion): 2D boxes "
                     f"clipped to {default_hw[1]} x {default_hw[0]} px")
    return replace(pred, boxes={**pred.boxes, **out}), notes


def write_results(pred: Dataset, out_dir: str | Path, gt: Dataset | None = None, name: str | None = None) -> list[Path]:
    """One ``<frame_id>.txt`` per frame of ``pred`` in ``out_dir`` (created; written to a
    temporary folder beside it and renamed, so a failure leaves nothing half-written).
    ``name``: how messages call ``pred`` (its path)."""
    name = name or pred.meta.source or "<predictions>"
    if pred.meta.dataset != "kitti":
        raise InputError(name, f"holds {pred.meta.dataset} data, not KITTI", field="meta.dataset")
    if pred.meta.kind != "pred":
        raise InputError(name, f"expected predictions (kind 'pred'), got kind '{pred.meta.kind}'", field="meta.kind")
    if not all(c in pred.boxes for c in CAMERA_COLUMNS):
        if gt is None:
            if calib_of_frame(pred.frames, 0) is None and pred.num_frames:
                raise InputError(name, "LiDAR predictions need the GT's calibration: pass --gt", field="kitti_bbox")
            gt = pred
        pred, _ = with_camera_columns(pred, gt, name)
    target = Path(out_dir)
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise InputError(str(target), "exists and is not an empty folder")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    names = np.asarray(pred.meta.class_names, dtype=str)
    b = pred.boxes
    written = []
    try:
        for f, fid in enumerate(pred.frame_id.tolist()):
            sl = pred.frame_boxes(f)
            lines = []
            for k in range(sl.start, sl.stop):
                x1, y1, x2, y2 = b["kitti_bbox"][k]
                h, w, length = b["kitti_dimensions"][k]
                x, y, z = b["kitti_location"][k]
                lines.append(f"{names[b['label'][k]]} -1 -1 {b['kitti_alpha'][k]:.4f} {x1:.4f} {y1:.4f} {x2:.4f} {y2:.4f} "
                             f"{h:.4f} {w:.4f} {length:.4f} {x:.4f} {y:.4f} {z:.4f} {b['kitti_rotation_y'][k]:.4f} "
                             f"{b['score'][k]:.4f}\n")
            (tmp / f"{fid}.txt").write_text("".join(lines))
            written.append(target / f"{fid}.txt")
        os.chmod(tmp, 0o777 & ~_current_umask())
        if target.exists():
            target.rmdir()
        os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return written

