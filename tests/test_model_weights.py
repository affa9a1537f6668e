"""Model config, torch-free checkpoint reading, BN folding / RepVGG re-parameterisation, model.npz."""

from __future__ import annotations

import json
import os
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest
import shapely.affinity
import shapely.geometry

from fpeval.errors import FpevalError, InputError
from fpeval.model.checkpoint import LEGACY_MAGIC_NUMBER, CheckpointError, read_state_dict
from fpeval.model.config import config_from_dict, load_config, shipped_configs
from fpeval.model.fusion import (
    fuse_state_dict,
    fused_key_shapes,
    neck_layers,
    rep_units,
    source_key_shapes,
)
from fpeval.model.weights_npz import export_fused, is_fused_npz, load_fused_npz, load_model_weights
from tests.cli import CliResult, invoke
from tests.oracles import run_oracle

KEYS_FILE = Path(__file__).parent / "data" / "fastpillars_state_dict_keys.txt"


# --------------------------------------------------------------------------------------------
# plain-NumPy twins (direct, unfused computation)
# --------------------------------------------------------------------------------------------


def conv2d_direct(x: np.ndarray, w: np.ndarray, b: np.ndarray | None, stride: int, pad: int) -> np.ndarray:
    """x (Ci, H, W), w (Co, Ci, k, k) -> (Co, Ho, Wo), float64 loop over taps."""
    ci, h, wd = x.shape
    co, _, k, _ = w.shape
    xp = np.pad(x.astype(np.float64), ((0, 0), (pad, pad), (pad, pad)))
    ho = (h + 2 * pad - k) // stride + 1
    wo = (wd + 2 * pad - k) // stride + 1
    out = np.zeros((co, ho, wo))
    for dy in range(k):
        for dx in range(k):
            patch = xp[:, dy:dy + stride * ho:stride, dx:dx + stride * wo:stride]
            out += np.einsum("oc,chw->ohw", w[:, :, dy, dx].astype(np.float64), patch)
    if b is not None:
        out += b.astype(np.float64)[:, None, None]
    return out


def conv_transpose2x2_direct(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """out[o, 2i+a, 2j+b] = sum_c x[c, i, j] * w[c, o, a, b]."""
    ci, h, wd = x.shape
    co = w.shape[1]
    out = np.zeros((co, 2 * h, 2 * wd))
    for a in range(2):
        for b in range(2):
            out[:, a::2, b::2] = np.einsum("co,chw->ohw", w[:, :, a, b].astype(np.float64), x.astype(np.float64))
    return out


def bn_direct(x: np.ndarray, sd: dict, prefix: str, eps: float) -> np.ndarray:
    shape = (-1,) + (1,) * (x.ndim - 1)
    g, b = sd[f"{prefix}.weight"].astype(np.float64), sd[f"{prefix}.bias"].astype(np.float64)
    m, v = sd[f"{prefix}.running_mean"].astype(np.float64), sd[f"{prefix}.running_var"].astype(np.float64)
    return (x - m.reshape(shape)) / np.sqrt(v.reshape(shape) + eps) * g.reshape(shape) + b.reshape(shape)


def random_state_dict(cfg, seed: int = 0, deploy: bool = False) -> dict[str, np.ndarray]:
    """A NumPy-only official-layout state dict with non-trivial BN statistics."""
    g = np.random.default_rng(seed)
    units = {u.prefix for u in rep_units(cfg)} if deploy else None
    sd = {}
    for k, shape in source_key_shapes(cfg, units).items():
        if k.endswith("running_var"):
            a = g.uniform(0.2, 3.0, shape)
        elif k.endswith("running_mean"):
            a = g.normal(0, 0.5, shape)
        elif k.endswith(".bias"):
            a = g.normal(1.0, 0.2, shape)
        elif len(shape) == 1:  # BN gamma
            a = g.uniform(0.5, 1.5, shape) * np.where(g.uniform(size=shape) < 0.1, -1, 1)
        else:
            a = g.normal(0, np.sqrt(2.0 / np.prod(shape[1:])), shape)
        sd[k] = a.astype(np.float32)
        if k.endswith("running_var"):
            sd[k.replace("running_var", "num_batches_tracked")] = np.array(7, np.int64)
    return sd


# --------------------------------------------------------------------------------------------
# config
# --------------------------------------------------------------------------------------------


def test_shipped_configs_round_trip():
    names = set(shipped_configs())
    assert {"nuscenes_fastpillars_6631", "waymo_fastpillars_6631", "tiny"} <= names
    for name in names:
        cfg = load_config(name)
        assert config_from_dict(json.loads(cfg.to_json())) == cfg


def test_nuscenes_config_is_the_released_model():
    cfg = load_config("nuscenes_fastpillars_6631")
    assert cfg.input.grid_shape == (720, 720)
    assert cfg.input.mape_in_features == 8
    assert cfg.input.pillar_center_z == 4.0
    assert [s.blocks for s in cfg.backbone.stages] == [6, 6, 3, 1]
    assert cfg.stage_shapes()["x_conv5"] == (512, 90, 90)
    assert cfg.head_shape == (180, 180)
    assert len(rep_units(cfg)) == 36
    assert sum(u.has_identity for u in rep_units(cfg)) == 33
    assert cfg.class_names == ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier",
                               "motorcycle", "bicycle", "pedestrian", "traffic_cone")
    assert cfg.task_label_offsets() == (0, 1, 3, 5, 6, 8)
    assert cfg.head.box_dim == 9 and cfg.head.shared_bn_eps == 1e-5 and cfg.backbone.bn_eps == 1e-3
    post = cfg.task_post(1)
    assert post.pre_max_size == (1000, 1000) and post.post_max_size == (83, 83)
    assert post.iou_threshold == (0.2, 0.2) and post.rectifier == (0.5, 0.5) and not post.class_specific
    assert cfg.test.score_threshold == 0.1
    assert cfg.test.post_center_range == (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)


