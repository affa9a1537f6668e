"""A bird's-eye view of one frame, and a contact sheet of several.

Everything is drawn in the frame's ego (vehicle) frame, x forward to the right, y left up, equal
aspect: the LiDAR points coloured by height (grey, darker = higher), range rings around the ego,
the ground truth filled in the colour of its match (green TP, red FN, grey not evaluated; Waymo
LEVEL_2 boxes dashed: the protocol's :attr:`~fpeval.protocols.base.FrameMatch.levels`) and the predictions in shades of blue by score (solid TP, dashed FP, dotted
not evaluated; those under the cutoff are left out). Each box has a heading tick from its centre
to its front. The marks come from the protocol's own matching
(:meth:`~fpeval.protocols.ScoringProtocol.match_frames`), never from here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fpeval import dataset
from fpeval.dataset import Dataset
from fpeval.det3d_boxes import ego_to_box_frame
from fpeval.plots.canvas import PlotFile, new_figure, save
from fpeval.protocols.base import BoxStatus, FrameMatch

S = BoxStatus
GT_COLOURS = {S.TP.value: "#1a9641", S.FN.value: "#d7191c", S.IGNORED.value: "#8c8c8c", S.GT.value: "#1a9641"}
GT_FILL_ALPHA = 0.25
PRED_FILL_ALPHA = 0.18
PRED_STYLES = {S.TP.value: "-", S.FP.value: "--", S.IGNORED.value: ":", S.PRED.value: "-"}  # pred: no GT to match
SCORE_CMAP = "Blues"
TRAIL_COLOUR = "#6a3d9a"  # track ids and their trails
SCORE_CMAP_RANGE = (0.4, 1.0)  # the pale end of Blues vanishes on white
POINT_CMAP = "Greys"
MAX_POINTS = 200_000


@dataclass
class FrameScene:
    """What one BEV picture shows, in the ego frame.

    gt_boxes: (G, 7) float64 [x, y, z, l, w, h, yaw]; gt_status / gt_level / gt_names (G,);
    pred_boxes: (P, 7); pred_score / pred_status (P,); points: (N, 3) float64 x, y, z or None.
    """

    frame_id: str
    protocol: str
    cutoff: float
    rule: str
    gt_boxes: np.ndarray
    gt_status: np.ndarray
    gt_level: np.ndarray
    gt_names: np.ndarray
    pred_boxes: np.ndarray
    pred_score: np.ndarray
    pred_status: np.ndarray
    points: np.ndarray | None
    with_predictions: bool = True
    levels: tuple[str, ...] = ()
    pred_track: np.ndarray | None = None
    pred_trails: list[np.ndarray] | None = None
    with_gt: bool = True
    missing: tuple[str, ...] = ()  # what the picture lacks, said in its caption

    @property
    def counts(self) -> dict[str, int]:
        return {"tp": int((self.pred_status == S.TP).sum()), "fp": int((self.pred_status == S.FP).sum()),
                "fn": int((self.gt_status == S.FN).sum())}


def _to_ego(ds: Dataset, rows: np.ndarray, to_box: np.ndarray) -> np.ndarray:
    """(K, 7) boxes of ``rows`` moved from the dataset's box frame to the ego frame."""
    inv = np.linalg.inv(to_box)
    rot, trans = inv[:3, :3], inv[:3, 3]
    center = ds.center[rows] @ rot.T + trans
    yaw = ds.yaw[rows] + np.arctan2(rot[1, 0], rot[0, 0])
    return np.column_stack([center, ds.size[rows], yaw])


TRAIL_FRAMES = 5  # earlier samples of the scene a track's trail goes back


