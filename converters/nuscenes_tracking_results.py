"""nuScenes tracking results JSON <-> fpeval predictions with ``track_id``.

:func:`read_tracking_results` validates a tracking submission as the devkit's ``load_prediction``
/ ``TrackingBox`` do, more strictly where the devkit would go on with a changed meaning, and
returns a Dataset of kind ``pred`` in the global frame: ``label`` indexes the nuScenes detection
classes (the GT's ``class_names``; only the seven tracking classes occur), ``score`` is
``tracking_score``, ``track_id`` is ``tracking_id`` (JSON strings, or integers written as
``str``). Frames are in results key order, boxes in list order.

Refused, one line naming the sample and box:

* a box without ``tracking_score`` (the devkit reads it as -1.0, which makes every such track the
  least confident one: almost always a file written with detection field names);
* a ``tracking_id`` used by boxes of two classes in one scene (the devkit interpolates and
  averages scores across them, then evaluates each class apart: one object becomes two);
* a ``tracking_id`` twice in one sample;
* a detection results file (``detection_name`` but no ``tracking_name``): run ``fpeval track``.

:func:`tracking_document` / :func:`write_tracking_results` write the devkit's format
(``pub_test.py``'s fields: sample_token, translation, size [w, l, h], rotation, velocity,
tracking_id, tracking_name, tracking_score).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from fpeval import filetype
from fpeval.atomic import atomic_output
from fpeval.converters.nuscenes_tables import detection_data, quaternion_yaw
from fpeval.dataset import Dataset, Meta, make_dataset
from fpeval.errors import InputError
from fpeval.protocol_data import nuscenes_tracking

REQUIRED = ("sample_token", "translation", "size", "rotation", "velocity", "tracking_id", "tracking_name")
_NEEDED = frozenset((*REQUIRED, "tracking_score"))
DEFAULT_META = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}
SNIFF_BYTES = 1 << 16
SNIFF_MAX_BYTES = 1 << 24


def sniff(path: str | Path) -> str | None:
    """``"tracking"`` / ``"detection"`` for a nuScenes results JSON by its first box's field
    names (read 64 KiB at a time, at most 16 MiB), None when neither occurs there."""
    try:
        with open(path, "rb") as fh:
            head = b""
            while len(head) < SNIFF_MAX_BYTES:  # samples without boxes may come first: read on
                chunk = fh.read(SNIFF_BYTES)
                if not chunk:
                    break
                head += chunk
                kind = _kind_of(head)
                if kind is not None:
                    return kind
    except OSError:
        return None
    return None


def _kind_of(head: bytes) -> str | None:
    positions = {k: head.find(k) for k in (b'"tracking_name"', b'"tracking_id"', b'"detection_name"')}
    track = min((p for k, p in positions.items() if k != b'"detection_name"' and p >= 0), default=-1)
    det = positions[b'"detection_name"']
    if track >= 0 and (det < 0 or track < det):
        return "tracking"
    if det >= 0:
        return "detection"
    return None


def first_box(path: str | Path) -> str:
    """'sample X box 0' of the first non-empty sample (for one-line messages about the file kind)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(SNIFF_BYTES).decode("utf-8", "replace")
    except OSError:
        return "box 0"
    i = head.find('"sample_token"')
    if i < 0:
        return "box 0"
    rest = head[i + len('"sample_token"'):].lstrip(" :\t\r\n")
    token = rest[1:].split('"', 1)[0] if rest.startswith('"') else "?"
    return f"sample {token} box 0"


