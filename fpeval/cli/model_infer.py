"""``fpeval infer --numpy``: the NumPy FastPillars over point files or a converted split; ``fpeval merge``."""

from __future__ import annotations

import sys
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np
import typer

from fpeval.cli.app import app
from fpeval.cli.common import Output, stderr
from fpeval.errors import InputError


class Engine(str, Enum):
    local = "local"
    dask = "dask"


@app.command()
def infer(
    weights: Path = typer.Option(..., "--weights", help="Official Det3D checkpoint (.pth, zip or legacy, train or deploy form), an exported model.npz, or (--backend onnxruntime) a .onnx from export-onnx."),
    output: Path = typer.Option(..., "--output", "-o", help="Predictions .npz to write."),
    backend: str | None = typer.Option(None, "--backend", metavar="NAME", help="Model backend: numpy (the default: the NumPy + numba reference forward) or onnxruntime (the dense part in onnxruntime; --weights may then be a .onnx from export-onnx)."),
    numpy_backend: bool = typer.Option(False, "--numpy", help="Alias of --backend numpy."),
    conv_algo: str | None = typer.Option(None, "--conv-algo", metavar="auto|im2col|winograd", help="numpy backend: 3x3 conv algorithm (default auto: Winograd F(4x4) or F(2x2) for stride-1 layers where measured faster, tiled im2col for the rest)."),
    config: str | None = typer.Option(None, "--config", metavar="NAME|PATH", help="Model YAML or shipped config name (default: the model.npz's own config, else nuscenes_fastpillars_6631)."),
    points: list[Path] | None = typer.Option(None, "--points", help="Point file (.bin nuScenes float32 x 5, .npy N x C, or a Det3D Waymo lidar/seq_i_frame_j.pkl) or folder of them; one frame each. Repeatable."),
    dataset_path: Path | None = typer.Option(None, "--dataset", help="Converted ground truth .npz, or a Det3D / mmdetection3d nuScenes info pickle: run its frames as the official loader does."),
    dataroot: Path | None = typer.Option(None, "--dataroot", help="Folder the dataset's lidar_path / sweep_path are relative to (Waymo from .tfrecord: the segments folder; points are decoded from it)."),
    point_columns: str | None = typer.Option(None, "--point-columns", metavar="SPEC", help="--points: what each column of the files is, e.g. x,y,z,intensity,time (a .bin whose 5th column is the time lag) or x,y,z,tanh(intensity),elongation,nlz (OpenPCDet's Waymo .npy); names x y z intensity elongation time ring nlz _ (ignored), tanh(NAME). Default: the official loaders' rules."),
    nsweeps: int = typer.Option(10, "--nsweeps", min=1, help="nuScenes: key frame + previous sweeps per input (official: 10)."),
    limit: int | None = typer.Option(None, "--limit", min=0, help="Only the first N frames."),
    shard: str | None = typer.Option(None, "--shard", metavar="K/N", help="K/N: run the K-th of N contiguous blocks of frames (1-based), merge with 'fpeval merge'."),
    engine: Engine = typer.Option(Engine.local, "--engine", help="local: this process. dask: chunks of frames on Dask distributed (a LocalCluster, or --scheduler), resumable (docs/distributed.md)."),
    scheduler: str | None = typer.Option(None, "--scheduler", metavar="ADDR", help="--engine dask: a running scheduler (tcp://HOST:8786) instead of a LocalCluster."),
    workers: int | None = typer.Option(None, "--workers", min=1, help="--engine dask without --scheduler: worker processes (default: one per core), BLAS threads = cores / N each."),
    chunk_frames: int | None = typer.Option(None, "--chunk-frames", min=1, metavar="K", help="Frames per task (default 8); a work directory is cut for one value."),
    workdir: Path | None = typer.Option(None, "--workdir", help="Where finished chunks are kept (default: OUTPUT.work, removed after the run); --engine local with it runs in chunks too."),
    resume: bool = typer.Option(False, "--resume", help="Take up the work directory: run only the chunks it lacks (refused if it holds another run)."),
    dump_raw: Path | None = typer.Option(None, "--dump-raw", help="Also write the first frame's raw tensors (canvas, x_conv4, x_conv5, neck, task heads, C x H x W) and final det3d boxes."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress or summary on stderr."),
) -> None:
    """Run FastPillars with NumPy on point clouds; write predictions as an fpeval .npz.

    Examples:
      fpeval infer --numpy --weights model.npz --points scan.bin -o preds.npz
      fpeval infer --numpy --weights latest.pth --dataset nusc_val.npz \\
        --dataroot /data/nuscenes -o preds.npz
      fpeval infer --numpy --weights waymo.npz --dataset waymo_gt.npz \\
        --dataroot /data/waymo/validation -o preds.npz
      fpeval infer --numpy --weights latest.pth --dataset nusc_val.npz \\
        --dataroot /data/nuscenes --engine dask --workers 2 -o preds.npz
    """
    from fpeval import api
    from fpeval import dataset as fds
    from fpeval.atomic import atomic_output
    from fpeval.model import backends
    from fpeval.model.infer import parse_shard, select_frames
    from fpeval.model.inputs import list_point_files

    out = Output(json_out, quiet)
    # Usage errors (exit 2, with the usage line): what was asked cannot be run whatever the files hold.
    if numpy_backend and backend not in (None, "numpy"):
        raise typer.BadParameter(f"'{backend}' conflicts with --numpy (an alias of --backend numpy)", param_hint="'--backend'")
    try:
        backend_factory = backends.get_backend(backend or backends.DEFAULT_BACKEND)
    except backends.UnknownBackendError as exc:
        raise typer.BadParameter(str(exc), param_hint="'--backend'") from None
    try:
        backend_options = backends.backend_options(backend or backends.DEFAULT_BACKEND, conv_algo)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="'--conv-algo'") from None
    if (points is None) == (dataset_path is None):
        raise typer.BadParameter("give exactly one of --points FILE... or --dataset GT.npz --dataroot DIR", param_hint="'--points' / '--dataset'")
    if dataset_path is not None and dataroot is None:
        raise typer.BadParameter("--dataset needs --dataroot (the folder its lidar paths are relative to)", param_hint="'--dataroot'")
    if point_columns is not None:
        from fpeval.model.point_columns import parse_point_columns

        if points is None:
            raise typer.BadParameter("describes --points files; a --dataset split is read as its loader does", param_hint="'--point-columns'")
        try:
            point_columns = str(parse_point_columns(point_columns))
        except InputError as exc:
            raise typer.BadParameter(exc.problem, param_hint="'--point-columns'") from None
    try:
        shard_kn = parse_shard(shard) if shard is not None else None
    except InputError as exc:
        raise typer.BadParameter(exc.problem, param_hint="'--shard'") from None
    chunked = engine is Engine.dask or workdir is not None or resume
    if engine is Engine.local and (scheduler is not None or workers is not None):
        raise typer.BadParameter("--scheduler / --workers need --engine dask", param_hint="'--engine'")
    if scheduler is not None and workers is not None:
        raise typer.BadParameter("--workers sizes the LocalCluster; a --scheduler cluster has its own workers", param_hint="'--workers'")
    if chunked and dump_raw is not None:
        raise typer.BadParameter("--dump-raw runs in one process: use --engine local without --workdir", param_hint="'--dump-raw'")
    if not weights.exists():
        raise InputError(str(weights), "no such weights file", field="--weights")

    from fpeval.cli.warmup import compile_notice

    compile_notice(["model", *_split_kernel_groups(dataset_path)], quiet)
    net = backend_factory(weights, config, **backend_options)
    source = f"fpeval infer --backend {net.name} --weights {weights.name} (model {net.cfg.name})"
    run_options = dict(weights=weights, points=list(points) if points is not None else None, dataset_gt=dataset_path,
                       dataroot=dataroot, config=config, backend=net.name, conv_algo=conv_algo, nsweeps=nsweeps, limit=limit,
                       shard=shard_kn, source=source, model=net, point_columns=point_columns)
    if chunked:
        from fpeval.cli.engine_progress import run_chunked

        run_chunked(out, output, workdir, dict(run_options, engine=engine.value, scheduler=scheduler, workers=workers,
                                               chunk_frames=chunk_frames, resume=resume))
        return
    if points is not None:
        total = len(select_frames(len(list_point_files(list(points))), limit, shard_kn))
    else:
        from fpeval.converters.framework_infos import load_split

        gt = load_split(dataset_path)  # an fpeval .npz or an info pickle (Det3D / mmdetection3d infos)
        total = len(select_frames(gt.num_frames, limit, shard_kn))
        run_options.update(dataset_gt=gt, dataset_name=str(dataset_path))
    done = [0]

    def counted(advance: Any) -> Any:
        def step(n: int = 1) -> None:
            done[0] += n
            advance(n)

        return step

    try:
        with out.progress("infer", total) as advance:
            run = api.infer_run(**run_options, on_frame=counted(advance), dump_raw=dump_raw is not None)
    except KeyboardInterrupt:
        sys.stderr.write(interrupted_plain(done[0], total, output) + "\n")
        sys.stderr.flush()
        raise SystemExit(130) from None
    preds, stats = run.preds, run.stats
    if stats.dropped_points:
        stderr.print(f"fpeval: warning: dropped {stats.dropped_points} non-finite points (NaN / inf) in {stats.frames_with_dropped} frame(s)")
    for line in stats.warnings():
        stderr.print(f"fpeval: warning: {line}", soft_wrap=True)
    fds.save(preds, output)
    if dump_raw is not None and run.raw:
        raw = dict(run.raw)
        raw["frame_id"] = np.array(str(preds.frame_id[0]))
        with atomic_output(dump_raw) as handle:
            np.savez(handle, **raw)
    rate = stats.frames / stats.seconds if stats.seconds > 0 else float("nan")
    parts = ", ".join(f"{k} {v:.2f}s" for k, v in stats.times.items())
    out.info(f"{stats.frames} frames, {stats.boxes} boxes -> {output} ({rate:.2f} frames/s; {parts})")
    if json_out:
        out.json({"output": str(output), "frames": stats.frames, "boxes": stats.boxes, "seconds": stats.seconds,
                  "frames_per_second": rate, "times": dict(stats.times), "dropped_points": stats.dropped_points,
                  "frames_with_dropped": stats.frames_with_dropped, "warnings": stats.warnings(),
                  "dump_raw": str(dump_raw) if dump_raw is not None and run.raw else None})


