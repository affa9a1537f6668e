"""What a file holds, for ``fpeval inspect``: plain JSON-ready dicts.

:func:`summarize` describes a Dataset (counts per class, ranges); :func:`detect` tells what any
file fpeval reads is, by content (the one sniffer, :mod:`fpeval.protocols.sniff`);
:func:`summarize_file` reads it the way fpeval would and summarises it (a protocol's own kinds
through its ``summarize_file``). Library code: no printing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from fpeval import dataset, filetype
from fpeval.dataset import Dataset
from fpeval.errors import InputError


def _range(values: np.ndarray) -> list[float] | None:
    values = values[np.isfinite(values)]
    return [float(values.min()), float(values.max())] if values.size else None


def summarize(ds: Dataset) -> dict[str, Any]:
    """Counts per class, per-frame box statistics and value ranges of ``ds``."""
    m = ds.meta
    per_frame = np.diff(ds.frame_offsets)
    counts = np.bincount(ds.label.astype(np.int64), minlength=len(m.class_names))
    classes: dict[str, Any] = {}
    for c, name in enumerate(m.class_names):
        sel = ds.label == c
        entry: dict[str, Any] = {"boxes": int(counts[c])}
        if m.kind == "pred":
            entry["score_range"] = _range(ds.score[sel].astype(np.float64))
        if (ds.boxes["num_points"][sel] == 0).any():
            entry["zero_point_boxes"] = int((ds.boxes["num_points"][sel] == 0).sum())
        classes[name] = entry
    dist = np.hypot(ds.center[:, 0], ds.center[:, 1]) if ds.num_boxes else np.zeros(0)
    return {
        "kind": m.kind,
        "dataset": m.dataset,
        "box_frame": m.box_frame,
        "source": m.source,
        "format_version": m.format_version,
        "frames": ds.num_frames,
        "boxes": ds.num_boxes,
        "empty_frames": int((per_frame == 0).sum()),
        "boxes_per_frame": {
            "min": int(per_frame.min()) if ds.num_frames else 0,
            "mean": float(per_frame.mean()) if ds.num_frames else 0.0,
            "max": int(per_frame.max()) if ds.num_frames else 0,
        },
        "classes": classes,
        "score_range": _range(ds.score.astype(np.float64)) if m.kind == "pred" else None,
        "xy_distance_range": _range(dist),
        "size_range": {
            axis: _range(ds.size[:, i]) for i, axis in enumerate(("length", "width", "height"))
        },
        "unknown_velocity": int(np.isnan(ds.boxes["velocity"]).any(axis=1).sum()),
        "sweeps": int(ds.sweep_offsets[-1]),
        "bike_racks": int(ds.rack_offsets[-1]),
        "optional_columns": sorted(
            k for k in ds.boxes if k in ("rotation", "overlap_nlz", "in_bike_rack", "num_points_given")
        ),
        "extra": dict(m.extra),
    }


# ---- any file fpeval reads -----------------------------------------------------------------------
def file_types() -> dict[str, str]:
    """What :func:`detect` can answer, and what each is: the generic kinds, then every
    registered protocol's file kinds."""
    from fpeval import protocols
    from fpeval.protocols.sniff import GENERIC_KINDS

    out = dict(GENERIC_KINDS)
    for proto in protocols.all_protocols():
        out.update({k.name: k.description for k in proto.file_kinds})
    return out


def __getattr__(name: str) -> Any:
    if name == "FILE_TYPES":  # the old constant: now built from the protocols
        return file_types()
    raise AttributeError(f"module 'fpeval.summary' has no attribute {name!r}")


def detect(path: str | Path) -> str:
    """The :func:`file_types` key of ``path``, by content (the suffix is not trusted): the one
    sniffer's answer (:func:`fpeval.protocols.sniff.sniff`).

    Raises InputError naming the file when it is missing, empty or nothing fpeval reads.
    """
    from fpeval.protocols.sniff import sniff

    return sniff(path).kind


def _prediction_pickle_summary(p: Path) -> dict[str, Any]:
    from fpeval.converters.pickle_kinds import KINDS
    from fpeval.protocols.sniff import framework_of_pickle

    kind, obj = framework_of_pickle(p)
    frames = list(obj.values()) if isinstance(obj, dict) else list(obj)
    if kind.startswith("mmdet3d_results"):
        inner = [f["pred_instances_3d"] if "pred_instances_3d" in f else f.get("pts_bbox", f) for f in frames]
        states = [getattr(f.get("bboxes_3d", f.get("boxes_3d")), "state", None) or {} for f in inner]
        boxes = [np.asarray(st.get("tensor", np.zeros((0, 0)))) for st in states]
        scores = np.concatenate([np.asarray(f.get("scores_3d", np.zeros(0)), dtype=np.float64).reshape(-1) for f in inner])
        keys = sorted(map(str, frames[0])) if frames else []
    else:
        box_key = "box3d_lidar" if kind == "det3d_predictions" else "boxes_lidar"
        score_key = "scores" if kind == "det3d_predictions" else "score"
        boxes = [np.asarray(f[box_key]) for f in frames]
        scores = np.concatenate([np.asarray(f.get(score_key, np.zeros(0)), dtype=np.float64).reshape(-1) for f in frames])
        keys = sorted(frames[0]) if frames else []
    widths = sorted({int(b.shape[1]) for b in boxes if b.ndim == 2})
    return {"description": KINDS[kind], "pickle_kind": kind, "framework": kind.split("_")[0], "frames": len(frames),
            "boxes": int(sum(len(b) for b in boxes)), "box_columns": widths,
            "score_range": [float(scores.min()), float(scores.max())] if scores.size else None, "frame_keys": keys}