def test_waymo_config_is_the_paper_appendix():
    cfg = load_config("waymo_fastpillars_6631")
    assert cfg.input.grid_shape == (752, 752) and cfg.head_shape == (188, 188)
    assert cfg.input.pc_range == (-75.2, -75.2, -2.0, 75.2, 75.2, 4.0) and cfg.input.pillar_center_z == 3.0
    assert cfg.class_names == ("VEHICLE", "PEDESTRIAN", "CYCLIST") and cfg.head.box_dim == 7
    post = cfg.task_post(0)
    assert post.class_specific
    assert post.iou_threshold == (0.8, 0.55, 0.55)
    assert post.rectifier == (0.68, 0.71, 0.65)


def _tiny_doc() -> dict:
    return load_config("tiny").to_dict()


@pytest.mark.parametrize(
    ("edit", "key", "problem"),
    [
        (lambda d: d["neck"].update(bogus=1), "neck.bogus", "unknown key"),
        (lambda d: d.update(extra={}), "extra", "unknown key"),
        (lambda d: d["backbone"]["stages"][1].update(depth=3), "backbone.stages[1].depth", "unknown key"),
        (lambda d: d["head"]["branches"].update(foo=2), "head.branches.foo", "unknown key"),
        (lambda d: d["input"].pop("pillar_size"), "input.pillar_size", "missing key"),
        (lambda d: d["head"]["branches"].pop("rot"), "head.branches.rot", "missing branch"),
        (lambda d: d["head"]["branches"].update(dim=4), "head.branches.dim", "must have 3 channels"),
        (lambda d: d["test"].update(rectifier=[0.5, 0.5, 0.5]), "test.rectifier", "class_specific"),
        (lambda d: d["test"]["nms"].update(pre_max_size=[1, 2]), "test.nms.pre_max_size", "one entry per class"),
        (lambda d: d["input"].update(pillar_size=0.17), "input.pillar_size", "whole number of pillars"),
        (lambda d: d["head"]["tasks"][0].update(stride=4), "head.tasks[0].stride", "head map"),
        (lambda d: d["backbone"]["stages"][0].update(channels=-3), "backbone.stages[0].channels", ">= 1"),
        (lambda d: d["backbone"]["stages"][3].update(stride=1), "backbone.stages[3].stride", "stride 2"),
    ],
)
def test_config_errors_name_file_and_key(tmp_path, edit, key, problem):
    import yaml

    doc = _tiny_doc()
    edit(doc)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(InputError) as exc:
        load_config(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}: {key}: ") and problem in msg and "\n" not in msg


def test_config_yaml_syntax_and_missing_file(tmp_path):
    bad = tmp_path / "broken.yaml"
    bad.write_text("name: x\ninput: [unclosed\n")
    with pytest.raises(InputError, match=r"broken.yaml: line \d+: invalid YAML"):
        load_config(bad)
    with pytest.raises(InputError, match="no such config file"):
        load_config(tmp_path / "nope.yaml")


# --------------------------------------------------------------------------------------------
# key lists against the spec's listing of the official state dict
# --------------------------------------------------------------------------------------------


def _spec_sections() -> dict[str, dict[str, tuple[int, ...]]]:
    sections: dict[str, dict[str, tuple[int, ...]]] = {}
    cur = None
    for line in KEYS_FILE.read_text().splitlines():
        if line.startswith(("# TRAIN", "# DEPLOY")):
            cur = sections.setdefault("train" if "TRAIN" in line else "deploy", {})
            continue
        if line.startswith("#") or not line.strip() or cur is None:
            continue
        key, _dtype, shape = line.split("\t")
        cur[key] = tuple(json.loads(shape))
    return sections


def test_source_keys_match_the_official_state_dict_listing():
    cfg = load_config("nuscenes_fastpillars_6631")
    spec = _spec_sections()
    assert len(spec["train"]) == 1074 and len(spec["deploy"]) == 549
    for form, units in (("train", None), ("deploy", {u.prefix for u in rep_units(cfg)})):
        want = {k: s for k, s in spec[form].items() if not k.endswith("num_batches_tracked")}
        assert source_key_shapes(cfg, units) == want


