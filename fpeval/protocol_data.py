"""The protocols' config data, read where converters and generators need it.

Class lists, type names and attribute names are written once, in the JSON files of
``metrics/configs/`` (installed as ``fpeval/metrics/configs/``): the Waymo community config
(``waymo_detection.json``: ``type_names`` is ``Label.Type`` in enum order) and the nuScenes
detection data (``nuscenes_detection.json``: class and attribute names, category mapping).
This leaf reads those files by location, so converters use the same lists without importing
the metric code.
"""

from __future__ import annotations

import importlib.util
import json
from functools import cache
from pathlib import Path


def config_dir() -> Path:
    """Folder of the protocol config files (found without importing ``fpeval.metrics``)."""
    spec = importlib.util.find_spec("fpeval.metrics")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("fpeval.metrics is not installed")
    return Path(list(spec.submodule_search_locations)[0]) / "configs"


@cache
def load(name: str) -> dict:
    """A config file of ``metrics/configs`` by name (``waymo_detection``, ``nuscenes_detection``)."""
    return json.loads((config_dir() / f"{name}.json").read_text())


#: The per-frame ``context.stats`` fields of Waymo ground truth fpeval keeps (frame columns of the
#: same names; v1 ``Frame.context.stats``, v2 ``stats/`` component): TIME_OF_DAY / LOCATION / WEATHER.
WAYMO_CONTEXT_STATS: tuple[str, ...] = ("time_of_day", "location", "weather")


def waymo_type_names() -> tuple[str, ...]:
    """``Label.Type`` names in enum order: ``("UNKNOWN", "VEHICLE", "PEDESTRIAN", "SIGN", "CYCLIST")``."""
    return tuple(load("waymo_detection")["type_names"])


def waymo_class_names() -> tuple[str, ...]:
    """``meta.class_names`` of every Waymo dataset: the types but UNKNOWN, so ``Label.Type = label + 1``."""
    return waymo_type_names()[1:]


def nuscenes_detection() -> dict:
    """The nuScenes detection data: ``class_names``, ``attribute_names``, category mapping, limits."""
    return load("nuscenes_detection")


def nuscenes_tracking() -> dict:
    """The nuScenes tracking config ``tracking_nips_2019`` (devkit 1.2.0): ``tracking_names``,
    ``class_range``, ``dist_th_tp``, ``min_recall``, ``num_thresholds``, ``metric_worst``..."""
    return load("tracking_nips_2019")


def nuscenes_tracking_names() -> tuple[str, ...]:
    """The seven tracking classes in the config's order (also the official tracker's list)."""
    return tuple(nuscenes_tracking()["tracking_names"])


def kitti_detection() -> dict:
    """The KITTI detection data: ``type_names`` (every label type, DontCare included), evaluated classes, rules."""
    return load("kitti_detection")
