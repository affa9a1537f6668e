"""Fast path for Objects ``.bin`` files: a numba decoder of the ``Object`` fields fpeval keeps.

Why it exists: through the protobuf runtime, reading costs about 15 us per object in Python
(message parse plus ~20 attribute reads), i.e. 12 s for 800 k predictions (4,000 frames x 200)
and two minutes for a validation-size file; this kernel decodes the same fields at well under
1 us per object. It implements protobuf's wire rules for exactly these messages (field numbers
from :mod:`fpeval.converters.waymo_protos`): last value wins for repeated scalars, repeated embedded
messages merge, fields with an unexpected wire type or number are skipped as unknown, varints
are truncated to 32 bits for int32 fields. Anything it cannot decode (malformed varints, groups,
lengths past the record) is handed back to the caller, which re-parses that one record with the
protobuf runtime (:func:`fpeval.converters.waymo_objects.read_objects`), so the runtime stays the
arbiter; the tests check both paths give identical datasets, also on corrupted files.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Object (metrics.proto)
_O_OBJECT, _O_SCORE, _O_NLZ, _O_CONTEXT, _O_TIMESTAMP = 1, 2, 3, 4, 5
# Label (label.proto)
_L_BOX, _L_METADATA, _L_TYPE, _L_ID, _L_DIFFICULTY, _L_POINTS = 1, 2, 3, 4, 5, 7
# Label.Box: center_x 1, center_y 2, center_z 3, width 4, length 5, height 6, heading 7
# -> column in fpeval's [x, y, z, length, width, height, heading] order
_BOX_COLUMN = np.array([-1, 0, 1, 2, 4, 3, 5, 6], dtype=np.int64)
# Label.Metadata: speed_x 1, speed_y 2

OK, ERR_MALFORMED, ERR_OUTER = 0, 1, 2
_MAX_TAG = np.uint64(0xFFFFFFFF)  # tags are uint32 varints (field numbers < 2**29)


@njit(cache=True)
def _varint(buf, pos, end):
    """(value as uint64, next pos); next pos -1 if malformed or past ``end``."""
    if pos < end and buf[pos] < 0x80:  # one-byte varints: most tags and lengths
        return np.uint64(buf[pos]), pos + 1
    result = np.uint64(0)
    shift = 0
    while True:
        if pos >= end or shift >= 64:
            return np.uint64(0), -1
        b = buf[pos]
        pos += 1
        result |= np.uint64(b & 0x7F) << np.uint64(shift)
        if b < 0x80:
            return result, pos
        shift += 7


@njit(cache=True)
def _skip(buf, pos, end, wire):
    """Position after a field's value of wire type ``wire``; -1 if malformed."""
    if wire == 0:
        _, pos = _varint(buf, pos, end)
        return pos
    if wire == 1:
        return pos + 8 if pos + 8 <= end else -1
    if wire == 5:
        return pos + 4 if pos + 4 <= end else -1
    if wire == 2:
        n, p = _varint(buf, pos, end)
        if p < 0 or n > np.uint64(end - p):
            return -1
        return p + np.int64(n)
    return -1  # groups (3, 4) and invalid types: leave them to the runtime


@njit(cache=True)
def _f64(buf, pos, scratch):
    """The little-endian double at buf[pos:pos+8]. ``scratch`` = (bytes (8,) uint8, their
    float64 view (1,), bytes (4,) uint8, their float32 view (1,)): no allocation per value."""
    b8, f8 = scratch[0], scratch[1]
    for k in range(8):
        b8[k] = buf[pos + k]
    return f8[0]


@njit(cache=True)
def _f32(buf, pos, scratch):
    b4, f4 = scratch[2], scratch[3]
    for k in range(4):
        b4[k] = buf[pos + k]
    return f4[0]


@njit(cache=True)
def _int32(v):
    """Low 32 bits of a varint as a signed int32 (protobuf's int32 truncation)."""
    low = np.int64(v & np.uint64(0xFFFFFFFF))
    return low - (np.int64(1) << 32) if low >= (np.int64(1) << 31) else low


