"""nuScenes detection results JSON <-> fpeval predictions.

:func:`read_results` validates a results file the way the devkit's ``load_prediction`` /
``DetectionBox`` do (and ``DetectionEval``'s sample-set check), more strictly where the devkit
coerces or silently drops (numbers must be JSON numbers, sample tokens unique, each box's
``sample_token`` its key, ``meta`` an object), and returns an fpeval
:class:`~fpeval.dataset.Dataset` of kind ``pred`` in the global frame. Order is kept: frames
in results key order (for a predefined split; custom splits take the split's sample order, as
the devkit's ``load_prediction_of_sample_tokens`` rebuilds the dict), boxes in list order, so
(frame order, box order) is the devkit's ``pred_boxes.all`` order that decides score ties.

Two decoders give the same Dataset: the fast one (msgspec Structs, typed, one decode per batch
of samples) and the checking one (the stdlib parser, then Python checks that name the box). A
batch the fast decoder refuses for any reason is read again by the checking one, which either
accepts it (e.g. an ``Infinity``-free file layout msgspec does not handle) or gives the error.

:func:`results_document` / :func:`write_results` go back to the official submission format;
``read_results`` then ``write_results`` reproduces the sample key order and every value
(sizes back to [w, l, h]; ``num_pts`` written only where it was given; ``ego_translation``,
which the devkit ignores, is not kept).
"""

from __future__ import annotations

import json
import math
import mmap
import os
import re
from collections import deque
from collections.abc import Callable, Iterator
from itertools import chain, islice, repeat
from operator import attrgetter, itemgetter
from pathlib import Path

import numpy as np

from fpeval import filetype
from fpeval.atomic import atomic_output
from fpeval.converters.nuscenes_results_scan import ScanTables, scan_groups
from fpeval.converters.nuscenes_tables import _gc_paused, detection_data, quaternion_yaw
from fpeval.dataset import Dataset, Meta, make_dataset, validate
from fpeval.errors import InputError

REQUIRED = ("sample_token", "translation", "size", "rotation", "velocity", "detection_name", "attribute_name")
DEFAULT_META = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}
NUMBER_TYPES = frozenset((int, float))  # what the stdlib parser makes of JSON numbers (bool is not one)


class _Duplicates(dict):
    """A JSON object that had a repeated key (the first repeated key in ``duplicate``)."""

    duplicate: str = ""


def _pairs(pairs: list[tuple[str, object]]) -> dict:
    d = dict(pairs)
    if len(d) == len(pairs):
        return d
    seen: set[str] = set()
    out = _Duplicates(d)
    out.duplicate = next(k for k, _ in pairs if k in seen or seen.add(k))
    return out


