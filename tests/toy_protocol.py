"""A toy protocol: the contract test's worked example (docs/architecture.md "Add a protocol").

Everything specific to the "toy" dataset is here and nowhere else in fpeval: its file format
(a text file starting ``TOYBOXES``), its ``meta.dataset`` name and one extra box column, its
classes, its metric (greedy centre-distance matching -> precision / recall / F1 per class), the
report table, the per-frame marks for the BEV view, one curve picture and an official export.
``tests/test_protocol_contract.py`` registers it (``fpeval.protocols.register``) and runs every
verb and the Python API through it.

The file format, one record per line::

    TOYBOXES 1 gt|pred
    frame <frame_id> <timestamp_us>
    box <class> <x> <y> <z> <length> <width> <height> <yaw> [<score>] [flag]
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fpeval import dataset
from fpeval.atomic import atomic_output
from fpeval.dataset import Column, Dataset, DatasetSpec
from fpeval.errors import InputError
from fpeval.protocols.base import (
    BoxStatus,
    FileKind,
    FrameMatch,
    OptionSpec,
    ReportTable,
    ScoreResult,
    ScoringProtocol,
    frame_match_of,
    per_frame_counts,
)

MAGIC = b"TOYBOXES"
TOY = DatasetSpec("toy", box_columns={"toy_flag": Column("bool", (), False, "toy: the box carried the flag word", required=False)})


def read_toy(path: Path, role: str | None) -> Dataset:
    """A TOYBOXES file -> Dataset (``role`` must match the file's own kind when given)."""
    lines = path.read_text().splitlines()
    head = lines[0].split() if lines else []
    if len(head) != 3 or head[0] != "TOYBOXES" or head[2] not in ("gt", "pred"):
        raise InputError(str(path), "first line must be 'TOYBOXES 1 gt|pred'", row=0)
    kind = head[2]
    if role is not None and role != kind:
        raise InputError(str(path), f"holds kind '{kind}', expected '{role}'", field="kind")
    frames, stamps, counts = [], [], []
    cols: dict[str, list] = {k: [] for k in ("center", "size", "yaw", "label", "score", "toy_flag")}
    for i, line in enumerate(lines[1:], start=1):
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "frame":
            frames.append(parts[1])
            stamps.append(int(parts[2]))
            counts.append(0)
            continue
        if parts[0] != "box" or not frames:
            raise InputError(str(path), f"expected 'frame' or 'box', got '{parts[0]}'", row=i)
        if parts[1] not in ToyProtocol.classes:
            raise InputError(str(path), f"unknown class '{parts[1]}'", field="class", row=i)
        try:
            values = [float(v) for v in parts[2:9]]
            score = float(parts[9]) if kind == "pred" else float("nan")
        except (ValueError, IndexError):
            raise InputError(str(path), "a box needs 7 numbers (and a score in predictions)", row=i) from None
        cols["center"].append(values[0:3])
        cols["size"].append(values[3:6])
        cols["yaw"].append(values[6])
        cols["label"].append(ToyProtocol.classes.index(parts[1]))
        cols["score"].append(score)
        cols["toy_flag"].append(parts[-1] == "flag")
        counts[-1] += 1
    meta = dataset.Meta(kind=kind, dataset="toy", box_frame="ego", class_names=ToyProtocol.classes, source=str(path))
    boxes = {"center": np.asarray(cols["center"], dtype=np.float64).reshape(-1, 3),
             "size": np.asarray(cols["size"], dtype=np.float64).reshape(-1, 3),
             "yaw": np.asarray(cols["yaw"], dtype=np.float64), "label": np.asarray(cols["label"], dtype=np.int16),
             "score": np.asarray(cols["score"], dtype=np.float64), "toy_flag": np.asarray(cols["toy_flag"], dtype=bool)}
    ds = dataset.make_dataset(meta, frames={"frame_id": np.array(frames, dtype=str), "timestamp_us": np.array(stamps, np.int64)},
                              boxes=boxes, frame_offsets=dataset.offsets_from_counts(counts))
    dataset.validate(ds, str(path))
    return ds


def write_toy(ds: Dataset, path: Path) -> None:
    """The TOYBOXES file of ``ds`` (the toy dataset's "official format")."""
    lines = [f"TOYBOXES 1 {ds.meta.kind}"]
    for f, fid in enumerate(ds.frame_id.tolist()):
        lines.append(f"frame {fid} {int(ds.frames['timestamp_us'][f])}")
        for r in range(ds.frame_offsets[f], ds.frame_offsets[f + 1]):
            nums = [*ds.center[r], *ds.size[r], ds.yaw[r]]
            tail = [repr(float(ds.score[r]))] if ds.meta.kind == "pred" else []
            if "toy_flag" in ds.boxes and ds.boxes["toy_flag"][r]:
                tail.append("flag")
            lines.append(" ".join(["box", ds.meta.class_names[ds.label[r]], *(repr(float(v)) for v in nums), *tail]))
    with atomic_output(path, "w") as handle:
        handle.write("\n".join(lines) + "\n")


def _match(pred: Dataset, gt: Dataset, max_dist: float, cutoff: float = -np.inf):
    """Greedy matching per frame and class, predictions by descending score: a prediction takes
    the nearest free GT of its class within ``max_dist`` metres (centre distance in BEV).
    Returns (gt_match (G,), pred_match (P,)) rows of the other side or -1."""
    gt_match = np.full(gt.num_boxes, -1, dtype=np.int64)
    pred_match = np.full(pred.num_boxes, -1, dtype=np.int64)
    gt_rows = gt.frame_index()
    for f, fid in enumerate(pred.frame_id.tolist()):
        p_rows = np.arange(pred.frame_offsets[f], pred.frame_offsets[f + 1])
        p_rows = p_rows[np.argsort(-pred.score[p_rows], kind="stable")]
        g = gt_rows.get(fid)
        if g is None:
            continue
        g_rows = np.arange(gt.frame_offsets[g], gt.frame_offsets[g + 1])
        for p in p_rows:
            if pred.score[p] < cutoff:
                continue
            free = g_rows[(gt_match[g_rows] < 0) & (gt.label[g_rows] == pred.label[p])]
            if not len(free):
                continue
            d = np.hypot(*(gt.center[free, :2] - pred.center[p, :2]).T)
            best = int(np.argmin(d))
            if d[best] < max_dist:
                gt_match[free[best]] = p
                pred_match[p] = free[best]
    return gt_match, pred_match


class ToyProtocol(ScoringProtocol):
    name = "toy"
    title = "Toy detection (greedy centre distance; precision / recall / F1)"
    short_title = "Toy"
    datasets = (TOY,)
    classes = ("car", "person")
    file_kinds = (FileKind("toy_boxes", "toy boxes text file (TOYBOXES)"),)
    options = (
        OptionSpec("max_dist", float, 1.0, "Match a prediction within this many metres of a GT centre.", metavar="M"),
        OptionSpec("table_out", Path, None, "Also write the per-class table as CSV here.", metavar="PATH", output=True),
    )
    pictures = "tests.toy_protocol:draw_pictures"

    def sniff(self, path: Path, head: bytes) -> str | None:
        return "toy_boxes" if head.startswith(MAGIC) else None

    def read(self, paths: Sequence[Path], kind: str, *, role: str | None = None, gt: Dataset | None = None,
             gt_path: str | None = None, progress: Any = None, warnings: list[str] | None = None, **options: Any) -> Dataset:
        parts = [read_toy(Path(p), role) for p in paths]
        return parts[0] if len(parts) == 1 else dataset.concatenate(parts, [str(p) for p in paths])

    def export(self, ds: Dataset, output: Path, *, gt: Dataset | None = None, name: str | None = None,
               **options: Any) -> list[Path]:
        write_toy(ds, Path(output))
        return [Path(output)]

    def evaluate(self, pred: Dataset, gt: Dataset, options: Mapping[str, Any], sources: tuple[str, str],
                 progress: Any = None) -> ScoreResult:
        gt_match, pred_match = _match(pred, gt, options["max_dist"])
        per_class = {}
        for c, name in enumerate(self.classes):
            tp = int((pred_match[pred.label == c] >= 0).sum())
            n_pred, n_gt = int((pred.label == c).sum()), int((gt.label == c).sum())
            precision = tp / n_pred if n_pred else float("nan")
            recall = tp / n_gt if n_gt else float("nan")
            f1 = 2 * precision * recall / (precision + recall) if tp else 0.0
            per_class[name] = {"tp": tp, "predictions": n_pred, "gt": n_gt, "precision": precision, "recall": recall, "f1": f1}
        tp = int((pred_match >= 0).sum())
        doc = {"precision": tp / pred.num_boxes if pred.num_boxes else float("nan"),
               "recall": tp / gt.num_boxes if gt.num_boxes else float("nan"), "classes": per_class}
        pr = {name: {"precision": np.array([v["precision"]]), "recall": np.array([v["recall"]])} for name, v in per_class.items()}
        notes = [f"{gt.num_boxes} GT boxes, {pred.num_boxes} predictions, matched within {options['max_dist']:g} m"]
        return ScoreResult("toy", doc, pr, per_frame_counts(gt, pred), dict(options), notes=notes)

    def write_outputs(self, result: ScoreResult, options: Mapping[str, Any]) -> list[Path]:
        if options["table_out"] is None:
            return []
        with atomic_output(options["table_out"], "w") as handle:
            handle.write("class,precision,recall,f1\n")
            for name, v in result.metrics["classes"].items():
                handle.write(f"{name},{v['precision']},{v['recall']},{v['f1']}\n")
        return [options["table_out"]]

    def report(self, result: ScoreResult) -> list[ReportTable]:
        rows = tuple((name, f"{v['precision']:.3f}", f"{v['recall']:.3f}", f"{v['f1']:.3f}")
                     for name, v in result.metrics["classes"].items())
        return [ReportTable("Toy detection", ("class", "precision", "recall", "F1"), rows)]

    def per_class(self, doc: Mapping[str, Any]) -> dict[tuple[str, str], float]:
        return {(name, m): float(v[m]) for name, v in doc["classes"].items() for m in ("precision", "recall", "f1")}

    def match_frames(self, pred: Dataset, gt: Dataset, frame_ids: list[str], cutoff: float,
                     options: Mapping[str, Any]) -> list[FrameMatch]:
        max_dist = options.get("max_dist", 1.0)
        gt_match, pred_match = _match(pred, gt, max_dist, cutoff)
        gt_status = np.where(gt_match >= 0, BoxStatus.TP, BoxStatus.FN)
        pred_status = np.where(pred.score < cutoff, BoxStatus.BELOW, np.where(pred_match >= 0, BoxStatus.TP, BoxStatus.FP))
        level = np.ones(gt.num_boxes, dtype=np.int64)
        return [frame_match_of(gt, pred, fid, cutoff, f"centre distance < {max_dist:g} m; greedy by score",
                               gt_status, gt_match, level, pred_status, pred_match) for fid in frame_ids]


def draw_pictures(result: ScoreResult, directory: Path) -> list:
    """One picture: precision and recall per class as bars (the toy's curves)."""
    from fpeval.plots.canvas import new_figure, save

    names = list(result.metrics["classes"])
    fig = new_figure(5.0, 3.0)
    ax = fig.subplots()
    x = np.arange(len(names))
    for offset, key in ((-0.2, "precision"), (0.2, "recall")):
        ax.bar(x + offset, [result.metrics["classes"][n][key] for n in names], width=0.4, label=key, gid=f"toy|{key}")
    ax.set_xticks(x, names)
    ax.legend()
    return [save(fig, Path(directory) / "toy_scores.png", "Toy precision / recall per class")]
