"""Atomic file output: write to a temporary file beside the target, then rename.

A crash, a Ctrl-C or a validation error half-way through never leaves a partial output file.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from fpeval.errors import InputError


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


class OutputKindError(InputError):
    """The output path itself is of the wrong kind (a folder given for a file, or the reverse)."""


def _nearest_existing(path: Path) -> Path:
    here = path
    while not here.exists() and here != here.parent:
        here = here.parent
    return here


def check_writable(path: str | os.PathLike[str], folder: bool = False) -> Path:
    """Refuse, before any work, an output that cannot be written: ``path`` (a file, or with
    ``folder`` a folder created if needed) is an existing folder / file of the wrong kind, or
    the folder it would go in cannot be created or written to. The check writes and removes a
    probe file (permission bits say nothing for root or a read-only mount). InputError naming
    ``path``, the user's own path."""
    target = Path(path)
    if folder:
        if target.exists() and not target.is_dir():
            raise OutputKindError(str(target), "exists and is not a folder (expected a folder to write into)")
        where = target if target.is_dir() else target.parent
    else:
        if target.is_dir():
            raise OutputKindError(str(target), "is a folder (expected a file to write)")
        where = target.parent
    base = _nearest_existing(where)
    if not base.is_dir():
        raise InputError(str(target), f"cannot write: '{base}' is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".fpeval-write-check.", dir=base)
    except OSError as exc:
        raise InputError(str(target), f"cannot write into '{base}' ({exc.strerror or exc})") from None
    os.close(fd)
    os.unlink(probe)
    return target


def temp_beside(target: str | os.PathLike[str]) -> tuple[int, str]:
    """``(fd, name)`` of a new temporary file next to ``target`` (its folder created), with the
    permissions ``open()`` would give ``target`` (mkstemp alone makes it owner-only).

    For writers that rename several temporaries at the end (sharded outputs); the caller
    removes the temporaries on failure. Single files use :func:`atomic_output`.
    """
    target = Path(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:  # the user's path, not the temporary's
        raise InputError(str(target), f"cannot write ({exc.strerror or exc})") from None
    os.fchmod(fd, 0o666 & ~_current_umask())
    return fd, tmp


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[IO]:
    """Open a temporary file next to ``path``; on success rename it onto ``path``.

    On any exception the temporary file is removed and ``path`` is left untouched.
    """
    target = Path(path)
    fd, tmp = temp_beside(target)
    try:
        with os.fdopen(fd, mode) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
