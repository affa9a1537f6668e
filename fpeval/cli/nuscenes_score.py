"""``fpeval score`` for nuScenes: results JSON or converted npz against a converted GT npz.

Prints the devkit's ``metrics_summary.json`` document with ``--json`` (strict JSON: NaN -> null)
and the devkit's summary / per-class printout as tables on stderr. ``--details-out`` writes the
``metrics_details.json`` curves.
"""

from __future__ import annotations

import threading
from pathlib import Path

from rich.table import Table

from fpeval import dataset
from fpeval.atomic import atomic_output
from fpeval.cli.common import dumps_strict
from fpeval.cli.score import ScoreOptions, register_scorer
from fpeval.dataset import Dataset
from fpeval.errors import InputError


def _read_predictions(path: Path, gt: Dataset, allow_missing_samples: bool) -> Dataset:
    if path.suffix.lower() == ".json":
        from fpeval.converters.nuscenes_results import read_results

        return read_results(path, gt, allow_missing_samples)
    # The metric uses the stored yaw (the devkit's quaternion_yaw, written by the converter):
    # the quaternions are not needed, so their decompression is skipped.
    return dataset.load(path, skip_optional=("rotation",))


def _fmt(value: float, digits: int) -> str:
    return "nan" if value != value else f"{value:.{digits}f}"


def summary_tables(result) -> tuple[Table, Table]:
    """The devkit's printout as two rich tables: headline numbers and per-class results."""
    from fpeval.metrics.nuscenes.config import TP_METRIC_LABELS, TP_METRICS

    head = Table(title="nuScenes detection (devkit 1.2.0 rules)", show_header=False)
    head.add_column("metric")
    head.add_column("value", justify="right")
    head.add_row("mAP", _fmt(result.mean_ap, 4))
    for m, err in result.tp_errors.items():
        head.add_row(TP_METRIC_LABELS[m], _fmt(err, 4))
    head.add_row("NDS", _fmt(result.nd_score, 4))
    head.add_row("Eval time", f"{result.eval_time:.1f}s")
    per = Table(title="Per-class results")
    for col in ("Object Class", "AP", "ATE", "ASE", "AOE", "AVE", "AAE"):
        per.add_column(col, justify="left" if col == "Object Class" else "right")
    aps = result.mean_dist_aps
    for name in result.cfg.class_names:
        per.add_row(name, _fmt(aps[name], 3), *[_fmt(result.label_tp_errors[name][m], 3) for m in TP_METRICS])
    return head, per


def _warm_up_kernels() -> threading.Thread:
    """Import numba and load the matching kernel on a thread while the files are read
    (zlib / JSON parsing and numba's start-up then share the two cores)."""

    def run() -> None:
        from fpeval.metrics.nuscenes.algo import warm_up

        warm_up()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


@register_scorer("nuscenes")
def score_nuscenes(opts: ScoreOptions) -> None:
    # Files first, metric imports after: the thread imports numba meanwhile (importing
    # metrics.nuscenes here would wait for it).
    from fpeval.cli.warmup import compile_notice

    compile_notice(["nuscenes"], opts.out.quiet)
    warm = _warm_up_kernels()
    gt = dataset.load(opts.gt)
    if gt.meta.kind != "gt":
        raise InputError(str(opts.gt), f"GT must be a ground-truth file (kind 'gt'), got kind '{gt.meta.kind}'", field="meta")
    pred = _read_predictions(opts.preds, gt, opts.allow_missing_samples)
    warm.join()
    from fpeval.metrics.nuscenes import evaluate, load_config

    cfg = load_config(opts.config)
    result = evaluate(
        gt, pred, cfg, allow_missing_samples=opts.allow_missing_samples,
        gt_source=str(opts.gt), pred_source=str(opts.preds), workers=opts.workers,
    )
    if result.all_empty:
        opts.out.info(
            "[yellow]warning:[/] no boxes at all in the "
            + ("predictions" if result.counts["pred"]["total"] == 0 else "ground truth")
            + " (the devkit raises 'Invalid box type: None' here; fpeval reports mAP 0, NDS 0)"
        )
    if opts.details_out is not None:
        with atomic_output(opts.details_out, "w") as handle:
            handle.write(dumps_strict(result.details()) + "\n")
    head, per = summary_tables(result)
    opts.out.table(head)
    opts.out.table(per)
    c = result.counts
    opts.out.info(
        f"GT boxes {c['gt']['kept']} of {c['gt']['total']} kept by the filters; "
        f"predictions {c['pred']['kept']} of {c['pred']['total']}"
    )
    if opts.out.json_mode:
        opts.out.json(result.summary())
