"""nuScenes JSON tables -> fpeval ground truth (``fpeval convert nuscenes``), without the devkit.

Reads ``<dataroot>/<version>/*.json`` directly and writes, for the samples of one split, what the
devkit's ``load_gt(nusc, split, DetectionBox)`` + ``add_center_dist`` + ``filter_eval_boxes``
would derive, precomputed (see the "nuScenes npz contract" in docs/nuscenes.md):

* frames: the split's samples in ``sample`` table order, with the LIDAR_TOP key frame's ego pose
  (translation verbatim), lidar calibration, key-frame path and the chain of up to 9 previous
  LIDAR_TOP sweeps (det3d's ``ref_from_car . car_from_global . global_from_car . car_from_lidar``);
* boxes: detection-class annotations in ``sample_annotation`` table order (the devkit's
  ``sample['anns']`` order), velocity exactly as ``NuScenes.box_velocity``, attribute, lidar and
  radar point counts, yaw as ``quaternion_yaw``, the bike-rack flag;
* racks: every ``static_object.bicycle_rack`` annotation of each sample.

Speed and memory: only the tables and fields needed are read; the large tables
(``sample_annotation``, ``sample_data``, ``ego_pose``) are parsed in blocks of records with the
stdlib JSON parser and only the records of the split (LIDAR_TOP records for ``sample_data``, the
poses referenced for ``ego_pose``) are kept, so no full table is ever held as Python objects.
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from operator import itemgetter
from pathlib import Path

import numpy as np

from fpeval.dataset import Dataset, Meta, make_dataset, offsets_from_counts, validate
from fpeval.errors import FormatError, InputError
from fpeval.quaternion import normalised_quaternions, quaternion_yaw, rotation_matrices  # noqa: F401  (re-exported)

_HERE = Path(__file__).resolve().parent
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
BLOCK_BYTES = 1 << 24

ProgressFn = Callable[[int], None]


def _json_loads() -> Callable[[bytes], object]:
    """orjson.loads when installed (``pip install 'fpeval[fast]'``; nuScenes tables are strict
    JSON, which is all orjson reads), else the stdlib; ``FPEVAL_JSON=stdlib`` forces the stdlib."""
    if os.environ.get("FPEVAL_JSON", "") != "stdlib":
        try:
            import orjson

            return orjson.loads
        except ImportError:
            pass
    return json.loads


# ---- protocol data ------------------------------------------------------------------------
def detection_data() -> dict:
    """metrics/configs/nuscenes_detection.json: class / attribute names, category mapping, limits."""
    from fpeval.protocol_data import nuscenes_detection

    return nuscenes_detection()


def predefined_splits() -> dict[str, list[str]]:
    """The devkit's ``create_splits_scenes()`` (converters/nuscenes_splits.json)."""
    return json.loads((_HERE / "nuscenes_splits.json").read_text())["splits"]


def split_scene_names(dataroot: str | Path, version: str, split: str) -> tuple[list[str], bool]:
    """Scene names of ``split`` and whether it is predefined.

    Predefined splits win over a custom ``<dataroot>/<version>/splits.json`` of the same name
    (devkit 1.2 ``is_predefined_split``) and get the devkit's version check; custom splits do not.
    """
    predefined = predefined_splits()
    if split in predefined:
        need = detection_data()["split_versions"][split]
        if not version.endswith(need):
            raise InputError(None, f"split '{split}' needs a *{need} version, got '{version}' (as the devkit's load_gt asserts)",
                             field="--split")
        return list(predefined[split]), True
    path = Path(dataroot) / version / "splits.json"
    if not path.exists():
        raise InputError(str(path), f"split '{split}' is not predefined ({', '.join(predefined)}) and there is no custom splits.json",
                         field="--split")
    doc = _load_json(path)
    if not isinstance(doc, dict) or split not in doc:
        raise InputError(str(path), f"custom split '{split}' not found", field=split)
    names = doc[split]
    if not isinstance(names, list) or not all(isinstance(s, str) for s in names):
        raise InputError(str(path), "must be a list of scene names", field=split)
    return names, False


