"""fpeval: FastPillars evaluation and dataset conversion.

The Python API (see docs/api.md)::

    import fpeval
    result = fpeval.score("preds.bin", "gt.npz", breakdown="range")
    result.metrics["metrics"]["VEHICLE"]["LEVEL_2"]["APH"]

``read``, ``score``, ``convert``, ``export``, ``infer``, ``diff`` and the pictures
(``plot_curves``, ``view``, ``report``) are imported on first use, so
``import fpeval`` stays cheap (no numba, no metric code).
"""

from typing import TYPE_CHECKING, Any

from fpeval import _layout, cache

__version__ = "0.1.0"

# Before any kernel module imports numba: its cache goes to the user's cache folder.
cache.configure_numba_cache()
# From a checkout, ``fpeval.converters`` / ``fpeval.metrics`` are the sibling folders.
_layout.install(__path__[0])

_API = ("read", "score", "convert", "export", "infer", "diff", "plot_curves", "view", "report", "track", "ScoreResult")
__all__ = ["__version__", *_API]

if TYPE_CHECKING:
    from fpeval.api import (  # noqa: F401
        ScoreResult,
        convert,
        diff,
        export,
        infer,
        plot_curves,
        read,
        report,
        score,
        view,
    )


def __getattr__(name: str) -> Any:
    if name in _API:
        from fpeval import api

        return getattr(api, name)
    raise AttributeError(f"module 'fpeval' has no attribute {name!r}")