def _load(path: Path) -> object:
    """The whole file, stdlib parser (NaN tokens allowed), repeated keys remembered."""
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
        return json.loads(raw, object_pairs_hook=_pairs)
    except json.JSONDecodeError as exc:
        raise InputError(str(path), f"not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except UnicodeDecodeError as exc:
        raise InputError(str(path), f"not UTF-8 text ({exc.reason})") from None
    except RecursionError:
        raise InputError(str(path), "JSON nested too deeply (a results file is an object of box lists)") from None


#: A box without ``velocity``: refused by every reader with these words (the devkit reads the
#: field from every box; a dict of arrays without it would otherwise score vel_err 1.0).
MISSING_VELOCITY = "missing field 'velocity' (vx, vy of every box, NaN where unknown: the devkit reads it from every box)"


def _box_error(path: Path, token: str, index: int, problem: str) -> InputError:
    return InputError(str(path), problem, field=f"results[{token}]", row=f"box {index}")


def _duplicate_error(path: Path, token: str) -> InputError:
    return InputError(str(path), f"sample {token} appears more than once (sample tokens must be unique; "
                      "a repeated key would replace the earlier boxes)", field="results")


def _locate(path: Path, tokens: list[str], starts: list[int], flat: int) -> tuple[str, int]:
    """flat box number -> (sample token, index within the sample)."""
    s = int(np.searchsorted(np.asarray(starts), flat, side="right")) - 1
    return tokens[s], flat - starts[s]


def _show(v: object, n: int = 80) -> str:
    try:
        return json.dumps(v)[:n]
    except (TypeError, ValueError):
        return repr(v)[:n]


def _vectors(path: Path, values: list, width: int, field: str, nan_ok: bool, where: Callable[[int], tuple[str, int]]) -> np.ndarray:
    """list of length-``width`` lists of JSON numbers -> (N, width) float64, or an error naming the box."""
    arr = None
    try:
        arr = np.array(values, dtype=np.float64)
    except (TypeError, ValueError):
        pass
    ok_types = arr is not None and arr.shape == (len(values), width) and set(map(type, chain.from_iterable(values))) <= NUMBER_TYPES
    if not ok_types:
        for i, v in enumerate(values):
            if not (isinstance(v, list) and len(v) == width and all(type(x) in NUMBER_TYPES for x in v)):
                tok, k = where(i)
                raise _box_error(path, tok, k, f"'{field}' must be {width} numbers, got {_show(v)}")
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
BATCH_BOXES = 100_000  # checking decoder: boxes turned into columns at once
BATCH_BYTES = 16 << 20  # fast decoder: bytes of sample lists decoded at once (~40 k boxes)
# column scanner: smaller batches keep both scanning threads busy to the end of a file
SCAN_BATCH_BYTES = 4 << 20
DROP_BYTES = 64 << 20  # mapped file pages given back after this many bytes are scanned


def _drop_pages(raw: bytes | mmap.mmap) -> None:
    """Give the mapped file's pages back (they are re-read from the page cache if touched again)."""
    if isinstance(raw, mmap.mmap) and hasattr(mmap, "MADV_DONTNEED"):
        raw.madvise(mmap.MADV_DONTNEED)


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


def _scan(raw: bytes, path: Path | None = None) -> tuple[bytes | None, list[tuple[str, int, int]]] | None:
    """Structure of a results file without parsing the boxes: (meta text, [(token, start, end)]).

    Every sample's list is cut out between its ``[`` and the first ``}`` + ``]`` (boxes hold no
    nested objects); anything unusual (escapes in keys, a list of non-objects, other layouts)
    returns None and the caller parses the whole file instead. A repeated sample token or a
    repeated ``meta`` / ``results`` key is an error.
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
            if spans is not None:
                raise InputError(str(path), "the key 'results' appears more than once", field="results")
            if i >= len(raw) or raw[i] != 0x7B:
                return None
            spans, seen, dropped = [], set(), i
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
                    raise _duplicate_error(path, token)
                seen.add(token)
                spans.append((token, j, end))
                i = _skip_ws(raw, end)
                if i < len(raw) and raw[i] == 0x2C:
                    i = _skip_ws(raw, i + 1)
                if i - dropped > DROP_BYTES:
                    _drop_pages(raw)
                    dropped = i
            i += 1
        else:
            end = _skip_value(raw, i)
            if end is None:
                return None
            if key == b"meta":
                if meta is not None:
                    raise InputError(str(path), "the key 'meta' appears more than once", field="meta")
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

    Errors (one line, naming the sample token and box index): no ``meta`` / ``results``;
    ``meta`` not an object; a sample token twice; a sample that is not a list; more than
    ``max_boxes_per_sample`` boxes; a missing field; a box whose ``sample_token`` is not its
    key; translation / size / rotation not 3 / 3 / 4 JSON numbers or NaN; velocity not 2 JSON
    numbers (the NaN token allowed); unknown detection or attribute name; a score that is not
    a finite number; ``num_pts`` not a number; samples of the split missing (unless
    ``allow_missing_samples``); samples not in the split (predefined splits; a custom split
    ignores them, as the devkit does).

    Memory: the file is mapped and scanned for its structure, and batches of samples are
    decoded and turned into arrays in turn (the mapped pages given back after each), so the
    boxes never all exist as Python objects.
    """
    if gt.meta.dataset != "nuscenes" or gt.meta.kind != "gt":
        raise InputError(gt_path, f"the ground truth must be a nuScenes GT file (fpeval convert nuscenes), got {gt.meta.dataset} {gt.meta.kind}",
                         field="meta")
    with _gc_paused():  # millions of short-lived containers, no cycles
        preds = _read_results(path, gt, allow_missing_samples)
    validate(preds, str(path))  # the format's value rules (every reader's), naming the results file
    return preds


def _map(path: Path) -> bytes | mmap.mmap:
    """The file's bytes, memory-mapped (read-only) unless empty."""
    try:
        fh = open(path, "rb")
    except FileNotFoundError:
        raise InputError(str(path), "no such file") from None
    except IsADirectoryError:
        raise InputError(str(path), "is a folder, expected a results JSON file") from None
    with fh:
        if os.fstat(fh.fileno()).st_size == 0:
            return b""
        return mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)


