"""``fpeval track PREDS -o TRACKS`` and ``fpeval export nuscenes-tracking``.

The tracker is the one of the predictions' dataset (:data:`fpeval.tracking.TRACKERS`); flags a
tracker does not take are usage errors naming it.
"""

from __future__ import annotations

from pathlib import Path

import typer

from fpeval import dataset
from fpeval.cli.app import app, export_app
from fpeval.cli.common import Output

HELP = """Give every prediction a track id with the official tracker of its dataset.

nuScenes: FastPillars' / CenterPoint's tools/nusc_tracking (greedy, velocity-compensated; --hungarian
for the min-cost assignment, CenterPoint's scipy call; --max-age, default 3 as pub_test.py). Samples are
taken per scene in timestamp order; boxes of non-tracking classes are dropped.

Waymo: FastPillars' / CenterPoint's tools/waymo_tracking (greedy centre distance in the global
frame, velocity-compensated; ids per segment; --score-thresh, --max-dist).

PREDS: an fpeval predictions .npz (e.g. from fpeval infer), a Waymo Objects .bin, a nuScenes
results .json or a Det3D prediction.pkl (the last two need --gt). The output's suffix decides its
format: .npz, or the dataset's official file (a Waymo Objects .bin with object.id set).

Examples:
  fpeval track preds.npz --gt gt.npz -o tracks.npz
  fpeval export nuscenes-tracking tracks.npz --gt gt.npz -o tracking.json
  fpeval score tracking.json gt.npz
  fpeval track preds.bin --gt gt.npz -o tracks.bin --score-thresh 0.6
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
    preds: Path = typer.Argument(..., help="Predictions: fpeval .npz, Waymo .bin, nuScenes results .json or prediction.pkl."),
    output: Path = typer.Option(..., "--output", "-o", help="Where to write the tracks (.npz, or a Waymo .bin)."),
    gt: Path | None = typer.Option(None, "--gt", help="The split's ground truth (scenes, timestamps, Waymo poses; needed for .json / .pkl)."),
    hungarian: bool = typer.Option(False, "--hungarian", help="nuScenes: min-cost assignment instead of greedy."),
    max_age: int = typer.Option(3, "--max-age", metavar="N", help="Frames an unmatched track is kept (pub_test.py, test.py: 3)."),
    score_thresh: float = typer.Option(0.75, "--score-thresh", metavar="S", help="Waymo: a detection opens a track above this score."),
    max_dist: list[str] = typer.Option([], "--max-dist", metavar="CLASS=M",
                                       help="Waymo: gate in metres (VEHICLE=0.8 PEDESTRIAN=0.4 CYCLIST=0.6); repeatable."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No table on stderr."),
) -> None:
    from fpeval import api

    out = Output(json_out, quiet)
    options: dict[str, object] = {}
    given = (("hungarian", hungarian), ("max_age", max_age), ("score_thresh", score_thresh), ("max_dist", max_dist))
    for name, value in given:
        if ctx.get_parameter_source(name).name != "DEFAULT":
            options[name] = _max_dist(value) if name == "max_dist" else value
    notes: list[str] = []
    try:
        tracks = api.track(preds, gt=gt, output=output, notes=notes, **options)
    except TypeError as exc:
        raise typer.BadParameter(str(exc)) from None
    info = tracks.meta.extra.get("tracking", {}) if isinstance(tracks.meta.extra, dict) else {}
    ids = {(s, t) for s, t in zip(tracks.box_frame_index().tolist(), tracks.boxes["track_id"].tolist(), strict=True)}
    summary = {"output": str(output), "frames": tracks.num_frames, "boxes": tracks.num_boxes,
               "tracker": info.get("tracker"), **{k: v for k, v in info.items() if k != "tracker"},
               "track_ids": len({t for _, t in ids}), "tracks": info.get("tracks", 0), "notes": notes}
    for note in notes:
        out.info(note)
    out.summary(f"{preds} -> {output}", summary)


track.__doc__ = HELP
app.command(name="track", help=HELP)(track)


@export_app.command("nuscenes-tracking")
def export_nuscenes_tracking(
    tracks: Path = typer.Argument(..., help="nuScenes tracks .npz (from fpeval track)."),
    output: Path = typer.Option(..., "--output", "-o", help="Tracking results JSON to write (the devkit's format)."),
    gt: Path | None = typer.Option(None, "--gt", help="Ground truth of the split: samples without tracks are written as []."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No message on stderr."),
) -> None:
    """Write tracks as a nuScenes tracking results JSON (tracking_id, tracking_name, tracking_score).

    Example: fpeval export nuscenes-tracking tracks.npz --gt val_gt.npz -o tracking_results.json
    """
    from fpeval.converters import nuscenes_tracking_results as ntr

    out = Output(json_out, quiet)
    ds = dataset.load(tracks)
    gt_ds = dataset.load(gt) if gt is not None else None
    doc = ntr.tracking_document(ds, gt_ds, name=str(tracks))
    ntr.write_tracking_results(doc, output)
    out.info(f"wrote {output}: {len(doc['results'])} samples, {ds.num_boxes} boxes")
    if json_out:
        out.json({"output": str(output), "samples": len(doc["results"]), "boxes": ds.num_boxes})
