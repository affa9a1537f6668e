"""mmdetection3d ``results.pkl`` (``tools/test.py --out``) -> fpeval predictions, without torch.

Two layouts, both written by ``mmcv.dump`` / ``mmengine.dump`` (``pickle`` protocol 2):

* **0.x** (``single_gpu_test``; 0.x and 1.0.0rc*): a list in dataset order, one entry per
  sample, ``{'pts_bbox': {'boxes_3d', 'scores_3d', 'labels_3d'}}`` (multi-modal / CenterPoint
  style) or the inner dict itself (single-stage detectors). No frame key: entry ``i`` is the
  dataset's ``i``-th info. nuScenes: the 0.x dataset sorts its infos by timestamp, so entry
  ``i`` is the GT's ``i``-th frame by timestamp; Waymo: the infos' order, segments of the
  sorted tfrecord list then frames in record order.
* **1.x** (mmengine ``DumpResults``): a list of ``Det3DDataSample.to_dict()``: metainfo
  (``sample_idx``, ``lidar_path``, on Waymo ``context_name`` and ``timestamp``, ``box_type_3d``,
  ``box_mode_3d``...) and ``pred_instances_3d`` ``{'bboxes_3d', 'scores_3d', 'labels_3d'}``.
  Frames by ``token``, else (Waymo) ``context_name`` + ``timestamp``, else the ``lidar_path``
  file name, else ``sample_idx`` through the infos pickle it ran on (``infos=``), else (Waymo)
  ``sample_idx`` = ``<prefix><segment:03d><frame:03d>`` of ``waymo_converter.py`` (segment ``i``
  of the sorted tfrecord list, i.e. of the GT's sorted context names, frame by timestamp).

``LiDARInstance3DBoxes`` is rebuilt from its pickled state (``tensor``, ``box_dim``,
``with_yaw``): the tensor is already bottom-centred (``origin`` was applied when the boxes were
made and is not stored). Camera / Depth boxes are refused. Conventions, as mmdetection3d's own
writers: 1.x (and 1.0.0rc*) ``[x, y, z_bottom, dx, dy, dz, yaw, (vx, vy)]``, dx along the
heading; 0.x (< 1.0.0rc0) ``[x, y, z_bottom, w, l, h, yaw, (vx, vy)]`` with the nuScenes yaw
``-yaw - pi/2``. nuScenes (``output_to_nusc_box`` + ``lidar_nusc_box_to_global``): gravity
centre, lidar -> ego, **boxes beyond the class range in the ego frame dropped**, ego -> global,
attributes by its rule. Waymo (``Prediction2Waymo``): gravity centre, boxes stay in the vehicle
frame, ``length = dx``, ``width = dy``, heading in [-pi, pi).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fpeval import protocol_data, torchpickle
from fpeval.converters.framework_pickles import (
    FrameBoxes,
    WaymoFrames,
    array,
    build_predictions,
    check_gt,
    load_pickle,
    model_label_map,
    same_length,
)
from fpeval.dataset import Dataset
from fpeval.errors import InputError

#: the class order of mmdetection3d's datasets (``NuScenesDataset.METAINFO`` / 0.x ``CLASSES``;
#: ``WaymoDataset``), what ``labels_3d`` index
NUSCENES_CLASSES = ("car", "truck", "trailer", "bus", "construction_vehicle", "bicycle", "motorcycle",
                    "pedestrian", "traffic_cone", "barrier")
WAYMO_CLASSES = ("Car", "Pedestrian", "Cyclist")
#: ``Prediction2Waymo.k2w_cls_map``: mmdetection3d's Waymo names -> Waymo types
WAYMO_NAMES = {"Car": "VEHICLE", "Pedestrian": "PEDESTRIAN", "Cyclist": "CYCLIST", "Sign": "SIGN"}
CONVENTIONS = ("0.x", "1.x")
_BOX_KEYS = ("bboxes_3d", "scores_3d", "labels_3d")


def layout(obj: object) -> str | None:
    """``"1.x"``, ``"0.x"`` or None: which mmdetection3d results layout ``obj`` is."""
    if not isinstance(obj, list) or not obj or not all(isinstance(e, dict) for e in obj):
        return None
    if all(isinstance(e.get("pred_instances_3d"), dict) for e in obj):
        return "1.x"
    if all(isinstance(e.get("pts_bbox"), dict) or "boxes_3d" in e for e in obj):
        return "0.x"
    return None


def _boxes_tensor(path: str, boxes: Any, where: str) -> np.ndarray:
    """The (N, box_dim) tensor of a pickled ``LiDARInstance3DBoxes`` (others refused)."""
    if not isinstance(boxes, torchpickle.PickledObject) or boxes.state is None:
        got = type(boxes).__name__ if not isinstance(boxes, torchpickle.PickledObject) else boxes.global_name
        raise InputError(path, f"expected a LiDARInstance3DBoxes, got {got}", field=where)
    cls = type(boxes).__name__
    if cls != "LiDARInstance3DBoxes":
        raise InputError(path, f"{cls} are not read: fpeval scores LiDAR boxes (LiDARInstance3DBoxes) only; "
                               "a camera / depth model's results need mmdetection3d's own conversion", field=where)
    state = boxes.state
    for k in ("tensor", "box_dim"):
        if k not in state:
            raise InputError(path, f"LiDARInstance3DBoxes without '{k}'", field=where)
    box_dim = state["box_dim"]
    tensor = array(path, state["tensor"], f"{where}.tensor", (7, 9), "float") if isinstance(box_dim, int) and box_dim in (7, 9) \
        else None
    if tensor is None:
        raise InputError(path, f"box_dim {box_dim!r}, expected 7 or 9", field=where)
    if tensor.shape[1] != box_dim:
        raise InputError(path, f"tensor of {tensor.shape[1]} columns but box_dim {box_dim}", field=f"{where}.tensor")
    if state.get("with_yaw", True) is False:
        raise InputError(path, "boxes without yaw (with_yaw=False) are axis-aligned depth boxes, not LiDAR detections", field=where)
    return np.asarray(state["tensor"], dtype=np.float32)[:, :box_dim]


def to_fpeval_columns(tensor: np.ndarray, convention: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """mmdetection3d LiDAR boxes (K, 7|9) float32 -> fpeval ``center`` (gravity centre), ``size``
    (l, w, h), ``yaw`` (angle of the length axis, CCW, lidar frame) and ``velocity`` (K, 2), float64.

    The gravity centre is ``z + h / 2`` in float32 as ``BaseInstance3DBoxes.gravity_center``.
    """
    t = np.asarray(tensor, dtype=np.float32)
    center = t[:, :3].copy()
    center[:, 2] = t[:, 2] + t[:, 5] * np.float32(0.5)
    velocity = t[:, 7:9].astype(np.float64) if t.shape[1] == 9 else np.full((len(t), 2), np.nan)
    t64 = t.astype(np.float64)
    if convention == "1.x":
        size, yaw = t64[:, 3:6].copy(), t64[:, 6].copy()
    else:  # 0.x: dims (w, l, h), yaw of the old LiDAR convention; the nuScenes box yaw is -yaw - pi/2
        size, yaw = t64[:, [4, 3, 5]], -t64[:, 6] - np.pi / 2
    return center.astype(np.float64), size, yaw, velocity


def limit_period_f32(val: np.ndarray, offset: float = 0.5, period: float = 2 * np.pi) -> np.ndarray:
    """mmdetection3d ``limit_period`` on a float32 tensor: ``val - floor(val / period + offset) * period``
    with the scalars in float32 (torch's type promotion), (K,) float32."""
    v = np.asarray(val, dtype=np.float32)
    p, o = np.float32(period), np.float32(offset)
    return (v - np.floor(v / p + o) * p).astype(np.float32)


def _entry_boxes(path: str, entry: Mapping[str, Any], i: int, lay: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    where = f"[{i}]"
    if lay == "1.x":
        inst, where = entry["pred_instances_3d"], f"[{i}].pred_instances_3d"
        keys = _BOX_KEYS
    else:
        inst = entry["pts_bbox"] if isinstance(entry.get("pts_bbox"), dict) else entry
        where = f"[{i}].pts_bbox" if inst is not entry else where
        keys = ("boxes_3d", "scores_3d", "labels_3d")
    for k in keys:
        if k not in inst:
            raise InputError(path, f"missing key '{k}' (keys: {', '.join(map(str, inst))})", field=where)
    tensor = _boxes_tensor(path, inst[keys[0]], f"{where}.{keys[0]}")
    scores = array(path, inst[keys[1]], f"{where}.{keys[1]}", None, "float")
    labels = array(path, inst[keys[2]], f"{where}.{keys[2]}", None, "int")
    same_length(path, where, **{keys[0]: tensor, keys[1]: scores, keys[2]: labels})
    return tensor, scores, labels


# ---- frames -----------------------------------------------------------------------------------
class FrameResolver:
    """GT row of a results entry, by the keys it carries (see the module docstring)."""

    def __init__(self, path: str, gt: Dataset, infos: Dataset | None, sample_idx: Sequence[int] | None) -> None:
        self.path, self.gt = path, gt
        self.index = gt.frame_index()
        self.nuscenes = gt.meta.dataset == "nuscenes"
        lp = gt.frames.get("lidar_path")
        self.by_lidar = {Path(str(p)).name: r for r, p in enumerate(lp.tolist())} if lp is not None else {}
        self.by_lidar.pop("", None)
        self.infos_ids = None
        if infos is not None:
            ids = infos.frame_id.tolist()
            keys = list(sample_idx) if sample_idx is not None else list(range(len(ids)))
            self.infos_ids = dict(zip(keys, ids, strict=True))
        self._positions: list[int] | None = None
        self._waymo: WaymoFrames | None = None

    def waymo_frames(self) -> WaymoFrames:
        if self._waymo is None:
            self._waymo = WaymoFrames.of(self.gt)
        return self._waymo

    def positions(self, n: int) -> list[int]:
        """GT rows in the 0.x dataset order (entry ``i`` -> row)."""
        if self._positions is None:
            gt = self.gt
            if self.infos_ids is not None:
                ids = [self.infos_ids[k] for k in sorted(self.infos_ids)]
                rows = [self.index.get(f) for f in ids]
                if None in rows:
                    raise InputError(self.path, f"infos frame '{ids[rows.index(None)]}' is not a frame of the ground truth")
                self._positions = [r for r in rows if r is not None]
            elif self.nuscenes:
                self._positions = np.argsort(gt.frames["timestamp_us"], kind="stable").tolist()
            else:
                wf = self.waymo_frames()
                self._positions = [r for c in wf.contexts for r in wf.by_context[c]]
        if len(self._positions) != n:
            raise InputError(self.path, f"0.x results hold no frame keys, so entry i is the i-th sample of the test set: "
                                        f"{n} entries but {len(self._positions)} frames in the ground truth "
                                        "(pass the infos pickle the test ran on: --infos)")
        return self._positions

    def row(self, entry: Mapping[str, Any], i: int, n: int, lay: str) -> int:
        if lay == "0.x":
            return self.positions(n)[i]
        token = entry.get("token")
        if isinstance(token, str) and token in self.index:
            return self.index[token]
        ctx, ts = entry.get("context_name"), entry.get("timestamp")
        if not self.nuscenes and isinstance(ctx, str) and isinstance(ts, (int, np.integer)):
            r = self.index.get(f"{ctx}_{int(ts)}")
            if r is not None:
                return r
        lidar = entry.get("lidar_path")
        if isinstance(lidar, str) and Path(lidar).name in self.by_lidar:
            return self.by_lidar[Path(lidar).name]
        idx = entry.get("sample_idx")
        if self.infos_ids is not None and isinstance(idx, int) and idx in self.infos_ids:
            r = self.index.get(self.infos_ids[idx])
            if r is not None:
                return r
        if not self.nuscenes and self.infos_ids is None and isinstance(idx, int) and idx >= 0:
            # waymo_converter: sample_idx = <prefix><segment:03d><frame:03d>, segments of the sorted tfrecord list
            wf = self.waymo_frames()
            seg, pos = (idx // 1000) % 1000, idx % 1000
            r = wf.at(wf.contexts[seg], pos) if seg < len(wf.contexts) else None
            if r is not None:
                return r
        have = ", ".join(k for k in ("token", "context_name", "timestamp", "lidar_path", "sample_idx") if k in entry) or "none"
        hint = "" if self.infos_ids is not None else "; with only sample_idx, pass the infos pickle the test ran on (--infos)"
        raise InputError(self.path, f"not a frame of the ground truth (frame keys: {have}){hint}", field=f"[{i}]")


# ---- reading ----------------------------------------------------------------------------------
def read_results_pkl(path: str | Path, gt: Dataset, class_names: Sequence[str] | None = None, gt_path: str | None = None,
                     obj: object = None, infos: Dataset | None = None, sample_idx: Sequence[int] | None = None,
                     convention: str | None = None) -> Dataset:
    """Read an mmdetection3d ``results.pkl`` against ``gt``; frames in file order.

    ``class_names``: the model's class order (default: mmdetection3d's dataset classes);
    ``infos`` / ``sample_idx``: the infos pickle the test ran on, as read by
    :func:`fpeval.converters.framework_infos.read_infos` (resolves ``sample_idx`` and the 0.x
    order); ``convention``: ``"0.x"`` or ``"1.x"`` box convention of a 0.x-layout file (default
    ``"0.x"``; files of 1.0.0rc* need ``"1.x"``); the 1.x layout is always ``"1.x"``.
    """
    p = str(path)
    check_gt(gt, gt_path)
    if obj is None:
        obj = load_pickle(p, "mmdetection3d results.pkl")
    lay = layout(obj)
    if lay is None:
        raise InputError(p, "expected a list of per-sample results ({'pts_bbox': {...}} of 0.x or "
                            "{'pred_instances_3d': {...}} of 1.x: mmdetection3d tools/test.py --out)")
    if convention is not None and convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {', '.join(CONVENTIONS)}, got {convention!r}")
    conv = "1.x" if lay == "1.x" else (convention or "0.x")
    nuscenes = gt.meta.dataset == "nuscenes"
    default = NUSCENES_CLASSES if nuscenes else WAYMO_CLASSES
    model = tuple(class_names) if class_names else default
    source = "--classes" if class_names else "mmdetection3d's dataset classes"
    lab_map = model_label_map(p, [WAYMO_NAMES.get(c, c) if not nuscenes else c for c in model], gt.meta.class_names, source)
    resolver = FrameResolver(p, gt, infos, sample_idx)
    ranges = protocol_data.load("detection_cvpr_2019")["class_range"] if nuscenes else None
    frames: list[FrameBoxes] = []
    seen: set[int] = set()
    dropped = 0
    for i, entry in enumerate(obj):
        tensor, scores, labels = _entry_boxes(p, entry, i, lay)
        bad = (labels < 0) | (labels >= len(model))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise InputError(p, f"label {labels[k]} outside the model's {len(model)} classes ({source})", field=f"[{i}].labels_3d", row=k)
        row = resolver.row(entry, i, len(obj), lay)
        if row in seen:
            raise InputError(p, f"a second entry for ground-truth frame {gt.frame_id[row]}", field=f"[{i}]")
        seen.add(row)
        if not nuscenes:
            # WaymoMetric.process: bboxes_3d.limit_yaw(offset=0.5, period=2 pi), in float32, before writing
            tensor = tensor.copy()
            tensor[:, 6] = limit_period_f32(tensor[:, 6])
        center, size, yaw, vel = to_fpeval_columns(tensor, conv)
        gt_labels = lab_map[labels]
        if ranges is not None and len(center):
            # lidar_nusc_box_to_global: boxes beyond the class range (xy radius in the ego frame) are not written
            t = gt.frames["lidar_to_ego"][row]
            ego_xy = (center @ t[:3, :3].T + t[:3, 3])[:, :2]
            limit = np.array([ranges[gt.meta.class_names[g]] for g in gt_labels.tolist()], dtype=np.float64)
            keep = ~(np.linalg.norm(ego_xy, axis=1) > limit)
            dropped += int((~keep).sum())
            center, size, yaw, vel, scores, gt_labels = center[keep], size[keep], yaw[keep], vel[keep], scores[keep], gt_labels[keep]
        raw = np.concatenate([center, size, yaw[:, None], vel], axis=1)
        frames.append(FrameBoxes(row, raw, scores.astype(np.float32).astype(np.float64), gt_labels))
    notes = []
    if lay == "0.x":
        notes.append(f"mmdetection3d 0.x results: boxes read in the {conv} box convention"
                     + (" (files of v1.0.0rc* use the 1.x one: --box-convention 1.x)" if conv == "0.x" else "")
                     + "; entry i is the i-th sample of the test set")
    if dropped:
        notes.append(f"{dropped} boxes beyond their class range (ego frame) dropped, as mmdetection3d's "
                     "lidar_nusc_box_to_global does before writing results_nusc.json")
    extra = {"model_classes": list(model), "framework": "mmdet3d", "mmdet3d_layout": lay, "box_convention": conv}
    if notes:
        extra["notes"] = notes
    ds = build_predictions(p, gt, frames, "pcdet", "lidar" if nuscenes else "ego", extra=extra)
    if nuscenes and "attribute" in ds.boxes:
        # DefaultAttribute: '' for barrier and traffic_cone (the devkit scores no attribute for them)
        none = np.isin(ds.boxes["label"], [gt.meta.class_names.index(c) for c in ("barrier", "traffic_cone")
                                           if c in gt.meta.class_names])
        ds.boxes["attribute"] = np.where(none, -1, ds.boxes["attribute"]).astype(np.int16)
    return ds
