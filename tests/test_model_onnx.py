"""ONNX export of the dense part and the onnxruntime backend, against the numpy reference."""

from __future__ import annotations

import builtins
import json

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from fpeval.deploy.diff import match_boxes  # noqa: E402
from fpeval.det3d_boxes import det3d_to_fpeval  # noqa: E402
from fpeval.errors import MissingExtraError  # noqa: E402
from fpeval.model import backends  # noqa: E402
from fpeval.model.backends.base import Backend  # noqa: E402
from fpeval.model.backends.numpy import NumpyBackend  # noqa: E402
from fpeval.model.backends.onnxruntime import OnnxRuntimeBackend  # noqa: E402
from fpeval.model.checkpoint import CheckpointError  # noqa: E402
from fpeval.model.config import load_config  # noqa: E402
from fpeval.model.infer import run_frame  # noqa: E402
from fpeval.model.inputs import PointCloud  # noqa: E402
from fpeval.model.onnx_export import (  # noqa: E402
    build_onnx,
    float16_copy,
    output_names,
    output_shapes,
    read_header,
    save_onnx,
)
from fpeval.model.weights_npz import export_fused  # noqa: E402
from tests.test_model_forward import random_cloud, random_fused, run_cli  # noqa: E402

TINY = load_config("tiny")


@pytest.fixture(scope="module")
def tiny_weights():
    return random_fused(TINY)


@pytest.fixture(scope="module")
def tiny_files(tmp_path_factory, tiny_weights):
    d = tmp_path_factory.mktemp("onnx")
    export_fused(d / "tiny.npz", tiny_weights, TINY)
    save_onnx(build_onnx(TINY, tiny_weights), d / "tiny.onnx")
    return d


def assert_same_run(want, got, tol=1e-4, min_matched=1.0):
    """Every tap within ``tol`` of its abs-max; the final boxes equal (count, labels, order; values to float32 noise).

    ``min_matched``: the share of boxes that must match. A box at a cut (the score threshold, the
    box budget, an NMS overlap) can trade places with another box whose score ties it to float32
    noise when the two sides' convolutions round differently (seen once in 498 boxes with
    onnxruntime 1.32, im2col): every unmatched box must have such a partner on the other side."""
    taps = [k for k in want.raw if k not in ("boxes", "scores", "labels")]
    assert set(taps) <= set(got.raw), set(taps) - set(got.raw)
    for k in taps:
        ref, cand = want.raw[k], got.raw[k]
        assert ref.shape == cand.shape, k
        scale = np.abs(ref).max()
        assert scale > 0, k
        np.testing.assert_allclose(cand, ref, rtol=0, atol=tol * scale, err_msg=k)
    # the boxes: the same set (float32 noise may swap two boxes whose scores tie to 1e-7)
    assert len(want.detections) > 0 and len(got.detections) == len(want.detections)
    wb, gb = want.raw["boxes"], got.raw["boxes"]
    ri, ci = match_boxes(np.column_stack(det3d_to_fpeval(wb)[:3]), want.raw["labels"],
                         np.column_stack(det3d_to_fpeval(gb)[:3]), got.raw["labels"])
    assert len(ri) >= min_matched * len(wb), (len(ri), len(wb))
    lost = np.sort(np.delete(want.raw["scores"], ri))
    gained = np.sort(np.delete(got.raw["scores"], ci))
    np.testing.assert_allclose(gained, lost, rtol=0, atol=1e-5, err_msg="an unmatched box without a score-tied partner")
    np.testing.assert_allclose(gb[ci], wb[ri], rtol=0, atol=1e-4)
    np.testing.assert_allclose(got.raw["scores"][ci], want.raw["scores"][ri], rtol=0, atol=1e-5)
    np.testing.assert_array_equal(got.raw["labels"][ci], want.raw["labels"][ri])


