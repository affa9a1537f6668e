"""The FastPillars network (backbone, neck, head) from a :class:`ModelConfig` and fused weights.

``fused`` is the dict of :func:`fpeval.model.weights_npz.load_model_weights`: every BatchNorm folded,
every RepVGG unit re-parameterised, float32, keyed by the official deploy-form names (see
docs/model.md). The forward keeps activations channels-last with a zero border (see
:mod:`fpeval.model.layers`) and can hand out intermediate tensors ("taps") in the official
C x H x W layout: ``canvas``, ``x_<stage>`` (``x_conv4``, ``x_conv5``...), ``neck`` and
``task{t}_{branch}`` (raw head logits). :class:`fpeval.model.backends.numpy.NumpyBackend` serves
it as the ``numpy`` backend; :class:`ForwardResult` is the backend interface's.
"""

from __future__ import annotations

import time
from collections.abc import Iterable

import numpy as np

from fpeval.model.backends.base import ForwardResult
from fpeval.model.config import ModelConfig
from fpeval.model.layers import (
    ConvWeights,
    conv3x3,
    conv3x3_narrow,
    conv_out_size,
    deconv2x2,
    padded_zeros,
    prepare_conv3x3,
    prepare_conv3x3_narrow,
    prepare_deconv2x2,
)
from fpeval.model.pillars import mape, pillarize, scatter_to_canvas
from fpeval.model.winograd import WinogradWeights, conv3x3_winograd, prepare_winograd

MAPE_PREFIX = "backbone.pillar_pooling1"
CONV_ALGOS = ("auto", "im2col", "winograd")
# Winograd output tile: F(4x4, 3x3) holds the parity tolerance on both full-size configs (the
# per-tensor errors are in docs/model_inference.md), so it is the one used.
WINOGRAD_TILE = 4


def check_conv_algo(conv_algo: str) -> str:
    """``conv_algo`` if it is one of :data:`CONV_ALGOS`; the one ``ValueError`` otherwise (the
    API and the CLI ask here before loading weights, the network when it is built)."""
    if conv_algo not in CONV_ALGOS:
        raise ValueError(f"conv_algo must be one of {', '.join(CONV_ALGOS)}, got '{conv_algo}'")
    return conv_algo


def choose_conv_algo(stride: int, in_channels: int, out_channels: int, height: int, width: int) -> tuple[str, int]:
    """The ``auto`` rule for a 3x3 conv on an H x W output: ``("im2col", 0)`` or
    ``("winograd", m)`` with output tile m = 2 or 4.

    Read off bench/conv_algo.py (2-core AVX2 host; table in docs/model_inference.md): F(4x4)
    took 0.14-0.8x the tiled im2col's time on every stride-1 layer of the full-size configs
    (maps 90-720 cells, 64-512 channels) and on 64 x 64 maps from 8 channels up; on maps of
    8-32 cells F(2x2) was fastest (F(4x4)'s 6 x 6 tiles overlap the edge, 8 x 8 x 512: F4 1.5x,
    F2 0.74x im2col); at 6 x 6 im2col and F(2x2) tie. Channels did not change the winner.
    """
    del in_channels, out_channels  # no threshold measured: F(4x4) won from 8 channels to 512
    if stride != 1 or min(height, width) < 8:
        return "im2col", 0
    if min(height, width) < 48:
        return "winograd", 2
    return "winograd", 4


class Conv3x3:
    """One 3x3 conv (padding 1) of the network, prepared for the algorithm it runs with:
    ``im2col`` (:class:`ConvWeights`) or ``winograd`` with output tile ``tile``
    (:class:`WinogradWeights`, its filter transform computed here, once)."""

    def __init__(self, weight: np.ndarray, bias: np.ndarray, stride: int, algo: str, tile: int = WINOGRAD_TILE) -> None:
        self.stride = stride
        self.algo = algo
        self.out_channels = int(weight.shape[0])
        self.in_channels = int(weight.shape[1])
        self.weights: ConvWeights | WinogradWeights
        if algo == "winograd":
            if stride != 1:
                raise ValueError("Winograd serves stride-1 convs only")
            self.weights = prepare_winograd(weight, bias, tile)
        else:
            self.weights = prepare_conv3x3(weight, bias)

    def __call__(self, x: np.ndarray, act: str | None, out: np.ndarray | None = None, channel0: int = 0) -> np.ndarray:
        if isinstance(self.weights, WinogradWeights):
            return conv3x3_winograd(x, self.weights, act, out, channel0)
        return conv3x3(x, self.weights, self.stride, act, out, channel0)


