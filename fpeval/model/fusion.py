"""Official state dict -> fused weights: the layout as state-dict keys, BN folding, RepVGG merging.

The result is the "fused weights" dict of the model contract (docs/model.md): every BatchNorm
folded, every RepVGG unit re-parameterised into one 3x3 conv with bias, float32, keyed by the
official deploy-form names. :func:`fused_key_shapes` gives the exact key list of a config and
:func:`source_key_shapes` the official state dict's (train or deploy form).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fpeval.model.checkpoint import CheckpointError
from fpeval.model.config import ModelConfig

BN_PARAMS = ("weight", "bias", "running_mean", "running_var")


# --------------------------------------------------------------------------------------------
# layout of the network, as state-dict prefixes (shared by the checker, the fuser, model.npz)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RepUnit:
    """One RepVGGBlock (3x3, padding 1): ``prefix`` of its state-dict keys, channels, stride.
    ``has_identity``: the identity-BN branch exists (Cin == Cout and stride 1)."""

    prefix: str
    in_channels: int
    out_channels: int
    stride: int

    @property
    def has_identity(self) -> bool:
        return self.in_channels == self.out_channels and self.stride == 1


@dataclass(frozen=True)
class ConvBN:
    """A conv (or ConvTranspose / Linear) followed by a BatchNorm, folded into one layer.

    ``weight_shape`` in torch layout; ``has_bias``: the conv itself has a bias (head convs);
    ``bn`` = the BN's key prefix; ``bn_eps``; ``out_axis`` = the weight axis of the output
    channels (1 for ConvTranspose, 0 otherwise)."""

    key: str
    weight_shape: tuple[int, ...]
    has_bias: bool
    bn: str
    bn_eps: float
    out_axis: int = 0


def rep_units(cfg: ModelConfig) -> list[RepUnit]:
    """Every backbone Rep unit in execution order."""
    units = []
    cin = cfg.mape.channels
    for st in cfg.backbone.stages:
        units.append(RepUnit(f"backbone.{st.name}_first_block.0", cin, st.channels, st.stride))
        for b in range(st.blocks):
            for c in ("conv1", "conv2"):
                units.append(RepUnit(f"backbone.{st.name}.{b}.{c}", st.channels, st.channels, 1))
        cin = st.channels
    return units


def neck_layers(cfg: ModelConfig) -> dict[str, list[ConvBN]]:
    """RPNV2 layers per Sequential (``deblock_4``, ``block_5``, ``deblock_5``, ``block_4``),
    each a list of conv+BN in execution order (ZeroPad2d(1) + conv p0 == conv p1)."""
    n = cfg.neck
    eps = n.bn_eps
    c4 = cfg.backbone.stages[-2].channels
    c5 = cfg.backbone.stages[-1].channels

    def block(name: str, cin: int, cout: int, layers: int) -> list[ConvBN]:
        # index 0 = ZeroPad2d, then (conv, BN, act) triples: convs at 1, 4, 7, ..., BNs at 2, 5, ...
        out = [ConvBN(f"neck.{name}.1", (cout, cin, 3, 3), False, f"neck.{name}.2", eps)]
        for j in range(layers):
            i = 4 + 3 * j
            out.append(ConvBN(f"neck.{name}.{i}", (cout, cout, 3, 3), False, f"neck.{name}.{i + 1}", eps))
        return out

    return {
        "deblock_4": [ConvBN("neck.deblock_4.1", (n.deblock4_channels, c4, 3, 3), False, "neck.deblock_4.2", eps)],
        "block_5": block("block_5", c5, n.block5_channels, n.block5_layers),
        "deblock_5": [ConvBN("neck.deblock_5.0", (n.block5_channels, n.deblock5_channels, 2, 2), False,
                             "neck.deblock_5.1", eps, out_axis=1)],
        "block_4": block("block_4", n.out_channels, n.out_channels, n.block4_layers),
    }


def head_layers(cfg: ModelConfig) -> tuple[ConvBN, list[dict[str, tuple[ConvBN, str, tuple[int, ...]]]]]:
    """``(shared conv, per task {branch: (hidden conv+BN, final conv key, final weight shape)})``."""
    h = cfg.head
    shared = ConvBN("bbox_head.shared_conv.0", (h.shared_channels, cfg.neck.out_channels, 3, 3), True,
                    "bbox_head.shared_conv.1", h.shared_bn_eps)
    tasks = []
    for t in range(len(h.tasks)):
        branches = {}
        for name, ch in h.task_branches(t):
            p = f"bbox_head.tasks.{t}.{name}"
            hidden = ConvBN(f"{p}.0", (h.head_channels, h.shared_channels, 3, 3), True, f"{p}.1", h.bn_eps)
            branches[name] = (hidden, f"{p}.3", (ch, h.head_channels, 3, 3))
        tasks.append(branches)
    return shared, tasks


def _mape_layers(cfg: ModelConfig) -> tuple[ConvBN, str, tuple[int, int]]:
    c = cfg.mape.channels
    p = "backbone.pillar_pooling1"
    mlp = ConvBN(f"{p}.shared_mlps.0", (c, cfg.input.mape_in_features), False, f"{p}.shared_mlps.1", cfg.mape.bn_eps)
    return mlp, f"{p}.score_fn.0", (c, c)


def fused_key_shapes(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    """Key -> shape of every fused weight, in forward order (the model contract)."""
    out: dict[str, tuple[int, ...]] = {}

    def add(key: str, wshape: tuple[int, ...], out_axis: int = 0) -> None:
        out[f"{key}.weight"] = wshape
        out[f"{key}.bias"] = (wshape[out_axis],)

    mlp, score, score_shape = _mape_layers(cfg)
    add(mlp.key, mlp.weight_shape)
    add(score, score_shape)
    for u in rep_units(cfg):
        add(f"{u.prefix}.rbr_reparam", (u.out_channels, u.in_channels, 3, 3))
    for layers in neck_layers(cfg).values():
        for layer in layers:
            add(layer.key, layer.weight_shape, layer.out_axis)
    shared, tasks = head_layers(cfg)
    add(shared.key, shared.weight_shape)
    for branches in tasks:
        for hidden, final, fshape in branches.values():
            add(hidden.key, hidden.weight_shape)
            add(final, fshape)
    return out


def _bn_keys(prefix: str, channels: int) -> dict[str, tuple[int, ...]]:
    return {f"{prefix}.{k}": (channels,) for k in BN_PARAMS}


def source_key_shapes(cfg: ModelConfig, deploy_units: set[str] | None = None) -> dict[str, tuple[int, ...]]:
    """Key -> shape of the official state dict (without ``num_batches_tracked``).

    Rep units whose prefix is in ``deploy_units`` are expected in deploy form (``rbr_reparam``),
    all others in train form. ``None`` = all train form; pass ``{u.prefix for u in
    rep_units(cfg)}`` for the deploy form.
    """
    deploy_units = deploy_units or set()
    out: dict[str, tuple[int, ...]] = {}
    mlp, score, score_shape = _mape_layers(cfg)
    out[f"{score}.weight"] = score_shape
    out[f"{score}.bias"] = (score_shape[0],)
    out[f"{mlp.key}.weight"] = mlp.weight_shape
    out.update(_bn_keys(mlp.bn, mlp.weight_shape[0]))
    for u in rep_units(cfg):
        p = u.prefix
        if p in deploy_units:
            out[f"{p}.rbr_reparam.weight"] = (u.out_channels, u.in_channels, 3, 3)
            out[f"{p}.rbr_reparam.bias"] = (u.out_channels,)
            continue
        if u.has_identity:
            out.update(_bn_keys(f"{p}.rbr_identity", u.in_channels))
        out[f"{p}.rbr_dense.conv.weight"] = (u.out_channels, u.in_channels, 3, 3)
        out.update(_bn_keys(f"{p}.rbr_dense.bn", u.out_channels))
        out[f"{p}.rbr_1x1.conv.weight"] = (u.out_channels, u.in_channels, 1, 1)
        out.update(_bn_keys(f"{p}.rbr_1x1.bn", u.out_channels))
    for layers in neck_layers(cfg).values():
        for layer in layers:
            out[f"{layer.key}.weight"] = layer.weight_shape
            out.update(_bn_keys(layer.bn, layer.weight_shape[layer.out_axis]))
    shared, tasks = head_layers(cfg)
    out[f"{shared.key}.weight"] = shared.weight_shape
    out[f"{shared.key}.bias"] = (shared.weight_shape[0],)
    out.update(_bn_keys(shared.bn, shared.weight_shape[0]))
    for branches in tasks:
        for hidden, final, fshape in branches.values():
            out[f"{hidden.key}.weight"] = hidden.weight_shape
            out[f"{hidden.key}.bias"] = (hidden.weight_shape[0],)
            out.update(_bn_keys(hidden.bn, hidden.weight_shape[0]))
            out[f"{final}.weight"] = fshape
            out[f"{final}.bias"] = (fshape[0],)
    return out


# --------------------------------------------------------------------------------------------
# checking against the config, folding, re-parameterising
# --------------------------------------------------------------------------------------------


def short_list(keys: list[str], n: int = 3) -> str:
    """The first ``n`` keys, then how many there are in all."""
    shown = ", ".join(keys[:n])
    return shown + (f", ... ({len(keys)} in all)" if len(keys) > n else "")


def check_state_dict(path: str, sd: dict[str, np.ndarray], cfg: ModelConfig) -> set[str]:
    """Check ``sd`` against the keys/shapes ``cfg`` implies; return the Rep units in deploy form.

    Raises one :class:`CheckpointError` naming the shape mismatches, missing or unexpected keys.
    ``num_batches_tracked`` entries of expected BNs are allowed and ignored.
    """
    units = rep_units(cfg)
    deploy = {u.prefix for u in units if f"{u.prefix}.rbr_reparam.weight" in sd}
    expected = source_key_shapes(cfg, deploy)
    bn_prefixes = {k.rsplit(".", 1)[0] for k in expected if k.endswith(".running_var")}
    mismatched = [k for k, shape in expected.items() if k in sd and tuple(sd[k].shape) != shape]
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected
                  and not (k.endswith(".num_batches_tracked") and k.rsplit(".", 1)[0] in bn_prefixes)]
    hint = f" (is '{cfg.name}' the right config for this checkpoint?)"
    if mismatched:
        k = mismatched[0]
        more = f"; {len(mismatched)} shape mismatches in all" if len(mismatched) > 1 else ""
        raise CheckpointError(path, f"shape {tuple(sd[k].shape)} but config '{cfg.name}' expects {expected[k]}{more}{hint}", field=k)
    if missing:
        raise CheckpointError(path, f"{len(missing)} missing keys: {short_list(missing)}{hint}")
    if unexpected:
        raise CheckpointError(path, f"{len(unexpected)} unexpected keys: {short_list(unexpected)}{hint}")
    for k in expected:
        if sd[k].dtype.kind != "f":
            raise CheckpointError(path, f"expected a floating-point tensor, got {sd[k].dtype}", field=k)
    return deploy


def _f32(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=np.float32)


def fuse_bn_official(kernel: np.ndarray, bn: dict[str, np.ndarray], eps: float) -> tuple[np.ndarray, np.ndarray]:
    """RepVGG ``_fuse_bn_tensor`` in float32 and the official order of operations (spec section 5):
    ``std = sqrt(var + eps)``, ``t = gamma / std``, kernel ``K * t``, bias ``beta - mean * gamma / std``."""
    gamma, beta = _f32(bn["weight"]), _f32(bn["bias"])
    mean, var = _f32(bn["running_mean"]), _f32(bn["running_var"])
    std = np.sqrt(var + np.float32(eps))
    t = (gamma / std).reshape(-1, 1, 1, 1)
    return _f32(kernel) * t, beta - mean * gamma / std


def reparam_rep_unit(sd: dict[str, np.ndarray], unit: RepUnit, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """One 3x3 kernel + bias equal to the train-form unit's three branches (official
    ``get_equivalent_kernel_bias``, float32): dense + centre-padded 1x1 + identity."""
    p = unit.prefix

    def bn(name: str) -> dict[str, np.ndarray]:
        return {k: sd[f"{p}.{name}.{k}"] for k in BN_PARAMS}

    k3, b3 = fuse_bn_official(sd[f"{p}.rbr_dense.conv.weight"], bn("rbr_dense.bn"), eps)
    k1, b1 = fuse_bn_official(sd[f"{p}.rbr_1x1.conv.weight"], bn("rbr_1x1.bn"), eps)
    k1_padded = np.zeros_like(k3)
    k1_padded[:, :, 1, 1] = k1[:, :, 0, 0]
    kernel = k3 + k1_padded
    bias = b3 + b1
    if unit.has_identity:
        ident = np.zeros((unit.in_channels, unit.in_channels, 3, 3), dtype=np.float32)
        ident[np.arange(unit.in_channels), np.arange(unit.in_channels), 1, 1] = 1.0
        kid, bid = fuse_bn_official(ident, bn("rbr_identity"), eps)
        kernel = kernel + kid
        bias = bias + bid
    return _f32(kernel), _f32(bias)


def fold_bn(weight: np.ndarray, bias: np.ndarray | None, bn: dict[str, np.ndarray], eps: float,
            out_axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Fold an eval-mode BN into the preceding conv / conv-transpose / linear, in float64, then
    round once to float32: ``W' = W * t`` along ``out_axis``, ``b' = (b - mean) * t + beta`` with
    ``t = gamma / sqrt(var + eps)``."""
    gamma, beta = bn["weight"].astype(np.float64), bn["bias"].astype(np.float64)
    mean, var = bn["running_mean"].astype(np.float64), bn["running_var"].astype(np.float64)
    t = gamma / np.sqrt(var + eps)
    shape = [1] * weight.ndim
    shape[out_axis] = -1
    w = weight.astype(np.float64) * t.reshape(shape)
    b0 = np.zeros_like(mean) if bias is None else bias.astype(np.float64)
    return _f32(w), _f32((b0 - mean) * t + beta)