def _read_results(path: str | Path, gt: Dataset, allow_missing_samples: bool = False) -> Dataset:
    """:func:`read_results` with the GT already checked (garbage collection paused by the caller)."""
    path = Path(path)
    raw = _map(path)
    try:
        return _read_mapped(path, raw, gt, allow_missing_samples)
    finally:
        if isinstance(raw, mmap.mmap):
            try:
                raw.close()
            except BufferError:  # a view still alive (only on an error path): the GC closes it
                pass


def _meta_object(path: Path, meta_doc: object) -> dict:
    if not isinstance(meta_doc, dict):
        raise InputError(str(path), f"must be a JSON object, got {_json_type(meta_doc)}", field="meta")
    return meta_doc


def _json_type(v: object) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null"}.get(type(v), "a number")


def _read_mapped(path: Path, raw: bytes | mmap.mmap, gt: Dataset, allow_missing_samples: bool) -> Dataset:
    det = detection_data()
    kind = filetype.guess(raw[:64])
    if kind not in ("json", "text"):
        raise InputError(str(path), f"not a results JSON ({filetype.DESCRIPTIONS[kind]})")
    scanned = None if _FORCE_WHOLE else _scan(raw, path)
    meta_doc: object = None
    if scanned is not None and scanned[0] is not None:
        try:
            meta_doc = json.loads(scanned[0], object_pairs_hook=_pairs)
        except (json.JSONDecodeError, UnicodeDecodeError):
            scanned = None
    fast = None
    columns = False  # the structure is known: batches go to the column scanner, then msgspec
    if scanned is not None and scanned[0] is not None:
        spans = {t: (a, b) for t, a, b in scanned[1]}
        keys = [t for t, _, _ in scanned[1]]
        fast = _fast_decoder()
        columns = os.environ.get("FPEVAL_JSON", "") not in ("stdlib", "msgspec")

        def sample_list(tok: str) -> object:
            a, b = spans[tok]
            try:
                return json.loads(raw[a:b])
            except (json.JSONDecodeError, UnicodeDecodeError):
                raise _Fallback from None
    else:
        _drop_pages(raw)
        doc = _load(path)
        if not isinstance(doc, dict):
            raise InputError(str(path), "a results file must be a JSON object with 'meta' and 'results'")
        if isinstance(doc, _Duplicates) and doc.duplicate in ("meta", "results"):
            raise InputError(str(path), f"the key '{doc.duplicate}' appears more than once", field=doc.duplicate)
        if "results" not in doc:
            raise InputError(str(path), "no field 'results' (the results format changed in 2019: {'meta': ..., 'results': ...})", field="results")
        if "meta" not in doc:
            raise InputError(str(path), "no field 'meta'", field="meta")
        results = doc["results"]
        if not isinstance(results, dict):
            raise InputError(str(path), "must map sample tokens to lists of boxes", field="results")
        if isinstance(results, _Duplicates):
            raise _duplicate_error(path, results.duplicate)
        meta_doc = doc["meta"]
        keys = list(results)

        def sample_list(tok: str) -> object:
            return results[tok]
    if isinstance(meta_doc, _Duplicates):
        raise InputError(str(path), f"the key '{meta_doc.duplicate}' appears more than once", field="meta")
    meta_doc = _meta_object(path, meta_doc)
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

    def checked(group: list[str]) -> None:
        """The checking decoder for the samples ``group`` (exact errors)."""
        batch: list[dict] = []
        batch_tokens: list[str] = []
        batch_starts: list[int] = []

        def flush() -> None:
            if batch_tokens:
                parts.append(_box_columns(path, det, batch, batch_tokens, batch_starts))
            batch.clear()
            batch_tokens.clear()
            batch_starts.clear()

        for tok in group:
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

    try:
        if fast is None and not columns:
            checked(tokens)
        else:
            groups = _groups(tokens, spans, SCAN_BATCH_BYTES if columns else BATCH_BYTES)
            scans = _scan_ahead(raw, groups, spans, ScanTables(det["class_names"], det["attribute_names"]), max_boxes) \
                if columns else repeat(None)
            for group, got in zip(groups, scans, strict=False):  # repeat(None) is endless
                if got is None and fast is not None:
                    got = fast(raw, [spans[t] for t in group], group, det)
                if got is None:
                    checked(group)
                else:
                    parts.append(got[0])
                    counts.extend(got[1])
                _drop_pages(raw)
    except _Fallback:  # a box list the structural scan cut wrongly: parse the whole file
        return _read_results_whole(path, gt, allow_missing_samples)
    for part in parts:  # the column scanner's batches have theirs already
        if "yaw" not in part:
            part["yaw"] = quaternion_yaw(part["rotation"])
    cols = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if len(parts) > 1 else \
        parts[0] if parts else {**_box_columns(path, det, [], [], []), "yaw": np.zeros(0)}
    parts.clear()
    wlh = cols["wlh"]
    frame_rows = np.array([gt_index[t] for t in tokens], dtype=np.int64)
    frames = {name: col[frame_rows] for name, col in gt.frames.items()}
    meta = Meta(kind="pred", dataset="nuscenes", box_frame="global", class_names=gt.meta.class_names,
                attribute_names=gt.meta.attribute_names, source=str(path), allow_zero_size=bool((wlh == 0).any()),
                extra={"version": gt.meta.extra.get("version"), "split": gt.meta.extra.get("split"),
                       "predefined_split": predefined, "results_meta": meta_doc,
                       # meta.json is written with sorted keys: remember the file's own key order
                       "results_meta_keys": list(meta_doc),
                       "missing_samples": len(missing)})
    return make_dataset(
        meta, frames=frames,
        boxes={"center": cols["center"], "size": wlh[:, [1, 0, 2]], "yaw": cols["yaw"],
               "rotation": cols["rotation"], "velocity": cols["velocity"], "label": cols["label"], "score": cols["score"],
               "attribute": cols["attribute"], "num_points": cols["num_points"], "num_points_given": cols["given"]},
        frame_offsets=np.concatenate([[0], np.cumsum(np.asarray(counts, dtype=np.int64))]).astype(np.int64),
    )