@app.command()
def merge(
    parts: list[Path] = typer.Argument(..., help="Prediction (or GT) .npz files, in frame order."),
    output: Path = typer.Option(..., "--output", "-o", help="Merged .npz to write."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No message on stderr."),
) -> None:
    """Join inference shards (or any fpeval files of one kind) frame-wise into one .npz.

    Example: fpeval merge part1.npz part2.npz -o all.npz
    """
    from fpeval import dataset as fds

    out = Output(json_out, quiet)
    loaded = [fds.load(p) for p in parts]
    merged = fds.concatenate(loaded, [str(p) for p in parts])
    fds.save(merged, output)
    out.info(f"{len(parts)} files, {merged.num_frames} frames, {merged.num_boxes} boxes -> {output}")
    if json_out:
        out.json({"output": str(output), "parts": [str(p) for p in parts], "frames": merged.num_frames,
                  "boxes": merged.num_boxes})


def interrupted_plain(done: int, total: int, output: Path) -> str:
    """The one line after Ctrl-C on a run in one process: what was lost and how not to lose it."""
    return (f"fpeval: interrupted after {done} of {total} frames: nothing written to {output} (a run without --workdir "
            "keeps no partial results); to keep finished frames, run with --workdir DIR, and add --resume to go on after a stop")


def _split_kernel_groups(path: Path | None) -> list[str]:
    """The kernel groups reading a converted split's inputs takes, as its protocol says (only the
    file's meta is read; the real load reports what is wrong with the file)."""
    if path is None or not path.is_file():
        return []
    from fpeval import protocols

    try:
        name = protocols.dataset_name_of(path)
        return [] if name is None else protocols.for_dataset(name).inference_kernel_groups()
    except Exception:
        return []