def _trails(gt: Dataset, pred: Dataset, match: FrameMatch, to_box: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]] | None:
    """Track ids of the frame's predictions and their trails: per box the (K, 2) ego-frame centres
    of the same track in up to :data:`TRAIL_FRAMES` earlier samples of the scene, oldest first,
    ending at the box. None when the predictions carry no track ids or the scenes are unknown."""
    tid = pred.boxes["track_id"]
    if not len(match.pred_rows) or (tid[match.pred_rows] == "").any():
        return None
    column = dataset.spec(gt.meta.dataset).sequence_column or dataset.spec(pred.meta.dataset).sequence_column
    if column is None:
        return None
    frames = gt if column in gt.frames else pred
    if column not in frames.frames:
        return None
    index = frames.frame_index()
    if match.frame_id not in index:
        return None
    here = index[match.frame_id]
    sequence = frames.frames[column][here]
    ts = frames.frames["timestamp_us"]
    earlier = np.flatnonzero((frames.frames[column] == sequence) & (ts < ts[here]))
    earlier = earlier[np.argsort(ts[earlier], kind="stable")][-TRAIL_FRAMES:]
    pred_index = pred.frame_index()
    ids = tid[match.pred_rows]

    def to_world(row: int) -> np.ndarray:
        """(4, 4) from frame ``row``'s box frame to the world: an ego-frame box (Waymo) of an
        earlier frame stands where that frame's vehicle stood."""
        return pred.frames["ego_pose"][row] @ np.linalg.inv(ego_to_box_frame(pred, row))

    past: dict[str, list[np.ndarray]] = {str(t): [] for t in ids.tolist()}
    for f in earlier.tolist():
        row = pred_index.get(str(frames.frame_id[f]))
        if row is None:
            continue
        sl = pred.frame_boxes(row)
        m = to_world(row)
        for t, c in zip(tid[sl].tolist(), (pred.center[sl] @ m[:3, :3].T + m[:3, 3]).tolist(), strict=True):
            if t in past:
                past[t].append(np.asarray(c))
    world_to_ego = np.linalg.inv(pred.frames["ego_pose"][pred_index[match.frame_id]])
    box_to_ego = np.linalg.inv(to_box)  # as the frame's boxes are drawn: each trail ends at its box
    trails = []
    for t, r in zip(ids.tolist(), match.pred_rows.tolist(), strict=True):
        pts = np.array(past[t]).reshape(-1, 3) @ world_to_ego[:3, :3].T + world_to_ego[:3, 3]
        end = pred.center[r] @ box_to_ego[:3, :3].T + box_to_ego[:3, 3]
        trails.append(np.vstack([pts, end])[:, :2])
    return ids, trails