def test_fused_keys_are_the_deploy_listing_minus_batchnorms():
    cfg = load_config("nuscenes_fastpillars_6631")
    deploy = _spec_sections()["deploy"]
    bn_modules = {k.rsplit(".", 1)[0] for k in deploy if k.endswith("running_var")}
    want = {k: s for k, s in deploy.items() if k.rsplit(".", 1)[0] not in bn_modules}
    # the BN-folded convs gain a bias (the neck convs and the MAPE Linear had none)
    fused = fused_key_shapes(cfg)
    assert {k: s for k, s in fused.items() if k in want} == want
    added = set(fused) - set(want)
    assert all(k.endswith(".bias") and k.replace(".bias", ".weight") in want for k in added)
    assert len(fused) == 274
    assert fused["neck.deblock_5.0.weight"] == (256, 128, 2, 2) and fused["neck.deblock_5.0.bias"] == (128,)
    assert fused["backbone.pillar_pooling1.shared_mlps.0.bias"] == (64,)


# --------------------------------------------------------------------------------------------
# fusion against direct computation of the unfused layers
# --------------------------------------------------------------------------------------------


def test_repvgg_reparam_equals_three_branches():
    cfg = load_config("tiny")
    sd = random_state_dict(cfg, seed=3)
    fused = fuse_state_dict(sd, cfg)
    g = np.random.default_rng(4)
    eps = cfg.backbone.bn_eps
    checked_identity = checked_stride2 = 0
    for u in rep_units(cfg):
        x = g.normal(0, 1, (u.in_channels, 9, 11)).astype(np.float32)
        p = u.prefix
        y = bn_direct(conv2d_direct(x, sd[f"{p}.rbr_dense.conv.weight"], None, u.stride, 1), sd, f"{p}.rbr_dense.bn", eps)
        y += bn_direct(conv2d_direct(x, sd[f"{p}.rbr_1x1.conv.weight"], None, u.stride, 0), sd, f"{p}.rbr_1x1.bn", eps)
        if u.has_identity:
            y += bn_direct(x.astype(np.float64), sd, f"{p}.rbr_identity", eps)
            checked_identity += 1
        if u.stride == 2:
            checked_stride2 += 1
        z = conv2d_direct(x, fused[f"{p}.rbr_reparam.weight"], fused[f"{p}.rbr_reparam.bias"], u.stride, 1)
        assert z.shape == y.shape
        np.testing.assert_allclose(z, y, rtol=0, atol=2e-5 * np.abs(y).max())
    assert checked_identity == 9 and checked_stride2 == 3


def test_bn_folding_equals_conv_then_bn():
    cfg = load_config("tiny")
    sd = random_state_dict(cfg, seed=5)
    fused = fuse_state_dict(sd, cfg)
    g = np.random.default_rng(6)
    # MAPE Linear + BN1d
    p = "backbone.pillar_pooling1.shared_mlps"
    x = g.normal(0, 3, (50, cfg.input.mape_in_features)).astype(np.float32)
    want = bn_direct((x.astype(np.float64) @ sd[f"{p}.0.weight"].T.astype(np.float64)).T, sd, f"{p}.1", cfg.mape.bn_eps).T
    got = x.astype(np.float64) @ fused[f"{p}.0.weight"].T.astype(np.float64) + fused[f"{p}.0.bias"]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5 * np.abs(want).max())
    # neck convs (no bias) and the transposed conv
    for layers in neck_layers(cfg).values():
        for layer in layers:
            cin = layer.weight_shape[1 - layer.out_axis]
            x = g.normal(0, 1, (cin, 6, 7)).astype(np.float32)
            w = sd[f"{layer.key}.weight"]
            if layer.out_axis == 1:
                raw, folded = conv_transpose2x2_direct(x, w), conv_transpose2x2_direct(x, fused[f"{layer.key}.weight"])
            else:
                raw, folded = conv2d_direct(x, w, None, 1, 1), conv2d_direct(x, fused[f"{layer.key}.weight"], None, 1, 1)
            want = bn_direct(raw, sd, layer.bn, cfg.neck.bn_eps)
            got = folded + fused[f"{layer.key}.bias"].astype(np.float64)[:, None, None]
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-5 * np.abs(want).max())
    # head convs (with bias, eps 1e-5)
    for key, bn in (("bbox_head.shared_conv.0", "bbox_head.shared_conv.1"), ("bbox_head.tasks.1.hm.0", "bbox_head.tasks.1.hm.1")):
        cin = sd[f"{key}.weight"].shape[1]
        x = g.normal(0, 1, (cin, 5, 5)).astype(np.float32)
        want = bn_direct(conv2d_direct(x, sd[f"{key}.weight"], sd[f"{key}.bias"], 1, 1), sd, bn, 1e-5)
        got = conv2d_direct(x, fused[f"{key}.weight"], fused[f"{key}.bias"], 1, 1)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-5 * np.abs(want).max())
    # the final head convs are copied unchanged
    assert np.array_equal(fused["bbox_head.tasks.0.reg.3.weight"], sd["bbox_head.tasks.0.reg.3.weight"])


