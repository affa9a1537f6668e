"""Option values without pydantic on the start-up path.

typer (>= 0.29) converts every command-line value through a pydantic ``TypeAdapter``: the first
value parsed imports pydantic and builds a schema per parameter, about a tenth of a warm
``fpeval score`` of one frame. fpeval's parameters are plain (``str``, ``int``, ``float``,
``Path``, an ``Enum`` of choices, lists of these), so :func:`install` gives each such parameter a
converter that handles the values it can tell are valid with the same result typer would give
(the same ``Path`` checks, the same ``Enum`` member, the same number). Any other value, a value
outside a declared ``min`` / ``max`` included, goes to typer's own conversion, so every error
message stays typer's. On a typer without this machinery :func:`install` does nothing.
"""

from __future__ import annotations

import re
from enum import Enum
from pathlib import Path
from typing import Any, get_args, get_origin

# Only the plain spellings (no sign '+', no leading zeros, no '_', no blanks): anything else is
# left to typer, whose parser decides what it accepts.
_INT = re.compile(r"-?(0|[1-9][0-9]*)")
_FLOAT = re.compile(r"-?(0|[1-9][0-9]*)(\.[0-9]+)?([eE][+-]?[0-9]{1,3})?")
_MISS = object()


def _leaf(value: Any, annotation: Any, info: Any, param: Any, ctx: Any) -> Any:
    """The converted value, or ``_MISS`` when typer's own conversion must decide."""
    if annotation is str:
        return value if isinstance(value, str) else _MISS
    if annotation is bool:
        return value if isinstance(value, bool) else _MISS
    if annotation is int or annotation is float:
        if isinstance(value, bool):
            return _MISS
        if isinstance(value, str):
            if not (_INT if annotation is int else _FLOAT).fullmatch(value):
                return _MISS
            number = annotation(value)
        elif isinstance(value, int) or (annotation is float and isinstance(value, float)):
            number = annotation(value)
        else:
            return _MISS
        if getattr(info, "clamp", False):
            return _MISS
        lo, hi = getattr(info, "min", None), getattr(info, "max", None)
        if (lo is not None and number < lo) or (hi is not None and number > hi):
            return _MISS
        return number
    if isinstance(annotation, type) and issubclass(annotation, Enum):
        if isinstance(value, annotation):
            return value
        if isinstance(value, str) and getattr(info, "case_sensitive", True) \
                and getattr(ctx, "token_normalize_func", None) is None:
            for member in annotation:
                if str(member.value) == value:
                    return member
        return _MISS
    if annotation is Path and getattr(info, "path_type", None) in (None, Path) and not getattr(info, "parser", None):
        if isinstance(value, str) and value:
            value = Path(value)
        if not isinstance(value, Path):
            return _MISS
        from typer._param_types import coerce_cli_path

        return coerce_cli_path(value, info, path_type=Path, param=param, ctx=ctx)
    return _MISS


class _Plain:
    """A typer runtime parameter (``coerce(value, param, ctx)``) for plain annotations."""

    def __init__(self, descriptor: Any) -> None:
        self.descriptor = descriptor
        self._typer: Any = None

    def _fallback(self, value: Any, param: Any, ctx: Any) -> Any:
        if self._typer is None:
            from typer._coercion import build_runtime_param

            self._typer = build_runtime_param(self.descriptor)
        return self._typer.coerce(value, param=param, ctx=ctx)

    def coerce(self, value: Any, param: Any, ctx: Any) -> Any:
        multi = param.multiple or param.nargs == -1
        if value is None:
            return () if multi else None
        annotation, info = self.descriptor.annotation, self.descriptor.parameter_info
        if get_origin(annotation) is list:
            if not isinstance(value, (list, tuple)):
                return self._fallback(value, param, ctx)
            (inner,) = get_args(annotation) or (str,)
            out = [_leaf(v, inner, info, param, ctx) for v in value]
            return self._fallback(value, param, ctx) if any(v is _MISS for v in out) else out
        if multi:
            return self._fallback(value, param, ctx)
        out = _leaf(value, annotation, info, param, ctx)
        return self._fallback(value, param, ctx) if out is _MISS else out


def _plain_annotation(annotation: Any) -> bool:
    if get_origin(annotation) is list:
        args = get_args(annotation)
        return len(args) <= 1 and all(_plain_annotation(a) for a in args)
    return annotation in (str, bool, int, float, Path) or (isinstance(annotation, type) and issubclass(annotation, Enum))


def _install(param: Any) -> None:
    descriptor = getattr(param, "type_descriptor", None)
    if descriptor is None or not hasattr(param, "_runtime_param") or param._runtime_param is not None:
        return
    if getattr(descriptor, "file_annotation", None) is not None or not _plain_annotation(descriptor.annotation):
        return
    param._runtime_param = _Plain(descriptor)


def install(cmd: Any) -> None:
    """Give the parameters of a typer command that have plain annotations, its ``--help``
    option included (made on first use), the converter above. Idempotent."""
    for param in getattr(cmd, "params", ()):
        _install(param)
    made = getattr(cmd, "get_help_option", None)
    if made is None or getattr(made, "_fpeval_plain", False):
        return

    def get_help_option(ctx: Any) -> Any:
        option = made(ctx)
        if option is not None:
            _install(option)
        return option

    get_help_option._fpeval_plain = True  # type: ignore[attr-defined]
    cmd.get_help_option = get_help_option
