"""``fpeval diff``: how far a candidate run (a deployed build) is from the reference, exit 3 if too far."""

from __future__ import annotations

from pathlib import Path

import typer

from fpeval.cli.app import app
from fpeval.cli.common import Output, fitted_tables

#: Exit code of a comparison outside the tolerance (0: within, 1: bad input, 2: usage).
EXIT_OUTSIDE_TOLERANCE = 3
#: Tensor notes printed before the rest are counted in one line (a mismatch often hits every tensor).
MAX_TENSOR_NOTES = 3


@app.command()
def diff(
    reference: Path = typer.Argument(..., help="Reference run: a raw dump (infer --dump-raw, or any .npz of tap arrays) or predictions."),
    candidate: Path = typer.Argument(..., help="Candidate run of the same kind (e.g. --backend onnxruntime with an fp16 graph)."),
    gt: Path | None = typer.Option(None, "--gt", help="Ground truth (an fpeval .npz or any GT file fpeval reads): score both prediction files and compare the per-class metrics."),
    tol: float = typer.Option(1e-3, "--tol", min=0.0, metavar="X", help="Max error of a tensor relative to the reference's abs-max (also the element threshold of 'over tol')."),
    score_tol: float = typer.Option(1e-2, "--score-tol", min=0.0, metavar="X", help="Max |score delta| of matched boxes."),
    unmatched_tol: int = typer.Option(0, "--unmatched-tol", min=0, metavar="N", help="Boxes allowed unmatched per frame (both sides together)."),
    metric_tol: float = typer.Option(1e-3, "--metric-tol", min=0.0, metavar="X", help="Max |delta| of a per-class metric (with --gt)."),
    top: int = typer.Option(10, "--top", min=1, metavar="N", help="Frames shown in the table (the worst first)."),
    json_out: bool = typer.Option(False, "--json", help="Print the whole comparison as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No tables on stderr."),
) -> None:
    """Compare CANDIDATE with REFERENCE tensor by tensor, box by box and (with --gt) in the metric.

    Boxes match within a frame when the labels agree and BEV IoU >= 0.9 or the centres are closer
    than 0.1 m. Exit 0 when everything is within the tolerances, 3 when something is not (the
    worst tensor and frame are named), 1 for bad input, 2 for usage.

    Examples:
      fpeval diff ref_raw.npz fp16_raw.npz
      fpeval diff ref_preds.npz trt_preds.npz --gt gt.npz --json
    """
    from fpeval.api import diff as run_diff
    from fpeval.deploy.diff import Tolerance

    out = Output(json_out, quiet)
    result = run_diff(reference, candidate, gt=gt, tol=Tolerance(tol, score_tol, unmatched_tol, metric_tol))
    _report(out, result, top)
    if json_out:
        out.json(result.to_json())
    if not result.within_tolerance:
        raise typer.Exit(EXIT_OUTSIDE_TOLERANCE)


def _g(x: float) -> str:
    return f"{x:.3g}"


def _report(out: Output, result, top: int, width: int | None = None) -> None:
    def mark(ok: bool) -> str:
        return "ok" if ok else "OUT"

    def show(title: str, columns: list[str], rows: list[list[str]], left: set[str], keys: int = 1) -> None:
        for table in fitted_tables(title, columns, rows, left, keys, width):
            out.table(table)

    if result.tensors:
        show(f"tensors (tol {result.tolerance.tensor:g} of abs-max)",
             ["tensor", "shape", "max err", "mean err", "absmax", "rel err", "1 - cos", "over", ""],
             [[d.name, "x".join(map(str, d.shape)), _g(d.max_abs_error), _g(d.mean_abs_error), _g(d.abs_max),
               _g(d.rel_error), f"{1 - d.cosine:.1e}", f"{100 * d.share_over_tol:.2f}%", mark(d.within)]
              for d in result.tensors], {"tensor", ""})
    if result.frames:
        frames = sorted(result.frames, key=lambda f: (f.unmatched_reference + f.unmatched_candidate, f.max_abs_score_delta), reverse=True)
        shown = frames[:top]
        show(f"frames ({len(shown)} of {len(frames)}, worst first; score tol {result.tolerance.score:g}, "
             f"unmatched tol {result.tolerance.unmatched})",
             ["frame", "ref", "cand", "match", "only ref", "only cand", "max|dS|", "mean dS", "ctr err m", ""],
             [[f.frame_id, str(f.reference_boxes), str(f.candidate_boxes), str(f.matched), str(f.unmatched_reference),
               str(f.unmatched_candidate), _g(f.max_abs_score_delta), _g(f.mean_score_delta), _g(f.max_center_error_m),
               mark(f.within)] for f in shown], {"frame", ""})
    if result.metrics:
        show(f"{result.protocol} metrics vs the ground truth (tol {result.tolerance.metric:g})",
             ["class", "metric", "reference", "candidate", "delta", ""],
             [[m.class_name, m.metric, f"{m.reference:.4f}", f"{m.candidate:.4f}", f"{m.delta:+.4f}", mark(m.within)]
              for m in result.metrics], {"class", "metric", ""}, keys=2)
    noted = [d for d in result.tensors if d.note]
    for d in noted[:MAX_TENSOR_NOTES]:
        out.info(f"note: {d.name}: {d.note}")
    if len(noted) > MAX_TENSOR_NOTES:
        out.info(f"note: {len(noted) - MAX_TENSOR_NOTES} more tensors with notes (all of them in --json)")
    for note in result.notes:
        out.info(f"note: {note}")
    verdict = "within tolerance" if result.within_tolerance else "OUTSIDE tolerance"
    parts = []
    if result.worst_tensor is not None:
        w = result.worst_tensor
        parts.append(f"worst tensor {w.name} (rel err {_g(w.rel_error)})")
    if result.worst_frame is not None:
        f = result.worst_frame
        parts.append(f"worst frame {f.frame_id} ({f.unmatched_reference + f.unmatched_candidate} unmatched, "
                     f"max |d score| {_g(f.max_abs_score_delta)})")
    if result.worst_metric is not None:
        m = result.worst_metric
        parts.append(f"worst metric {m.class_name} {m.metric} ({m.delta:+.4f})")
    out.info(f"{verdict}: " + "; ".join(parts))