@njit(cache=True)
def _parse_box(buf, pos, end, row, box, scratch):
    while pos < end:
        tag, pos = _varint(buf, pos, end)
        if pos < 0 or tag > _MAX_TAG:
            return False
        field = np.int64(tag >> np.uint64(3))
        wire = np.int64(tag & np.uint64(7))
        if wire == 1 and 1 <= field <= 7:
            if pos + 8 > end:
                return False
            box[row, _BOX_COLUMN[field]] = _f64(buf, pos, scratch)
            pos += 8
        else:
            if field == 0:
                return False
            pos = _skip(buf, pos, end, wire)
            if pos < 0:
                return False
    return True


@njit(cache=True)
def _parse_metadata(buf, pos, end, row, speed, scratch):
    while pos < end:
        tag, pos = _varint(buf, pos, end)
        if pos < 0 or tag > _MAX_TAG:
            return False
        field = np.int64(tag >> np.uint64(3))
        wire = np.int64(tag & np.uint64(7))
        if wire == 1 and (field == 1 or field == 2):
            if pos + 8 > end:
                return False
            speed[row, field - 1] = _f64(buf, pos, scratch)
            pos += 8
        else:
            if field == 0:
                return False
            pos = _skip(buf, pos, end, wire)
            if pos < 0:
                return False
    return True


@njit(cache=True)
def _parse_label(buf, pos, end, row, box, has_box, speed, type_, str_off, str_len, difficulty, has_difficulty, points, has_points, scratch):
    while pos < end:
        tag, pos = _varint(buf, pos, end)
        if pos < 0 or tag > _MAX_TAG:
            return False
        field = np.int64(tag >> np.uint64(3))
        wire = np.int64(tag & np.uint64(7))
        if field == 0:
            return False
        if wire == 2 and (field == _L_BOX or field == _L_METADATA or field == _L_ID):
            n, p = _varint(buf, pos, end)
            if p < 0 or n > np.uint64(end - p):
                return False
            stop = p + np.int64(n)
            if field == _L_BOX:
                has_box[row] = True
                if not _parse_box(buf, p, stop, row, box, scratch):
                    return False
            elif field == _L_METADATA:
                if not _parse_metadata(buf, p, stop, row, speed, scratch):
                    return False
            else:
                str_off[row, 0] = p
                str_len[row, 0] = stop - p
            pos = stop
        elif wire == 0 and (field == _L_TYPE or field == _L_DIFFICULTY or field == _L_POINTS):
            v, pos = _varint(buf, pos, end)
            if pos < 0:
                return False
            if field == _L_TYPE:
                type_[row] = _int32(v)
            elif field == _L_DIFFICULTY:
                difficulty[row] = _int32(v)
                has_difficulty[row] = True
            else:
                points[row] = _int32(v)
                has_points[row] = True
        else:
            pos = _skip(buf, pos, end, wire)
            if pos < 0:
                return False
    return True


