"""The model backend interface: what :func:`fpeval.model.infer.run_frame` needs from a model.

A backend owns the weights and runs the network from points to raw head outputs; decoding and
NMS (:mod:`fpeval.model.decode`) are shared by every backend, so they all box alike. A backend is
built by a :class:`BackendFactory` (registered by name in :mod:`fpeval.model.backends`) from a
weights file and a config.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from fpeval.model.config import ModelConfig


@dataclass
class ForwardResult:
    """One forward pass.

    ``heads[t][branch]``: (H, W, n) float32 raw head outputs of task ``t`` (channels last, as the
    official decode permutes them). ``taps``: requested tensors, (C, H, W) float32.
    ``times``: seconds per stage (``pillars``, ``backbone``, ``neck``, ``head``).
    ``num_points_used`` / ``num_pillars``: grid statistics.
    """

    heads: list[dict[str, np.ndarray]]
    taps: dict[str, np.ndarray] = field(default_factory=dict)
    times: dict[str, float] = field(default_factory=dict)
    num_points_used: int = 0
    num_pillars: int = 0


@runtime_checkable
class Backend(Protocol):
    """A loaded model, ready to run frames.

    ``name``: the registry name (``"numpy"``). ``cfg``: the model config the weights fit (grid,
    classes, head layout: decoding reads it). ``forward(points, taps)``: ``points`` (N, C)
    float32 with ``cfg.input.num_point_features`` columns -> :class:`ForwardResult`; a cloud
    with no point in the grid gives ``num_pillars == 0``. ``taps``: names of intermediate
    tensors to return; ``tap_names()`` lists those this backend can give (possibly none: raw
    taps are optional, :func:`~fpeval.model.infer.run_frame` asks only for listed ones).
    """

    name: str
    cfg: ModelConfig

    def forward(self, points: np.ndarray, taps: Iterable[str] = ()) -> ForwardResult: ...

    def tap_names(self) -> list[str]: ...


class BackendFactory(Protocol):
    """``factory(weights, config) -> Backend``: read the weights (checkpoint, model.npz or the
    backend's own format) for ``config`` (a :class:`ModelConfig`, a YAML path or a shipped name;
    ``None``: the weights' own config, else the default). Raises :class:`fpeval.errors.FpevalError`
    (one line) for bad weights or a missing optional dependency."""

    def __call__(self, weights: str | os.PathLike[str], config: str | ModelConfig | None = None) -> Backend: ...
