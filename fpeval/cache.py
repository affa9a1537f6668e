"""Where fpeval's caches live: a per-user folder, never the installed package.

numba writes its compiled kernels (``*.nbi`` / ``*.nbc``) beside the source file unless told
otherwise. Inside ``site-packages`` that turns a later ``pip uninstall`` into a half-removed
package (the cache files stay, the folder becomes a namespace package that hides any other
install), so the cache folder is chosen here, before any kernel module imports numba.

Order: ``NUMBA_CACHE_DIR`` if the user set it, else ``FPEVAL_CACHE_DIR/numba``, else
``$XDG_CACHE_HOME/fpeval/numba`` (``~/.cache/fpeval/numba``).
"""

from __future__ import annotations

import os
import sys


def cache_root() -> str:
    """The fpeval cache folder: ``FPEVAL_CACHE_DIR``, else ``$XDG_CACHE_HOME/fpeval``."""
    explicit = os.environ.get("FPEVAL_CACHE_DIR")
    if explicit:
        return os.path.abspath(os.path.expanduser(explicit))
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(os.path.abspath(xdg), "fpeval")


def numba_cache_dir() -> str:
    """The folder numba caches fpeval's kernels in (``NUMBA_CACHE_DIR`` wins)."""
    return os.environ.get("NUMBA_CACHE_DIR") or os.path.join(cache_root(), "numba")


def configure_numba_cache() -> str:
    """Point numba's cache at :func:`numba_cache_dir`; returns the folder.

    Before numba is imported the environment variable is enough (numba reads it once, at import).
    If numba is already loaded (a notebook that imported it first), its config is set instead,
    unless the user already gave it a folder. Kernel modules decorate (and so pick their cache
    locator) only after this ran, because every one of them lives under ``fpeval``.
    """
    folder = numba_cache_dir()
    numba_config = sys.modules.get("numba.core.config")
    if numba_config is None:
        os.environ.setdefault("NUMBA_CACHE_DIR", folder)
    elif not numba_config.CACHE_DIR:
        numba_config.CACHE_DIR = folder
    else:
        folder = numba_config.CACHE_DIR
    return folder
