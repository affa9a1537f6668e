"""``fpeval score PREDS GT``: parse, look up the protocol, evaluate, print.

The flags are built from the protocols' declared options (:mod:`fpeval.protocols`), so a new
protocol's options appear here without editing this module; a flag of another protocol than
the one the files hold is a usage error naming that protocol.
"""

from __future__ import annotations

import inspect
from enum import Enum
from pathlib import Path
from typing import Any

import typer

from fpeval import protocols
from fpeval.cli.app import OUTPUT_FILES, app
from fpeval.cli.common import Output, render_report
from fpeval.protocols import OptionSpec

HELP = """Score PREDS against GT with the official metrics of their dataset.

The protocol is recognised from the files' content; options of another protocol are refused.

Examples:
  fpeval score preds.npz gt.npz --json
  fpeval score preds.bin gt.npz --breakdown range
  fpeval score results_nusc.json gt.npz --details-out details.json
  fpeval score preds.npz gt.npz --breakdown range --plots plots/
"""

def _declared() -> dict[str, tuple[OptionSpec, list[str]]]:
    """Every option of every protocol: ``name -> (spec, [protocols that take it])``."""
    out: dict[str, tuple[OptionSpec, list[str]]] = {}
    helps: dict[str, list[str]] = {}
    common = {o.name for o in protocols.COMMON_OPTIONS}
    for name in protocols.names():
        for spec in protocols.get(name).all_options():
            if spec.name in out:
                if (spec.type, spec.choices, spec.multiple) != (out[spec.name][0].type, out[spec.name][0].choices,
                                                                out[spec.name][0].multiple):
                    raise TypeError(f"option '{spec.name}' is declared with different types by two protocols")
                out[spec.name][1].append(name)
            else:
                out[spec.name] = (spec, [name])
            if spec.name not in common:
                helps.setdefault(spec.name, []).append(f"{protocols.get(name).label}: {spec.help[0].lower()}{spec.help[1:]}")
    for key, texts in helps.items():
        spec, owners = out[key]
        out[key] = (OptionSpec(spec.name, spec.type, spec.default, " ".join(texts), spec.choices, spec.metavar, spec.output,
                               spec.multiple), owners)
    return out


def _annotation(spec: OptionSpec) -> Any:
    if spec.multiple:
        return str  # a comma list, checked item by item by the protocol's OptionSpec
    if spec.choices:
        return Enum(spec.name.title().replace("_", ""), {c: c for c in spec.choices}, type=str)
    if spec.type is Path:
        return Path | None
    return spec.type


def _kinds(role: str) -> str:
    """The protocols' own file kinds holding ``role``, for the help."""
    return ", ".join(k.description for p in protocols.all_protocols() for k in p.file_kinds if role in k.roles) or "-"


def _parameters(declared: dict[str, tuple[OptionSpec, list[str]]]) -> list[inspect.Parameter]:
    kw = inspect.Parameter.KEYWORD_ONLY
    params = [
        inspect.Parameter("ctx", kw, annotation=typer.Context),
        inspect.Parameter("preds", kw, annotation=Path, default=typer.Argument(
            ..., help=f"Predictions: fpeval .npz, a Det3D / OpenPCDet .pkl, or {_kinds('pred')}.")),
        inspect.Parameter("gt", kw, annotation=Path, default=typer.Argument(
            ..., help=f"Ground truth: fpeval .npz, or {_kinds('gt')}.")),
        inspect.Parameter("json_out", kw, annotation=bool, default=typer.Option(
            False, "--json", help="Print the metrics document as JSON on stdout.")),
        inspect.Parameter("quiet", kw, annotation=bool, default=typer.Option(
            False, "--quiet", "-q", help="No tables or progress on stderr.")),
        inspect.Parameter("plots", kw, annotation=Path | None, default=typer.Option(
            None, "--plots", metavar="DIR", help="Also draw the PR / TP-error curves as PNGs into DIR (needs fpeval[plot]).")),
        inspect.Parameter("protocol", kw, annotation=str | None, default=typer.Option(
            None, "--protocol", metavar="NAME", help=f"Force the protocol ({', '.join(protocols.names())}) instead of detecting it.")),
        inspect.Parameter("task", kw, annotation=str | None, default=typer.Option(
            None, "--task", metavar="TASK", help="detection or tracking, for files that can be both (default: predictions with "
                                                 "track ids, e.g. object.id in a Waymo .bin, are scored as tracking).")),
    ]
    for name, (spec, _owners) in declared.items():
        default = spec.default
        if spec.choices and not spec.multiple:
            default = _annotation(spec)(spec.default)
        params.append(inspect.Parameter(name, kw, annotation=_annotation(spec), default=typer.Option(
            default, spec.flag, help=spec.help, metavar=spec.metavar, show_default=spec.type is not bool and default is not None)))
    return params


