"""``fpeval view`` (a frame's bird's-eye view, or a sheet of the worst frames) and
``fpeval report`` (one self-contained HTML file). Both need the ``fpeval[plot]`` extra."""

from __future__ import annotations

from pathlib import Path

import typer

from fpeval.cli.app import app
from fpeval.cli.common import Output, require_output

SCORE_MIN_HELP = "Score cutoff: predictions below it are left out and do not match."


@app.command()
def view(
    gt: Path = typer.Argument(..., help="Ground truth: fpeval .npz, Waymo Objects .bin, .tfrecord segment(s) or folder; or, alone, a predictions .npz (e.g. infer --points output: drawn without matching)."),
    preds: Path | None = typer.Argument(None, help="Predictions (optional): .npz, Waymo .bin, nuScenes results .json, .pkl."),
    frame: str | None = typer.Option(None, "--frame", metavar="ID|INDEX", help="The frame to draw: its id, or its index in GT."),
    frames: int | None = typer.Option(None, "--frames", metavar="N", min=1,
                                      help="Instead: a contact sheet of the N frames with the most FN + FP."),
    points: Path | None = typer.Option(None, "--points", help="The frame's point file (.bin, .npy), in the dataset's point frame."),
    dataroot: Path | None = typer.Option(None, "--dataroot", help="Folder the GT's lidar_path / Waymo segments are under."),
    score_min: float = typer.Option(0.3, "--score-min", metavar="S", help=SCORE_MIN_HELP),
    extent: float | None = typer.Option(None, "--extent", metavar="M", help="Half-width of the view, metres (default: fit)."),
    output: Path | None = typer.Option(None, "-o", "--output", help="The PNG to write."),
    json_out: bool = typer.Option(False, "--json", help="Print what was drawn as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No messages on stderr."),
) -> None:
    """Draw a bird's-eye view of one frame: points, GT and predictions marked TP / FP / FN.

    The marks come from the protocol's own matching at --score-min (Waymo: 3D IoU with the
    class thresholds, LEVEL_1 / LEVEL_2; nuScenes: centre distance at 2 m). A .tfrecord GT
    brings its own points. What is there is drawn: a predictions file alone, a frame whose points
    are not found; the caption says what is missing.

    \b
    Examples:
      fpeval view gt.npz preds.npz --frame 0 -o frame.png
      fpeval view gt.npz res.json --frame TOKEN --dataroot /data/nusc -o f.png
      fpeval view gt.npz preds.npz --frames 9 -o worst.png
    """
    out = Output(json_out, quiet)
    target = require_output(output, None)
    if (frame is None) == (frames is None):
        raise typer.BadParameter("give exactly one of --frame ID|INDEX or --frames N", param_hint="'--frame' / '--frames'")
    if points is not None and dataroot is not None:
        raise typer.BadParameter("give --points or --dataroot, not both", param_hint="'--points' / '--dataroot'")
    if points is not None and frames is not None:
        raise typer.BadParameter("--points is one frame's file; a contact sheet takes --dataroot", param_hint="'--points'")
    from fpeval import api
    from fpeval.plots.canvas import require_matplotlib

    require_matplotlib("fpeval view")
    doc = api.view(gt, preds, output=target, frame=frame, frames=frames, points=points, dataroot=dataroot,
                   score_min=score_min, extent_m=extent)
    for row in doc["frames"]:
        if doc.get("ground_truth", True):
            out.info(f"{row['frame_id']}: TP {row['tp']}  FP {row['fp']}  FN {row['fn']}", verbatim=True)
        else:
            out.info(f"{row['frame_id']}: {row['shown']} predictions at score >= {doc['score_min']:g}", verbatim=True)
        for missing in row.get("missing", doc.get("missing", [])):
            out.info(f"missing: {missing}", verbatim=True)
    out.info(f"wrote {target}", verbatim=True)
    if json_out:
        out.json(doc)


@app.command()
def report(
    preds: Path = typer.Argument(..., help="Predictions: fpeval .npz, Waymo Objects .bin, nuScenes results .json, .pkl."),
    gt: Path = typer.Argument(..., help="Ground truth: fpeval .npz, Waymo Objects .bin, .tfrecord segment(s)."),
    frames: int = typer.Option(6, "--frames", metavar="N", min=0, help="How many worst frames (most FN + FP) to show."),
    score_min: float = typer.Option(0.3, "--score-min", metavar="S", help="Score cutoff of the worst-frame counts and views."),
    dataroot: Path | None = typer.Option(None, "--dataroot", help="Folder the GT's point files / Waymo segments are under."),
    output: Path | None = typer.Option(None, "-o", "--output", help="The HTML file to write."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary (output, worst frames, metrics) as JSON."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No messages on stderr."),
    breakdown: str | None = typer.Option(None, "--breakdown", metavar="LIST",
                                         help="Waymo breakdown generators (as score --breakdown; default: range)."),
    score_frames: str = typer.Option("all", "--score-frames", metavar="all|with-predictions",
                                     help="'with-predictions': score only the GT frames with predictions (non-official, labelled so)."),
) -> None:
    """Write one self-contained HTML report: metric tables, curves, the worst frames.

    Images are embedded, so the file can be attached to a pull request or a review. Waymo is
    scored with the range breakdown.

    \b
    Example:
      fpeval report preds.npz gt.npz -o report.html
    """
    out = Output(json_out, quiet)
    target = require_output(output, None)
    from fpeval import api
    from fpeval.plots.canvas import require_matplotlib

    require_matplotlib("fpeval report")
    options = {} if breakdown is None else {"breakdown": breakdown}
    try:
        doc = api.report(preds, gt, target, frames=frames, score_min=score_min, dataroot=dataroot,
                         score_frames=score_frames, **options)
    except TypeError as exc:  # an option the protocol does not take, or a bad value
        raise typer.BadParameter(str(exc)) from None
    out.info(f"wrote {target} ({doc['images']} images, {doc['tables']} tables, {len(doc['worst_frames'])} worst frames)",
             verbatim=True)
    if json_out:
        out.json(doc)
