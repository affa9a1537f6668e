"""``fpeval score PREDS GT``: recognise the protocol from the files, hand over to it.

Protocol modules (``fpeval.cli.waymo``, ``fpeval.cli.nuscenes``) register a scorer with
:func:`register_scorer`; this module only parses the shared options and dispatches.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import typer

from fpeval import dataset
from fpeval.cli import app
from fpeval.cli.common import Output
from fpeval.errors import InputError


class Breakdown(str, Enum):
    none = "none"
    range = "range"


class DifficultyRule(str, Enum):
    official = "official"
    centerpoint = "centerpoint"


@dataclass(frozen=True)
class ScoreOptions:
    """Everything ``fpeval score`` was told; each protocol reads the options it knows."""

    preds: Path
    gt: Path
    out: Output
    breakdown: Breakdown = Breakdown.none
    difficulty_rule: DifficultyRule = DifficultyRule.official
    legacy_ap: bool = False
    pr_out: Path | None = None
    config: Path | None = None
    details_out: Path | None = None
    allow_missing_samples: bool = False
    workers: int = 0


Scorer = Callable[[ScoreOptions], None]
SCORERS: dict[str, Scorer] = {}


def register_scorer(protocol: str) -> Callable[[Scorer], Scorer]:
    def deco(fn: Scorer) -> Scorer:
        SCORERS[protocol] = fn
        return fn

    return deco


def sniff_protocol(path: Path) -> str | None:
    """'waymo' / 'nuscenes' / 'custom' from a file's content or type; None if unknown."""
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return dataset.load(path).meta.dataset if path.exists() else None
    if suffix == ".bin":
        return "waymo"
    if suffix == ".json":
        return "nuscenes"
    return None


def detect_protocol(preds: Path, gt: Path) -> str:
    for p in (preds, gt):
        if not p.exists():
            raise InputError(str(p), "no such file")
    gt_kind = sniff_protocol(gt)
    pred_kind = sniff_protocol(preds)
    if gt_kind is None:
        raise InputError(str(gt), "cannot tell the dataset: expected an fpeval .npz or a Waymo .bin")
    if pred_kind is None:
        raise InputError(str(preds), "cannot tell the dataset: expected .npz, Waymo .bin or nuScenes results .json")
    if gt_kind != pred_kind:
        raise InputError(str(preds), f"predictions are {pred_kind} but the ground truth is {gt_kind}")
    return gt_kind


@app.command()
def score(
    preds: Path = typer.Argument(..., help="Predictions: fpeval .npz, Waymo Objects .bin, or nuScenes results .json."),
    gt: Path = typer.Argument(..., help="Ground truth: fpeval .npz (or a Waymo Objects .bin)."),
    json_out: bool = typer.Option(False, "--json", help="Print the metrics document as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No tables or progress on stderr."),
    breakdown: Breakdown = typer.Option(Breakdown.none, help="Waymo: also report the official range shards [0,30), [30,50), [50,inf)."),
    difficulty_rule: DifficultyRule = typer.Option(DifficultyRule.official, help="Waymo: 'official' keeps labelled LEVEL_2; 'centerpoint' applies the points rule to every box, as det3d's GT export does."),
    legacy_ap: bool = typer.Option(False, "--legacy-ap", help="Waymo: the AP integration of packages <= 1.3 (used by older papers)."),
    pr_out: Path | None = typer.Option(None, help="Waymo: write precision / recall / TP / FP / FN per cutoff to this .npz."),
    config: Path | None = typer.Option(None, help="nuScenes: a detection config JSON (default detection_cvpr_2019)."),
    details_out: Path | None = typer.Option(None, help="nuScenes: write the per-class PR and TP curves (metrics_details.json)."),
    allow_missing_samples: bool = typer.Option(False, help="nuScenes: score only the samples present in the results."),
    workers: int = typer.Option(0, help="Worker processes (0 = one per core)."),
) -> None:
    """Score PREDS against GT with the official metrics of their dataset.

    Examples:
      fpeval score preds.npz gt.npz --json
      fpeval score preds.bin gt.npz --breakdown range
      fpeval score results_nusc.json gt.npz --details-out details.json
    """
    opts = ScoreOptions(
        preds=preds, gt=gt, out=Output(json_out, quiet), breakdown=breakdown,
        difficulty_rule=difficulty_rule, legacy_ap=legacy_ap, pr_out=pr_out, config=config,
        details_out=details_out, allow_missing_samples=allow_missing_samples, workers=workers,
    )
    protocol = detect_protocol(preds, gt)
    scorer = SCORERS.get(protocol)
    if scorer is None:
        raise InputError(str(gt), f"no scoring protocol for dataset '{protocol}' (known: {', '.join(sorted(SCORERS)) or 'none'})")
    scorer(opts)