_DECLARED: dict[str, tuple[OptionSpec, list[str]]] = {}


def score(ctx: typer.Context, **kwargs: Any) -> None:
    preds: Path = kwargs.pop("preds")
    gt: Path = kwargs.pop("gt")
    out = Output(kwargs.pop("json_out"), kwargs.pop("quiet"))
    forced = kwargs.pop("protocol")
    task = kwargs.pop("task")
    if task is not None and task not in ("detection", "tracking"):
        raise typer.BadParameter(f"must be detection or tracking, got '{task}'", param_hint="--task")
    plots: Path | None = kwargs.pop("plots")
    if plots is not None:
        from fpeval.plots.canvas import require_matplotlib

        require_matplotlib("--plots")
    if forced is not None and forced not in protocols.names():
        raise typer.BadParameter(f"unknown protocol '{forced}' (known: {', '.join(protocols.names())})", param_hint="--protocol")
    proto, chosen = protocols.detect_task(preds, gt, forced, task)
    given = {name: value for name, value in kwargs.items() if ctx.get_parameter_source(name).name != "DEFAULT"}
    for name in given:
        spec, owners = _DECLARED[name]
        if proto.name not in owners:
            raise typer.BadParameter(
                f"applies to {', '.join(owners)} only; these files are {proto.name}" + (f"; {chosen}" if chosen else ""),
                param_hint=spec.flag)
    try:
        options = proto.resolve_options({k: getattr(v, "value", v) for k, v in given.items()})
    except ValueError as exc:  # e.g. an unknown item of a comma-list option
        raise typer.BadParameter(f"{exc}; {chosen}" if chosen else str(exc)) from None
    from fpeval.cli.warmup import compile_notice

    compile_notice(proto.kernel_groups(preds, gt), out.quiet)
    with out.progress_sink() as sink:
        pred_ds, gt_ds = proto.load(preds, gt, options)
        result = proto.evaluate(pred_ds, gt_ds, options, (str(preds), str(gt)), sink)
    if chosen:
        result.notes.append(chosen)
    result.notes.extend(protocols.reader_notes(pred_ds, gt_ds))
    proto.write_outputs(result, options)
    render_report(out, proto.report(result), result.notes)
    if plots is not None:
        from fpeval.api import plot_curves

        written = plot_curves(result, plots)
        for path in written:
            out.info(f"wrote {path}", verbatim=True)
        if not written:
            out.info(f"--plots: {proto.name} has no curves to draw (its numbers are the table's)")
    if out.json_mode:
        out.json(result.to_json())


def register() -> None:
    """(Re)build ``score``'s flags from every registered protocol and register the verb."""
    global _DECLARED
    _DECLARED = _declared()
    OUTPUT_FILES.update(name for name, (spec, _) in _DECLARED.items() if spec.output)  # --pr-out, --details-out...
    score.__signature__ = inspect.Signature(_parameters(_DECLARED))  # type: ignore[attr-defined]
    score.__annotations__ = {p.name: p.annotation for p in score.__signature__.parameters.values()}  # type: ignore[attr-defined]
    score.__doc__ = HELP
    app.registered_commands[:] = [c for c in app.registered_commands if c.name != "score"]
    app.command(name="score", help=HELP)(score)


register()

