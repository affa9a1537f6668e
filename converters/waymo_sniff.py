"""Which Waymo source a path is, by content: the tests the Waymo protocol's ``sniff`` and
:func:`fpeval.converters.waymo_sources.classify` share.

* a v2 folder: holds ``lidar_box/`` (or is ``lidar_box/``, or a ``.parquet`` inside it);
* a v1 ``.tfrecord`` segment: the first 12 bytes are a TFRecord header whose length CRC32C
  checks (a folder: its first file holding ``.tfrecord`` in its name, or the first that is one);
* an Objects ``.bin``: :func:`fpeval.converters.waymo_objects.looks_like_objects` (a folder:
  its first ``*.bin`` file).

Light on purpose (no numba, no protobuf): every file fpeval is given is sniffed. The 8-byte
header CRC is computed here in plain Python; :mod:`fpeval.converters.waymo_tfrecord` has the
kernel for whole records.
"""

from __future__ import annotations

import struct
from functools import cache
from pathlib import Path

_CRC32C_POLY = 0x82F63B78  # Castagnoli, reflected
_MASK_DELTA = 0xA282EAD8


@cache
def _table() -> tuple[int, ...]:
    out = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ _CRC32C_POLY if c & 1 else c >> 1
        out.append(c)
    return tuple(out)


def masked_crc32c_small(data: bytes) -> int:
    """TFRecord's masked CRC32C of a few bytes (a record header), in plain Python."""
    t = _table()
    crc = 0xFFFFFFFF
    for b in data:
        crc = t[(crc ^ b) & 0xFF] ^ (crc >> 8)
    crc ^= 0xFFFFFFFF
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def is_tfrecord_head(head: bytes) -> bool:
    """The first 12 bytes are a TFRecord header with a valid length CRC."""
    return len(head) >= 12 and masked_crc32c_small(head[:8]) == struct.unpack("<I", head[8:12])[0]


def _head(path: Path, n: int = 12) -> bytes:
    try:
        with open(path, "rb") as handle:
            return handle.read(n)
    except OSError:
        return b""


def file_type(path: Path, head: bytes | None = None) -> str | None:
    """``"tfrecord"``, ``"objects"``, ``"v2"`` (a parquet file of ``lidar_box/``) or None, by content."""
    head = _head(path) if head is None else head
    if head[:4] == b"PAR1" and path.parent.name == "lidar_box":
        return "v2"
    if is_tfrecord_head(head):
        return "tfrecord"
    from fpeval.converters.waymo_objects import looks_like_objects

    if head and looks_like_objects(path):
        return "objects"
    return None


def folder_type(path: Path) -> str | None:
    """The type of a folder of Waymo sources: ``"v2"``, ``"tfrecord"``, ``"objects"`` or None."""
    from fpeval.converters.waymo_parquet import find_v2_root

    if find_v2_root(path) is not None:
        return "v2"
    files = sorted(q for q in path.iterdir() if q.is_file())
    named = [q for q in files if ".tfrecord" in q.name]
    for q in (named or files)[:16]:
        if is_tfrecord_head(_head(q)):
            return "tfrecord"
    bins = [q for q in files if q.suffix == ".bin"]
    if bins and file_type(bins[0]) == "objects":
        return "objects"
    return None


def content_type(path: Path, head: bytes | None = None) -> str | None:
    """:func:`folder_type` or :func:`file_type` of ``path``."""
    return folder_type(path) if path.is_dir() else file_type(path, head)