def frame_scene(gt: Dataset, pred: Dataset | None, match: FrameMatch, protocol: str,
                points: np.ndarray | None = None, missing: tuple[str, ...] | list[str] = (),
                with_gt: bool = True) -> FrameScene:
    """The scene of ``match``'s frame. ``points``: (N, >=3) in the ego frame, or None;
    ``missing``: what is not drawn and why (the caption says it); ``with_gt``: False for
    predictions drawn alone (no matching)."""
    index = gt.frame_index()
    if match.frame_id in index:
        to_box = ego_to_box_frame(gt, index[match.frame_id])
    elif pred is not None:
        to_box = ego_to_box_frame(pred, pred.frame_index()[match.frame_id])
    else:
        to_box = np.eye(4)
    names = np.array(gt.meta.class_names)[gt.label[match.gt_rows]] if len(match.gt_rows) else np.zeros(0, "<U1")
    if pred is not None and len(match.pred_rows):
        pred_boxes, pred_score = _to_ego(pred, match.pred_rows, to_box), pred.score[match.pred_rows]
    else:
        pred_boxes, pred_score = np.zeros((0, 7)), np.zeros(0)
    pts = None
    if points is not None:
        pts = np.asarray(points, dtype=np.float64)[:, :3]
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) > MAX_POINTS:  # a picture shows no more; a fixed seed keeps pictures stable
            pts = pts[np.random.default_rng(0).choice(len(pts), MAX_POINTS, replace=False)]
    tracks = _trails(gt, pred, match, to_box) if pred is not None else None
    return FrameScene(frame_id=match.frame_id, protocol=protocol, cutoff=match.cutoff, rule=match.rule,
                      gt_boxes=_to_ego(gt, match.gt_rows, to_box), gt_status=match.gt_status,
                      gt_level=match.gt_level, gt_names=names, pred_boxes=pred_boxes, pred_score=pred_score,
                      pred_status=match.pred_status, points=pts, with_predictions=pred is not None,
                      levels=tuple(match.levels), pred_track=None if tracks is None else tracks[0],
                      pred_trails=None if tracks is None else tracks[1], with_gt=with_gt, missing=tuple(missing))


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(K, 4, 2) BEV corners of (K, 7) boxes, counter-clockwise from front-left."""
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    half_l, half_w = boxes[:, 3] / 2, boxes[:, 4] / 2
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64)
    dx = local[None, :, 0] * half_l[:, None]
    dy = local[None, :, 1] * half_w[:, None]
    x = boxes[:, None, 0] + dx * c[:, None] - dy * s[:, None]
    y = boxes[:, None, 1] + dx * s[:, None] + dy * c[:, None]
    return np.stack([x, y], axis=-1)


def auto_extent(scene: FrameScene) -> float:
    """Half-width of the view in metres: the boxes and most points, rounded up to 10 m, 20..100."""
    reach = [0.0]
    for b in (scene.gt_boxes, scene.pred_boxes[scene.pred_status != S.BELOW]):
        if len(b):
            reach.append(float(np.max(np.abs(b[:, :2]) + np.hypot(b[:, 3], b[:, 4])[:, None] / 2)))
    if scene.points is not None and len(scene.points):
        reach.append(float(np.percentile(np.abs(scene.points[:, :2]).max(axis=1), 99)))
    return float(min(100.0, max(20.0, 10.0 * np.ceil(max(reach) / 10.0 + 0.05))))


def score_colour(score: np.ndarray) -> np.ndarray:
    """(K, 4) RGBA of prediction scores (clipped to [0, 1]) on the score colour map."""
    from matplotlib import colormaps

    lo, hi = SCORE_CMAP_RANGE
    return colormaps[SCORE_CMAP](lo + (hi - lo) * np.clip(np.nan_to_num(score, nan=0.0), 0.0, 1.0))


def draw_scene(ax: Any, scene: FrameScene, extent: float | None = None, compact: bool = False) -> float:
    """Draw ``scene`` on ``ax``; returns the half-width used (metres)."""
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.patches import Circle, Polygon

    extent = auto_extent(scene) if extent is None else float(extent)
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal", adjustable="box")
    ax.set_facecolor("white")
    if scene.points is not None and len(scene.points):
        z = scene.points[:, 2]
        lo, hi = np.percentile(z, [2, 98]) if len(z) > 10 else (z.min(), z.max() + 1e-6)
        ax.scatter(scene.points[:, 0], scene.points[:, 1], c=np.clip(z, lo, hi), cmap=POINT_CMAP, vmin=lo - 0.6 * (hi - lo),
                   vmax=hi, s=float(np.clip(3e4 / len(z), 0.3, 3.0)) * (0.4 if compact else 1.0), marker=".", linewidths=0, rasterized=True, zorder=1)
    step = 10.0 if extent <= 50 else 20.0
    for r in np.arange(step, extent * 1.42, step):
        ax.add_patch(Circle((0, 0), r, fill=False, lw=0.6, color="#9e9e9e", ls=(0, (4, 4)), zorder=2))
        if r < extent * 0.98 and not compact:
            ax.text(r * 0.7071, r * 0.7071, f"{r:g} m", fontsize=7, color="#757575", ha="left", va="bottom", zorder=2)
    e = extent / 40.0  # the ego marker keeps its size on the page whatever the extent
    ax.add_patch(Polygon([[1.6 * e, 0.0], [-0.8 * e, 0.9 * e], [-0.8 * e, -0.9 * e]], closed=True, color="black", zorder=6))
    lw = 0.7 if compact else 1.2  # GT outlines are drawn wider, so a matched pair shows both rims

    gt_corners = box_corners(scene.gt_boxes)
    for status in (S.IGNORED.value, S.GT.value, S.FN.value, S.TP.value):
        sel = scene.gt_status == status
        if not sel.any():
            continue
        colour = GT_COLOURS[status]
        dashed = (scene.gt_level[sel] >= 2) & bool(scene.levels)
        for style, part in (("-", ~dashed), ("--", dashed)):
            if not part.any():
                continue
            polys = gt_corners[sel][part]
            ax.add_collection(PolyCollection(polys, facecolors=colour, alpha=GT_FILL_ALPHA, edgecolors="none", zorder=3))
            ax.add_collection(PolyCollection(polys, facecolors="none", edgecolors=colour, linewidths=lw * 2.6,
                                             linestyles=style, zorder=4))
        ax.add_collection(LineCollection(_heading_ticks(scene.gt_boxes[sel]), colors=colour, linewidths=lw, zorder=4))

    shown = scene.pred_status != S.BELOW
    if shown.any():
        boxes, status = scene.pred_boxes[shown], scene.pred_status[shown]
        colours = score_colour(scene.pred_score[shown])
        corners = box_corners(boxes)
        fill = colours.copy()
        fill[:, 3] = PRED_FILL_ALPHA
        ax.add_collection(PolyCollection(corners, facecolors=fill, edgecolors="none", zorder=5))
        for st, style in PRED_STYLES.items():
            sel = status == st
            if sel.any():
                ax.add_collection(PolyCollection(corners[sel], facecolors="none", edgecolors=colours[sel], linewidths=lw,
                                                 linestyles=style, zorder=5))
        ax.add_collection(LineCollection(_heading_ticks(boxes), colors=colours, linewidths=lw, zorder=5))
        if scene.pred_track is not None and scene.pred_trails is not None:
            trails = [t for t, keep in zip(scene.pred_trails, shown, strict=True) if keep]
            ax.add_collection(LineCollection([t for t in trails if len(t) > 1], colors=TRAIL_COLOUR, linewidths=lw,
                                             gid="trails", zorder=5))
            for (x, y), t in zip(boxes[:, :2].tolist(), scene.pred_track[shown].tolist(), strict=True):
                if abs(x) < extent and abs(y) < extent:
                    ax.text(x, y, t, fontsize=5 if compact else 6.5, color=TRAIL_COLOUR, ha="center", va="center",
                            zorder=7, gid=f"track:{t}")
    ax.tick_params(labelsize=7 if compact else 9)
    return extent


def _heading_ticks(boxes: np.ndarray) -> np.ndarray:
    """(K, 2, 2) segments from each box centre to the middle of its front edge."""
    front = boxes[:, :2] + (boxes[:, 3:4] / 2) * np.column_stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])])
    return np.stack([boxes[:, :2], front], axis=1)


def _legend_handles(scenes: list[FrameScene]) -> list[Any]:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    statuses = set().union(*(set(s.gt_status.tolist()) for s in scenes))
    handles = []
    labels = {S.TP.value: "GT matched (TP)", S.FN.value: "GT missed (FN)", S.IGNORED.value: "GT not evaluated", S.GT.value: "GT"}
    for st in labels:
        if st in statuses:
            handles.append(Patch(facecolor=GT_COLOURS[st], alpha=0.5, edgecolor=GT_COLOURS[st], label=labels[st]))
    leveled = [s for s in scenes if len(s.levels) > 1 and (s.gt_level >= 2).any()]
    if leveled:
        handles.append(Line2D([], [], color="#555555", ls="--", lw=1.5, label=f"GT {leveled[0].levels[1]} (dashed)"))
    if any(s.with_predictions and not s.with_gt for s in scenes):
        blue = score_colour(np.array([0.8]))[0]
        handles.append(Line2D([], [], color=blue, ls="-", lw=1.5, label="prediction (no GT to match)"))
    if any(s.with_predictions and s.with_gt for s in scenes):
        blue = score_colour(np.array([0.8]))[0]
        handles.append(Line2D([], [], color=blue, ls="-", lw=1.5, label="prediction TP"))
        handles.append(Line2D([], [], color=blue, ls="--", lw=1.5, label="prediction FP"))
        if any((s.pred_status == S.IGNORED).any() for s in scenes):
            handles.append(Line2D([], [], color=blue, ls=":", lw=1.5, label="prediction not evaluated"))
    return handles


def _summary_lines(scene: FrameScene) -> list[str]:
    c = scene.counts
    lines = [f"frame {scene.frame_id}"]
    if scene.with_predictions and not scene.with_gt:
        shown = int((scene.pred_status != S.BELOW).sum())
        lines += [f"score >= {scene.cutoff:g}: {shown} predictions", f"({len(scene.pred_status) - shown} below hidden)"]
    elif scene.with_predictions:
        hidden = int((scene.pred_status == S.BELOW).sum())
        lines += [f"score >= {scene.cutoff:g} ({hidden} below hidden)", f"TP {c['tp']}   FP {c['fp']}   FN {c['fn']}"]
        if scene.levels:
            fn1 = int(((scene.gt_status == S.FN) & (scene.gt_level <= 1)).sum())
            lines.append(f"(FN at {scene.levels[0]}: {fn1})")
    else:
        lines.append(f"{len(scene.gt_boxes)} GT boxes (no predictions)")
    n_pts = 0 if scene.points is None else len(scene.points)
    lines.append(f"{n_pts} points shown" if scene.points is not None else "no points given")
    return lines + [f"missing: {m}" for m in scene.missing]


def _wrap(text: str, width: int) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width, break_on_hyphens=False))


def render_frame(scene: FrameScene, path: str | Path, extent: float | None = None) -> PlotFile:
    """One frame as a PNG (1200 x 900 px): the view on the left, legend and score scale right."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import LinearSegmentedColormap, Normalize

    fig = new_figure(12.0, 9.0)
    ax = fig.add_axes((0.06, 0.07, 0.66, 0.86))
    draw_scene(ax, scene, extent)
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    ax.set_title(f"{scene.protocol}: bird's-eye view in the ego frame", fontsize=12)
    side = fig.add_axes((0.75, 0.30, 0.24, 0.63))
    side.axis("off")
    lines = _summary_lines(scene)
    lines = [_wrap(line, 30) for line in lines]
    side.text(0.0, 1.0, "\n".join(lines), va="top", ha="left", fontsize=9.5, family="monospace",
              transform=side.transAxes)
    n_lines = sum(line.count("\n") + 1 for line in lines)  # a longer caption pushes the legend down
    side.legend(handles=_legend_handles([scene]), loc="upper left", bbox_to_anchor=(0.0, min(0.6, 0.97 - 0.03 * n_lines)),
                fontsize=9, frameon=False)
    if scene.with_predictions and scene.with_gt:
        side.text(0.0, 0.0, _wrap("matching: " + scene.rule, 40), va="bottom", ha="left", fontsize=8, color="#444444",
                  transform=side.transAxes)
        cax = fig.add_axes((0.76, 0.2, 0.2, 0.022))
        lo, hi = SCORE_CMAP_RANGE
        cmap = LinearSegmentedColormap.from_list("score", colormaps[SCORE_CMAP](np.linspace(lo, hi, 64)))
        bar = fig.colorbar(ScalarMappable(Normalize(0, 1), cmap), cax=cax, orientation="horizontal")
        bar.set_label("prediction score", fontsize=9)
        bar.ax.tick_params(labelsize=8)
    if scene.points is not None:
        fig.text(0.76, 0.12, "points: grey by height\n(darker = higher)", fontsize=8, color="#444444")
    return save(fig, path, f"frame {scene.frame_id}", map_axes=ax)


