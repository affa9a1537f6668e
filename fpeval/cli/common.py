"""Shared CLI plumbing: consoles, JSON output, progress, the error guard.

Conventions for every command: results / JSON on stdout; human tables, progress and messages on
stderr (rich honours NO_COLOR and plain output when stderr is not a terminal). Exit codes: 0 ok,
1 bad input (one line, no traceback), 2 usage (typer / click), 3 ``diff`` outside its tolerance.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from rich.console import Console

from fpeval.jsonio import dumps_strict

#: Markup is off: every text shown is the user's or a library's (paths, messages such as
#: "pip install 'fpeval[plot]'"), never rich markup; styles are given as ``style=`` / Text.
stderr = Console(stderr=True, highlight=False, markup=False)


class Output:
    """Per-invocation output settings: ``--json`` and ``--quiet``."""

    def __init__(self, json_mode: bool = False, quiet: bool = False) -> None:
        self.json_mode = json_mode
        self.quiet = quiet

    def table(self, renderable: Any) -> None:
        """A human table on stderr (not with --quiet)."""
        if not self.quiet:
            stderr.print(renderable)

    def info(self, text: str, verbatim: bool = False) -> None:
        """A message on stderr (not with --quiet), printed as given (never read as markup);
        ``verbatim``: never re-wrapped (command lines to copy)."""
        if not self.quiet:
            if verbatim:
                stderr.print(text, markup=False, soft_wrap=True)
            else:
                stderr.print(text, markup=False)

    def summary(self, title: str, doc: dict[str, Any]) -> None:
        """A flat result: JSON on stdout with --json, else a two-column table on stderr."""
        if self.json_mode:
            self.json(doc)
            return
        from rich.table import Table

        table = Table(title=title, show_header=False)
        for key, value in doc.items():
            table.add_row(key, str(value))
        self.table(table)

    def json(self, doc: Any) -> None:
        """Strict JSON on stdout (NaN / inf written as null)."""
        sys.stdout.write(dumps_strict(doc) + "\n")
        sys.stdout.flush()

    @contextmanager
    def progress_sink(self) -> Iterator[_BarSink]:
        """A progress sink for the library (bars only where :meth:`progress` draws them)."""
        sink = _BarSink(self)
        try:
            yield sink
        finally:
            sink.close()

    @contextmanager
    def progress(self, description: str, total: int | None, unit: str = "frames") -> Iterator[Callable[[int], None]]:
        """A progress bar on stderr; yields ``advance(n)`` for the library's callback."""
        if self.quiet or total is None or not stderr.is_terminal:  # no bar in logs and pipes
            yield lambda n=1: None
            return
        from rich.progress import (
            BarColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        bar = Progress(
            TextColumn("{task.description}", style="bold", markup=False),
            BarColumn(),
            TextColumn("{task.completed}/{task.total} " + unit),
            TextColumn("{task.fields[rate]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=stderr,
            transient=True,
        )
        with bar:
            task = bar.add_task(description, total=total, rate="")

            def advance(n: int = 1) -> None:
                bar.advance(task, n)
                t = bar.tasks[0]
                if t.elapsed:
                    bar.update(task, rate=f"{t.completed / t.elapsed:.1f} {unit}/s")

            yield advance


class _BarSink:
    """A :class:`fpeval.protocols.base.Progress` drawing a rich bar (started on demand)."""

    def __init__(self, out: Output) -> None:
        self.out = out
        self._stack: list[Any] = []
        self._advance: Callable[[int], None] | None = None

    def start(self, description: str, total: int, unit: str) -> None:
        self.close()
        cm = self.out.progress(description, total, unit=unit)
        self._advance = cm.__enter__()
        self._stack.append(cm)

    def advance(self, n: int = 1) -> None:
        if self._advance is not None:
            self._advance(n)

    def close(self) -> None:
        while self._stack:
            self._stack.pop().__exit__(None, None, None)
        self._advance = None


def render_report(out: Output, tables: list[Any], notes: list[str]) -> None:
    """The protocol's report tables (:class:`fpeval.protocols.ReportTable`) and notes on stderr."""
    from rich.table import Table

    for t in tables:
        table = Table(title=t.title, show_header=t.show_header)
        for i, col in enumerate(t.columns):
            table.add_column(col, justify="left" if i == 0 else "right")
        for row in t.rows:
            table.add_row(*row)
        out.table(table)
    for note in notes:
        if note.startswith("warning:"):
            from rich.text import Text

            if not out.quiet:
                stderr.print(Text.assemble(("warning:", "yellow"), note[len("warning:"):]))
        else:
            out.info(note)


def fitted_tables(title: str, columns: list[str], rows: list[list[str]], left: set[str] | frozenset[str] = frozenset(),
                  keys: int = 1, width: int | None = None) -> list[Any]:
    """Tables that fit ``width`` (default: the terminal's) without cutting a cell: the whole
    table when it fits, else its columns split over several tables, each led by the first
    ``keys`` columns (the row's name). Cells are never ellipsised; a cell wider than the
    terminal folds onto the next line."""
    from rich.table import Table

    width = width or stderr.width

    def build(cols: list[int], part: str) -> Any:
        table = Table(title=title + part)
        for i in cols:
            table.add_column(columns[i], justify="left" if columns[i] in left else "right", overflow="fold")
        for row in rows:
            table.add_row(*[row[i] for i in cols])
        return table

    unbounded = stderr.options.update_width(1 << 16)

    def needs(cols: list[int]) -> int:
        return stderr.measure(build(cols, ""), options=unbounded).maximum

    every = list(range(len(columns)))
    if needs(every) <= width:
        return [build(every, "")]
    head, rest = every[:keys], every[keys:]
    groups: list[list[int]] = [[]]
    for i in rest:
        if groups[-1] and needs(head + groups[-1] + [i]) > width:
            groups.append([])
        groups[-1].append(i)
    return [build(head + g, f" ({k + 1}/{len(groups)})") for k, g in enumerate(groups)]


def require_output(output: Path | None, alias: Path | None) -> Path:
    """The ``-o/--output`` value, or that of a hidden legacy alias (``--out``); usage error if neither."""
    import typer

    if output is not None and alias is not None and output != alias:
        raise typer.BadParameter(f"given twice ('{output}' and '{alias}')", param_hint="'-o' / '--output'")
    chosen = output if output is not None else alias
    if chosen is None:
        raise typer.BadParameter("missing: the file to write", param_hint="'-o' / '--output'")
    return chosen


def fail(message: str, code: int = 1) -> None:
    """Print ``fpeval: error: MESSAGE`` on one line to stderr and exit."""
    sys.stderr.write(f"fpeval: error: {' '.join(str(message).split())}\n")
    sys.exit(code)
