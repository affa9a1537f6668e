"""``fpeval convert kitti``, ``fpeval convert kitti-results``, ``fpeval export kitti``."""

from __future__ import annotations

from pathlib import Path

import typer

from fpeval import dataset
from fpeval.cli.app import convert_app, export_app
from fpeval.cli.common import Output


@convert_app.command("kitti")
def convert_kitti(
    root: Path = typer.Argument(..., help="KITTI object training/ folder (label_2/, calib/, optional image_2/)."),
    split: str | None = typer.Option(None, "--split", metavar="NAME|FILE",
                                     help="train / val / trainval / test from ImageSets/ (beside or above ROOT), or a file of frame ids; default every label file."),
    output: Path = typer.Option(..., "--output", "-o", help="Ground-truth .npz to write."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress or table on stderr."),
) -> None:
    """Convert KITTI labels + calibration into fpeval ground truth (every label field kept; boxes also in the LiDAR frame).

    Example: fpeval convert kitti /data/kitti/training --split val -o kitti_val_gt.npz
    """
    from fpeval.converters.kitti_labels import read_kitti

    out = Output(json_out, quiet)
    gt = read_kitti(root, split)
    dataset.save(gt, output)
    names = gt.meta.class_names
    counts = {n: int((gt.label == i).sum()) for i, n in enumerate(names) if (gt.label == i).any()}
    out.summary(f"KITTI {split or 'all'} -> {output}", {"output": str(output), "frames": gt.num_frames,
                                                          "boxes": gt.num_boxes, **counts})


@convert_app.command("kitti-results")
def convert_kitti_results(
    results: Path = typer.Argument(..., help="A folder of KITTI result files (<frame>.txt, 16 fields) or a KITTI results .pkl (OpenPCDet / mmdetection3d)."),
    gt: Path = typer.Option(..., "--gt", help="The split's ground truth from 'fpeval convert kitti'."),
    output: Path = typer.Option(..., "--output", "-o", help="Predictions .npz to write."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No table on stderr."),
) -> None:
    """Convert KITTI-format detections into fpeval predictions (camera fields kept, LiDAR boxes through the GT's calibration).

    Example: fpeval convert kitti-results results/data --gt kitti_val_gt.npz -o kitti_val_pred.npz
    """
    from fpeval.protocols import get

    out = Output(json_out, quiet)
    proto = get("kitti")
    gt_ds = proto.load_gt(gt, {})
    preds = proto.load_pred(results, gt_ds, {})
    dataset.save(preds, output)
    out.summary(f"{results} -> {output}", {"output": str(output), "frames": preds.num_frames, "boxes": preds.num_boxes})


@export_app.command("kitti")
def export_kitti(
    preds: Path = typer.Argument(..., help="KITTI predictions .npz (camera columns, or LiDAR boxes with --gt)."),
    output_dir: Path = typer.Option(..., "--output", "-o", help="Folder to write <frame>.txt files into (new or empty)."),
    gt: Path | None = typer.Option(None, "--gt", help="Ground truth with the calibration (for LiDAR-only predictions)."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No message on stderr."),
) -> None:
    """Write predictions as KITTI submission files, one per frame (OpenPCDet's line format).

    Example: fpeval export kitti kitti_val_pred.npz --gt kitti_val_gt.npz -o results/data/
    """
    from fpeval.converters.kitti_results import write_results

    out = Output(json_out, quiet)
    ds = dataset.load(preds)
    gt_ds = dataset.load(gt) if gt is not None else None
    files = write_results(ds, output_dir, gt_ds, str(preds))
    out.info(f"wrote {len(files)} files into {output_dir}: {ds.num_boxes} boxes")
    if json_out:
        out.json({"output": str(output_dir), "frames": len(files), "boxes": ds.num_boxes})
