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
