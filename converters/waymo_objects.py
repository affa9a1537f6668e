"""Waymo ``metrics_pb2.Objects`` ``.bin`` files <-> fpeval :class:`~fpeval.dataset.Dataset`.

An Objects file is one serialized ``Objects`` message, i.e. the concatenation of its
``repeated Object objects = 1`` records (tag byte, length varint, ``Object`` bytes). Files of
the validation set exceed 2 GB, and the protobuf runtime refuses messages of that size, so the
readers walk the outer records themselves, holding at most ``chunk_bytes`` of the file at a
time: memory stays bounded by the chunk size plus the output columns.

Two engines, giving the same Dataset (tested, also on damaged files):

* ``fast`` (default): the numba decoder of :mod:`fpeval.converters.waymo_objects_wire` decodes the kept
  fields; a record it cannot decode is parsed by the protobuf runtime, which has the last word.
* ``protobuf``: :func:`iter_objects` hands each run of whole records (itself a valid
  ``Objects`` message) to the runtime messages of :mod:`fpeval.converters.waymo_protos`.

The writer likewise has a numba encoder and the runtime encoder (:func:`encode_objects`),
writing identical bytes. Mapping, kind detection and validation: :mod:`fpeval.converters.waymo_labels`
and docs/waymo.md. :func:`write_objects` writes the kept fields back (each only when it holds a
value) in the source order (``source_index``), so ``.bin -> .npz -> .bin`` reproduces the same
objects in the same order (minus TYPE_UNKNOWN objects, which are dropped on reading).
"""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

import numpy as np

from fpeval import filetype
from fpeval.atomic import temp_beside
from fpeval.converters.protobuf_wire import Truncated, varint
from fpeval.converters.waymo_labels import (
    WAYMO_CLASS_NAMES,
    Progress,
    _Columns,
    frame_columns,
    labels_to_dataset,
)
from fpeval.converters.waymo_protos import (
    OBJECTS_FIELD_NO_LABEL_ZONES,
    OBJECTS_FIELD_OBJECTS,
    TYPE_UNKNOWN,
    messages,
)
from fpeval.dataset import Dataset
from fpeval.errors import InputError

CHUNK_BYTES = 8 << 20  # how much of a .bin is read (and parsed) at a time
MAX_SHARD_BYTES = 1.5e9  # official tools parse one Objects message per file: stay below 2 GB

_WIRE_VARINT, _WIRE_I64, _WIRE_LEN, _WIRE_I32 = 0, 1, 2, 5


_Incomplete = Truncated  # the buffer ends inside a record
_varint = varint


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


#: Objects: repeated Object objects = 1; no_label_zone_objects = 2
_OBJECTS_TOP_FIELDS = (1, 2)
_OBJECTS_CHECK_RECORDS = 1000
_SNIFF_FIELDS_BYTES = 1 << 20


def _fields_parse(buf: bytes) -> bool:
    """Whether ``buf`` is exactly a sequence of well-formed protobuf fields."""
    try:
        end = 0
        for _, _, _, stop in scan_fields(buf, 0):
            end = stop
    except ValueError:
        return False
    return end == len(buf)


