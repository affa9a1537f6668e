"""Model backends by name: ``load("numpy", weights, config) -> Backend``.

``numpy``: the NumPy + numba reference forward; ``onnxruntime``: the dense part as an ONNX graph
in onnxruntime (a ``.onnx`` from ``fpeval export-onnx``, or built from the weights; the
``fpeval[onnx]`` extra).

Each entry of :data:`BACKENDS` is a :class:`~fpeval.model.backends.base.BackendFactory` that
imports its implementation only when called, so an optional runtime (e.g. onnxruntime) is
imported only by the runs that use it. The interface is :mod:`fpeval.model.backends.base`.
"""

from __future__ import annotations

import os

from fpeval.errors import FpevalError
from fpeval.model.backends.base import Backend, BackendFactory, ForwardResult
from fpeval.model.config import ModelConfig

DEFAULT_BACKEND = "numpy"


class UnknownBackendError(FpevalError):
    """A backend name that is not registered; the message lists the known ones."""


def _numpy(weights: str | os.PathLike[str], config: str | ModelConfig | None = None, conv_algo: str = "auto") -> Backend:
    from fpeval.model.backends.numpy import NumpyBackend

    return NumpyBackend.load(weights, config, conv_algo)


def _onnxruntime(weights: str | os.PathLike[str], config: str | ModelConfig | None = None) -> Backend:
    from fpeval.model.backends.onnxruntime import OnnxRuntimeBackend

    return OnnxRuntimeBackend.load(weights, config)


BACKENDS: dict[str, BackendFactory] = {
    "numpy": _numpy,
    "onnxruntime": _onnxruntime,
}


def known_backends() -> list[str]:
    """Registered backend names, sorted."""
    return sorted(BACKENDS)


def get_backend(name: str) -> BackendFactory:
    """The factory registered as ``name``; :class:`UnknownBackendError` lists the known names."""
    try:
        return BACKENDS[name]
    except KeyError:
        raise UnknownBackendError(f"unknown model backend '{name}' (known backends: {', '.join(known_backends())})") from None


def backend_options(name: str, conv_algo: str | None = None) -> dict[str, str]:
    """The keywords of backend ``name`` from the user's choices, checked once for every caller
    (API and CLI): ``conv_algo`` is the numpy backend's (checked by
    :func:`fpeval.model.network.check_conv_algo`). ``ValueError`` naming the option otherwise."""
    if conv_algo is None:
        return {}
    from fpeval.model.network import check_conv_algo

    if name != "numpy":
        raise ValueError(f"conv_algo is an option of the numpy backend, not of '{name}'")
    return {"conv_algo": check_conv_algo(conv_algo)}


def load(name: str, weights: str | os.PathLike[str], config: str | ModelConfig | None = None, **options: object) -> Backend:
    """Backend ``name`` loaded with ``weights`` for ``config`` (``None``: the weights' own config,
    else the default, see :func:`fpeval.model.weights_npz.load_weights_and_config`).
    ``options``: the backend's own keywords (numpy: ``conv_algo``)."""
    return get_backend(name)(weights, config, **options)


__all__ = ["BACKENDS", "DEFAULT_BACKEND", "Backend", "BackendFactory", "ForwardResult", "UnknownBackendError",
           "backend_options", "get_backend", "known_backends", "load"]
