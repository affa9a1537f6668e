"""What a demo step returns: :class:`DemoSection`, and the step type."""

from __future__ import annotations

import shlex
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class DemoSection:
    """One step's result: ``columns`` x ``rows`` table, free-text ``notes``, files written.

    ``commands``: fpeval command lines that redo (part of) the step on the files it kept; the
    paths in them are as the working folder was given, so they run from the same directory.
    """

    name: str
    title: str
    columns: list[str]
    rows: list[list[object]]
    notes: list[str] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)
    metrics: dict[str, object] = field(default_factory=dict)
    commands: list[str] = field(default_factory=list)


DemoStep = Callable[[Path], DemoSection]


def command_line(*words: object) -> str:
    """``fpeval WORD...`` with every word shell-quoted (paths with spaces stay one word)."""
    return " ".join(["fpeval", *(shlex.quote(str(w)) for w in words)])
