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

_API = ("read", "score", "convert", "export", "infer", "diff", "plot_curves", "view", "report", "Evaluator", "ScoreResult")
__all__ = ["__version__", *_API]

if TYPE_CHECKING:
    from fpeval.api import (  # noqa: F401
        Evaluator,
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


def register_datasets() -> None:
    """Register every protocol's ``meta.dataset`` names and columns into :mod:`fpeval.dataset`
    (which asks for them on first need: a leaf imports no protocol, the package root connects them)."""
    from fpeval import protocols

    protocols.register_datasets()


def __getattr__(name: str) -> Any:
    if name in _API:
        from fpeval import api

        return getattr(api, name)
    raise AttributeError(f"module 'fpeval' has no attribute {name!r}")
