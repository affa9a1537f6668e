"""The typer app and its sub-apps. Command modules import these and register their verbs.

This module imports no command module (so there is no import cycle): :func:`build_command`
imports the modules listed in :data:`COMMAND_MODULES` and returns the finished click command,
with help metavars named after the value they take (``PATH``, ``N``, ``TEXT``...).
"""

from __future__ import annotations

import importlib
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import typer

from fpeval import __version__
from fpeval.cli.coerce import install as install_plain_coercion

app = typer.Typer(
    name="fpeval",
    help=(
        "FastPillars evaluation and dataset conversion: official Waymo and nuScenes metrics "
        "without TensorFlow or the devkits, and a NumPy reference forward of the model.\n\n"
        "Results and --json documents go to stdout; tables and progress go to stderr. "
        "Exit codes: 0 ok, 1 bad input, 2 usage, 3 diff outside its tolerance."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # Plain click help: option names and defaults are never cut to fit a table column.
    rich_markup_mode=None,
    context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100},
)
convert_app = typer.Typer(
    help="Convert official annotations or predictions into an fpeval .npz.", no_args_is_help=True,
    rich_markup_mode=None,
)
export_app = typer.Typer(
    help="Write an fpeval .npz back out in an official submission format.", no_args_is_help=True,
    rich_markup_mode=None,
)
app.add_typer(convert_app, name="convert")
app.add_typer(export_app, name="export")

#: Modules under fpeval.cli that register the verbs no protocol owns. A protocol's own verbs come
#: from its ``cli_modules`` (or the generic ``convert NAME`` / ``export NAME``,
#: :mod:`fpeval.cli.protocol_verbs`): a new protocol edits nothing here.
COMMAND_MODULES = (
    "demo",
    "diff",
    "inspect",
    "model_infer",
    "model_weights",
    "pkl_convert",
    "plots",
    "score",
    "track",
    "warmup",
)


def _show_version(value: bool) -> None:
    if value:
        sys.stdout.write(f"fpeval {__version__}\n")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", is_eager=True, callback=_show_version,
                                 help="Print the fpeval version and exit."),
) -> None:
    """Global options only; the verbs do the work."""


def load_commands() -> typer.Typer:
    """Import every command module (each registers its verbs on the apps above); the app."""
    global _LOADED_FOR
    from fpeval import protocols

    names = tuple(protocols.names())
    if _LOADED_FOR != names:  # first call, or a protocol registered since (fpeval.protocols.register)
        for name in COMMAND_MODULES:
            importlib.import_module(f"fpeval.cli.{name}")
        from fpeval.cli import score
        from fpeval.cli.protocol_verbs import register_protocol_verbs

        if _LOADED_FOR is not None:
            score.register()  # its flags come from every protocol's options
        register_protocol_verbs()
        _LOADED_FOR = names
    return app


_LOADED_FOR: tuple[str, ...] | None = None


_TYPE_METAVARS = {Path: "PATH", int: "N", float: "X", str: "TEXT"}


def _metavar(param: Any) -> str | None:
    """A help metavar from the parameter's annotation: PATH, N, X, TEXT, [a|b] for choices."""
    desc = getattr(param, "type_descriptor", None)
    if desc is None:
        return None
    if desc.is_choice:
        return "[" + "|".join(str(getattr(c, "value", c)) for c in desc.choices or ()) + "]"
    annotation = desc.annotation
    if desc.is_list:
        args = getattr(annotation, "__args__", ())
        annotation = args[0] if args else str
    if desc.is_path:
        return "PATH"
    return _TYPE_METAVARS.get(annotation, "VALUE")


def _keep_layout(help_text: str) -> str:
    """Mark indented paragraphs (example blocks) with click's no-rewrap marker ``\\b``."""
    paragraphs = help_text.split("\n\n")
    for i, para in enumerate(paragraphs):
        lines = para.split("\n")
        if len(lines) > 1 and all(line.startswith(" ") for line in lines[1:]) and not para.startswith("\b"):
            paragraphs[i] = "\b\n" + para
    return "\n\n".join(paragraphs)


