"""The checkout layout: ``converters/`` and ``metrics/`` beside ``fpeval/`` as ``fpeval.*``.

Installed, the wheel puts the repository's top-level ``converters/`` and ``metrics/`` folders
inside the ``fpeval`` package (setuptools' ``package-dir`` mapping in ``pyproject.toml``), so
``site-packages`` holds ``fpeval`` alone. From a checkout (``python -m fpeval`` or pytest run at
the repository root, where ``fpeval/`` has no ``metrics/`` inside), this finder serves the same
two names from the sibling folders. It answers for exactly those two packages and nothing
else; their submodules then resolve through the package ``__path__`` as usual.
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
        # First, ahead of an editable install's finder: that one maps the two names to the
        # checkout it was installed from, which need not be this one (a git worktree).
        sys.meta_path.insert(0, CheckoutFinder(root))
