"""Waymo ``metrics_pb2.Objects`` ``.bin`` files <-> fpeval :class:`~fpeval.dataset.Dataset`.

An Objects file is one serialized ``Objects`` message, i.e. the concatenation of its
``repeated Object objects = 1`` records (tag byte, length varint, ``Object`` bytes). Files of
the validation set exceed 2 GB, and the protobuf runtime refuses messages of that size, so the
reader walks the outer fields itself (:func:`iter_objects`), reading the file ``chunk_bytes`` at
a time, and hands each run of whole records (itself a valid ``Objects`` message) to the runtime:
memory stays bounded by the chunk size plus the output columns.

Mapping (``docs/waymo.md``):

* frame: ``(context_name, frame_timestamp_micros)``; ``frame_id = f"{context_name}_{ts}"``,
  frame columns ``context_name`` and ``timestamp_us``; frames in order of first appearance,
  boxes in file order within a frame. ``ego_pose`` is unknown (identity) in Objects files.
* box (vehicle frame, ``box_frame="ego"``): ``center`` = (center_x, center_y, center_z),
  ``size`` = (length, width, height), ``yaw`` = heading; proto doubles, so exact.
* ``label = type - 1`` with ``class_names = ("VEHICLE", "PEDESTRIAN", "SIGN", "CYCLIST")``.
  TYPE_UNKNOWN (0) objects are DROPPED (the metric ignores them under OBJECT_TYPE) and counted
  in ``meta.extra["dropped_unknown_type"]`` and the ``warnings`` list; types > 4 are an error.
* ``score`` (predictions; NaN for ground truth), ``overlap_nlz`` (predictions),
  ``track_id`` = ``object.id``, ``difficulty`` = raw ``detection_difficulty_level`` (0 =
  unlabelled), ``num_points`` = ``num_lidar_points_in_box`` (-1 when absent), ``velocity`` =
  ``metadata.speed_x / speed_y`` (NaN when absent).
* Other fields (tracking difficulty, camera-synced box, keypoints, accelerations, no-label-zone
  objects) are not kept; no-label-zone objects are counted in the warnings.

:func:`write_objects` writes these fields back (each only when it holds a value), so
``.bin -> .npz -> .bin`` reproduces the same objects in the same order.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO

import numpy as np

from converters.waymo_protos import (
    OBJECTS_FIELD_NO_LABEL_ZONES,
    OBJECTS_FIELD_OBJECTS,
    TYPE_CYCLIST,
    TYPE_UNKNOWN,
    messages,
)
from fpeval.dataset import Dataset, Meta, make_dataset
from fpeval.errors import InputError

WAYMO_CLASS_NAMES = ("VEHICLE", "PEDESTRIAN", "SIGN", "CYCLIST")
CHUNK_BYTES = 8 << 20  # how much of a .bin is read (and parsed) at a time
MAX_SHARD_BYTES = 1.5e9  # official tools parse one Objects message per file: stay below 2 GB

Progress = Callable[[int], None]

_WIRE_VARINT, _WIRE_I64, _WIRE_LEN, _WIRE_I32 = 0, 1, 2, 5


class _Incomplete(Exception):
    """The buffer ends inside a record."""


def _varint(buf: bytes | bytearray, pos: int) -> tuple[int, int]:
    """Decode a varint at ``pos``; return (value, next position). Raises _Incomplete."""
    result = 0
    shift = 0
    n = len(buf)
    while True:
        if pos >= n:
            raise _Incomplete
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7
        if shift >= 70:
            raise ValueError("varint longer than 10 bytes")


def scan_fields(buf: bytes | bytearray, pos: int, end: int | None = None) -> Iterator[tuple[int, int, int, int]]:
    """Walk top-level protobuf fields of ``buf[pos:end]``.

    Yields ``(field_number, wire_type, start, stop)`` per field, ``start:stop`` being the whole
    field (tag included); for length-delimited fields the payload is the tail after the length.
    Stops before an incomplete trailing field (the caller reads more or reports truncation);
    raises ValueError on a malformed tag.
    """
    end = len(buf) if end is None else end
    while pos < end:
        start = pos
        try:
            tag, p = _varint(buf, pos)
            field, wire = tag >> 3, tag & 7
            if field == 0:
                raise ValueError("field number 0")
            if tag > 0xFFFFFFFF:
                raise ValueError(f"tag {tag} is wider than 32 bits")
            if wire == _WIRE_LEN:
                length, p = _varint(buf, p)
                p += length
            elif wire == _WIRE_VARINT:
                _, p = _varint(buf, p)
            elif wire == _WIRE_I64:
                p += 8
            elif wire == _WIRE_I32:
                p += 4
            else:
                raise ValueError(f"invalid wire type {wire} (field {field})")
        except _Incomplete:
            return
        if p > end:
            return
        yield field, wire, start, p
        pos = p


def payload_start(buf: bytes | bytearray | memoryview, start: int) -> int:
    """Offset of the payload of the length-delimited field whose tag starts at ``start``."""
    _, p = _varint(buf, start)
    _, p = _varint(buf, p)
    return p


class ObjectsStats:
    """What :func:`iter_objects` saw besides the objects."""

    def __init__(self) -> None:
        self.records = 0
        self.no_label_zones = 0
        self.unknown_fields = 0
        self.bytes = 0
        self.largest_read = 0
        self.largest_batch = 0  # bytes handed to the runtime in one parse


def iter_objects(
    handle: IO[bytes],
    path: str,
    chunk_bytes: int = CHUNK_BYTES,
    progress: Progress | None = None,
    stats: ObjectsStats | None = None,
) -> Iterator[tuple[int, object]]:
    """Stream the ``Object`` records of an Objects file: yields ``(record index, Object)``.

    Keeps at most ``chunk_bytes`` of the file in memory (more only to complete one record
    larger than that) and parses each run of whole records with the protobuf runtime. ``progress(n)`` is called with
    the number of bytes consumed. Raises :class:`InputError` (file, record) on truncation or a
    record the runtime cannot parse.
    """
    m = messages()
    stats = stats or ObjectsStats()
    size = _file_size(handle)
    buf = bytearray()
    offset = 0  # file offset of buf[0]
    record = 0
    eof = False
    while not eof:
        chunk = handle.read(_next_read(buf, chunk_bytes, size, offset, path, record))
        stats.largest_read = max(stats.largest_read, len(chunk))
        if not chunk:
            eof = True
        buf += chunk
        consumed = 0
        batch: list[tuple[int, int]] = []
        outer_error = None
        try:
            for field, wire, start, stop in scan_fields(buf, 0):
                consumed = stop
                if field == OBJECTS_FIELD_OBJECTS and wire == _WIRE_LEN:
                    batch.append((start, stop))
                    continue
                if field == OBJECTS_FIELD_NO_LABEL_ZONES:
                    stats.no_label_zones += 1
                elif field == OBJECTS_FIELD_OBJECTS:
                    raise ValueError(f"field 1 (objects) has wire type {wire}, expected 2")
                else:
                    stats.unknown_fields += 1
                yield from _parse_batch(m, buf, batch, record, path, stats)
                record += len(batch)
                batch = []
        except ValueError as exc:
            outer_error = exc
        yield from _parse_batch(m, buf, batch, record, path, stats)  # records before the bad tag first
        record += len(batch)
        if outer_error is not None:
            raise InputError(path, f"not a Waymo Objects file: {outer_error} at byte {offset + consumed}", field="objects", row=record)
        if eof and consumed < len(buf):
            raise _truncation_error(path, _record_need(buf, consumed), offset + consumed, len(buf) - consumed, record)
        del buf[:consumed]
        offset += consumed
        stats.bytes = offset
        if progress is not None and consumed:
            progress(consumed)
    stats.records = record


def _truncation_error(path: str, need: int | str, at: int, have: int, record: int) -> InputError:
    what = f"needs {need} bytes" if isinstance(need, int) else "has a cut header"
    return InputError(path, f"truncated: the record at byte {at} {what} but the file ends {have} byte(s) later", field="objects", row=record)


def _file_size(handle: IO[bytes]) -> int | None:
    try:
        return os.fstat(handle.fileno()).st_size - handle.tell()
    except (OSError, AttributeError, ValueError, io.UnsupportedOperation):
        return None


def _next_read(buf: bytes | bytearray, chunk_bytes: int, size: int | None, offset: int, path: str, record: int) -> int:
    """How much to read next: top the buffer up to ``chunk_bytes`` (another chunk if it is full
    with one long record). What is left in the buffer is always one incomplete record; if the
    file is too short for it, that is a truncation, reported before reading on."""
    if buf and size is not None:
        need = _record_need(buf, 0)
        if isinstance(need, int) and offset + need > size:
            raise _truncation_error(path, need, offset, size - offset, record)
    return chunk_bytes - len(buf) if len(buf) < chunk_bytes else chunk_bytes


def _record_need(buf: bytearray, pos: int) -> int | str:
    """Total size of the (incomplete) field starting at ``pos``, or '?' if the header is cut."""
    try:
        tag, p = _varint(buf, pos)
        if tag & 7 == _WIRE_LEN:
            length, p = _varint(buf, p)
            return p - pos + length
        return {1: 8, 5: 4}.get(tag & 7, "?")
    except (_Incomplete, ValueError):
        return "?"


def _parse_batch(m, buf: bytearray, batch: list[tuple[int, int]], first_record: int, path: str, stats: ObjectsStats):
    if not batch:
        return
    data = bytes(buf[batch[0][0]:batch[-1][1]])  # consecutive records form an Objects message
    stats.largest_batch = max(stats.largest_batch, len(data))
    try:
        parsed = m.Objects.FromString(data)
    except m.DecodeError:
        # one record is bad: hand out the good ones before it (so errors come in file order)
        for i, (start, stop) in enumerate(batch):
            try:
                one = m.Objects.FromString(bytes(buf[start:stop]))
            except m.DecodeError as exc:
                raise InputError(path, f"not a valid Object message ({exc})", field="objects", row=first_record + i) from None
            for obj in one.objects:
                yield first_record + i, obj
        raise
    for i, obj in enumerate(parsed.objects):
        yield first_record + i, obj


# ---- reading into a Dataset ----------------------------------------------------------------
_ROW_FIELDS = (
    "frame", "center_x", "center_y", "center_z", "length", "width", "height", "heading",
    "type", "score", "has_score", "overlap_nlz", "id", "difficulty", "has_difficulty",
    "num_points", "has_num_points", "speed_x", "speed_y", "has_box", "file", "record", "item",
)
_FLUSH_ROWS = 1 << 16  # rows kept as Python tuples before they are packed into arrays


class _Columns:
    """Per-object values gathered while streaming: tuples, packed into arrays every 64 k rows."""

    def __init__(self, paths: list[str], label_prefix: Callable[[int], str]) -> None:
        self.paths = paths  # file of each file_index (for messages)
        self.label_prefix = label_prefix  # item -> how the source names a label ("object", ...)
        self.frame_of: dict[tuple[str, int], int] = {}
        self.contexts: list[str] = []
        self.timestamps: list[int] = []
        self.rows: list[tuple] = []
        self.chunks: list[dict[str, np.ndarray]] = []
        self.dropped_unknown = 0

    def frame(self, context_name: str, timestamp: int, file_index: int = 0, record: int = 0, field: str = "context_name") -> int:
        """Row of frame (context_name, timestamp), added on first appearance."""
        if not isinstance(context_name, str):  # the runtime hands out bytes for invalid UTF-8
            raise InputError(self.paths[file_index], "not valid UTF-8", field=field, row=record)
        key = (context_name, timestamp)
        frame = self.frame_of.get(key)
        if frame is None:
            frame = self.frame_of[key] = len(self.contexts)
            self.contexts.append(context_name)
            self.timestamps.append(timestamp)
        return frame

    def add(self, file_index: int, record: int, obj) -> None:
        """One ``Object`` of an Objects file."""
        frame = self.frame(obj.context_name, obj.frame_timestamp_micros, file_index, record)
        self.add_label(frame, obj.object, obj.score, obj.HasField("score"), obj.overlap_with_nlz, file_index, record, -1)

    def add_label(self, frame: int, lab, score: float, has_score: bool, overlap_nlz: bool, file_index: int, record: int, item: int) -> None:
        """One ``Label`` (of an Object, or of a Frame's laser_labels: ``item`` = its index)."""
        typ = lab.type
        if typ == TYPE_UNKNOWN:
            self.dropped_unknown += 1
            return
        b = lab.box
        md = lab.metadata if lab.HasField("metadata") else None
        ident = lab.id
        if not isinstance(ident, str):
            raise InputError(self.paths[file_index], "not valid UTF-8", field=f"{self.label_prefix(item)}.id", row=record)
        self.rows.append((
            frame, b.center_x, b.center_y, b.center_z, b.length, b.width, b.height, b.heading,
            typ, score, has_score, overlap_nlz, ident,
            lab.detection_difficulty_level, lab.HasField("detection_difficulty_level"),
            lab.num_lidar_points_in_box, lab.HasField("num_lidar_points_in_box"),
            md.speed_x if md is not None and md.HasField("speed_x") else math.nan,
            md.speed_y if md is not None and md.HasField("speed_y") else math.nan,
            lab.HasField("box"), file_index, record, item,
        ))
        if len(self.rows) >= _FLUSH_ROWS:
            self.flush()

    def add_arrays(self, chunk: dict[str, np.ndarray]) -> None:
        """Rows already packed as arrays (the fast path), after any pending tuples."""
        self.flush()
        self.chunks.append(chunk)

    def flush(self) -> None:
        if self.rows:
            cols = zip(*self.rows, strict=True)
            self.chunks.append({name: np.asarray(v) for name, v in zip(_ROW_FIELDS, cols, strict=True)})
            self.rows = []

    def arrays(self) -> dict[str, np.ndarray] | None:
        self.flush()
        if not self.chunks:
            return None
        out = {name: np.concatenate([c[name] for c in self.chunks]) for name in _ROW_FIELDS}
        self.chunks = []
        return out




def _read_fast(handle: IO[bytes], path: str, file_index: int, cols: _Columns, chunk_bytes: int,
               progress: Progress | None, stats: ObjectsStats) -> None:
    """Stream one Objects file through the numba decoder into ``cols`` (same contract as
    :func:`iter_objects` + ``_Columns.add``)."""
    from converters import waymo_objects_wire as wire

    out = wire.Buffers(cap=1 << 15)
    size = _file_size(handle)
    buf = b""
    offset = 0
    record = 0
    eof = False
    while not eof:
        chunk = handle.read(_next_read(buf, chunk_bytes, size, offset, path, record))
        stats.largest_read = max(stats.largest_read, len(chunk))
        eof = not chunk
        buf = buf + chunk if buf else chunk
        stats.largest_batch = max(stats.largest_batch, len(buf))
        arr = np.frombuffer(buf, dtype=np.uint8)
        pos = 0
        while True:
            rows, stop, status, nlz, unknown = out.decode(arr, pos)
            stats.no_label_zones += nlz
            stats.unknown_fields += unknown
            if rows:
                _add_decoded(cols, out, arr, rows, file_index, record, path)
                record += rows
            pos = stop
            if status == wire.ERR_OUTER:
                try:
                    next(scan_fields(buf, pos), None)
                    problem = "invalid field"
                except ValueError as exc:
                    problem = str(exc)
                raise InputError(path, f"not a Waymo Objects file: {problem} at byte {offset + pos}", field="objects", row=record)
            if status == wire.ERR_MALFORMED:  # let the runtime decide about this one record
                start, end = pos, _field_end(buf, pos)
                m = messages("Reading Waymo .bin files")
                try:
                    parsed = m.Objects.FromString(buf[start:end])
                except m.DecodeError as exc:
                    raise InputError(path, f"not a valid Object message ({exc})", field="objects", row=record) from None
                for obj in parsed.objects:
                    cols.add(file_index, record, obj)
                record += 1
                pos = end
                continue
            if rows < out.cap:
                break
        if eof and pos < len(buf):
            raise _truncation_error(path, _record_need(buf, pos), offset + pos, len(buf) - pos, record)
        del arr
        buf = buf[pos:]
        offset += pos
        stats.bytes = offset
        if progress is not None and pos:
            progress(pos)
    stats.records = record


def _field_end(buf: bytes, start: int) -> int:
    _, p = _varint(buf, start)
    length, p = _varint(buf, p)
    return p + length


def _add_decoded(cols: _Columns, out, arr: np.ndarray, rows: int, file_index: int, first_record: int, path: str) -> None:
    from converters import waymo_objects_wire as wire

    sl = slice(0, rows)
    off, length, ts = out.str_off[sl], out.str_len[sl], out.timestamp[sl]
    changed = wire.key_changes(arr, off, length, ts, rows, -1, -1, 0)
    starts = np.flatnonzero(changed)
    frames = np.empty(len(starts), dtype=np.int64)
    for j, i in enumerate(starts.tolist()):
        try:
            ctx = arr[off[i, 1]:off[i, 1] + length[i, 1]].tobytes().decode("utf-8")
        except UnicodeDecodeError:
            raise InputError(path, "not valid UTF-8", field="context_name", row=first_record + i) from None
        frames[j] = cols.frame(ctx, int(ts[i]))
    frame = frames[np.cumsum(changed) - 1]
    typ = out.type[sl]
    keep = typ != TYPE_UNKNOWN
    cols.dropped_unknown += int(rows - keep.sum())
    if not keep.any():
        return
    width = int(length[keep, 0].max())
    raw = wire.gather_strings(arr, off[keep, 0], length[keep, 0], width).view(f"S{max(width, 1)}")[:, 0]
    try:
        ids = np.char.decode(raw, "utf-8") if width else np.zeros(int(keep.sum()), dtype="<U1")
    except UnicodeDecodeError:
        bad = next(i for i, v in zip(np.flatnonzero(keep), raw, strict=True) if not _utf8(v))
        raise InputError(path, "not valid UTF-8", field="object.id", row=first_record + int(bad)) from None
    box = out.box[sl][keep]
    chunk = {
        "frame": frame[keep], "center_x": box[:, 0], "center_y": box[:, 1], "center_z": box[:, 2],
        "length": box[:, 3], "width": box[:, 4], "height": box[:, 5], "heading": box[:, 6],
        "type": typ[keep], "score": out.score[sl][keep].astype(np.float64), "has_score": out.has_score[sl][keep],
        "overlap_nlz": out.overlap[sl][keep], "id": ids,
        "difficulty": out.difficulty[sl][keep], "has_difficulty": out.has_difficulty[sl][keep],
        "num_points": out.points[sl][keep], "has_num_points": out.has_points[sl][keep],
        "speed_x": out.speed[sl][keep, 0], "speed_y": out.speed[sl][keep, 1], "has_box": out.has_box[sl][keep],
        "file": np.full(int(keep.sum()), file_index, dtype=np.int64),
        "record": first_record + np.flatnonzero(keep).astype(np.int64),
        "item": np.full(int(keep.sum()), -1, dtype=np.int64),
    }
    cols.add_arrays(chunk)


def _utf8(b: bytes) -> bool:
    try:
        b.decode("utf-8")
        return True
    except UnicodeDecodeError:
        return False


def decide_kind(has_score: np.ndarray, has_gt_fields: np.ndarray, score: np.ndarray, path: str) -> str:
    """'gt' or 'pred' from which fields the objects carry.

    Predictions carry ``score`` and no ``num_lidar_points_in_box`` / ``detection_difficulty_level``;
    ground truth the other way round (its score defaults to 1.0). If both kinds of field occur,
    the file is ground truth only if every score present is exactly 1.0; otherwise (or if
    neither occurs) the kind is ambiguous and must be given explicitly.
    """
    any_score, any_gt = bool(has_score.any()), bool(has_gt_fields.any())
    if any_gt and (not any_score or bool((score[has_score] == 1.0).all())):
        return "gt"
    if any_score and not any_gt:
        return "pred"
    why = ("objects carry both scores and ground-truth fields (num_lidar_points_in_box / detection_difficulty_level)"
           if any_score else "objects carry neither scores nor ground-truth fields")
    raise InputError(path, f"cannot tell ground truth from predictions: {why}; pass the kind explicitly (--kind gt|pred)", field="objects")


def check_kind(kind: str, has_score: np.ndarray, has_gt_fields: np.ndarray, path: str) -> None:
    """An explicit kind may settle an ambiguous file, but not contradict a clear one: objects
    with ground-truth fields and no score are not predictions, objects with scores and no
    ground-truth field are not ground truth (e.g. a GT file given as predictions)."""
    any_score, any_gt = bool(has_score.any()), bool(has_gt_fields.any())
    if kind == "pred" and any_gt and not any_score:
        raise InputError(path, "holds ground truth (num_lidar_points_in_box / detection_difficulty_level, no scores), not predictions", field="objects")
    if kind == "gt" and any_score and not any_gt:
        raise InputError(path, "holds predictions (scores, no num_lidar_points_in_box / detection_difficulty_level), not ground truth", field="objects")


Where = Callable[[int, str], tuple[str, str, int]]
"""``where(row, label_field) -> (file, field as the source names it, record)`` for messages."""


def _check(where: Where, bad: np.ndarray, field: str, problem: Callable[[int], str]) -> None:
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        path, name, record = where(i, field)
        raise InputError(path, problem(i), field=name, row=record)


def read_objects(
    paths: Iterable[str | os.PathLike[str]],
    kind: str | None = None,
    progress: Progress | None = None,
    warnings: list[str] | None = None,
    chunk_bytes: int = CHUNK_BYTES,
    engine: str = "fast",
) -> Dataset:
    """Read Waymo Objects ``.bin`` files (e.g. the shards of one submission) into one Dataset.

    ``engine``: 'fast' (default) decodes the kept fields with the numba kernel of
    :mod:`converters.waymo_objects_wire`, falling back to the protobuf runtime for any record it
    cannot decode; 'protobuf' parses every record with the runtime. Both give the same Dataset.

    ``kind``: 'gt', 'pred', or None to decide from the fields (:func:`decide_kind`); an explicit
    kind that contradicts a clear file is an error (:func:`check_kind`).
    ``progress(n)``: called with the bytes consumed. ``warnings``: messages (dropped UNKNOWN
    objects, ignored no-label zones) are appended to it. Raises :class:`InputError` naming the
    file, field and record (0-based object index in the file) on bad input: truncation,
    unparsable records, type > 4, non-finite or negative boxes, scores outside [0, 1],
    difficulty outside 0..2, negative point counts, an empty input.
    """
    paths = [Path(p) for p in paths]
    if not paths:
        raise InputError(None, "no input files given")
    if kind not in (None, "gt", "pred"):
        raise ValueError(f"kind must be 'gt', 'pred' or None, got {kind!r}")
    if engine not in ("fast", "protobuf"):
        raise ValueError(f"engine must be 'fast' or 'protobuf', got {engine!r}")
    if engine == "protobuf":
        messages()  # fail early (MissingExtraError) without protobuf
    cols = _Columns([str(p) for p in paths], lambda item: "object")
    nlz = 0
    file_base = [0]  # source_index of each file's first record
    for file_index, path in enumerate(paths):
        stats = ObjectsStats()
        try:
            handle = open(path, "rb")
        except FileNotFoundError:
            raise InputError(str(path), "no such file") from None
        except IsADirectoryError:
            raise InputError(str(path), "is a folder, expected an Objects .bin file") from None
        with handle:
            if engine == "fast":
                _read_fast(handle, str(path), file_index, cols, chunk_bytes, progress, stats)
            else:
                for record, obj in iter_objects(handle, str(path), chunk_bytes, progress, stats):
                    cols.add(file_index, record, obj)
        nlz += stats.no_label_zones
        file_base.append(file_base[-1] + stats.records)
    names = ", ".join(p.name for p in paths)
    if not cols.contexts:  # no object at all (frames appear with their first object)
        raise InputError(str(paths[0]) if len(paths) == 1 else names, "no objects in the input (empty Objects file)", field="objects")
    arr = cols.arrays()

    def where(i: int, name: str) -> tuple[str, str, int]:
        return str(paths[int(arr["file"][i])]), name if name == "score" else f"object.{name}", int(arr["record"][i])

    notes = []
    if nlz:
        notes.append(f"ignored {nlz} no-label-zone object(s)")
    frames = frame_columns(cols.contexts, cols.timestamps)
    source_index = None if arr is None else np.asarray(file_base, dtype=np.int64)[arr["file"].astype(np.int64)] + arr["record"]
    return labels_to_dataset(
        arr, frames, kind, where, source=", ".join(map(str, paths)), source_format="waymo_objects_bin",
        dropped_unknown=cols.dropped_unknown, warnings=warnings, notes=notes, extra={"ignored_no_label_zones": nlz},
        extra_boxes={"source_index": source_index} if source_index is not None else None,
    )


def frame_columns(contexts: list[str], timestamps: list[int]) -> dict[str, np.ndarray]:
    """Frame table columns from (context_name, timestamp) per frame."""
    return {
        "frame_id": np.array([f"{c}_{t}" for c, t in zip(contexts, timestamps, strict=True)]),
        "timestamp_us": np.asarray(timestamps, dtype=np.int64),
        "context_name": np.array(contexts),
    }


def empty_rows() -> dict[str, np.ndarray]:
    """The row columns of :class:`_Columns` with no rows."""
    arr = {name: np.zeros(0) for name in _ROW_FIELDS}
    arr.update({name: np.zeros(0, dtype=bool) for name in ("has_score", "overlap_nlz", "has_difficulty", "has_num_points", "has_box")})
    arr["id"] = np.zeros(0, dtype="<U1")
    for name in ("frame", "type", "difficulty", "num_points", "file", "record", "item"):
        arr[name] = np.zeros(0, dtype=np.int64)
    return arr


def labels_to_dataset(
    arr: dict[str, np.ndarray] | None,
    frames: dict[str, np.ndarray],
    kind: str | None,
    where: Where,
    source: str,
    source_format: str,
    dropped_unknown: int = 0,
    warnings: list[str] | None = None,
    notes: list[str] | None = None,
    extra: dict[str, object] | None = None,
    extra_boxes: dict[str, np.ndarray] | None = None,
) -> Dataset:
    """Validate the gathered label rows (see ``_ROW_FIELDS``) and build the Dataset.

    Raises :class:`InputError` at the first bad value, located by ``where``. ``kind`` None:
    decided by :func:`decide_kind`.
    """
    if arr is None:
        arr = empty_rows()
    n = len(arr["frame"])
    src = source

    center = np.stack([arr["center_x"], arr["center_y"], arr["center_z"]], axis=1).astype(np.float64)
    size = np.stack([arr["length"], arr["width"], arr["height"]], axis=1).astype(np.float64)
    yaw = arr["heading"].astype(np.float64)
    typ = arr["type"].astype(np.int64)
    score = arr["score"].astype(np.float64)
    has_score = arr["has_score"].astype(bool)
    difficulty = arr["difficulty"].astype(np.int64)
    has_points = arr["has_num_points"].astype(bool)
    num_points = np.where(has_points, arr["num_points"], -1).astype(np.int64)
    has_gt = has_points | arr["has_difficulty"].astype(bool)

    _check(where, ~arr["has_box"].astype(bool), "box", lambda i: "missing (every object needs a box)")
    _check(where, (typ < TYPE_UNKNOWN) | (typ > TYPE_CYCLIST), "type",
           lambda i: f"unknown class id {typ[i]} (Label.Type is 0..4: UNKNOWN, VEHICLE, PEDESTRIAN, SIGN, CYCLIST)")
    for k, name in enumerate(("center_x", "center_y", "center_z")):
        _check(where, ~np.isfinite(center[:, k]), f"box.{name}", lambda i, k=k: f"not finite ({center[i, k]})")
    for k, name in enumerate(("length", "width", "height")):
        _check(where, ~np.isfinite(size[:, k]) | (size[:, k] < 0), f"box.{name}",
               lambda i, k=k: f"must be finite and >= 0, got {size[i, k]}")
    _check(where, ~np.isfinite(yaw), "box.heading", lambda i: f"not finite ({yaw[i]})")
    _check(where, (difficulty < 0) | (difficulty > 2), "detection_difficulty_level",
           lambda i: f"{difficulty[i]} is not 0 (UNKNOWN), 1 (LEVEL_1) or 2 (LEVEL_2)")
    _check(where, has_points & (num_points < 0), "num_lidar_points_in_box", lambda i: f"negative ({num_points[i]})")
    if kind is None:
        kind = decide_kind(has_score, has_gt, score, src)
    else:
        check_kind(kind, has_score, has_gt, src)
    if kind == "pred":
        _check(where, ~np.isfinite(score) | (score < 0) | (score > 1), "score",
               lambda i: f"prediction score {score[i]} is outside [0, 1]")
    boxes: dict[str, object] = {
        "center": center, "size": size, "yaw": yaw,
        "label": (typ - 1).astype(np.int16),
        "score": score if kind == "pred" else np.full(n, np.nan),
        "num_points": num_points.astype(np.int32),
        "difficulty": difficulty.astype(np.int8),
        "track_id": arr["id"].astype(str),
        "velocity": np.stack([arr["speed_x"], arr["speed_y"]], axis=1).astype(np.float64),
    }
    if kind == "pred":
        boxes["overlap_nlz"] = arr["overlap_nlz"].astype(bool)
    boxes.update(extra_boxes or {})
    notes = list(notes or [])
    if dropped_unknown:
        notes.insert(0, f"dropped {dropped_unknown} TYPE_UNKNOWN object(s) (the metric ignores type 0)")
    if warnings is not None:
        warnings.extend(notes)
    meta = Meta(
        kind=kind, dataset="waymo", box_frame="ego", class_names=WAYMO_CLASS_NAMES, source=src,
        allow_zero_size=bool((size == 0).any()),
        extra={"source_format": source_format, "dropped_unknown_type": dropped_unknown, **(extra or {})},
    )
    return make_dataset(meta, frames=frames, boxes=boxes, box_frame=arr["frame"].astype(np.int64))


# ---- writing -------------------------------------------------------------------------------
def _frame_keys(ds: Dataset, path: str) -> tuple[list[str], list[int]]:
    """(context_name, timestamp) per frame, from the frame columns or the frame_id."""
    ts = ds.frames["timestamp_us"].astype(np.int64).tolist()
    if "context_name" in ds.frames:
        ctx = ds.frames["context_name"].tolist()
    else:
        ctx = []
        for i, (fid, t) in enumerate(zip(ds.frame_id.tolist(), ts, strict=True)):
            name, sep, tail = fid.rpartition("_")
            if not sep or tail != str(t):
                raise InputError(path, f"frame id '{fid}' is not '<context_name>_<timestamp_us>' and there is no context_name column", field="frame_id", row=i)
            ctx.append(name)
    return ctx, ts


def encode_objects(ds: Dataset, path: str = "") -> Iterator[bytes]:
    """The ``Object`` messages of ``ds`` serialized.

    Order: by ``source_index`` when the boxes carry it (read from a .bin: the file's order),
    else frame by frame. Each optional field is written only when it holds a value (difficulty
    != 0, num_points >= 0, velocity not NaN, track_id not '', overlap_nlz true; score for
    predictions only), as the official writers do.
    """
    m = messages("Writing Waymo .bin files")
    meta = ds.meta
    if meta.dataset != "waymo" or tuple(meta.class_names) != WAYMO_CLASS_NAMES:
        raise InputError(path, f"not a Waymo file (dataset '{meta.dataset}', class_names {list(meta.class_names)})", field="meta")
    if meta.box_frame != "ego":
        raise InputError(path, f"boxes are in the '{meta.box_frame}' frame; Waymo Objects need the vehicle (ego) frame", field="meta")
    ctx, ts = _frame_keys(ds, path)
    b = ds.boxes
    if meta.kind == "pred":
        bad = ~((b["score"] >= 0) & (b["score"] <= 1))
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise InputError(path, f"prediction score {b['score'][row]} is outside [0, 1] (Waymo scores are probabilities)", field="score", row=row)
    center, size, yaw = b["center"].tolist(), b["size"].tolist(), b["yaw"].tolist()
    label = b["label"].tolist()
    pred = meta.kind == "pred"
    score = b["score"].tolist()
    nlz = b["overlap_nlz"].tolist() if "overlap_nlz" in b else None
    track = b["track_id"].tolist()
    difficulty = b["difficulty"].tolist()
    num_points = b["num_points"].tolist()
    velocity = b["velocity"]
    vel_given = np.isfinite(velocity)
    velocity = velocity.tolist()
    vel_given = vel_given.tolist()
    frame_of_box = ds.box_frame_index()
    if "source_index" in b:  # read from a .bin: the file's own object order
        order = np.argsort(b["source_index"], kind="stable").tolist()
    else:  # frame by frame, boxes in their order
        order = range(ds.num_boxes)
    frame_of_box = frame_of_box.tolist()
    Object = m.Object
    for i in order:
        f = frame_of_box[i]
        c, t = ctx[f], ts[f]
        o = Object()
        lab = o.object
        bx = lab.box
        bx.center_x, bx.center_y, bx.center_z = center[i]
        bx.length, bx.width, bx.height = size[i]
        bx.heading = yaw[i]
        if vel_given[i][0]:
            lab.metadata.speed_x = velocity[i][0]
        if vel_given[i][1]:
            lab.metadata.speed_y = velocity[i][1]
        lab.type = label[i] + 1
        if track[i]:
            lab.id = track[i]
        if difficulty[i]:
            lab.detection_difficulty_level = difficulty[i]
        if num_points[i] >= 0:
            lab.num_lidar_points_in_box = num_points[i]
        if pred:
            o.score = score[i]
        if nlz is not None and nlz[i]:
            o.overlap_with_nlz = True
        o.context_name = c
        o.frame_timestamp_micros = t
        yield o.SerializeToString()


def _record_header(n: int) -> bytes:
    out = bytearray([OBJECTS_FIELD_OBJECTS << 3 | _WIRE_LEN])
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def shard_names(path: Path, count: int) -> list[Path]:
    """``preds.bin`` for one shard, else ``preds-00000-of-00003.bin`` ..."""
    if count == 1:
        return [path]
    return [path.with_name(f"{path.stem}-{i:05d}-of-{count:05d}{path.suffix}") for i in range(count)]


def write_objects(
    ds: Dataset, path: str | os.PathLike[str], max_bytes: float = MAX_SHARD_BYTES, progress: Progress | None = None,
) -> list[Path]:
    """Write ``ds`` as Waymo Objects file(s); returns the files written.

    A new shard starts before a record that would take the current one past ``max_bytes``
    (each shard is one ``Objects`` message the official tools can parse). All shards are written
    to temporary files first and renamed at the end, so a failure leaves no output.
    ``progress(n)`` is called with the number of boxes written.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    temps: list[tuple[str, IO[bytes]]] = []

    def new_shard() -> IO[bytes]:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        handle = os.fdopen(fd, "wb")
        temps.append((tmp, handle))
        return handle

    try:
        out = new_shard()
        size = 0
        done = 0
        for payload in encode_objects(ds, str(path)):
            record = _record_header(len(payload)) + payload
            if size and size + len(record) > max_bytes:
                out = new_shard()
                size = 0
            out.write(record)
            size += len(record)
            done += 1
            if progress is not None and done % 4096 == 0:
                progress(4096)
        if progress is not None and done % 4096:
            progress(done % 4096)
        for _, handle in temps:
            handle.flush()
            os.fsync(handle.fileno())
            handle.close()
        names = shard_names(target, len(temps))
        for (tmp, _), name in zip(temps, names, strict=True):
            os.replace(tmp, name)
        return names
    except BaseException:
        for tmp, handle in temps:
            handle.close()
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        raise
