"""nuScenes detection results JSON <-> fpeval predictions.

:func:`read_results` validates a results file the way the devkit's ``load_prediction`` /
``DetectionBox`` do (and ``DetectionEval``'s sample-set check) and returns an fpeval
:class:`~fpeval.dataset.Dataset` of kind ``pred`` in the global frame. Order is kept: frames
in results key order (for a predefined split; custom splits take the split's sample order, as
the devkit's ``load_prediction_of_sample_tokens`` rebuilds the dict), boxes in list order, so
(frame order, box order) is the devkit's ``pred_boxes.all`` order that decides score ties.

:func:`results_document` / :func:`write_results` go back to the official submission format;
``read_results`` then ``write_results`` reproduces the sample key order and every value
(sizes back to [w, l, h]; ``num_pts`` written only where it was given; ``ego_translation``,
which the devkit ignores, is not kept).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable
from operator import itemgetter
from pathlib import Path

import numpy as np

from fpeval import filetype
from fpeval.atomic import atomic_output
from fpeval.converters.nuscenes_tables import _gc_paused, detection_data, quaternion_yaw
from fpeval.dataset import Dataset, Meta, make_dataset
from fpeval.errors import InputError

REQUIRED = ("sample_token", "translation", "size", "rotation", "velocity", "detection_name", "attribute_name")
DEFAULT_META = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}


def _load(path: Path) -> object:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(str(path), "no such file") from None
    except IsADirectoryError:
        raise InputError(str(path), "is a folder, expected a results JSON file") from None
    kind = filetype.guess(raw[:64])
    if kind not in ("json", "text"):
        raise InputError(str(path), f"not a results JSON ({filetype.DESCRIPTIONS[kind]})")
    try:
        import orjson  # optional speed-up; it refuses the NaN token, then the stdlib parser is used

        try:
            return orjson.loads(raw)
        except orjson.JSONDecodeError:
            pass
    except ImportError:
        pass
    try:
        return json.loads(raw)
    except json.JSONDecodeError as exc:
        raise InputError(str(path), f"not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except UnicodeDecodeError as exc:
        raise InputError(str(path), f"not UTF-8 text ({exc.reason})") from None


def _box_error(path: Path, token: str, index: int, problem: str) -> InputError:
    return InputError(str(path), problem, field=f"results[{token}]", row=f"box {index}")


def _locate(path: Path, tokens: list[str], starts: list[int], flat: int) -> tuple[str, int]:
    """flat box number -> (sample token, index within the sample)."""
    s = int(np.searchsorted(np.asarray(starts), flat, side="right")) - 1
    return tokens[s], flat - starts[s]


def _vectors(path: Path, values: list, width: int, field: str, nan_ok: bool, where: Callable[[int], tuple[str, int]]) -> np.ndarray:
    """list of length-``width`` lists of numbers -> (N, width) float64, or an error naming the box."""
    arr = None
    try:
        arr = np.array(values, dtype=np.float64)
    except (TypeError, ValueError):
        pass
    if arr is None or arr.shape != (len(values), width):
        for i, v in enumerate(values):
            ok = isinstance(v, (list, tuple)) and len(v) == width
            if ok:
                try:
                    np.array(v, dtype=np.float64)
                except (TypeError, ValueError):
                    ok = False
            if not ok:
                tok, k = where(i)
                raise _box_error(path, tok, k, f"'{field}' must be {width} numbers, got {json.dumps(v)[:80]}")
        raise AssertionError("unreachable")
    bad = np.isinf(arr) | (np.isnan(arr) if not nan_ok else False)
    if bad.any():
        i = int(np.flatnonzero(bad.any(axis=1))[0])
        tok, k = where(i)
        what = "infinite" if np.isinf(arr[i]).any() else "NaN"
        raise _box_error(path, tok, k, f"'{field}' is {what}: {values[i]}" + (" (NaN is allowed only in velocity)" if what == "NaN" else ""))
    return arr


_STRING = re.compile(rb'"([^"\\]*)"')
_LIST_END = re.compile(rb"\}\s*\]")
_EMPTY_LIST = re.compile(rb"\[\s*\]")
_WS = frozenset(b" \t\r\n")
BATCH_BOXES = 100_000


def _skip_ws(raw: bytes, i: int) -> int:
    while i < len(raw) and raw[i] in _WS:
        i += 1
    return i


def _skip_value(raw: bytes, i: int) -> int | None:
    """End (exclusive) of the JSON value starting at ``i`` (a small one, e.g. ``meta``), or None."""
    n = len(raw)
    if i >= n:
        return None
    if raw[i] in b"[{":
        depth, in_str, j = 0, False, i
        while j < n:
            c = raw[j]
            if in_str:
                if c == 0x5C:  # backslash: skip the escaped character
                    j += 1
                elif c == 0x22:
                    in_str = False
            elif c == 0x22:
                in_str = True
            elif c in b"[{":
                depth += 1
            elif c in b"]}":
                depth -= 1
                if depth == 0:
                    return j + 1
            j += 1
        return None
    if raw[i] == 0x22:
        j = i + 1
        while j < n:
            if raw[j] == 0x5C:
                j += 2
                continue
            if raw[j] == 0x22:
                return j + 1
            j += 1
        return None
    j = i
    while j < n and raw[j] not in b",}] \t\r\n":
        j += 1
    return j if j > i else None


def _scan(raw: bytes) -> tuple[bytes | None, list[tuple[str, int, int]]] | None:
    """Structure of a results file without parsing the boxes: (meta text, [(token, start, end)]).

    Every sample's list is cut out between its ``[`` and the first ``}`` + ``]`` (boxes hold no
    nested objects); anything unusual (escapes in keys, duplicate keys, a list of non-objects,
    other layouts) returns None and the caller parses the whole file instead.
    """
    i = _skip_ws(raw, 0)
    if i >= len(raw) or raw[i] != 0x7B:
        return None
    i += 1
    meta: bytes | None = None
    spans: list[tuple[str, int, int]] | None = None
    while True:
        i = _skip_ws(raw, i)
        if i < len(raw) and raw[i] == 0x7D:
            break
        m = _STRING.match(raw, i)
        if m is None:
            return None
        key = m.group(1)
        i = _skip_ws(raw, m.end())
        if i >= len(raw) or raw[i] != 0x3A:
            return None
        i = _skip_ws(raw, i + 1)
        if key == b"results":
            if spans is not None or i >= len(raw) or raw[i] != 0x7B:
                return None
            spans, seen = [], set()
            i = _skip_ws(raw, i + 1)
            while i < len(raw) and raw[i] != 0x7D:
                k = _STRING.match(raw, i)
                if k is None:
                    return None
                j = _skip_ws(raw, k.end())
                if j >= len(raw) or raw[j] != 0x3A:
                    return None
                j = _skip_ws(raw, j + 1)
                if j >= len(raw) or raw[j] != 0x5B:
                    return None
                e = _EMPTY_LIST.match(raw, j)
                if e is not None:
                    end = e.end()
                else:
                    if raw[_skip_ws(raw, j + 1)] != 0x7B:
                        return None
                    e = _LIST_END.search(raw, j)
                    if e is None:
                        return None
                    end = e.end()
                token = k.group(1).decode()
                if token in seen:
                    return None
                seen.add(token)
                spans.append((token, j, end))
                i = _skip_ws(raw, end)
                if i < len(raw) and raw[i] == 0x2C:
                    i = _skip_ws(raw, i + 1)
            i += 1
        else:
            end = _skip_value(raw, i)
            if end is None:
                return None
            if key == b"meta":
                if meta is not None:
                    return None
                meta = raw[i:end]
            i = end
        i = _skip_ws(raw, i)
        if i < len(raw) and raw[i] == 0x2C:
            i += 1
            continue
        if i < len(raw) and raw[i] == 0x7D:
            break
        return None
    if _skip_ws(raw, i + 1) != len(raw) or spans is None:
        return None
    return meta, spans


def read_results(path: str | Path, gt: Dataset, allow_missing_samples: bool = False,
                 gt_path: str | None = None) -> Dataset:
    """Read and validate a nuScenes results JSON against converted ground truth ``gt``.

    Errors (one line, naming the sample token and box index): no ``meta`` / ``results``; a
    sample that is not a list; more than ``max_boxes_per_sample`` boxes; a missing field;
    translation / size / rotation not 3 / 3 / 4 numbers or NaN; velocity not 2 numbers (NaN
    allowed); unknown detection or attribute name; a score that ``float()`` rejects or NaN;
    samples of the split missing (unless ``allow_missing_samples``); samples not in the split
    (predefined splits; a custom split ignores them, as the devkit does).

    Memory: the file is scanned for its structure and each sample's box list is parsed on its
    own and turned into arrays in batches, so the boxes never all exist as Python objects.
    """
    if gt.meta.dataset != "nuscenes" or gt.meta.kind != "gt":
        raise InputError(gt_path, f"the ground truth must be a nuScenes GT file (fpeval convert nuscenes), got {gt.meta.dataset} {gt.meta.kind}",
                         field="meta")
    with _gc_paused():  # millions of short-lived containers, no cycles
        return _read_results(path, gt, allow_missing_samples)


def _read_results(path: str | Path, gt: Dataset, allow_missing_samples: bool = False) -> Dataset:
    """:func:`read_results` with the GT already checked (garbage collection paused by the caller)."""
    path = Path(path)
    det = detection_data()
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(str(path), "no such file") from None
    except IsADirectoryError:
        raise InputError(str(path), "is a folder, expected a results JSON file") from None
    kind = filetype.guess(raw[:64])
    if kind not in ("json", "text"):
        raise InputError(str(path), f"not a results JSON ({filetype.DESCRIPTIONS[kind]})")
    scanned = None if _FORCE_WHOLE else _scan(raw)
    loads = _loads_function()
    if scanned is not None and scanned[0] is not None:
        try:
            meta_doc = loads(scanned[0])
        except (json.JSONDecodeError, UnicodeDecodeError):
            scanned = None
    if scanned is not None and scanned[0] is not None:
        spans = {t: (a, b) for t, a, b in scanned[1]}
        keys = [t for t, _, _ in scanned[1]]

        def sample_list(tok: str) -> object:
            a, b = spans[tok]
            try:
                return loads(raw[a:b])
            except (json.JSONDecodeError, UnicodeDecodeError):
                raise _Fallback from None
    else:
        doc = _load(path)
        if not isinstance(doc, dict):
            raise InputError(str(path), "a results file must be a JSON object with 'meta' and 'results'")
        if "results" not in doc:
            raise InputError(str(path), "no field 'results' (the results format changed in 2019: {'meta': ..., 'results': ...})", field="results")
        if "meta" not in doc:
            raise InputError(str(path), "no field 'meta'", field="meta")
        results = doc["results"]
        if not isinstance(results, dict):
            raise InputError(str(path), "must map sample tokens to lists of boxes", field="results")
        meta_doc = doc["meta"]
        keys = list(results)

        def sample_list(tok: str) -> object:
            return results[tok]
    del scanned
    predefined = bool(gt.meta.extra.get("predefined_split", True))
    gt_index = gt.frame_index()
    extra = [k for k in keys if k not in gt_index]
    if extra and predefined:
        raise InputError(str(path), f"sample {extra[0]} is not in the ground truth's split '{gt.meta.extra.get('split')}' "
                         f"({len(extra)} such samples; the devkit requires the same sample set)", field="results")
    present = set(keys)
    missing = [t for t in gt.frame_id.tolist() if t not in present]
    if missing and not allow_missing_samples:
        raise InputError(str(path), f"sample {missing[0]} of the split is missing ({len(missing)} of {gt.num_frames} missing; "
                         "use --allow-missing-samples to score a subset)", field="results")
    tokens = [k for k in keys if k in gt_index] if predefined else [t for t in gt.frame_id.tolist() if t in present]

    max_boxes = int(det["max_boxes_per_sample"])
    parts: list[dict[str, np.ndarray]] = []
    counts: list[int] = []
    batch: list[dict] = []
    batch_tokens: list[str] = []
    batch_starts: list[int] = []

    def flush() -> None:
        if batch_tokens:
            parts.append(_box_columns(path, det, batch, batch_tokens, batch_starts))
        batch.clear()
        batch_tokens.clear()
        batch_starts.clear()

    try:
        for tok in tokens:
            lst = sample_list(tok)
            if not isinstance(lst, list):
                raise InputError(str(path), f"must be a list of boxes, got {type(lst).__name__}", field=f"results[{tok}]")
            if len(lst) > max_boxes:
                raise InputError(str(path), f"{len(lst)} boxes; at most {max_boxes} per sample are allowed", field=f"results[{tok}]")
            batch_tokens.append(tok)
            batch_starts.append(len(batch))
            batch.extend(lst)
            counts.append(len(lst))
            if len(batch) >= BATCH_BOXES:
                flush()
        flush()
    except _Fallback:  # a box list the structural scan cut wrongly: parse the whole file
        return _read_results_whole(path, gt, allow_missing_samples)
    cols = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else _box_columns(path, det, [], [], [])
    wlh = cols["wlh"]
    frame_rows = np.array([gt_index[t] for t in tokens], dtype=np.int64)
    frames = {name: col[frame_rows] for name, col in gt.frames.items()}
    meta = Meta(kind="pred", dataset="nuscenes", box_frame="global", class_names=gt.meta.class_names,
                attribute_names=gt.meta.attribute_names, source=str(path), allow_zero_size=bool((wlh == 0).any()),
                extra={"version": gt.meta.extra.get("version"), "split": gt.meta.extra.get("split"),
                       "predefined_split": predefined, "results_meta": meta_doc,
                       # meta.json is written with sorted keys: remember the file's own key order
                       "results_meta_keys": list(meta_doc) if isinstance(meta_doc, dict) else None,
                       "missing_samples": len(missing)})
    return make_dataset(
        meta, frames=frames,
        boxes={"center": cols["center"], "size": wlh[:, [1, 0, 2]],
               "yaw": quaternion_yaw(cols["rotation"]) if len(wlh) else np.zeros(0),
               "rotation": cols["rotation"], "velocity": cols["velocity"], "label": cols["label"], "score": cols["score"],
               "attribute": cols["attribute"], "num_points": cols["num_points"], "num_points_given": cols["given"]},
        frame_offsets=np.concatenate([[0], np.cumsum(np.asarray(counts, dtype=np.int64))]).astype(np.int64),
    )


class _Fallback(Exception):
    """The structural scan of a results file cut a box list wrongly."""


def _read_results_whole(path: Path, gt: Dataset, allow_missing_samples: bool) -> Dataset:
    global _FORCE_WHOLE
    _FORCE_WHOLE = True
    try:
        return _read_results(path, gt, allow_missing_samples)
    finally:
        _FORCE_WHOLE = False


_FORCE_WHOLE = False


def _loads_function() -> Callable[[bytes], object]:
    try:
        import orjson

        def loads(b: bytes) -> object:
            try:
                return orjson.loads(b)
            except orjson.JSONDecodeError:
                return json.loads(b)  # NaN / Infinity tokens, which orjson refuses
        return loads
    except ImportError:
        return json.loads


def _box_columns(path: Path, det: dict, boxes: list, tokens: list[str], starts: list[int]) -> dict[str, np.ndarray]:
    """Validate one batch of boxes (``tokens[k]``'s boxes start at ``starts[k]``) into arrays."""

    def where(i: int) -> tuple[str, int]:
        return _locate(path, tokens, starts, i)

    n = len(boxes)

    try:
        fields = list(map(itemgetter(*REQUIRED), boxes))
    except (KeyError, TypeError):
        for i, b in enumerate(boxes):
            tok, k = where(i)
            if not isinstance(b, dict):
                raise _box_error(path, tok, k, "a box must be a JSON object") from None
            for name in REQUIRED:
                if name not in b:
                    raise _box_error(path, tok, k, f"missing field '{name}'") from None
        raise
    cols = list(zip(*fields, strict=True)) if n else [[] for _ in REQUIRED]
    s_tok, trans, size, rot, vel, names, attrs = cols
    for i, t in enumerate(s_tok):
        if type(t) is not str:
            tok, k = where(i)
            raise _box_error(path, tok, k, f"'sample_token' must be a string, got {json.dumps(t)[:40]}")
    center = _vectors(path, list(trans), 3, "translation", False, where) if n else np.zeros((0, 3))
    wlh = _vectors(path, list(size), 3, "size", False, where) if n else np.zeros((0, 3))
    rotation = _vectors(path, list(rot), 4, "rotation", False, where) if n else np.zeros((0, 4))
    velocity = _vectors(path, list(vel), 2, "velocity", True, where) if n else np.zeros((0, 2))
    if (wlh < 0).any():
        i = int(np.flatnonzero((wlh < 0).any(axis=1))[0])
        raise _box_error(path, *where(i), f"'size' must not be negative: {list(size[i])}")
    zero_q = (rotation == 0).all(axis=1)
    if zero_q.any():
        raise _box_error(path, *where(int(np.flatnonzero(zero_q)[0])), "'rotation' is the zero quaternion")
    class_index = {c: i for i, c in enumerate(det["class_names"])}
    attr_index = {a: i for i, a in enumerate(det["attribute_names"])}
    attr_index[""] = -1
    try:
        label = np.fromiter((class_index.get(c, -1) for c in names), dtype=np.int64, count=n)
        attribute = np.fromiter((attr_index.get(a, -2) for a in attrs), dtype=np.int64, count=n)
    except TypeError:  # unhashable name
        label = np.array([class_index.get(c, -1) if isinstance(c, str) else -1 for c in names], dtype=np.int64)
        attribute = np.array([attr_index.get(a, -2) if isinstance(a, str) else -2 for a in attrs], dtype=np.int64)
    if (label < 0).any():
        i = int(np.flatnonzero(label < 0)[0])
        raise _box_error(path, *where(i), f"unknown detection_name {json.dumps(names[i])[:60]} (one of {', '.join(det['class_names'])})")
    if (attribute < -1).any():
        i = int(np.flatnonzero(attribute < -1)[0])
        raise _box_error(path, *where(i), f"unknown attribute_name {json.dumps(attrs[i])[:60]} (one of {', '.join(det['attribute_names'])} or '')")

    raw_scores = [b.get("detection_score", -1.0) for b in boxes]
    score = None
    try:
        score = np.array(raw_scores, dtype=np.float64)
        if score.shape != (n,):
            score = None
    except (TypeError, ValueError):
        pass
    if score is None:
        for i, s in enumerate(raw_scores):
            try:
                float(s)
            except (TypeError, ValueError):
                raise _box_error(path, *where(i), f"'detection_score' is not a number: {json.dumps(s)[:40]}") from None
        raise AssertionError("unreachable")
    if not np.isfinite(score).all():
        i = int(np.flatnonzero(~np.isfinite(score))[0])
        raise _box_error(path, *where(i), f"'detection_score' must be a finite number, got {raw_scores[i]}")

    raw_pts = [b.get("num_pts") for b in boxes]
    given = np.fromiter((p is not None for p in raw_pts), dtype=bool, count=n)
    num_points = np.full(n, -1, dtype=np.int64)
    for i in np.flatnonzero(given).tolist():
        p = raw_pts[i]
        try:
            num_points[i] = int(p)  # the devkit's int(content['num_pts'])
        except (TypeError, ValueError, OverflowError):
            raise _box_error(path, *where(i), f"'num_pts' is not an integer: {json.dumps(p)[:40]}") from None
    for i, b in enumerate(boxes):
        if "ego_translation" in b:
            e = b["ego_translation"]
            try:
                ok = len(e) == 3 and not any(math.isnan(float(x)) for x in e)
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise _box_error(path, *where(i), "'ego_translation' must be 3 numbers without NaN")

    return {"center": center, "wlh": wlh, "rotation": rotation, "velocity": velocity, "label": label,
            "attribute": attribute, "score": score, "num_points": num_points, "given": given}


def results_document(preds: Dataset, gt: Dataset | None = None, name: str | None = None) -> dict:
    """The official submission document of ``preds`` (global-frame nuScenes predictions).

    With ``gt``, every sample of the split must be covered: samples without predictions are
    written as ``[]`` (after the others, in split order) and samples outside the split are an
    error. More than 500 boxes in a sample is an error.
    """
    det = detection_data()
    m = preds.meta
    if m.kind != "pred" or m.dataset != "nuscenes":
        raise InputError(name, f"need nuScenes predictions, got kind '{m.kind}' dataset '{m.dataset}'", field="meta")
    if m.box_frame != "global":
        raise InputError(name, f"boxes are in the '{m.box_frame}' frame; the results format is global", field="meta")
    if tuple(m.class_names) != tuple(det["class_names"]):
        raise InputError(name, "class_names are not the 10 nuScenes detection classes", field="meta")
    max_boxes = int(det["max_boxes_per_sample"])
    counts = np.diff(preds.frame_offsets)
    if (counts > max_boxes).any():
        f = int(np.flatnonzero(counts > max_boxes)[0])
        raise InputError(name, f"{counts[f]} boxes; at most {max_boxes} per sample", field=f"frame {preds.frame_id[f]}")
    b = preds.boxes
    rotation = b.get("rotation")
    if rotation is None or np.isnan(rotation).any():
        # npz predictions without quaternions (e.g. from fpeval's own model): yaw-only rotations
        yaw = b["yaw"]
        fill = np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], axis=1)
        rotation = fill if rotation is None else np.where(np.isnan(rotation), fill, rotation)
    classes = list(m.class_names)
    attrs = list(m.attribute_names)
    given = b.get("num_points_given", np.zeros(preds.num_boxes, dtype=bool))
    center, size, vel = b["center"].tolist(), b["size"].tolist(), b["velocity"].tolist()
    rot, score, label, attr, pts = rotation.tolist(), b["score"].tolist(), b["label"].tolist(), b["attribute"].tolist(), b["num_points"].tolist()
    results: dict[str, list[dict]] = {}
    for f, token in enumerate(preds.frame_id.tolist()):
        out = []
        for i in range(int(preds.frame_offsets[f]), int(preds.frame_offsets[f + 1])):
            s = size[i]
            box = {"sample_token": token, "translation": center[i], "size": [s[1], s[0], s[2]], "rotation": rot[i],
                   "velocity": vel[i], "detection_name": classes[label[i]], "detection_score": score[i],
                   "attribute_name": attrs[attr[i]] if attr[i] >= 0 else ""}
            if given[i]:
                box["num_pts"] = pts[i]
            out.append(box)
        results[token] = out
    if gt is not None:
        split = set(gt.frame_id.tolist())
        outside = [t for t in results if t not in split]
        if outside:
            raise InputError(name, f"sample {outside[0]} is not in the ground truth's split", field="frame_id")
        for t in gt.frame_id.tolist():
            results.setdefault(t, [])
    meta = m.extra.get("results_meta")
    if isinstance(meta, dict):
        order = m.extra.get("results_meta_keys") or []
        meta = {**{k: meta[k] for k in order if k in meta}, **meta}
    elif meta is None:
        meta = dict(DEFAULT_META)
    return {"meta": meta, "results": results}


def write_results(doc: dict, path: str | Path) -> None:
    """Write a results document as the devkit's own tools do (``json.dump``; NaN as ``NaN``)."""
    text = json.dumps(doc)
    with atomic_output(path, "w") as fh:
        fh.write(text)