@njit(cache=True)
def decode_objects(buf, pos, cap, box, has_box, speed, type_, score, has_score, overlap, str_off, str_len,
                   timestamp, difficulty, has_difficulty, points, has_points, rec_start):
    """Decode up to ``cap`` top-level Object records of ``buf`` (uint8) from ``pos``.

    Output rows are reset here. ``str_off`` / ``str_len`` (cap, 2): byte ranges of
    ``object.id`` (column 0) and ``context_name`` (column 1). Returns ``(rows, next pos,
    status, no_label_zones, unknown_fields)``; status ERR_MALFORMED means record ``rows`` (at
    ``rec_start[rows]``) could not be decoded and nothing after it was read; ERR_OUTER that a
    top-level tag is invalid at ``next pos``. Stops before an incomplete trailing record.
    """
    n = len(buf)
    b8 = np.zeros(8, dtype=np.uint8)
    b4 = np.zeros(4, dtype=np.uint8)
    scratch = (b8, b8.view(np.float64), b4, b4.view(np.float32))
    rows = np.int64(0)  # not a literal 0: numba would also compile the _parse_* callees for Literal[int](0)
    nlz = 0
    unknown = 0
    while pos < n and rows < cap:
        start = pos
        tag, p = _varint(buf, pos, n)
        if p < 0:
            if n - pos >= 10:
                return rows, start, ERR_OUTER, nlz, unknown
            return rows, start, OK, nlz, unknown  # header cut by the buffer end
        field = np.int64(tag >> np.uint64(3))
        wire = np.int64(tag & np.uint64(7))
        if field == 0 or tag > _MAX_TAG or wire in (3, 4, 6, 7):
            return rows, start, ERR_OUTER, nlz, unknown
        if wire == 2:
            length, q = _varint(buf, p, n)
            if q < 0:
                if n - p >= 10:
                    return rows, start, ERR_OUTER, nlz, unknown
                return rows, start, OK, nlz, unknown
            if length > np.uint64(n - q):
                return rows, start, OK, nlz, unknown  # incomplete record
            stop = q + np.int64(length)
        else:
            stop = _skip(buf, p, n, wire)
            if stop < 0:
                return rows, start, OK, nlz, unknown
        if field != 1 or wire != 2:
            if field == 2:
                nlz += 1
            elif field == 1:
                return rows, start, ERR_OUTER, nlz, unknown
            else:
                unknown += 1
            pos = stop
            continue
        # one Object in buf[q:stop]
        r = rows
        rec_start[r] = start
        for k in range(7):
            box[r, k] = 0.0
        has_box[r] = False
        speed[r, 0] = np.nan
        speed[r, 1] = np.nan
        type_[r] = 0
        score[r] = 1.0
        has_score[r] = False
        overlap[r] = False
        str_off[r, 0] = 0
        str_len[r, 0] = 0
        str_off[r, 1] = 0
        str_len[r, 1] = 0
        timestamp[r] = 0
        difficulty[r] = 0
        has_difficulty[r] = False
        points[r] = 0
        has_points[r] = False
        p = q
        good = True
        while p < stop:
            t, p = _varint(buf, p, stop)
            if p < 0 or t > _MAX_TAG:
                good = False
                break
            f = np.int64(t >> np.uint64(3))
            w = np.int64(t & np.uint64(7))
            if f == 0:
                good = False
                break
            if w == 2 and (f == _O_OBJECT or f == _O_CONTEXT):
                m, s = _varint(buf, p, stop)
                if s < 0 or m > np.uint64(stop - s):
                    good = False
                    break
                e = s + np.int64(m)
                if f == _O_OBJECT:
                    if not _parse_label(buf, s, e, r, box, has_box, speed, type_, str_off, str_len, difficulty, has_difficulty, points, has_points, scratch):
                        good = False
                        break
                else:
                    str_off[r, 1] = s
                    str_len[r, 1] = e - s
                p = e
            elif w == 5 and f == _O_SCORE:
                if p + 4 > stop:
                    good = False
                    break
                score[r] = _f32(buf, p, scratch)
                has_score[r] = True
                p += 4
            elif w == 0 and (f == _O_NLZ or f == _O_TIMESTAMP):
                v, p = _varint(buf, p, stop)
                if p < 0:
                    good = False
                    break
                if f == _O_NLZ:
                    overlap[r] = v != 0
                else:
                    timestamp[r] = np.int64(v)
            else:
                p = _skip(buf, p, stop, w)
                if p < 0:
                    good = False
                    break
        if not good:
            return rows, start, ERR_MALFORMED, nlz, unknown
        rows += 1
        pos = stop
    return rows, pos, OK, nlz, unknown


@njit(cache=True)
def key_changes(buf, str_off, str_len, timestamp, rows, prev_off, prev_len, prev_ts):
    """(rows,) bool: record i's (context_name, timestamp) differs from record i-1's (the
    previous call's last record for i = 0, given by ``prev_*``; prev_len -1 = none)."""
    out = np.zeros(rows, dtype=np.bool_)
    po, pl, pt = prev_off, prev_len, prev_ts
    for i in range(rows):
        o, length, t = str_off[i, 1], str_len[i, 1], timestamp[i]
        changed = pl < 0 or t != pt or length != pl
        if not changed:
            for k in range(length):
                if buf[o + k] != buf[po + k]:
                    changed = True
                    break
        out[i] = changed
        po, pl, pt = o, length, t
    return out