def render_sheet(scenes: list[FrameScene], path: str | Path, title: str) -> PlotFile:
    """Several frames on one PNG (3 a row), each titled with its id and counts; one legend."""
    n = len(scenes)
    cols = min(3, max(1, n))
    rows = (n + cols - 1) // cols
    cell = 4.6
    fig = new_figure(cell * cols, cell * rows + 1.3)
    top = 1 - 0.55 / (cell * rows + 1.3)
    bottom = 0.75 / (cell * rows + 1.3)
    extent = max(auto_extent(s) for s in scenes)  # one scale for every cell: frames compare at a glance
    for i, scene in enumerate(scenes):
        r, c = divmod(i, cols)
        h = (top - bottom) / rows
        ax = fig.add_axes((c / cols + 0.06 / cols, bottom + (rows - 1 - r) * h + 0.07 * h, 0.88 / cols, 0.8 * h))
        draw_scene(ax, scene, extent, compact=True)
        k = scene.counts
        fid = scene.frame_id if len(scene.frame_id) <= 40 else scene.frame_id[:18] + "..." + scene.frame_id[-18:]
        ax.set_title(f"{fid}\nTP {k['tp']}  FP {k['fp']}  FN {k['fn']}", fontsize=9)
    fig.suptitle(title, fontsize=12, y=1 - 0.12 / (cell * rows + 1.3), va="top")
    fig.legend(handles=_legend_handles(scenes), loc="lower center", ncol=4, fontsize=9, frameon=False)
    return save(fig, path, title)
