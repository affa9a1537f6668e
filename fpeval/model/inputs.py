"""Model input: point files and the official multi-sweep nuScenes cloud.

* nuScenes ``.bin``: float32, 5 values per point (x, y, z, intensity 0-255, ring index); the
  official ``read_file`` keeps the first 4.
* ``.npy``: an (N, C) float array (float16 / 32 / 64), cast to float32; integer, bool or
  object arrays and empty files are refused (no silent cast).
* an empty file, or a ``.bin`` whose byte size is not a whole number of points, is refused.
* ``.pkl``: a Det3D Waymo frame pickle (``waymo_converter.py``'s ``lidar/seq_i_frame_j.pkl``),
  read with the restricted unpickler (:mod:`fpeval.torchpickle`: NumPy arrays and dicts, no
  code); ``lidars.points_xyz`` (N, 3) and ``lidars.points_feature`` (N, 2) become ``x, y, z,
  tanh(intensity), elongation`` as Det3D's ``read_single_waymo`` builds them (vehicle frame).
* multi-sweep (``det3d/datasets/pipelines/loading.py``): the key frame with time lag 0, then each
  previous sweep with points of |x| < 1 m **and** |y| < 1 m removed (in the sweep's own frame,
  before the move: ``remove_close``), moved into the key frame's lidar frame with
  ``sweep_to_lidar`` (a float64 product written back into float32) and its time lag appended.
  When a frame has fewer sweeps than the model takes, det3d's info builder pads the list: with
  the key frame itself (lag 0, close points removed) when there is none, then with copies of the
  last sweep; this is reproduced. The official loader draws the sweeps in a random order; only
  fp32 summation order inside MAPE depends on it, so sweeps are taken newest first.

Non-finite points (NaN / inf in any column) are dropped and counted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fpeval import filetype
from fpeval.errors import InputError

if TYPE_CHECKING:
    from fpeval.model.point_columns import PointColumns

NUSCENES_BIN_COLUMNS = 5
POINT_SUFFIXES = (".bin", ".npy", ".pkl")


@dataclass
class PointCloud:
    """One model input: ``points`` (N, C) float32, ``dropped`` (count of non-finite rows
    removed), ``notes`` (remarks on the file, keyed by kind: :func:`~fpeval.model.point_columns.column_notes`)."""

    points: np.ndarray
    dropped: int = 0
    notes: dict[str, str] = field(default_factory=dict)


def read_point_file(path: str | Path, columns: int = 4) -> np.ndarray:
    """Raw points of one file, float32.

    ``.bin``: nuScenes layout, (N, 5) float32 -> first ``columns`` columns (x, y, z, intensity).
    ``.npy``: (N, C) array, returned whole. ``.pkl``: a Det3D Waymo frame pickle -> (N, 5).
    """
    p = Path(path)
    suffix = p.suffix.lower()
    try:
        if suffix == ".bin":
            point_bytes = NUSCENES_BIN_COLUMNS * 4
            size = p.stat().st_size
            if size == 0:
                raise InputError(str(p), f"empty point file (0 bytes; a nuScenes .bin holds {NUSCENES_BIN_COLUMNS} float32 = {point_bytes} bytes per point)")
            if size % point_bytes:
                raise InputError(str(p), f"{size} bytes is not a whole number of {NUSCENES_BIN_COLUMNS}-float32 points "
                                         f"({point_bytes} bytes each; nuScenes .bin layout)")
            raw = np.fromfile(p, dtype="<f4")
            return raw.reshape(-1, NUSCENES_BIN_COLUMNS)[:, :columns].astype(np.float32)
        if suffix == ".npy":
            kind = filetype.guess(filetype.read_head(p, what="point file"))
            if kind != "npy":
                raise InputError(str(p), f"not a .npy array ({filetype.DESCRIPTIONS[kind]})")
            arr = np.load(p, allow_pickle=False)
        elif suffix == ".pkl":
            return read_det3d_waymo_pickle(p)
        else:
            raise InputError(str(p), f"unsupported point file type '{suffix}' (use .bin, .npy or a Det3D .pkl)")
    except FileNotFoundError:
        raise InputError(str(p), "no such point file") from None
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(str(p), f"cannot read points ({type(exc).__name__}: {exc})") from None
    if arr.ndim != 2 or arr.dtype.kind != "f":
        raise InputError(str(p), f"expected an (N, C) float array (float32 or float64), got shape {arr.shape} dtype {arr.dtype}")
    if len(arr) == 0:
        raise InputError(str(p), f"empty point file (shape {arr.shape}: no points)")
    return arr.astype(np.float32)


def read_det3d_waymo_pickle(path: Path) -> np.ndarray:
    """A Det3D Waymo frame pickle -> (N, 5) float32 ``x, y, z, tanh(intensity), elongation``."""
    from fpeval.det3d_boxes import det3d_waymo_points
    from fpeval.torchpickle import load

    obj = load(str(path), InputError, what="Det3D point pickle")
    lidars = obj.get("lidars") if isinstance(obj, dict) else None
    if not isinstance(lidars, dict):
        raise InputError(str(path), "not a Det3D Waymo frame pickle (no 'lidars' dict)", field="lidars")
    arrays = {}
    for key, width in (("points_xyz", 3), ("points_feature", 2)):
        a = lidars.get(key)
        if not isinstance(a, np.ndarray) or a.ndim != 2 or a.shape[1] < width or a.dtype.kind not in "fiu":
            got = f"shape {a.shape} dtype {a.dtype}" if isinstance(a, np.ndarray) else type(a).__name__
            raise InputError(str(path), f"expected an (N, {width}) numeric array, got {got}", field=f"lidars.{key}")
        arrays[key] = a[:, :width]
    if len(arrays["points_xyz"]) != len(arrays["points_feature"]):
        raise InputError(str(path), f"points_xyz has {len(arrays['points_xyz'])} rows, points_feature {len(arrays['points_feature'])}", field="lidars")
    return det3d_waymo_points(arrays["points_xyz"], arrays["points_feature"])


def fit_columns(pts: np.ndarray, point_features: tuple[str, ...] | list[str], where: str | None) -> PointCloud:
    """Points as the model's input: a zero ``time_lag`` appended when that is the one column
    missing (a single key frame has lag 0); otherwise exactly the model's columns."""
    num_features = len(point_features)
    if pts.shape[1] == num_features - 1 and point_features[-1] == "time_lag":
        pts = np.concatenate([pts, np.zeros((len(pts), 1), np.float32)], axis=1)
    if pts.shape[1] != num_features:
        raise InputError(where, f"points have {pts.shape[1]} columns, the model takes {num_features} "
                                f"({', '.join(point_features)}); --point-columns names what each column of the file is, "
                                "e.g. x,y,z,tanh(intensity),elongation,nlz for OpenPCDet's Waymo .npy")
    return drop_non_finite(np.ascontiguousarray(pts, dtype=np.float32))


