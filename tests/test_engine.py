"""The chunked engines: ``fpeval infer --engine dask`` equals the local run byte for byte, survives
a killed worker, resumes after Ctrl-C, fails fast on an unreachable scheduler, stays on loopback."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

from fpeval import api
from fpeval import dataset as fds
from fpeval.engine.base import plan_chunks
from fpeval.engine.workdir import WorkDir
from fpeval.model.weights_npz import export_fused
from tests.cli import invoke
from tests.fuzz_inputs import run as cli
from tests.test_model_forward import TINY, nuscenes_like_split, random_fused

pytest.importorskip("distributed")
ROOT = Path(__file__).resolve().parents[1]
N_FRAMES = 12




@pytest.fixture(scope="module")
def split(tmp_path_factory):
    """A tiny model, a nuScenes-like split of N_FRAMES frames and the local run's output file."""
    d = tmp_path_factory.mktemp("engine")
    weights = d / "tiny.npz"
    export_fused(weights, random_fused(TINY), TINY)
    gt, root = nuscenes_like_split(d, n_frames=N_FRAMES)
    common = ["infer", "--numpy", "--weights", weights, "--dataset", gt, "--dataroot", root, "--nsweeps", 3]
    ref = d / "local.npz"
    res = invoke(*common, "-o", ref, "-q")
    assert res.returncode == 0, res.stderr
    return {"dir": d, "weights": weights, "gt": gt, "root": root, "common": common, "ref": ref}


@pytest.fixture(scope="module")
def cluster():
    """One 2-worker LocalCluster built as the engine builds its own (loopback, 1 thread each)."""
    from distributed import Client

    from fpeval.engine.dask import local_cluster

    c = local_cluster(2)
    client = Client(c)
    yield c, client
    client.close()
    c.close()


def assert_same_file(got: Path, want: Path) -> None:
    a, b = np.load(got), np.load(want)
    assert a.files == b.files
    for k in a.files:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind in "fc"), k
    assert got.read_bytes() == want.read_bytes()  # and byte-identical


def test_plan_is_fixed_blocks():
    assert plan_chunks(10, 4) == [(0, 4), (4, 8), (8, 10)]
    assert plan_chunks(0, 4) == []
    with pytest.raises(ValueError):
        plan_chunks(3, 0)


def test_two_worker_localcluster_equals_local(split, capsys, tmp_path):
    out = tmp_path / "dask.npz"
    code, doc, err = cli(capsys, *split["common"], "--engine", "dask", "--workers", 2, "--chunk-frames", 5, "-o", out, "--json")
    assert code == 0, err
    s = json.loads(doc)
    assert s["engine"] == "dask" and s["workers"] == 2 and s["chunks"] == 3 and s["chunks_computed"] == 3
    assert s["frames"] == N_FRAMES and s["retries"] == 0
    assert len(s["model_loads"]) >= 1 and set(s["model_loads"].values()) == {1}  # weights loaded once per worker
    assert_same_file(out, split["ref"])
    assert not (tmp_path / "dask.npz.work").exists()  # the default work directory goes after the run


