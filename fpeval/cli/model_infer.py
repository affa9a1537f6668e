"""``fpeval infer --numpy``: the NumPy FastPillars over point files or a converted split; ``fpeval merge``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer

from fpeval.cli import app
from fpeval.cli.common import Output, stderr
from fpeval.errors import InputError


def _load_net(weights: Path, config: str | None):
    from fpeval.model.config import load_config
    from fpeval.model.network import FastPillarsNet
    from fpeval.model.weights import is_fused_npz, load_fused_npz, load_model_weights

    if config is None and is_fused_npz(weights):
        fused, cfg = load_fused_npz(weights)
    else:
        cfg = load_config(config or "nuscenes_fastpillars_6631")
        fused = load_model_weights(weights, cfg)
    return FastPillarsNet(cfg, fused)


@app.command()
def infer(
    weights: Path = typer.Option(..., "--weights", help="Official Det3D checkpoint (.pth, zip or legacy, train or deploy form) or an exported model.npz."),
    output: Path = typer.Option(..., "--output", "-o", help="Predictions .npz to write."),
    numpy_backend: bool = typer.Option(True, "--numpy", help="Run the NumPy + numba reference forward (the only backend)."),
    config: str | None = typer.Option(None, "--config", help="Model YAML or shipped config name (default: the model.npz's own config, else nuscenes_fastpillars_6631)."),
    points: list[Path] | None = typer.Option(None, "--points", help="Point file (.bin nuScenes float32 x 5, or .npy N x C) or folder of them; one frame each. Repeatable."),
    dataset_path: Path | None = typer.Option(None, "--dataset", help="Converted ground truth .npz: run its frames as the official loader does."),
    dataroot: Path | None = typer.Option(None, "--dataroot", help="Folder the dataset's lidar_path / sweep_path are relative to."),
    nsweeps: int = typer.Option(10, "--nsweeps", help="nuScenes: key frame + previous sweeps per input (official: 10)."),
    limit: int | None = typer.Option(None, "--limit", help="Only the first N frames."),
    shard: str | None = typer.Option(None, "--shard", help="K/N: run the K-th of N contiguous blocks of frames (1-based), merge with 'fpeval merge'."),
    dump_raw: Path | None = typer.Option(None, "--dump-raw", help="Also write the first frame's raw tensors (canvas, x_conv4, x_conv5, neck, task heads, C x H x W) and final det3d boxes."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress or summary on stderr."),
) -> None:
    """Run FastPillars with NumPy on point clouds; write predictions as an fpeval .npz.

    Examples:
      fpeval infer --numpy --weights model.npz --points scan.bin -o preds.npz
      fpeval infer --numpy --weights latest.pth --dataset nusc_val.npz --dataroot /data/nuscenes -o preds.npz
    """
    from fpeval import dataset as fds
    from fpeval.atomic import atomic_output
    from fpeval.model.infer import infer_dataset, infer_point_files, parse_shard, select_frames
    from fpeval.model.inputs import list_point_files

    out = Output(quiet=quiet)
    if not numpy_backend:
        raise InputError(None, "only the NumPy backend exists: pass --numpy", field="--numpy")
    if (points is None) == (dataset_path is None):
        raise InputError(None, "give exactly one of --points FILE... or --dataset GT.npz --dataroot DIR", field="--points/--dataset")
    if dataset_path is not None and dataroot is None:
        raise InputError(str(dataset_path), "--dataset needs --dataroot (the folder its lidar paths are relative to)", field="--dataroot")
    if limit is not None and limit < 0:
        raise InputError(None, f"--limit must be >= 0, got {limit}", field="--limit")
    if nsweeps < 1:
        raise InputError(None, f"--nsweeps must be >= 1, got {nsweeps}", field="--nsweeps")
    shard_kn = parse_shard(shard) if shard is not None else None
    if not weights.exists():
        raise InputError(str(weights), "no such weights file", field="--weights")

    from fpeval.cli.warmup import compile_notice

    compile_notice(["model"], quiet)
    net = _load_net(weights, config)
    source = f"fpeval infer --numpy --weights {weights.name} (model {net.cfg.name})"
    if points is not None:
        files = list_point_files(list(points))
        rows = select_frames(len(files), limit, shard_kn)
        files = [files[int(r)] for r in rows]
        with out.progress("infer", len(files)) as advance:
            preds, results, stats = infer_point_files(net, files, advance, dump_raw is not None, source)
    else:
        gt = fds.load(dataset_path)
        rows = select_frames(gt.num_frames, limit, shard_kn)
        with out.progress("infer", len(rows)) as advance:
            preds, results, stats = infer_dataset(net, gt, dataroot, rows, nsweeps, advance, dump_raw is not None, source, str(dataset_path))
    if stats.dropped_points:
        stderr.print(f"fpeval: warning: dropped {stats.dropped_points} non-finite points (NaN / inf) in {stats.frames_with_dropped} frame(s)")
    fds.save(preds, output)
    if dump_raw is not None and results:
        raw = dict(results[0].raw)
        raw["frame_id"] = np.array(str(preds.frame_id[0]))
        with atomic_output(dump_raw) as handle:
            np.savez(handle, **raw)
    rate = stats.frames / stats.seconds if stats.seconds > 0 else float("nan")
    parts = ", ".join(f"{k} {v:.2f}s" for k, v in stats.times.items())
    out.info(f"{stats.frames} frames, {stats.boxes} boxes -> {output} ({rate:.2f} frames/s; {parts})")


@app.command()
def merge(
    parts: list[Path] = typer.Argument(..., help="Prediction (or GT) .npz files, in frame order."),
    output: Path = typer.Option(..., "--output", "-o", help="Merged .npz to write."),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Join inference shards (or any fpeval files of one kind) frame-wise into one .npz.

    Example: fpeval merge part1.npz part2.npz -o all.npz
    """
    from fpeval import dataset as fds

    out = Output(quiet=quiet)
    loaded = [fds.load(p) for p in parts]
    merged = fds.concatenate(loaded, [str(p) for p in parts])
    fds.save(merged, output)
    out.info(f"{len(parts)} files, {merged.num_frames} frames, {merged.num_boxes} boxes -> {output}")
