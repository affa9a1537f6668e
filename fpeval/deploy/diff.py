"""How far is a deployed build from the reference: tensor by tensor, box by box, in the metric.

:func:`diff` compares two runs of the same model on the same input:

* **raw dumps** (``fpeval infer --dump-raw``, or any ``.npz`` of arrays named after the taps):
  every tensor present on both sides (max / mean absolute error, error relative to the
  reference's abs-max, cosine similarity, share of elements over the tolerance), and the dumped
  frame's final boxes (``boxes`` det3d ``(K, 7|9)``, ``scores``, ``labels``);
* **prediction files** (an fpeval predictions ``.npz``, or anything :func:`fpeval.read` reads as
  predictions): the boxes of every frame of the reference, matched by ``frame_id``; with ``gt``
  both sides are also scored (:func:`fpeval.protocols.score`) and the per-class metrics compared.

Boxes are matched one to one within a frame: same label, and BEV IoU >= :data:`MATCH_IOU`
(:mod:`fpeval.metrics.iou`) or centre distance < :data:`MATCH_CENTER_M`, closest centres first.
The result is :class:`DiffResult`; ``within_tolerance`` is what ``fpeval diff`` turns into exit
0 / 3. Nothing here prints.
"""

from __future__ import annotations

import math
import os
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fpeval import dataset
from fpeval.dataset import Dataset
from fpeval.errors import InputError

PathLike = str | os.PathLike[str]

MATCH_IOU = 0.9
MATCH_CENTER_M = 0.1
#: Members of a raw dump that are not tensors: the final boxes and the frame's id.
BOX_MEMBERS = ("boxes", "scores", "labels")
FRAME_MEMBER = "frame_id"


@dataclass(frozen=True)
class Tolerance:
    """What ``within_tolerance`` allows (the defaults are ``fpeval diff``'s).

    ``tensor``: max |candidate - reference| of a tensor, relative to the reference's abs-max
    (also the element threshold of ``share_over_tol``). ``score``: max |score delta| of matched
    boxes. ``unmatched``: boxes left unmatched per frame (both sides together). ``metric``: max
    |delta| of every per-class metric (with ``gt``).
    """

    tensor: float = 1e-3
    score: float = 1e-2
    unmatched: int = 0
    metric: float = 1e-3


@dataclass(frozen=True)
class TensorDiff:
    """One tensor on both sides: errors of the candidate against the reference (float64)."""

    name: str
    shape: tuple[int, ...]
    max_abs_error: float
    mean_abs_error: float
    abs_max: float
    rel_error: float
    cosine: float
    share_over_tol: float
    within: bool
    note: str = ""


@dataclass(frozen=True)
class FrameDiff:
    """One frame's boxes: matched pairs, unmatched on each side, score deltas (candidate - reference)."""

    frame_id: str
    reference_boxes: int
    candidate_boxes: int
    matched: int
    unmatched_reference: int
    unmatched_candidate: int
    max_abs_score_delta: float
    mean_score_delta: float
    max_center_error_m: float
    within: bool


@dataclass(frozen=True)
class MetricDiff:
    """One per-class metric of both sides scored against the ground truth."""

    class_name: str
    metric: str
    reference: float
    candidate: float
    delta: float
    within: bool