def drop_non_finite(points: np.ndarray) -> PointCloud:
    """Remove rows with NaN / inf in any column."""
    ok = np.isfinite(points).all(axis=1)
    if ok.all():
        return PointCloud(points, 0)
    return PointCloud(np.ascontiguousarray(points[ok]), int((~ok).sum()))


def single_frame_cloud(path: str | Path, point_features: tuple[str, ...] | list[str],
                       columns: PointColumns | str | None = None) -> PointCloud:
    """A point file as model input with the columns ``point_features``.

    Without ``columns``: a nuScenes ``.bin`` gives x, y, z, intensity. When the model's last
    column is ``time_lag`` and the file has one column fewer, a zero time lag is appended (a
    single key frame has lag 0). Otherwise the file must have exactly the model's columns.
    ``notes`` says when the file looks otherwise (:func:`~fpeval.model.point_columns.column_notes`).
    ``columns``: what each column of the file is (:mod:`fpeval.model.point_columns`).
    """
    from fpeval.model.point_columns import apply_point_columns, column_notes, parse_point_columns

    p = Path(path)
    whole = p.suffix.lower() == ".bin"
    raw = read_point_file(p, NUSCENES_BIN_COLUMNS) if whole else read_point_file(p)
    if columns is not None:
        points, _ = apply_point_columns(raw, parse_point_columns(columns), point_features, str(p))
        return drop_non_finite(points)
    notes = column_notes(raw, "nuscenes_bin" if whole else "array", point_features, str(p))
    cloud = fit_columns(raw[:, :4] if whole else raw, point_features, str(p))
    cloud.notes = notes
    return cloud


def remove_close(points: np.ndarray, radius: float = 1.0) -> np.ndarray:
    """det3d ``remove_close``: drop points with |x| < radius and |y| < radius."""
    close = (np.abs(points[:, 0]) < radius) & (np.abs(points[:, 1]) < radius)
    return points[~close]


def transform_points(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """xyz <- (matrix @ [xyz; 1])[:3] in float64, written back into a float32 copy."""
    out = points.copy()
    xyz1 = np.vstack([points[:, :3].T.astype(np.float64), np.ones(len(points))])
    out[:, :3] = (np.asarray(matrix, dtype=np.float64) @ xyz1)[:3].T
    return out


def multi_sweep_cloud(key_path: str | Path, sweeps: list[tuple[str | Path, np.ndarray, float]],
                      nsweeps: int) -> PointCloud:
    """The official nuScenes model input: key frame + ``nsweeps - 1`` sweeps, time lag appended.

    sweeps: ``(path, sweep_to_lidar (4, 4), time_lag)`` newest first. Returns (N, 5) float32.
    """
    key = read_point_file(key_path)
    parts = [key]
    lags = [np.zeros(len(key))]
    entries: list[tuple[np.ndarray, np.ndarray | None, float]] = []
    cache: dict[str, np.ndarray] = {}

    def read(path: str | Path) -> np.ndarray:
        k = str(path)
        if k not in cache:
            cache[k] = read_point_file(path)
        return cache[k]

    for path, matrix, lag in sweeps[: nsweeps - 1]:
        entries.append((read(path), matrix, float(lag)))
    if nsweeps > 1 and len(entries) < nsweeps - 1:
        # det3d's info builder: the key frame itself (no transform, lag 0), then repeats of the last
        if not entries:
            entries.append((key, None, 0.0))
        while len(entries) < nsweeps - 1:
            entries.append(entries[-1])
    for pts, matrix, lag in entries:
        pts = remove_close(pts)
        if matrix is not None:
            pts = transform_points(pts, matrix)
        parts.append(pts)
        lags.append(np.full(len(pts), lag))
    points = np.concatenate(parts, axis=0)
    times = np.concatenate(lags).astype(np.float32)
    return drop_non_finite(np.ascontiguousarray(np.hstack([points, times[:, None]]), dtype=np.float32))


def list_point_files(paths: list[Path]) -> list[Path]:
    """Expand folders into their .bin / .npy files (sorted by name); keep files as given."""
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in POINT_SUFFIXES and q.is_file())
            if not found:
                raise InputError(str(p), "folder holds no .bin, .npy or .pkl point files")
            out.extend(found)
        elif p.exists():
            out.append(p)
        else:
            raise InputError(str(p), "no such point file or folder")
    return out
