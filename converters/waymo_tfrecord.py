"""Waymo v1 ``.tfrecord`` segments -> fpeval ground truth, without TensorFlow.

TFRecord framing, per record: ``uint64 length`` (little endian), ``uint32 masked_crc32c(length
bytes)``, ``data``, ``uint32 masked_crc32c(data)``. Both CRCs are verified (a numba CRC32C,
slicing-by-8); a truncated or corrupt record is an :class:`~fpeval.errors.InputError` naming
the file and the record index.

Each record is a ``dataset_pb2.Frame``: a record without ``context`` (1, length-delimited),
``timestamp_micros`` (2, varint) and ``pose`` (3, length-delimited), or with one of the read
fields on another wire type, is refused naming the record (a motion-dataset ``Scenario`` has
field 1 as repeated doubles and 2 as tracks, so it fails at once). Only its top-level fields ``context`` (1),
``timestamp_micros`` (2), ``pose`` (3) and ``laser_labels`` (6) are handed to the protobuf
runtime (the reduced ``Frame`` of :mod:`fpeval.converters.waymo_protos`); camera images (4), lasers /
range images (5) and the rest are stepped over by their length, never parsed or copied.

Per frame: ``frame_id = f"{context.name}_{timestamp_micros}"``, ``ego_pose`` = ``pose`` (4x4 row
major, vehicle -> global), ``lidar_to_ego`` = the TOP laser's calibration extrinsic when present.
Boxes: ``laser_labels`` in file order, mapped as in :mod:`fpeval.converters.waymo_objects` (TYPE_UNKNOWN
dropped and counted). Ground truth only.
"""

from __future__ import annotations

import dataclasses
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from fpeval.converters.waymo_labels import Progress, _Columns, frame_columns, labels_to_dataset
from fpeval.converters.waymo_objects import scan_fields
from fpeval.converters.waymo_protos import (
    FRAME_FIELD_NAMES,
    FRAME_FIELD_WIRE,
    FRAME_FIELDS_READ,
    FRAME_FIELDS_REQUIRED,
    LASER_NAME_TOP,
    messages,
)
from fpeval.dataset import Dataset
from fpeval.errors import InputError
from fpeval.protocol_data import WAYMO_CONTEXT_STATS as CONTEXT_STATS

_CRC32C_POLY = 0x82F63B78  # Castagnoli, reflected
_MASK_DELTA = 0xA282EAD8


def _crc32c_tables() -> np.ndarray:
    """(8, 256) uint32 slicing-by-8 tables for CRC32C."""
    t = np.zeros((8, 256), dtype=np.uint32)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ _CRC32C_POLY if c & 1 else c >> 1
        t[0, i] = c
    for k in range(1, 8):
        for i in range(256):
            prev = int(t[k - 1, i])
            t[k, i] = (prev >> 8) ^ int(t[0, prev & 0xFF])
    return t


_TABLES = _crc32c_tables()


@njit(cache=True)
def _crc32c_kernel(data: np.ndarray, tables: np.ndarray) -> np.uint32:
    """CRC32C of ``data`` ((n,) uint8) with slicing-by-8 ``tables`` ((8, 256) uint32)."""
    crc = np.uint32(0xFFFFFFFF)
    n = data.shape[0]
    i = 0
    while i + 8 <= n:
        lo = crc ^ (np.uint32(data[i]) | (np.uint32(data[i + 1]) << 8) | (np.uint32(data[i + 2]) << 16) | (np.uint32(data[i + 3]) << 24))
        crc = (tables[7, lo & 0xFF] ^ tables[6, (lo >> 8) & 0xFF] ^ tables[5, (lo >> 16) & 0xFF] ^ tables[4, lo >> 24]
               ^ tables[3, data[i + 4]] ^ tables[2, data[i + 5]] ^ tables[1, data[i + 6]] ^ tables[0, data[i + 7]])
        i += 8
    while i < n:
        crc = tables[0, (crc ^ data[i]) & 0xFF] ^ (crc >> 8)
        i += 1
    return crc ^ np.uint32(0xFFFFFFFF)


