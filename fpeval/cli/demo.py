"""``fpeval demo``: the main job end to end on built-in generated data."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.table import Table

from fpeval.cli.app import app
from fpeval.cli.common import Output

if TYPE_CHECKING:  # the demo steps (model, synthetic data) load only when the command runs
    from fpeval.demo import DemoSection

DEFAULT_WORKDIR = Path("fpeval-demo")


def _render(section: DemoSection) -> Table:
    table = Table(title=section.title, caption="\n".join(section.notes) or None)
    for col in section.columns:
        table.add_column(col)
    for row in section.rows:
        table.add_row(*[str(v) for v in row])
    return table


@app.command()
def demo(
    workdir: Path = typer.Option(DEFAULT_WORKDIR, "--workdir", "-w", help="Folder the generated files are written to and kept in (created if needed)."),
    json_out: bool = typer.Option(False, "--json", help="Print every section as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No tables on stderr."),
) -> None:
    """Generate demo data, convert it, score it: no downloads, a few seconds.

    The files stay in WORKDIR (default ./fpeval-demo), so the printed commands work afterwards.

    Example: fpeval demo --workdir demo_out
    """
    from fpeval.cli.warmup import compile_notice
    from fpeval.demo import run_demo

    out = Output(json_out, quiet)
    if workdir.exists() and not workdir.is_dir():
        raise typer.BadParameter(f"{workdir} exists and is not a folder", param_hint="'--workdir'")
    out.info(f"demo files go to {workdir}/ (kept; choose another folder with --workdir)")
    compile_notice(["waymo", "nuscenes", "model"], quiet)

    def show(section: DemoSection) -> None:
        out.table(_render(section))
        for command in section.commands:
            out.info(f"  try: {command}", verbatim=True)

    sections = run_demo(workdir, on_step=show)
    out.info(f"files kept in {workdir}/")
    if json_out:
        out.json({"workdir": str(workdir), "sections": [asdict(s) for s in sections]})