def looks_like_objects(path: str | Path, size: int | None = None) -> bool:
    """Sniff: a Waymo Objects .bin. Top-level length-delimited records of the Objects fields
    tile the file exactly (checked for the first 1000 records, or to the end of a smaller
    file), and the first parses as protobuf fields. Raw float32 points pass this by chance with
    negligible probability (a point .bin is only recognised by its size, a much weaker test,
    so this one runs first and wins)."""
    size = Path(path).stat().st_size if size is None else size
    with open(path, "rb") as handle:
        pos = 0
        for record in range(_OBJECTS_CHECK_RECORDS):
            if pos == size:
                return record > 0
            handle.seek(pos)
            head = handle.read(20)
            try:
                tag, p = _varint(head, 0)
                length, start = _varint(head, p)
            except (_Incomplete, ValueError):
                return False
            if tag & 7 != _WIRE_LEN or tag >> 3 not in _OBJECTS_TOP_FIELDS:
                return False
            end = pos + start + length
            if end > size:
                return False
            if record == 0 and length <= _SNIFF_FIELDS_BYTES:
                handle.seek(pos + start)
                if not _fields_parse(handle.read(length)):
                    return False
            pos = end
        return True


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
def _read_fast(handle: IO[bytes], path: str, file_index: int, cols: _Columns, chunk_bytes: int,
               progress: Progress | None, stats: ObjectsStats) -> None:
    """Stream one Objects file through the numba decoder into ``cols`` (same contract as
    :func:`iter_objects` + ``_Columns.add``)."""
    from fpeval.converters import waymo_objects_wire as wire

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
    from fpeval.converters import waymo_objects_wire as wire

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
        "frame": frame[keep].astype(np.int32), "center_x": box[:, 0], "center_y": box[:, 1], "center_z": box[:, 2],
        "length": box[:, 3], "width": box[:, 4], "height": box[:, 5], "heading": box[:, 6],
        "type": typ[keep].astype(np.int32), "score": out.score[sl][keep], "has_score": out.has_score[sl][keep],
        "overlap_nlz": out.overlap[sl][keep], "id": ids,
        "difficulty": out.difficulty[sl][keep].astype(np.int32), "has_difficulty": out.has_difficulty[sl][keep],
        "num_points": out.points[sl][keep].astype(np.int32), "has_num_points": out.has_points[sl][keep],
        "speed_x": out.speed[sl][keep, 0], "speed_y": out.speed[sl][keep, 1], "has_box": out.has_box[sl][keep],
        "file": np.full(int(keep.sum()), file_index, dtype=np.int32),
        "record": first_record + np.flatnonzero(keep).astype(np.int64),
        "item": np.full(int(keep.sum()), -1, dtype=np.int32),
    }
    cols.add_arrays(chunk)  # narrow dtypes: these rows are held until the whole file is read


def _utf8(b: bytes) -> bool:
    try:
        b.decode("utf-8")
        return True
    except UnicodeDecodeError:
        return False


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
    :mod:`fpeval.converters.waymo_objects_wire`, falling back to the protobuf runtime for any record it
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
            other = filetype.other_waymo_bin(path)
            if other is not None:
                raise InputError(str(path), f"{other}; fpeval scores 3D detection and does not read it")
            if engine == "fast":
                _read_fast(handle, str(path), file_index, cols, chunk_bytes, progress, stats)
            else:
                for record, obj in iter_objects(handle, str(path), chunk_bytes, progress, stats):
                    cols.add(file_index, record, obj)
        if stats.unknown_fields:
            raise InputError(str(path), f"not a Waymo Objects file: {stats.unknown_fields} top-level field(s) other than objects (1) "
                                        "and no_label_zone_objects (2) (a submission for another task, or another message?)",
                             field="objects")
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


def _check_exportable(ds: Dataset, path: str) -> tuple[list[str], list[int]]:
    """Raise InputError unless ``ds`` can be written as Objects; return the frame keys."""
    meta = ds.meta
    if meta.dataset != "waymo" or tuple(meta.class_names) != WAYMO_CLASS_NAMES:
        raise InputError(path, f"not a Waymo file (dataset '{meta.dataset}', class_names {list(meta.class_names)})", field="meta")
    if meta.box_frame != "ego":
        raise InputError(path, f"boxes are in the '{meta.box_frame}' frame; Waymo Objects need the vehicle (ego) frame", field="meta")
    b = ds.boxes
    if meta.kind == "pred":
        bad = ~((b["score"] >= 0) & (b["score"] <= 1))
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise InputError(path, f"prediction score {b['score'][row]} is outside [0, 1] (Waymo scores are probabilities)", field="score", row=row)
    return _frame_keys(ds, path)


