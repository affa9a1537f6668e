"""``fpeval convert det3d`` and ``fpeval convert openpcdet``: framework prediction pickles, no torch."""

from __future__ import annotations

from pathlib import Path

import typer

from fpeval import dataset
from fpeval.cli.app import convert_app
from fpeval.cli.common import Output

_CLASSES_HELP = ("The model's class order, comma-separated (what the labels index). "
                 "Default: the shipped FastPillars config of the GT's dataset.")


def _convert(framework: str, src: Path, gt: Path, output: Path, classes: str | None, json_out: bool, quiet: bool) -> None:
    from fpeval.converters import prediction_pickles

    out = Output(json_out, quiet)
    from fpeval.api import read

    gt_ds = read(gt, kind="gt")  # any ground truth score / view read: .npz, Waymo .bin, .tfrecord, v2 folder
    names = [c.strip() for c in classes.split(",") if c.strip()] if classes else None
    preds = prediction_pickles.read(src, gt_ds, names, str(gt), framework=framework)
    dataset.save(preds, output)
    summary = {"output": str(output), "framework": framework, "dataset": preds.meta.dataset,
               "box_frame": preds.meta.box_frame, "frames": preds.num_frames, "gt_frames": gt_ds.num_frames,
               "boxes": preds.num_boxes}
    out.summary(f"{src} -> {output}", summary)


@convert_app.command("det3d")
def convert_det3d(
    src: Path = typer.Argument(..., help="prediction.pkl of Det3D / FastPillars tools/dist_test.py."),
    gt: Path = typer.Option(..., "--gt", help="The split's ground truth: fpeval .npz (nuScenes or Waymo), or a Waymo Objects .bin, .tfrecord segment(s) or v2 folder."),
    output: Path = typer.Option(..., "--output", "-o", help="Predictions .npz to write."),
    classes: str | None = typer.Option(None, "--classes", metavar="NAMES", help=_CLASSES_HELP),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No table on stderr."),
) -> None:
    """Convert a Det3D prediction.pkl (torch tensors, read without torch) into fpeval predictions.

    Example: fpeval convert det3d prediction.pkl --gt val_gt.npz -o val_pred.npz
    """
    _convert("det3d", src, gt, output, classes, json_out, quiet)


@convert_app.command("openpcdet")
def convert_openpcdet(
    src: Path = typer.Argument(..., help="result.pkl of OpenPCDet tools/test.py."),
    gt: Path = typer.Option(..., "--gt", help="The split's ground truth: fpeval .npz (Waymo or nuScenes), or a Waymo Objects .bin, .tfrecord segment(s) or v2 folder."),
    output: Path = typer.Option(..., "--output", "-o", help="Predictions .npz to write."),
    classes: str | None = typer.Option(None, "--classes", metavar="NAMES",
                                       help="The config's CLASS_NAMES, comma-separated (only for frames without 'name')."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No table on stderr."),
) -> None:
    """Convert an OpenPCDet result.pkl into fpeval predictions (GT frame and classes).

    Example: fpeval convert openpcdet result.pkl --gt waymo_val_gt.npz -o val_pred.npz
    """
    _convert("openpcdet", src, gt, output, classes, json_out, quiet)
