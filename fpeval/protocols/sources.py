"""One side of a scoring call given in memory: a :class:`Dataset` or a dict of arrays."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from fpeval import arrays, dataset
from fpeval.dataset import Dataset
from fpeval.errors import InputError


def dataset_from_source(source: Dataset | Mapping[str, Any], gt: Dataset | None, name: str) -> tuple[Dataset, str]:
    """``(dataset, name for messages)``; validated as a file would be.

    A dict is either the members of an fpeval .npz or, with ``gt`` given, per-box predictions
    (:mod:`fpeval.arrays`).
    """
    if isinstance(source, Dataset):
        source_name = source.meta.source or name
        dataset.validate(source, source_name)
        return source, source_name
    if isinstance(source, Mapping):
        if arrays.is_members(source):
            return arrays.from_members(source, name), name
        if gt is None:
            raise InputError(name, "a dict of arrays for the ground truth must hold the .npz members, 'meta' included", field="meta")
        return arrays.predictions_from_arrays(source, gt, name), name
    raise InputError(name, f"expected a path, an fpeval Dataset or a dict of arrays, got {type(source).__name__}")