@dataclass
class DiffResult:
    """What :func:`diff` returns; :meth:`to_json` is ``fpeval diff --json``."""

    kind: str  # "raw" or "predictions"
    tolerance: Tolerance
    tensors: list[TensorDiff] = field(default_factory=list)
    frames: list[FrameDiff] = field(default_factory=list)
    metrics: list[MetricDiff] = field(default_factory=list)
    protocol: str | None = None
    only_in_reference: list[str] = field(default_factory=list)
    only_in_candidate: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def worst_tensor(self) -> TensorDiff | None:
        """The tensor with the largest relative error (NaN counts as the worst)."""
        if not self.tensors:
            return None
        return max(self.tensors, key=lambda t: math.inf if math.isnan(t.rel_error) else t.rel_error)

    @property
    def worst_frame(self) -> FrameDiff | None:
        """The frame with the most unmatched boxes, then the largest score delta."""
        if not self.frames:
            return None
        return max(self.frames, key=lambda f: (f.unmatched_reference + f.unmatched_candidate, f.max_abs_score_delta))

    @property
    def worst_metric(self) -> MetricDiff | None:
        if not self.metrics:
            return None
        return max(self.metrics, key=lambda m: abs(m.delta) if not math.isnan(m.delta) else math.inf)

    @property
    def within_tolerance(self) -> bool:
        parts = [*self.tensors, *self.frames, *self.metrics]
        return all(p.within for p in parts) and not self.only_in_reference

    def to_json(self) -> dict[str, Any]:
        def worst(x: Any, key: str) -> Any:
            return None if x is None else getattr(x, key)

        return {
            "kind": self.kind,
            "within_tolerance": self.within_tolerance,
            "tolerance": asdict(self.tolerance),
            "worst_tensor": worst(self.worst_tensor, "name"),
            "worst_frame": worst(self.worst_frame, "frame_id"),
            "tensors": [asdict(t) | {"shape": list(t.shape)} for t in self.tensors],
            "frames": [asdict(f) for f in self.frames],
            "protocol": self.protocol,
            "metrics": [asdict(m) for m in self.metrics],
            "only_in_reference": list(self.only_in_reference),
            "only_in_candidate": list(self.only_in_candidate),
            "notes": list(self.notes),
        }


# ---- tensors ----------------------------------------------------------------------------------
def compare_tensor(name: str, reference: np.ndarray, candidate: np.ndarray, tol: float) -> TensorDiff:
    """Errors of ``candidate`` against ``reference`` (same shape), in float64."""
    ref = np.asarray(reference, dtype=np.float64)
    cand = np.asarray(candidate, dtype=np.float64)
    if ref.shape != cand.shape:
        return TensorDiff(name, tuple(ref.shape), math.nan, math.nan, math.nan, math.nan, math.nan, 1.0, False,
                          f"shape {tuple(cand.shape)} in the candidate, {tuple(ref.shape)} in the reference")
    n = ref.size
    if n == 0:
        return TensorDiff(name, tuple(ref.shape), 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, True, "empty")
    with np.errstate(invalid="ignore", over="ignore"):
        err = np.abs(cand - ref)
    finite = np.isfinite(err)
    abs_max = float(np.max(np.abs(ref))) if np.isfinite(ref).all() else math.nan
    if not finite.all():
        bad = int((~finite).sum())
        return TensorDiff(name, tuple(ref.shape), math.nan, math.nan, abs_max, math.nan, math.nan, bad / n, False,
                          f"{bad} non-finite difference(s)")
    max_err, mean_err = float(err.max()), float(err.mean())
    scale = abs_max if abs_max > 0 else 1.0  # an all-zero reference: errors are absolute
    rel = max_err / scale
    nr, nc = float(np.linalg.norm(ref)), float(np.linalg.norm(cand))
    if max_err == 0:
        cosine = 1.0  # not 1 - 2 ulp from the rounding of the norms
    elif nr == 0 or nc == 0:
        cosine = 0.0
    else:
        cosine = min(1.0, float(np.dot(ref.ravel(), cand.ravel()) / (nr * nc)))
    share = float(np.count_nonzero(err > tol * scale)) / n
    return TensorDiff(name, tuple(ref.shape), max_err, mean_err, abs_max, rel, cosine, share, rel <= tol)