@njit(cache=True)
def gather_strings(buf, off, length, width):
    """(rows, width) uint8: the byte strings buf[off:off+length], zero padded."""
    out = np.zeros((len(off), max(width, 1)), dtype=np.uint8)
    for i in range(len(off)):
        for k in range(length[i]):
            out[i, k] = buf[off[i] + k]
    return out


class Buffers:
    """Preallocated kernel outputs for ``cap`` records."""

    def __init__(self, cap: int) -> None:
        self.cap = cap
        self.box = np.zeros((cap, 7))
        self.has_box = np.zeros(cap, dtype=bool)
        self.speed = np.zeros((cap, 2))
        self.type = np.zeros(cap, dtype=np.int64)
        self.score = np.zeros(cap, dtype=np.float32)
        self.has_score = np.zeros(cap, dtype=bool)
        self.overlap = np.zeros(cap, dtype=bool)
        self.str_off = np.zeros((cap, 2), dtype=np.int64)
        self.str_len = np.zeros((cap, 2), dtype=np.int64)
        self.timestamp = np.zeros(cap, dtype=np.int64)
        self.difficulty = np.zeros(cap, dtype=np.int64)
        self.has_difficulty = np.zeros(cap, dtype=bool)
        self.points = np.zeros(cap, dtype=np.int64)
        self.has_points = np.zeros(cap, dtype=bool)
        self.rec_start = np.zeros(cap, dtype=np.int64)

    def decode(self, buf: np.ndarray, pos: int) -> tuple[int, int, int, int, int]:
        return decode_objects(
            buf, pos, self.cap, self.box, self.has_box, self.speed, self.type, self.score, self.has_score,
            self.overlap, self.str_off, self.str_len, self.timestamp, self.difficulty, self.has_difficulty,
            self.points, self.has_points, self.rec_start,
        )


# ---- encoding (the export fast path) ---------------------------------------------------------
# Serialization order is field-number order, as the protobuf runtimes write it; each optional
# field only when present (the rules of converters.waymo_objects.encode_objects).


@njit(cache=True)
def _varint_size(v):
    n = 1
    while v >= np.uint64(0x80):
        v >>= np.uint64(7)
        n += 1
    return n


@njit(cache=True)
def _put_varint(out, pos, v):
    while v >= np.uint64(0x80):
        out[pos] = np.uint8((v & np.uint64(0x7F)) | np.uint64(0x80))
        v >>= np.uint64(7)
        pos += 1
    out[pos] = np.uint8(v)
    return pos + 1


@njit(cache=True)
def _put_f64(out, pos, x, scratch):
    f8, b8 = scratch[1], scratch[0]
    f8[0] = x
    for k in range(8):
        out[pos + k] = b8[k]
    return pos + 8


@njit(cache=True)
def _label_size(i, vel_given, type_, id_len, difficulty, points):
    n = 2 + 63  # box: tag, length 63, seven doubles
    md = 9 * (np.int64(vel_given[i, 0]) + np.int64(vel_given[i, 1]))
    if md:
        n += 2 + md
    n += 1 + _varint_size(np.uint64(type_[i]))
    if id_len[i]:
        n += 1 + _varint_size(np.uint64(id_len[i])) + id_len[i]
    if difficulty[i] != 0:
        n += 1 + _varint_size(np.uint64(difficulty[i]))
    if points[i] >= 0:
        n += 1 + _varint_size(np.uint64(points[i]))
    return n


@njit(cache=True)
def _object_size(i, frame, vel_given, type_, id_len, difficulty, points, is_pred, overlap, ctx_len, ts):
    lab = _label_size(i, vel_given, type_, id_len, difficulty, points)
    n = 1 + _varint_size(np.uint64(lab)) + lab
    if is_pred:
        n += 5
    if overlap[i]:
        n += 2
    f = frame[i]
    n += 1 + _varint_size(np.uint64(ctx_len[f])) + ctx_len[f]
    n += 1 + _varint_size(np.uint64(ts[f]))  # int64 -> two's complement uint64 (10 bytes if < 0)
    return n


