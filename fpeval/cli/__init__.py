"""The ``fpeval`` command line: one thin function per verb, grouped by module.

The typer app lives in :mod:`fpeval.cli.app`; command modules import it from there. Each command
parses its arguments, calls library functions and prints. Library errors of type
:class:`fpeval.errors.FpevalError` become one line on stderr and exit code 1; usage errors exit 2.
"""

from __future__ import annotations

import sys

__all__ = ["main"]


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point: run the app, turning bad input into one line + exit 1."""
    from fpeval.cli.app import build_command
    from fpeval.cli.common import fail
    from fpeval.errors import FpevalError

    args = sys.argv[1:] if argv is None else list(argv)
    try:
        build_command(args)(args=args, prog_name="fpeval")
    except FpevalError as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        fail("interrupted", code=130)
    except (OSError, MemoryError) as exc:
        if _raised_by_an_interrupt(exc):
            fail("interrupted", code=130)
        fail(f"{type(exc).__name__}: {exc}")
    except Exception as exc:
        if _raised_by_an_interrupt(exc):  # a library's cleanup failing on the way out of a Ctrl-C
            fail("interrupted", code=130)
        raise


def _raised_by_an_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` was raised while a KeyboardInterrupt was being handled."""
    seen: set[int] = set()
    cause = exc.__context__
    while cause is not None and id(cause) not in seen:
        if isinstance(cause, KeyboardInterrupt):
            return True
        seen.add(id(cause))
        cause = cause.__context__
    return False