#: Parameters that name a file (or folder) a verb writes: checked while the command line is
#: parsed, before any work, so a read-only folder fails at once naming the user's path.
OUTPUT_FILES = {"output", "out_alias", "dump_raw"}
OUTPUT_FOLDERS = {"plots", "workdir", "points_dir", "output_dir"}  # output_dir: a verb writing a folder of files


def _output_check(param: Any, folder: bool) -> None:
    inner = param.callback

    def check(ctx: Any, p: Any, value: Any) -> Any:
        if inner is not None:
            value = inner(ctx, p, value)
        if value is not None and not ctx.resilient_parsing:
            from fpeval.atomic import OutputKindError, check_writable

            try:
                check_writable(value, folder=folder)
            except OutputKindError as exc:  # the path given is of the wrong kind: a usage error
                raise typer.BadParameter(f"{exc.path} {exc.problem}") from None
        return value

    param.callback = check


def _polish(cmd: Any) -> None:
    if getattr(cmd, "help", None):
        cmd.help = _keep_layout(cmd.help)
        if not cmd.short_help:  # the whole first sentence in command lists, not 45 characters + "..."
            first = cmd.help.split("\n\n")[0].replace("\n", " ")
            cmd.short_help = re.split(r"(?<=\.)\s", first)[0]
    install_plain_coercion(cmd)
    for param in getattr(cmd, "params", ()):
        if param.name in OUTPUT_FILES or param.name in OUTPUT_FOLDERS:
            _output_check(param, folder=param.name in OUTPUT_FOLDERS)
        if getattr(param, "is_flag", False):
            param.show_default = False  # "[default: no-...]" says nothing the flag name does not
            continue
        if param.metavar is not None:
            continue
        if param.param_type_name == "argument":
            param.metavar = param.name.upper() + ("..." if param.nargs != 1 else "")
        else:
            param.metavar = _metavar(param)
    for sub in getattr(cmd, "commands", {}).values():
        _polish(sub)


#: Top-level verbs registered by one command module alone: ``fpeval VERB ...`` imports only that
#: module (a verb's start-up cost is then its own). Any other first word, an option among them,
#: builds the whole app; tests/test_cli_contract.py checks this table against the registered verbs.
VERB_MODULES = {
    "demo": "demo",
    "diff": "diff",
    "export-onnx": "model_weights",
    "export-weights": "model_weights",
    "infer": "model_infer",
    "inspect": "inspect",
    "merge": "model_infer",
    "report": "plots",
    "score": "score",
    "view": "plots",
    "warmup": "warmup",
}


def build_command(args: Sequence[str] | None = None) -> Any:
    """The CLI as a click command (metavars set): every verb, or, given the command line
    ``args`` whose first word :data:`VERB_MODULES` lists, the verbs of that module only."""
    module = VERB_MODULES.get(args[0]) if args else None
    if module is not None:
        importlib.import_module(f"fpeval.cli.{module}")
    else:
        load_commands()
    key = _registered(app)
    cmd = _BUILT.get(key)
    if cmd is None:  # built once per set of registered verbs (a process calling main() again reuses it)
        cmd = typer.main.get_command(app)
        _polish(cmd)
        _BUILT.clear()
        _BUILT[key] = cmd
    return cmd


_BUILT: dict[tuple, Any] = {}


def _registered(t: typer.Typer) -> tuple:
    """What is registered on a typer app: its command infos (by identity: a verb registered
    again, e.g. ``score`` with a new protocol's flags, is a new one), its sub-apps, recursively."""
    return (tuple(t.registered_commands),
            tuple((g.name, g, _registered(g.typer_instance)) for g in t.registered_groups))


def iter_verbs(cmd: Any | None = None, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every leaf command as its word path, e.g. ``('convert', 'waymo')``."""
    cmd = build_command() if cmd is None else cmd
    subs = getattr(cmd, "commands", None)
    if not subs:
        return [prefix]
    return [v for name, sub in sorted(subs.items()) for v in iter_verbs(sub, (*prefix, name))]