@njit(cache=True)
def record_sizes(order, frame, vel_given, type_, id_len, difficulty, points, is_pred, overlap, ctx_len, ts):
    """(len(order),) int64: bytes of each outer record (tag + length + Object), in ``order``."""
    out = np.empty(len(order), dtype=np.int64)
    for j in range(len(order)):
        i = order[j]
        n = _object_size(i, frame, vel_given, type_, id_len, difficulty, points, is_pred, overlap, ctx_len, ts)
        out[j] = 1 + _varint_size(np.uint64(n)) + n
    return out


@njit(cache=True)
def encode_records(order, lo, hi, out, frame, box, vel, vel_given, type_, id_bytes, id_len, difficulty, points,
                   is_pred, score, overlap, ctx_bytes, ctx_len, ts):
    """Serialize records ``order[lo:hi]`` into ``out`` (uint8, large enough); return bytes written.

    ``box``: (N, 7) [x, y, z, length, width, height, heading]; ``score``: (N,) float32.
    """
    b8 = np.zeros(8, dtype=np.uint8)
    b4 = np.zeros(4, dtype=np.uint8)
    scratch = (b8, b8.view(np.float64), b4, b4.view(np.float32))
    pos = 0
    for j in range(lo, hi):
        i = order[j]
        f = frame[i]
        n = _object_size(i, frame, vel_given, type_, id_len, difficulty, points, is_pred, overlap, ctx_len, ts)
        out[pos] = 0x0A  # Objects.objects = 1
        pos = _put_varint(out, pos + 1, np.uint64(n))
        lab = _label_size(i, vel_given, type_, id_len, difficulty, points)
        out[pos] = 0x0A  # Object.object = 1
        pos = _put_varint(out, pos + 1, np.uint64(lab))
        out[pos] = 0x0A  # Label.box = 1
        out[pos + 1] = 63
        pos += 2
        # Box fields by number: center_x 1, center_y 2, center_z 3, width 4, length 5, height 6, heading 7
        for number, col in ((1, 0), (2, 1), (3, 2), (4, 4), (5, 3), (6, 5), (7, 6)):
            out[pos] = np.uint8(number << 3 | 1)
            pos = _put_f64(out, pos + 1, box[i, col], scratch)
        md = 9 * (np.int64(vel_given[i, 0]) + np.int64(vel_given[i, 1]))
        if md:
            out[pos] = 0x12  # Label.metadata = 2
            out[pos + 1] = np.uint8(md)
            pos += 2
            if vel_given[i, 0]:
                out[pos] = 0x09  # speed_x = 1
                pos = _put_f64(out, pos + 1, vel[i, 0], scratch)
            if vel_given[i, 1]:
                out[pos] = 0x11  # speed_y = 2
                pos = _put_f64(out, pos + 1, vel[i, 1], scratch)
        out[pos] = 0x18  # Label.type = 3
        pos = _put_varint(out, pos + 1, np.uint64(type_[i]))
        if id_len[i]:
            out[pos] = 0x22  # Label.id = 4
            pos = _put_varint(out, pos + 1, np.uint64(id_len[i]))
            for k in range(id_len[i]):
                out[pos + k] = id_bytes[i, k]
            pos += id_len[i]
        if difficulty[i] != 0:
            out[pos] = 0x28  # detection_difficulty_level = 5
            pos = _put_varint(out, pos + 1, np.uint64(difficulty[i]))
        if points[i] >= 0:
            out[pos] = 0x38  # num_lidar_points_in_box = 7
            pos = _put_varint(out, pos + 1, np.uint64(points[i]))
        if is_pred:
            out[pos] = 0x15  # Object.score = 2 (fixed32)
            scratch[3][0] = score[i]
            for k in range(4):
                out[pos + 1 + k] = scratch[2][k]
            pos += 5
        if overlap[i]:
            out[pos] = 0x18  # overlap_with_nlz = 3
            out[pos + 1] = 1
            pos += 2
        out[pos] = 0x22  # context_name = 4
        pos = _put_varint(out, pos + 1, np.uint64(ctx_len[f]))
        for k in range(ctx_len[f]):
            out[pos + k] = ctx_bytes[f, k]
        pos += ctx_len[f]
        out[pos] = 0x28  # frame_timestamp_micros = 5
        pos = _put_varint(out, pos + 1, np.uint64(ts[f]))
    return pos
