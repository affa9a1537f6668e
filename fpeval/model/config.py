"""FastPillars architecture and test settings: YAML -> frozen dataclasses.

The official code varies a handful of numbers between configs (point cloud range, pillar size,
point feature count, MAPE width, backbone stage depths / widths / strides, neck widths and
depths, head tasks / classes / regression branches, and the ``test_cfg``). Everything the
forward, the weight loader and the post-processing need comes from a :class:`ModelConfig`;
nothing is hard-coded elsewhere. The YAML schema is documented in docs/model.md; unknown or
missing keys are one-line :class:`~fpeval.errors.InputError` s naming the file and the key.

Shipped configs live in ``fpeval/model/configs/`` and can be named without a path
(``load_config("nuscenes_fastpillars_6631")``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fpeval.errors import InputError

CONFIG_DIR = Path(__file__).parent / "configs"

# Regression branches the decoder understands, with their fixed output widths (spec section 8).
# `reg`, `height`, `dim`, `rot` are required; `vel` and `iou` are optional.
BRANCH_CHANNELS: dict[str, int] = {"reg": 2, "height": 1, "dim": 3, "rot": 2, "vel": 2, "iou": 1}
REQUIRED_BRANCHES = ("reg", "height", "dim", "rot")


# --------------------------------------------------------------------------------------------
# dataclasses
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InputConfig:
    """Point input and pillar grid.

    ``point_features``: names of the C columns of the point array, in order (the first three
    are x, y, z). The MAPE Linear input width is ``C + 3`` (released 8-dim layout for C = 5).
    ``pc_range``: ``[x0, y0, z0, x1, y1, z1]`` metres. ``pillar_size``: P metres (square).
    """

    point_features: tuple[str, ...]
    pc_range: tuple[float, float, float, float, float, float]
    pillar_size: float

    @property
    def num_point_features(self) -> int:
        return len(self.point_features)

    @property
    def mape_in_features(self) -> int:
        """Width of the first MAPE Linear: raw C columns + 3 offsets to the pillar centre."""
        return self.num_point_features + 3

    @property
    def grid_shape(self) -> tuple[int, int]:
        """Canvas ``(H, W)`` = ``(round((y1-y0)/P), round((x1-x0)/P))``."""
        x0, y0, _, x1, y1, _ = self.pc_range
        return (round((y1 - y0) / self.pillar_size), round((x1 - x0) / self.pillar_size))

    @property
    def pillar_center_z(self) -> float:
        """``cz = (z1 - z0) / 2`` in the range-relative frame (a constant, spec section 1)."""
        return (self.pc_range[5] - self.pc_range[2]) / 2


@dataclass(frozen=True)
class MapeConfig:
    """MAPE pillar encoder: Linear(C+3 -> channels) + BN1d + LReLU, score Linear + LReLU."""

    channels: int
    bn_eps: float


@dataclass(frozen=True)
class StageConfig:
    """One backbone stage: ``<name>_first_block.0`` (a Rep unit with ``stride``), then
    ``blocks`` x RepDense2DBasicBlock (``<name>.<i>.conv1`` / ``.conv2``, stride 1)."""

    name: str
    channels: int
    blocks: int
    stride: int


@dataclass(frozen=True)
class BackboneConfig:
    """RepMiddlePillarEncoder: the stages in order; every BN has ``bn_eps``."""

    stages: tuple[StageConfig, ...]
    bn_eps: float


@dataclass(frozen=True)
class NeckConfig:
    """RPNV2 on the last two backbone stages (called x_conv4 / x_conv5 in the official code).

    ``block_5``: pad + conv(C5 -> block5_channels) then ``block5_layers`` convs, on the last
    stage. ``deblock_5``: ConvTranspose 2x2 s2 (block5_channels -> deblock5_channels).
    ``deblock_4``: pad + conv(C4 -> deblock4_channels), on the second-to-last stage.
    ``block_4``: pad + conv then ``block4_layers`` convs, width deblock4 + deblock5 channels.
    Official names: layer_nums = [block4_layers, block5_layers], ds_num_filters[1] =
    block5_channels, us_num_filters = [deblock4_channels, deblock5_channels].
    """

    block5_channels: int
    block5_layers: int
    block4_layers: int
    deblock4_channels: int
    deblock5_channels: int
    bn_eps: float

    @property
    def out_channels(self) -> int:
        return self.deblock4_channels + self.deblock5_channels


@dataclass(frozen=True)
class TaskConfig:
    """One detection head task: its classes (hm channel order) and its stride."""

    class_names: tuple[str, ...]
    stride: int


@dataclass(frozen=True)
class HeadConfig:
    """CenterHead_FP: shared conv (BN eps ``shared_bn_eps``, plain ReLU), then per task one
    SepHead whose branches are ``branches`` (name, out channels) in order, plus ``hm``."""

    shared_channels: int
    head_channels: int
    branches: tuple[tuple[str, int], ...]
    tasks: tuple[TaskConfig, ...]
    shared_bn_eps: float
    bn_eps: float

    @property
    def branch_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.branches)

    def task_branches(self, task: int) -> tuple[tuple[str, int], ...]:
        """The branches of task ``task`` in state-dict order, ``hm`` last."""
        return self.branches + (("hm", len(self.tasks[task].class_names)),)

    @property
    def has_vel(self) -> bool:
        return "vel" in self.branch_names

    @property
    def box_dim(self) -> int:
        """Width of the decoded det3d box: 9 with ``vel``, else 7."""
        return 9 if self.has_vel else 7


@dataclass(frozen=True)
class NmsConfig:
    """NMS settings as written in the official ``test_cfg.nms``.

    Each of ``pre_max_size``, ``post_max_size``, ``iou_threshold`` is a scalar (one value for
    every task) or a tuple with one entry per class (all tasks' classes in order), exactly as
    ``reorganize_test_cfg_for_multi_tasks`` reads them. Per-class tuples need
    ``class_specific: true``.
    """

    class_specific: bool
    pre_max_size: int | tuple[int, ...]
    post_max_size: int | tuple[int, ...]
    iou_threshold: float | tuple[float, ...]


@dataclass(frozen=True)
class TestConfig:
    """The official ``test_cfg``: decode grid, masks, rectifier and NMS."""

    score_threshold: float
    post_center_range: tuple[float, float, float, float, float, float]
    voxel_size: tuple[float, float]
    decode_origin: tuple[float, float]
    rectifier: float | tuple[float, ...]
    nms: NmsConfig


@dataclass(frozen=True)
class TaskPostConfig:
    """Post-processing settings of one task, resolved per class (one entry per class of the
    task, in hm channel order). In class-agnostic mode all entries of a task are equal."""

    class_specific: bool
    pre_max_size: tuple[int, ...]
    post_max_size: tuple[int, ...]
    iou_threshold: tuple[float, ...]
    rectifier: tuple[float, ...]


@dataclass(frozen=True)
class ModelConfig:
    """A whole FastPillars model: architecture + test settings."""

    name: str
    input: InputConfig
    mape: MapeConfig
    backbone: BackboneConfig
    neck: NeckConfig
    head: HeadConfig
    test: TestConfig

    # ---- derived shapes -----------------------------------------------------------------

    @property
    def class_names(self) -> tuple[str, ...]:
        """Global label order: the tasks' classes concatenated (label id = index)."""
        return tuple(c for t in self.head.tasks for c in t.class_names)

    def task_label_offsets(self) -> tuple[int, ...]:
        """Global label id of the first class of each task."""
        offsets, n = [], 0
        for t in self.head.tasks:
            offsets.append(n)
            n += len(t.class_names)
        return tuple(offsets)

    def stage_shapes(self) -> dict[str, tuple[int, int, int]]:
        """``{"x_<stage>": (C, H, W)}`` of every backbone stage output (odd sizes: floor((n-1)/2)+1)."""
        h, w = self.input.grid_shape
        out = {}
        for st in self.backbone.stages:
            if st.stride == 2:
                h, w = (h - 1) // 2 + 1, (w - 1) // 2 + 1
            out[f"x_{st.name}"] = (st.channels, h, w)
        return out

    @property
    def head_shape(self) -> tuple[int, int]:
        """``(H, W)`` of the neck output / head maps (resolution of the second-to-last stage)."""
        _, h, w = list(self.stage_shapes().values())[-2]
        return (h, w)

    def task_post(self, task: int) -> TaskPostConfig:
        """Resolved post-processing settings of ``task`` (official reorganize rule)."""
        counts = [len(t.class_names) for t in self.head.tasks]
        start = sum(counts[:task])
        n = counts[task]

        def per_class(value: Any) -> tuple:
            if isinstance(value, tuple):
                return tuple(value[start:start + n])
            return (value,) * n

        nms = self.test.nms
        return TaskPostConfig(
            class_specific=nms.class_specific,
            pre_max_size=per_class(nms.pre_max_size),
            post_max_size=per_class(nms.post_max_size),
            iou_threshold=per_class(nms.iou_threshold),
            rectifier=per_class(self.test.rectifier),
        )

    # ---- serialisation ----------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """The YAML schema as a JSON-safe dict; ``config_from_dict(cfg.to_dict()) == cfg``."""

        def scalar_or_list(v: Any) -> Any:
            return list(v) if isinstance(v, tuple) else v

        return {
            "name": self.name,
            "input": {
                "point_features": list(self.input.point_features),
                "pc_range": list(self.input.pc_range),
                "pillar_size": self.input.pillar_size,
            },
            "mape": {"channels": self.mape.channels, "bn_eps": self.mape.bn_eps},
            "backbone": {
                "bn_eps": self.backbone.bn_eps,
                "stages": [
                    {"name": s.name, "channels": s.channels, "blocks": s.blocks, "stride": s.stride}
                    for s in self.backbone.stages
                ],
            },
            "neck": {
                "block5_channels": self.neck.block5_channels,
                "block5_layers": self.neck.block5_layers,
                "block4_layers": self.neck.block4_layers,
                "deblock4_channels": self.neck.deblock4_channels,
                "deblock5_channels": self.neck.deblock5_channels,
                "bn_eps": self.neck.bn_eps,
            },
            "head": {
                "shared_channels": self.head.shared_channels,
                "head_channels": self.head.head_channels,
                "shared_bn_eps": self.head.shared_bn_eps,
                "bn_eps": self.head.bn_eps,
                "branches": {name: ch for name, ch in self.head.branches},
                "tasks": [
                    {"class_names": list(t.class_names), "stride": t.stride} for t in self.head.tasks
                ],
            },
            "test": {
                "score_threshold": self.test.score_threshold,
                "post_center_range": list(self.test.post_center_range),
                "voxel_size": list(self.test.voxel_size),
                "decode_origin": list(self.test.decode_origin),
                "rectifier": scalar_or_list(self.test.rectifier),
                "nms": {
                    "class_specific": self.test.nms.class_specific,
                    "pre_max_size": scalar_or_list(self.test.nms.pre_max_size),
                    "post_max_size": scalar_or_list(self.test.nms.post_max_size),
                    "iou_threshold": scalar_or_list(self.test.nms.iou_threshold),
                },
            },
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=False)


# --------------------------------------------------------------------------------------------
# parsing
# --------------------------------------------------------------------------------------------


class _Reader:
    """Walks a nested mapping, type-checking values and naming bad keys by dotted path."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, problem: str) -> InputError:
        return InputError(self.source, problem, field=key)

    def mapping(self, value: Any, key: str, allowed: tuple[str, ...], optional: tuple[str, ...] = ()) -> Mapping:
        if not isinstance(value, Mapping):
            raise self.fail(key or "<top>", f"expected a mapping, got {type(value).__name__}")
        for k in value:
            if k not in allowed:
                where = f"{key}.{k}" if key else str(k)
                raise self.fail(where, f"unknown key (allowed: {', '.join(allowed)})")
        for k in allowed:
            if k not in value and k not in optional:
                where = f"{key}.{k}" if key else k
                raise self.fail(where, "missing key")
        return value

    def number(self, value: Any, key: str, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(key, f"expected a finite number, got {value!r}")
        if positive and value <= 0:
            raise self.fail(key, f"must be > 0, got {value!r}")
        return float(value)

    def integer(self, value: Any, key: str, minimum: int = 1) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, f"expected an integer, got {value!r}")
        if value < minimum:
            raise self.fail(key, f"must be >= {minimum}, got {value}")
        return int(value)

    def boolean(self, value: Any, key: str) -> bool:
        if not isinstance(value, bool):
            raise self.fail(key, f"expected true or false, got {value!r}")
        return value

    def string(self, value: Any, key: str) -> str:
        if not isinstance(value, str) or not value:
            raise self.fail(key, f"expected a non-empty string, got {value!r}")
        return value

    def numbers(self, value: Any, key: str, length: int | None = None) -> tuple[float, ...]:
        if not isinstance(value, (list, tuple)):
            raise self.fail(key, f"expected a list of numbers, got {value!r}")
        if length is not None and len(value) != length:
            raise self.fail(key, f"expected {length} numbers, got {len(value)}")
        return tuple(self.number(v, f"{key}[{i}]") for i, v in enumerate(value))

    def scalar_or_per_class(self, value: Any, key: str, n_classes: int, kind: str) -> Any:
        def one(v: Any, k: str) -> Any:
            if kind == "int":
                return self.integer(v, k)
            x = self.number(v, k)
            if kind == "unit" and not 0.0 <= x <= 1.0:
                raise self.fail(k, f"must be in [0, 1], got {v!r}")
            return x

        if isinstance(value, (list, tuple)):
            if len(value) != n_classes:
                raise self.fail(key, f"a list needs one entry per class ({n_classes}), got {len(value)}")
            return tuple(one(v, f"{key}[{i}]") for i, v in enumerate(value))
        return one(value, key)


def config_from_dict(doc: Mapping[str, Any], source: str = "<config>") -> ModelConfig:
    """Validate a config document (the YAML schema) and build a :class:`ModelConfig`.

    Raises :class:`InputError` naming ``source`` and the dotted key of the first problem.
    """
    r = _Reader(source)
    top = r.mapping(doc, "", ("name", "input", "mape", "backbone", "neck", "head", "test"))
    name = r.string(top["name"], "name")
    inp = _input_config(r, top["input"])
    mape = _mape_config(r, top["mape"])
    backbone = _backbone_config(r, top["backbone"])
    neck = _neck_config(r, top["neck"])
    head = _head_config(r, top["head"])
    test = _test_config(r, top["test"], sum(len(t.class_names) for t in head.tasks))
    cfg = ModelConfig(name, inp, mape, backbone, neck, head, test)
    _check_decode_cells(r, cfg)
    return cfg


def _input_config(r: _Reader, value: Any) -> InputConfig:
    """``input``: point columns (x, y, z first, unique), pc_range (each max above its min) and a
    pillar size that divides the x / y extents into whole pillars."""
    d = r.mapping(value, "input", ("point_features", "pc_range", "pillar_size"))
    feats = d["point_features"]
    if not isinstance(feats, (list, tuple)) or len(feats) < 3:
        raise r.fail("input.point_features", "expected a list of at least 3 column names (x, y, z first)")
    feats = tuple(r.string(f, f"input.point_features[{i}]") for i, f in enumerate(feats))
    if len(set(feats)) != len(feats):
        raise r.fail("input.point_features", "column names must be unique")
    pc_range = r.numbers(d["pc_range"], "input.pc_range", 6)
    for i, axis in enumerate("xyz"):
        if pc_range[i + 3] <= pc_range[i]:
            raise r.fail("input.pc_range", f"{axis}1 must be greater than {axis}0")
    pillar = r.number(d["pillar_size"], "input.pillar_size", positive=True)
    for i, axis in ((0, "x"), (1, "y")):
        cells = (pc_range[i + 3] - pc_range[i]) / pillar
        if abs(cells - round(cells)) > 1e-6 * max(1.0, cells):
            raise r.fail("input.pillar_size", f"the {axis} extent of pc_range is not a whole number of pillars ({cells:g})")
    return InputConfig(feats, pc_range, pillar)  # type: ignore[arg-type]


def _mape_config(r: _Reader, value: Any) -> MapeConfig:
    """``mape``: channels, optional bn_eps (default 1e-3)."""
    d = r.mapping(value, "mape", ("channels", "bn_eps"), optional=("bn_eps",))
    return MapeConfig(r.integer(d["channels"], "mape.channels"), r.number(d.get("bn_eps", 1e-3), "mape.bn_eps", positive=True))


def _backbone_config(r: _Reader, value: Any) -> BackboneConfig:
    """``backbone``: at least 2 stages with unique names, the last of stride 2; optional bn_eps."""
    d = r.mapping(value, "backbone", ("stages", "bn_eps"), optional=("bn_eps",))
    if not isinstance(d["stages"], (list, tuple)) or len(d["stages"]) < 2:
        raise r.fail("backbone.stages", "expected a list of at least 2 stages")
    stages = [_stage_config(r, s, f"backbone.stages[{i}]") for i, s in enumerate(d["stages"])]
    if len({s.name for s in stages}) != len(stages):
        raise r.fail("backbone.stages", "stage names must be unique")
    if stages[-1].stride != 2:
        raise r.fail(f"backbone.stages[{len(stages) - 1}].stride", "the last stage must have stride 2 (the neck upsamples it 2x)")
    return BackboneConfig(tuple(stages), r.number(d.get("bn_eps", 1e-3), "backbone.bn_eps", positive=True))


def _stage_config(r: _Reader, value: Any, k: str) -> StageConfig:
    """One backbone stage at key ``k``: an identifier name, channels, blocks >= 0, stride 1 or 2."""
    s = r.mapping(value, k, ("name", "channels", "blocks", "stride"))
    st = StageConfig(
        r.string(s["name"], f"{k}.name"),
        r.integer(s["channels"], f"{k}.channels"),
        r.integer(s["blocks"], f"{k}.blocks", minimum=0),
        r.integer(s["stride"], f"{k}.stride"),
    )
    if st.stride not in (1, 2):
        raise r.fail(f"{k}.stride", f"must be 1 or 2, got {st.stride}")
    if not st.name.isidentifier():
        raise r.fail(f"{k}.name", f"must be an identifier, got {st.name!r}")
    return st


def _neck_config(r: _Reader, value: Any) -> NeckConfig:
    """``neck``: the RPNV2 widths and depths, optional bn_eps (default 1e-3)."""
    keys = ("block5_channels", "block5_layers", "block4_layers", "deblock4_channels", "deblock5_channels", "bn_eps")
    d = r.mapping(value, "neck", keys, optional=("bn_eps",))
    return NeckConfig(
        r.integer(d["block5_channels"], "neck.block5_channels"),
        r.integer(d["block5_layers"], "neck.block5_layers", minimum=0),
        r.integer(d["block4_layers"], "neck.block4_layers", minimum=0),
        r.integer(d["deblock4_channels"], "neck.deblock4_channels"),
        r.integer(d["deblock5_channels"], "neck.deblock5_channels"),
        r.number(d.get("bn_eps", 1e-3), "neck.bn_eps", positive=True),
    )


def _head_config(r: _Reader, value: Any) -> HeadConfig:
    """``head``: widths, branches, tasks, optional shared_bn_eps / bn_eps (default 1e-5)."""
    keys = ("shared_channels", "head_channels", "branches", "tasks", "shared_bn_eps", "bn_eps")
    d = r.mapping(value, "head", keys, optional=("shared_bn_eps", "bn_eps"))
    branches = _head_branches(r, d["branches"])
    tasks = _head_tasks(r, d["tasks"])
    return HeadConfig(
        r.integer(d["shared_channels"], "head.shared_channels"),
        r.integer(d["head_channels"], "head.head_channels"),
        branches,
        tasks,
        r.number(d.get("shared_bn_eps", 1e-5), "head.shared_bn_eps", positive=True),
        r.number(d.get("bn_eps", 1e-5), "head.bn_eps", positive=True),
    )


def _head_branches(r: _Reader, value: Any) -> tuple[tuple[str, int], ...]:
    """``head.branches``: (name, channels) in the order written; each known branch has its fixed
    channel count and reg, height, dim, rot are required."""
    br = r.mapping(value, "head.branches", tuple(BRANCH_CHANNELS), optional=tuple(BRANCH_CHANNELS))
    branches = []
    for bname, ch in br.items():
        ch = r.integer(ch, f"head.branches.{bname}")
        if ch != BRANCH_CHANNELS[bname]:
            raise r.fail(f"head.branches.{bname}", f"must have {BRANCH_CHANNELS[bname]} channels, got {ch}")
        branches.append((bname, ch))
    for req in REQUIRED_BRANCHES:
        if req not in br:
            raise r.fail(f"head.branches.{req}", "missing branch (reg, height, dim and rot are required)")
    return tuple(branches)


def _head_tasks(r: _Reader, value: Any) -> tuple[TaskConfig, ...]:
    """``head.tasks``: a non-empty list of (class_names, stride), class names unique across tasks."""
    if not isinstance(value, (list, tuple)) or not value:
        raise r.fail("head.tasks", "expected a non-empty list of tasks")
    tasks = []
    for i, t in enumerate(value):
        k = f"head.tasks[{i}]"
        t = r.mapping(t, k, ("class_names", "stride"))
        cn = t["class_names"]
        if not isinstance(cn, (list, tuple)) or not cn:
            raise r.fail(f"{k}.class_names", "expected a non-empty list of class names")
        tasks.append(TaskConfig(tuple(r.string(c, f"{k}.class_names[{j}]") for j, c in enumerate(cn)),
                                r.integer(t["stride"], f"{k}.stride")))
    all_names = [c for t in tasks for c in t.class_names]
    if len(set(all_names)) != len(all_names):
        raise r.fail("head.tasks", "class names must be unique across tasks")
    return tuple(tasks)


def _test_config(r: _Reader, value: Any, n_cls: int) -> TestConfig:
    """``test``: thresholds, ranges, decode grid, rectifier and NMS (``n_cls`` classes in all
    tasks: the length of a per-class list)."""
    keys = ("score_threshold", "post_center_range", "voxel_size", "decode_origin", "rectifier", "nms")
    d = r.mapping(value, "test", keys)
    nms = _nms_config(r, d["nms"], n_cls)
    rectifier = r.scalar_or_per_class(d["rectifier"], "test.rectifier", n_cls, "unit")
    if not nms.class_specific:
        for k, v in (("test.nms.pre_max_size", nms.pre_max_size), ("test.nms.post_max_size", nms.post_max_size),
                     ("test.nms.iou_threshold", nms.iou_threshold), ("test.rectifier", rectifier)):
            if isinstance(v, tuple):
                raise r.fail(k, "per-class lists need test.nms.class_specific: true (class-agnostic NMS takes one value per task)")
    return TestConfig(
        r.number(d["score_threshold"], "test.score_threshold"),
        r.numbers(d["post_center_range"], "test.post_center_range", 6),  # type: ignore[arg-type]
        r.numbers(d["voxel_size"], "test.voxel_size", 2),  # type: ignore[arg-type]
        r.numbers(d["decode_origin"], "test.decode_origin", 2),  # type: ignore[arg-type]
        rectifier,
        nms,
    )


def _nms_config(r: _Reader, value: Any, n_cls: int) -> NmsConfig:
    """``test.nms``: class_specific, and sizes / IoU threshold each a scalar or one per class."""
    nd = r.mapping(value, "test.nms", ("class_specific", "pre_max_size", "post_max_size", "iou_threshold"))
    return NmsConfig(
        r.boolean(nd["class_specific"], "test.nms.class_specific"),
        r.scalar_or_per_class(nd["pre_max_size"], "test.nms.pre_max_size", n_cls, "int"),
        r.scalar_or_per_class(nd["post_max_size"], "test.nms.post_max_size", n_cls, "int"),
        r.scalar_or_per_class(nd["iou_threshold"], "test.nms.iou_threshold", n_cls, "unit"),
    )


def _check_decode_cells(r: _Reader, cfg: ModelConfig) -> None:
    """The decoder's metres-per-cell (task stride x test.voxel_size) must equal the head map's
    cell size, or boxes land in the wrong place (spec section 10: head map at x_conv4
    resolution)."""
    h, w = cfg.input.grid_shape
    hh, hw = cfg.head_shape
    voxel_size = cfg.test.voxel_size
    for i, t in enumerate(cfg.head.tasks):
        for axis, cells, head_cells, vs in (("x", w, hw, voxel_size[0]), ("y", h, hh, voxel_size[1])):
            decode_cell = t.stride * vs
            head_cell = cfg.input.pillar_size * cells / head_cells
            if abs(decode_cell - head_cell) > 1e-6 * head_cell:
                raise r.fail(f"head.tasks[{i}].stride",
                             f"stride x test.voxel_size ({decode_cell:g} m) differs from the head map's {axis} cell ({head_cell:g} m)")


def shipped_configs() -> dict[str, Path]:
    """Names (file stems) -> paths of the configs shipped in fpeval/model/configs/."""
    return {p.stem: p for p in sorted(CONFIG_DIR.glob("*.yaml"))}


def load_config(path: str | Path) -> ModelConfig:
    """Read a model YAML (or the name of a shipped config, e.g. ``"tiny"``)."""
    import yaml

    p = Path(path)
    if not p.exists():
        shipped = shipped_configs()
        if str(path) in shipped:
            p = shipped[str(path)]
        else:
            raise InputError(str(path), f"no such config file (shipped configs: {', '.join(shipped)})")
    try:
        doc = yaml.safe_load(p.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or type(exc).__name__
        raise InputError(str(p), f"{where}invalid YAML: {problem}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(str(p), f"cannot read config: {exc}") from None
    return config_from_dict(doc, source=str(p))


def config_from_json(text: str, source: str = "<config json>") -> ModelConfig:
    """Inverse of :meth:`ModelConfig.to_json`."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(source, f"invalid config JSON: {exc.msg}") from None
    return config_from_dict(doc, source=source)