def _load(path: Path) -> object:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(str(path), "no such file") from None
    except IsADirectoryError:
        raise InputError(str(path), "is a folder, expected a tracking results JSON file") from None
    kind = filetype.guess(raw[:64])
    if kind not in ("json", "text"):
        raise InputError(str(path), f"not a tracking results JSON ({filetype.DESCRIPTIONS[kind]})")
    for fast in _fast_decoders():
        try:
            return fast(raw)
        except Exception:  # noqa: BLE001 - NaN tokens and the like: the stdlib parser reads them or names the problem
            break
    try:
        return json.loads(raw)
    except json.JSONDecodeError as exc:
        raise InputError(str(path), f"not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except UnicodeDecodeError as exc:
        raise InputError(str(path), f"not UTF-8 text ({exc.reason})") from None
    except RecursionError:
        raise InputError(str(path), "JSON nested too deeply (a results file is an object of box lists)") from None


def _fast_decoders() -> list:
    """The faster JSON parsers installed (fpeval[fast]): orjson, else msgspec; both refuse what the
    stdlib parser would read differently only by failing, never by another value."""
    out = []
    try:
        import orjson

        out.append(orjson.loads)
    except ImportError:
        try:
            import msgspec

            out.append(msgspec.json.decode)
        except ImportError:
            pass
    return out


def _box_error(path: Path, token: str, index: int, problem: str) -> InputError:
    return InputError(str(path), f"sample {token} box {index}: {problem}", field="results")


def _show(v: object, n: int = 60) -> str:
    try:
        return json.dumps(v)[:n]
    except (TypeError, ValueError):
        return repr(v)[:n]


def _vec(path: Path, values: list, width: int, name: str, nan_ok: bool, where) -> np.ndarray:
    try:
        arr = np.array(values, dtype=np.float64)
        ok = arr.shape == (len(values), width)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        for i, v in enumerate(values):
            if not (isinstance(v, list) and len(v) == width
                    and all(type(x) in (int, float) for x in v)):
                raise _box_error(path, *where(i), f"'{name}' must be {width} numbers, got {_show(v)}")
        arr = np.array(values, dtype=np.float64)
    bad = np.isinf(arr) | (np.zeros_like(arr, dtype=bool) if nan_ok else np.isnan(arr))
    if bad.any():
        i = int(np.flatnonzero(bad.any(axis=1))[0])
        raise _box_error(path, *where(i), f"'{name}' is not finite: {_show(values[i])}")
    return arr


def read_tracking_results(path: str | Path, gt: Dataset, allow_missing_samples: bool = False) -> Dataset:
    """Read a tracking results JSON against ``gt`` (its split); see the module doc."""
    path = Path(path)
    doc = _load(path)
    if not isinstance(doc, dict) or "results" not in doc:
        raise InputError(str(path), "no field 'results' (a tracking results file is {\"meta\": ..., \"results\": ...})")
    if "meta" not in doc or not isinstance(doc["meta"], dict):
        raise InputError(str(path), "'meta' must be an object (the devkit reads data['meta'])", field="meta")
    results = doc["results"]
    if not isinstance(results, dict):
        raise InputError(str(path), "'results' must map sample tokens to box lists", field="results")
    cfg = nuscenes_tracking()
    max_boxes = int(cfg["max_boxes_per_sample"])
    gt_index = gt.frame_index()
    tokens = list(results)
    boxes: list = []
    starts: list[int] = []
    for i, tok in enumerate(tokens):
        lst = results[tok]
        if not isinstance(lst, list):
            raise InputError(str(path), f"sample {tok}: must be a list of boxes, got {_show(lst, 40)}", field="results")
        if tok not in gt_index and not allow_missing_samples:
            raise InputError(str(path), f"sample {tok} is not in the ground truth's split", field="results", row=i)
        if len(lst) > max_boxes:
            raise InputError(str(path), f"sample {tok} has {len(lst)} boxes; at most {max_boxes} per sample are allowed",
                             field="results", row=i)
        starts.append(len(boxes))
        boxes.extend(lst)
    if not allow_missing_samples:
        missing = [t for t in gt.frame_id.tolist() if t not in results]
        if missing:
            raise InputError(str(path), f"sample {missing[0]} of the ground truth is missing from the results "
                             f"({len(missing)} of {gt.num_frames} missing)", field="results")
    starts_a = np.asarray(starts, dtype=np.int64)

    def where(i: int) -> tuple[str, int]:
        s = int(np.searchsorted(starts_a, i, side="right")) - 1
        return tokens[s], i - starts[s]

    n = len(boxes)
    for i, b in enumerate(boxes):
        if type(b) is not dict or not _NEEDED <= b.keys():
            if not isinstance(b, dict):
                raise _box_error(path, *where(i), "a box must be a JSON object")
            if "tracking_name" not in b and "detection_name" in b:
                raise _box_error(path, *where(i), "has 'detection_name', not 'tracking_name': this is a detection "
                                 "results file (score it with the nuscenes protocol, or make tracks with 'fpeval track')")
            for k in (*REQUIRED, "tracking_score"):
                if k not in b:
                    hint = (" (the devkit would read it as -1.0; a tracking file carries each box's tracking_score)"
                            if k == "tracking_score" else "")
                    raise _box_error(path, *where(i), f"missing field '{k}'{hint}")
    det = detection_data()
    class_names = tuple(det["class_names"])
    track_names = tuple(cfg["tracking_names"])
    class_index = {c: class_names.index(c) for c in track_names}
    s_tok = [b["sample_token"] for b in boxes]
    counts_a = np.diff(np.append(starts_a, n)) if tokens else np.zeros(0, dtype=np.int64)
    expected = [t for t, c in zip(tokens, counts_a.tolist(), strict=True) for _ in range(c)]
    if s_tok != expected:
        i = next(i for i in range(n) if s_tok[i] != expected[i])
        tok, k = where(i)
        raise _box_error(path, tok, k, f"'sample_token' is {_show(s_tok[i], 40)}, not its results key")
    center = _vec(path, [b["translation"] for b in boxes], 3, "translation", False, where) if n else np.zeros((0, 3))
    wlh = _vec(path, [b["size"] for b in boxes], 3, "size", False, where) if n else np.zeros((0, 3))
    rotation = _vec(path, [b["rotation"] for b in boxes], 4, "rotation", False, where) if n else np.zeros((0, 4))
    velocity = _vec(path, [b["velocity"] for b in boxes], 2, "velocity", True, where) if n else np.zeros((0, 2))
    if n and (wlh < 0).any():
        raise _box_error(path, *where(int(np.flatnonzero((wlh < 0).any(axis=1))[0])), "'size' must not be negative")
    if n and (rotation == 0).all(axis=1).any():
        raise _box_error(path, *where(int(np.flatnonzero((rotation == 0).all(axis=1))[0])), "'rotation' is the zero quaternion")
    names = [b["tracking_name"] for b in boxes]
    try:
        lab = [class_index.get(x, -1) for x in names]
    except TypeError:  # an unhashable name (a list...)
        lab = [class_index.get(x, -1) if isinstance(x, str) else -1 for x in names]
    label = np.array(lab, dtype=np.int16).reshape(n)
    if n and (label < 0).any():
        i = int(np.flatnonzero(label < 0)[0])
        raise _box_error(path, *where(i), f"unknown tracking_name {_show(names[i])} (one of {', '.join(track_names)})")
    raw_scores = [b["tracking_score"] for b in boxes]
    if not set(map(type, raw_scores)) <= {int, float}:
        i = next(i for i, v in enumerate(raw_scores) if type(v) not in (int, float))
        raise _box_error(path, *where(i), f"'tracking_score' must be a finite number, got {_show(raw_scores[i], 40)}")
    score = np.array(raw_scores, dtype=np.float64).reshape(n)
    if n and not np.isfinite(score).all():
        i = int(np.flatnonzero(~np.isfinite(score))[0])
        raise _box_error(path, *where(i), f"'tracking_score' must be a finite number, got {_show(raw_scores[i], 40)}")
    ids = [b["tracking_id"] for b in boxes]
    id_types = set(map(type, ids))
    if not id_types <= {str, int} or (str in id_types and "" in ids):
        i = next(i for i, v in enumerate(ids) if type(v) not in (str, int) or v == "")
        raise _box_error(path, *where(i), f"'tracking_id' must be a non-empty string, got {_show(ids[i], 40)}")
    if int in id_types:
        ids = [str(v) if type(v) is int else v for v in ids]
    pts = [b.get("num_pts") for b in boxes]
    given = np.fromiter((p is not None for p in pts), dtype=bool, count=n)
    num_points = np.full(n, -1, dtype=np.int32)
    for i in np.flatnonzero(given).tolist():
        p = pts[i]
        if type(p) not in (int, float) or not math.isfinite(p):
            raise _box_error(path, *where(i), f"'num_pts' is not an integer: {_show(p, 40)}")
        num_points[i] = int(p)
    frame_rows = [gt_index.get(t, -1) for t in tokens]
    scene = np.array([gt.frames["scene_name"][r] if r >= 0 and "scene_name" in gt.frames else "" for r in frame_rows], dtype=str) if tokens else np.zeros(0, dtype="<U1")
    ts = np.array([gt.frames["timestamp_us"][r] if r >= 0 else 0 for r in frame_rows], dtype=np.int64)
    counts = np.diff(np.append(starts_a, n)) if tokens else np.zeros(0, dtype=np.int64)
    track_id = np.array(ids, dtype=str) if n else np.zeros(0, dtype="<U1")
    check_track_ids(track_id, label, np.repeat(np.arange(len(tokens)), counts), scene, str(path), tokens, class_names)
    yaw = quaternion_yaw(rotation) if n else np.zeros(0)
    meta = Meta(kind="pred", dataset="nuscenes", box_frame="global", class_names=class_names,
                attribute_names=tuple(det["attribute_names"]), source=str(path),
                extra={"results_meta": doc["meta"], "results_meta_keys": list(doc["meta"]), "tracking": {"source": "results"}})
    frames = {"frame_id": np.array(tokens, dtype=str) if tokens else np.zeros(0, dtype="<U1"), "timestamp_us": ts}
    if "scene_name" in gt.frames:
        frames["scene_name"] = scene
    box_cols = {"center": center, "size": wlh[:, [1, 0, 2]], "yaw": yaw, "rotation": rotation, "velocity": velocity,
                "label": label, "score": score, "track_id": track_id, "num_points": num_points, "num_points_given": given}
    from fpeval.dataset import offsets_from_counts

    return make_dataset(meta, frames, box_cols, frame_offsets=offsets_from_counts(counts))


def check_track_ids(track_id: np.ndarray, label: np.ndarray, frame_of_box: np.ndarray, scene_of_frame: np.ndarray,
                    source: str | None, frame_ids: list[str], class_names: tuple[str, ...]) -> None:
    """Refuse a track id used twice in one sample or by two classes in one scene (module doc)."""
    if not len(track_id):
        return
    _, scene = np.unique(scene_of_frame[frame_of_box] if len(scene_of_frame) else np.zeros(len(track_id), dtype=str),
                         return_inverse=True)
    _, tid = np.unique(track_id, return_inverse=True)
    n_ids = int(tid.max()) + 1
    key_frame = frame_of_box.astype(np.int64) * n_ids + tid.reshape(-1)
    _, first, counts = np.unique(key_frame, return_index=True, return_counts=True)
    if (counts > 1).any():
        dup_key = np.flatnonzero(counts > 1)[0]
        rows = np.flatnonzero(key_frame == key_frame[first[dup_key]])
        f = int(frame_of_box[rows[1]])
        k = int(rows[1] - np.flatnonzero(frame_of_box == f)[0])
        raise InputError(source, f"sample {frame_ids[f]} box {k}: tracking_id '{track_id[rows[1]]}' appears twice in the sample",
                         field="tracking_id")
    key_scene = scene.reshape(-1).astype(np.int64) * n_ids + tid.reshape(-1)
    uniq, inverse = np.unique(key_scene, return_inverse=True)
    first_label = np.full(len(uniq), -1, dtype=np.int64)
    order = np.arange(len(track_id))[::-1]
    first_label[inverse[order]] = label[order]  # the last write is the first box of each key
    bad = np.flatnonzero(first_label[inverse] != label)
    if len(bad):
        r = int(bad[0])
        f = int(frame_of_box[r])
        k = int(r - np.flatnonzero(frame_of_box == f)[0])
        first_row = int(np.flatnonzero(inverse == inverse[r])[0])
        raise InputError(source, f"sample {frame_ids[f]} box {k}: tracking_id '{track_id[r]}' is a "
                         f"{class_names[label[r]]} here but a {class_names[label[first_row]]} earlier in the scene "
                         "(the devkit would interpolate and average scores across both classes)",
                         field="tracking_id")


def tracking_document(tracks: Dataset, gt: Dataset | None = None, name: str | None = None) -> dict:
    """The devkit's tracking submission document of ``tracks`` (global nuScenes predictions
    with ``track_id``). With ``gt``, samples of the split without boxes are written as ``[]``."""
    m = tracks.meta
    if m.kind != "pred" or m.dataset != "nuscenes":
        raise InputError(name, f"need nuScenes tracks, got kind '{m.kind}' dataset '{m.dataset}'", field="meta")
    if m.box_frame != "global":
        raise InputError(name, f"boxes are in the '{m.box_frame}' frame; the results format is global", field="meta")
    b = tracks.boxes
    tid = b["track_id"]
    if (tid == "").any():
        r = int(np.flatnonzero(tid == "")[0])
        f = int(np.searchsorted(tracks.frame_offsets, r, side="right") - 1)
        raise InputError(name, f"sample {tracks.frame_id[f]} box {r - int(tracks.frame_offsets[f])}: no track_id "
                         "(make tracks with 'fpeval track' first)", field="track_id", row=r)
    names = list(m.class_names)
    track_names = set(nuscenes_tracking()["tracking_names"])
    lab = b["label"].tolist()
    for r, c in enumerate(lab):
        if names[c] not in track_names:
            f = int(np.searchsorted(tracks.frame_offsets, r, side="right") - 1)
            raise InputError(name, f"sample {tracks.frame_id[f]} box {r - int(tracks.frame_offsets[f])}: class "
                             f"'{names[c]}' is not a tracking class", field="label", row=r)
    rotation = b.get("rotation")
    if rotation is None or np.isnan(rotation).any():
        yaw = b["yaw"]
        fill = np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], axis=1)
        rotation = fill if rotation is None else np.where(np.isnan(rotation), fill, rotation)
    center, size, vel = b["center"].tolist(), b["size"].tolist(), b["velocity"].tolist()
    rot, score, ids = rotation.tolist(), b["score"].tolist(), tid.tolist()
    results: dict[str, list[dict]] = {}
    for f, token in enumerate(tracks.frame_id.tolist()):
        out = []
        for i in range(int(tracks.frame_offsets[f]), int(tracks.frame_offsets[f + 1])):
            s = size[i]
            out.append({"sample_token": token, "translation": center[i], "size": [s[1], s[0], s[2]], "rotation": rot[i],
                        "velocity": vel[i], "tracking_id": ids[i], "tracking_name": names[lab[i]],
                        "tracking_score": score[i]})
        results[token] = out
    if gt is not None:
        split = set(gt.frame_id.tolist())
        outside = [t for t in results if t not in split]
        if outside:
            raise InputError(name, f"sample {outside[0]} is not in the ground truth's split", field="frame_id")
        for t in gt.frame_id.tolist():
            results.setdefault(t, [])
    meta = m.extra.get("results_meta") if isinstance(m.extra, dict) else None
    meta = dict(meta) if isinstance(meta, dict) else dict(DEFAULT_META)
    return {"results": results, "meta": meta}


def write_tracking_results(doc: dict, path: str | Path) -> None:
    """Write a tracking document as ``pub_test.py`` does (``json.dump``)."""
    text = json.dumps(doc)
    with atomic_output(path, "w") as fh:
        fh.write(text)