def _export_order(ds: Dataset) -> np.ndarray:
    if "source_index" in ds.boxes:  # read from a .bin: the file's own object order
        return np.argsort(ds.boxes["source_index"], kind="stable")
    return np.arange(ds.num_boxes)  # frame by frame, boxes in their order


def _utf8_matrix(values: list[str] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, width) uint8 UTF-8 bytes (zero padded) and (n,) int64 byte lengths."""
    values = np.asarray(values, dtype=str)
    try:
        raw = values.astype("S")  # C speed when everything is ASCII
    except UnicodeEncodeError:
        raw = np.char.encode(values, "utf-8")
    width = raw.dtype.itemsize
    if len(raw) == 0 or width == 0:
        return np.zeros((len(raw), 1), dtype=np.uint8), np.zeros(len(raw), dtype=np.int64)
    matrix = raw.view(np.uint8).reshape(len(raw), width)
    # UTF-8 has no zero bytes inside a character, and numpy strings cannot end in NUL
    return matrix, (matrix != 0).sum(axis=1).astype(np.int64)


def _fast_export(ds: Dataset, path: str):
    """Inputs of the numba encoder: (order, sizes, encode(lo, hi) -> bytes)."""
    from fpeval.converters import waymo_objects_wire as wire

    ctx, ts = _check_exportable(ds, path)
    b = ds.boxes
    n = ds.num_boxes
    order = _export_order(ds).astype(np.int64)
    frame = ds.box_frame_index()
    box = np.ascontiguousarray(ds.boxes7(), dtype=np.float64)
    vel = np.ascontiguousarray(b["velocity"], dtype=np.float64)
    vel_given = np.isfinite(vel)
    type_ = b["label"].astype(np.int64) + 1
    id_bytes, id_len = _utf8_matrix(b["track_id"])
    difficulty = b["difficulty"].astype(np.int64)
    points = b["num_points"].astype(np.int64)
    is_pred = ds.meta.kind == "pred"
    score = b["score"].astype(np.float32) if is_pred else np.zeros(n, dtype=np.float32)
    overlap = b["overlap_nlz"].astype(bool) if "overlap_nlz" in b else np.zeros(n, dtype=bool)
    ctx_bytes, ctx_len = _utf8_matrix(ctx)
    ts = np.asarray(ts, dtype=np.int64)
    sizes = wire.record_sizes(order, frame, vel_given, type_, id_len, difficulty, points, is_pred, overlap, ctx_len, ts)

    def encode(lo: int, hi: int) -> bytes:
        out = np.empty(int(sizes[lo:hi].sum()), dtype=np.uint8)
        written = wire.encode_records(order, lo, hi, out, frame, box, vel, vel_given, type_, id_bytes, id_len,
                                      difficulty, points, is_pred, score, overlap, ctx_bytes, ctx_len, ts)
        assert written == len(out)
        return out.tobytes()

    return order, sizes, encode


def encode_objects(ds: Dataset, path: str = "") -> Iterator[bytes]:
    """The ``Object`` messages of ``ds`` serialized.

    Order: by ``source_index`` when the boxes carry it (read from a .bin: the file's order),
    else frame by frame. Each optional field is written only when it holds a value (difficulty
    != 0, num_points >= 0, velocity not NaN, track_id not '', overlap_nlz true; score for
    predictions only), as the official writers do.
    """
    m = messages("Writing Waymo .bin files")
    meta = ds.meta
    ctx, ts = _check_exportable(ds, path)
    b = ds.boxes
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
    order = _export_order(ds).tolist()
    frame_of_box = ds.box_frame_index().tolist()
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
    engine: str = "fast", source: str | None = None,
) -> list[Path]:
    """Write ``ds`` as Waymo Objects file(s); returns the files written.

    A new shard starts before a record that would take the current one past ``max_bytes``
    (each shard is one ``Objects`` message the official tools can parse). All shards are written
    to temporary files first and renamed at the end, so a failure leaves no output.
    ``progress(n)`` is called with the number of boxes written. ``engine``: 'fast' (a numba
    encoder of the same bytes) or 'protobuf' (:func:`encode_objects`, the runtime); the tests
    check both write identical files. ``source``: the name of ``ds``'s file, used in errors about
    its content (default: ``path``). Outputs get the permissions ``open()`` would give.
    """
    if engine not in ("fast", "protobuf"):
        raise ValueError(f"engine must be 'fast' or 'protobuf', got {engine!r}")
    if engine == "fast":
        return _write_fast(ds, path, max_bytes, progress, source)
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    temps: list[tuple[str, IO[bytes]]] = []

    def new_shard() -> IO[bytes]:
        fd, tmp = temp_beside(target)
        handle = os.fdopen(fd, "wb")
        temps.append((tmp, handle))
        return handle

    try:
        out = new_shard()
        size = 0
        done = 0
        for payload in encode_objects(ds, source or str(path)):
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


def _write_fast(ds: Dataset, path: str | os.PathLike[str], max_bytes: float, progress: Progress | None,
                source: str | None = None) -> list[Path]:
    order, sizes, encode = _fast_export(ds, source or str(path))
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    # shard boundaries: a new shard before a record that would take the current one past max_bytes
    starts = [0]
    ends = np.cumsum(sizes)
    i = 0
    n = len(sizes)
    while i < n:
        base = ends[i - 1] if i else 0
        j = int(np.searchsorted(ends, base + max_bytes, side="right"))  # records fitting from i
        j = max(j, i + 1)  # a record larger than max_bytes gets a shard of its own
        if j < n:
            starts.append(j)
        i = j
    bounds = list(zip(starts, [*starts[1:], n], strict=True))
    temps: list[str] = []
    try:
        for lo, hi in bounds:
            fd, tmp = temp_beside(target)
            temps.append(tmp)
            with os.fdopen(fd, "wb") as handle:
                a = lo
                while a < hi:  # about CHUNK_BYTES of records at a time
                    base = ends[a - 1] if a else 0
                    b = min(hi, max(a + 1, int(np.searchsorted(ends, base + CHUNK_BYTES, side="right"))))
                    handle.write(encode(a, b))
                    if progress is not None:
                        progress(b - a)
                    a = b
                handle.flush()
                os.fsync(handle.fileno())
        names = shard_names(target, len(temps))
        for tmp, name in zip(temps, names, strict=True):
            os.replace(tmp, name)
        return names
    except BaseException:
        for tmp in temps:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        raise


def objects_have_ids(path: str | os.PathLike[str], limit: int = 64, max_bytes: int = 1 << 20) -> bool:
    """Whether one of the first ``limit`` objects of an Objects ``.bin`` has an ``object.id``
    (a tracking submission), read from the wire without protobuf (at most ``max_bytes``)."""
    try:
        with open(path, "rb") as handle:
            buf = handle.read(max_bytes)
    except OSError:
        return False
    def payload_start(data: bytes, start: int) -> int:
        _, p = varint(data, start)  # the tag
        _, p = varint(data, p)  # the length
        return p

    seen = 0
    try:
        for field, wire, start, stop in scan_fields(buf, 0):
            if field != OBJECTS_FIELD_OBJECTS or wire != _WIRE_LEN:
                continue
            for f2, w2, s2, e2 in scan_fields(buf, payload_start(buf, start), stop):
                if f2 == 1 and w2 == _WIRE_LEN:  # Object.object (Label)
                    for f3, w3, s3, e3 in scan_fields(buf, payload_start(buf, s2), e2):
                        if f3 == 4 and w3 == _WIRE_LEN and e3 > payload_start(buf, s3):  # Label.id, non-empty
                            return True
            seen += 1
            if seen >= limit:
                break
    except (ValueError, _Incomplete):
        return False
    return False