# ---- JSON reading -------------------------------------------------------------------------
def _load_json(path: Path) -> object:
    try:
        with open(path, "rb") as fh:
            return _json_loads()(fh.read())
    except FileNotFoundError:
        raise InputError(str(path), "missing table file") from None
    except json.JSONDecodeError as exc:
        raise InputError(str(path), f"not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except UnicodeDecodeError as exc:
        raise InputError(str(path), f"not UTF-8 text ({exc.reason})") from None


def _load_table(path: Path) -> list[dict]:
    doc = _load_json(path)
    if not isinstance(doc, list):
        raise InputError(str(path), "a nuScenes table must be a JSON list of records")
    for i, rec in enumerate(doc):
        if not isinstance(rec, dict):
            raise InputError(str(path), "record is not a JSON object", row=i)
        _check_tokens(path, rec, i)
    return doc


def _is_token_field(name: str) -> bool:
    return name == "token" or name.endswith("_token") or name in ("prev", "next")


def _check_tokens(path: Path, rec: dict, row: int | None) -> None:
    """Token fields (``token``, ``*_token``, ``prev``, ``next``) are strings; ``*_tokens`` lists
    of strings: a number, null or list there is refused naming the record."""
    for name, value in rec.items():
        if _is_token_field(name):
            if type(value) is not str:
                raise InputError(str(path), f"record (token {_tok(rec)}) has a {_json_type(value)} {name}, expected a string token",
                                 field=name, row=row)
        elif name.endswith("_tokens") and not (type(value) is list and all(type(v) is str for v in value)):
            raise InputError(str(path), f"record (token {_tok(rec)}) needs a list of string tokens in {name}, got {json.dumps(value)[:60]}",
                             field=name, row=row)


def _tok(rec: dict) -> str:
    tok = rec.get("token", "?")
    return tok if type(tok) is str else json.dumps(tok)[:40]


def _json_type(value: object) -> str:
    return {bool: "boolean", int: "number", float: "number", list: "list", dict: "object", type(None): "null"}.get(type(value), "string")


class FieldFilter:
    """Select the records whose string fields lie in given sets, mostly without parsing the rest.

    ``conditions`` maps a field name to the set of accepted values (all must hold); ``known``
    maps a field name to the set of values that may appear at all (others are an error, which
    ``keep`` raises naming the record). :meth:`fast` works on the raw text of a block of
    records: it finds every ``"field": "value"`` with a regular expression, checks that each
    record (``{...}``, no nested objects in nuScenes tables) has exactly one, and JSON-parses
    only the selected records. It returns ``None`` whenever anything is unusual (braces in
    strings, escapes, a missing field, an unknown value, most records selected), and then the
    caller parses the block in full and applies :meth:`keep` to each record.
    """

    def __init__(self, path: Path, conditions: dict[str, set[str]], known: dict[str, tuple[set[str], str]] | None = None,
                 what: str = "record") -> None:
        self.path = path
        self.what = what
        self.conditions = [(name, re.compile(rb'"' + name.encode() + rb'"\s*:\s*"([^"\\]*)"'),
                            {v.encode() for v in values}, values) for name, values in conditions.items()]
        self.known = [(name, re.compile(rb'"' + name.encode() + rb'"\s*:\s*"([^"\\]*)"'), {v.encode() for v in values},
                       values, label) for name, (values, label) in (known or {}).items()]
        self.records_seen = 0
        self.dense = False  # set once a block had most records selected: then parse blocks whole
        self.loads = _json_loads()
        self._separator: dict[str, bytes] = {}

    def _values(self, name: str, rx: re.Pattern, piece: bytes, n: int, keep_parts: bool = False) -> list[bytes] | None:
        """The ``n`` values of string field ``name`` in ``piece``, in record order, or None.

        Splits at the literal ``"name": "`` as this file writes it (learnt once per file); the
        parts are kept for cutting out the selected records. Any backslash (escapes) or a count
        that is not one per record gives None: the caller then parses the block in full.
        """
        if b"\\" in piece:
            return None
        sep = self._separator.get(name)
        if sep is None:
            m = rx.search(piece)
            if m is None:
                return None
            sep = self._separator[name] = piece[m.start(): m.start(1)]
        parts = piece.split(sep)
        if len(parts) != n + 1:
            return None
        if keep_parts:
            self._parts = parts
        return [p[: p.find(b'"')] for p in parts[1:]]

    def keep_many(self, records: list[dict]) -> list[dict]:
        """``[r for r in records if self.keep(r)]``, column-wise."""
        try:
            for name, _, _, values, _ in self.known:
                if not values.issuperset([r[name] for r in records]):
                    raise KeyError(name)
            selected = records
            for name, _, _, values in self.conditions:
                selected = [r for r in selected if r[name] in values]
            return selected
        except (KeyError, TypeError):  # a missing field or an unknown value: name the record
            return [r for r in records if self.keep(r)]

    def keep(self, rec: dict) -> bool:
        for name in {c[0] for c in self.conditions} | {k[0] for k in self.known}:
            if name in rec and type(rec[name]) is not str:
                raise InputError(str(self.path), f"{self.what} {_tok(rec)} has a {_json_type(rec[name])} {name}, expected a string token",
                                 field=name)
        for name, _, _, values, label in self.known:
            value = rec.get(name)
            if value not in values:
                raise InputError(str(self.path), f"{self.what} {rec.get('token', '?')} has unknown {name} '{value}' (no such {label})",
                                 field=name)
        for name, _, _, values in self.conditions:
            if name not in rec:
                raise InputError(str(self.path), f"{self.what} (token {rec.get('token', '?')}) has no field '{name}'", field=name)
            if rec[name] not in values:
                return False
        return True

    def fast(self, piece: bytes) -> list[dict] | None:
        """The selected records of ``piece`` (complete records, maybe with ``[`` / ``,`` around)."""
        if self.dense or not self.conditions:
            return None
        n = piece.count(b"}")
        values: dict[str, list[bytes]] = {}
        name0 = self.conditions[0][0]
        for name, rx, *_ in (*self.conditions, *self.known):
            if name not in values:
                found = self._values(name, rx, piece, n, keep_parts=name == name0)
                if found is None:
                    return None
                values[name] = found
        for name, _, accepted, _, _ in self.known:
            if not accepted.issuperset(values[name]):
                return None  # the full parse names the record
        _, _, accepted0, _ = self.conditions[0]
        vals0 = values[name0]
        selected = [i for i, v in enumerate(vals0) if v in accepted0]
        for name, _, accepted, _ in self.conditions[1:]:
            found = values[name]
            selected = [i for i in selected if found[i] in accepted]
        if 2 * len(selected) > n:
            self.dense = True
            return None  # parsing everything is cheaper
        # Record i spans from the last '{' before its i-th '"name0": "' to the first '}' after it.
        parts, sep = self._parts, self._separator[name0]
        chunks = []
        for i in selected:
            before, after = parts[i], parts[i + 1]
            chunks.append(before[before.rfind(b"{"):] + sep + after[: after.find(b"}") + 1])
        try:
            records = self.loads(b"[" + b",".join(chunks) + b"]")
        except (json.JSONDecodeError, UnicodeDecodeError):
            return None
        if len(records) != len(selected):
            return None
        for rec, i in zip(records, selected, strict=True):
            if type(rec) is not dict or rec.get(name0) != vals0[i].decode():
                return None
        self.records_seen += n
        return records


def iter_record_blocks(path: Path, block_bytes: int = BLOCK_BYTES,
                       on_bytes: ProgressFn | None = None, select: FieldFilter | None = None) -> Iterator[list[dict]]:
    """Yield the records of a table (a JSON list of flat objects) in blocks, in file order.

    The file is read ``block_bytes`` at a time and cut after the last ``}`` of each block:
    nuScenes records hold no nested objects, so each cut ends a record unless a string value
    contains ``}``; then (and for any other surprise) the rest is parsed at once, and a file
    that is not valid JSON is parsed whole for the exact error. With ``select``, only the records
    it keeps are yielded (see :class:`FieldFilter`).
    """
    try:
        fh = open(path, "rb")
    except FileNotFoundError:
        raise InputError(str(path), "missing table file") from None

    loads = _json_loads()

    def keep_all(records: list[dict]) -> list[dict]:
        if select is None:
            return records
        select.records_seen += len(records)
        return select.keep_many(records)

    with fh:
        pending = b""
        first = True
        while True:
            data = fh.read(block_bytes)
            if on_bytes is not None and data:
                on_bytes(len(data))
            if not data:
                tail = pending.strip()
                if (first and tail == b"[]") or (not first and tail == b"]"):
                    return
                rest = pending
                break
            buf = pending + data
            cut = buf.rfind(b"}")
            if cut < 0:
                pending = buf
                continue
            piece, pending = buf[: cut + 1], buf[cut + 1:]
            if first:
                piece = piece.lstrip()
                if not piece.startswith(b"["):
                    rest = None  # not a list: the whole-file parse reports it
                    break
                piece = piece[1:]
            records = select.fast(piece) if select is not None else None
            if records is None:
                piece = piece.lstrip().lstrip(b",")
                try:
                    records = loads(b"[" + piece + b"]")
                except (json.JSONDecodeError, UnicodeDecodeError):
                    rest = piece + pending + fh.read()
                    break
                if not all(type(r) is dict for r in records):
                    rest = None
                    break
                records = keep_all(records)
            first = False
            yield records
        if first:
            rest = None
    # Slow path, from the first record not yet yielded: a '}' inside a string cut a block, or
    # the file is not what a table should be (then the whole-file parse gives the exact error).
    if rest is not None:
        try:
            records = loads(b"[" + rest.lstrip().lstrip(b","))
            if isinstance(records, list) and all(type(r) is dict for r in records):
                yield keep_all(records)
                return
        except (json.JSONDecodeError, UnicodeDecodeError):
            pass
    records = _load_table(path)
    if not first:
        raise InputError(str(path), "unexpected table layout (could not be read in blocks)")
    yield keep_all(records)


def _fields(path: Path, records: list[dict], names: tuple[str, ...], base_row: int) -> list[tuple]:
    """``[(rec[n] for n in names) for rec in records]`` with a one-line error naming the record."""
    get = itemgetter(*names)
    try:
        return list(map(get, records))
    except (KeyError, TypeError):
        for i, rec in enumerate(records):
            for name in names:
                if not isinstance(rec, dict) or name not in rec:
                    tok = rec.get("token", "?") if isinstance(rec, dict) else "?"
                    raise InputError(str(path), f"record (token {tok}) has no field '{name}'", row=base_row + i) from None
        raise


class _Table:
    """A small table read whole, with a token -> row index."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.records = _load_table(path)
        try:
            self.index = {rec["token"]: i for i, rec in enumerate(self.records)}
        except KeyError:
            row = next(i for i, r in enumerate(self.records) if "token" not in r)
            raise InputError(str(path), "record has no field 'token'", row=row) from None

    def get(self, token: str, field: str, who: str) -> dict:
        try:
            return self.records[self.index[token]]
        except (KeyError, TypeError):
            raise InputError(str(self.path), f"unknown token '{token}' referenced by {who}", field=field) from None

    def value(self, rec: dict, name: str, row: int | None = None) -> object:
        try:
            return rec[name]
        except KeyError:
            raise InputError(str(self.path), f"record (token {rec.get('token', '?')}) has no field '{name}'",
                             row=row if row is not None else self.index.get(rec.get("token"))) from None


# ---- geometry (pyquaternion / devkit formulas, vectorised) ---------------------------------
def transform_matrices(translation: np.ndarray, rotation: np.ndarray, inverse: bool = False) -> np.ndarray:
    """(N, 3), (N, 4) -> (N, 4, 4): devkit ``transform_matrix`` (inverse = R^T, -R^T t)."""
    r = rotation_matrices(rotation)
    t = np.asarray(translation, dtype=np.float64)
    tm = np.broadcast_to(np.eye(4), (len(t), 4, 4)).copy()
    if inverse:
        rt = np.transpose(r, (0, 2, 1))
        tm[:, :3, :3] = rt
        tm[:, :3, 3] = np.matmul(rt, -t[:, :, None])[:, :, 0]
    else:
        tm[:, :3, :3] = r
        tm[:, :3, 3] = t
    return tm


def centres_in_boxes(points: np.ndarray, centre: np.ndarray, wlh: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(P, 3) points x (R,) boxes -> (P, R) bool: devkit ``points_in_box`` (corner based, inclusive).

    ``wlh`` is the devkit's (w, l, h) order, ``rotation`` quaternions [w, x, y, z].
    """
    r = rotation_matrices(rotation)  # (R, 3, 3)
    w, length, h = wlh[:, 0], wlh[:, 1], wlh[:, 2]
    # corners 0, 4, 1, 3 of Box.corners(): (l/2, w/2, h/2), (-l/2, w/2, h/2), (l/2, -w/2, h/2), (l/2, w/2, -h/2)
    local = np.stack([np.stack([length / 2, w / 2, h / 2], 1), np.stack([-length / 2, w / 2, h / 2], 1),
                      np.stack([length / 2, -w / 2, h / 2], 1), np.stack([length / 2, w / 2, -h / 2], 1)], 1)
    corners = np.einsum("rij,rkj->rki", r, local) + centre[:, None, :]  # (R, 4, 3)
    p1 = corners[:, 0]
    axes = corners[:, 1:] - p1[:, None, :]  # i, j, k: (R, 3, 3)
    v = points[:, None, :] - p1[None, :, :]  # (P, R, 3)
    proj = np.einsum("rak,prk->pra", axes, v)
    lim = np.einsum("rak,rak->ra", axes, axes)
    return ((proj >= 0) & (proj <= lim[None])).all(axis=2)


# ---- the converter ------------------------------------------------------------------------
def _numbers(path: Path, values: list, width: int, field: str, tokens: list[str], base: int = 0) -> np.ndarray:
    """list of length-``width`` number lists -> (N, width) float64, or an error naming the record."""
    try:
        arr = np.array(values, dtype=np.float64)
        if arr.shape == (len(values), width):
            bad = np.isnan(arr).any(axis=1)
            if not bad.any():
                return arr
            i = int(np.flatnonzero(bad)[0])
            raise InputError(str(path), f"record (token {tokens[i]}) has NaN or null in '{field}'", field=field)
    except (TypeError, ValueError):
        pass
    for i, row in enumerate(values):
        ok = isinstance(row, list) and len(row) == width and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and v == v for v in row)
        if not ok:
            raise InputError(str(path), f"record (token {tokens[i]}) needs {width} numbers in '{field}', got {json.dumps(row)[:80]}",
                             field=field)
    raise InputError(str(path), "could not read numbers", field=field)


