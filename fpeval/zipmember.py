"""One zip member as a readable stream, inflated by zlib-ng where it is installed.

``zipfile`` inflates with the standard ``zlib``; zlib-ng's inflate and CRC-32 give the same bytes
2.2x faster on fpeval's columns (0.97 -> 0.44 s of CPU for the two files of a 200-segment Waymo
tracking split, ``python bench/npz_load.py``). :func:`open_member` reads a stored or deflated,
unencrypted member straight from the archive's file with the faster module and checks its size
and CRC as ``zipfile`` does; anything else (another method, encryption, an archive with no file
name) is left to ``zipfile.ZipFile.open``.

A damaged member raises ``zipfile.BadZipFile`` (bad local header, CRC mismatch) or
``ValueError`` (a corrupt deflate stream); one whose data ends early reads short, as a file
does (the reader of the array then says how many bytes are missing).
"""

from __future__ import annotations

import struct
import zipfile
import zlib
from types import ModuleType
from typing import Any

_LOCAL_HEADER = struct.Struct("<4s22xHH")  # signature, then name and extra field lengths
_LOCAL_MAGIC = b"PK\x03\x04"
_CHUNK = 1 << 16  # compressed bytes inflated at a time (at most ~66 MB out, deflate's 1032:1)
_OUT_CHUNK = 1 << 20  # bytes per piece of read(): a header may claim any length


def inflater() -> ModuleType:
    """The zlib-compatible module members are inflated with: zlib-ng's when installed."""
    try:
        from zlib_ng import zlib_ng
    except ImportError:  # pragma: no cover - zlib-ng is a dependency; a platform without its wheel
        return zlib
    return zlib_ng


class MemberStream:
    """``read`` / ``readinto`` / ``tell`` over one member's uncompressed bytes (see module doc)."""

    def __init__(self, path: str, info: zipfile.ZipInfo, z: ModuleType) -> None:
        raw = open(path, "rb")  # noqa: SIM115 - closed by close() / the with block
        try:
            raw.seek(info.header_offset)
            head = raw.read(_LOCAL_HEADER.size)
            if len(head) != _LOCAL_HEADER.size or head[:4] != _LOCAL_MAGIC:
                raise zipfile.BadZipFile(f"bad local file header for member {info.filename}")
            name_len, extra_len = _LOCAL_HEADER.unpack(head)[1:]
            raw.seek(info.header_offset + _LOCAL_HEADER.size + name_len + extra_len)
        except BaseException:
            raw.close()
            raise
        self._raw, self._info, self._z = raw, info, z
        self._left = info.compress_size  # compressed bytes not yet read
        self._inflate = z.decompressobj(-15) if info.compress_type == zipfile.ZIP_DEFLATED else None
        self._pos = 0
        self._crc = 0
        self._pending = memoryview(b"")  # inflated bytes not yet handed out

    def __enter__(self) -> MemberStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._raw.close()

    def tell(self) -> int:
        return self._pos

    def read(self, n: int = -1) -> bytes:
        """Up to ``n`` bytes (all that is left when n < 0); fewer only at the member's end."""
        left = self._info.file_size - self._pos if n is None or n < 0 else min(n, self._info.file_size - self._pos)
        parts = []
        while left > 0:
            buf = bytearray(min(left, _OUT_CHUNK))  # bounded: a header may claim any length
            got = self.readinto(buf)
            if not got:
                break
            parts.append(bytes(buf[:got]))
            left -= got
        return b"".join(parts)

    def readinto(self, buf: Any) -> int:
        """Fill ``buf`` as far as the member goes; the bytes written (0 at its end)."""
        view = memoryview(buf).cast("B")
        want = min(len(view), self._info.file_size - self._pos)
        got = 0
        while got < want:
            n = self._next(view[got:want])
            if n == 0:
                break
            got += n
        return got

    def _next(self, out: memoryview) -> int:
        """Some bytes into ``out`` (stored: read straight in; deflated: from the inflated chunk),
        the CRC updated; 0 at the end of the data."""
        if self._inflate is None:
            n = self._raw.readinto(out[:self._left]) or 0
            self._left -= n
            chunk = out[:n]
        else:
            if not len(self._pending) and not self._refill():
                return 0
            n = min(len(out), len(self._pending))
            chunk = self._pending[:n]
            out[:n] = chunk
            self._pending = self._pending[n:]
        self._pos += n
        self._crc = self._z.crc32(chunk, self._crc)
        if self._pos == self._info.file_size and self._crc != self._info.CRC:
            raise zipfile.BadZipFile(f"bad CRC-32 for member {self._info.filename}")
        return n

    def _refill(self) -> bool:
        """Inflate the next compressed chunk whole (no output limit: a limit makes zlib copy
        the unread input at every call); False when no more comes."""
        while self._left > 0:
            data = self._raw.read(min(self._left, _CHUNK))
            self._left = self._left - len(data) if data else 0  # a short file: the member ends here
            try:
                chunk = self._inflate.decompress(data)
            except self._z.error as exc:
                raise ValueError(f"member {self._info.filename}: corrupt deflate data ({exc})") from None
            if chunk:
                self._pending = memoryview(chunk)
                return True
        return False


def open_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo) -> Any:
    """A stream (a context manager with ``read``, ``readinto``, ``tell``) over member ``info``
    of ``zf``: a :class:`MemberStream` where it applies (module doc), else ``zf.open(info)``."""
    plain = info.compress_type in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED) and not info.flag_bits & 0x1
    if plain and isinstance(zf.filename, str):
        return MemberStream(zf.filename, info, inflater())
    return zf.open(info)
