"""``fpeval inspect``: what an fpeval .npz holds."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from fpeval import dataset
from fpeval.cli.app import app
from fpeval.cli.common import Output
from fpeval.summary import summarize


def _fmt_range(r: list[float] | None, digits: int = 3) -> str:
    return "-" if r is None else f"{r[0]:.{digits}f} .. {r[1]:.{digits}f}"


@app.command()
def inspect(
    file: Path = typer.Argument(..., help="An fpeval .npz (ground truth or predictions)."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No table on stderr."),
) -> None:
    """Validate FILE and summarise it: frames, boxes per class, score range, box frame.

    Example: fpeval inspect gt.npz --json
    """
    out = Output(json_out, quiet)
    info = summarize(dataset.load(file))
    if json_out:
        out.json(info)
        return
    head = Table(title=f"{file}", show_header=False)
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
    out.table(head)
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
    out.table(cls)
