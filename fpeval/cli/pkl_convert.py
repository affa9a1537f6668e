"""``fpeval convert det3d`` / ``openpcdet`` / ``mmdet3d`` (framework prediction pickles) and
``fpeval convert infos`` (Det3D / mmdetection3d info pickles), no torch."""

from __future__ import annotations

from pathlib import Path

import typer

from fpeval import dataset
from fpeval.cli.app import convert_app
from fpeval.cli.common import Output

_CLASSES_HELP = ("The model's class order, comma-separated (what the labels index). "
                 "Default: the shipped FastPillars config of the GT's dataset.")


def _convert(framework: str, src: Path, gt: Path, output: Path, classes: str | None, json_out: bool, quiet: bool,
             **mmdet3d: object) -> None:
    from fpeval.converters import prediction_pickles
    from fpeval.converters.framework_infos import load_split

    out = Output(json_out, quiet)
    if Path(gt).suffix.lower() in (".pkl", ".pickle"):
        gt_ds = load_split(gt)  # an info pickle
    else:
        from fpeval.api import read

        gt_ds = read(gt, kind="gt")  # any ground truth score / view read: .npz, Waymo .bin, .tfrecord, v2 folder
    names = [c.strip() for c in classes.split(",") if c.strip()] if classes else None
    preds = prediction_pickles.read(src, gt_ds, names, str(gt), framework=framework, **mmdet3d)
    dataset.save(preds, output)
    summary = {"output": str(output), "framework": framework, "dataset": preds.meta.dataset,
               "box_frame": preds.meta.box_frame, "frames": preds.num_frames, "gt_frames": gt_ds.num_frames,
               "boxes": preds.num_boxes, "notes": list(preds.meta.extra.get("notes", []))}
    for note in summary["notes"]:
        out.info(f"note: {note}", verbatim=True)
    out.summary(f"{src} -> {output}", summary)


_CONVENTION_HELP = ("Box convention of a 0.x-layout file: 0.x (mmdetection3d < 1.0.0rc0, the default) or 1.x "
                    "(v1.0.0rc* files: same layout, the new LiDAR convention).")


@convert_app.command("mmdet3d")
def convert_mmdet3d(
    src: Path = typer.Argument(..., help="results.pkl of mmdetection3d tools/test.py --out (0.x or 1.x)."),
    gt: Path = typer.Option(..., "--gt", help="The split's ground truth: .npz (nuScenes or Waymo) or an info pickle."),
    output: Path = typer.Option(..., "--output", "-o", help="Predictions .npz to write."),
    classes: str | None = typer.Option(None, "--classes", metavar="NAMES",
                                       help="The model's class order, comma-separated. Default: mmdetection3d's dataset classes."),
    infos: Path | None = typer.Option(None, "--infos", help="The info pickle the test ran on (resolves sample_idx and the 0.x order)."),
    box_convention: str | None = typer.Option(None, "--box-convention", metavar="0.x|1.x", help=_CONVENTION_HELP),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No table on stderr."),
) -> None:
    """Convert an mmdetection3d results.pkl (LiDAR boxes, read without torch) into fpeval predictions.

    Example: fpeval convert mmdet3d results.pkl --gt val_gt.npz -o val_pred.npz
    """
    if box_convention is not None and box_convention not in ("0.x", "1.x"):
        raise typer.BadParameter("expected 0.x or 1.x", param_hint="'--box-convention'")
    _convert("mmdet3d", src, gt, output, classes, json_out, quiet, infos=infos, box_convention=box_convention)


@convert_app.command("infos")
def convert_infos(
    src: Path = typer.Argument(..., help="Det3D infos_*.pkl or mmdetection3d nuscenes_infos_*.pkl (v1 or v2)."),
    output: Path = typer.Option(..., "--output", "-o", help="Ground truth .npz to write."),
    box_convention: str | None = typer.Option(None, "--box-convention", metavar="0.x|1.x",
                                              help="Convention of mmdetection3d v1 gt_boxes: 0.x (default) or 1.x (v1.0.0rc*)."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No table on stderr."),
) -> None:
    """Convert a nuScenes info pickle into the ground truth / inference dataset it describes.

    Example: fpeval convert infos infos_val_10sweeps_withvelo_filter_True.pkl -o val_gt.npz
    """
    from fpeval.converters.framework_infos import read_infos

    if box_convention is not None and box_convention not in ("0.x", "1.x"):
        raise typer.BadParameter("expected 0.x or 1.x", param_hint="'--box-convention'")
    out = Output(json_out, quiet)
    read = read_infos(str(src), box_convention=box_convention)
    dataset.save(read.dataset, output)
    ds = read.dataset
    for note in read.notes:
        out.info(f"note: {note}", verbatim=True)
    out.summary(f"{src} -> {output}", {"output": str(output), "layout": ds.meta.extra.get("infos_layout"),
                                       "dataset": ds.meta.dataset, "frames": ds.num_frames, "boxes": ds.num_boxes,
                                       "sweeps": int(ds.sweep_offsets[-1]), "missing": list(ds.meta.extra.get("missing", [])),
                                       "notes": list(read.notes)})


@convert_app.command("det3d")
def convert_det3d(
    src: Path = typer.Argument(..., help="prediction.pkl of Det3D / FastPillars tools/dist_test.py."),
    gt: Path = typer.Option(..., "--gt", help="The split's ground truth: fpeval .npz (nuScenes or Waymo), or a Waymo Objects .bin, .tfrecord segment(s) or v2 folder."),
    output: Path = typer.Option(..., "--output", "-o", help="Predictions .npz to write."),
    classes: str | None = typer.Option(None, "--classes", metavar="NAMES", help=_CLASSES_HELP),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No table on stderr."),
) -> None:
    """Convert a Det3D prediction.pkl (torch tensors, read without torch) into fpeval predictions.

    Example: fpeval convert det3d prediction.pkl --gt val_gt.npz -o val_pred.npz
    """
    _convert("det3d", src, gt, output, classes, json_out, quiet)


@convert_app.command("openpcdet")
def convert_openpcdet(
    src: Path = typer.Argument(..., help="result.pkl of OpenPCDet tools/test.py."),
    gt: Path = typer.Option(..., "--gt", help="The split's ground truth: fpeval .npz (Waymo or nuScenes), or a Waymo Objects .bin, .tfrecord segment(s) or v2 folder."),
    output: Path = typer.Option(..., "--output", "-o", help="Predictions .npz to write."),
    classes: str | None = typer.Option(None, "--classes", metavar="NAMES",
                                       help="The config's CLASS_NAMES, comma-separated (only for frames without 'name')."),
    json_out: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No table on stderr."),
) -> None:
    """Convert an OpenPCDet result.pkl into fpeval predictions (GT frame and classes).

    Example: fpeval convert openpcdet result.pkl --gt waymo_val_gt.npz -o val_pred.npz
    """
    _convert("openpcdet", src, gt, output, classes, json_out, quiet)