SCAN_THREADS = 2  # batches scanned at once (the kernel releases the GIL)


def _scan_ahead(raw: bytes | mmap.mmap, groups: list[list[str]], spans: dict[str, tuple[int, int]],
                tables: ScanTables, max_boxes: int) -> Iterator[tuple[dict[str, np.ndarray], list[int]] | None]:
    """:func:`_scan_with_yaw` of each group, in order, computed on up to ``SCAN_THREADS`` threads
    (at most that many batches ahead of the consumer, so memory stays one batch per thread)."""
    threads = max(1, min(SCAN_THREADS, os.cpu_count() or 1, len(groups)))
    if threads == 1:
        for g in groups:
            yield _scan_with_yaw(raw, [spans[t] for t in g], g, tables, max_boxes)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=threads) as pool:
        todo = iter(groups)
        pending = deque(pool.submit(_scan_with_yaw, raw, [spans[t] for t in g], g, tables, max_boxes)
                        for g in islice(todo, threads))
        while pending:
            got = pending.popleft().result()
            nxt = next(todo, None)
            if nxt is not None:
                pending.append(pool.submit(_scan_with_yaw, raw, [spans[t] for t in nxt], nxt, tables, max_boxes))
            yield got


def _scan_with_yaw(raw: bytes | mmap.mmap, spans: list[tuple[int, int]], tokens: list[str], tables: ScanTables,
                   max_boxes: int) -> tuple[dict[str, np.ndarray], list[int]] | None:
    """:func:`scan_groups`, and the boxes' yaw with them (in the scanning thread: numpy's
    matmul releases the GIL, and yaw is row by row, so batches give the bits of one call)."""
    got = scan_groups(raw, spans, tokens, tables, max_boxes)
    if got is not None:
        got[0]["yaw"] = quaternion_yaw(got[0]["rotation"])
    return got


def _groups(tokens: list[str], spans: dict[str, tuple[int, int]], max_bytes: int) -> list[list[str]]:
    """Consecutive runs of ``tokens`` whose box lists add up to about ``max_bytes``."""
    out: list[list[str]] = []
    cur: list[str] = []
    size = 0
    for t in tokens:
        a, b = spans[t]
        cur.append(t)
        size += b - a
        if size >= max_bytes:
            out.append(cur)
            cur, size = [], 0
    if cur:
        out.append(cur)
    return out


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
_FAST: list = []  # the fast decoder, built once (empty: not built yet)


