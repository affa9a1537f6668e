"""The ``fpeval`` command line: one thin function per verb, grouped by module.

The typer app lives in :mod:`fpeval.cli.app`; command modules import it from there. Each command
parses its arguments, calls library functions and prints. Library errors of type
:class:`fpeval.errors.FpevalError` become one line on stderr and exit code 1; usage errors exit 2.
"""

from __future__ import annotations

import atexit
import gc
import os
import sys
import threading

__all__ = ["entry", "main"]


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
    except Exception as exc:
        if _raised_by_an_interrupt(exc):  # a library's cleanup failing on the way out of a Ctrl-C
            fail("interrupted", code=130)
        if isinstance(exc, (OSError, MemoryError)):
            fail(f"{type(exc).__name__}: {exc}")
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


def entry() -> None:
    """The ``fpeval`` console script and ``python -m fpeval``: :func:`main`, then a prompt exit.

    When the command has finished, its exit handlers run and its output is flushed as on a
    normal exit, then the process ends without the interpreter's teardown: with numba's
    kernels loaded that teardown (LLVM's and the modules') costs 0.1-0.3 s, a fifth of a
    small ``fpeval score``. Threads are ended and waited for first, as Python does. An
    unexpected exception (a bug) takes the normal way out, its traceback printed.

    Two settings for NumPy, made before it is imported and only where the user's environment
    does not set them: no transparent huge pages (a command's big arrays are written once or
    twice, and on the virtual machines measured the first touch of huge pages cost 3-9x that
    of small pages, 1 GB: 1.6-4.3 s against 0.47 s, a quarter of a large ``fpeval score``);
    OpenBLAS's idle threads sleep at once instead of spinning (each process spent ~0.1 s of
    the other core spinning at NumPy's import; fpeval's sgemms run single-threaded anyway).
    """
    os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")
    os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")  # 2**4 cycles, OpenBLAS's least
    # Importing numba and loading its cached kernels makes hundreds of thousands of objects that
    # live to the end: with the default youngest-generation threshold (700) the cyclic collector
    # walked them hundreds of times, 0.1 s of a small `fpeval score` (0.74 -> 0.62 s).
    gc.set_threshold(20_000, *gc.get_threshold()[1:])
    try:
        main()
    except SystemExit as exc:
        code = exc.code
    else:
        code = 0
    exit_promptly(code)


def exit_promptly(code: object = 0) -> None:
    """End the process as ``sys.exit(code)`` would, minus the interpreter's teardown."""
    if code is None:
        status = 0
    elif isinstance(code, int):
        status = code
    else:  # sys.exit("message"): printed, status 1
        sys.stderr.write(f"{code}\n")
        status = 1
    # what the interpreter does first on its way out: the threading exit hooks (they tell idle
    # ThreadPoolExecutor workers to stop: a pool never shut down would otherwise be waited for
    # forever), then every non-daemon thread joined
    threading._shutdown()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (fpeval ... | head) or a closed stream
            pass
    os._exit(status & 0xFF)
