"""Parity of the NumPy forward with the independent PyTorch forward (tests/oracles/torch_runner.py).

Random weights (spec 12.1 recipe) saved by torch.save in Det3D layout, train and deploy form,
zip and legacy. Tolerances from spec section 12: canvas 1e-6, dense tensors 1e-4 of each
tensor's abs-max, decode / NMS exactly equal on identical inputs, final boxes matched
order-independently (1e-3 on box parameters, headings modulo 2 pi).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from fpeval.model.config import load_config
from fpeval.model.decode import decode_task, postprocess, postprocess_task
from fpeval.model.network import CONV_ALGOS, FastPillarsNet
from fpeval.model.weights_npz import load_model_weights
from tests.oracles import run_oracle

pytestmark = pytest.mark.oracle

DENSE_TAPS = ("x_conv4", "x_conv5", "neck")


def cloud(cfg, n, seed):
    """Ground + clusters + clutter, a little beyond the range (some points outside x / y and z)."""
    g = np.random.default_rng(seed)
    x0, y0, z0, x1, y1, z1 = cfg.input.pc_range
    xyz = np.concatenate([
        np.stack([g.uniform(x0 - 1, x1 + 1, n // 2), g.uniform(y0 - 1, y1 + 1, n // 2), g.normal(z0 + 2, 0.2, n // 2)], 1),
        g.uniform([x0, y0, z0 - 1], [x1, y1, z1 + 1], (n - n // 2, 3)),
    ])
    return np.column_stack([xyz, g.uniform(0, 255, n), g.uniform(0, 0.45, n)]).astype(np.float32)


def match_boxes(a_boxes, a_labels, b_boxes, b_labels, tol=1e-3):
    """Pair every box of a with a distinct box of b (same label, all parameters within tol,
    heading modulo 2 pi). Returns the number matched."""
    used = np.zeros(len(b_boxes), bool)
    matched = 0
    for box, lab in zip(a_boxes, a_labels, strict=True):
        d = np.abs(b_boxes[:, :-1] - box[:-1]).max(axis=1)
        dh = np.abs((b_boxes[:, -1] - box[-1] + np.pi) % (2 * np.pi) - np.pi)
        ok = (~used) & (b_labels == lab) & (np.maximum(d, dh) < tol)
        if ok.any():
            j = np.flatnonzero(ok)[np.argmin(np.maximum(d, dh)[ok])]
            used[j] = True
            matched += 1
    return matched


def chw_heads(heads):
    return {f"task{t}_{b}": np.ascontiguousarray(v.transpose(2, 0, 1)) for t, h in enumerate(heads) for b, v in h.items()}


def assert_dense_close(got, want, name, rel=1e-4):
    assert got.shape == want.shape, name
    scale = float(np.abs(want).max())
    assert scale > 0, name
    err = float(np.abs(got - want).max())
    assert err <= rel * scale, f"{name}: max |diff| {err:.3g} > {rel:g} x abs-max {scale:.3g}"


def check_post_equal(cfg, heads, tmp_path, tag):
    """Decode + NMS on identical inputs (our head outputs) through both implementations."""
    heads_path = tmp_path / f"heads_{tag}.npz"
    np.savez(heads_path, **chw_heads(heads))
    out_path = tmp_path / f"post_{tag}.npz"
    run_oracle("torch", "torch_runner.py", "post", tmp_path / "cfg.json", heads_path, out_path)
    ref = np.load(out_path)
    offsets = cfg.task_label_offsets()
    for t, raw in enumerate(heads):
        sel = postprocess_task(decode_task(raw, cfg, t), cfg, t)
        np.testing.assert_array_equal(np.flatnonzero(sel.mask), ref[f"task{t}_cells"], err_msg=f"task {t} mask")
        np.testing.assert_allclose(sel.boxes, ref[f"task{t}_pre_boxes"], rtol=1e-6, atol=1e-6, err_msg=f"task {t} boxes")
        np.testing.assert_allclose(sel.scores, ref[f"task{t}_pre_scores"], rtol=1e-6, atol=0, err_msg=f"task {t} scores")
        np.testing.assert_array_equal(sel.labels + offsets[t], ref[f"task{t}_pre_labels"])
        np.testing.assert_array_equal(sel.keep, ref[f"task{t}_keep"], err_msg=f"task {t} keep")
    det, _ = postprocess(heads, cfg)
    np.testing.assert_allclose(det.boxes, ref["boxes"], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(det.labels, ref["labels"])
    return det


def run_parity(cfg, tmp_path, n_points, seed=3):
    (tmp_path / "cfg.json").write_text(json.dumps(cfg.to_dict()))
    pts = cloud(cfg, n_points, seed)
    np.save(tmp_path / "points.npy", pts)
    ckpts = {}
    for form, fmt in (("train", "zip"), ("deploy", "legacy"), ("train", "legacy"), ("deploy", "zip")):
        path = tmp_path / f"{form}_{fmt}.pth"
        run_oracle("torch", "torch_runner.py", "make-checkpoint", tmp_path / "cfg.json", path, "--form", form, "--format", fmt, "--seed", "11")
        ckpts[form, fmt] = path
    refs = {}
    for form in ("train", "deploy"):
        out = tmp_path / f"ref_{form}.npz"
        run_oracle("torch", "torch_runner.py", "forward", tmp_path / "cfg.json", ckpts[form, "zip" if form == "train" else "legacy"], pts_path := tmp_path / "points.npy", out, "--threads", "2")
        assert pts_path.exists()
        refs[form] = np.load(out)
    fused = {k: load_model_weights(p, cfg) for k, p in ckpts.items()}
    # zip and legacy files of one form hold the same tensors
    for form in ("train", "deploy"):
        for key, arr in fused[form, "zip"].items():
            np.testing.assert_array_equal(arr, fused[form, "legacy"][key], err_msg=key)
    results = {}
    for form in ("train", "deploy"):
        for algo in CONV_ALGOS:
            net = FastPillarsNet(cfg, fused[form, "zip"], conv_algo=algo)
            res = net.forward(pts, net.tap_names())
            ref = refs[form]
            scale = float(np.abs(ref["canvas"]).max())
            assert np.abs(res.taps["canvas"] - ref["canvas"]).max() <= 1e-6 * max(scale, 1.0), "canvas"
            for name in DENSE_TAPS:
                tap = {"x_conv4": f"x_{cfg.backbone.stages[-2].name}", "x_conv5": f"x_{cfg.backbone.stages[-1].name}"}.get(name, name)
                assert_dense_close(res.taps[tap], ref[name], f"{form} {algo} {name}")
            for name, arr in chw_heads(res.heads).items():
                assert_dense_close(arr, ref[name], f"{form} {algo} {name}")
            det = check_post_equal(cfg, res.heads, tmp_path, f"{form}_{algo}")
            assert len(det) > 0
            matched = match_boxes(det.boxes, det.labels, ref["boxes"], ref["labels"])
            assert matched >= len(ref["boxes"]) - 1 and len(det) >= len(ref["boxes"]) - 1, f"{form} {algo}: {matched}/{len(ref['boxes'])} boxes matched"
            if algo == "auto":
                results[form] = (res, det)
    # train form and deploy form give the same outputs
    (rt, dt), (rd, dd) = results["train"], results["deploy"]
    for name, arr in chw_heads(rt.heads).items():
        assert_dense_close(chw_heads(rd.heads)[name], arr, f"train vs deploy {name}")
    assert match_boxes(dt.boxes, dt.labels, dd.boxes, dd.labels) >= len(dd) - 1
    return results


@pytest.mark.slow  # ~12 torch starts; the default tier keeps test_parity_tiny_waymo_class_specific
def test_parity_tiny_config_all_checkpoint_forms(tmp_path):
    run_parity(load_config("tiny"), tmp_path, 30000)


def test_parity_tiny_waymo_class_specific(tmp_path):
    cfg = load_config("tiny_waymo")
    (tmp_path / "cfg.json").write_text(json.dumps(cfg.to_dict()))
    pts = cloud(cfg, 20000, 5)[:, : cfg.input.num_point_features]
    np.save(tmp_path / "points.npy", pts)
    ck = tmp_path / "deploy.pth"
    run_oracle("torch", "torch_runner.py", "make-checkpoint", tmp_path / "cfg.json", ck, "--form", "deploy", "--seed", "4",
               "--forward", tmp_path / "points.npy", tmp_path / "ref.npz")
    ref = np.load(tmp_path / "ref.npz")
    fused = load_model_weights(ck, cfg)
    for algo in CONV_ALGOS:
        net = FastPillarsNet(cfg, fused, conv_algo=algo)
        res = net.forward(pts)
        for name, arr in chw_heads(res.heads).items():
            assert_dense_close(arr, ref[name], f"{algo} {name}")
        det = check_post_equal(cfg, res.heads, tmp_path, f"waymo_{algo}")
        assert det.boxes.shape[1] == 7
        assert match_boxes(det.boxes, det.labels, ref["boxes"], ref["labels"]) >= len(ref["boxes"]) - 1, algo


def _conv_plan(net) -> list[tuple[str, int]]:
    """(algorithm, Winograd tile) of every 3x3 conv layer of ``net``, in attribute order."""
    from fpeval.model.network import Conv3x3

    found: list[tuple[str, int]] = []

    def walk(obj, depth: int) -> None:
        if isinstance(obj, Conv3x3):
            found.append((obj.algo, int(getattr(obj.weights, "m", 0))))
        elif isinstance(obj, (list, tuple)) and depth < 6:
            for item in obj:
                walk(item, depth + 1)
        elif isinstance(obj, dict) and depth < 6:
            for item in obj.values():
                walk(item, depth + 1)

    for value in vars(net).values():
        walk(value, 0)
    assert found, "no 3x3 conv layers found"
    return found


@pytest.mark.slow  # builds the full-size configs (44 s at load 12.5)
def test_auto_is_winograd_on_the_full_size_configs_and_mixed_on_tiny():
    from tests.test_model_forward import random_fused

    for name in ("nuscenes_fastpillars_6631", "waymo_fastpillars_6631"):
        cfg = load_config(name)
        fused = random_fused(cfg)
        assert _conv_plan(FastPillarsNet(cfg, fused, conv_algo="auto")) == _conv_plan(FastPillarsNet(cfg, fused, conv_algo="winograd"))
    tiny = load_config("tiny")
    fused = random_fused(tiny)
    assert _conv_plan(FastPillarsNet(tiny, fused, conv_algo="auto")) != _conv_plan(FastPillarsNet(tiny, fused, conv_algo="winograd"))


def run_full_parity(cfg, tmp_path, min_match):
    """A full-size config (train-form checkpoint, 250 k points) against the torch forward with
    every conv algorithm: dense taps and heads within 1e-4 of abs-max, decode / NMS equal."""
    (tmp_path / "cfg.json").write_text(json.dumps(cfg.to_dict()))
    pts = cloud(cfg, 250_000, 7)[:, : cfg.input.num_point_features]
    np.save(tmp_path / "points.npy", pts)
    ck = tmp_path / "train.pth"
    run_oracle("torch", "torch_runner.py", "make-checkpoint", tmp_path / "cfg.json", ck, "--form", "train", "--seed", "2", "--threads", "2",
               "--forward", tmp_path / "points.npy", tmp_path / "ref.npz")
    ref = np.load(tmp_path / "ref.npz")
    fused = load_model_weights(ck, cfg)
    stage = {"x_conv4": f"x_{cfg.backbone.stages[-2].name}", "x_conv5": f"x_{cfg.backbone.stages[-1].name}"}
    # auto picks per layer; where it picks Winograd for every layer (both full-size configs: every
    # map is >= 90 cells) it is the winograd run, layer for layer, so that run stands for both
    plans = {a: _conv_plan(FastPillarsNet(cfg, fused, conv_algo=a)) for a in CONV_ALGOS}
    algos = [a for a in CONV_ALGOS if not (a == "auto" and plans["auto"] == plans["winograd"])]
    for algo in algos:
        net = FastPillarsNet(cfg, fused, conv_algo=algo)
        res = net.forward(pts, ["canvas", *stage.values(), "neck"])
        assert np.abs(res.taps["canvas"] - ref["canvas"]).max() <= 1e-6 * max(float(np.abs(ref["canvas"]).max()), 1.0)
        for name in DENSE_TAPS:
            assert_dense_close(res.taps[stage.get(name, name)], ref[name], f"{algo} {name}")
        for name, arr in chw_heads(res.heads).items():
            assert_dense_close(arr, ref[name], f"{algo} {name}")
        det = check_post_equal(cfg, res.heads, tmp_path, f"full_{algo}")
        assert match_boxes(det.boxes, det.labels, ref["boxes"], ref["labels"]) >= min_match(len(ref["boxes"])), algo
        del res, net


@pytest.mark.slow
def test_parity_full_nuscenes_config(tmp_path):
    run_full_parity(load_config("nuscenes_fastpillars_6631"), tmp_path, lambda n: n - 2)


@pytest.mark.slow
def test_parity_full_waymo_config(tmp_path):
    # the floor: at least 99 % of the final boxes match
    run_full_parity(load_config("waymo_fastpillars_6631"), tmp_path, lambda n: int(np.ceil(0.99 * n)))
