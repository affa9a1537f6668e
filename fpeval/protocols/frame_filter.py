"""``--frames with-predictions``: score only the GT frames that have predictions (non-official).

For development on a subset of a split: the official numbers score every GT frame, so a run on
part of the frames counts every other GT as missed. This filter keeps the GT frames with at
least one prediction box; every protocol that offers it labels its output non-official.
"""

from __future__ import annotations

import numpy as np

from fpeval.dataset import Dataset

FRAMES_CHOICES = ("all", "with-predictions")
FRAMES_HELP = ("'with-predictions' scores only the GT frames with at least one prediction "
               "(non-official, for development on a subset; labelled so in the table and JSON).")


def frames_with_predictions(gt: Dataset, pred: Dataset) -> tuple[Dataset, Dataset, dict[str, int]]:
    """GT and predictions restricted to the frames with at least one prediction box (a
    prediction frame without boxes adds nothing), and counts ``{"gt_frames": F,
    "gt_frames_kept": kept, "gt_boxes_dropped": n}``."""
    has_boxes = np.diff(pred.frame_offsets) > 0
    with_boxes = set(pred.frame_id[has_boxes].tolist())
    keep = np.array([f in with_boxes for f in gt.frame_id.tolist()], dtype=bool)
    out = gt.select_frames(keep)
    return out, pred.select_frames(has_boxes), {"gt_frames": gt.num_frames, "gt_frames_kept": int(keep.sum()),
                                                "gt_boxes_dropped": gt.num_boxes - out.num_boxes}


def frames_note(counts: dict[str, int]) -> str:
    return (f"non-official: --frames with-predictions scored only the {counts['gt_frames_kept']} of "
            f"{counts['gt_frames']} GT frames that have predictions ({counts['gt_boxes_dropped']} GT boxes "
            "of the other frames left out)")