def test_graph_is_checked_and_named_after_the_taps(tiny_weights):
    model = build_onnx(TINY, tiny_weights)
    onnx.checker.check_model(model, full_check=True)
    assert [i.name for i in model.graph.input] == ["canvas"]
    dims = [d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim]
    assert dims == [1, 16, 128, 128]
    assert [o.name for o in model.graph.output] == output_names(TINY)
    assert output_names(TINY)[:3] == ["x_conv4", "x_conv5", "neck"] and output_names(TINY)[-1] == "task1_hm"
    for o in model.graph.output:
        assert tuple(d.dim_value for d in o.type.tensor_type.shape.dim) == output_shapes(TINY)[o.name]
    assert model.opset_import[0].version == 17
    ops = [n.op_type for n in model.graph.node]
    backbone = sum(1 + 2 * st.blocks for st in TINY.backbone.stages)  # 12: first block + 2 per block
    neck = TINY.neck.block5_layers + 1 + TINY.neck.block4_layers + 1 + 1  # 5: block_5, block_4, deblock_4
    branches = sum(len(TINY.head.task_branches(t)) for t in range(len(TINY.head.tasks)))  # 14
    assert (backbone, neck, branches) == (12, 5, 14)
    assert ops.count("Conv") == backbone + neck + 1 + 2 * branches
    assert ops.count("ConvTranspose") == 1 and ops.count("Concat") == 1 and ops.count("Relu") == 1
    assert ops.count("LeakyRelu") == backbone + neck + 1 + branches  # + deblock_5; final head convs have none
    assert {i.name for i in model.graph.initializer} == {k for k in tiny_weights if not k.startswith("backbone.pillar_pooling1")}
    header = read_header(model, "<mem>")
    assert header["config"] == TINY.to_dict() and header["outputs"] == output_names(TINY)
    dyn = build_onnx(TINY, tiny_weights, opset=13, dynamic_hw=True)
    assert [d.dim_param for d in dyn.graph.input[0].type.tensor_type.shape.dim][2:] == ["H", "W"]
    assert dyn.opset_import[0].version == 13


def test_onnxruntime_equals_numpy_on_every_tap_and_the_boxes(tiny_weights, tiny_files):
    ref = NumpyBackend(TINY, tiny_weights)
    pts = random_cloud(8000)
    want = run_frame(ref, PointCloud(pts), dump_raw=True)
    for weights in ("tiny.onnx", "tiny.npz"):  # a written graph, and one built in memory from the weights
        be = backends.load("onnxruntime", tiny_files / weights)
        assert isinstance(be, OnnxRuntimeBackend) and isinstance(be, Backend) and be.cfg == TINY
        assert set(ref.tap_names()) - set(be.tap_names()) == {"x_conv2", "x_conv3"}
        got = run_frame(be, PointCloud(pts), dump_raw=True)
        assert set(got.times) == {"pillars", "dense", "post"}
        assert_same_run(want, got)
    # the canvas is fpeval's own: bit-identical
    np.testing.assert_array_equal(got.raw["canvas"], want.raw["canvas"])


def test_dynamic_hw_graph_runs_at_the_config_size(tiny_weights, tmp_path):
    save_onnx(build_onnx(TINY, tiny_weights, dynamic_hw=True), tmp_path / "dyn.onnx")
    pts = random_cloud(5000, seed=4)
    want = run_frame(NumpyBackend(TINY, tiny_weights), PointCloud(pts), dump_raw=True)
    assert_same_run(want, run_frame(backends.load("onnxruntime", tmp_path / "dyn.onnx"), PointCloud(pts), dump_raw=True))


def test_float16_copy_keeps_the_interface_and_stays_close(tiny_weights, tmp_path):
    m16 = float16_copy(build_onnx(TINY, tiny_weights))
    assert {i.data_type for i in m16.graph.initializer} == {onnx.TensorProto.FLOAT16}
    assert m16.graph.input[0].type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    assert {o.type.tensor_type.elem_type for o in m16.graph.output} == {onnx.TensorProto.FLOAT}
    save_onnx(m16, tmp_path / "fp16.onnx")
    pts = random_cloud(8000)
    want = run_frame(NumpyBackend(TINY, tiny_weights), PointCloud(pts), dump_raw=True)
    got = run_frame(backends.load("onnxruntime", tmp_path / "fp16.onnx"), PointCloud(pts), dump_raw=True)
    errs = {k: np.abs(got.raw[k] - want.raw[k]).max() / np.abs(want.raw[k]).max() for k in output_names(TINY)}
    # float16 has an 11-bit significand: errors well above float32's, well below 1 %
    assert 1e-4 < max(errs.values()) < 1e-2, errs


def test_onnx_file_errors_are_one_line(tiny_files, tmp_path, tiny_weights):
    (tmp_path / "junk.onnx").write_bytes(b"not a protobuf at all \x00\xff")
    with pytest.raises(CheckpointError, match="junk.onnx"):
        backends.load("onnxruntime", tmp_path / "junk.onnx")
    bare = build_onnx(TINY, tiny_weights)
    del bare.metadata_props[:]
    save_onnx(bare, tmp_path / "bare.onnx")
    with pytest.raises(CheckpointError, match="not a graph written by fpeval export-onnx"):
        backends.load("onnxruntime", tmp_path / "bare.onnx")
    with pytest.raises(CheckpointError, match="architecture differs"):
        backends.load("onnxruntime", tiny_files / "tiny.onnx", "nuscenes_fastpillars_6631")


