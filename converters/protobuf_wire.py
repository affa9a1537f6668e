"""The protobuf wire format's varint, read in plain Python: the one reader of the converters.

:mod:`fpeval.converters.waymo_objects` (record scanning, sniffing) and
:mod:`fpeval.converters.waymo_range_images` (frame lidar fields) read varints with
:func:`varint`; the Objects decoder kernel (:mod:`fpeval.converters.waymo_objects_wire`) has
its numba twin, tested against this one.
"""

from __future__ import annotations


class WireError(ValueError):
    """Malformed protobuf bytes."""


class Truncated(WireError):
    """The bytes end inside a varint (a reader with more bytes to come reads on)."""


def varint(buf: bytes | bytearray | memoryview, pos: int, end: int | None = None) -> tuple[int, int]:
    """``(value, next position)`` of the varint at ``buf[pos]`` (not reading at or past ``end``).

    :class:`Truncated` when the bytes end inside it; :class:`WireError` past 10 bytes."""
    end = len(buf) if end is None else end
    result = shift = 0
    while True:
        if pos >= end:
            raise Truncated("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7
        if shift >= 70:
            raise WireError("varint longer than 10 bytes")
