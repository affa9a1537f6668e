"""The one in-process ``fpeval`` runner of the test suite.

Every CLI test runs the real entry point (:func:`fpeval.cli.main`, with its error guard) in the
pytest process: no interpreter start, no numba import, no kernel load per call. A subprocess is
kept only where the process itself is what a test checks (exit on SIGINT, the installed entry
point, another working directory, a fresh numba cache); those tests say so.

* :func:`invoke` -> :class:`CliResult` (``returncode``, ``stdout``, ``stderr``: the attributes of
  ``subprocess.CompletedProcess``, so a test reads the same either way);
* :func:`run` ``(capsys, *args) -> (code, out, err)``: the tuple form (``tests.fuzz_inputs.run``
  is this function).

An exception escaping the entry point is a crash, never a valid outcome: it is returned as exit
code -1 with its traceback on stderr, so the test's own assertion on the code shows it.

The first-run compile notice (:func:`fpeval.cli.warmup.compile_notice`: two lines on a cold numba
cache) is taken out of ``stderr``: whether it shows depends on the cache, not on the command,
and the tests check the command's own lines. tests/test_compile.py checks the notice, in fresh
processes with empty caches.
"""

from __future__ import annotations

import io
import os
import sys
import traceback
from collections.abc import Iterator, Mapping
from contextlib import contextmanager, redirect_stderr, redirect_stdout
from dataclasses import dataclass


@dataclass(frozen=True)
class CliResult:
    """What one ``fpeval`` invocation gave: exit code and both streams."""

    returncode: int
    stdout: str
    stderr: str


@contextmanager
def _environ(env: Mapping[str, str | None] | None) -> Iterator[None]:
    """``os.environ`` with ``env`` applied (``None`` removes a variable), restored afterwards."""
    if not env:
        yield
        return
    saved = {k: os.environ.get(k) for k in env}
    try:
        for k, v in env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class _Stdin(io.StringIO):
    def isatty(self) -> bool:
        return False


def invoke(*args: object, env: Mapping[str, str | None] | None = None, cwd: str | os.PathLike | None = None,
           stdin: str = "") -> CliResult:
    """``fpeval ARGS`` in-process. ``env``: variables set (or removed with ``None``) for the
    call; ``cwd``: the folder relative paths resolve against during the call."""
    from fpeval.cli import main

    out, err = io.StringIO(), io.StringIO()
    old_argv, old_stdin, old_cwd = sys.argv, sys.stdin, os.getcwd()
    sys.argv, sys.stdin = ["fpeval", *map(str, args)], _Stdin(stdin)
    try:
        if cwd is not None:
            os.chdir(cwd)
        with _environ(env), redirect_stdout(out), redirect_stderr(err):
            try:
                main([str(a) for a in args])
                code = 0
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            except Exception:  # noqa: BLE001 - a crash: the test's assertion on the code shows it
                code = -1
                err.write(traceback.format_exc())
    finally:
        sys.argv, sys.stdin = old_argv, old_stdin
        os.chdir(old_cwd)
    return CliResult(code, out.getvalue(), _without_notice(err.getvalue()))


_NOTICE = ("fpeval: compiling numba kernels (first run only", "fpeval: numba kernels compiled in ")


def _without_notice(text: str) -> str:
    return "".join(line for line in text.splitlines(keepends=True) if not line.startswith(_NOTICE))


def run(capsys, *args: object) -> tuple[int, str, str]:
    """``fpeval ARGS`` in-process -> ``(exit code, stdout, stderr)``. ``capsys`` (kept for the
    callers' signature) is emptied first, so nothing printed before the call is mixed in."""
    if capsys is not None:
        capsys.readouterr()
    res = invoke(*args)
    return res.returncode, res.stdout, res.stderr