def test_missing_extra_is_one_line(monkeypatch, tiny_files, tiny_weights):
    real_import = builtins.__import__

    def no_onnx(name, *args, **kwargs):
        if name.split(".")[0] in ("onnx", "onnxruntime"):
            raise ImportError(f"No module named '{name}'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_onnx)
    with pytest.raises(MissingExtraError) as err:
        build_onnx(TINY, tiny_weights)
    assert str(err.value) == "ONNX export needs the 'onnx' package: pip install 'fpeval[onnx]'"
    with pytest.raises(MissingExtraError, match=r"pip install 'fpeval\[onnx\]'"):
        backends.load("onnxruntime", tiny_files / "tiny.onnx")


def test_cli_export_onnx_then_infer_with_the_onnxruntime_backend(tmp_path, tiny_files):
    np.save(tmp_path / "a.npy", random_cloud(6000))
    r = run_cli("export-onnx", tiny_files / "tiny.npz", "-o", tmp_path / "m.onnx", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["output"] == str(tmp_path / "m.onnx") and doc["opset"] == 17 and doc["precision"] == "float32"
    assert doc["input"] == {"name": "canvas", "shape": [1, 16, 128, 128]} and doc["outputs"] == output_names(TINY)
    onnx.checker.check_model(str(tmp_path / "m.onnx"), full_check=True)
    runs = {}
    for name, flags in {"numpy": ["--backend", "numpy", "--weights", tiny_files / "tiny.npz"],
                        "ort": ["--backend", "onnxruntime", "--weights", tmp_path / "m.onnx"]}.items():
        r = run_cli("infer", *flags, "--points", tmp_path / "a.npy", "-o", tmp_path / f"{name}.npz", "-q")
        assert r.returncode == 0, r.stderr
        runs[name] = np.load(tmp_path / f"{name}.npz")
    np.testing.assert_array_equal(runs["ort"]["label"], runs["numpy"]["label"])
    np.testing.assert_allclose(runs["ort"]["center"], runs["numpy"]["center"], rtol=0, atol=1e-4)
    r = run_cli("export-onnx", tiny_files / "tiny.npz", "-o", tmp_path / "x.onnx", "--opset", "99")
    assert r.returncode == 2 and "--opset" in r.stderr and not (tmp_path / "x.onnx").exists()


@pytest.mark.slow
@pytest.mark.parametrize("conv_algo", ["im2col", "auto"])
def test_onnxruntime_equals_numpy_at_nuscenes_size(conv_algo):
    """Against the tiled-im2col twin every box matches; against ``auto`` (Winograd F(4x4) on
    these map sizes, which roughly doubles the rounding error) at least 99 % of them, the
    parity rule against the torch forward."""
    cfg = load_config("nuscenes_fastpillars_6631")
    fused = random_fused(cfg)
    rng = np.random.default_rng(3)
    n = 60000
    pts = np.column_stack([rng.uniform(-54, 54, (n, 2)), rng.uniform(-5, 3, n), rng.uniform(0, 255, n),
                           rng.uniform(0, 0.5, n)]).astype(np.float32)
    want = run_frame(NumpyBackend(cfg, fused, conv_algo), PointCloud(pts), dump_raw=True)
    got = run_frame(OnnxRuntimeBackend(cfg, fused, build_onnx(cfg, fused).SerializeToString()), PointCloud(pts), dump_raw=True)
    assert_same_run(want, got, min_matched=0.99)


@pytest.mark.oracle
def test_onnx_graph_matches_the_torch_reference_forward(tmp_path):
    """The exported graph (built from a torch.save train-form checkpoint) against the independent
    PyTorch forward of tests/oracles/torch_runner.py, tap by tap (1e-4 of each abs-max)."""
    from tests.oracles import run_oracle
    from tests.test_model_parity import assert_dense_close, cloud

    (tmp_path / "cfg.json").write_text(json.dumps(TINY.to_dict()))
    pts = cloud(TINY, 30000, 3)
    np.save(tmp_path / "points.npy", pts)
    ck = tmp_path / "train.pth"
    run_oracle("torch", "torch_runner.py", "make-checkpoint", tmp_path / "cfg.json", ck, "--form", "train", "--seed", "5",
               "--forward", tmp_path / "points.npy", tmp_path / "ref.npz")
    ref = np.load(tmp_path / "ref.npz")
    r = run_cli("export-onnx", ck, "--config", "tiny", "-o", tmp_path / "m.onnx", "-q")
    assert r.returncode == 0, r.stderr
    be = backends.load("onnxruntime", tmp_path / "m.onnx")
    fwd = be.forward(pts, be.tap_names())
    for name in ("x_conv4", "x_conv5", "neck", *(n for n in output_names(TINY) if n.startswith("task"))):
        assert_dense_close(fwd.taps[name], ref[name], name)
