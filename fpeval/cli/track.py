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

PREDS: an fpeval predictions .npz (e.g. from fpeval infer), a nuScenes results .json or a Det3D
prediction.pkl (the last two need --gt).

Examples:
  fpeval track preds.npz --gt gt.npz -o tracks.npz
  fpeval export nuscenes-tracking tracks.npz --gt gt.npz -o tracking.json
  fpeval score tracking.json gt.npz
"""


def track(
    ctx: typer.Context,
    preds: Path = typer.Argument(..., help="Predictions: fpeval .npz, nuScenes results .json or prediction.pkl."),
    output: Path = typer.Option(..., "--output", "-o", help="Tracks .npz to write (the predictions with track_id)."),
    gt: Path | None = typer.Option(None, "--gt", help="The split's ground truth .npz (scenes, timestamps; needed for .json / .pkl)."),
    hungarian: bool = typer.Option(False, "--hungarian", help="nuScenes: min-cost assignment instead of greedy."),
    max_age: int = typer.Option(3, "--max-age", metavar="N", help="nuScenes: frames an unmatched track is kept (pub_test.py: 3)."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No table on stderr."),
) -> None:
    from fpeval import api

    out = Output(json_out, quiet)
    options = {}
    for name, value in (("hungarian", hungarian), ("max_age", max_age)):
        if ctx.get_parameter_source(name).name != "DEFAULT":
            options[name] = value
    notes: list[str] = []
    try:
        tracks = api.track(preds, gt=gt, output=output, notes=notes, **options)
    except TypeError as exc:
        raise typer.BadParameter(str(exc)) from None
    info = tracks.meta.extra.get("tracking", {}) if isinstance(tracks.meta.extra, dict) else {}
    ids = {(s, t) for s, t in zip(tracks.box_frame_index().tolist(), tracks.boxes["track_id"].tolist(), strict=True)}
    summary = {"output": str(output), "frames": tracks.num_frames, "boxes": tracks.num_boxes,
               "tracker": info.get("tracker"), **{k: v for k, v in info.items() if k != "tracker"},
               "track_ids": len({t for _, t in ids})}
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
