"""``fpeval score`` for Waymo: AP / APH at LEVEL_1 / LEVEL_2 (the official op's numbers).

Parses nothing itself (``fpeval.cli.score`` does); loads both sides (fpeval .npz, or Waymo
``Objects`` .bin converted on the fly), calls :func:`fpeval.metrics.waymo.evaluate`, prints.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rich.table import Table

from fpeval import dataset
from fpeval.atomic import atomic_output
from fpeval.cli.score import ScoreOptions, register_scorer
from fpeval.errors import InputError, MissingExtraError


def load_side(path: Path, expected_kind: str) -> dataset.Dataset:
    """An fpeval .npz, or an Objects .bin (converted in memory); checks its kind."""
    if path.suffix.lower() == ".bin":
        try:
            from fpeval.converters.waymo_objects import read_objects
        except ImportError as exc:
            raise MissingExtraError("protobuf", "waymo", f"reading {path.name} ({exc})") from None
        # The side's role settles an ambiguous file; a clear file of the other kind is an error.
        ds = read_objects([path], kind=expected_kind)
        dataset.validate(ds, str(path))
    else:
        ds = dataset.load(path)
    if ds.meta.dataset != "waymo":
        raise InputError(str(path), f"dataset is '{ds.meta.dataset}', expected 'waymo'", field="meta.dataset")
    if ds.meta.kind != expected_kind:
        what = "ground truth" if expected_kind == "gt" else "predictions"
        hint = " (a ground-truth file given as predictions?)" if expected_kind == "pred" else " (predictions given as ground truth?)"
        raise InputError(str(path), f"expected {what} (kind '{expected_kind}'), got kind '{ds.meta.kind}'{hint}", field="meta.kind")
    return ds


def metrics_table(title: str, table: dict) -> Table:
    """Percent with two decimals, the way papers report them."""
    out = Table(title=title)
    out.add_column("class")
    for level in ("LEVEL_1", "LEVEL_2"):
        out.add_column(f"{level} AP", justify="right")
        out.add_column(f"{level} APH", justify="right")
    for cls, levels in table.items():
        row = [cls]
        for level in ("LEVEL_1", "LEVEL_2"):
            row += [f"{100 * levels[level]['AP']:.2f}", f"{100 * levels[level]['APH']:.2f}"]
        out.add_row(*row)
    return out


@register_scorer("waymo")
def score_waymo(opts: ScoreOptions) -> None:
    from concurrent.futures import ThreadPoolExecutor

    from fpeval.cli.warmup import compile_notice

    bins = any(p.suffix.lower() == ".bin" for p in (opts.gt, opts.preds))
    compile_notice(["waymo", "waymo_read"] if bins else ["waymo"], opts.out.quiet)
    from fpeval.metrics.waymo import evaluate_inputs, prepare, slim, warm_up

    # Decompression releases the GIL: read both files while numba loads its kernels.
    with ThreadPoolExecutor(max_workers=2) as pool:
        gt_future = pool.submit(load_side, opts.gt, "gt")
        pred_future = pool.submit(load_side, opts.preds, "pred")
        warm_up()
        gt = slim(gt_future.result())
        pred = slim(pred_future.result())
        del gt_future, pred_future  # they hold the full datasets
    inputs = prepare(gt, pred, difficulty_rule=opts.difficulty_rule.value, gt_path=str(opts.gt), pred_path=str(opts.preds))
    # The prepared arrays are all scoring needs: free the datasets.
    del gt, pred
    with opts.out.progress("scoring", inputs.n_frames) as advance:
        result = evaluate_inputs(inputs, breakdown=opts.breakdown.value, legacy_ap=opts.legacy_ap, progress=advance,
                                 workers=opts.workers)
    doc = result.to_json()
    if opts.pr_out is not None:
        with atomic_output(opts.pr_out) as handle:
            np.savez_compressed(handle, **result.pr_arrays())
    integration = "packages <= 1.3 (--legacy-ap)" if opts.legacy_ap else "packages >= 1.4"
    opts.out.table(metrics_table(
        f"Waymo 3D detection, OBJECT_TYPE, difficulty rule '{opts.difficulty_rule.value}', AP integration of {integration}",
        doc["metrics"],
    ))
    for name, table in doc["breakdowns"].items():
        opts.out.table(metrics_table(name, table))
    c = result.counts
    opts.out.info(
        f"{c['frames']} frames ({c['frames_only_in_predictions']} only in predictions), "
        f"{c['gt_boxes']} GT boxes ({c['gt_dropped_zero_points']} 0-point GT dropped), {c['predictions']} predictions"
    )
    if opts.out.json_mode:
        opts.out.json(doc)
