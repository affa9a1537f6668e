"""fpeval: FastPillars evaluation and dataset conversion."""

from fpeval import _layout, cache

__version__ = "0.1.0"

# Before any kernel module imports numba: its cache goes to the user's cache folder.
cache.configure_numba_cache()
# From a checkout, ``fpeval.converters`` / ``fpeval.metrics`` are the sibling folders.
_layout.install(__path__[0])
