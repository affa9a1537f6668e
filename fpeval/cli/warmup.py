"""``fpeval warmup``: compile every numba kernel now; the first-run compile notice of other commands."""

from __future__ import annotations

import typer

from fpeval.cli.app import app
from fpeval.cli.common import Output, stderr


def compile_notice(groups: list[str], quiet: bool = False) -> None:
    """Compile the still-cold kernel groups first, behind one spinner line on stderr:
    "compiling numba kernels (first run only, about N s)...". Only on a terminal (never in
    logs or pipes) and not with --quiet; a warm cache costs a few stat() calls and shows nothing."""
    from fpeval.warmup import prepare

    status = None

    def on_compile(seconds: float) -> None:
        nonlocal status
        if quiet or not stderr.is_terminal:
            return
        status = stderr.status(f"compiling numba kernels (first run only, about {max(1, round(seconds))} s)...",
                               spinner="dots")
        status.start()

    try:
        prepare(groups, on_compile)
    finally:
        if status is not None:
            status.stop()


@app.command()
def warmup(
    group: list[str] | None = typer.Option(None, "--group", "-g", help="Only these kernel groups (repeatable; the protocols' own, e.g. waymo, nuscenes_read, and iou, model; --json lists them)."),
    jobs: int = typer.Option(0, "--jobs", "-j", help="Processes compiling at once (0 = one per core)."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout (groups, kernels, seconds, cache folder)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress or table on stderr."),
) -> None:
    """Compile every numba kernel into the cache now, so that no later run waits for numba
    (for container images and CI). Already cached kernels just load.

    Example: fpeval warmup --json
    """
    from fpeval.warmup import compile_all, groups

    out = Output(json_out, quiet)
    known = groups()
    names = list(group) if group else list(known)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise typer.BadParameter(f"unknown kernel group(s) {', '.join(unknown)} (known: {', '.join(known)})", param_hint="'--group'")
    with out.progress("compiling kernels", len(names), unit="groups") as advance:
        summary = compile_all(names, progress=lambda name, done, total: advance(1), jobs=jobs)
    if json_out:
        out.json(summary)
        return
    from rich.table import Table

    table = Table(title=f"numba kernels in {summary['cache_dir']}")
    for col in ("group", "kernels", "compiled here", "seconds"):
        table.add_column(col, justify="left" if col == "group" else "right")
    for g in summary["groups"]:
        table.add_row(str(g["group"]), str(g["kernels"]), str(g["compiled"]), f"{g['seconds']:.1f}")
    out.table(table)
    out.info(f"{summary['kernels']} kernels ready ({summary['compiled']} specialisations compiled) in {summary['seconds']:.1f} s")
