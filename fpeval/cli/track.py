"""``fpeval track PREDS -o TRACKS``: give detections track ids with their dataset's tracker."""

from __future__ import annotations

from pathlib import Path

import typer

from fpeval.cli.app import app
from fpeval.cli.common import Output, require_output

HELP = """Track PREDS (detections) with the official tracker of their dataset; write them with track ids.

Waymo: the FastPillars / CenterPoint tracker (greedy centre distance in the global frame,
velocity-compensated; ids per segment). The output's suffix decides its format: .npz, or a
Waymo Objects .bin (a tracking submission: object.id set).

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


@app.command("track", help=HELP)
def track_cmd(
    preds: Path = typer.Argument(..., help="Detections: fpeval .npz or Waymo Objects .bin."),
    output: Path | None = typer.Option(None, "--output", "-o", help="Where to write the tracks (.npz or Waymo .bin)."),
    gt: Path | None = typer.Option(None, "--gt", help="Ground truth (.npz from the segments): vehicle poses and the frames the detections lack."),
    max_age: int = typer.Option(3, "--max-age", min=0, help="Frames a track survives unseen (official test.py default)."),
    score_thresh: float = typer.Option(0.75, "--score-thresh", help="A detection opens a new track above this score."),
    max_dist: list[str] = typer.Option([], "--max-dist", metavar="CLASS=M",
                                       help="Per-class gate in metres (default VEHICLE=0.8 PEDESTRIAN=0.4 CYCLIST=0.6); repeatable."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No summary on stderr."),
) -> None:
    from fpeval import dataset
    from fpeval.api import track

    out_path = require_output(output, None)
    out = Output(json_out, quiet)
    notes: list[str] = []
    tracks = track(preds, gt, notes=notes, max_age=max_age, score_thresh=score_thresh, max_dist=_max_dist(max_dist))
    if out_path.suffix.lower() == ".bin":
        from fpeval.converters.waymo_objects import write_objects

        files = [str(f) for f in write_objects(tracks, out_path, source=str(preds))]
    else:
        dataset.save(tracks, out_path)
        files = [str(out_path)]
    info = tracks.meta.extra.get("tracking", {})
    for note in notes:
        out.info(note)
    out.info(f"{tracks.num_boxes} tracked boxes, {info.get('tracks', 0)} tracks in {tracks.num_frames} frames -> {', '.join(files)}")
    if json_out:
        out.json({"input": str(preds), "files": files, "boxes": tracks.num_boxes, "tracks": info.get("tracks", 0),
                  "frames": tracks.num_frames, "options": info.get("options", {}), "notes": notes})
