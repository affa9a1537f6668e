"""``fpeval demo``: the main job end to end on built-in generated data."""

from __future__ import annotations

import tempfile
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.table import Table

from fpeval.cli import app
from fpeval.cli.common import Output

if TYPE_CHECKING:  # the demo steps (model, synthetic data) load only when the command runs
    from fpeval.demo import DemoSection


def _render(section: DemoSection) -> Table:
    table = Table(title=section.title, caption="\n".join(section.notes) or None)
    for col in section.columns:
        table.add_column(col)
    for row in section.rows:
        table.add_row(*[str(v) for v in row])
    return table


@app.command()
def demo(
    workdir: Path | None = typer.Option(None, "--workdir", "-w", help="Keep the generated files here (default: a temporary folder)."),
    json_out: bool = typer.Option(False, "--json", help="Print every section as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No tables on stderr."),
) -> None:
    """Generate demo data, convert it, score it: no downloads, a few seconds.

    Example: fpeval demo --workdir demo_out
    """
    from fpeval.cli.warmup import compile_notice
    from fpeval.demo import run_demo

    out = Output(json_out, quiet)
    compile_notice(["waymo", "nuscenes", "model"], quiet)
    if workdir is None:
        with tempfile.TemporaryDirectory(prefix="fpeval-demo-") as tmp:
            sections = run_demo(Path(tmp), on_step=lambda s: out.table(_render(s)))
    else:
        sections = run_demo(workdir, on_step=lambda s: out.table(_render(s)))
        out.info(f"files kept in {workdir}")
    if json_out:
        out.json([asdict(s) for s in sections])