def _chw(x: np.ndarray) -> np.ndarray:
    """(H + 2, W + 2, C) padded -> (C, H, W) contiguous copy."""
    return np.ascontiguousarray(x[1:-1, 1:-1].transpose(2, 0, 1))


class FastPillarsNet:
    """The dense network plus MAPE, ready to run: weights are re-laid out for the GEMMs once."""

    def __init__(self, cfg: ModelConfig, fused: dict[str, np.ndarray], conv_algo: str = "auto") -> None:
        """``conv_algo``: ``"im2col"`` (every conv by the tiled im2col), ``"winograd"`` (every
        stride-1 3x3 conv by Winograd F(WINOGRAD_TILE), the rest by im2col) or ``"auto"`` (per
        layer, :func:`choose_conv_algo`, from the layer's channels and output size)."""
        check_conv_algo(conv_algo)
        self.cfg = cfg
        self.conv_algo = conv_algo
        self._fused = fused
        grid_h, grid_w = cfg.input.grid_shape

        def get(key: str) -> np.ndarray:
            if key not in fused:
                raise KeyError(f"fused weights lack '{key}'")
            return np.asarray(fused[key], dtype=np.float32)

        def layer(weight: np.ndarray, bias: np.ndarray, stride: int, out_size: tuple[int, int]) -> Conv3x3:
            algo, tile = "im2col", 0
            if conv_algo == "winograd" and stride == 1:
                algo, tile = "winograd", WINOGRAD_TILE
            elif conv_algo == "auto":
                algo, tile = choose_conv_algo(stride, weight.shape[1], weight.shape[0], *out_size)
            return Conv3x3(weight, bias, stride, algo, tile)

        def conv(prefix: str, stride: int, out_size: tuple[int, int]) -> Conv3x3:
            return layer(get(f"{prefix}.weight"), get(f"{prefix}.bias"), stride, out_size)

        self.encoder = PillarEncoder(cfg, fused)

        # backbone: per stage (name, stride, [convs]); the first conv has the stage stride
        self.stages: list[tuple[str, int, list[Conv3x3]]] = []
        size = (grid_h, grid_w)
        for st in cfg.backbone.stages:
            size = (conv_out_size(size[0], st.stride), conv_out_size(size[1], st.stride))
            convs = [conv(f"backbone.{st.name}_first_block.0.rbr_reparam", st.stride, size)]
            for i in range(st.blocks):
                convs.append(conv(f"backbone.{st.name}.{i}.conv1.rbr_reparam", 1, size))
                convs.append(conv(f"backbone.{st.name}.{i}.conv2.rbr_reparam", 1, size))
            self.stages.append((st.name, st.stride, convs))
        size5 = size
        size4 = (2 * size5[0], 2 * size5[1])  # the neck upsamples the last stage to the one before

        # neck: Sequential indices skip the shared LReLU / BN entries: convs at 1, 4, 7, ...
        neck = cfg.neck
        self.block5 = [conv(f"neck.block_5.{1 + 3 * k}", 1, size5) for k in range(neck.block5_layers + 1)]
        self.block4 = [conv(f"neck.block_4.{1 + 3 * k}", 1, size4) for k in range(neck.block4_layers + 1)]
        self.deblock4 = conv("neck.deblock_4.1", 1, size4)
        self.deblock5 = prepare_deconv2x2(get("neck.deblock_5.0.weight"), get("neck.deblock_5.0.bias"))

        # head: shared conv (ReLU); per task the branches' first convs stacked into one conv
        head = cfg.head
        self.shared = conv("bbox_head.shared_conv.0", 1, size4)
        self.task_hidden: list[Conv3x3] = []
        self.task_final: list[list[tuple[str, ConvWeights]]] = []
        for t in range(len(head.tasks)):
            names = [name for name, _ in head.task_branches(t)]
            weights = [get(f"bbox_head.tasks.{t}.{b}.0.weight") for b in names]
            biases = [get(f"bbox_head.tasks.{t}.{b}.0.bias") for b in names]
            self.task_hidden.append(layer(np.concatenate(weights), np.concatenate(biases), 1, size4))
            finals = []
            for b, n in head.task_branches(t):
                w = get(f"bbox_head.tasks.{t}.{b}.3.weight")
                if w.shape[0] != n:
                    raise ValueError(f"head branch {b} of task {t} has {w.shape[0]} outputs, config says {n}")
                finals.append((b, prepare_conv3x3_narrow(w, get(f"bbox_head.tasks.{t}.{b}.3.bias"))))
            self.task_final.append(finals)

    # ---- stages -----------------------------------------------------------------------------
    def encode(self, points: np.ndarray) -> tuple[np.ndarray, int, int]:
        """points (N, C) float32 -> canvas (H + 2, W + 2, C_mape) float32, points used, pillars."""
        return self.encoder.encode(points)

    @staticmethod
    def _chain(x: np.ndarray, convs: list[Conv3x3], act: str = "lrelu") -> np.ndarray:
        """Run convs in sequence (each with its own stride), ping-ponging two buffers.

        ``x`` is never written, so a stage output can be kept while the next stage runs.
        """
        y = convs[0](x, act)
        spare: np.ndarray | None = None
        for c in convs[1:]:
            if spare is None or spare.shape != (y.shape[0], y.shape[1], c.out_channels):
                spare = padded_zeros(y.shape[0] - 2, y.shape[1] - 2, c.out_channels)
            out = c(y, act, out=spare)
            spare, y = y, out
        return y

    def backbone(self, canvas: np.ndarray, keep: Iterable[str] = ()) -> dict[str, np.ndarray]:
        """Stage outputs ``x_<stage>`` (padded channels-last): the last two, plus those in ``keep``.

        Earlier stage outputs are released as soon as the next stage has read them.
        """
        names = [f"x_{name}" for name, _, _ in self.stages]
        wanted = set(keep) | set(names[-2:])
        outs = {}
        x = canvas
        for name, (_, _, convs) in zip(names, self.stages, strict=True):
            x = self._chain(x, convs)
            if name in wanted:
                outs[name] = x
        return outs

    def neck(self, x4: np.ndarray, x5: np.ndarray) -> np.ndarray:
        """RPNV2: cat([deblock_4(x4), deblock_5(block_5(x5))]) -> block_4."""
        n = self.cfg.neck
        b5 = self._chain(x5, self.block5)
        cat = padded_zeros(x4.shape[0] - 2, x4.shape[1] - 2, n.deblock4_channels + n.deblock5_channels)
        self.deblock4(x4, "lrelu", out=cat, channel0=0)
        if (2 * (b5.shape[0] - 2), 2 * (b5.shape[1] - 2)) != (x4.shape[0] - 2, x4.shape[1] - 2):
            raise ValueError("the upsampled last stage does not match the second-to-last stage's size")
        deconv2x2(b5, self.deblock5, "lrelu", out=cat, channel0=n.deblock4_channels)
        return self._chain(cat, self.block4)

    def head(self, x: np.ndarray) -> list[dict[str, np.ndarray]]:
        """Raw head outputs per task: {branch: (H, W, n) float32}."""
        shared = self.shared(x, "relu")
        hc = self.cfg.head.head_channels
        out = []
        for hidden_conv, finals in zip(self.task_hidden, self.task_final, strict=True):
            hidden = hidden_conv(shared, "lrelu")
            out.append({b: conv3x3_narrow(hidden[:, :, i * hc:(i + 1) * hc], c) for i, (b, c) in enumerate(finals)})
        return out

    # ---- whole forward ----------------------------------------------------------------------
    def forward(self, points: np.ndarray, taps: Iterable[str] = ()) -> ForwardResult:
        """points: (N, C) float32 -> raw head outputs (+ requested taps, stage times)."""
        want = set(taps)
        times: dict[str, float] = {}
        got: dict[str, np.ndarray] = {}
        t0 = time.perf_counter()
        canvas, used, n_pillars = self.encode(points)
        times["pillars"] = time.perf_counter() - t0
        if "canvas" in want:
            got["canvas"] = _chw(canvas)
        t0 = time.perf_counter()
        stages = self.backbone(canvas, want)
        del canvas
        times["backbone"] = time.perf_counter() - t0
        for name, x in stages.items():
            if name in want:
                got[name] = _chw(x)
        t0 = time.perf_counter()
        last_two = [f"x_{name}" for name, _, _ in self.stages[-2:]]
        x4, x5 = stages[last_two[0]], stages[last_two[1]]
        del stages
        neck = self.neck(x4, x5)
        del x4, x5
        times["neck"] = time.perf_counter() - t0
        if "neck" in want:
            got["neck"] = _chw(neck)
        t0 = time.perf_counter()
        heads = self.head(neck)
        times["head"] = time.perf_counter() - t0
        for t, branches in enumerate(heads):
            for b, arr in branches.items():
                if f"task{t}_{b}" in want:
                    got[f"task{t}_{b}"] = np.ascontiguousarray(arr.transpose(2, 0, 1))
        return ForwardResult(heads, got, times, used, n_pillars)

    def tap_names(self) -> list[str]:
        """Every tap this network can give."""
        names = ["canvas", *(f"x_{name}" for name, _, _ in self.stages), "neck"]
        for t in range(len(self.cfg.head.tasks)):
            names += [f"task{t}_{b}" for b, _ in self.cfg.head.task_branches(t)]
        return names


