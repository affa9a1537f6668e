"""``fpeval convert nuscenes``, ``fpeval convert nuscenes-results``, ``fpeval export nuscenes``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer

from fpeval import dataset
from fpeval.cli.app import convert_app, export_app
from fpeval.cli.common import Output


@convert_app.command("nuscenes")
def convert_nuscenes(
    dataroot: Path = typer.Argument(..., help="nuScenes dataroot (holds <version>/*.json and maps/)."),
    version: str = typer.Option("v1.0-trainval", "--version", metavar="NAME", help="Table folder: v1.0-trainval, v1.0-mini, v1.0-test, ..."),
    split: str = typer.Option("val", "--split", metavar="NAME", help="A devkit split (val, train, mini_val, ...) or one of <version>/splits.json."),
    output: Path = typer.Option(..., "--output", "-o", help="Ground-truth .npz to write."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress or table on stderr."),
) -> None:
    """Convert the nuScenes tables of one split into fpeval ground truth (global frame), without the devkit.

    Example: fpeval convert nuscenes /data/nuscenes --version v1.0-trainval --split val -o val_gt.npz
    """
    from fpeval.converters import nuscenes_tables

    out = Output(json_out, quiet)
    total = nuscenes_tables.table_bytes(dataroot, version)
    with out.progress("reading tables", total // (1 << 20) or None, unit="MiB") as advance:
        state = {"bytes": 0}

        def on_bytes(n: int) -> None:
            before = state["bytes"] >> 20
            state["bytes"] += n
            advance((state["bytes"] >> 20) - before)

        gt = nuscenes_tables.convert_tables(dataroot, version, split, progress=on_bytes)
    dataset.save(gt, output)
    summary = {"output": str(output), "version": version, "split": split, "samples": gt.num_frames,
               "boxes": gt.num_boxes, "sweeps": int(gt.sweep_offsets[-1]), "bike_racks": int(gt.rack_offsets[-1]),
               "velocity_nan": int(np.isnan(gt.boxes["velocity"][:, 0]).sum())}
    out.summary(f"nuScenes {version} {split} -> {output}", summary)


@convert_app.command("nuscenes-results")
def convert_nuscenes_results(
    results: Path = typer.Argument(..., help="A nuScenes detection results JSON ({'meta': ..., 'results': ...})."),
    gt: Path = typer.Option(..., "--gt", help="The split's ground truth from 'fpeval convert nuscenes'."),
    output: Path = typer.Option(..., "--output", "-o", help="Predictions .npz to write."),
    allow_missing_samples: bool = typer.Option(False, "--allow-missing-samples", help="Accept a results file covering only part of the split."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No table on stderr."),
) -> None:
    """Validate a results JSON like the devkit does and convert it into fpeval predictions (order kept).

    Example: fpeval convert nuscenes-results results_val.json --gt val_gt.npz -o val_pred.npz
    """
    from fpeval.converters import nuscenes_results

    out = Output(json_out, quiet)
    gt_ds = dataset.load(gt)
    preds = nuscenes_results.read_results(results, gt_ds, allow_missing_samples=allow_missing_samples, gt_path=str(gt))
    dataset.save(preds, output)
    summary = {"output": str(output), "samples": preds.num_frames, "boxes": preds.num_boxes,
               "missing_samples": preds.meta.extra.get("missing_samples", 0),
               "num_pts_given": int(preds.boxes["num_points_given"].sum())}
    out.summary(f"{results} -> {output}", summary)


@export_app.command("nuscenes")
def export_nuscenes(
    preds: Path = typer.Argument(..., help="nuScenes predictions .npz (global frame)."),
    output: Path = typer.Option(..., "--output", "-o", help="Results JSON to write (official submission format)."),
    gt: Path | None = typer.Option(None, "--gt", help="Ground truth of the split: samples without predictions are written as []."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No message on stderr."),
) -> None:
    """Write predictions as an official nuScenes results JSON (sample order and values kept).

    Example: fpeval export nuscenes val_pred.npz --gt val_gt.npz -o results_val.json
    """
    from fpeval.converters import nuscenes_results

    out = Output(json_out, quiet)
    ds = dataset.load(preds)
    gt_ds = dataset.load(gt) if gt is not None else None
    doc = nuscenes_results.results_document(ds, gt_ds, name=str(preds))
    nuscenes_results.write_results(doc, output)
    out.info(f"wrote {output}: {len(doc['results'])} samples, {ds.num_boxes} boxes")
    if json_out:
        out.json({"output": str(output), "samples": len(doc["results"]), "boxes": ds.num_boxes})