def _string_column(path: Path, name: str, values: list, tokens: list, what: str) -> None:
    """Every value of a token column is a string (a number, null or list is refused)."""
    if all(type(v) is str for v in values):
        return
    i = next(i for i, v in enumerate(values) if type(v) is not str)
    tok = tokens[i] if type(tokens[i]) is str else json.dumps(tokens[i])[:40]
    raise InputError(str(path), f"{what} {tok} has a {_json_type(values[i])} {name}, expected a string token", field=name)


def _ints(path: Path, values: list, field: str, tokens: list[str]) -> np.ndarray:
    for i, v in enumerate(values):
        if not isinstance(v, int) or isinstance(v, bool):
            raise InputError(str(path), f"record (token {tokens[i]}) needs an integer '{field}', got {json.dumps(v)[:40]}", field=field)
    return np.array(values, dtype=np.int64)


#: the split a ground truth is scored on, per version (the devkit's validation split of each)
EVAL_SPLIT = {"v1.0-trainval": "val", "v1.0-mini": "mini_val", "v1.0-test": "test"}


def dataroot_versions(dataroot: str | Path) -> list[str]:
    """The version folders (holding ``sample.json``) of a nuScenes dataroot, sorted."""
    root = Path(dataroot)
    return sorted(p.name for p in root.iterdir() if p.is_dir() and (p / "sample.json").is_file()) if root.is_dir() else []


def default_version_split(dataroot: str | Path, version: str | None = None, split: str | None = None) -> tuple[str, str]:
    """``(version, split)`` of a dataroot given as a ground truth without them: the one version
    it holds (v1.0-trainval when there are several) and that version's evaluation split."""
    if version is None:
        versions = dataroot_versions(dataroot)
        version = versions[0] if len(versions) == 1 else "v1.0-trainval"
    return version, split if split is not None else EVAL_SPLIT.get(version, "val")