def test_head_eps_matters():
    """Folding the head BN with eps 1e-3 instead of 1e-5 would be a visible error: guard it."""
    cfg = load_config("tiny")
    sd = random_state_dict(cfg, seed=8)
    for k in sd:
        if k.startswith("bbox_head.shared_conv.1.running_var"):
            sd[k] = np.full_like(sd[k], 0.01)
    fused = fuse_state_dict(sd, cfg)
    g = sd["bbox_head.shared_conv.1.weight"].astype(np.float64)
    assert np.allclose(fused["bbox_head.shared_conv.0.weight"][:, 0, 0, 0],
                       sd["bbox_head.shared_conv.0.weight"][:, 0, 0, 0] * g / np.sqrt(0.01 + 1e-5), rtol=1e-6)


def test_state_dict_problems_are_named():
    cfg = load_config("tiny")
    sd = random_state_dict(cfg)
    missing = dict(sd)
    del missing["neck.block_4.4.weight"]
    with pytest.raises(CheckpointError, match=r"ck.pth: 1 missing keys: neck.block_4.4.weight \(is 'tiny'"):
        fuse_state_dict(missing, cfg, "ck.pth")
    extra = dict(sd, **{"bbox_head.tasks.2.hm.0.weight": np.zeros(3, np.float32)})
    with pytest.raises(CheckpointError, match=r"1 unexpected keys: bbox_head.tasks.2.hm.0.weight"):
        fuse_state_dict(extra, cfg, "ck.pth")
    wrong = dict(sd, **{"neck.deblock_5.0.weight": np.zeros((32, 16, 3, 3), np.float32)})
    with pytest.raises(CheckpointError, match=r"neck.deblock_5.0.weight: shape \(32, 16, 3, 3\) but config 'tiny' expects \(32, 16, 2, 2\)"):
        fuse_state_dict(wrong, cfg, "ck.pth")
    # a nuScenes-sized config on a tiny state dict: one line naming the first mismatch
    with pytest.raises(CheckpointError) as exc:
        fuse_state_dict(sd, load_config("nuscenes_fastpillars_6631"), "ck.pth")
    assert "shape mismatches in all" in str(exc.value) and "\n" not in str(exc.value)


def test_deploy_form_and_mixed_forms():
    cfg = load_config("tiny")
    train = random_state_dict(cfg, seed=9)
    fused = fuse_state_dict(train, cfg)
    deploy = random_state_dict(cfg, seed=9, deploy=True)
    for k in list(deploy):
        if ".rbr_reparam." in k:
            deploy[k] = fused[k]
        elif k in train:
            deploy[k] = train[k]
    assert all(np.array_equal(a, fused[k]) for k, a in fuse_state_dict(deploy, cfg).items())
    # one unit in deploy form, the rest in train form
    u = rep_units(cfg)[2].prefix
    mixed = {k: v for k, v in train.items() if not k.startswith(u + ".")}
    mixed[f"{u}.rbr_reparam.weight"] = fused[f"{u}.rbr_reparam.weight"]
    mixed[f"{u}.rbr_reparam.bias"] = fused[f"{u}.rbr_reparam.bias"]
    assert all(np.array_equal(a, fused[k]) for k, a in fuse_state_dict(mixed, cfg).items())


# --------------------------------------------------------------------------------------------
# container reading without torch: hand-made pickles
# --------------------------------------------------------------------------------------------


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _zip_with_pickle(path: Path, payload: bytes) -> None:
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", payload)
        zf.writestr("archive/version", "3\n")


def _legacy_with_pickle(path: Path, payload: bytes) -> None:
    with open(path, "wb") as f:
        for obj in (LEGACY_MAGIC_NUMBER, 1001, {"protocol_version": 1001, "little_endian": True}):
            pickle.dump(obj, f, protocol=2)
        f.write(payload)


@pytest.mark.parametrize("container", ["zip", "legacy"])
def test_malicious_pickle_is_refused_unexecuted(tmp_path, container):
    marker = tmp_path / "pwned"
    payload = pickle.dumps({"meta": {}, "state_dict": {}, "optimizer": _Evil(marker)}, protocol=2)
    ck = tmp_path / "evil.pth"
    (_zip_with_pickle if container == "zip" else _legacy_with_pickle)(ck, payload)
    with pytest.raises(CheckpointError, match=r"refused: the pickle references the global '(posix|os)\.system'"):
        read_state_dict(ck)
    assert not marker.exists()


@pytest.mark.parametrize("global_name", ["builtins.eval", "torch.load", "numpy.load", "subprocess.Popen", "torch._utils._rebuild_device_tensor_from_numpy"])
def test_other_globals_are_refused_by_name(tmp_path, global_name):
    module, name = global_name.rsplit(".", 1)
    payload = b"\x80\x02c" + module.encode() + b"\n" + name.encode() + b"\n)R."
    ck = tmp_path / "g.pth"
    _zip_with_pickle(ck, payload)
    with pytest.raises(CheckpointError, match=f"'{global_name}'"):
        read_state_dict(ck)


