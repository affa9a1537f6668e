"""``fpeval infer --engine``: the chunked run's progress line, summary and resume hint.

One bar on stderr (a terminal only, as every bar): frames done, frames/s, ETA, workers alive,
retries. Ctrl-C keeps the work directory and prints one line saying how to go on.
"""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path
from typing import Any

from fpeval.cli.common import Output, stderr


class _Bar:
    """``update(RunProgress)`` draws the engine bar (nothing when quiet or not a terminal)."""

    def __init__(self, out: Output) -> None:
        self.bar = None
        self.task = None
        if out.quiet or not stderr.is_terminal:
            return
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        self.bar = Progress(TextColumn("infer", style="bold", markup=False), BarColumn(), TextColumn("{task.completed}/{task.total} frames"),
                            TextColumn("{task.fields[rate]}"), TextColumn("ETA"), TimeRemainingColumn(),
                            TextColumn("workers {task.fields[workers]}  retries {task.fields[retries]}"),
                            console=stderr, transient=True)
        self.bar.start()

    def update(self, p: Any) -> None:
        if self.bar is None:
            return
        if self.task is None:
            self.task = self.bar.add_task("infer", total=p.frames_total, completed=p.frames_done, rate="", workers=p.workers,
                                          retries=p.retries)
            self._start = p.frames_done
        rate = (p.frames_done - self._start) / p.elapsed if p.elapsed > 0 else 0.0
        self.bar.update(self.task, completed=p.frames_done, rate=f"{rate:.2f} frames/s", workers=p.workers, retries=p.retries)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def resume_hint(workdir: Path) -> str:
    """The one line printed after Ctrl-C: what is kept and the command that goes on."""
    total = "?"
    try:
        total = str(json.loads((workdir / "manifest.json").read_text())["chunks"])
    except (OSError, ValueError, KeyError):
        pass
    kept = len(list(workdir.glob("chunk-*.npz")))
    args = sys.argv[1:]
    command = shlex.join(["fpeval", *args, *([] if "--resume" in args else ["--resume"])])
    return f"fpeval: interrupted: {kept} of {total} chunks kept in {workdir}; resume with: {command}"


def run_chunked(out: Output, output: Path, workdir: Path | None, options: dict[str, Any]) -> None:
    """Run ``fpeval.api.infer_run(**options)`` in chunks, write ``output``, report."""
    from fpeval import api
    from fpeval import dataset as fds
    from fpeval.engine.workdir import WorkDir

    given = workdir is not None
    work = workdir if given else output.with_name(output.name + ".work")
    bar = _Bar(out)
    try:
        run = api.infer_run(workdir=work, progress=bar.update, **options)
    except KeyboardInterrupt:
        bar.close()
        sys.stderr.write(resume_hint(work) + "\n")
        sys.stderr.flush()
        raise SystemExit(130) from None
    finally:
        bar.close()
    s = run.summary
    if s.dropped_points:
        stderr.print(f"fpeval: warning: dropped {s.dropped_points} non-finite points (NaN / inf) in {s.frames_with_dropped} frame(s)")
    for line in s.warnings:
        stderr.print(f"fpeval: warning: {line}", soft_wrap=True)
    fds.save(run.preds, output)
    if not given:
        WorkDir(work, {}, 0).remove()
    rate = s.frames / s.seconds if s.seconds > 0 else float("nan")
    out.info(f"{s.frames} frames, {s.boxes} boxes -> {output} ({s.engine} engine, {s.workers} worker(s), "
             f"{s.chunks_computed} of {s.chunks} chunks computed, {s.retries} retries; {rate:.2f} frames/s)")
    if out.json_mode:
        doc = {"output": str(output), "frames": s.frames, "boxes": s.boxes, "seconds": s.seconds, "frames_per_second": rate,
               "times": dict(s.times), "dropped_points": s.dropped_points, "frames_with_dropped": s.frames_with_dropped,
               "dump_raw": None}
        doc.update({k: v for k, v in s.to_json().items() if k not in doc})
        doc["workdir"] = str(work) if given else None
        out.json(doc)
