"""The KITTI detection protocol as data: classes, difficulty rules, overlaps.

The default is ``metrics/configs/kitti_detection.json``: the numbers of the devkit's
``evaluate_object.cpp`` as kitti-object-eval-python (and mmdetection3d 1.4.0's
``kitti_utils/eval.py``) use them. A custom config is a JSON object with the same keys;
anything else is bad input (one-line :class:`~fpeval.errors.InputError`).

``overlaps[set][metric]`` lists one minimum overlap per evaluated class, in ``classes`` order
(``standard``: Car 0.7 / Pedestrian 0.5 / Cyclist 0.5 everywhere; ``loose``: 0.5 / 0.25 / 0.25
for BEV and 3D, the 2D box overlaps unchanged, as the port's second overlap set has it).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fpeval.errors import InputError

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "kitti_detection.json"

#: metric index of the port (0 bbox, 1 bev, 2 3d) = position in this tuple
METRICS: tuple[str, ...] = ("bbox", "bev", "3d")

_KEYS = (
    "name", "doc", "type_names", "classes", "neighbour_class", "dont_care", "difficulties", "min_height_px",
    "max_occlusion", "max_truncation", "metrics", "overlaps", "num_sample_points", "invalid_alpha",
    "default_image_shape_hw",
)


@dataclass(frozen=True)
class KittiConfig:
    """The protocol as typed data (see the module doc); ``difficulties`` index the three rule lists."""

    name: str
    type_names: tuple[str, ...]
    classes: tuple[str, ...]
    neighbour_class: dict[str, str]
    dont_care: str
    difficulties: tuple[str, ...]
    min_height_px: tuple[float, ...]
    max_occlusion: tuple[int, ...]
    max_truncation: tuple[float, ...]
    overlaps: dict[str, dict[str, tuple[float, ...]]]
    num_sample_points: int
    invalid_alpha: float
    default_image_shape_hw: tuple[int, int]

    @property
    def overlap_sets(self) -> tuple[str, ...]:
        return tuple(self.overlaps)

    def min_overlap(self, overlap_set: str, metric: str, cls: str) -> float:
        return self.overlaps[overlap_set][metric][self.classes.index(cls)]


def _fail(path: str, problem: str, key: str) -> InputError:
    return InputError(path, problem, field=key)


def parse_config(doc: Any, path: str = "<config>") -> KittiConfig:
    """A :class:`KittiConfig` from a JSON document; ``InputError`` naming the first bad key."""
    if not isinstance(doc, dict):
        raise InputError(path, "must be a JSON object")
    for key in _KEYS:
        if key not in doc:
            raise _fail(path, "missing key", key)
    unknown = sorted(set(doc) - set(_KEYS))
    if unknown:
        raise _fail(path, "unknown key", unknown[0])
    types = doc["type_names"]
    if not (isinstance(types, list) and types and all(isinstance(t, str) and t for t in types)):
        raise _fail(path, "must be a list of names", "type_names")
    classes = doc["classes"]
    if not (isinstance(classes, list) and classes and all(c in types for c in classes)):
        raise _fail(path, "must be a non-empty list of names from type_names", "classes")
    neigh = doc["neighbour_class"]
    if not (isinstance(neigh, dict) and all(k in classes and v in types for k, v in neigh.items())):
        raise _fail(path, "must map evaluated classes to names of type_names", "neighbour_class")
    if doc["dont_care"] not in types:
        raise _fail(path, "must be one of type_names", "dont_care")
    diffs = doc["difficulties"]
    if not (isinstance(diffs, list) and diffs and all(isinstance(d, str) for d in diffs)):
        raise _fail(path, "must be a list of names", "difficulties")
    for key in ("min_height_px", "max_occlusion", "max_truncation"):
        values = doc[key]
        if not (isinstance(values, list) and len(values) == len(diffs)
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values)):
            raise _fail(path, f"must be {len(diffs)} numbers (one per difficulty)", key)
    if doc["metrics"] != list(METRICS):
        raise _fail(path, f"must be {list(METRICS)}", "metrics")
    overlaps = doc["overlaps"]
    if not (isinstance(overlaps, dict) and overlaps):
        raise _fail(path, "must be an object of overlap sets", "overlaps")
    for set_name, per_metric in overlaps.items():
        if not (isinstance(per_metric, dict) and sorted(per_metric) == sorted(METRICS)):
            raise _fail(path, f"set '{set_name}' must give {', '.join(METRICS)}", "overlaps")
        for metric, values in per_metric.items():
            if not (isinstance(values, list) and len(values) == len(classes)
                    and all(isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v < 1 for v in values)):
                raise _fail(path, f"{set_name}.{metric} must be {len(classes)} numbers in [0, 1)", "overlaps")
    n = doc["num_sample_points"]
    if not (isinstance(n, int) and not isinstance(n, bool) and n >= 2):
        raise _fail(path, "must be an integer >= 2", "num_sample_points")
    shape = doc["default_image_shape_hw"]
    if not (isinstance(shape, list) and len(shape) == 2 and all(isinstance(v, int) and v > 0 for v in shape)):
        raise _fail(path, "must be [height, width] in pixels", "default_image_shape_hw")
    return KittiConfig(
        name=str(doc["name"]), type_names=tuple(types), classes=tuple(classes), neighbour_class=dict(neigh),
        dont_care=doc["dont_care"], difficulties=tuple(diffs),
        min_height_px=tuple(float(v) for v in doc["min_height_px"]),
        max_occlusion=tuple(int(v) for v in doc["max_occlusion"]),
        max_truncation=tuple(float(v) for v in doc["max_truncation"]),
        overlaps={s: {m: tuple(float(v) for v in vals) for m, vals in per.items()} for s, per in overlaps.items()},
        num_sample_points=n, invalid_alpha=float(doc["invalid_alpha"]), default_image_shape_hw=(shape[0], shape[1]),
    )


def load_config(path: str | Path | None = None) -> KittiConfig:
    """The config at ``path`` (default: the standard KITTI config)."""
    p = Path(path) if path is not None else DEFAULT_CONFIG
    try:
        doc = json.loads(p.read_text())
    except OSError as exc:
        raise InputError(str(p), f"cannot read ({exc.strerror or exc})") from None
    except json.JSONDecodeError as exc:
        raise InputError(str(p), f"not valid JSON ({exc.msg})") from None
    return parse_config(doc, str(p))