def convert_tables(dataroot: str | Path, version: str = "v1.0-trainval", split: str = "val",
                   progress: ProgressFn | None = None, block_bytes: int = BLOCK_BYTES, parallel: bool = True) -> Dataset:
    """Read the nuScenes tables of ``dataroot``/``version`` and return the GT of ``split``.

    ``progress(n)`` is called with the number of bytes read from ``sample_annotation.json``.
    With ``parallel`` (and more than one CPU), ``sample_data`` / ``ego_pose`` are read by a
    forked worker process while this process reads the annotations.
    Raises :class:`~fpeval.errors.InputError` for a missing table, bad JSON, unknown tokens,
    a split / version mismatch and an annotation with more than one attribute.
    """
    # Millions of short-lived containers and no reference cycles: the cyclic GC would only
    # rescan the growing columns over and over (about a quarter of the time).
    with _gc_paused():
        return _convert_tables(dataroot, version, split, progress, block_bytes, parallel)


@contextlib.contextmanager
def _gc_paused() -> Iterator[None]:
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def _convert_tables(dataroot: str | Path, version: str = "v1.0-trainval", split: str = "val",
                   progress: ProgressFn | None = None, block_bytes: int = BLOCK_BYTES, parallel: bool = True) -> Dataset:
    """Read the nuScenes tables of ``dataroot``/``version`` and return the GT of ``split``.

    ``progress(n)`` is called with the number of bytes read from ``sample_annotation.json``.
    With ``parallel`` (and more than one CPU), ``sample_data`` / ``ego_pose`` are read by a
    forked worker process while this process reads the annotations.
    Raises :class:`~fpeval.errors.InputError` for a missing table, bad JSON, unknown tokens,
    a split / version mismatch and an annotation with more than one attribute.
    """
    det = detection_data()
    root = Path(dataroot)
    table_dir = root / version
    _check_dataroot(root, table_dir, version)
    scenes_wanted, predefined = split_scene_names(root, version, split)
    advance = progress or (lambda n: None)

    tables = _SmallTables.read(table_dir)
    class_index = {name: i for i, name in enumerate(det["class_names"])}
    inst_label = _instance_labels(det, class_index, tables.category, tables.instance)
    attr_of_token = _attribute_indices(det, tables.attribute)
    samples = _split_samples(tables.scene, tables.sample, scenes_wanted)
    n_frames = len(samples.frame_tokens)

    # LIDAR_TOP sample_data: key frames and the sweep chains, in a forked worker when possible.
    lidar_channel = det["lidar_channel"]
    lidar_calib = _lidar_calibrations(tables.sensor, tables.calib, lidar_channel)
    lidar_args = (table_dir / "sample_data.json", table_dir / "ego_pose.json", block_bytes, samples.frame_tokens,
                  set(samples.sample_ts), lidar_calib, set(tables.calib.index), int(det["max_sweeps"]), lidar_channel)
    worker = _start_worker(_read_lidar, lidar_args) if parallel else None
    try:
        anns, attribute_col, velocity, racks = _annotation_pass(
            table_dir / "sample_annotation.json", block_bytes, advance, split, det, class_index, tables.attribute,
            samples, inst_label, attr_of_token)
    except BaseException:
        # Let the forked reader finish before the error propagates: a process pool torn down at
        # interpreter exit while its worker still writes prints a traceback after our one line.
        if worker is not None:
            with contextlib.suppress(Exception):
                worker.result()
        raise

    lidar_job = worker.result() if worker is not None else _read_lidar(*lidar_args)
    if lidar_job[0] == "error":
        raise InputError(*lidar_job[1:])
    _, sd, key_tokens, sweep_tokens, poses = lidar_job
    lidar = _lidar_frames(table_dir / "ego_pose.json", tables.calib, lidar_calib, sd, key_tokens, sweep_tokens, poses,
                          n_frames)
    meta = Meta(kind="gt", dataset="nuscenes", box_frame="global", class_names=tuple(det["class_names"]),
                attribute_names=tuple(det["attribute_names"]), source=str(root),
                extra={"version": version, "split": split, "predefined_split": predefined,
                       "samples": n_frames, "annotations_read": anns.total_read})
    return _validated(table_dir, _gt_dataset(meta, samples, anns, attribute_col, velocity, racks, lidar))


#: the table each column of the GT is made from (where a value rule's error points)
_COLUMN_TABLE = {"frame_id": "sample", "timestamp_us": "sample", "scene_name": "scene", "ego_pose": "ego_pose",
                 "lidar_to_ego": "calibrated_sensor", "lidar_path": "sample_data", "sweep_path": "sample_data",
                 "sweep_to_lidar": "ego_pose", "sweep_time_lag": "sample_data"}


def _validated(table_dir: Path, ds: Dataset) -> Dataset:
    """The format's value rules (poses, quaternions, sizes, distances, ids), the error naming
    the table the bad column comes from (box and rack columns: sample_annotation)."""
    try:
        validate(ds)
    except FormatError as exc:
        table = _COLUMN_TABLE.get(exc.field or "", "sample_annotation")
        raise InputError(str(table_dir / f"{table}.json"), f"{exc.problem} (in the converted ground truth)",
                         field=exc.field, row=exc.row) from None
    return ds


def _check_dataroot(root: Path, table_dir: Path, version: str) -> None:
    """The dataroot is a folder holding ``<version>/`` with every table of :data:`TABLES`."""
    if not root.exists():
        raise InputError(str(root), "no such folder (the nuScenes dataroot)")
    if not root.is_dir():
        raise InputError(str(root), "not a folder (a nuScenes dataroot is the folder holding <version>/*.json)")
    if not table_dir.is_dir():
        raise InputError(str(table_dir), f"no tables for version '{version}' (folder missing)")
    for name in TABLES:
        if not (table_dir / f"{name}.json").exists():
            raise InputError(str(table_dir / f"{name}.json"), "missing table file")


@dataclass
class _SmallTables:
    """The small tables, each read whole."""

    category: _Table
    attribute: _Table
    instance: _Table
    sensor: _Table
    calib: _Table
    scene: _Table
    sample: _Table

    @classmethod
    def read(cls, table_dir: Path) -> _SmallTables:
        """Read the small tables of ``table_dir``, in this order (the first bad one is reported)."""
        return cls(_Table(table_dir / "category.json"), _Table(table_dir / "attribute.json"),
                   _Table(table_dir / "instance.json"), _Table(table_dir / "sensor.json"),
                   _Table(table_dir / "calibrated_sensor.json"), _Table(table_dir / "scene.json"),
                   _Table(table_dir / "sample.json"))


def _instance_labels(det: dict, class_index: dict[str, int], category: _Table, instance: _Table) -> dict[str, int]:
    """Instance token -> detection label through its category: a class index, -1 for the
    categories the detection task ignores, -2 for bike racks."""
    cat_label: dict[str, int] = {}  # category token -> label, -1 ignored, -2 bike rack
    for rec in category.records:
        name = category.value(rec, "name")
        mapped = det["category_to_detection_name"].get(name)
        cat_label[rec["token"]] = class_index[mapped] if mapped is not None else (-2 if name == det["bike_rack_category"] else -1)
    inst_label: dict[str, int] = {}
    for row, rec in enumerate(instance.records):
        ctok = instance.value(rec, "category_token", row)
        if ctok not in cat_label:
            raise InputError(str(instance.path), f"instance {rec['token']} has unknown category_token '{ctok}'", row=row)
        inst_label[rec["token"]] = cat_label[ctok]
    return inst_label


