"""``fpeval convert nuscenes``, ``fpeval convert nuscenes-results``, ``fpeval export nuscenes``."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from fpeval import dataset
from fpeval.cli import convert_app
from fpeval.cli.common import Output


@convert_app.command("nuscenes")
def convert_nuscenes(
    dataroot: Path = typer.Argument(..., help="nuScenes dataroot (holds <version>/*.json and maps/)."),
    version: str = typer.Option("v1.0-trainval", "--version", help="Table folder: v1.0-trainval, v1.0-mini, v1.0-test, ..."),
    split: str = typer.Option("val", "--split", help="A devkit split (val, train, mini_val, ...) or one of <version>/splits.json."),
    output: Path = typer.Option(..., "--output", "-o", help="Ground-truth .npz to write."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress or table on stderr."),
) -> None:
    """Convert the nuScenes tables of one split into fpeval ground truth (global frame), without the devkit.

    Example: fpeval convert nuscenes /data/nuscenes --version v1.0-trainval --split val -o val_gt.npz
    """
    from converters import nuscenes_tables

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
               "velocity_nan": int(gt.boxes["velocity"][:, 0].__ne__(gt.boxes["velocity"][:, 0]).sum())}
    if json_out:
        out.json(summary)
        return
    table = Table(title=f"nuScenes {version} {split} -> {output}", show_header=False)
    for key, value in summary.items():
        table.add_row(key, str(value))
    out.table(table)
