"""Synthetic nuScenes dataroots and results files, for tests, the demo and the benchmarks.

:func:`write_dataroot` writes ``<root>/<version>/*.json`` (the 13 tables the devkit's
``NuScenes(version, dataroot)`` loads) plus ``maps/*.png`` and, optionally, small LIDAR_TOP
``.pcd.bin`` point files. Scenes use official scene names so they fall into the predefined splits
(``val`` / ``train`` for ``v1.0-trainval``, ``mini_val`` / ``mini_train`` for ``v1.0-mini``).

What the data exercises (every item is something the converter or the metric must get right):

* a moving, turning ego with about 1 degree of pitch / roll and quaternions with ``w < 0``;
  every sample_data (key frames, sweeps, other sensors) has its own ego pose;
* LIDAR_TOP key frames with 8..10 sweeps between them (some scenes with lead-in sweeps before
  the first key frame, some without), calibrated sensors like the real LIDAR_TOP (yaw -90 deg);
* tracked instances with prev / next chains, chains with gaps (velocity NaN past 1.5 s / 3 s,
  including gaps of exactly 1.5 s), single-annotation instances (NaN velocity);
* zero-point boxes (lidar 0 radar 0; lidar 0 radar > 0), boxes at the class-range borders,
  bicycles / motorcycles inside and just outside bike racks, ignored categories, annotations
  with 0 or 1 attribute (optionally one with 2, to test the error), a few tilted rotations;
* ``sample_annotation`` grouped by sample, or shuffled as in the real tables.

Library code: no printing; ``progress`` is an optional callback ``advance(n_scenes)``.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fpeval.atomic import atomic_output


def _splits() -> dict[str, list[str]]:
    from fpeval.converters import nuscenes_tables

    return nuscenes_tables.predefined_splits()


# category name -> (weight, (w, l, h) mean size, max speed m/s, attribute choices)
_CATEGORIES: dict[str, tuple[float, tuple[float, float, float], float, tuple[str, ...]]] = {
    "vehicle.car": (0.36, (1.95, 4.6, 1.73), 12.0, ("vehicle.moving", "vehicle.parked", "vehicle.stopped")),
    "vehicle.truck": (0.06, (2.5, 6.9, 2.8), 10.0, ("vehicle.moving", "vehicle.parked", "vehicle.stopped")),
    "vehicle.bus.rigid": (0.015, (2.9, 11.0, 3.5), 9.0, ("vehicle.moving", "vehicle.stopped")),
    "vehicle.bus.bendy": (0.005, (2.9, 17.0, 3.5), 9.0, ("vehicle.moving", "vehicle.stopped")),
    "vehicle.trailer": (0.02, (2.9, 12.0, 3.9), 6.0, ("vehicle.moving", "vehicle.parked")),
    "vehicle.construction": (0.012, (2.8, 6.4, 3.2), 2.0, ("vehicle.moving", "vehicle.parked")),
    "human.pedestrian.adult": (0.17, (0.67, 0.73, 1.77), 1.8, ("pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down")),
    "human.pedestrian.child": (0.01, (0.5, 0.5, 1.3), 1.5, ("pedestrian.moving", "pedestrian.standing")),
    "human.pedestrian.construction_worker": (0.01, (0.7, 0.7, 1.8), 1.0, ("pedestrian.moving", "pedestrian.standing")),
    "human.pedestrian.police_officer": (0.002, (0.7, 0.7, 1.8), 1.0, ("pedestrian.moving", "pedestrian.standing")),
    "vehicle.motorcycle": (0.01, (0.8, 2.1, 1.5), 10.0, ("cycle.with_rider", "cycle.without_rider")),
    "vehicle.bicycle": (0.01, (0.6, 1.7, 1.3), 5.0, ("cycle.with_rider", "cycle.without_rider")),
    "movable_object.trafficcone": (0.08, (0.4, 0.4, 1.0), 0.0, ()),
    "movable_object.barrier": (0.12, (2.5, 0.5, 1.0), 0.0, ()),
    # ignored by the detection task
    "movable_object.debris": (0.005, (0.5, 0.9, 0.3), 0.0, ()),
    "movable_object.pushable_pullable": (0.008, (0.6, 0.7, 1.1), 1.0, ()),
    "human.pedestrian.personal_mobility": (0.002, (0.6, 1.2, 1.6), 3.0, ()),
    "human.pedestrian.stroller": (0.002, (0.6, 1.0, 1.1), 1.0, ()),
    "human.pedestrian.wheelchair": (0.001, (0.8, 1.1, 1.3), 1.0, ()),
    "vehicle.emergency.ambulance": (0.001, (2.4, 6.4, 2.5), 8.0, ("vehicle.moving", "vehicle.stopped")),
    "vehicle.emergency.police": (0.002, (2.0, 5.0, 1.8), 8.0, ("vehicle.moving", "vehicle.parked")),
    "animal": (0.001, (0.4, 0.8, 0.6), 2.0, ()),
    "static_object.bicycle_rack": (0.0, (2.5, 8.0, 1.3), 0.0, ()),
}
_ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
               "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving")
_CLASS_RANGE = {"vehicle.car": 50.0, "vehicle.truck": 50.0, "vehicle.bus.rigid": 50.0, "vehicle.trailer": 50.0,
                "vehicle.construction": 50.0, "human.pedestrian.adult": 40.0, "vehicle.motorcycle": 40.0,
                "vehicle.bicycle": 40.0, "movable_object.trafficcone": 30.0, "movable_object.barrier": 30.0}
_LOCATIONS = ("singapore-onenorth", "boston-seaport", "singapore-queenstown", "singapore-hollandvillage")
_OTHER_SENSORS = (("CAM_FRONT", "camera"), ("CAM_FRONT_RIGHT", "camera"), ("CAM_FRONT_LEFT", "camera"),
                  ("CAM_BACK", "camera"), ("CAM_BACK_LEFT", "camera"), ("CAM_BACK_RIGHT", "camera"),
                  ("RADAR_FRONT", "radar"), ("RADAR_FRONT_LEFT", "radar"), ("RADAR_FRONT_RIGHT", "radar"),
                  ("RADAR_BACK_LEFT", "radar"), ("RADAR_BACK_RIGHT", "radar"))
TABLE_NAMES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
               "scene", "sample", "sample_data", "sample_annotation", "map")


@dataclass(frozen=True)
class NuScenesSpec:
    """What to generate.

    ``scenes`` maps a predefined split name to how many of its official scene names to use
    (taken in the devkit's order, so ``{"val": 150, "train": 700}`` is full trainval).
    ``annotations_per_sample`` is the mean number of annotations per sample (all categories).
    ``sweeps`` = LIDAR_TOP sweeps between key frames (8..10 at random when None, like 20 Hz
    lidar against 2 Hz key frames). ``other_sensors`` adds the key frames of the 6 cameras and 5
    radars (each with its own ego pose), so ``sample_data`` has a realistic mix.
    ``absent_categories``: categories that get no annotation (a class without GT).
    """

    version: str = "v1.0-trainval"
    scenes: Mapping[str, int] = field(default_factory=lambda: {"val": 2, "train": 1})
    samples_per_scene: int = 10
    annotations_per_sample: int = 30
    seed: int = 0
    sweeps: int | None = None
    other_sensors: bool = False
    grouped_annotations: bool = True
    two_attributes: bool = False
    write_points: bool = False
    points_per_cloud: int = 64
    tilted_rotations: float = 0.02
    indent: int | None = None
    absent_categories: tuple[str, ...] = ()


@dataclass
class _Tokens:
    rng: np.random.Generator

    def __call__(self) -> str:
        return self.rng.bytes(16).hex()


def _quat_from_ypr(yaw: float, pitch: float, roll: float) -> list[float]:
    """[w, x, y, z] of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def _signed(q: list[float], flip: bool) -> list[float]:
    return [-v for v in q] if flip else q


def _tiny_png() -> bytes:
    """A valid 1x1 grey PNG (the devkit only asserts that map files exist; it loads them lazily)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 1, 1, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\x00\x00")) + chunk(b"IEND", b""))


class _Ego:
    """Smooth ego trajectory of one scene: position, yaw, pitch, roll as functions of time (s)."""

    def __init__(self, rng: np.random.Generator, origin: np.ndarray) -> None:
        self.origin = origin
        self.speed = rng.uniform(0.0, 12.0) if rng.random() > 0.15 else 0.0
        self.yaw0 = rng.uniform(-math.pi, math.pi)
        self.yaw_rate = rng.uniform(-0.08, 0.08)
        self.tilt = rng.uniform(0.005, 0.02, size=2)  # ~0.3..1.1 degrees
        self.phase = rng.uniform(0, 2 * math.pi, size=2)

    def yaw(self, t: float) -> float:
        return self.yaw0 + self.yaw_rate * t

    def position(self, t: float) -> np.ndarray:
        if abs(self.yaw_rate) < 1e-9:
            d = self.speed * t
            return self.origin + np.array([d * math.cos(self.yaw0), d * math.sin(self.yaw0), 0.0])
        r = self.speed / self.yaw_rate
        return self.origin + np.array([r * (math.sin(self.yaw(t)) - math.sin(self.yaw0)),
                                       -r * (math.cos(self.yaw(t)) - math.cos(self.yaw0)), 0.0])

    def pose(self, t: float, flip: bool) -> tuple[list[float], list[float]]:
        pitch = self.tilt[0] * math.sin(0.7 * t + self.phase[0])
        roll = self.tilt[1] * math.sin(1.1 * t + self.phase[1])
        p = self.position(t)
        return [float(p[0]), float(p[1]), 0.0], _signed(_quat_from_ypr(self.yaw(t), pitch, roll), flip)


def _lidar_calibration(rng: np.random.Generator) -> tuple[list[float], list[float]]:
    """Like the real LIDAR_TOP: [0.943713, 0, 1.84023], yaw about -90 deg with a small tilt."""
    t = [0.943713 + rng.normal(0, 0.01), rng.normal(0, 0.005), 1.84023 + rng.normal(0, 0.01)]
    q = _quat_from_ypr(-math.pi / 2 + rng.normal(0, 0.003), rng.normal(0, 0.01), rng.normal(0, 0.01))
    return [float(v) for v in t], [float(v) for v in q]


class _Writer:
    def __init__(self, spec: NuScenesSpec, root: Path) -> None:
        self.spec = spec
        self.root = root
        self.rng = np.random.default_rng(spec.seed)
        self.token = _Tokens(np.random.default_rng([spec.seed, 1]))
        self.tables: dict[str, list[dict]] = {name: [] for name in TABLE_NAMES}
        self.category_token: dict[str, str] = {}
        self.attribute_token: dict[str, str] = {}
        self.sensor_token: dict[str, str] = {}
        self.visibility_tokens: list[str] = []
        self.two_attribute_done = False
        self.counts = {"points_files": 0}

    # ---- static tables -------------------------------------------------------------------
    def static_tables(self) -> None:
        for name in _CATEGORIES:
            tok = self.token()
            self.category_token[name] = tok
            self.tables["category"].append({"token": tok, "name": name, "description": f"synthetic {name}"})
        for name in _ATTRIBUTES:
            tok = self.token()
            self.attribute_token[name] = tok
            self.tables["attribute"].append({"token": tok, "name": name, "description": f"synthetic {name}"})
        for level, desc in (("v0-40", "visibility of whole object is between 0 and 40%"),
                            ("v40-60", "visibility of whole object is between 40 and 60%"),
                            ("v60-80", "visibility of whole object is between 60 and 80%"),
                            ("v80-100", "visibility of whole object is between 80 and 100%")):
            tok = str(len(self.visibility_tokens) + 1)
            self.visibility_tokens.append(tok)
            self.tables["visibility"].append({"token": tok, "level": level, "description": desc})
        channels = [("LIDAR_TOP", "lidar")] + (list(_OTHER_SENSORS) if self.spec.other_sensors else [])
        for channel, modality in channels:
            tok = self.token()
            self.sensor_token[channel] = tok
            self.tables["sensor"].append({"token": tok, "channel": channel, "modality": modality})
        maps = self.root / "maps"
        maps.mkdir(parents=True, exist_ok=True)
        self.map_records = {}
        for loc in _LOCATIONS:
            tok = self.token()
            filename = f"maps/{tok}.png"
            (self.root / filename).write_bytes(_tiny_png())
            rec = {"category": "semantic_prior", "token": tok, "filename": filename, "log_tokens": []}
            self.map_records[loc] = rec
            self.tables["map"].append(rec)

    # ---- one scene -----------------------------------------------------------------------
    def scene(self, name: str, scene_index: int) -> None:
        """Write every record of one scene: log, calibrations, samples, LIDAR_TOP (and other
        sensors') sample_data with their ego poses, then the annotations."""
        spec, rng = self.spec, self.rng
        log_tok, logfile = self._log(scene_index)
        calib = self._calibrations()
        n = spec.samples_per_scene
        t0, stamps = self._timestamps(n, scene_index)
        origin = np.array([rng.uniform(300, 2000), rng.uniform(300, 2000), 0.0])
        ego = _Ego(rng, origin)
        flip_ego = bool(rng.random() < 0.5)

        def sec(ts: int) -> float:
            return (ts - t0) * 1e-6

        sample_toks = self._samples(name, scene_index, log_tok, n, stamps)
        chain = self._lidar_chain(n, stamps)
        key_pose = self._lidar_sample_data(chain, n, sample_toks, calib["LIDAR_TOP"], logfile, ego, flip_ego, sec)
        if spec.other_sensors:
            self._other_sensor_data(n, stamps, sample_toks, calib, logfile, ego, flip_ego, sec)
        self._annotations(sample_toks, stamps, key_pose, ego, sec)

    def _log(self, scene_index: int) -> tuple[str, str]:
        """Add the scene's log record, linked from its location's map; return (log token, logfile)."""
        loc = _LOCATIONS[scene_index % len(_LOCATIONS)]
        date = f"2018-{1 + scene_index % 12:02d}-{1 + scene_index % 28:02d}-{10 + scene_index % 12:02d}-{scene_index % 60:02d}-00+0800"
        logfile = f"n{15 + scene_index % 3:03d}-{date}"
        log_tok = self.token()
        self.tables["log"].append({"token": log_tok, "logfile": logfile, "vehicle": f"n{15 + scene_index % 3:03d}",
                                   "date_captured": date[:10], "location": loc})
        self.map_records[loc]["log_tokens"].append(log_tok)
        return log_tok, logfile

    def _calibrations(self) -> dict[str, str]:
        """One calibrated_sensor per sensor and scene, as in the real tables: channel -> token."""
        spec, rng = self.spec, self.rng
        calib: dict[str, str] = {}
        lt, lq = _lidar_calibration(rng)
        calib["LIDAR_TOP"] = self.token()
        self.tables["calibrated_sensor"].append({"token": calib["LIDAR_TOP"], "sensor_token": self.sensor_token["LIDAR_TOP"],
                                                 "translation": lt, "rotation": lq, "camera_intrinsic": []})
        if spec.other_sensors:
            for k, (channel, modality) in enumerate(_OTHER_SENSORS):
                calib[channel] = self.token()
                ang = 2 * math.pi * k / len(_OTHER_SENSORS)
                intr = [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]] if modality == "camera" else []
                self.tables["calibrated_sensor"].append({
                    "token": calib[channel], "sensor_token": self.sensor_token[channel],
                    "translation": [1.5 * math.cos(ang), 0.8 * math.sin(ang), 1.5],
                    "rotation": _quat_from_ypr(ang, 0.0, 0.0), "camera_intrinsic": intr})
        return calib

    def _timestamps(self, n: int, scene_index: int) -> tuple[int, list[int]]:
        """``(t0, stamps)``: the scene's start and its ``n`` key-frame timestamps (us, ints).

        Key frames every ~0.5 s; some intervals exactly 500000 us so that velocity time
        differences land exactly on the 1.5 s / 3 s limits; sometimes a dropped key frame.
        """
        rng = self.rng
        t0 = 1_530_000_000_000_000 + scene_index * 60_000_000 + int(rng.integers(0, 1_000_000))
        steps = np.where(rng.random(n) < 0.3, 500_000, rng.integers(480_000, 560_000, size=n))
        if n > 3 and rng.random() < 0.2:
            steps[rng.integers(1, n)] += 1_600_000  # a dropped key frame: a 2 s hole in the scene
        stamps = (t0 + np.concatenate([[0], np.cumsum(steps[1:])])).astype(np.int64).tolist()
        return t0, stamps

    def _samples(self, name: str, scene_index: int, log_tok: str, n: int, stamps: list[int]) -> list[str]:
        """Add the scene record and its ``n`` linked sample records; return the sample tokens."""
        scene_tok = self.token()
        sample_toks = [self.token() for _ in range(n)]
        for i, tok in enumerate(sample_toks):
            self.tables["sample"].append({"token": tok, "timestamp": stamps[i],
                                          "prev": sample_toks[i - 1] if i else "",
                                          "next": sample_toks[i + 1] if i + 1 < n else "", "scene_token": scene_tok})
        self.tables["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": n,
                                     "first_sample_token": sample_toks[0], "last_sample_token": sample_toks[-1],
                                     "name": name, "description": f"synthetic scene {scene_index}"})
        return sample_toks

    def _lidar_chain(self, n: int, stamps: list[int]) -> list[tuple[int, int, bool]]:
        """The LIDAR_TOP chain [lead-in sweeps] key0 sweeps key1 sweeps key2 ... as
        ``(timestamp, sample index, is_key_frame)``, sweeps evenly spaced between key frames."""
        spec, rng = self.spec, self.rng
        lead = int(rng.integers(0, 11)) if rng.random() < 0.6 else 0
        chain: list[tuple[int, int, bool]] = []
        for j in range(lead, 0, -1):
            chain.append((stamps[0] - 50_000 * j, 0, False))
        for i in range(n):
            if i:
                between = spec.sweeps if spec.sweeps is not None else int(rng.integers(8, 11))
                gap = stamps[i] - stamps[i - 1]
                for j in range(1, between + 1):
                    chain.append((stamps[i - 1] + gap * j // (between + 1), i, False))
            chain.append((stamps[i], i, True))
        return chain

    def _lidar_sample_data(self, chain: list[tuple[int, int, bool]], n: int, sample_toks: list[str], calib_tok: str,
                           logfile: str, ego: _Ego, flip_ego: bool,
                           sec: Callable[[int], float]) -> list[tuple[list[float], list[float]]]:
        """Add the chain's LIDAR_TOP sample_data (and point files if asked), each with its own ego
        pose; return the key-frame ego pose ``(translation [x, y, z], rotation [w, x, y, z])`` of
        each of the ``n`` samples."""
        key_pose: list[tuple[list[float], list[float]]] = [None] * n  # type: ignore[list-item]
        sd_toks = [self.token() for _ in chain]
        for k, (ts, si, key) in enumerate(chain):
            pose_tok = self.token()
            trans, rot = ego.pose(sec(ts), flip_ego)
            if key:
                key_pose[si] = (trans, rot)
            self.tables["ego_pose"].append({"token": pose_tok, "timestamp": ts, "rotation": rot, "translation": trans})
            folder = "samples" if key else "sweeps"
            filename = f"{folder}/LIDAR_TOP/{logfile}__LIDAR_TOP__{ts}.pcd.bin"
            self.tables["sample_data"].append({
                "token": sd_toks[k], "sample_token": sample_toks[si], "ego_pose_token": pose_tok,
                "calibrated_sensor_token": calib_tok, "timestamp": ts, "fileformat": "pcd",
                "is_key_frame": key, "height": 0, "width": 0, "filename": filename,
                "prev": sd_toks[k - 1] if k else "", "next": sd_toks[k + 1] if k + 1 < len(chain) else ""})
            if self.spec.write_points:
                self._points(filename)
        return key_pose

    def _other_sensor_data(self, n: int, stamps: list[int], sample_toks: list[str], calib: dict[str, str], logfile: str,
                           ego: _Ego, flip_ego: bool, sec: Callable[[int], float]) -> None:
        """Add the key frames of the 6 cameras and 5 radars (each with its own ego pose, within
        40 ms of the sample's timestamp), channel by channel."""
        rng = self.rng
        for channel, modality in _OTHER_SENSORS:
            toks = [self.token() for _ in range(n)]
            for i in range(n):
                ts = stamps[i] + int(rng.integers(-40_000, 40_000))
                pose_tok = self.token()
                trans, rot = ego.pose(sec(ts), flip_ego)
                self.tables["ego_pose"].append({"token": pose_tok, "timestamp": ts, "rotation": rot, "translation": trans})
                ext = "jpg" if modality == "camera" else "pcd"
                self.tables["sample_data"].append({
                    "token": toks[i], "sample_token": sample_toks[i], "ego_pose_token": pose_tok,
                    "calibrated_sensor_token": calib[channel], "timestamp": ts, "fileformat": ext,
                    "is_key_frame": True, "height": 900 if modality == "camera" else 0,
                    "width": 1600 if modality == "camera" else 0,
                    "filename": f"samples/{channel}/{logfile}__{channel}__{ts}.{ext}",
                    "prev": toks[i - 1] if i else "", "next": toks[i + 1] if i + 1 < n else ""})

    def _points(self, filename: str) -> None:
        """Write a small LIDAR_TOP point file: (points_per_cloud, 5) float32 [x, y, z, intensity, ring]."""
        path = self.root / filename
        path.parent.mkdir(parents=True, exist_ok=True)
        m = self.spec.points_per_cloud
        pts = np.empty((m, 5), dtype=np.float32)
        pts[:, :3] = self.rng.normal(0.0, 15.0, size=(m, 3))
        pts[:, 2] = np.abs(pts[:, 2]) * 0.1 - 1.8
        pts[:, 3] = self.rng.uniform(0, 255, size=m)
        pts[:, 4] = self.rng.integers(0, 32, size=m)
        path.write_bytes(pts.tobytes())
        self.counts["points_files"] += 1

    # ---- annotations ---------------------------------------------------------------------
    def _annotations(self, sample_toks: list[str], stamps: list[int], key_pose: list[tuple[list[float], list[float]]],
                     ego: _Ego, sec: Callable[[int], float]) -> None:
        """Annotate one scene (tracked instances, boxes at the class-range borders, a bike rack),
        give one annotation two attributes if asked, and add them, grouped by sample if asked."""
        spec = self.spec
        scene = _SceneAnnotations(self, sample_toks, stamps, key_pose, ego, sec)
        scene.tracked_instances()
        scene.range_border_boxes()
        scene.bike_rack()
        records = scene.records
        if spec.two_attributes and not self.two_attribute_done and records:
            rec = next(r for r in records if r["attribute_tokens"])
            rec["attribute_tokens"] = [self.attribute_token["vehicle.moving"], self.attribute_token["vehicle.parked"]]
            self.two_attribute_done = True

        if spec.grouped_annotations:
            records.sort(key=lambda r: r["_sample"])  # stable: generation order within a sample
        for r in records:
            del r["_sample"]
        self.tables["sample_annotation"].extend(records)

    def finish(self) -> None:
        if not self.spec.grouped_annotations:
            order = self.rng.permutation(len(self.tables["sample_annotation"]))
            anns = self.tables["sample_annotation"]
            self.tables["sample_annotation"] = [anns[i] for i in order]
            sd = self.tables["sample_data"]
            self.tables["sample_data"] = [sd[i] for i in self.rng.permutation(len(sd))]
        out = self.root / self.spec.version
        out.mkdir(parents=True, exist_ok=True)
        for name in TABLE_NAMES:
            text = json.dumps(self.tables[name], indent=self.spec.indent)
            with atomic_output(out / f"{name}.json", "w") as fh:
                fh.write(text)


class _SceneAnnotations:
    """The instances and sample_annotations of one scene, drawn from the writer's generator.

    ``records`` collects the annotations in generation order, each with its sample index as
    ``_sample``; the instance records go straight into the writer's ``instance`` table.
    ``key_pose[si]`` is the LIDAR_TOP key-frame ego pose of sample ``si``: (translation
    [x, y, z], rotation [w, x, y, z]); ``sec(ts)`` is the time (s) of timestamp ``ts`` (us) in
    the scene.
    """

    def __init__(self, writer: _Writer, sample_toks: list[str], stamps: list[int],
                 key_pose: list[tuple[list[float], list[float]]], ego: _Ego, sec: Callable[[int], float]) -> None:
        self.writer = writer
        self.spec, self.rng = writer.spec, writer.rng
        self.sample_toks, self.stamps, self.key_pose, self.ego, self.sec = sample_toks, stamps, key_pose, ego, sec
        self.n = len(sample_toks)
        self.records: list[dict] = []

    def add_instance(self, cat: str, presence: list[int], place: Callable[[int], tuple[list[float], list[float]]],
                     attr: Callable[[int], list[str]], points: Callable[[int, list[float]], tuple[int, int]],
                     size: list[float]) -> None:
        """One instance of ``cat`` annotated in the samples ``presence`` (indices), chained over
        prev / next: ``place(si)`` -> (translation, rotation), ``attr(si)`` -> attribute names,
        ``points(si, translation)`` -> (lidar, radar) point counts; ``size`` [w, l, h]."""
        w, rng = self.writer, self.rng
        inst_tok = w.token()
        toks = [w.token() for _ in presence]
        for k, si in enumerate(presence):
            trans, rot = place(si)
            lid, rad = points(si, trans)
            self.records.append({
                "token": toks[k], "sample_token": self.sample_toks[si], "instance_token": inst_tok,
                "visibility_token": w.visibility_tokens[int(rng.integers(0, 4))],
                "attribute_tokens": [w.attribute_token[a] for a in attr(si)],
                "translation": trans, "size": size, "rotation": rot,
                "prev": toks[k - 1] if k else "", "next": toks[k + 1] if k + 1 < len(presence) else "",
                "num_lidar_pts": lid, "num_radar_pts": rad, "_sample": si})
        w.tables["instance"].append({"token": inst_tok, "category_token": w.category_token[cat],
                                     "nbr_annotations": len(presence), "first_annotation_token": toks[0],
                                     "last_annotation_token": toks[-1]})

    def yaw_quat(self, yaw: float) -> list[float]:
        """[w, x, y, z] of heading ``yaw``: a few with roll / pitch, half with the sign flipped."""
        rng = self.rng
        if rng.random() < self.spec.tilted_rotations:  # a few annotations with roll / pitch
            q = _quat_from_ypr(yaw, rng.normal(0, 0.05), rng.normal(0, 0.05))
        else:
            q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        return _signed([float(v) for v in q], bool(rng.random() < 0.5))

    def default_points(self, cat: str) -> Callable[[int, list[float]], tuple[int, int]]:
        """``points(si, translation)`` for ``cat``: lidar points falling with the distance to the
        key-frame ego, radar points for some vehicles, a few boxes with 0 lidar points."""
        rng, key_pose = self.rng, self.key_pose

        def pts(si: int, trans: list[float]) -> tuple[int, int]:
            ego_t = key_pose[si][0]
            d = math.hypot(trans[0] - ego_t[0], trans[1] - ego_t[1])
            u = rng.random()
            if u < 0.06:
                return 0, 0
            if u < 0.09:
                return 0, int(rng.integers(1, 6))
            lid = int(rng.poisson(max(0.5, 3000.0 / (1.0 + d) ** 1.3)))
            rad = int(rng.integers(0, 8)) if cat.startswith("vehicle") and rng.random() < 0.5 else 0
            return lid, rad
        return pts

    def tracked_instances(self) -> None:
        """Tracked instances until there are ``annotations_per_sample`` per sample on average."""
        names = [c for c in _CATEGORIES if _CATEGORIES[c][0] > 0 and c not in self.spec.absent_categories]
        weights = np.array([_CATEGORIES[c][0] for c in names])
        weights /= weights.sum()
        target = self.spec.annotations_per_sample * self.n
        made = 0
        while made < target:
            made += self._tracked_instance(names, weights)

    def _track_presence(self) -> list[int]:
        """The sample indices of one track: mean length ~ n/2 samples, some with an occlusion gap
        (linked over prev / next all the same)."""
        rng, n = self.rng, self.n
        start = int(rng.integers(0, n))
        length = int(rng.integers(1, max(2, n - start) + 1)) if rng.random() > 0.05 else 1
        presence = list(range(start, min(n, start + length)))
        if len(presence) > 4 and rng.random() < 0.15:  # an occlusion gap linked over prev / next
            cut = int(rng.integers(1, len(presence) - 2))
            hole = int(rng.choice([2, 3, 4, 7]))
            presence = presence[:cut] + [p + hole for p in presence[cut:] if p + hole < n]
        return presence

    def _tracked_instance(self, names: list[str], weights: np.ndarray) -> int:
        """One track of a category drawn with ``weights`` ((len(names),) float64, summing to 1):
        a straight, slowly turning path from near the ego, a fixed size and attribute; returns
        its number of annotations."""
        rng, sec, stamps = self.rng, self.sec, self.stamps
        cat = names[int(rng.choice(len(names), p=weights))]
        _, mean_size, vmax, attrs = _CATEGORIES[cat]
        presence = self._track_presence()
        moving = vmax > 0 and rng.random() < 0.5
        speed = rng.uniform(0.3, vmax) if moving else 0.0
        ts0 = sec(stamps[presence[0]])
        base = self.ego.position(ts0)
        r, phi = rng.uniform(2.0, 75.0), rng.uniform(-math.pi, math.pi)
        p0 = base + np.array([r * math.cos(phi), r * math.sin(phi), rng.uniform(-0.5, 1.5)])
        heading = rng.uniform(-math.pi, math.pi)
        turn = rng.normal(0, 0.05) if moving else 0.0
        size = [float(max(0.1, s * rng.uniform(0.85, 1.15))) for s in mean_size]
        fixed_attr = list(rng.choice(attrs, size=1)) if attrs and rng.random() > 0.05 else []

        def place(si: int) -> tuple[list[float], list[float]]:
            dt = sec(stamps[si]) - ts0
            h = heading + turn * dt
            p = p0 + speed * dt * np.array([math.cos(heading), math.sin(heading), 0.0])
            return [float(v) for v in p], self.yaw_quat(h)

        def attr(si: int) -> list[str]:
            if not attrs or not fixed_attr:
                return []
            if moving and attrs[0].endswith("moving"):
                return [attrs[0]]
            return [str(fixed_attr[0])]

        self.add_instance(cat, presence, place, attr, self.default_points(cat), size)
        return len(presence)

    def range_border_boxes(self) -> None:
        """Per sample, two one-annotation boxes at the class-range borders of the LIDAR_TOP
        key-frame ego pose (exactly on, and 1e-9 / 1e-4 m inside or outside)."""
        rng, yaw_quat = self.rng, self.yaw_quat
        for si in range(self.n):
            ego_t = self.key_pose[si][0]
            for cat in rng.choice([c for c in _CLASS_RANGE if c not in self.spec.absent_categories], size=2, replace=False):
                rng_m = _CLASS_RANGE[str(cat)]
                phi = float(rng.choice([0.0, math.pi / 2, rng.uniform(-math.pi, math.pi)]))
                rr = rng_m + float(rng.choice([0.0, -1e-9, 1e-9, -1e-4, 1e-4]))
                trans = [ego_t[0] + rr * math.cos(phi), ego_t[1] + rr * math.sin(phi), 1.0]
                size = list(_CATEGORIES[str(cat)][1])
                attrs = _CATEGORIES[str(cat)][3]
                self.add_instance(str(cat), [si], lambda s, trans=trans: (trans, yaw_quat(rng.uniform(-3, 3))),
                                  lambda s, attrs=attrs: [attrs[-1]] if attrs else [],
                                  lambda s, t: (int(rng.integers(1, 50)), 0), size)

    def bike_rack(self) -> None:
        """Sometimes a bike rack from a random sample on, with bicycles / motorcycles inside it
        and just outside it (past its end, above its top)."""
        rng, n, yaw_quat, add_instance = self.rng, self.n, self.yaw_quat, self.add_instance
        if n and rng.random() < 0.7:
            first = int(rng.integers(0, n))
            presence = list(range(first, n))
            c = self.ego.position(self.sec(self.stamps[first])) + np.array([rng.uniform(-25, 25), rng.uniform(-25, 25), 0.6])
            rack_yaw = rng.uniform(-math.pi, math.pi)
            w, length, h = 2.5, 8.0, 1.3
            rack_q = [float(math.cos(rack_yaw / 2)), 0.0, 0.0, float(math.sin(rack_yaw / 2))]
            add_instance("static_object.bicycle_rack", presence, lambda s: ([float(v) for v in c], rack_q),
                         lambda s: [], lambda s, t: (int(rng.integers(0, 200)), 0), [w, length, h])
            ax = np.array([math.cos(rack_yaw), math.sin(rack_yaw), 0.0])
            ay = np.array([-math.sin(rack_yaw), math.cos(rack_yaw), 0.0])
            offsets = [(-3.0, 0.3, 0.0), (0.0, -0.5, 0.2), (3.5, 0.0, 0.0), (length / 2 + 0.05, 0.0, 0.0),
                       (0.0, 0.0, h / 2 + 0.02)]
            for k, (ox, oy, oz) in enumerate(offsets):
                cat = "vehicle.bicycle" if k % 2 == 0 else "vehicle.motorcycle"
                bc = c + ox * ax + oy * ay + np.array([0.0, 0.0, oz])
                add_instance(cat, presence, lambda s, bc=bc: ([float(v) for v in bc], yaw_quat(rack_yaw + math.pi / 2)),
                             lambda s: ["cycle.without_rider"], lambda s, t: (int(rng.integers(1, 30)), 0),
                             list(_CATEGORIES[cat][1]))


def scene_names(spec: NuScenesSpec) -> list[str]:
    """The official scene names the spec asks for, in the order they are written."""
    splits = _splits()
    names: list[str] = []
    for split, count in spec.scenes.items():
        if split not in splits:
            raise ValueError(f"unknown split '{split}'")
        pool = [s for s in splits[split] if s not in names]
        if count > len(pool):
            raise ValueError(f"split '{split}' has only {len(pool)} scenes, {count} asked")
        names.extend(pool[:count])
    return names


def write_dataroot(root: str | Path, spec: NuScenesSpec = NuScenesSpec(),
                   progress: Callable[[int], None] | None = None) -> dict[str, int]:
    """Write a synthetic nuScenes dataroot at ``root``; return the row count of every table."""
    root = Path(root)
    writer = _Writer(spec, root)
    writer.static_tables()
    for k, name in enumerate(scene_names(spec)):
        writer.scene(name, k)
        if progress is not None:
            progress(1)
    writer.finish()
    counts = {name: len(rows) for name, rows in writer.tables.items()}
    counts.update(writer.counts)
    return counts


# ---- predictions ---------------------------------------------------------------------------
@dataclass(frozen=True)
class ResultsSpec:
    """A results JSON made from converted ground truth (an fpeval Dataset of kind gt).

    ``recall``: share of GT boxes copied; ``center_sigma`` (m), ``size_sigma`` (relative),
    ``yaw_sigma`` (rad), ``velocity_sigma`` (m/s): Gaussian noise (0 = exact copies);
    ``false_positives``: mean extra boxes per sample; ``score_decimals``: scores rounded to that
    many decimals (creates ties; None = float32 round trip only); ``num_pts``: "none", "some"
    or "all" boxes carry num_pts; ``shuffle_samples``: random results key order;
    ``nan_velocity``: share of boxes with NaN velocity; ``wrong_attribute``: share with a
    wrong attribute; ``tilt``: roll / pitch (rad) added to predicted quaternions.
    """

    seed: int = 0
    recall: float = 0.9
    center_sigma: float = 0.3
    size_sigma: float = 0.05
    yaw_sigma: float = 0.1
    velocity_sigma: float = 0.5
    false_positives: float = 5.0
    score_decimals: int | None = 2
    num_pts: str = "none"
    shuffle_samples: bool = True
    nan_velocity: float = 0.05
    wrong_attribute: float = 0.1
    tilt: float = 0.0
    max_boxes_per_sample: int = 500


def synthetic_results(gt, spec: ResultsSpec = ResultsSpec()) -> dict:
    """A results document ``{"meta": ..., "results": {sample_token: [box, ...]}}`` from ``gt``.

    ``gt`` is a converted nuScenes ground-truth :class:`fpeval.dataset.Dataset`.
    """
    rng = np.random.default_rng(spec.seed)
    classes = list(gt.meta.class_names)
    attrs = list(gt.meta.attribute_names)
    rel_attrs = {c: [a for a in attrs if a.startswith({"pedestrian": "pedestrian", "bicycle": "cycle",
                                                         "motorcycle": "cycle"}.get(c, "vehicle"))]
                 for c in classes}
    for c in ("traffic_cone", "barrier"):
        rel_attrs[c] = []
    rot = gt.boxes["rotation"]
    results: dict[str, list[dict]] = {}
    order = rng.permutation(gt.num_frames) if spec.shuffle_samples else np.arange(gt.num_frames)
    ego_xy = gt.frames["ego_pose"][:, :2, 3]
    for f in order.tolist():
        token = str(gt.frame_id[f])
        boxes: list[dict] = []
        sl = gt.frame_boxes(f)
        for i in range(sl.start, sl.stop):
            if rng.random() > spec.recall:
                continue
            c = int(gt.label[i])
            t = gt.center[i] + np.array([rng.normal(0, spec.center_sigma), rng.normal(0, spec.center_sigma), rng.normal(0, spec.center_sigma / 3)]) \
                if spec.center_sigma else gt.center[i].copy()
            lwh = gt.size[i] * (1 + rng.normal(0, spec.size_sigma, 3)) if spec.size_sigma else gt.size[i].copy()
            lwh = np.maximum(lwh, 0.05)
            q = rot[i].tolist()
            if spec.yaw_sigma or spec.tilt:
                yaw = float(gt.yaw[i]) + rng.normal(0, spec.yaw_sigma)
                q = _quat_from_ypr(yaw, rng.normal(0, spec.tilt) if spec.tilt else 0.0, rng.normal(0, spec.tilt) if spec.tilt else 0.0)
                q = _signed(q, bool(rng.random() < 0.5))
            v = gt.boxes["velocity"][i].copy()
            v = np.where(np.isnan(v), 0.0, v) + (rng.normal(0, spec.velocity_sigma, 2) if spec.velocity_sigma else 0.0)
            if rng.random() < spec.nan_velocity:
                v = np.array([np.nan, np.nan])
            a = int(gt.boxes["attribute"][i])
            name = attrs[a] if a >= 0 else (rel_attrs[classes[c]][0] if rel_attrs[classes[c]] else "")
            if rel_attrs[classes[c]] and rng.random() < spec.wrong_attribute:
                name = str(rng.choice(rel_attrs[classes[c]]))
            score = float(np.clip(rng.beta(5, 2) - 0.3 * np.linalg.norm(t[:2] - gt.center[i][:2]), 0.0, 1.0))
            boxes.append(_box(token, t, lwh, q, v, classes[c], score, name, spec, rng, int(gt.boxes["num_points"][i]) + max(0, int(gt.boxes["num_radar_points"][i]))))
        n_fp = int(rng.poisson(spec.false_positives))
        for _ in range(n_fp):
            c = int(rng.integers(0, len(classes)))
            r, phi = rng.uniform(0, 55), rng.uniform(-math.pi, math.pi)
            t = np.array([ego_xy[f, 0] + r * math.cos(phi), ego_xy[f, 1] + r * math.sin(phi), rng.uniform(0, 2)])
            lwh = np.array([rng.uniform(0.4, 6), rng.uniform(0.4, 2.5), rng.uniform(0.8, 3)])
            q = _signed(_quat_from_ypr(rng.uniform(-math.pi, math.pi), 0.0, 0.0), bool(rng.random() < 0.5))
            v = rng.normal(0, 2, 2)
            name = str(rng.choice(rel_attrs[classes[c]])) if rel_attrs[classes[c]] else ""
            boxes.append(_box(token, t, lwh, q, v, classes[c], float(rng.beta(2, 5)), name, spec, rng, int(rng.integers(0, 50))))
        order_boxes = rng.permutation(len(boxes))
        results[token] = [boxes[k] for k in order_boxes][: spec.max_boxes_per_sample]
    return {"meta": {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
                     "use_external": False}, "results": results}


def _box(token, t, lwh, q, v, name, score, attr, spec: ResultsSpec, rng, num_pts: int) -> dict:
    score = float(np.float32(score))
    if spec.score_decimals is not None:
        score = round(score, spec.score_decimals)
    box = {"sample_token": token, "translation": [float(x) for x in t],
           "size": [float(lwh[1]), float(lwh[0]), float(lwh[2])], "rotation": [float(x) for x in q],
           "velocity": [float(x) for x in v], "detection_name": name, "detection_score": score,
           "attribute_name": attr}
    if spec.num_pts == "all" or (spec.num_pts == "some" and rng.random() < 0.5):
        box["num_pts"] = int(num_pts)
    return box


def write_results(path: str | Path, doc: dict) -> None:
    """Write a results document as the devkit does (``json.dump``: NaN written as ``NaN``)."""
    with atomic_output(path, "w") as fh:
        fh.write(json.dumps(doc))


# ---- tracking results ----------------------------------------------------------------------
@dataclass(frozen=True)
class TrackingResultsSpec:
    """A tracking results JSON made from converted ground truth (kind gt, with instance tokens).

    Per GT track of a tracking class: kept with probability ``track_recall``; each of its boxes
    detected with ``recall`` (holes make the devkit interpolate, fragmentations, LGD);
    ``switch_rate``: chance per detected box that the predicted id changes to a fresh one (ID
    switches); ``swap_rate``: chance per sample that two tracks of one class exchange ids;
    ``false_tracks``: mean spurious tracks per scene (1..6 samples long, some of classes without
    GT), ``center_sigma`` (m) noise; scores: a per-track level plus ``score_sigma`` per box,
    rounded to ``score_decimals`` (ties; None = unrounded); ``int_ids``: tracking ids written as
    JSON integers; ``shuffle_samples``: random results key order.
    """

    seed: int = 0
    track_recall: float = 0.9
    recall: float = 0.85
    switch_rate: float = 0.03
    swap_rate: float = 0.05
    false_tracks: float = 4.0
    center_sigma: float = 0.3
    score_sigma: float = 0.1
    score_decimals: int | None = None
    int_ids: bool = False
    shuffle_samples: bool = True
    classes_without_gt: bool = True


def synthetic_tracking_results(gt, spec: TrackingResultsSpec = TrackingResultsSpec()) -> dict:
    """``{"meta": ..., "results": {sample_token: [tracking box, ...]}}`` from ``gt``."""
    from fpeval.protocol_data import nuscenes_tracking_names

    rng = np.random.default_rng(spec.seed)
    names = set(nuscenes_tracking_names())
    classes = list(gt.meta.class_names)
    b = gt.boxes
    scene = gt.frames["scene_name"]
    results: dict[str, list[dict]] = {t: [] for t in gt.frame_id.tolist()}
    next_id = [0]

    def fresh() -> str:
        next_id[0] += 1
        return str(next_id[0])

    def write(tok: str, center, wlh, rot, vel, name: str, tid: str, score: float) -> None:
        s = float(np.round(score, spec.score_decimals)) if spec.score_decimals is not None else float(score)
        results[tok].append({"sample_token": tok, "translation": [float(x) for x in center],
                             "size": [float(x) for x in wlh], "rotation": [float(x) for x in rot],
                             "velocity": [float(x) if x == x else 0.0 for x in vel],
                             "tracking_id": int(tid) if spec.int_ids else tid, "tracking_name": name,
                             "tracking_score": s})

    present = {classes[int(c)] for c in b["label"].tolist()}
    for sc in dict.fromkeys(scene.tolist()):
        rows = np.flatnonzero(scene == sc)
        rows = rows[np.argsort(gt.frames["timestamp_us"][rows], kind="stable")]
        tracks: dict[str, list[tuple[int, int]]] = {}
        for f in rows.tolist():
            for i in range(int(gt.frame_offsets[f]), int(gt.frame_offsets[f + 1])):
                if classes[int(b["label"][i])] in names:
                    tracks.setdefault(str(b["track_id"][i]), []).append((f, i))
        pred_id = {inst: fresh() for inst in tracks}
        level = {inst: rng.uniform(0.2, 0.95) for inst in tracks}
        kept = {inst for inst in tracks if rng.random() < spec.track_recall}
        by_frame: dict[int, list[tuple[str, int]]] = {}
        for inst, seq in tracks.items():
            for f, i in seq:
                by_frame.setdefault(f, []).append((inst, i))
        for f in rows.tolist():
            tok = str(gt.frame_id[f])
            here = [(inst, i) for inst, i in by_frame.get(f, []) if inst in kept]
            if len(here) >= 2 and rng.random() < spec.swap_rate:
                (a, ia), (c, ic) = here[0], here[1]
                if b["label"][ia] == b["label"][ic]:
                    pred_id[a], pred_id[c] = pred_id[c], pred_id[a]
            for inst, i in here:
                if rng.random() > spec.recall:
                    continue
                if rng.random() < spec.switch_rate:
                    pred_id[inst] = fresh()
                s = b["size"][i]
                rot = b["rotation"][i] if "rotation" in b else [1.0, 0.0, 0.0, 0.0]
                write(tok, b["center"][i] + np.r_[rng.normal(0, spec.center_sigma, 2), 0.0], [s[1], s[0], s[2]], rot,
                      b["velocity"][i], classes[int(b["label"][i])], pred_id[inst],
                      level[inst] + rng.normal(0, spec.score_sigma))
        # spurious tracks (some of classes absent from the GT)
        ego = gt.frames["ego_pose"][rows, :3, 3]
        absent = sorted(names - present) if spec.classes_without_gt else []
        for _ in range(int(rng.poisson(spec.false_tracks))):
            start = int(rng.integers(0, len(rows)))
            length = int(rng.integers(1, 7))
            pool = absent if absent and rng.random() < 0.4 else sorted(names)
            name = pool[int(rng.integers(0, len(pool)))]
            tid = fresh()
            offset = rng.uniform(-30, 30, 2)
            score = rng.uniform(0.05, 0.6)
            for k in range(start, min(start + length, len(rows))):
                c = np.r_[ego[k, :2] + offset + rng.normal(0, 0.2, 2), 1.0]
                write(str(gt.frame_id[rows[k]]), c, [1.9, 4.5, 1.6], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0], name, tid,
                      score + rng.normal(0, spec.score_sigma))
    keys = list(results)
    if spec.shuffle_samples:
        rng.shuffle(keys)
    meta = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}
    return {"meta": meta, "results": {k: results[k] for k in keys}}