def _attribute_indices(det: dict, attribute: _Table) -> dict[str, int]:
    """Attribute token -> detection attribute index, -99 for an attribute the task does not know."""
    attr_index = {name: i for i, name in enumerate(det["attribute_names"])}
    attr_of_token: dict[str, int] = {}
    for rec in attribute.records:
        name = attribute.value(rec, "name")
        attr_of_token[rec["token"]] = attr_index.get(name, -99)
    return attr_of_token


@dataclass
class _SplitSamples:
    """The samples of the split (its frames), in sample table order.

    ``sample_ts``: every sample's token -> timestamp (us), split or not; ``frame_of``: split
    sample token -> frame; ``frame_tokens`` / ``frame_scene`` / ``frame_ts``: per frame its
    sample token, scene name and timestamp (us).
    """

    sample_ts: dict[str, int]
    frame_of: dict[str, int]
    frame_tokens: list[str]
    frame_scene: list[str]
    frame_ts: list[int]


def _split_samples(scene: _Table, sample: _Table, scenes_wanted: list[str]) -> _SplitSamples:
    """The samples whose scene is one of ``scenes_wanted`` (names), with every timestamp checked."""
    wanted = set(scenes_wanted)
    scene_name_of: dict[str, str] = {}
    for row, rec in enumerate(scene.records):
        scene_name_of[rec["token"]] = str(scene.value(rec, "name", row))
    if not sample.records:
        raise InputError(str(sample.path), "the database has no samples (the devkit asserts this)")
    out = _SplitSamples({}, {}, [], [], [])
    for row, rec in enumerate(sample.records):
        ts = sample.value(rec, "timestamp", row)
        if not isinstance(ts, int) or isinstance(ts, bool):
            raise InputError(str(sample.path), f"sample {rec['token']} needs an integer timestamp", field="timestamp", row=row)
        out.sample_ts[rec["token"]] = ts
        stok = sample.value(rec, "scene_token", row)
        if stok not in scene_name_of:
            raise InputError(str(sample.path), f"sample {rec['token']} has unknown scene_token '{stok}'", row=row)
        name = scene_name_of[stok]
        if name in wanted:
            out.frame_of[rec["token"]] = len(out.frame_tokens)
            out.frame_tokens.append(rec["token"])
            out.frame_scene.append(name)
            out.frame_ts.append(ts)
    return out


def _lidar_calibrations(sensor: _Table, calib: _Table, lidar_channel: str) -> dict[str, int]:
    """calibrated_sensor token -> row, for the calibrations of the ``lidar_channel`` sensor(s)."""
    lidar_sensor = {rec["token"] for rec in sensor.records if sensor.value(rec, "channel") == lidar_channel}
    lidar_calib = {}
    for row, rec in enumerate(calib.records):
        if calib.value(rec, "sensor_token", row) in lidar_sensor:
            lidar_calib[rec["token"]] = row
    return lidar_calib


_ANN_FIELDS = ("token", "sample_token", "instance_token", "attribute_tokens", "translation", "size", "rotation",
               "prev", "next", "num_lidar_pts", "num_radar_pts")


@dataclass
class _AnnotationRows:
    """The split's N sample_annotation records, in table order, as columns.

    tokens, sample, instance, prev, next: N tokens each (str; prev / next "" at a chain end);
    attribute_tokens: N raw ``attribute_tokens`` values; translation: (N, 3) float64 [x, y, z]
    global; size_wlh: (N, 3) float64 [w, l, h] (the devkit's order); rotation: (N, 4) float64
    [w, x, y, z]; num_lidar, num_radar: (N,) int64; frame: (N,) int64; label: (N,) int64
    class index, -1 ignored category, -2 bike rack; is_box: (N,) bool (``label >= 0``);
    total_read: records read from the table (every split).
    """

    tokens: list[str]
    sample: list[str]
    instance: list[str]
    attribute_tokens: list
    prev: list[str]
    next: list[str]
    translation: np.ndarray
    size_wlh: np.ndarray
    rotation: np.ndarray
    num_lidar: np.ndarray
    num_radar: np.ndarray
    frame: np.ndarray
    label: np.ndarray
    is_box: np.ndarray
    total_read: int


@dataclass
class _Racks:
    """Bike racks: ``rows`` (R,) int64 annotation rows sorted by frame (stable), ``frame`` (R,)
    int64 their frames; ``in_rack`` (N,) bool per annotation: a bicycle / motorcycle inside a
    rack of its sample."""

    rows: np.ndarray
    frame: np.ndarray
    in_rack: np.ndarray


def _annotation_pass(ann_path: Path, block_bytes: int, advance: ProgressFn, split: str, det: dict,
                     class_index: dict[str, int], attribute: _Table, samples: _SplitSamples, inst_label: dict[str, int],
                     attr_of_token: dict[str, int]) -> tuple[_AnnotationRows, np.ndarray, np.ndarray, _Racks]:
    """Everything from sample_annotation.json (while the worker reads sample_data / ego_pose):
    the split's rows, their attribute column ((N,) int64, -1 none), velocity ((N, 2) float64
    [vx, vy], NaN where the devkit's is) and the bike racks."""
    cols, total_anns = _annotation_columns(ann_path, block_bytes, advance, samples)
    if split == "test" and total_anns == 0:
        raise InputError(str(ann_path), "split 'test' has no annotations (the devkit refuses to evaluate it)")
    anns = _annotation_rows(ann_path, cols, total_anns, samples.frame_of, inst_label)
    attribute_col = _attribute_column(ann_path, attribute, attr_of_token, anns)
    # Velocity exactly as NuScenes.box_velocity: centred difference over prev / next.
    velocity = _box_velocity(ann_path, anns.is_box, anns.tokens, anns.prev, anns.next, anns.sample, anns.translation,
                             samples.sample_ts, block_bytes)
    cycle_labels = [class_index[c] for c in det["bike_rack_filtered_classes"]]
    racks = _bike_racks(anns, cycle_labels, len(samples.frame_tokens))
    return anns, attribute_col, velocity, racks


def _annotation_columns(ann_path: Path, block_bytes: int, advance: ProgressFn, samples: _SplitSamples) -> tuple[list[list], int]:
    """The split's sample_annotation records, in table order, as one list per field of
    :data:`_ANN_FIELDS`, and the number of records read (one pass, in blocks)."""
    cols: list[list] = [[] for _ in _ANN_FIELDS]
    ann_filter = FieldFilter(ann_path, {"sample_token": set(samples.frame_of)},
                             known={"sample_token": (set(samples.sample_ts), "sample")}, what="annotation")
    for block in iter_record_blocks(ann_path, block_bytes, advance, select=ann_filter):
        if block:
            for c, values in zip(cols, zip(*_fields(ann_path, block, _ANN_FIELDS, 0), strict=True), strict=True):
                c.extend(values)
    return cols, ann_filter.records_seen


