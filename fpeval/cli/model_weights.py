"""``fpeval export-weights``: an official checkpoint -> fused model.npz (BN folded, RepVGG merged)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer

from fpeval.cli.app import app
from fpeval.cli.common import Output


@app.command("export-weights")
def export_weights(
    checkpoint: Path = typer.Argument(..., help="Det3D checkpoint (.pth, zip or legacy format; train or deploy form) or a model.npz."),
    config: str = typer.Option(..., "--config", "-c", metavar="NAME|PATH", help="Model YAML, or a shipped config name (nuscenes_fastpillars_6631, waymo_fastpillars_6631, tiny)."),
    output: Path = typer.Option(..., "--output", "-o", help="Output model.npz (fused float32 weights + the config)."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No messages on stderr."),
) -> None:
    """Read CHECKPOINT without torch, check every key and shape against the config, fold every
    BatchNorm, re-parameterise every RepVGG unit, and write OUTPUT (loading it needs only numpy).

    Example: fpeval export-weights fastpillars_nusc.pth --config nuscenes_fastpillars_6631 -o model.npz
    """
    from fpeval.model.config import load_config
    from fpeval.model.weights_npz import export_fused, load_model_weights

    out = Output(json_out, quiet)
    cfg = load_config(config)
    fused = load_model_weights(checkpoint, cfg)
    export_fused(output, fused, cfg, source=str(checkpoint))
    n_params = int(sum(np.prod(a.shape) for a in fused.values()))
    summary = {"output": str(output), "config": cfg.name, "layers": len(fused) // 2, "parameters": n_params}
    if json_out:
        out.json(summary)
    else:
        out.info(f"wrote {output}: config '{cfg.name}', {len(fused) // 2} fused layers, {n_params:,} parameters")