def _info_pickle_summary(p: Path) -> dict[str, Any]:
    from fpeval.converters.framework_infos import read_infos
    from fpeval.converters.pickle_kinds import KINDS
    from fpeval.protocols.sniff import framework_of_pickle

    kind, obj = framework_of_pickle(p)
    read = read_infos(str(p), obj)
    return summarize(read.dataset) | {"description": KINDS[kind], "pickle_kind": kind, "notes": read.notes}


def _points_summary(points: np.ndarray, layout: str) -> dict[str, Any]:
    finite = np.isfinite(points).all(axis=1) if points.size else np.zeros(0, dtype=bool)
    good = points[finite].astype(np.float64)
    notes = []
    fifth = "ring" if layout == "nuscenes_bin" else "time"
    if layout == "nuscenes_bin" and good.size and not np.array_equal(good[:, 4], np.round(good[:, 4])):
        fifth = "c4"
        notes.append("column 5 holds fractions, not the integer ring index of a nuScenes .bin (a time lag?); "
                     "infer drops it as the official loader does (time lag 0); --point-columns x,y,z,intensity,time "
                     "reads it as the time lag")
    columns = ["x", "y", "z", "intensity", fifth][: points.shape[1]]
    columns += [f"c{i}" for i in range(len(columns), points.shape[1])]
    doc = {
        "layout": layout,
        "points": int(len(points)),
        "columns": int(points.shape[1]),
        "non_finite_points": int((~finite).sum()),
        "ranges": {name: _range(good[:, i]) for i, name in enumerate(columns)},
    }
    if notes:
        doc["notes"] = notes
    return doc


def _arrays_summary(arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    return {name: {"shape": list(a.shape), "dtype": str(a.dtype)} for name, a in arrays.items()}


def summarize_file(path: str | Path, kind: str | None = None) -> dict[str, Any]:
    """What ``path`` is (:func:`detect`) and what it holds, as a JSON-ready dict.

    Always ``{"path", "type", "description", ...}``; datasets and the protocol kinds read as
    datasets (e.g. Waymo Objects .bin, .tfrecord segments, v2 folders) add the keys of
    :func:`summarize` (read as fpeval reads them); other protocol kinds add what their protocol's
    ``summarize_file`` says. Raises InputError (one line, naming the file) on anything fpeval
    cannot read. ``kind`` (``"gt"`` / ``"pred"``) settles a file whose content does not (a Waymo
    Objects .bin with neither scores nor ground-truth fields).
    """
    from fpeval.protocols.sniff import POINT_BIN_BYTES, sniff

    p = Path(path)
    found = sniff(p)
    role, kind = kind, found.kind
    head: dict[str, Any] = {"path": str(p), "type": kind, "description": found.description}
    if found.protocol is not None:
        from fpeval import protocols

        proto = protocols.get(found.protocol)
        return head | (proto.summarize_file(p, kind) if role is None else proto.summarize_file(p, kind, role=role))
    if kind == "dataset":
        return head | summarize(dataset.load(p))
    if kind == "points":
        if filetype.guess(filetype.read_head(p)) == "npy":
            arr = np.load(p, allow_pickle=False)
            if arr.ndim != 2 or arr.dtype.kind not in "fiu":
                raise InputError(str(p), f"a .npy array of shape {arr.shape} dtype {arr.dtype}, not (N, C) points")
            return head | _points_summary(arr.astype(np.float32), "npy")
        raw = np.fromfile(p, dtype=np.float32).reshape(-1, POINT_BIN_BYTES // 4)
        return head | _points_summary(raw, "nuscenes_bin")
    if kind == "model":
        from fpeval.model.weights_npz import load_fused_npz

        fused, cfg = load_fused_npz(p)
        return head | {"config": cfg.name, "classes": list(cfg.class_names), "layers": len(fused) // 2,
                       "parameters": int(sum(a.size for a in fused.values()))}
    if kind == "prediction_pickle":
        return head | _prediction_pickle_summary(p)
    if kind == "info_pickle":
        return head | _info_pickle_summary(p)
    if kind == "checkpoint":
        from fpeval.model.checkpoint import read_state_dict

        sd = read_state_dict(p)
        dtypes = sorted({str(a.dtype) for a in sd.values()})
        return head | {"tensors": len(sd), "parameters": int(sum(a.size for a in sd.values())), "dtypes": dtypes,
                       "first_keys": list(sd)[:5]}
    # a plain npz of arrays
    with filetype.open_npz(p, "npz archive") as npz:
        return head | {"arrays": _arrays_summary({k: npz[k] for k in npz.files})}