def test_not_a_checkpoint_and_truncated_files(tmp_path):
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"hello world, not a checkpoint")
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        read_state_dict(garbage)
    zf = tmp_path / "other.zip"
    with zipfile.ZipFile(zf, "w") as z:
        z.writestr("readme.txt", "hi")
    with pytest.raises(CheckpointError, match="no '<archive>/data.pkl'"):
        read_state_dict(zf)
    good = tmp_path / "good.pth"
    _zip_with_pickle(good, pickle.dumps({"state_dict": {}}, protocol=2))
    trunc = tmp_path / "trunc.pth"
    trunc.write_bytes(good.read_bytes()[:60])
    with pytest.raises(CheckpointError, match="truncated or corrupt zip"):
        read_state_dict(trunc)
    with pytest.raises(CheckpointError, match="no state dict"):
        read_state_dict(good)
    with pytest.raises(CheckpointError, match="no such file"):
        read_state_dict(tmp_path / "missing.pth")


# --------------------------------------------------------------------------------------------
# model.npz
# --------------------------------------------------------------------------------------------


def test_model_npz_round_trip(tmp_path):
    cfg = load_config("tiny")
    fused = fuse_state_dict(random_state_dict(cfg, seed=11), cfg)
    out = tmp_path / "model.npz"
    export_fused(out, fused, cfg, source="x.pth")
    assert is_fused_npz(out)
    back, cfg2 = load_fused_npz(out)
    assert cfg2 == cfg and list(back) == list(fused_key_shapes(cfg))
    assert all(np.array_equal(back[k], fused[k]) and back[k].dtype == np.float32 for k in fused)
    # needs only numpy, no pickle
    with np.load(out, allow_pickle=False) as z:
        meta = json.loads(str(z["__fpeval_meta__"][()]))
        assert meta["config"]["name"] == "tiny" and z["neck.deblock_5.0.weight"].shape == (32, 16, 2, 2)
    # other test settings are fine; another architecture is not
    doc = cfg.to_dict()
    doc["test"]["score_threshold"] = 0.3
    assert load_model_weights(out, config_from_dict(doc)).keys() == fused.keys()
    with pytest.raises(CheckpointError, match="exported for config 'tiny', which does not fit config 'nuscenes_fastpillars_6631'"):
        load_model_weights(out, load_config("nuscenes_fastpillars_6631"))
    doc = cfg.to_dict()
    doc["input"]["pc_range"] = [-4.8, -4.8, -5.0, 4.8, 4.8, 3.0]
    doc["test"]["decode_origin"] = [-4.8, -4.8]
    with pytest.raises(CheckpointError, match="'input' section differs"):
        load_model_weights(out, config_from_dict(doc))


def test_model_npz_wrong_shapes_refused(tmp_path):
    cfg = load_config("tiny")
    fused = fuse_state_dict(random_state_dict(cfg), cfg)
    fused["neck.block_4.1.weight"] = np.zeros((3, 3), np.float32)
    with pytest.raises(CheckpointError, match=r"neck.block_4.1.weight: shape \(3, 3\)"):
        export_fused(tmp_path / "m.npz", fused, cfg)
    assert not (tmp_path / "m.npz").exists()


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def _cli(*args: str) -> CliResult:
    return invoke(*args)


def test_cli_export_weights_errors_are_one_line(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pth"
    _zip_with_pickle(evil, pickle.dumps({"state_dict": _Evil(marker)}, protocol=2))
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"\x00" * 100)
    yaml_bad = tmp_path / "bad.yaml"
    yaml_bad.write_text((Path(shipped_configs()["tiny"]).read_text()).replace("name: tiny", "name: tiny\nwidth: 3"))
    cases = [
        ([str(evil), "--config", "tiny"], "refused"),
        ([str(garbage), "--config", "tiny"], "not a checkpoint"),
        ([str(tmp_path / "none.pth"), "--config", "tiny"], "no such file"),
        ([str(garbage), "--config", str(yaml_bad)], "width: unknown key"),
    ]
    for args, text in cases:
        out = tmp_path / "model.npz"
        proc = _cli("export-weights", *args, "-o", str(out))
        assert proc.returncode == 1, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("fpeval: error: ") and text in lines[0], proc.stderr
        assert not out.exists()
    assert not marker.exists()


