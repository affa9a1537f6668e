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


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def temp_beside(target: str | os.PathLike[str]) -> tuple[int, str]:
    """``(fd, name)`` of a new temporary file next to ``target`` (its folder created), with the
    permissions ``open()`` would give ``target`` (mkstemp alone makes it owner-only).

    For writers that rename several temporaries at the end (sharded outputs); the caller
    removes the temporaries on failure. Single files use :func:`atomic_output`.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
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