def _fast_decoder() -> Callable | None:
    """The msgspec decoder of batches, or None (msgspec missing, or ``FPEVAL_JSON=stdlib``)."""
    if os.environ.get("FPEVAL_JSON", "") == "stdlib":
        return None
    if not _FAST:
        try:
            import msgspec  # noqa: F401
        except ImportError:
            _FAST.append(None)
        else:
            _FAST.append(_make_fast())
    return _FAST[0]


def _make_fast() -> Callable:
    """Build the msgspec batch decoder (see :func:`_fast_batch`)."""
    import msgspec

    UNSET = msgspec.UNSET
    Unset = msgspec.UnsetType

    # JSON numbers only (msgspec refuses strings, booleans, null and out-of-range numbers here);
    # velocity's None is a NaN token rewritten (see fast below)
    vec3 = tuple[float, float, float]
    Box = msgspec.defstruct("Box", [
        ("sample_token", str), ("translation", vec3), ("size", vec3), ("rotation", tuple[float, float, float, float]),
        ("velocity", tuple[float | None, float | None]), ("detection_name", str), ("attribute_name", str),
        ("detection_score", float | Unset, UNSET), ("num_pts", int | Unset, UNSET), ("ego_translation", vec3 | Unset, UNSET),
    ], gc=False)
    decoder = msgspec.json.Decoder(list[list[Box]])
    errors = (msgspec.DecodeError, msgspec.ValidationError)
    fields = attrgetter("translation", "size", "rotation", "velocity", "detection_name", "attribute_name",
                        "detection_score", "num_pts", "ego_translation")
    token_of = attrgetter("sample_token")

    def fast(raw: bytes | mmap.mmap, spans: list[tuple[int, int]], tokens: list[str], det: dict):
        """(columns, box counts) of the samples ``tokens``, or None when anything is unusual."""
        blob = b"".join([b"[", b",".join([raw[a:b] for a, b in spans]), b"]"])
        nans = 0
        if b"NaN" in blob:
            # the devkit's json.dump writes NaN velocity as the token NaN, which msgspec refuses:
            # with no null in the batch, every null after this is one of them (checked below:
            # as many NaN velocities as rewritten tokens, and null fits nowhere else in a Box)
            if b"null" in blob:
                return None
            size = len(blob)
            blob = blob.replace(b"NaN", b"null")
            nans = len(blob) - size  # each rewrite adds one byte
        try:
            lists = decoder.decode(blob)
        except errors:
            return None
        del blob
        max_boxes = int(det["max_boxes_per_sample"])
        counts = [len(lst) for lst in lists]
        if len(lists) != len(tokens) or (counts and max(counts) > max_boxes):
            return None
        for tok, lst in zip(tokens, lists, strict=True):
            if lst and set(map(token_of, lst)) != {tok}:
                return None
        boxes = list(chain.from_iterable(lists))
        del lists
        n = len(boxes)
        if n == 0:
            return None
        trans, size, rot, vel, names, attrs, scores, pts, ego = zip(*map(fields, boxes), strict=True)
        del boxes
        center = np.fromiter(chain.from_iterable(trans), np.float64, 3 * n).reshape(n, 3)
        wlh = np.fromiter(chain.from_iterable(size), np.float64, 3 * n).reshape(n, 3)
        rotation = np.fromiter(chain.from_iterable(rot), np.float64, 4 * n).reshape(n, 4)
        if nans:
            velocity = np.array(vel, dtype=np.float64)  # None -> NaN
            if int(np.isnan(velocity).sum()) != nans:
                return None
        else:
            velocity = np.fromiter(chain.from_iterable(vel), np.float64, 2 * n).reshape(n, 2)
        if not (np.isfinite(center).all() and np.isfinite(wlh).all() and np.isfinite(rotation).all()
                and not np.isinf(velocity).any() and (wlh >= 0).all() and (rotation != 0).any(axis=1).all()):
            return None
        class_index, attr_index = _name_tables(det)
        label = np.fromiter(map(class_index.get, names, repeat(-1, n)), np.int64, n)
        attribute = np.fromiter(map(attr_index.get, attrs, repeat(-2, n)), np.int64, n)
        if (label < 0).any() or (attribute < -1).any():
            return None
        if scores.count(UNSET):
            score = np.fromiter((s if s is not UNSET else -1.0 for s in scores), np.float64, n)
        else:
            score = np.fromiter(scores, np.float64, n)
        if not np.isfinite(score).all():  # msgspec refuses out-of-range numbers: never taken
            return None
        num_points = np.full(n, -1, dtype=np.int64)
        if pts.count(UNSET) == n:
            given = np.zeros(n, dtype=bool)
        else:
            given = np.fromiter((p is not UNSET for p in pts), bool, n)
            try:
                num_points[given] = np.array([p for p in pts if p is not UNSET], dtype=np.int64)
            except OverflowError:
                return None
        if ego.count(UNSET) != n:
            e = np.array([x for x in ego if x is not UNSET], dtype=np.float64)
            if not np.isfinite(e).all():
                return None
        return ({"center": center, "wlh": wlh, "rotation": rotation, "velocity": velocity, "label": label,
                 "attribute": attribute, "score": score, "num_points": num_points, "given": given}, counts)

    return fast


