"""The fpeval ``model.npz`` (fused float32 weights + the config) and the one weights entry point.

:func:`load_model_weights` reads either form a user may hold: an official checkpoint
(:mod:`fpeval.model.checkpoint`, then :mod:`fpeval.model.fusion`) or a ``model.npz`` written by
:func:`export_fused`. :func:`load_weights_and_config` also picks the config (the model.npz's own
when none is given).
"""

from __future__ import annotations

import json
import os
import zipfile

import numpy as np

from fpeval.atomic import atomic_output
from fpeval.model.checkpoint import CheckpointError, read_state_dict
from fpeval.model.config import ModelConfig, config_from_json, load_config
from fpeval.model.fusion import fuse_state_dict, fused_key_shapes, short_list

FUSED_FORMAT = "fpeval-fastpillars-fused"
FUSED_VERSION = 1
DEFAULT_CONFIG = "nuscenes_fastpillars_6631"

_META_KEY = "__fpeval_meta__"


def export_fused(path: str | os.PathLike[str], fused: dict[str, np.ndarray], cfg: ModelConfig,
                 source: str | None = None) -> None:
    """Write fused weights + the config as an uncompressed ``model.npz`` (atomic).

    Loading it needs only NumPy: ``np.load(path)`` gives the weights under their fused keys and
    a 0-d string ``__fpeval_meta__`` holding JSON ``{"format", "version", "config", "source"}``.
    """
    _check_fused(str(path), fused, cfg)
    meta = {"format": FUSED_FORMAT, "version": FUSED_VERSION, "config": cfg.to_dict(), "source": source}
    arrays = {k: np.ascontiguousarray(fused[k], dtype=np.float32) for k in fused_key_shapes(cfg)}
    arrays[_META_KEY] = np.array(json.dumps(meta))
    with atomic_output(path, "wb") as f:
        np.savez(f, **arrays)


def _check_fused(path: str, fused: dict[str, np.ndarray], cfg: ModelConfig) -> None:
    expected = fused_key_shapes(cfg)
    for k, shape in expected.items():
        if k not in fused:
            raise CheckpointError(path, f"missing fused weight for config '{cfg.name}'", field=k)
        if tuple(fused[k].shape) != shape:
            raise CheckpointError(path, f"shape {tuple(fused[k].shape)} but config '{cfg.name}' expects {shape}", field=k)
    extra = [k for k in fused if k not in expected]
    if extra:
        raise CheckpointError(path, f"{len(extra)} unexpected fused weights: {short_list(extra)}")


def is_fused_npz(path: str | os.PathLike[str]) -> bool:
    """True for an fpeval model.npz (a zip whose members are .npy files incl. the meta record)."""
    try:
        with zipfile.ZipFile(path) as zf:
            return f"{_META_KEY}.npy" in zf.namelist()
    except (zipfile.BadZipFile, OSError):
        return False


def load_fused_npz(path: str | os.PathLike[str]) -> tuple[dict[str, np.ndarray], ModelConfig]:
    """Read a model.npz written by :func:`export_fused`: ``(fused weights, its config)``."""
    p = str(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            if _META_KEY not in z.files:
                raise CheckpointError(p, f"not an fpeval model.npz (no {_META_KEY} record)")
            meta = json.loads(str(z[_META_KEY][()]))
            arrays = {k: z[k] for k in z.files if k != _META_KEY}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, json.JSONDecodeError) as exc:
        raise CheckpointError(p, f"unreadable model.npz ({type(exc).__name__}: {str(exc)[:80]})") from None
    if not isinstance(meta, dict) or meta.get("format") != FUSED_FORMAT:
        raise CheckpointError(p, "not an fpeval model.npz (wrong format record)", field=_META_KEY)
    if meta.get("version") != FUSED_VERSION:
        raise CheckpointError(p, f"model.npz version {meta.get('version')!r} is not supported (expected {FUSED_VERSION})")
    cfg = config_from_json(json.dumps(meta.get("config")), source=f"{p}:{_META_KEY}")
    _check_fused(p, arrays, cfg)
    for k, a in arrays.items():
        if a.dtype != np.float32:
            raise CheckpointError(p, f"expected float32, got {a.dtype}", field=k)
    return {k: arrays[k] for k in fused_key_shapes(cfg)}, cfg


def _same_architecture(a: ModelConfig, b: ModelConfig) -> bool:
    """Weights depend on everything but the name and the test settings."""
    return (a.input, a.mape, a.backbone, a.neck, a.head) == (b.input, b.mape, b.backbone, b.neck, b.head)


def load_model_weights(path: str | os.PathLike[str], cfg: ModelConfig) -> dict[str, np.ndarray]:
    """Fused float32 weights for ``cfg`` from an official checkpoint or an fpeval model.npz.

    A model.npz must have been exported for the same architecture (its test settings may differ:
    ``cfg``'s are the ones used). Raises :class:`CheckpointError` (one line) for anything wrong.
    """
    p = str(path)
    if is_fused_npz(p):
        fused, stored = load_fused_npz(p)
        if not _same_architecture(stored, cfg):
            try:
                _check_fused(p, fused, cfg)
            except CheckpointError as exc:
                raise CheckpointError(p, f"exported for config '{stored.name}', which does not fit config '{cfg.name}' ({exc.problem})") from None
            for attr in ("input", "mape", "backbone", "neck", "head"):
                if getattr(stored, attr) != getattr(cfg, attr):
                    raise CheckpointError(p, f"exported for config '{stored.name}', whose '{attr}' section differs from config '{cfg.name}'")
        return fused
    return fuse_state_dict(read_state_dict(p), cfg, p)


def load_weights_and_config(path: str | os.PathLike[str], config: str | ModelConfig | None = None
                            ) -> tuple[dict[str, np.ndarray], ModelConfig]:
    """``(fused weights, config)`` from a checkpoint or model.npz.

    ``config``: a :class:`ModelConfig`, a model YAML or a shipped name. ``None``: a model.npz's
    own config, else :data:`DEFAULT_CONFIG`.
    """
    if config is None and is_fused_npz(path):
        return load_fused_npz(path)
    cfg = config if isinstance(config, ModelConfig) else load_config(config or DEFAULT_CONFIG)
    return load_model_weights(path, cfg), cfg
