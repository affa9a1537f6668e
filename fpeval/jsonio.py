"""Strict JSON out: what every ``--json`` document and written JSON file goes through."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np


def to_plain(obj: Any) -> Any:
    """``obj`` with NumPy values as Python ones and NaN / infinities as None."""
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_plain(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if hasattr(obj, "__fspath__"):
        return str(obj)
    return obj


def dumps_strict(doc: Any, indent: int | None = 2) -> str:
    """JSON that strict parsers accept: NaN and infinities become null."""
    return json.dumps(to_plain(doc), indent=indent, allow_nan=False)