def _annotation_rows(ann_path: Path, cols: list[list], total_anns: int, frame_of: dict[str, int],
                     inst_label: dict[str, int]) -> _AnnotationRows:
    """The annotation columns typed and checked: numbers, point counts, known instances."""
    (a_tok, a_sample, a_inst, a_attr, a_trans, a_size, a_rot, a_prev, a_next, a_lidar, a_radar) = cols
    n_ann = len(a_tok)
    for name, values in (("token", a_tok), ("prev", a_prev), ("next", a_next)):
        _string_column(ann_path, name, values, a_tok, "annotation")
    translation = _numbers(ann_path, a_trans, 3, "translation", a_tok) if n_ann else np.zeros((0, 3))
    size_wlh = _numbers(ann_path, a_size, 3, "size", a_tok) if n_ann else np.zeros((0, 3))
    rotation = _numbers(ann_path, a_rot, 4, "rotation", a_tok) if n_ann else np.zeros((0, 4))
    num_lidar = _ints(ann_path, a_lidar, "num_lidar_pts", a_tok)
    num_radar = _ints(ann_path, a_radar, "num_radar_pts", a_tok)
    ann_frame = np.fromiter((frame_of[s] for s in a_sample), dtype=np.int64, count=n_ann)
    label = np.array([inst_label.get(t, -9) if type(t) is str else -9 for t in a_inst], dtype=np.int64)
    if (label == -9).any():
        i = int(np.flatnonzero(label == -9)[0])
        raise InputError(str(ann_path), f"annotation {a_tok[i]} has unknown instance_token '{a_inst[i]}'", field="instance_token")
    return _AnnotationRows(a_tok, a_sample, a_inst, a_attr, a_prev, a_next, translation, size_wlh, rotation, num_lidar,
                           num_radar, ann_frame, label, label >= 0, total_anns)


def _attribute_column(ann_path: Path, attribute: _Table, attr_of_token: dict[str, int], anns: _AnnotationRows) -> np.ndarray:
    """(N,) int64 attribute index of each detection box (-1 without one, and for non-boxes);
    more than one attribute, an unknown token or a non-detection attribute is an error."""
    a_tok, a_attr, is_box = anns.tokens, anns.attribute_tokens, anns.is_box
    attribute_col = np.full(len(a_tok), -1, dtype=np.int64)
    n_attr = np.array([len(t) if type(t) is list else -1 for t in a_attr], dtype=np.int64)
    for i in np.flatnonzero(is_box & (n_attr != 0)).tolist():
        toks = a_attr[i]
        if n_attr[i] < 0:
            raise InputError(str(ann_path), f"annotation {a_tok[i]}: attribute_tokens must be a list", field="attribute_tokens")
        if n_attr[i] > 1:
            raise InputError(str(ann_path), f"annotation {a_tok[i]} has {len(toks)} attributes; GT annotations must not have more than one (devkit load_gt)",
                             field="attribute_tokens")
        a = attr_of_token.get(toks[0])
        if a is None:
            raise InputError(str(ann_path), f"annotation {a_tok[i]} has unknown attribute token '{toks[0]}'", field="attribute_tokens")
        if a == -99:
            raise InputError(str(attribute.path), f"attribute '{attribute.get(toks[0], 'token', a_tok[i])['name']}' of annotation {a_tok[i]} is not a detection attribute",
                             field="name")
        attribute_col[i] = a
    return attribute_col


def _bike_racks(anns: _AnnotationRows, cycle_labels: list[int], n_frames: int) -> _Racks:
    """The racks per sample and the in-rack flags of the boxes labelled ``cycle_labels``
    (bicycles / motorcycles): centre inside a rack of the same sample (devkit points_in_box)."""
    label, ann_frame, is_box = anns.label, anns.frame, anns.is_box
    translation, size_wlh, rotation = anns.translation, anns.size_wlh, anns.rotation
    is_rack = label == -2
    rack_rows = np.flatnonzero(is_rack)
    rack_frame = ann_frame[rack_rows]
    rack_order = np.argsort(rack_frame, kind="stable")
    rack_rows, rack_frame = rack_rows[rack_order], rack_frame[rack_order]
    in_rack = np.zeros(len(label), dtype=bool)
    if len(rack_rows):
        cyc = np.flatnonzero(is_box & np.isin(label, cycle_labels))
        cyc = cyc[np.argsort(ann_frame[cyc], kind="stable")]
        rack_start = offsets_from_counts(np.bincount(rack_frame, minlength=n_frames))
        cyc_start = offsets_from_counts(np.bincount(ann_frame[cyc], minlength=n_frames))
        for f in np.flatnonzero((np.diff(rack_start) > 0) & (np.diff(cyc_start) > 0)).tolist():
            rs = rack_rows[rack_start[f]: rack_start[f + 1]]
            bikes = cyc[cyc_start[f]: cyc_start[f + 1]]
            inside = centres_in_boxes(translation[bikes], translation[rs], size_wlh[rs], rotation[rs])
            in_rack[bikes] = inside.any(axis=1)
    return _Racks(rack_rows, rack_frame, in_rack)


@dataclass
class _LidarFrames:
    """LIDAR_TOP geometry of F frames with S sweeps in all (frame by frame, newest first).

    global_from_car, car_from_lidar: (F, 4, 4) float64 key-frame ego pose and lidar
    calibration; lidar_paths: F key-frame file names; sweep_counts: F sweep counts;
    sweep_paths: S file names; sweep_to_lidar: (S, 4, 4) float64 sweep lidar -> key-frame
    lidar; sweep_lag: (S,) float64 seconds from each sweep to its key frame.
    """

    global_from_car: np.ndarray
    car_from_lidar: np.ndarray
    lidar_paths: list
    sweep_counts: list[int]
    sweep_paths: list
    sweep_to_lidar: np.ndarray
    sweep_lag: np.ndarray


