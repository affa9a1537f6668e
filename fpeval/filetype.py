"""What a file is, from its first bytes: the reader-level checks behind one-line errors.

Readers call :func:`read_head` / :func:`open_npz` before parsing so that a wrong file type is
reported as such (``FILE: a .npy array, not an fpeval .npz``) instead of surfacing as a library
exception from deep inside the parser. A leaf: numpy only.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from fpeval.errors import InputError

NPY_MAGIC = b"\x93NUMPY"
ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")  # a member first / an empty archive

#: content class -> how it is named in messages
DESCRIPTIONS = {
    "empty": "an empty file",
    "npy": "a .npy array",
    "zip": "a zip archive",
    "pickle": "a pickle (a legacy torch checkpoint?)",
    "json": "JSON text",
    "text": "text",
    "binary": "binary data",
}


def read_head(path: str | os.PathLike[str], n: int = 64, what: str = "file") -> bytes:
    """The first ``n`` bytes of a file; InputError when it is missing or a folder."""
    p = Path(path)
    try:
        with open(p, "rb") as handle:
            return handle.read(n)
    except FileNotFoundError:
        raise InputError(str(p), "no such file") from None
    except IsADirectoryError:
        raise InputError(str(p), f"is a folder (expected: {what})") from None
    except PermissionError:
        raise InputError(str(p), "permission denied") from None


def guess(head: bytes) -> str:
    """A key of :data:`DESCRIPTIONS` for a file starting with ``head``."""
    if not head:
        return "empty"
    if head.startswith(NPY_MAGIC):
        return "npy"
    if head[:4] in ZIP_MAGICS:
        return "zip"
    if head[:1] == b"\x80" and len(head) > 1 and 2 <= head[1] <= 5:
        return "pickle"
    stripped = head.lstrip()
    if stripped[:1] in (b"{", b"["):
        return "json"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        # a multi-byte character cut at the end of the head is still text
        try:
            text = head[:-3].decode("utf-8")
        except UnicodeDecodeError:
            return "binary"
    if all(c.isprintable() or c in "\t\r\n" for c in text):
        return "text"
    return "binary"


def open_npz(path: str | os.PathLike[str], what: str = "fpeval .npz") -> np.lib.npyio.NpzFile:
    """``np.load(path)`` of a zip of .npy members, with a precise InputError for anything else.

    ``what`` names the expected file in messages (``fpeval .npz``, ``model.npz``...).
    """
    p = str(path)
    kind = guess(read_head(p, what=what))
    if kind == "npy":
        raise InputError(p, f"a .npy array, not an {what} (an npz archive of named arrays)")
    if kind != "zip":
        raise InputError(p, f"not an npz archive ({DESCRIPTIONS[kind]}; expected an {what})")
    try:
        return np.load(p, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise InputError(p, f"not a readable npz archive ({type(exc).__name__}: {exc})") from None


# ---- files of other tasks that share a container with a format fpeval reads -------------------------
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


def _record_fields(record: bytes) -> set[tuple[int, int]]:
    """``{(field, wire type)}`` of a protobuf message (as far as it parses)."""
    out: set[tuple[int, int]] = set()
    pos = 0
    while pos < len(record):
        got = _varint(record, pos)
        if got is None:
            break
        tag, pos = got
        field, wire = tag >> 3, tag & 7
        out.add((field, wire))
        if wire == 0:
            got = _varint(record, pos)
            if got is None:
                break
            pos = got[1]
        elif wire in (1, 5):
            pos += 8 if wire == 1 else 4
        elif wire == 2:
            got = _varint(record, pos)
            if got is None:
                break
            pos = got[1] + got[0]
        else:
            break
    return out


#: Waymo ``.bin`` files of other tasks, as :func:`other_waymo_bin` names them.
WAYMO_SEGMENTATION = ("a Waymo 3D segmentation frames file (SegmentationFrameList: per-laser point labels as range "
                      "images), not an Objects .bin of 3D boxes")


def other_waymo_bin(path: str | os.PathLike[str]) -> str | None:
    """What a ``.bin`` that frames its records as a Waymo Objects file does (top-level field 1,
    length-delimited) holds when it is another Waymo message, else None.

    Told by the first record's wire types: an ``Object`` (metrics.proto) has ``float score = 2``
    (fixed32), ``bool overlap_with_nlz = 3``, ``string context_name = 4``; a
    ``SegmentationFrame`` (segmentation_metrics.proto) has ``string context_name = 2`` and
    ``int64 frame_timestamp_micros = 3``. No valid Object has a length-delimited field 2.
    """
    head = read_head(path, 1 << 16)
    got = _varint(head, 0)
    if got is None or got[0] != (1 << 3 | 2):
        return None
    got_len = _varint(head, got[1])
    if got_len is None:
        return None
    length, start = got_len
    fields = _record_fields(head[start:start + length])
    if (2, 2) in fields and (4, 2) not in fields:
        return WAYMO_SEGMENTATION
    return None


#: A nuScenes tracking results file (boxes with ``tracking_name`` / ``tracking_id``).
NUSCENES_TRACKING = ("a nuScenes tracking results file (boxes with tracking_id / tracking_name / tracking_score), "
                     "not detection results (detection_name / detection_score)")


def results_json_task(path: str | os.PathLike[str], head_bytes: int = 1 << 20) -> str | None:
    """``"tracking"`` / ``"detection"`` for a nuScenes results JSON by the first box name key in
    its first ``head_bytes``, None when neither occurs there."""
    head = read_head(path, head_bytes)
    det, trk = head.find(b'"detection_name"'), head.find(b'"tracking_name"')
    if trk >= 0 and (det < 0 or trk < det):
        return "tracking"
    return "detection" if det >= 0 else None