def fuse_state_dict(sd: dict[str, np.ndarray], cfg: ModelConfig, path: str = "<state dict>") -> dict[str, np.ndarray]:
    """Checked official state dict (train or deploy form, or a mix per unit) -> fused weights."""
    deploy = check_state_dict(path, sd, cfg)
    out: dict[str, np.ndarray] = {}

    def bn(prefix: str) -> dict[str, np.ndarray]:
        return {k: sd[f"{prefix}.{k}"] for k in BN_PARAMS}

    def fold(layer: ConvBN) -> None:
        w, b = fold_bn(sd[f"{layer.key}.weight"], sd.get(f"{layer.key}.bias") if layer.has_bias else None,
                       bn(layer.bn), layer.bn_eps, layer.out_axis)
        out[f"{layer.key}.weight"], out[f"{layer.key}.bias"] = w, b

    mlp, score, _ = _mape_layers(cfg)
    fold(mlp)
    out[f"{score}.weight"], out[f"{score}.bias"] = _f32(sd[f"{score}.weight"]), _f32(sd[f"{score}.bias"])
    for u in rep_units(cfg):
        k = f"{u.prefix}.rbr_reparam"
        if u.prefix in deploy:
            out[f"{k}.weight"], out[f"{k}.bias"] = _f32(sd[f"{k}.weight"]), _f32(sd[f"{k}.bias"])
        else:
            out[f"{k}.weight"], out[f"{k}.bias"] = reparam_rep_unit(sd, u, cfg.backbone.bn_eps)
    for layers in neck_layers(cfg).values():
        for layer in layers:
            fold(layer)
    shared, tasks = head_layers(cfg)
    fold(shared)
    for branches in tasks:
        for hidden, final, _ in branches.values():
            fold(hidden)
            out[f"{final}.weight"], out[f"{final}.bias"] = _f32(sd[f"{final}.weight"]), _f32(sd[f"{final}.bias"])
    order = fused_key_shapes(cfg)
    return {k: np.ascontiguousarray(out[k]) for k in order}