# ---- boxes ----------------------------------------------------------------------------------------
def match_boxes(ref: np.ndarray, ref_labels: np.ndarray, cand: np.ndarray, cand_labels: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one matches between two box sets of one frame.

    ``ref``: (M, 7) float64 [x, y, z, l, w, h, yaw], ``cand``: (N, 7); labels (M,), (N,) int.
    A pair can match if the labels are equal and BEV IoU >= :data:`MATCH_IOU` or the centres are
    closer than :data:`MATCH_CENTER_M`; pairs are taken closest centres first (ties: higher IoU).
    Returns ``(ref_index, cand_index)``, (K,) int64 each.
    """
    from fpeval.metrics.iou import iou_bev_matrix

    if len(ref) == 0 or len(cand) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    iou = iou_bev_matrix(ref, cand)
    dist = np.linalg.norm(ref[:, None, :3] - cand[None, :, :3], axis=2)
    ok = (np.asarray(ref_labels)[:, None] == np.asarray(cand_labels)[None, :]) & ((iou >= MATCH_IOU) | (dist < MATCH_CENTER_M))
    rows, cols = np.nonzero(ok)
    order = np.lexsort((-iou[rows, cols], dist[rows, cols]))
    used_r, used_c = np.zeros(len(ref), bool), np.zeros(len(cand), bool)
    mr, mc = [], []
    for k in order:
        r, c = rows[k], cols[k]
        if not used_r[r] and not used_c[c]:
            used_r[r] = used_c[c] = True
            mr.append(r)
            mc.append(c)
    return np.asarray(mr, np.int64), np.asarray(mc, np.int64)


def compare_frame(frame_id: str, ref: tuple[np.ndarray, np.ndarray, np.ndarray],
                  cand: tuple[np.ndarray, np.ndarray, np.ndarray], tol: Tolerance) -> FrameDiff:
    """``ref`` / ``cand``: ``(boxes (K, 7) [x, y, z, l, w, h, yaw], scores (K,), labels (K,))``."""
    rb, rs, rl = ref
    cb, cs, cl = cand
    ri, ci = match_boxes(rb, rl, cb, cl)
    delta = np.asarray(cs, np.float64)[ci] - np.asarray(rs, np.float64)[ri]
    centre = np.linalg.norm(cb[ci, :3] - rb[ri, :3], axis=1) if len(ri) else np.zeros(0)
    max_delta = float(np.abs(delta).max()) if len(delta) else 0.0
    unmatched_r, unmatched_c = len(rb) - len(ri), len(cb) - len(ci)
    return FrameDiff(str(frame_id), len(rb), len(cb), len(ri), unmatched_r, unmatched_c, max_delta,
                     float(delta.mean()) if len(delta) else 0.0, float(centre.max()) if len(centre) else 0.0,
                     unmatched_r + unmatched_c <= tol.unmatched and max_delta <= tol.score)


# ---- inputs -------------------------------------------------------------------------------------
def _is_zip_of_arrays(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
    except (OSError, zipfile.BadZipFile):
        return False
    return bool(names) and all(n.endswith(".npy") for n in names)


def _load_raw(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(str(path), f"unreadable raw dump ({type(exc).__name__}: {str(exc)[:80]})") from None


def _raw_boxes(path: str, raw: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The dumped frame's boxes as fpeval 7-dof, or None when the dump has none."""
    from fpeval.det3d_boxes import det3d_to_fpeval

    present = [k for k in BOX_MEMBERS if k in raw]
    if not present:
        return None
    if len(present) != len(BOX_MEMBERS):
        missing = [k for k in BOX_MEMBERS if k not in raw]
        raise InputError(path, f"a raw dump with '{present[0]}' needs {', '.join(BOX_MEMBERS)} (missing {', '.join(missing)})")
    boxes = np.asarray(raw["boxes"])
    if boxes.ndim != 2 or boxes.shape[1] not in (7, 9) or len(boxes) != len(raw["scores"]) or len(boxes) != len(raw["labels"]):
        raise InputError(path, f"boxes must be (K, 7|9) det3d with K scores and labels, got {boxes.shape}", field="boxes")
    center, size, yaw, _ = det3d_to_fpeval(boxes)
    return np.concatenate([center, size, yaw[:, None]], axis=1), np.asarray(raw["scores"]), np.asarray(raw["labels"])


def _read(path: Path, kind: str, gt: Dataset | None) -> Dataset:
    """Any file fpeval reads (the sniffer decides what it is)."""
    from fpeval.api import read

    return read(path, kind, gt=gt)


def _load_predictions(path: Path, gt: Dataset | None) -> Dataset:
    return _read(path, "pred", gt)


# ---- metrics ----------------------------------------------------------------------------------------
def per_class_metrics(protocol: str, doc: dict[str, Any]) -> dict[tuple[str, str], float]:
    """``{(class, metric): value}`` from a ``fpeval score --json`` document, as the protocol
    reads its own document (:meth:`~fpeval.protocols.base.ScoringProtocol.per_class`).

    Waymo: ``AP`` / ``APH`` per class and difficulty level (``LEVEL_2 APH``); nuScenes: ``AP``
    (mean over the distance thresholds) and the TP errors per class, plus ``mAP`` and ``NDS``
    under ``all``.
    """
    from fpeval import protocols

    return protocols.get(protocol).per_class(doc)


def _number(v: Any) -> float:
    return math.nan if v is None else float(v)


def _compare_metrics(ref: dict[tuple[str, str], float], cand: dict[tuple[str, str], float], tol: float) -> list[MetricDiff]:
    out = []
    for key, r in ref.items():
        c = cand.get(key, math.nan)
        both_nan = math.isnan(r) and math.isnan(c)
        delta = 0.0 if both_nan else c - r
        out.append(MetricDiff(key[0], key[1], r, c, delta, both_nan or abs(delta) <= tol))
    return out


# ---- entry point --------------------------------------------------------------------------------
def diff(reference: PathLike | Dataset | dict[str, np.ndarray], candidate: PathLike | Dataset | dict[str, np.ndarray],
         gt: PathLike | Dataset | None = None, tol: Tolerance | None = None) -> DiffResult:
    """Compare ``candidate`` against ``reference`` (see the module docstring).

    Each side is a path (a raw dump ``.npz``, or predictions), a predictions :class:`Dataset`,
    or a dict of arrays (a loaded raw dump). Both sides must be of one kind. ``gt`` (predictions
    only): the ground truth both sides are scored against. Raises :class:`InputError` naming the
    file for an unreadable side, sides of different kinds, or nothing to compare.
    """
    tol = tol or Tolerance()
    gt_ds = gt if isinstance(gt, Dataset) or gt is None else _read(gt, "gt", None)
    sides = []
    for name, side in (("reference", reference), ("candidate", candidate)):
        sides.append(_open_side(name, side, gt_ds))
    (rk, rname, rval), (ck, cname, cval) = sides
    if rk != ck:
        raise InputError(cname, f"is {'a raw dump' if ck == 'raw' else 'a predictions file'} but the reference "
                                f"{rname} is {'a raw dump' if rk == 'raw' else 'a predictions file'}: compare like with like")
    if rk == "raw":
        if gt_ds is not None:
            raise InputError(rname, "--gt scores prediction files; raw dumps hold one frame of model-frame boxes")
        return _diff_raw(rname, rval, cname, cval, tol)
    gt_name = "<ground truth>" if gt is None else (gt.meta.source or "<ground truth>") if isinstance(gt, Dataset) else str(gt)
    return _diff_predictions(rname, rval, cname, cval, gt_ds, tol, gt_name)


def _open_side(role: str, side: Any, gt: Dataset | None) -> tuple[str, str, Any]:
    if isinstance(side, Dataset):
        return "predictions", side.meta.source or f"<{role} predictions>", side
    if isinstance(side, dict):
        return "raw", f"<{role} arrays>", side
    path = Path(side)
    if not path.exists():
        raise InputError(str(path), "no such file")
    if path.is_file() and dataset.is_fpeval_file(path):
        ds = dataset.load(path)
        if ds.meta.kind != "pred":
            raise InputError(str(path), f"holds kind '{ds.meta.kind}': diff compares predictions (or raw dumps)", field="meta.kind")
        return "predictions", str(path), ds
    if path.is_file() and path.suffix.lower() == ".npz" and _is_zip_of_arrays(path):
        return "raw", str(path), _load_raw(path)
    return "predictions", str(path), _load_predictions(path, gt)


def _diff_raw(rname: str, ref: dict[str, np.ndarray], cname: str, cand: dict[str, np.ndarray], tol: Tolerance) -> DiffResult:
    res = DiffResult("raw", tol)
    skip = {*BOX_MEMBERS, FRAME_MEMBER}
    tensors_r = [k for k in ref if k not in skip]
    tensors_c = [k for k in cand if k not in skip]
    squeezed: dict[str, list[str]] = {"reference": [], "candidate": []}
    for k in tensors_r:
        if k in cand:
            r, c = np.asarray(ref[k]), np.asarray(cand[k])
            if r.ndim == c.ndim + 1 and r.shape[0] == 1 and r.shape[1:] == c.shape:
                r = r[0]
                squeezed["reference"].append(k)
            elif c.ndim == r.ndim + 1 and c.shape[0] == 1 and c.shape[1:] == r.shape:
                c = c[0]
                squeezed["candidate"].append(k)
            res.tensors.append(compare_tensor(k, r, c, tol.tensor))
    for role, names in squeezed.items():
        if names:
            shown = ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")
            res.notes.append(f"the {role}'s tensors have a leading batch dimension of 1 (as PyTorch dumps them): "
                             f"squeezed in {len(names)} tensor(s) ({shown}) to compare")
    res.only_in_reference = [k for k in tensors_r if k not in cand]
    res.only_in_candidate = [k for k in tensors_c if k not in ref]
    rb, cb = _raw_boxes(rname, ref), _raw_boxes(cname, cand)
    if rb is not None and cb is not None:
        fid = str(ref.get(FRAME_MEMBER, "frame 0"))
        if FRAME_MEMBER in cand and str(cand[FRAME_MEMBER]) != fid:
            res.notes.append(f"the dumps are of different frames: '{fid}' and '{cand[FRAME_MEMBER]}'")
        res.frames.append(compare_frame(fid, rb, cb, tol))
    if not res.tensors and not res.frames:
        raise InputError(cname, f"nothing in common with {rname}: no tensor of the same name and no boxes on both sides")
    if res.only_in_reference:
        res.notes.append(f"only in the reference: {', '.join(res.only_in_reference)} (counts as outside tolerance)")
    return res


def _diff_predictions(rname: str, ref: Dataset, cname: str, cand: Dataset, gt: Dataset | None, tol: Tolerance,
                      gt_name: str = "<ground truth>") -> DiffResult:
    res = DiffResult("predictions", tol)
    cand_rows = cand.frame_index()

    boxes7 = {id(ref): ref.boxes7(), id(cand): cand.boxes7()}

    def side(ds: Dataset, row: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sl = ds.frame_boxes(row)
        return boxes7[id(ds)][sl], ds.score[sl], ds.label[sl]

    if tuple(ref.meta.class_names) != tuple(cand.meta.class_names):
        raise InputError(cname, f"class names {list(cand.meta.class_names)[:4]}... differ from the reference's "
                                f"{list(ref.meta.class_names)[:4]}...: labels cannot be compared", field="meta.class_names")
    empty = (np.zeros((0, 7)), np.zeros(0), np.zeros(0, np.int64))
    missing = []
    for row, fid in enumerate(ref.frame_id):
        fid = str(fid)
        c_row = cand_rows.get(fid)
        if c_row is None:
            missing.append(fid)
        res.frames.append(compare_frame(fid, side(ref, row), side(cand, c_row) if c_row is not None else empty, tol))
    ref_ids = set(map(str, ref.frame_id))
    res.only_in_reference = missing
    res.only_in_candidate = [str(f) for f in cand.frame_id if str(f) not in ref_ids]
    if missing:
        res.notes.append(f"{len(missing)} reference frame(s) missing from the candidate, e.g. '{missing[0]}'")
    if res.only_in_candidate:
        res.notes.append(f"{len(res.only_in_candidate)} candidate frame(s) not in the reference (ignored)")
    if gt is not None:
        from fpeval import protocols

        r_score = protocols.score(ref, gt, sources=(rname, gt_name))
        c_score = protocols.score(cand, gt, sources=(cname, gt_name))
        res.protocol = r_score.protocol
        res.metrics = _compare_metrics(per_class_metrics(r_score.protocol, r_score.metrics),
                                       per_class_metrics(c_score.protocol, c_score.metrics), tol.metric)
    return res
