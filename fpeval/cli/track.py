"""``fpeval track PREDS -o TRACKS``: give detections track ids with their dataset's tracker.

The tracker is the one of the predictions' dataset (:data:`fpeval.tracking.TRACKERS`); a flag the
tracker does not take is a usage error naming it.
"""

from __future__ import annotations

from pathlib import Path

import typer

from fpeval.cli.app import app
from fpeval.cli.common import Output

HELP = """Give every prediction a track id with the official tracker of its dataset.

Waymo: FastPillars' / CenterPoint's tools/waymo_tracking (greedy centre distance in the global
frame, velocity-compensated; ids per segment). The output's suffix decides its format: .npz, or
a Waymo Objects .bin (a tracking submission: object.id set).

Examples:
  fpeval track preds.npz --gt gt.npz -o tracks.npz
  fpeval track preds.bin --gt gt.npz -o tracks.bin --score-thresh 0.6
  fpeval score tracks.bin gt.bin
"""


def _max_dist(values: list[str]) -> dict[str, float]:
    out = {}
    for item in values:
        name, sep, value = item.partition("=")
        try:
            out[name.strip().upper()] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise typer.BadParameter(f"expected CLASS=METRES, got '{item}'", param_hint="--max-dist")
    return out


def track(
    ctx: typer.Context,
    preds: Path = typer.Argument(..., help="Predictions: fpeval .npz or Waymo Objects .bin."),
    output: Path = typer.Option(..., "--output", "-o", help="Where to write the tracks (.npz, or a Waymo .bin)."),
    gt: Path | None = typer.Option(None, "--gt", help="The split's ground truth (Waymo: vehicle poses, frames the predictions lack)."),
    max_age: int = typer.Option(3, "--max-age", metavar="N", help="Frames an unmatched track is kept (test.py: 3)."),
    score_thresh: float = typer.Option(0.75, "--score-thresh", metavar="S", help="Waymo: a detection opens a track above this score."),
    max_dist: list[str] = typer.Option([], "--max-dist", metavar="CLASS=M",
                                       help="Waymo: gate in metres (VEHICLE=0.8 PEDESTRIAN=0.4 CYCLIST=0.6); repeatable."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No summary on stderr."),
) -> None:
    from fpeval import api

    out = Output(json_out, quiet)
    options: dict[str, object] = {}
    for name, value in (("max_age", max_age), ("score_thresh", score_thresh), ("max_dist", max_dist)):
        if ctx.get_parameter_source(name).name != "DEFAULT":
            options[name] = _max_dist(value) if name == "max_dist" else value
    notes: list[str] = []
    try:
        tracks = api.track(preds, gt=gt, output=output, notes=notes, **options)
    except TypeError as exc:
        raise typer.BadParameter(str(exc)) from None
    info = tracks.meta.extra.get("tracking", {}) if isinstance(tracks.meta.extra, dict) else {}
    for note in notes:
        out.info(note)
    out.info(f"{tracks.num_boxes} tracked boxes, {info.get('tracks', 0)} tracks in {tracks.num_frames} frames -> {output}")
    if json_out:
        out.json({"output": str(output), "frames": tracks.num_frames, "boxes": tracks.num_boxes,
                  "tracker": info.get("tracker"), "tracks": info.get("tracks", 0), "options": info.get("options", {}),
                  "notes": notes})


track.__doc__ = HELP
app.command(name="track", help=HELP)(track)