def test_cli_export_weights_from_npz(tmp_path):
    cfg = load_config("tiny")
    src = tmp_path / "src.npz"
    export_fused(src, fuse_state_dict(random_state_dict(cfg), cfg), cfg)
    proc = _cli("export-weights", str(src), "--config", "tiny", "-o", str(tmp_path / "again.npz"), "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["config"] == "tiny" and doc["layers"] == len(fused_key_shapes(cfg)) // 2


# --------------------------------------------------------------------------------------------
# torch-saved checkpoints (oracle)
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def torch_checkpoints(tmp_path_factory):
    """tiny config: train/zip (+ torch's state dict), deploy/legacy, train/legacy with 'module.', deploy/zip."""
    d = tmp_path_factory.mktemp("ckpt")
    cfg_json = d / "tiny.json"
    cfg_json.write_text(load_config("tiny").to_json())
    made = {}
    variants = []
    for name, form, fmt, extra in (("train_zip", "train", "zip", ""), ("deploy_legacy", "deploy", "legacy", ""),
                                   ("train_legacy_module", "train", "legacy", ":module"),
                                   ("deploy_zip", "deploy", "zip", "")):
        ck, dump = d / f"{name}.pth", d / f"{name}_sd.npz"
        made[name] = (ck, dump)
        variants += ["--also", f"{form}:{fmt}:{ck}{extra}:dump={dump}"]
    first = d / "first.pth"
    run_oracle("torch", "torch_runner.py", "make-checkpoint", cfg_json, first, "--seed", "21", *variants)
    return made


@pytest.mark.oracle
def test_torch_checkpoints_read_exactly(torch_checkpoints):
    for name, (ck, dump) in torch_checkpoints.items():
        sd = read_state_dict(ck)
        with np.load(dump) as ref:
            want = {(k[7:] if k.startswith("module.") else k): ref[k] for k in ref.files}
        assert list(sd) == list(want), name
        for k, a in want.items():
            assert sd[k].dtype == a.dtype and sd[k].shape == a.shape and np.array_equal(sd[k], a), (name, k)
        if "train" in name:
            assert sd["backbone.conv2.0.conv1.rbr_identity.num_batches_tracked"].dtype == np.int64
        with open(ck, "rb") as f:
            head = f.read(4)
        assert (head == b"PK\x03\x04") == name.endswith("zip")
    # and what torch.load itself reads from a legacy file with a 'module.' prefix
    ck = torch_checkpoints["train_legacy_module"][0]
    loaded = ck.with_suffix(".torchload.npz")
    run_oracle("torch", "torch_runner.py", "dump-state-dict", ck, loaded)
    sd = read_state_dict(ck)
    with np.load(loaded) as ref:
        assert all(k.startswith("module.") for k in ref.files)
        assert all(np.array_equal(sd[k[7:]], ref[k]) and sd[k[7:]].dtype == ref[k].dtype for k in ref.files)


@pytest.mark.oracle
def test_train_and_deploy_checkpoints_fuse_to_the_same_weights(torch_checkpoints, tmp_path):
    cfg = load_config("tiny")
    fused = {name: load_model_weights(ck, cfg) for name, (ck, _) in torch_checkpoints.items()}
    ref = fused["train_zip"]
    for name, f in fused.items():
        assert list(f) == list(fused_key_shapes(cfg))
        for k in ref:
            scale = max(float(np.abs(ref[k]).max()), 1e-30)
            # torch's CPU sqrt is not always correctly rounded: the official fusion in torch and
            # ours agree to an ulp or two
            assert float(np.abs(f[k] - ref[k]).max()) <= 1e-6 * scale, (name, k)
    # exported once, read back identically
    out = tmp_path / "m.npz"
    export_fused(out, ref, cfg)
    assert all(np.array_equal(a, ref[k]) for k, a in load_model_weights(out, cfg).items())


@pytest.mark.oracle
def test_wrong_config_for_a_torch_checkpoint(torch_checkpoints):
    ck = torch_checkpoints["train_zip"][0]
    with pytest.raises(CheckpointError, match="is 'tiny_waymo' the right config"):
        load_model_weights(ck, load_config("tiny_waymo"))


@pytest.mark.oracle
def test_truncated_torch_checkpoints(torch_checkpoints, tmp_path):
    for name in ("train_zip", "deploy_legacy"):
        data = torch_checkpoints[name][0].read_bytes()
        cut = tmp_path / f"{name}_cut.pth"
        cut.write_bytes(data[: len(data) // 2])
        with pytest.raises(CheckpointError, match="truncated"):
            read_state_dict(cut)


@pytest.mark.oracle
def test_oracle_module_tree_has_the_official_keys(tmp_path):
    cfg_json = tmp_path / "nusc.json"
    cfg_json.write_text(load_config("nuscenes_fastpillars_6631").to_json())
    spec = _spec_sections()
    run_oracle("torch", "torch_runner.py", "keys", cfg_json, tmp_path / "train.json", "--form", "train",
               "--deploy-out", tmp_path / "deploy.json")
    for form in ("train", "deploy"):
        out = tmp_path / f"{form}.json"
        got = {k: tuple(shape) for k, _dtype, shape in json.loads(out.read_text())}
        assert list(got) == list(spec[form]) and got == spec[form]


@pytest.mark.oracle
def test_oracle_bev_iou_matches_exact_geometry(tmp_path):
    """The oracle's kernel-style IoU equals the exact polygon IoU away from the 1 cm margin cases."""
    g = np.random.default_rng(0)
    n = 400
    a = np.zeros((n, 7), np.float32)
    b = np.zeros((n, 7), np.float32)
    for boxes in (a, b):
        boxes[:, :2] = g.uniform(-2, 2, (n, 2))
        boxes[:, 3:5] = g.uniform(0.5, 5, (n, 2))
        boxes[:, 5] = 1.5
        boxes[:, 6] = g.uniform(-np.pi, np.pi, n)
    b[:20] = a[:20]  # identical pairs: IoU 1
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    run_oracle("torch", "torch_runner.py", "iou", tmp_path / "a.npy", tmp_path / "b.npy", tmp_path / "iou.npy")
    got = np.load(tmp_path / "iou.npy")

    def poly(box):
        r = shapely.geometry.box(-box[3] / 2, -box[4] / 2, box[3] / 2, box[4] / 2)
        return shapely.affinity.translate(shapely.affinity.rotate(r, float(box[6]), use_radians=True), float(box[0]), float(box[1]))

    exact = np.array([poly(p).intersection(poly(q)).area / poly(p).union(poly(q)).area for p, q in zip(a, b, strict=True)])
    np.testing.assert_allclose(got[:20], 1.0, atol=1e-5)
    # exclude pairs where a corner lies within ~1 cm of the other box's edge (margin rule)
    assert float(np.abs(got - exact).max()) < 2e-3
    assert float(np.median(np.abs(got - exact))) < 1e-5


def test_errors_are_fpeval_errors():
    assert issubclass(CheckpointError, FpevalError)





# --------------------------------------------------------------------------------------------
# the oracle forward checked against the spec, piece by piece, in plain NumPy
# --------------------------------------------------------------------------------------------


def _edge_points(cfg, n: int = 6000, seed: int = 3) -> np.ndarray:
    g = np.random.default_rng(seed)
    x0, y0, z0, x1, y1, z1 = cfg.input.pc_range
    P = cfg.input.pillar_size
    pts = np.zeros((n, cfg.input.num_point_features), np.float32)
    pts[:, 0] = g.uniform(x0 - 2 * P, x1 + P, n)
    pts[:, 1] = g.uniform(y0 - 2 * P, y1 + P, n)
    pts[:, 2] = g.uniform(z0 - 2, z1 + 2, n)  # z outside the range is still encoded
    pts[:, 3] = g.uniform(0, 255, n)
    pts[:, 4:] = g.uniform(0, 0.5, (n, cfg.input.num_point_features - 4))
    pts[:80, 1] = g.uniform(y0 + 1, y1 - 1, 80)
    pts[:40, 0] = np.float32(x0) - np.float32(0.5 * P)  # -1 < cx < 0: kept in cell 0
    pts[40:80, 0] = np.float32(x1)  # cx == W: dropped
    pts[80:2000:7] = pts[81:2001:7]  # many points per pillar
    return pts


@pytest.mark.oracle
def test_oracle_forward_follows_the_spec(torch_checkpoints, tmp_path):
    cfg = load_config("tiny")
    cfg_json = tmp_path / "tiny.json"
    cfg_json.write_text(cfg.to_json())
    pts = _edge_points(cfg)
    np.save(tmp_path / "pts.npy", pts)
    ck, dump = torch_checkpoints["train_zip"]
    run_oracle("torch", "torch_runner.py", "forward", cfg_json, ck, tmp_path / "pts.npy", tmp_path / "out.npz")
    out = np.load(tmp_path / "out.npz")
    sd = dict(np.load(dump))
    f32 = np.float32
    x0, y0, z0, x1, y1, z1 = (f32(v) for v in cfg.input.pc_range)
    P = f32(cfg.input.pillar_size)
    H, W = cfg.input.grid_shape
    # pillarisation (section 1): truncation toward zero, x/y only, row-major ids, point order kept
    rel = pts[:, :3] - np.array([x0, y0, z0], f32)
    cx, cy = rel[:, 0] / P, rel[:, 1] / P
    ix, iy = np.trunc(cx).astype(np.int64), np.trunc(cy).astype(np.int64)
    valid = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    assert valid[:40].all() and not valid[40:80].any()
    rows = np.nonzero(valid)[0]
    flat = iy[rows] * W + ix[rows]
    assert np.array_equal(out["point_index"], rows)
    assert np.array_equal(out["pillar_flat"], np.unique(flat))
    assert np.array_equal(out["pillar_flat"][out["pillar_index"]], flat)
    cxm = (ix[rows].astype(f32) + f32(0.5)) * P
    cym = (iy[rows].astype(f32) + f32(0.5)) * P
    feats = np.concatenate([pts[rows], np.stack([rel[rows, 0] - cxm, rel[rows, 1] - cym,
                                                 rel[rows, 2] - f32(cfg.input.pillar_center_z)], 1)], 1)
    assert np.array_equal(out["point_features"], feats)
    # MAPE (section 2) in float64: attention sum + zero-clamped max, halved; canvas (section 3)
    p = "backbone.pillar_pooling1"
    f = bn_direct((feats.astype(np.float64) @ sd[f"{p}.shared_mlps.0.weight"].T.astype(np.float64)).T, sd,
                  f"{p}.shared_mlps.1", 1e-3).T
    f = np.where(f > 0, f, 0.01 * f)
    s = f @ sd[f"{p}.score_fn.0.weight"].T.astype(np.float64) + sd[f"{p}.score_fn.0.bias"]
    s = np.where(s > 0, s, 0.01 * s)
    pid = out["pillar_index"]
    M = len(out["pillar_flat"])
    smax = np.full((M, s.shape[1]), -np.inf)
    np.maximum.at(smax, pid, s)
    e = np.exp(s - smax[pid])
    den = np.zeros_like(smax)
    np.add.at(den, pid, e)
    att = np.zeros_like(smax)
    np.add.at(att, pid, e / den[pid] * f)
    mx = np.zeros_like(smax)
    np.maximum.at(mx, pid, f)
    pillar = (att + mx) / 2
    canvas = out["canvas"].reshape(cfg.mape.channels, -1)
    np.testing.assert_allclose(canvas[:, out["pillar_flat"]].T, pillar, rtol=0, atol=1e-5 * np.abs(pillar).max())
    empty = np.setdiff1d(np.arange(H * W), out["pillar_flat"])
    assert not canvas[:, empty].any()
    assert (mx == 0).any()  # the clamp is exercised
    # decode + mask (sections 8-9) on the oracle's own head maps
    hh, hw = cfg.head_shape
    rows_, cols_ = np.divmod(np.arange(hh * hw), hw)
    offset = 0
    for t, task in enumerate(cfg.head.tasks):
        raw = {name: out[f"task{t}_{name}"].reshape(ch, -1).T for name, ch in cfg.head.task_branches(t)}
        hm = 1 / (1 + np.exp(-raw["hm"].astype(np.float64)))
        score, label = hm.max(1), hm.argmax(1)
        x = (cols_ + raw["reg"][:, 0]) * 8 * 0.075 + cfg.test.decode_origin[0]
        y = (rows_ + raw["reg"][:, 1]) * 8 * 0.075 + cfg.test.decode_origin[1]
        z = raw["height"][:, 0]
        dim = np.exp(np.clip(raw["dim"], -5, 5))
        rot = np.arctan2(raw["rot"][:, 0], raw["rot"][:, 1])
        boxes = np.column_stack([x, y, z, dim, raw["vel"], rot])
        pcr = np.array(cfg.test.post_center_range)
        mask = (score > 0.1) & (boxes[:, :3] >= pcr[:3]).all(1) & (boxes[:, :3] <= pcr[3:]).all(1)
        cells = out[f"task{t}_cells"]
        assert np.array_equal(cells, np.nonzero(mask)[0]) and len(cells) > cfg.task_post(t).post_max_size[0]
        np.testing.assert_allclose(out[f"task{t}_pre_boxes"], boxes[cells], rtol=0, atol=2e-5)
        iou = np.clip((raw["iou"][cells, 0] + 1) * 0.5, 0, 1)
        np.testing.assert_allclose(out[f"task{t}_pre_scores"], np.sqrt(score[cells]) * np.sqrt(iou), rtol=2e-6)
        assert np.array_equal(out[f"task{t}_pre_labels"], label[cells] + offset)
        # greedy NMS: order, strict threshold, post size, kept boxes mutually below the threshold
        keep = out[f"task{t}_keep"]
        order = np.argsort(-out[f"task{t}_pre_scores"], kind="stable")
        assert np.all(np.diff(out[f"task{t}_pre_scores"][keep]) <= 0)
        assert len(keep) == min(len(keep), cfg.task_post(t).post_max_size[0]) and set(keep) <= set(order[:200])
        kb = out[f"task{t}_pre_boxes"][keep]
        polys = [_bev_poly(b) for b in kb]
        for i in range(len(polys)):
            for j in range(i + 1, len(polys)):
                inter = polys[i].intersection(polys[j]).area
                assert inter / (polys[i].area + polys[j].area - inter) <= 0.2 + 2e-3
        offset += len(task.class_names)
    assert out["boxes"].shape == (sum(len(out[f"task{t}_keep"]) for t in range(2)), 9)


def _bev_poly(box9: np.ndarray):
    """det3d box [x, y, z, w, l, h, vx, vy, rot] -> BEV polygon via the official pcdet conversion
    (dx = l, dy = w, heading = -rot - pi/2)."""
    dx, dy, h = float(box9[4]), float(box9[3]), float(-box9[-1] - np.pi / 2)
    r = shapely.geometry.box(-dx / 2, -dy / 2, dx / 2, dy / 2)
    return shapely.affinity.translate(shapely.affinity.rotate(r, h, use_radians=True), float(box9[0]), float(box9[1]))


@pytest.mark.oracle
@pytest.mark.slow
def test_full_nuscenes_checkpoints(tmp_path):
    """The released architecture at full size: torch-saved train (zip) and deploy (legacy) forms of
    the same random weights read, checked against the config and fused to the same weights."""
    cfg = load_config("nuscenes_fastpillars_6631")
    cfg_json = tmp_path / "nusc.json"
    cfg_json.write_text(cfg.to_json())
    train, deploy = tmp_path / "train.pth", tmp_path / "deploy.pth"
    run_oracle("torch", "torch_runner.py", "make-checkpoint", cfg_json, train, "--seed", "2", "--threads", "2",
               "--also", f"deploy:legacy:{deploy}")
    sd = read_state_dict(train)
    assert len(sd) == 1074 and sum(k.endswith("num_batches_tracked") for k in sd) == 163
    assert len(read_state_dict(deploy)) == 549
    a, b = load_model_weights(train, cfg), load_model_weights(deploy, cfg)
    assert {k: v.shape for k, v in a.items()} == fused_key_shapes(cfg)
    for k in a:
        assert float(np.abs(a[k] - b[k]).max()) <= 1e-6 * max(float(np.abs(b[k]).max()), 1e-30), k
