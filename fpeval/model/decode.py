"""Head decode, IoU-rectified scores and rotated NMS (spec sections 8-9), float32 as the official code.

Per task, from the raw head outputs (H, W, n) float32 channels last:

* ``hm = sigmoid(hm)``, ``dim = exp(clamp(dim, -5, 5))`` (det3d order w, l, h),
  ``rot = atan2(sin, cos)``, ``x = ((col + reg_x) * stride) * voxel_x + x0`` (same for y),
  ``z = height``, box ``[x, y, z, w, l, h, vx, vy, rot]`` (no ``vx, vy`` without a vel branch).
* ``score, label = max / argmax over the task's classes``; mask ``score > threshold`` and the
  centre inside ``post_center_range`` (inclusive); rectified score
  ``score ** (1 - a) * clamp((iou + 1) / 2, 0, 1) ** a``.
* class-agnostic (nuScenes): descending score order, first ``pre_max_size``, greedy rotated BEV NMS
  on the pcdet form ``[x, y, z, l, w, h, -rot - pi/2]`` with strict ``IoU > threshold``, first
  ``post_max_size`` kept.
* class-specific (Waymo config, reconstructed, see docs/model_inference.md): the same per class of
  the task, with that class's rectifier, sizes and threshold; classes concatenated in order.

Tasks are concatenated in task order; labels are global (task offset + class in task).

Also here: the det3d box -> fpeval box mapping (``yaw = -rot - pi/2``, size = (l, w, h)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fpeval.det3d_boxes import det3d_to_fpeval, fpeval_to_det3d, wrap_angle
from fpeval.model.config import ModelConfig
from fpeval.model.nms import nms_sorted

F32 = np.float32
HALF_PI = np.pi / 2

__all__ = ["HALF_PI", "Detections", "det3d_to_fpeval", "fpeval_to_det3d", "postprocess", "wrap_angle"]


@dataclass
class TaskDecoded:
    """Every cell of one task, decoded: ``boxes`` (H*W, 7|9) float32 det3d, ``scores`` (H*W,)
    float32 max class probability, ``labels`` (H*W,) int64 class within the task, ``iou``
    (H*W,) float32 ``(iou_raw + 1) / 2`` (unclamped) or None without an iou branch."""

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    iou: np.ndarray | None


@dataclass
class TaskSelected:
    """Post-processing of one task.

    ``mask`` (H*W,) bool cells passing the score and range tests (row-major). The rest refers
    to the masked cells: ``boxes`` (K, 7|9) float32, ``scores`` (K,) float32 rectified,
    ``labels`` (K,) int64 in-task. ``order``: pre-NMS order (indices into the masked cells,
    after the pre-size cut), ``keep`` the final selection (indices into the masked cells,
    after the post-size cut), in output order.
    """

    mask: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    order: np.ndarray
    keep: np.ndarray


@dataclass
class Detections:
    """Final detections of one frame in det3d form: ``boxes`` (K, 7|9) float32
    ``[x, y, z, w, l, h, (vx, vy,) rot]`` in the lidar frame, ``scores`` (K,) float32,
    ``labels`` (K,) int64 global model label ids (index into ``ModelConfig.class_names``)."""

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray

    @classmethod
    def empty(cls, box_dim: int) -> Detections:
        return cls(np.zeros((0, box_dim), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64))

    def __len__(self) -> int:
        return len(self.scores)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return F32(1.0) / (F32(1.0) + np.exp(-x))


def torch_pow(x: np.ndarray, exponent: float) -> np.ndarray:
    """float32 ``torch.pow(x, exponent)`` for a Python scalar exponent.

    PyTorch special-cases some exponents (0.5 -> sqrt, 1, 2 -> x * x, 0); mirror that so the
    rectified scores match to the bit where they can.
    """
    x = np.asarray(x, dtype=np.float32)
    if exponent == 0.5:
        return np.sqrt(x)
    if exponent == 1.0:
        return x.copy()
    if exponent == 2.0:
        return x * x
    if exponent == 0.0:
        return np.ones_like(x)
    return np.power(x, F32(exponent))


def decode_task(raw: dict[str, np.ndarray], cfg: ModelConfig, task: int) -> TaskDecoded:
    """raw: {branch: (H, W, n) float32} -> every cell decoded (row-major, ``row * W + col``)."""
    h, w = raw["hm"].shape[:2]
    flat = {k: v.reshape(h * w, v.shape[2]).astype(np.float32, copy=False) for k, v in raw.items()}
    hm = _sigmoid(flat["hm"])
    dim = np.exp(np.clip(flat["dim"], F32(-5.0), F32(5.0)))
    rot = np.arctan2(flat["rot"][:, 0], flat["rot"][:, 1])
    stride = F32(cfg.head.tasks[task].stride)
    vx, vy = (F32(v) for v in cfg.test.voxel_size)
    x0, y0 = (F32(v) for v in cfg.test.decode_origin)
    rows, cols = np.divmod(np.arange(h * w), w)
    xs = ((cols.astype(np.float32) + flat["reg"][:, 0]) * stride) * vx + x0
    ys = ((rows.astype(np.float32) + flat["reg"][:, 1]) * stride) * vy + y0
    parts = [xs[:, None], ys[:, None], flat["height"][:, :1], dim]
    if "vel" in flat:
        parts.append(flat["vel"])
    parts.append(rot[:, None])
    boxes = np.concatenate(parts, axis=1).astype(np.float32, copy=False)
    scores = hm.max(axis=1)
    labels = hm.argmax(axis=1).astype(np.int64)
    iou = None
    if "iou" in flat:
        iou = (flat["iou"][:, 0] + F32(1.0)) * F32(0.5)
    return TaskDecoded(boxes, scores, labels, iou)


def pcdet_boxes(det3d: np.ndarray) -> np.ndarray:
    """det3d (K, 7|9) float32 -> pcdet (K, 7) float32 ``[x, y, z, l, w, h, -rot - pi/2]``."""
    b = det3d[:, [0, 1, 2, 4, 3, 5, -1]].astype(np.float32)
    b[:, 6] = -b[:, 6] - F32(HALF_PI)
    return b


def rotate_nms(boxes: np.ndarray, scores: np.ndarray, threshold: float, pre_max_size: int, post_max_size: int) -> tuple[np.ndarray, np.ndarray]:
    """The official ``rotate_nms_pcdet``: (order after the pre cut, selected rows after the post cut).

    boxes: (K, 7|9) float32 det3d; scores: (K,) float32. Descending score order (stable for
    exact ties, which ``torch.sort`` leaves unspecified).
    """
    order = np.argsort(-scores, kind="stable")[:pre_max_size]
    if len(order) == 0:
        return order, order
    keep = nms_sorted(np.ascontiguousarray(pcdet_boxes(boxes[order])), F32(threshold))
    return order, order[keep][:post_max_size]


def postprocess_task(dec: TaskDecoded, cfg: ModelConfig, task: int) -> TaskSelected:
    """Masks, rectification and NMS of one task (spec section 9)."""
    post = cfg.task_post(task)
    lo = np.asarray(cfg.test.post_center_range[:3], dtype=np.float32)
    hi = np.asarray(cfg.test.post_center_range[3:], dtype=np.float32)
    centre = dec.boxes[:, :3]
    mask = (dec.scores > F32(cfg.test.score_threshold)) & (centre >= lo).all(axis=1) & (centre <= hi).all(axis=1)
    boxes = dec.boxes[mask]
    scores = dec.scores[mask]
    labels = dec.labels[mask]
    if dec.iou is not None:
        iou = np.clip(dec.iou[mask], F32(0.0), F32(1.0))
        rectified = np.empty_like(scores)
        for c, alpha in enumerate(post.rectifier):
            rows = labels == c
            rectified[rows] = torch_pow(scores[rows], 1.0 - alpha) * torch_pow(iou[rows], alpha)
        scores = rectified
    if not post.class_specific:
        order, keep = rotate_nms(boxes, scores, post.iou_threshold[0], post.pre_max_size[0], post.post_max_size[0])
    else:
        orders, keeps = [], []
        for c in range(len(post.iou_threshold)):
            rows = np.flatnonzero(labels == c)
            o, k = rotate_nms(boxes[rows], scores[rows], post.iou_threshold[c], post.pre_max_size[c], post.post_max_size[c])
            orders.append(rows[o])
            keeps.append(rows[k])
        order = np.concatenate(orders) if orders else np.zeros(0, np.int64)
        keep = np.concatenate(keeps) if keeps else np.zeros(0, np.int64)
    return TaskSelected(mask, boxes, scores, labels, order.astype(np.int64), keep.astype(np.int64))


def postprocess(heads: list[dict[str, np.ndarray]], cfg: ModelConfig) -> tuple[Detections, list[TaskSelected]]:
    """All tasks: decode, select, concatenate in task order with global labels."""
    offsets = cfg.task_label_offsets()
    boxes, scores, labels, per_task = [], [], [], []
    for t, raw in enumerate(heads):
        sel = postprocess_task(decode_task(raw, cfg, t), cfg, t)
        per_task.append(sel)
        boxes.append(sel.boxes[sel.keep])
        scores.append(sel.scores[sel.keep])
        labels.append(sel.labels[sel.keep] + offsets[t])
    if not boxes:
        return Detections.empty(cfg.head.box_dim), per_task
    return Detections(np.concatenate(boxes), np.concatenate(scores), np.concatenate(labels)), per_task


# ---- det3d <-> fpeval boxes: written once in the leaf fpeval.det3d_boxes (re-exported here) ----
