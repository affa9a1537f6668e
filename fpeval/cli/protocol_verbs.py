"""``fpeval convert NAME`` and ``fpeval export NAME`` for every protocol without verbs of its own.

A protocol that lists no :attr:`~fpeval.protocols.base.ScoringProtocol.cli_modules` gets both
verbs here, their flags built from its ``read_options`` / ``export_options`` (as ``fpeval
score``'s are from its ``options``): ``convert NAME SRC... -o OUT [--kind gt|pred] [--gt GT]``
reads through :func:`fpeval.convert`, ``export NAME NPZ -o OUT [--gt GT]`` writes through
:func:`fpeval.export`. So a new protocol is on the command line without editing this package.
"""

from __future__ import annotations

import inspect
from enum import Enum
from pathlib import Path
from typing import Any

import typer

from fpeval import protocols
from fpeval.cli.app import convert_app, export_app
from fpeval.cli.common import Output, require_output
from fpeval.protocols import OptionSpec


def _annotation(spec: OptionSpec) -> Any:
    if spec.choices:
        return Enum(spec.name.title().replace("_", ""), {c: c for c in spec.choices}, type=str)
    if spec.type is Path:
        return Path | None
    return spec.type


def _option_parameters(specs: tuple[OptionSpec, ...]) -> list[inspect.Parameter]:
    kw = inspect.Parameter.KEYWORD_ONLY
    out = []
    for spec in specs:
        default = _annotation(spec)(spec.default) if spec.choices else spec.default
        out.append(inspect.Parameter(spec.name, kw, annotation=_annotation(spec), default=typer.Option(
            default, spec.flag, help=spec.help, metavar=spec.metavar, show_default=spec.type is not bool and default is not None)))
    return out


def _common(kw: Any) -> list[inspect.Parameter]:
    return [
        inspect.Parameter("output", kw, annotation=Path | None, default=typer.Option(
            None, "--output", "-o", help="The file to write (required).")),
        inspect.Parameter("gt", kw, annotation=Path | None, default=typer.Option(
            None, "--gt", metavar="GT.npz", help="The ground truth, for files read (or written) against it.")),
        inspect.Parameter("json_out", kw, annotation=bool, default=typer.Option(
            False, "--json", help="Print a summary as JSON on stdout.")),
        inspect.Parameter("quiet", kw, annotation=bool, default=typer.Option(
            False, "--quiet", "-q", help="No summary on stderr.")),
    ]


def _values(kwargs: dict[str, Any], specs: tuple[OptionSpec, ...]) -> dict[str, Any]:
    return {s.name: getattr(kwargs[s.name], "value", kwargs[s.name]) for s in specs}


def _convert_command(proto: protocols.ScoringProtocol) -> None:
    kinds = ", ".join(k.description for k in proto.file_kinds) or "its files"
    kw = inspect.Parameter.KEYWORD_ONLY

    def command(**kwargs: Any) -> None:
        from fpeval import api
        from fpeval.protocols.sniff import sniff_all

        out = Output(kwargs["json_out"], kwargs["quiet"])
        target = require_output(kwargs["output"], None)
        sources = list(kwargs["src"])
        found = sniff_all(sources)
        if found.protocol != proto.name:
            from fpeval.errors import InputError

            raise InputError(str(sources[0]), f"is {found.description}, not {kinds}")
        kind = kwargs["kind"]
        warnings: list[str] = []
        ds = api.convert(sources, target, None if kind is None else kind.value, gt=kwargs["gt"], warnings=warnings,
                         **_values(kwargs, proto.read_options))
        for w in warnings:
            out.info(f"note: {w}")
        out.info(f"wrote {target}: {ds.meta.kind}, {ds.num_frames} frames, {ds.num_boxes} boxes")
        if out.json_mode:
            out.json({"output": str(target), "kind": ds.meta.kind, "source_type": found.kind,
                      "sources": [str(s) for s in sources], "frames": ds.num_frames, "boxes": ds.num_boxes,
                      "warnings": warnings})

    role = Enum("Role", {"gt": "gt", "pred": "pred"}, type=str)
    params = [
        inspect.Parameter("src", kw, annotation=list[Path], default=typer.Argument(..., help=f"The file(s) to read: {kinds}.")),
        *_common(kw),
        inspect.Parameter("kind", kw, annotation=role | None, default=typer.Option(
            None, "--kind", help="Ground truth or predictions, where the file does not say.")),
        *_option_parameters(proto.read_options),
    ]
    command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    command.__annotations__ = {p.name: p.annotation for p in params}
    doc = f"Convert {proto.label} files ({kinds}) into an fpeval .npz.\n\nExample: fpeval convert {proto.name} SRC -o out.npz"
    convert_app.command(name=proto.name, help=doc)(command)


def _export_command(proto: protocols.ScoringProtocol) -> None:
    kw = inspect.Parameter.KEYWORD_ONLY

    def command(**kwargs: Any) -> None:
        from fpeval import api

        out = Output(kwargs["json_out"], kwargs["quiet"])
        target = require_output(kwargs["output"], None)
        files = api.export(kwargs["npz"], target, gt=kwargs["gt"], **_values(kwargs, proto.export_options))
        for f in files:
            out.info(f"wrote {f} ({f.stat().st_size} bytes)")
        if out.json_mode:
            out.json({"input": str(kwargs["npz"]), "files": [{"path": str(f), "bytes": f.stat().st_size} for f in files]})

    params = [
        inspect.Parameter("npz", kw, annotation=Path, default=typer.Argument(..., help=f"An fpeval .npz of {proto.label} data.")),
        *_common(kw),
        *_option_parameters(proto.export_options),
    ]
    command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    command.__annotations__ = {p.name: p.annotation for p in params}
    doc = f"Write an fpeval .npz of {proto.label} data in its official format.\n\nExample: fpeval export {proto.name} preds.npz -o OUT"
    export_app.command(name=proto.name, help=doc)(command)


_DONE: set[str] = set()


def _drop(name: str) -> None:
    """Remove the generic verbs of a protocol no longer registered."""
    for sub in (convert_app, export_app):
        sub.registered_commands[:] = [c for c in sub.registered_commands if c.name != name]


def register_protocol_verbs() -> None:
    """Import each protocol's own CLI modules, or give it the generic convert / export verbs
    (once per protocol: one registered later is added on the next call, one unregistered dropped)."""
    import importlib

    current = set(protocols.names())
    for gone in sorted(_DONE - current):
        _drop(gone)
        _DONE.discard(gone)
    for proto in protocols.all_protocols():
        if proto.name in _DONE:
            continue
        _DONE.add(proto.name)
        if proto.cli_modules:
            for module in proto.cli_modules:
                importlib.import_module(module)
            continue
        if proto.file_kinds:
            _convert_command(proto)
        if type(proto).export is not protocols.ScoringProtocol.export:
            _export_command(proto)