class PillarEncoder:
    """Pillarisation, MAPE and the canvas scatter: the part of the forward that every backend
    runs in fpeval (the dense part after it is the backend's). Needs only the MAPE weights."""

    def __init__(self, cfg: ModelConfig, fused: dict[str, np.ndarray]) -> None:
        self.cfg = cfg

        def get(key: str) -> np.ndarray:
            if key not in fused:
                raise KeyError(f"fused weights lack '{key}'")
            return np.asarray(fused[key], dtype=np.float32)

        self.mlp_weight = get(f"{MAPE_PREFIX}.shared_mlps.0.weight")
        self.mlp_bias = get(f"{MAPE_PREFIX}.shared_mlps.0.bias")
        self.score_weight = get(f"{MAPE_PREFIX}.score_fn.0.weight")
        self.score_bias = get(f"{MAPE_PREFIX}.score_fn.0.bias")
        if self.mlp_weight.shape[1] != cfg.input.mape_in_features:
            raise ValueError(f"MAPE Linear takes {self.mlp_weight.shape[1]} features, config has {cfg.input.mape_in_features}")

    def encode(self, points: np.ndarray) -> tuple[np.ndarray, int, int]:
        """points (N, C) float32 -> canvas (H + 2, W + 2, C_mape) float32, points used, pillars."""
        inp = self.cfg.input
        grid = inp.grid_shape
        if points.shape[1] != inp.num_point_features:
            raise ValueError(f"points have {points.shape[1]} columns, the model takes {inp.num_point_features}")
        pillars = pillarize(points, inp.pc_range, inp.pillar_size, grid)
        if pillars.num_pillars == 0:
            return padded_zeros(grid[0], grid[1], self.cfg.mape.channels), 0, 0
        feats = mape(pillars, self.mlp_weight, self.mlp_bias, self.score_weight, self.score_bias)
        return scatter_to_canvas(feats, pillars.pillar_cells, grid), len(pillars.point_index), pillars.num_pillars


def mape_keys() -> tuple[str, ...]:
    """The fused-weight keys :class:`PillarEncoder` reads."""
    return tuple(f"{MAPE_PREFIX}.{layer}.0.{p}" for layer in ("shared_mlps", "score_fn") for p in ("weight", "bias"))
