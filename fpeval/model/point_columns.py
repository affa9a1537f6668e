"""What each column of a point file is (``--point-columns``) and the checks on files without it.

A spec names every column of the file, in order, e.g. ``x,y,z,intensity,time`` (a nuScenes
``.bin`` whose fifth column is the time lag of merged sweeps) or
``x,y,z,tanh(intensity),elongation,nlz`` (OpenPCDet's Waymo ``.npy``: raw intensity, elongation,
no-label-zone flag). Names: ``x``, ``y``, ``z``, ``intensity``, ``elongation``, ``time_lag``
(``time``), ``ring``, ``nlz``, and ``_`` for a column to ignore; ``tanh(NAME)`` applies tanh to
the column (Det3D and OpenPCDet give the Waymo model ``tanh(intensity)``). The model input is
then built from the names: each of the model's ``point_features`` from its column, a missing
``time_lag`` as zeros (a key frame alone), and with an ``nlz`` column only the points whose flag
is -1 are kept, as OpenPCDet's ``WaymoDataset.get_lidar`` does.

Without a spec the official loaders' rules apply (:mod:`fpeval.model.inputs`), and
:func:`column_notes` says when a file looks like something else: a nuScenes ``.bin`` whose
fifth column (the ring index, dropped by Det3D's ``read_file`` and replaced by time lag 0) is
not integral, or a Waymo model's intensity far outside tanh's range (raw intensity).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from fpeval.errors import InputError

NAMES = ("x", "y", "z", "intensity", "elongation", "time_lag", "ring", "nlz", "_")
ALIASES = {"time": "time_lag"}
_TOKEN = re.compile(r"^(?:(tanh)\((\w+)\)|(\w+))$")
#: |intensity| above this in a Waymo model's input is not tanh(intensity) (range (-1, 1))
TANH_LIMIT = 1.5


@dataclass(frozen=True)
class PointColumns:
    """A parsed spec: ``names`` (C,) one per file column, ``tanh`` (C,) whether to apply tanh."""

    names: tuple[str, ...]
    tanh: tuple[bool, ...]
    text: str

    def __str__(self) -> str:
        return self.text


def parse_point_columns(text: str | PointColumns) -> PointColumns:
    """``x,y,z,tanh(intensity),elongation`` -> :class:`PointColumns`; InputError naming the token."""
    if isinstance(text, PointColumns):
        return text
    tokens = [t.strip() for t in str(text).split(",")]
    names: list[str] = []
    tanh: list[bool] = []
    for i, token in enumerate(tokens):
        m = _TOKEN.match(token)
        name = None if m is None else ALIASES.get(m.group(2) or m.group(3), m.group(2) or m.group(3))
        if m is None or name not in NAMES:
            raise InputError(None, f"column {i + 1} '{token}' is not one of {', '.join(NAMES)} (or tanh(NAME); "
                                   "time = time_lag)", field="--point-columns")
        if m.group(1) and name in ("_", "nlz", "ring"):
            raise InputError(None, f"column {i + 1} '{token}': tanh of a column the model does not take",
                             field="--point-columns")
        if name != "_" and name in names:
            raise InputError(None, f"column {i + 1} '{token}': '{name}' is named twice", field="--point-columns")
        names.append(name)
        tanh.append(bool(m.group(1)))
    missing = [n for n in ("x", "y", "z") if n not in names]
    if missing:
        raise InputError(None, f"no column named {missing[0]} (the spec names every column of the file, in order)",
                         field="--point-columns")
    return PointColumns(tuple(names), tuple(tanh), ",".join(tokens))


def apply_point_columns(raw: np.ndarray, spec: PointColumns, point_features: tuple[str, ...] | list[str],
                        where: str | None) -> tuple[np.ndarray, int]:
    """``(points (N', F) float32 in the model's feature order, points dropped in no-label zones)``."""
    if raw.shape[1] != len(spec.names):
        raise InputError(where, f"the file has {raw.shape[1]} columns, --point-columns '{spec}' names {len(spec.names)} "
                                "(name every column, in order; '_' ignores one)")
    col = {n: i for i, n in enumerate(spec.names) if n != "_"}
    keep = None
    if "nlz" in col:
        keep = raw[:, col["nlz"]] == -1  # OpenPCDet's get_lidar: points outside no-label zones
    out = np.empty((len(raw), len(point_features)), np.float32)
    for j, feature in enumerate(point_features):
        if feature not in col:
            if feature == "time_lag":
                out[:, j] = 0.0  # a key frame alone has lag 0
                continue
            raise InputError(where, f"the model takes '{feature}' and --point-columns '{spec}' names no such column")
        values = raw[:, col[feature]].astype(np.float32)
        out[:, j] = np.tanh(values) if spec.tanh[col[feature]] else values
    if keep is None:
        return out, 0
    return np.ascontiguousarray(out[keep]), int((~keep).sum())


def column_notes(raw: np.ndarray, layout: str, point_features: tuple[str, ...] | list[str],
                 where: str) -> dict[str, str]:
    """Remarks on a point file read by the official rules (no ``--point-columns``), keyed by
    kind so a run says each once: ``raw`` is the whole file ((N, 5) for a nuScenes ``.bin``)."""
    notes: dict[str, str] = {}
    if layout == "nuscenes_bin" and "time_lag" in point_features and len(raw):
        fifth = raw[:, 4]
        fifth = fifth[np.isfinite(fifth)]
        if fifth.size and not np.array_equal(fifth, np.round(fifth)):
            notes["fifth_column"] = (
                f"{where}: column 5 of this nuScenes .bin holds fractions ({float(fifth.min()):.3f} .. "
                f"{float(fifth.max()):.3f}), not the integer ring index the layout has; as the official loader "
                "(Det3D read_file) it is dropped and the time lag is 0 (a key frame alone); if it is the time lag of "
                "merged sweeps, pass --point-columns x,y,z,intensity,time")
    if "elongation" in point_features and "intensity" in point_features and len(raw):
        i = list(point_features).index("intensity")
        column = raw[:, i] if layout != "nuscenes_bin" else raw[:, 3]
        column = column[np.isfinite(column)]
        if column.size and float(np.abs(column).max()) > TANH_LIMIT:
            hint = ",".join(["x", "y", "z", "tanh(intensity)", "elongation", *(["nlz"] if raw.shape[1] == 6 else
                                                                                 ["_"] * (raw.shape[1] - 5))])
            notes["raw_intensity"] = (
                f"{where}: intensity up to {float(np.abs(column).max()):.1f}, far outside tanh's range (-1, 1) the "
                "Waymo model takes (Det3D and OpenPCDet feed tanh(intensity)); if the file holds raw intensity "
                f"(e.g. OpenPCDet's .npy), pass --point-columns {hint}")
    return notes
