"""The checkout layout's fallback: ``converters/`` and ``metrics/`` beside ``fpeval/`` as ``fpeval.*``.

Installed, the wheel puts the repository's top-level ``converters/`` and ``metrics/`` folders
inside the ``fpeval`` package (setuptools' ``package-dir`` mapping in ``pyproject.toml``), so
``site-packages`` holds ``fpeval`` alone. A checkout has two committed symlinks,
``fpeval/converters -> ../converters`` and ``fpeval/metrics -> ../metrics``: Python and editors
(go-to-definition) then resolve both names with no help, and this module does nothing.

Only where the symlinks are missing (a checkout made with ``core.symlinks=false``, e.g. on
Windows without developer mode, leaves small text files instead) does :func:`install` put this
finder first on ``sys.meta_path``; it answers for exactly those two packages and nothing else,
their submodules then resolving through the package ``__path__`` as usual.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import os
import sys

MAPPED = ("converters", "metrics")


class CheckoutFinder:
    """A meta-path finder for ``fpeval.converters`` / ``fpeval.metrics`` in a checkout."""

    def __init__(self, root: str) -> None:
        self.root = root

    def find_spec(self, fullname: str, path=None, target=None) -> importlib.machinery.ModuleSpec | None:
        prefix, _, name = fullname.rpartition(".")
        if prefix != "fpeval" or name not in MAPPED:
            return None
        folder = os.path.join(self.root, name)
        return importlib.util.spec_from_file_location(
            fullname, os.path.join(folder, "__init__.py"), submodule_search_locations=[folder]
        )


def install(package_dir: str) -> None:
    """Register the finder when ``package_dir`` (the ``fpeval`` folder) sits in a checkout."""
    if os.path.isdir(os.path.join(package_dir, MAPPED[0])):
        return  # installed layout: the folders are inside the package
    root = os.path.dirname(package_dir)
    if not all(os.path.isfile(os.path.join(root, name, "__init__.py")) for name in MAPPED):
        return
    if not any(isinstance(f, CheckoutFinder) for f in sys.meta_path):
        # First: an editable install of another checkout (its finder maps these names to its
        # own folders) must not serve this checkout's fpeval with that checkout's converters.
        sys.meta_path.insert(0, CheckoutFinder(root))