def _pose_arrays(pose_path: Path, calib: _Table, lidar_calib: dict[str, int], sd: dict[str, tuple], poses: dict[str, tuple],
                 sd_tokens: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ego pose and lidar calibration of each of M sample_data: translations (M, 3) and
    rotations (M, 4) float64 [w, x, y, z], pose then calibration."""
    ptoks = [sd[t][2] for t in sd_tokens]
    pt = _numbers(pose_path, [poses[p][0] for p in ptoks], 3, "translation", ptoks) if ptoks else np.zeros((0, 3))
    pr = _numbers(pose_path, [poses[p][1] for p in ptoks], 4, "rotation", ptoks) if ptoks else np.zeros((0, 4))
    ctoks = [sd[t][3] for t in sd_tokens]
    crec = [calib.records[lidar_calib[c]] for c in ctoks]
    ct = _numbers(calib.path, [calib.value(r, "translation") for r in crec], 3, "translation", ctoks) if ctoks else np.zeros((0, 3))
    cr = _numbers(calib.path, [calib.value(r, "rotation") for r in crec], 4, "rotation", ctoks) if ctoks else np.zeros((0, 4))
    return pt, pr, ct, cr


def _lidar_frames(pose_path: Path, calib: _Table, lidar_calib: dict[str, int], sd: dict[str, tuple], key_tokens: list[str],
                  sweep_tokens: list[list[str]], poses: dict[str, tuple], n_frames: int) -> _LidarFrames:
    """Key-frame poses and the sweeps' transforms to their key frame's lidar (det3d's
    ``ref_from_car . car_from_global . global_from_car . car_from_lidar``) and time lags."""
    kpt, kpr, kct, kcr = _pose_arrays(pose_path, calib, lidar_calib, sd, poses, key_tokens)
    global_from_car = transform_matrices(kpt, kpr)
    car_from_lidar = transform_matrices(kct, kcr)
    counts = [len(c) for c in sweep_tokens]
    flat_sweeps = [t for c in sweep_tokens for t in c]
    spt, spr, sct, scr = _pose_arrays(pose_path, calib, lidar_calib, sd, poses, flat_sweeps)
    sweep_frame = np.repeat(np.arange(n_frames), counts)
    ref_from_car = transform_matrices(kct, kcr, inverse=True)[sweep_frame]
    car_from_global = transform_matrices(kpt, kpr, inverse=True)[sweep_frame]
    # det3d: reduce(np.dot, [ref_from_car, car_from_global, global_from_car, car_from_current])
    sweep_to_lidar = ((ref_from_car @ car_from_global) @ transform_matrices(spt, spr)) @ transform_matrices(sct, scr)
    key_ts = np.array([sd[t][4] for t in key_tokens], dtype=np.int64)
    sweep_ts = np.array([sd[t][4] for t in flat_sweeps], dtype=np.int64)
    sweep_lag = 1e-6 * key_ts[sweep_frame].astype(np.float64) - 1e-6 * sweep_ts.astype(np.float64) \
        if len(flat_sweeps) else np.zeros(0)
    return _LidarFrames(global_from_car, car_from_lidar, [sd[t][6] for t in key_tokens], counts,
                        [sd[t][6] for t in flat_sweeps], sweep_to_lidar, sweep_lag)


def _gt_dataset(meta: Meta, samples: _SplitSamples, anns: _AnnotationRows, attribute_col: np.ndarray, velocity: np.ndarray,
                racks: _Racks, lidar: _LidarFrames) -> Dataset:
    """The ground truth: frames, the detection boxes (size as [l, w, h], yaw from the
    quaternion), the LIDAR_TOP sweeps and the racks of each frame."""
    n_frames = len(samples.frame_tokens)
    translation, size_wlh, rotation = anns.translation, anns.size_wlh, anns.rotation
    rack_rows, flat_sweeps = racks.rows, lidar.sweep_paths
    boxes = np.flatnonzero(anns.is_box)
    wlh = size_wlh[boxes]
    return make_dataset(
        meta,
        frames={"frame_id": np.array(samples.frame_tokens, dtype=str), "timestamp_us": np.array(samples.frame_ts, dtype=np.int64),
                "scene_name": np.array(samples.frame_scene, dtype=str), "ego_pose": lidar.global_from_car,
                "lidar_to_ego": lidar.car_from_lidar, "lidar_path": np.array(lidar.lidar_paths, dtype=str)},
        boxes={"center": translation[boxes], "size": wlh[:, [1, 0, 2]], "yaw": quaternion_yaw(rotation[boxes]),
               "rotation": rotation[boxes], "velocity": velocity[boxes], "label": anns.label[boxes],
               "attribute": attribute_col[boxes], "num_points": anns.num_lidar[boxes], "num_radar_points": anns.num_radar[boxes],
               "track_id": np.array([anns.instance[i] for i in boxes.tolist()], dtype=str) if len(boxes) else np.zeros(0, dtype="<U1"),
               "in_bike_rack": racks.in_rack[boxes], "score": np.full(len(boxes), np.nan)},
        box_frame=anns.frame[boxes],
        sweeps={"sweep_path": np.array(flat_sweeps, dtype=str) if flat_sweeps else np.zeros(0, dtype="<U1"),
                "sweep_to_lidar": lidar.sweep_to_lidar.reshape(-1, 4, 4), "sweep_time_lag": lidar.sweep_lag},
        sweep_offsets=offsets_from_counts(lidar.sweep_counts),
        racks={"rack_center": translation[rack_rows], "rack_size": size_wlh[rack_rows][:, [1, 0, 2]],
               "rack_rotation": rotation[rack_rows]},
        rack_offsets=offsets_from_counts(np.bincount(racks.frame, minlength=n_frames)[:n_frames]),
    )


def _read_lidar(sd_path: Path, pose_path: Path, block_bytes: int, frame_tokens: list[str], all_samples: set[str],
                lidar_calib: dict[str, int], calib_tokens: set[str], max_sweeps: int, lidar_channel: str) -> tuple:
    """LIDAR_TOP key frames, sweep chains and their ego poses (sample_data.json + ego_pose.json).

    Runs in a worker process beside the annotation pass when possible, so it returns errors as
    data: ``("error", path, problem, field, row)`` or ``("ok", sample_data, key_tokens,
    sweep_tokens, poses)`` with ``sample_data`` = token -> the fields of ``sd_fields``.
    """
    try:
        with _gc_paused():
            return ("ok", *_read_lidar_tables(sd_path, pose_path, block_bytes, frame_tokens, all_samples, lidar_calib,
                                              calib_tokens, max_sweeps, lidar_channel))
    except InputError as exc:
        return ("error", exc.path, exc.problem, exc.field, exc.row)


def _sample_data_strings(sd_path: Path, rows: list[tuple]) -> None:
    """token, ego_pose_token, calibrated_sensor_token, filename and prev are strings."""
    if not rows:
        return
    cols = list(zip(*rows, strict=True))
    for k, name in ((0, "token"), (2, "ego_pose_token"), (3, "calibrated_sensor_token"), (6, "filename"), (7, "prev")):
        _string_column(sd_path, name, list(cols[k]), list(cols[0]), "sample_data")


def _read_lidar_tables(sd_path: Path, pose_path: Path, block_bytes: int, frame_tokens: list[str], all_samples: set[str],
                       lidar_calib: dict[str, int], calib_tokens: set[str], max_sweeps: int, lidar_channel: str) -> tuple:
    sd_fields = ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp", "is_key_frame",
                 "filename", "prev")
    sd: dict[str, tuple] = {}
    key_frame: dict[str, str] = {}
    sd_filter = FieldFilter(sd_path, {"sample_token": set(frame_tokens), "calibrated_sensor_token": set(lidar_calib)},
                            known={"calibrated_sensor_token": (calib_tokens, "calibrated_sensor"),
                                   "sample_token": (all_samples, "sample")}, what="sample_data")
    for block in iter_record_blocks(sd_path, block_bytes, select=sd_filter):
        rows = _fields(sd_path, block, sd_fields, 0)
        _sample_data_strings(sd_path, rows)
        for r in rows:
            sd[r[0]] = r
            if r[5]:
                key_frame[r[1]] = r[0]  # last key frame wins, as in the devkit's reverse index

    def fetch_sample_data(tokens: set[str]) -> None:
        """Chains that leave the split's samples (rare): read those records in another pass."""
        flt = FieldFilter(sd_path, {"token": tokens}, what="sample_data")
        for block in iter_record_blocks(sd_path, block_bytes, select=flt):
            rows = _fields(sd_path, block, sd_fields, 0)
            _sample_data_strings(sd_path, rows)
            for r in rows:
                if r[3] not in lidar_calib:
                    raise InputError(str(sd_path), f"sample_data {r[0]} is the prev of a {lidar_channel} sample_data but is not {lidar_channel}",
                                     field="prev")
                sd[r[0]] = r

    key_tokens: list[str] = []
    for tok in frame_tokens:
        k = key_frame.get(tok)
        if k is None:
            raise InputError(str(sd_path), f"sample {tok} has no {lidar_channel} key frame", field="sample_token")
        key_tokens.append(k)
    # Follow prev up to max_sweeps steps, one step for all frames at a time.
    chains = [[k] for k in key_tokens]
    for _ in range(max_sweeps):
        missing_prev = {sd[c[-1]][7] for c in chains if sd[c[-1]][7] != "" and sd[c[-1]][7] not in sd}
        if missing_prev:
            fetch_sample_data(missing_prev)
            unknown = missing_prev - sd.keys()
            if unknown:
                tok = min(unknown)
                who = next(c[-1] for c in chains if sd[c[-1]][7] == tok)
                raise InputError(str(sd_path), f"sample_data {who} has unknown prev '{tok}'", field="prev")
        for c in chains:
            if len(c) == _ + 1 and sd[c[-1]][7] != "":
                c.append(sd[c[-1]][7])
    sweep_tokens = [c[1:] for c in chains]

    # ego_pose: only the poses referenced.
    needed = {sd[t][2] for t in key_tokens}
    needed.update(sd[t][2] for chain in sweep_tokens for t in chain)
    poses: dict[str, tuple] = {}
    for block in iter_record_blocks(pose_path, block_bytes, select=FieldFilter(pose_path, {"token": needed}, what="ego_pose")):
        for tok, trans, rot in _fields(pose_path, block, ("token", "translation", "rotation"), 0):
            poses[tok] = (trans, rot)
    missing = needed - poses.keys()
    if missing:
        tok = min(missing)
        who = next(t for t, r in sd.items() if r[2] == tok)
        raise InputError(str(sd_path), f"sample_data {who} has unknown ego_pose_token '{tok}'", field="ego_pose_token")

    used = {t for c in sweep_tokens for t in c}
    used.update(key_tokens)
    return {t: sd[t] for t in used}, key_tokens, sweep_tokens, poses


def _start_worker(fn: Callable, args: tuple):
    """Run ``fn(*args)`` in a forked process; None where fork is unavailable or one CPU only."""
    if (os.cpu_count() or 1) < 2:
        return None
    try:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        ctx = mp.get_context("fork")
    except (ImportError, ValueError):
        return None
    pool = ProcessPoolExecutor(1, mp_context=ctx)
    return _Worker(pool, pool.submit(fn, *args))


class _Worker:
    """A one-task process pool whose ``result()`` also joins the pool.

    ``shutdown(wait=False)`` left the pool's manager thread running; at interpreter exit
    ``concurrent.futures``' atexit hook could then write to its closed wake-up pipe and print an
    ``OSError`` traceback after the one-line error. Joining once the result is in avoids that.
    """

    def __init__(self, pool, future) -> None:
        self._pool, self._future = pool, future

    def result(self):
        try:
            return self._future.result()
        finally:
            self._pool.shutdown(wait=True)


def _box_velocity(path: Path, is_box: np.ndarray, tokens: list[str], prev: list[str], nxt: list[str],
                  sample_of: list[str], translation: np.ndarray, sample_ts: dict[str, int],
                  block_bytes: int) -> np.ndarray:
    """(N, 2) velocity xy of every annotation row (NaN where the devkit returns NaN).

    ``box_velocity``: first = prev or current, last = next or current; NaN without both;
    ``time_diff = 1e-6 * ts(last) - 1e-6 * ts(first)`` (each scaled separately, as the devkit);
    NaN if it exceeds 1.5 s (3 s with both neighbours), else ``(pos_last - pos_first) / time_diff``.
    Neighbours outside the split are looked up in a second pass over the table.
    """
    n = len(tokens)
    row_of = {t: i for i, t in enumerate(tokens)}
    boxes = np.flatnonzero(is_box).tolist()
    need = {t for i in boxes for t in (prev[i], nxt[i]) if t != "" and t not in row_of}
    extra_pos: list = []
    extra_ts: list[int] = []
    if need:
        flt = FieldFilter(path, {"token": need}, what="annotation")
        for block in iter_record_blocks(path, block_bytes, select=flt):
            for tok, trans, stok in _fields(path, block, ("token", "translation", "sample_token"), 0):
                if stok not in sample_ts:
                    raise InputError(str(path), f"annotation {tok} has unknown sample_token '{stok}'", field="sample_token")
                row_of[tok] = n + len(extra_pos)
                extra_pos.append(trans)
                extra_ts.append(sample_ts[stok])
        missing = need - row_of.keys()
        if missing:
            tok = min(missing)
            who = next(tokens[i] for i in boxes if tok in (prev[i], nxt[i]))
            raise InputError(str(path), f"annotation {who} refers to unknown annotation '{tok}' (prev / next)", field="prev")
    pos = translation
    if extra_pos:
        pos = np.concatenate([translation, _numbers(path, extra_pos, 3, "translation", sorted(need))])
    # devkit: 1e-6 * timestamp per sample, as Python float * int (exact int -> float conversion)
    ts = 1e-6 * np.array([sample_ts[s] for s in sample_of] + extra_ts, dtype=np.int64).astype(np.float64)
    has_prev = np.array([prev[i] != "" for i in boxes], dtype=bool)
    has_next = np.array([nxt[i] != "" for i in boxes], dtype=bool)
    first = np.array([row_of[prev[i]] if prev[i] != "" else i for i in boxes], dtype=np.int64)
    last = np.array([row_of[nxt[i]] if nxt[i] != "" else i for i in boxes], dtype=np.int64)
    vel = np.full((n, 2), np.nan)
    if not boxes:
        return vel
    time_diff = ts[last] - ts[first]
    max_time_diff = np.where(has_prev & has_next, 1.5 * 2, 1.5)
    ok = (has_prev | has_next) & ~(time_diff > max_time_diff)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = (pos[last] - pos[first]) / time_diff[:, None]
    rows = np.asarray(boxes, dtype=np.int64)
    vel[rows[ok]] = v[ok, :2]
    return vel


def table_bytes(dataroot: str | Path, version: str) -> int:
    """Bytes of sample_annotation.json (the unit of the progress callback)."""
    path = Path(dataroot) / version / "sample_annotation.json"
    return path.stat().st_size if path.exists() else 0
