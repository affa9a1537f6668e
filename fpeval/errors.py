"""Error types that the CLI turns into one line on stderr and exit code 1.

Library code raises these for bad *input* (a file, a field, a row); anything else is a bug and
is allowed to show a traceback.
"""

from __future__ import annotations


class FpevalError(Exception):
    """Bad input. ``str(error)`` is the one-line message the user sees."""


class InputError(FpevalError):
    """A problem located in an input: file, field (array or key) and, where known, row.

    The message reads ``FILE: FIELD row ROW: PROBLEM``; parts that are unknown are left out.
    """

    def __init__(
        self, path: str | None, problem: str, field: str | None = None, row: int | str | None = None
    ) -> None:
        self.path = path
        self.field = field
        self.row = row
        self.problem = problem
        where = []
        if field is not None:
            where.append(str(field))
        if row is not None:
            where.append(f"row {row}")
        prefix = f"{path}: " if path else ""
        loc = " ".join(where)
        super().__init__(f"{prefix}{loc + ': ' if loc else ''}{problem}")


class FormatError(InputError):
    """A file is not a valid fpeval .npz (wrong dtype, shape, offsets, values...)."""


class MissingExtraError(FpevalError):
    """An optional dependency is needed for this input type."""

    def __init__(self, package: str, extra: str, purpose: str) -> None:
        super().__init__(
            f"{purpose} needs the '{package}' package: pip install 'fpeval[{extra}]'"
        )