def crc32c(data: bytes | bytearray | memoryview) -> int:
    """CRC32C (Castagnoli) of ``data``."""
    return int(_crc32c_kernel(np.frombuffer(data, dtype=np.uint8), _TABLES))


def masked_crc32c(data: bytes | bytearray | memoryview) -> int:
    """TFRecord's masked CRC: rotate right by 15, add a constant (mod 2**32)."""
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def tfrecord_frame(data: bytes) -> bytes:
    """A TFRecord record around ``data`` (used by tests and by anyone writing segments)."""
    header = struct.pack("<Q", len(data))
    return header + struct.pack("<I", masked_crc32c(header)) + data + struct.pack("<I", masked_crc32c(data))


def iter_records(path: str | os.PathLike[str], verify_crc: bool = True, progress: Progress | None = None) -> Iterator[tuple[int, bytes]]:
    """Yield ``(record index, data)`` of a TFRecord file; InputError on truncation / bad CRC."""
    name = str(path)
    try:
        handle = open(path, "rb")
    except FileNotFoundError:
        raise InputError(name, "no such file") from None
    with handle:
        size = os.fstat(handle.fileno()).st_size
        index = 0
        offset = 0
        while True:
            header = handle.read(12)
            if not header:
                return
            if len(header) < 12:
                raise InputError(name, f"truncated: the record header at byte {offset} has {len(header)} of 12 bytes", field="record", row=index)
            length_bytes, length_crc = header[:8], struct.unpack("<I", header[8:])[0]
            if verify_crc and masked_crc32c(length_bytes) != length_crc:
                raise InputError(name, f"corrupt: length CRC mismatch at byte {offset} (not a TFRecord file, or damaged)", field="record", row=index)
            length = struct.unpack("<Q", length_bytes)[0]
            if offset + 12 + length + 4 > size:
                raise InputError(name, f"truncated: the record at byte {offset} needs {length + 16} bytes but the file ends {size - offset} byte(s) later", field="record", row=index)
            data = handle.read(length)
            footer = handle.read(4)
            if len(data) < length or len(footer) < 4:
                raise InputError(name, f"truncated at byte {offset}", field="record", row=index)
            if verify_crc and masked_crc32c(data) != struct.unpack("<I", footer)[0]:
                raise InputError(name, f"corrupt: data CRC mismatch in the record at byte {offset}", field="record", row=index)
            yield index, data
            index += 1
            offset += 16 + length
            if progress is not None:
                progress(16 + length)


def reduced_frame_bytes(data: bytes, path: str, index: int) -> bytes:
    """The bytes of the Frame fields fpeval reads (context, timestamp, pose, laser_labels).

    Every other top-level field (images, lasers, ...) is stepped over by its length.
    """
    view = memoryview(data)
    parts = []
    end = 0
    seen: set[int] = set()
    try:
        for field, wire, start, stop in scan_fields(view, 0):
            end = stop
            if field in FRAME_FIELDS_READ:
                if wire != FRAME_FIELD_WIRE[field]:
                    raise InputError(path, f"not a Waymo Frame: field {field} ({FRAME_FIELD_NAMES[field]}) has wire type {wire}, "
                                           f"a Frame's has {FRAME_FIELD_WIRE[field]} (a Scenario or another message?)",
                                     field="record", row=index)
                seen.add(field)
                parts.append(view[start:stop])
    except ValueError as exc:
        raise InputError(path, f"not a Waymo Frame: {exc}", field="record", row=index) from None
    if end != len(data):
        raise InputError(path, f"not a Waymo Frame: a field runs past the end of the record (byte {end} of {len(data)})", field="record", row=index)
    missing = [FRAME_FIELD_NAMES[f] for f in FRAME_FIELDS_REQUIRED if f not in seen]
    if missing:
        raise InputError(path, f"not a Waymo Frame: no {', '.join(missing)} field (a Scenario or another message?)",
                         field="record", row=index)
    return b"".join(parts)


