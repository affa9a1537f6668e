"""``fpeval inspect``: what any file fpeval reads is and holds."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from fpeval.cli.app import app
from fpeval.cli.common import Output
from fpeval.summary import summarize_file


class Kind(str, Enum):
    gt = "gt"
    pred = "pred"


def _fmt_range(r: list[float] | None, digits: int = 3) -> str:
    return "-" if r is None else f"{r[0]:.{digits}f} .. {r[1]:.{digits}f}"


def _dataset_tables(info: dict[str, Any]) -> list[Table]:
    head = Table(title=f"{info['path']} ({info['description']})", show_header=False)
    for key in ("kind", "dataset", "box_frame", "source", "frames", "boxes", "empty_frames"):
        head.add_row(key, str(info[key]))
    bpf = info["boxes_per_frame"]
    head.add_row("boxes / frame", f"min {bpf['min']}  mean {bpf['mean']:.1f}  max {bpf['max']}")
    if info["score_range"] is not None:
        head.add_row("score range", _fmt_range(info["score_range"]))
    head.add_row("xy distance (m)", _fmt_range(info["xy_distance_range"], 1))
    head.add_row("sweeps / bike racks", f"{info['sweeps']} / {info['bike_racks']}")
    if info["optional_columns"]:
        head.add_row("optional columns", ", ".join(info["optional_columns"]))
    cls = Table(title="boxes per class")
    cls.add_column("class")
    cls.add_column("boxes", justify="right")
    if info["kind"] == "pred":
        cls.add_column("score range")
    for name, entry in info["classes"].items():
        row = [name, str(entry["boxes"])]
        if info["kind"] == "pred":
            row.append(_fmt_range(entry["score_range"]))
        cls.add_row(*row)
    return [head, cls]


def _generic_table(info: dict[str, Any]) -> Table:
    table = Table(title=f"{info['path']} ({info['description']})", show_header=False)
    for key, value in info.items():
        if key in ("path", "description"):
            continue
        if isinstance(value, dict) and value and all(not isinstance(v, (dict, list)) or k for k, v in value.items()):
            for sub, v in value.items():
                table.add_row(f"{key}: {sub}", _fmt_range(v) if key == "ranges" else str(v))
        else:
            table.add_row(key, str(value))
    return table


@app.command()
def inspect(
    file: Path = typer.Argument(..., help="Any file fpeval reads: fpeval .npz, a protocol's own files (Waymo Objects .bin, .tfrecord, v2 parquet folder, nuScenes results JSON or dataroot, ...), checkpoint .pth, model.npz, point .bin / .npy."),
    kind: Kind | None = typer.Option(None, "--kind", help="Objects .bin only: ground truth or predictions (default: decided from the fields present)."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No table on stderr."),
) -> None:
    """Tell what FILE is (by content) and summarise it: frames, boxes per class, score range...

    \b
    Examples:
      fpeval inspect gt.npz --json
      fpeval inspect preds.bin   (Objects .bin or point cloud: told by content)
    """
    out = Output(json_out, quiet)
    info = summarize_file(file, kind.value if kind is not None else None)
    if json_out:
        out.json(info)
        return
    # a dataset, or a protocol's file read as one: the summarize() keys
    tables = _dataset_tables(info) if "boxes_per_frame" in info else [_generic_table(info)]
    for table in tables:
        out.table(table)
