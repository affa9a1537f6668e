"""``fpeval demo`` step: the official nuScenes tracker and the tracking metric.

Tracks the detections the conversion step left in the demo folder (``nuscenes_pred.npz``, what
``fpeval infer --dataset`` writes too), writes the devkit's tracking results JSON and scores it
against ``nuscenes_gt.npz`` (instance tokens as GT track ids); run alone, it runs that step first.
"""

from __future__ import annotations

from pathlib import Path

from fpeval import dataset
from fpeval.demo.section import DemoSection, command_line

SHOWN = ("amota", "amotp", "recall", "mota", "motp", "ids", "frag")


def step_tracking(workdir: Path) -> DemoSection:
    from fpeval import api
    from fpeval.converters import nuscenes_tracking_results as ntr
    from fpeval.demo.nuscenes_convert import step_nuscenes_convert

    gt_path, pred_path = workdir / "nuscenes_gt.npz", workdir / "nuscenes_pred.npz"
    tracks_path, json_path = workdir / "nuscenes_tracks.npz", workdir / "nuscenes_tracking_results.json"
    if not (gt_path.exists() and pred_path.exists()):
        step_nuscenes_convert(workdir)
    gt = dataset.load(gt_path)
    notes: list[str] = []
    tracks = api.track(pred_path, gt=gt, output=tracks_path, notes=notes)
    ntr.write_tracking_results(ntr.tracking_document(tracks, gt, name=str(tracks_path)), json_path)
    result = api.score(json_path, gt_path)
    lm = result.metrics["label_metrics"]
    def fmt(m: str, v: float) -> str:
        return "nan" if v != v else f"{v:.0f}" if m in ("ids", "frag") else f"{v:.3f}"

    rows = [[name, *(fmt(m, lm[m][name]) for m in SHOWN)] for name in result.raw.cfg.class_names]
    return DemoSection(
        name="tracking",
        title="nuScenes tracking: the official tracker, AMOTA / AMOTP (devkit 1.2.0 rules)",
        columns=["class", *(m.upper() for m in SHOWN)],
        rows=rows,
        notes=[f"AMOTA {result.metrics['amota']:.4f}  AMOTP {result.metrics['amotp']:.4f}  "
               f"MOTA {result.metrics['mota']:.4f}  IDS {result.metrics['ids']:.0f}",
               f"{tracks.num_boxes} tracked boxes of {dataset.load(pred_path).num_boxes} detections "
               "(boxes of non-tracking classes are not tracked)",
               *notes],
        files={"gt": str(gt_path), "pred": str(pred_path), "tracks": str(tracks_path), "tracking_results": str(json_path)},
        metrics={"amota": result.metrics["amota"], "amotp": result.metrics["amotp"]},
        commands=[command_line("track", pred_path, "--gt", gt_path, "-o", tracks_path),
                  command_line("export", "nuscenes-tracking", tracks_path, "--gt", gt_path, "-o", json_path),
                  command_line("score", json_path, gt_path)],
    )