def expand_sources(paths: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Files as given; folders replaced by their ``*.tfrecord*`` files, sorted by name."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.is_file() and ".tfrecord" in q.name)
            if not found:
                raise InputError(str(p), "folder holds no .tfrecord files")
            out.extend(found)
        else:
            out.append(p)
    return out


def read_tfrecords(
    paths: Iterable[str | os.PathLike[str]],
    progress: Progress | None = None,
    warnings: list[str] | None = None,
    verify_crc: bool = True,
) -> Dataset:
    """Read v1 segments (files or folders of them) into one ground-truth Dataset.

    ``progress(n)``: bytes consumed. ``warnings``: dropped TYPE_UNKNOWN labels are reported
    there. Raises InputError (file, record or field, row) on any bad input.

    Each segment is read on its own (:func:`scan_segment`, what an engine runs one task per
    segment) and the scans are joined by :func:`join_segments`, so the serial and the
    distributed reads give the same dataset.
    """
    files = expand_sources(paths)
    if not files:
        raise InputError(None, "no input files given")
    names = [str(f) for f in files]
    scans = []
    for file_index in range(len(files)):
        scans.append(scan_segment(names, file_index, verify_crc, progress))
        if scans[-1].error is not None:
            break  # nothing after the first bad record is read, as a single pass would stop
    return join_segments(names, scans, warnings)


@dataclass
class SegmentScan:
    """One segment read on its own: per good record its frame key ``(context.name,
    timestamp_micros)``, record index and byte offset, pose (4, 4) and TOP laser extrinsic
    (4, 4); its label rows (``_Columns`` arrays, ``frame`` counted within the segment, None
    when it has none); TYPE_UNKNOWN labels dropped; and, if a record was bad, ``error``
    (``InputError`` arguments: path, problem, field, row) with the bad record's key when it was
    decoded that far (a duplicate of an earlier segment is reported before the record's own
    problem, as a single pass does)."""

    keys: list[tuple[str, int]]
    records: list[int]
    offsets: list[int]
    poses: list[np.ndarray]
    lidar_to_ego: list[np.ndarray]
    rows: dict[str, np.ndarray] | None
    stats: list[tuple[str, str, str]] = dataclasses.field(default_factory=list)  # context.stats (time_of_day, location, weather)
    dropped_unknown: int = 0
    error: tuple | None = None
    error_key: tuple[str, int] | None = None
    error_record: int = -1


def scan_segment(files: list[str], file_index: int, verify_crc: bool = True, progress: Progress | None = None) -> SegmentScan:
    """Read segment ``files[file_index]`` (``files``: every segment of the run, for messages and
    the rows' ``file`` column). Bad input is returned in ``SegmentScan.error``, not raised."""
    m = messages("Reading Waymo .tfrecord segments")
    name = files[file_index]
    path = Path(name)
    cols = _Columns(files, lambda item: f"laser_labels[{item}]")
    scan = SegmentScan([], [], [], [], [], None)
    seen: dict[tuple[str, int], int] = {}
    eye = np.eye(4)
    key = None
    index = -1
    try:
        next_offset = 0
        for index, data in iter_records(path, verify_crc, progress):
            key = None
            record_offset, next_offset = next_offset, next_offset + 16 + len(data)
            try:
                frame = m.Frame.FromString(reduced_frame_bytes(data, name, index))
            except m.DecodeError as exc:
                raise InputError(name, f"not a valid Waymo Frame ({exc})", field="record", row=index) from None
            key = (frame.context.name, frame.timestamp_micros)
            if key in seen:
                r0 = seen[key]
                key = None  # a duplicate within the segment: its own error
                raise InputError(name, f"frame {frame.context.name}_{frame.timestamp_micros} appears twice (first in {name} record {r0})",
                                 field="record", row=index)
            seen[key] = index
            row = cols.frame(*key, file_index, index, "context.name")
            if not frame.context.name:
                raise InputError(name, "not a Waymo Frame: empty context.name", field="record", row=index)
            values = list(frame.pose.transform)
            if len(values) != 16:
                raise InputError(name, f"pose.transform has {len(values)} values, expected 16", field="pose", row=index)
            pose = np.array(values, dtype=np.float64).reshape(4, 4)
            if not np.isfinite(pose).all():
                raise InputError(name, "pose.transform is not finite", field="pose", row=index)
            calib = eye
            for laser in frame.context.laser_calibrations:
                ext = list(laser.extrinsic.transform)
                if laser.name == LASER_NAME_TOP and len(ext) == 16:
                    calib = np.array(ext, dtype=np.float64).reshape(4, 4)
            for item, lab in enumerate(frame.laser_labels):
                cols.add_label(row, lab, 1.0, False, False, file_index, index, item)
            scan.keys.append(key)
            scan.records.append(index)
            scan.offsets.append(record_offset)
            scan.poses.append(pose)
            scan.lidar_to_ego.append(calib)
            st = frame.context.stats
            scan.stats.append((st.time_of_day, st.location, st.weather))
    except InputError as exc:
        scan.error = (exc.path, exc.problem, exc.field, exc.row)
        scan.error_key = key if key is not None and key not in scan.keys else None
        scan.error_record = index
        return scan  # the join raises the error: no rows needed
    scan.rows = cols.arrays()
    scan.dropped_unknown = cols.dropped_unknown
    return scan


def join_segments(files: list[str], scans: list[SegmentScan], warnings: list[str] | None = None) -> Dataset:
    """The ground-truth Dataset of segments ``files`` from their scans (in file order); raises
    the first bad input in file and record order (a frame seen in two segments included)."""
    seen: dict[tuple[str, int], tuple[int, int]] = {}
    parts: list[dict[str, np.ndarray]] = []
    contexts: list[str] = []
    timestamps: list[int] = []
    poses: list[np.ndarray] = []
    lidar_to_ego: list[np.ndarray] = []
    record_files: list[str] = []
    record_offsets: list[int] = []
    stats: list[tuple[str, str, str]] = []
    dropped = 0
    for file_index, scan in enumerate(scans):
        name = files[file_index]
        checks = list(zip(scan.keys, scan.records, strict=True))
        if scan.error_key is not None:
            checks.append((scan.error_key, scan.error_record))
        for key, record in checks:
            if key in seen:
                f0, r0 = seen[key]
                raise InputError(name, f"frame {key[0]}_{key[1]} appears twice (first in {files[f0]} record {r0})", field="record", row=record)
            seen[key] = (file_index, record)
        if scan.error is not None:
            raise InputError(*scan.error)
        if scan.rows is not None:
            rows = dict(scan.rows)
            rows["frame"] = rows["frame"] + len(contexts)
            parts.append(rows)
        for context, timestamp in scan.keys:
            contexts.append(context)
            timestamps.append(timestamp)
        poses.extend(scan.poses)
        lidar_to_ego.extend(scan.lidar_to_ego)
        record_files.extend([Path(name).name] * len(scan.keys))
        record_offsets.extend(scan.offsets)
        stats.extend(scan.stats)
        dropped += scan.dropped_unknown
    if not contexts:
        raise InputError(files[0], "no frames in the input (empty .tfrecord)", field="record")
    arr = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else None

    def where(i: int, label_field: str) -> tuple[str, str, int]:
        return str(files[int(arr["file"][i])]), f"laser_labels[{int(arr['item'][i])}].{label_field}", int(arr["record"][i])

    frames = frame_columns(contexts, timestamps)
    frames["ego_pose"] = np.stack(poses)
    frames["lidar_to_ego"] = np.stack(lidar_to_ego)
    frames["source_file"] = np.array(record_files)  # where each frame's record is: points are read from there
    frames["record_offset"] = np.array(record_offsets, dtype=np.int64)
    for i, name in enumerate(CONTEXT_STATS):  # the frame's context.stats ('' when unset)
        frames[name] = np.array([s[i] for s in stats], dtype=str)
    return labels_to_dataset(
        arr, frames, "gt", where, source=", ".join(files), source_format="waymo_v1_tfrecord",
        dropped_unknown=dropped, warnings=warnings,
    )


def is_tfrecord(path: str | os.PathLike[str]) -> bool:
    """Sniff: the first 12 bytes are a TFRecord header with a valid length CRC."""
    try:
        with open(path, "rb") as handle:
            header = handle.read(12)
    except OSError:
        return False
    return len(header) == 12 and masked_crc32c(header[:8]) == struct.unpack("<I", header[8:])[0]