def test_cluster_stays_on_loopback(cluster):
    from fpeval.engine.dask import DaskEngine

    addresses = DaskEngine(cluster[1]).addresses()
    assert len(addresses) >= 3  # scheduler + 2 workers (+ nannies)
    assert all(a.startswith("tcp://127.0.0.1:") for a in addresses), addresses

    def http_hosts(dask_scheduler=None, dask_worker=None):
        server = (dask_scheduler or dask_worker).http_server
        return sorted({s.getsockname()[0] for s in server._sockets.values()})

    assert cluster[1].run_on_scheduler(http_hosts) == ["127.0.0.1"]  # no dashboard on 0.0.0.0
    assert all(h == ["127.0.0.1"] for h in cluster[1].run(http_hosts).values())
    env = cluster[1].run(lambda: {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")})
    cores = os.cpu_count() or 1
    assert all(v == {"OPENBLAS_NUM_THREADS": str(max(1, cores // 2)), "NUMBA_NUM_THREADS": str(max(1, cores // 2))}
               for v in env.values())


@pytest.mark.slow  # full tier: docs/testing.md
def test_killed_worker_is_retried_and_output_identical(split, cluster, tmp_path):
    client = cluster[1]
    killed: list[int] = []

    def busy(dask_worker):
        return os.getpid(), len(dask_worker.state.executing)

    def on_progress(p):
        if killed or p.chunks_done < 1:
            return
        for pid, executing in client.run(busy).values():
            if executing:
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return

    run = api.infer_run(split["weights"], dataset_gt=split["gt"], dataroot=split["root"], nsweeps=3, engine=client,
                        chunk_frames=2, workdir=tmp_path / "work", progress=on_progress, source=_cli_source(split))
    assert killed, "no worker was mid-chunk to kill"
    assert run.summary.retries >= 1 and run.summary.chunks_computed == 6
    fds.save(run.preds, tmp_path / "out.npz")
    assert_same_file(tmp_path / "out.npz", split["ref"])


def _cli_source(split) -> str:
    return fds.load(split["ref"]).meta.source


@pytest.mark.slow  # full tier: docs/testing.md
def test_ctrl_c_then_resume_recomputes_only_missing_chunks(split, cluster, tmp_path, capsys):
    work, out = tmp_path / "work", tmp_path / "out.npz"
    args = [*split["common"], "--engine", "dask", "--chunk-frames", 1, "--workdir", work, "-o", out]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    # its own LocalCluster, in its own process group: Ctrl-C on a terminal reaches every process of it
    proc = subprocess.Popen([sys.executable, "-m", "fpeval", *map(str, args), "--workers", "2"], cwd=ROOT, env=env,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 60
    while len(list(work.glob("chunk-*.npz"))) < 2 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fpeval: interrupted: "), err  # the workers stay quiet
    assert "resume with: fpeval" in lines[0] and lines[0].endswith("--resume")
    kept = len(WorkDir(work, {}, N_FRAMES).done())
    assert 2 <= kept < N_FRAMES and not out.exists()

    args += ["--scheduler", cluster[0].scheduler_address]  # resumed on another cluster: the same run
    code, doc, err = cli(capsys, *args, "--resume", "--json")
    assert code == 0, err
    s = json.loads(doc)
    assert s["chunks_done_before"] == kept and s["chunks_computed"] == N_FRAMES - kept and s["chunks"] == N_FRAMES
    assert_same_file(out, split["ref"])
    assert work.is_dir()  # an explicit --workdir is kept


def test_workdir_of_another_run_is_refused(split, tmp_path, capsys):
    work = tmp_path / "work"
    base = [*split["common"], "--workdir", work, "--chunk-frames", 6, "--limit", 6, "-o", tmp_path / "a.npz"]
    assert cli(capsys, *base)[0] == 0
    code, _, err = cli(capsys, *base)  # same run, chunks there, no --resume
    assert code == 1 and "--resume" in err and len(err.strip().splitlines()) == 1
    code, _, err = cli(capsys, *base, "--resume", "--nsweeps", 2)  # another run
    assert code == 1 and "another run" in err and "nsweeps" in err and len(err.strip().splitlines()) == 1
    code, doc, err = cli(capsys, *base, "--resume", "--json")
    assert code == 0 and json.loads(doc)["chunks_computed"] == 0, err


@pytest.mark.slow  # full tier: docs/testing.md
def test_unreachable_scheduler_is_one_line_exit_1(split, tmp_path, capsys):
    with socket.socket() as s:  # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    code, _, err = cli(capsys, *split["common"], "--engine", "dask", "--scheduler", f"tcp://127.0.0.1:{port}",
                       "-o", tmp_path / "x.npz")
    assert time.monotonic() - t0 < 30
    assert code == 1 and len(err.strip().splitlines()) == 1 and "cannot reach the Dask scheduler" in err, err
    assert not (tmp_path / "x.npz").exists()


def test_usage_errors_exit_2(split, tmp_path, capsys):
    o = tmp_path / "x.npz"
    assert cli(capsys, *split["common"], "--workers", 2, "-o", o)[0] == 2
    assert cli(capsys, *split["common"], "--engine", "dask", "--dump-raw", tmp_path / "r.npz", "-o", o)[0] == 2
    assert cli(capsys, *split["common"], "--engine", "spark", "-o", o)[0] == 2


def test_threads_do_not_change_a_bit(monkeypatch):
    # the engine's workers run with fewer BLAS / conv threads than a local run: same bits
    from fpeval.model import layers
    from fpeval.model.network import FastPillarsNet
    from tests.test_model_forward import random_cloud

    net, cloud = FastPillarsNet(TINY, random_fused(TINY)), random_cloud(6000)
    outs = []
    for threads in (1, 2):
        monkeypatch.setattr(layers, "CONV_THREADS", threads)
        monkeypatch.setattr(layers, "_POOL", None)  # a pool of that many threads
        blas = layers._OpenBlasThreads()
        before = int(blas._get()) if blas._get is not None else None
        if before is not None:
            blas._set(threads)
        try:
            r = net.forward(cloud, ["neck"])
        finally:
            if before is not None:
                blas._set(before)
        outs.append(r.taps["neck"].tobytes() + b"".join(h.tobytes() for t in r.heads for h in t.values()))
    assert outs[0] == outs[1] and len(outs[0]) > 0


# ---- fpeval convert waymo --engine dask: one task per segment ----------------------------------
def _label_segments(root: Path) -> Path:
    from fpeval.converters.waymo_tfrecord import tfrecord_frame
    from tests.test_waymo_convert import make_frame

    root.mkdir()
    for s in range(3):
        records = [make_frame(f"ctx{s}", 1000 * s + k, [((k, s, 0, 4, 2, 1.5, 0.1 * k), 1 + (k + s) % 3) for _ in range(k + 1)]
                              + [((0, 0, 0, 1, 1, 1, 0), 0)])  # a TYPE_UNKNOWN label: dropped and counted
                   for k in range(2 + s)]
        (root / f"seg{s}.tfrecord").write_bytes(b"".join(tfrecord_frame(r) for r in records))
    return root


def test_convert_waymo_engine_dask_equals_serial(cluster, tmp_path, capsys):
    segs = _label_segments(tmp_path / "segs")
    code, doc_local, err = cli(capsys, "convert", "waymo", segs, "-o", tmp_path / "serial.npz", "--json")
    assert code == 0, err
    code, doc_dask, err = cli(capsys, "convert", "waymo", segs, "-o", tmp_path / "dask.npz", "--json", "--engine", "dask",
                              "--scheduler", cluster[0].scheduler_address)
    assert code == 0, err
    assert json.loads(doc_local)["warnings"] == json.loads(doc_dask)["warnings"] != []
    assert_same_file(tmp_path / "dask.npz", tmp_path / "serial.npz")
    assert fds.load(tmp_path / "dask.npz").num_frames == 2 + 3 + 4


def test_convert_waymo_engine_dask_points_and_errors(cluster, tmp_path, capsys):
    from tests.waymo_lidar_data import make_frame, write_segment

    rng = np.random.default_rng(5)
    segs = tmp_path / "segs"
    segs.mkdir()
    write_segment(segs / "segment-a.tfrecord", [make_frame(rng, "ctx_a", i) for i in range(2)])
    write_segment(segs / "segment-b.tfrecord", [make_frame(rng, "ctx_b", 0, top_inclinations=False)])
    addr = cluster[0].scheduler_address
    for name, extra in (("serial", []), ("dask", ["--engine", "dask", "--scheduler", addr])):
        code, _, err = cli(capsys, "convert", "waymo", segs, "-o", tmp_path / f"{name}.npz", "--points", tmp_path / f"pts_{name}", *extra)
        assert code == 0, err
    assert_same_file(tmp_path / "dask.npz", tmp_path / "serial.npz")
    files = sorted(p.name for p in (tmp_path / "pts_serial").iterdir())
    assert len(files) == 3 and files == sorted(p.name for p in (tmp_path / "pts_dask").iterdir())
    for f in files:
        assert (tmp_path / "pts_serial" / f).read_bytes() == (tmp_path / "pts_dask" / f).read_bytes()
    # a frame in two segments: the same one line from both engines
    (segs / "segment-c.tfrecord").write_bytes((segs / "segment-b.tfrecord").read_bytes())
    errors = []
    for extra in ([], ["--engine", "dask", "--scheduler", addr]):
        code, _, err = cli(capsys, "convert", "waymo", segs, "-o", tmp_path / "dup.npz", *extra)
        assert code == 1 and len(err.strip().splitlines()) == 1
        errors.append(err)
    assert errors[0] == errors[1] and "appears twice" in errors[0] and "segment-c.tfrecord" in errors[0]
    assert not (tmp_path / "dup.npz").exists()


def test_conv_algo_reaches_the_chunks_and_is_part_of_the_run(split, tmp_path, capsys):
    """--conv-algo changes the bits, so a chunked run carries it to every worker's model and its
    work directory refuses a resume with another algorithm."""
    base = [*split["common"], "--limit", 4]
    code, _, err = cli(capsys, *base, "--conv-algo", "im2col", "-o", tmp_path / "plain.npz", "-q")
    assert code == 0, err
    work = tmp_path / "work"
    code, _, err = cli(capsys, *base, "--conv-algo", "im2col", "--workdir", work, "--chunk-frames", 2, "-o", tmp_path / "chunked.npz", "-q")
    assert code == 0, err
    assert_same_file(tmp_path / "chunked.npz", tmp_path / "plain.npz")
    manifest = json.loads((work / "manifest.json").read_text())
    assert manifest["run"]["backend_options"] == {"conv_algo": "im2col"}
    code, _, err = cli(capsys, *base, "--conv-algo", "winograd", "--workdir", work, "--chunk-frames", 2, "--resume",
                       "-o", tmp_path / "other.npz")
    assert code == 1 and "another run" in err and len(err.strip().splitlines()) == 1


def _sync_interrupted_before_its_future(caplog) -> list[logging.LogRecord]:
    """Ctrl-C in ``distributed.utils.sync`` before its coroutine has made a future: the case in
    which distributed's own ``cancel`` callback raises a NameError that tornado logs with a traceback."""
    from distributed.utils import LoopRunner, sync

    runner = LoopRunner(asynchronous=False)
    runner.start()
    real_wait = threading.Event.wait
    interrupted: list[bool] = []

    def wait_interrupted_once(self, timeout=None):
        if not interrupted:
            interrupted.append(True)
            raise KeyboardInterrupt
        return real_wait(self, timeout)

    try:
        with caplog.at_level(logging.ERROR, logger="tornado.application"):
            with mock.patch.object(threading.Event, "wait", wait_interrupted_once), pytest.raises(KeyboardInterrupt):
                sync(runner.loop, asyncio.sleep, 0.2)
            time.sleep(0.4)  # the loop thread runs the cancel callback
    finally:
        runner.stop()
    return [r for r in caplog.records if r.name == "tornado.application"]


def test_ctrl_c_in_distributed_sync_logs_no_traceback_once_an_engine_exists(caplog):
    from fpeval.engine import dask as fdask

    log = logging.getLogger("tornado.application")
    before = list(log.filters)
    try:
        for f in before:
            log.removeFilter(f)
        # the record exists without the filter (if distributed fixes its bug, this test says so);
        # the race is won by the interrupt nearly always, so a few tries make it certain
        reproduced = False
        for _ in range(5):
            caplog.clear()
            unfiltered = _sync_interrupted_before_its_future(caplog)
            if any(isinstance(r.exc_info[1], NameError) for r in unfiltered if r.exc_info):
                reproduced = True
                break
        assert reproduced
        caplog.clear()
        fdask._quiet_interrupts()
        fdask._quiet_interrupts()  # once only
        assert sum(isinstance(f, fdask._UnsetFutureOnInterrupt) for f in log.filters) == 1
        assert _sync_interrupted_before_its_future(caplog) == []
        # other tornado errors still reach the log
        log.error("Exception in callback %r", "something else", exc_info=(ValueError, ValueError("x"), None))
        assert [r.getMessage() for r in caplog.records if r.name == "tornado.application"] == [
            "Exception in callback 'something else'"]
    finally:
        for f in list(log.filters):
            log.removeFilter(f)
        for f in before:
            log.addFilter(f)