def _name_tables(det: dict) -> tuple[dict, dict]:
    class_index = {c: i for i, c in enumerate(det["class_names"])}
    attr_index = {a: i for i, a in enumerate(det["attribute_names"])}
    attr_index[""] = -1
    return class_index, attr_index


def _number(v: object) -> bool:
    return type(v) in NUMBER_TYPES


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
            if "detection_name" not in b and "tracking_name" in b:
                raise InputError(str(path), f"{filetype.NUSCENES_TRACKING}; the detection metric does not read it",
                                 field=f"results[{tok}]", row=f"box {k}") from None
            for name in REQUIRED:
                if name not in b:
                    raise _box_error(path, tok, k, MISSING_VELOCITY if name == "velocity" else f"missing field '{name}'") from None
        raise
    cols = list(zip(*fields, strict=True)) if n else [[] for _ in REQUIRED]
    s_tok, trans, size, rot, vel, names, attrs = cols
    if n:
        bounds = [*starts, n]
        expected = list(chain.from_iterable(repeat(t, bounds[k + 1] - bounds[k]) for k, t in enumerate(tokens)))
        for i in [] if list(s_tok) == expected else range(n):
            t = s_tok[i]
            if t != expected[i]:
                tok, k = where(i)
                if type(t) is not str:
                    raise _box_error(path, tok, k, f"'sample_token' must be a string, got {_show(t, 40)}")
                raise _box_error(path, tok, k, f"'sample_token' is {_show(t, 40)}, not its results key")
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
    class_index, attr_index = _name_tables(det)
    label = np.array([class_index.get(c, -1) if isinstance(c, str) else -1 for c in names], dtype=np.int64)
    attribute = np.array([attr_index.get(a, -2) if isinstance(a, str) else -2 for a in attrs], dtype=np.int64)
    if (label < 0).any():
        i = int(np.flatnonzero(label < 0)[0])
        raise _box_error(path, *where(i), f"unknown detection_name {_show(names[i], 60)} (one of {', '.join(det['class_names'])})")
    if (attribute < -1).any():
        i = int(np.flatnonzero(attribute < -1)[0])
        raise _box_error(path, *where(i), f"unknown attribute_name {_show(attrs[i], 60)} (one of {', '.join(det['attribute_names'])} or '')")

    raw_scores = [b.get("detection_score", -1.0) for b in boxes]
    given_score = np.fromiter(("detection_score" in b for b in boxes), bool, n)
    for i, s in enumerate(raw_scores):
        if not _number(s):
            raise _box_error(path, *where(i), f"'detection_score' must be a finite number, got {_show(s, 40)}")
    score = np.array(raw_scores, dtype=np.float64).reshape(n)
    # scores outside [0, 1] are kept: the devkit scores them (the parity suite has such cases)
    bad = given_score & ~np.isfinite(score)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise _box_error(path, *where(i), f"'detection_score' must be a finite number, got {_show(raw_scores[i], 40)}")

    given = np.fromiter(("num_pts" in b for b in boxes), dtype=bool, count=n)
    num_points = np.full(n, -1, dtype=np.int64)
    for i in np.flatnonzero(given).tolist():
        p = boxes[i]["num_pts"]
        try:
            if not _number(p):
                raise TypeError
            num_points[i] = int(p)  # the devkit's int(content['num_pts'])
        except (TypeError, ValueError, OverflowError):
            raise _box_error(path, *where(i), f"'num_pts' is not an integer: {_show(p, 40)}") from None
    for i, b in enumerate(boxes):
        if "ego_translation" in b:
            e = b["ego_translation"]
            ok = isinstance(e, list) and len(e) == 3 and all(_number(x) and math.isfinite(x) for x in e)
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
