"""What a file holds, for ``fpeval inspect``: plain JSON-ready dicts.

:func:`summarize` describes a Dataset (counts per class, ranges); :func:`detect` tells what any
file fpeval reads is, by content; :func:`summarize_file` reads it the way fpeval would and
summarises it. Library code: no printing.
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
#: what :func:`detect` can answer, and what each is
FILE_TYPES = {
    "dataset": "fpeval .npz (ground truth or predictions)",
    "model": "fused model.npz (fpeval export-weights)",
    "npz": "npz archive of arrays (e.g. infer --dump-raw)",
    "checkpoint": "torch checkpoint (.pth, zip or legacy pickle)",
    "prediction_pickle": "framework predictions (Det3D prediction.pkl / OpenPCDet result.pkl)",
    "waymo_objects": "Waymo Objects .bin (protobuf)",
    "tfrecord": "Waymo v1 .tfrecord segment",
    "waymo_v2": "Waymo v2 parquet folder (lidar_box/)",
    "nuscenes_results": "nuScenes detection results JSON",
    "nuscenes_tracking_results": "nuScenes tracking results JSON (tracking_id / tracking_name; not detection results)",
    "nuscenes_dataroot": "nuScenes dataroot (version folders of JSON tables)",
    "points": "point cloud (.bin float32 x 5, or .npy N x C)",
}

_OBJECTS_TOP_FIELDS = (1, 2)  # Objects: repeated Object objects = 1; no_label_zone_objects = 2
_OBJECTS_CHECK_RECORDS = 1000
_POINT_BIN_BYTES = 20  # nuScenes .bin: float32 x, y, z, intensity, ring


def _varint(buf: bytes, pos: int) -> tuple[int, int] | None:
    value = shift = 0
    while pos < len(buf) and shift < 64:
        b = buf[pos]
        value |= (b & 0x7F) << shift
        pos += 1
        if not b & 0x80:
            return value, pos
        shift += 7
    return None


def _fields_parse(buf: bytes) -> bool:
    """Whether ``buf`` is a sequence of well-formed protobuf fields (field >= 1, wire 0/1/2/5)."""
    pos = 0
    while pos < len(buf):
        got = _varint(buf, pos)
        if got is None:
            return False
        tag, pos = got
        field, wire = tag >> 3, tag & 7
        if field < 1:
            return False
        if wire == 0:
            got = _varint(buf, pos)
            if got is None:
                return False
            pos = got[1]
        elif wire == 1:
            pos += 8
        elif wire == 5:
            pos += 4
        elif wire == 2:
            got = _varint(buf, pos)
            if got is None:
                return False
            pos = got[1] + got[0]
        else:
            return False
    return pos == len(buf)


def looks_like_objects(path: Path, size: int) -> bool:
    """A Waymo Objects .bin: top-level length-delimited records of the Objects fields that tile
    the file exactly (checked for the first records, or to the end of a smaller file), the first
    of which parses as protobuf fields. Raw float32 points pass this by chance with negligible
    probability; a point .bin is only recognised by its size, a much weaker test, so protobuf wins."""
    with open(path, "rb") as handle:
        pos = 0
        for record in range(_OBJECTS_CHECK_RECORDS):
            if pos == size:
                return record > 0
            handle.seek(pos)
            head = handle.read(20)
            got = _varint(head, 0)
            if got is None or got[0] & 7 != 2 or got[0] >> 3 not in _OBJECTS_TOP_FIELDS:
                return False
            got_len = _varint(head, got[1])
            if got_len is None:
                return False
            length, start = got_len
            end = pos + start + length
            if end > size:
                return False
            if record == 0:
                handle.seek(pos + start)
                if not _fields_parse(handle.read(min(length, 1 << 20))) and length <= 1 << 20:
                    return False
            pos = end
        return True


def _nuscenes_versions(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.is_dir() and (p / "sample.json").is_file())


def _load_framework_pickle(p: Path) -> tuple[str | None, object]:
    """``(framework, object)`` of a pickle through the restricted unpickler; framework None
    when it is not a prediction pickle (a checkpoint, or a pickle it refuses)."""
    from fpeval.converters import det3d_predictions, openpcdet_results
    from fpeval.converters.framework_pickles import load_pickle

    try:
        obj = load_pickle(str(p), "pickle")
    except InputError:
        return None, None
    if isinstance(obj, dict) and obj and det3d_predictions.is_prediction_pkl(obj):
        return "det3d", obj
    if isinstance(obj, list) and obj and openpcdet_results.is_result_pkl(obj):
        return "openpcdet", obj
    return None, obj


def _pickle_kind(p: Path) -> str:
    return "prediction_pickle" if _load_framework_pickle(p)[0] is not None else "checkpoint"


def _prediction_pickle_summary(p: Path) -> dict[str, Any]:
    framework, obj = _load_framework_pickle(p)
    frames = list(obj.values()) if isinstance(obj, dict) else list(obj)
    box_key = "box3d_lidar" if framework == "det3d" else "boxes_lidar"
    score_key = "scores" if framework == "det3d" else "score"
    boxes = [np.asarray(f[box_key]) for f in frames]
    scores = np.concatenate([np.asarray(f.get(score_key, np.zeros(0)), dtype=np.float64).reshape(-1) for f in frames])
    widths = sorted({int(b.shape[1]) for b in boxes if b.ndim == 2})
    return {"framework": framework, "frames": len(frames), "boxes": int(sum(len(b) for b in boxes)),
            "box_columns": widths, "score_range": [float(scores.min()), float(scores.max())] if scores.size else None,
            "frame_keys": sorted(frames[0]) if frames else []}


def detect(path: str | Path) -> str:
    """The :data:`FILE_TYPES` key of ``path``, by content (the suffix is not trusted).

    Raises InputError naming the file when it is missing, empty or nothing fpeval reads.
    """
    p = Path(path)
    if p.is_dir():
        from fpeval.converters.waymo_parquet import find_v2_root

        if find_v2_root(p) is not None:
            return "waymo_v2"
        if _nuscenes_versions(p):
            return "nuscenes_dataroot"
        raise InputError(str(p), "a folder fpeval does not read (no lidar_box/ of a Waymo v2 split, no nuScenes <version>/sample.json)")
    kind = filetype.guess(filetype.read_head(p))
    if kind == "empty":
        raise InputError(str(p), "empty file")
    if kind == "npy":
        return "points"
    if kind == "zip":
        import zipfile

        try:
            with zipfile.ZipFile(p) as zf:
                names = zf.namelist()
        except (zipfile.BadZipFile, OSError) as exc:
            raise InputError(str(p), f"not a readable zip archive ({exc})") from None
        if "meta.npy" in names:
            return "dataset"
        if "__fpeval_meta__.npy" in names:
            return "model"
        if any(n.endswith("data.pkl") for n in names):
            return _pickle_kind(p)
        if names and all(n.endswith(".npy") for n in names):
            return "npz"
        raise InputError(str(p), "a zip archive fpeval does not read (no .npy members, no torch data.pkl)")
    if kind == "pickle":
        return _pickle_kind(p)
    if kind in ("json", "text"):
        if kind == "json":
            return "nuscenes_tracking_results" if filetype.results_json_task(p) == "tracking" else "nuscenes_results"
        raise InputError(str(p), "text, not a file fpeval reads")
    size = p.stat().st_size
    from fpeval.converters.waymo_tfrecord import is_tfrecord

    if is_tfrecord(p):
        return "tfrecord"
    if looks_like_objects(p, size):
        other = filetype.other_waymo_bin(p)
        if other is not None:
            raise InputError(str(p), f"{other}; fpeval scores 3D detection and does not read it")
        return "waymo_objects"
    if size % _POINT_BIN_BYTES == 0:
        return "points"
    raise InputError(str(p), f"binary data fpeval does not recognise ({size} bytes: not an npz, a protobuf Objects file, "
                             f"a .tfrecord, nor float32 x 5 points)")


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


def _results_summary(path: Path, task: str = "detection") -> dict[str, Any]:
    import json

    try:
        doc = json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(str(path), f"not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("results"), dict):
        raise InputError(str(path), "JSON but not a nuScenes results file (no 'results' object)", field="results")
    classes: dict[str, int] = {}
    scores: list[float] = []
    boxes = 0
    for token, sample in doc["results"].items():
        if not isinstance(sample, list):
            raise InputError(str(path), "must be a list of boxes", field=f"results[{token}]")
        for i, box in enumerate(sample):
            if not isinstance(box, dict):
                raise InputError(str(path), "a box must be a JSON object", field=f"results[{token}]", row=f"box {i}")
            name = str(box.get(f"{task}_name"))
            classes[name] = classes.get(name, 0) + 1
            score = box.get(f"{task}_score")
            if isinstance(score, (int, float)):
                scores.append(float(score))
        boxes += len(sample)
    return {
        "meta": doc.get("meta"),
        "samples": len(doc["results"]),
        "boxes": boxes,
        "empty_samples": sum(1 for s in doc["results"].values() if not s),
        "classes": dict(sorted(classes.items())),
        "score_range": _range(np.asarray(scores, dtype=np.float64)),
    }


def _arrays_summary(arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    return {name: {"shape": list(a.shape), "dtype": str(a.dtype)} for name, a in arrays.items()}


def summarize_file(path: str | Path, kind: str | None = None) -> dict[str, Any]:
    """What ``path`` is (:func:`detect`) and what it holds, as a JSON-ready dict.

    Always ``{"path", "type", "description", ...}``; datasets, Objects .bin, .tfrecord segments
    and v2 folders add the keys of :func:`summarize` (they are read as fpeval would read them).
    ``kind`` (``"gt"`` / ``"pred"``) settles an Objects .bin whose fields do not decide it.
    Raises InputError (one line, naming the file) on anything fpeval cannot read.
    """
    p = Path(path)
    box_kind, kind = kind, detect(p)
    head: dict[str, Any] = {"path": str(p), "type": kind, "description": FILE_TYPES[kind]}
    if kind == "dataset":
        return head | summarize(dataset.load(p))
    if kind == "waymo_objects":
        from fpeval.converters.waymo_objects import read_objects

        ds = read_objects([p], kind=box_kind)
        dataset.validate(ds, str(p))
        return head | summarize(ds)
    if kind == "tfrecord":
        from fpeval.converters.waymo_tfrecord import read_tfrecords

        return head | summarize(read_tfrecords([p]))
    if kind == "waymo_v2":
        from fpeval.converters.waymo_parquet import find_v2_root, read_v2

        return head | summarize(read_v2(find_v2_root(p)))
    if kind == "nuscenes_dataroot":
        versions = _nuscenes_versions(p)
        return head | {"versions": {v: {"tables": sorted(t.stem for t in (p / v).glob("*.json")),
                                         "table_bytes": sum(t.stat().st_size for t in (p / v).glob("*.json"))}
                                     for v in versions}}
    if kind == "nuscenes_results":
        return head | _results_summary(p)
    if kind == "nuscenes_tracking_results":
        return head | _results_summary(p, "tracking")
    if kind == "points":
        if filetype.guess(filetype.read_head(p)) == "npy":
            arr = np.load(p, allow_pickle=False)
            if arr.ndim != 2 or arr.dtype.kind not in "fiu":
                raise InputError(str(p), f"a .npy array of shape {arr.shape} dtype {arr.dtype}, not (N, C) points")
            return head | _points_summary(arr.astype(np.float32), "npy")
        raw = np.fromfile(p, dtype=np.float32).reshape(-1, _POINT_BIN_BYTES // 4)
        return head | _points_summary(raw, "nuscenes_bin")
    if kind == "model":
        from fpeval.model.weights_npz import load_fused_npz

        fused, cfg = load_fused_npz(p)
        return head | {"config": cfg.name, "classes": list(cfg.class_names), "layers": len(fused) // 2,
                       "parameters": int(sum(a.size for a in fused.values()))}
    if kind == "prediction_pickle":
        return head | _prediction_pickle_summary(p)
    if kind == "checkpoint":
        from fpeval.model.checkpoint import read_state_dict

        sd = read_state_dict(p)
        dtypes = sorted({str(a.dtype) for a in sd.values()})
        return head | {"tensors": len(sd), "parameters": int(sum(a.size for a in sd.values())), "dtypes": dtypes,
                       "first_keys": list(sd)[:5]}
    # a plain npz of arrays
    with filetype.open_npz(p, "npz archive") as npz:
        return head | {"arrays": _arrays_summary({k: npz[k] for k in npz.files})}
