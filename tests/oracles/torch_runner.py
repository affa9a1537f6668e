"""Independent PyTorch reference of FastPillars, run in the torch oracle venv (never imports fpeval).

Written from ../shared/specs/fastpillars_model.md with torch.nn.functional only (the nn.Module
tree below exists to give the state dict the official key names and to run the official RepVGG
fusion for the deploy form). Float32 throughout, batch 1, eval-mode BN.

Modes (config = the fpeval YAML schema as JSON, i.e. ``ModelConfig.to_dict()``):

  make-checkpoint CONFIG.json OUT.pth --form train|deploy --format zip|legacy --seed S
                  [--points CALIB.npy] [--module-prefix] [--dump-npz SD.npz]
                  [--also FORM:FORMAT:PATH[:module][:dump=SD.npz]]...
      random weights with the spec's section 12.1 recipe (calibrated BN statistics), saved by
      torch.save in Det3D layout {"meta", "state_dict", "optimizer"}. Each --also writes the same
      weights in another form / format (deploy = the official RepVGG fusion of these weights).
  keys CONFIG.json OUT.json --form train|deploy [--deploy-out DEPLOY.json]
      state-dict key -> [dtype, shape] of the module tree (checked against the spec's key list).
  forward CONFIG.json CKPT POINTS.npy OUT.npz
      points -> canvas, x_conv4, x_conv5, neck, raw head maps, decode, NMS, final boxes.
  post CONFIG.json HEADS.npz OUT.npz
      decode + NMS only, from raw head maps ``task{t}_{branch}`` (C x H x W) given in HEADS.npz.
  iou A.npy B.npy OUT.npy
      BEV IoU of box pairs (pcdet boxes [x, y, z, dx, dy, dz, heading], float32), kernel algorithm.
  dump-state-dict CKPT OUT.npz
      the checkpoint's state dict (as torch.load reads it) as an .npz.
  export-onnx CONFIG.json CKPT OUT.onnx
      the dense part (canvas -> raw head maps) in deploy form as ONNX (opset 17).
  time-dense CONFIG.json CKPT [--canvas C.npy] --repeat R
      wall time of the dense part (deploy form, NCHW) on a canvas, per stage; JSON on stdout.
  time-onnx CONFIG.json MODEL.onnx [--canvas C.npy] --repeat R [--out OUT.npz]
      onnxruntime CPU (intra-op threads = --threads, default 2) on the exported dense part.

Common option: --threads N (torch.set_num_threads).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from collections import OrderedDict

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

LRELU = 0.01


# =============================================================================================
# config (read independently of fpeval)
# =============================================================================================


class Cfg:
    def __init__(self, d: dict) -> None:
        self.d = d
        inp = d["input"]
        self.C = len(inp["point_features"])
        self.pc_range = [float(v) for v in inp["pc_range"]]
        self.P = float(inp["pillar_size"])
        x0, y0, z0, x1, y1, z1 = self.pc_range
        self.H = round((y1 - y0) / self.P)
        self.W = round((x1 - x0) / self.P)
        self.mape_ch = d["mape"]["channels"]
        self.mape_eps = d["mape"].get("bn_eps", 1e-3)
        self.stages = d["backbone"]["stages"]
        self.bb_eps = d["backbone"].get("bn_eps", 1e-3)
        self.neck = d["neck"]
        self.neck_eps = self.neck.get("bn_eps", 1e-3)
        h = d["head"]
        self.shared_ch = h["shared_channels"]
        self.head_ch = h["head_channels"]
        self.shared_eps = h.get("shared_bn_eps", 1e-5)
        self.head_eps = h.get("bn_eps", 1e-5)
        self.branches = list(h["branches"].items())
        self.tasks = [t["class_names"] for t in h["tasks"]]
        self.task_strides = [t["stride"] for t in h["tasks"]]
        self.test = d["test"]

    def task_branches(self, t: int) -> list[tuple[str, int]]:
        return self.branches + [("hm", len(self.tasks[t]))]

    def per_task(self, value, t: int) -> list:
        """Official reorganize_test_cfg_for_multi_tasks: scalar -> every class of the task;
        per-class list -> this task's slice."""
        n = [len(c) for c in self.tasks]
        if isinstance(value, list):
            s = sum(n[:t])
            return value[s:s + n[t]]
        return [value] * n[t]


# =============================================================================================
# module tree with the official state-dict names
# =============================================================================================


def _bn2d(c: int, eps: float) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(c, eps=eps, momentum=0.01)


class ConvBN(nn.Module):
    def __init__(self, cin: int, cout: int, k: int, stride: int, eps: float) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, stride, padding=k // 2, bias=False)
        self.bn = _bn2d(cout, eps)


class RepVGGBlock(nn.Module):
    """Official RepVGGBlock layout: rbr_identity (BN, when Cin == Cout and stride 1), rbr_dense,
    rbr_1x1; or rbr_reparam after switch_to_deploy."""

    def __init__(self, cin: int, cout: int, stride: int, eps: float) -> None:
        super().__init__()
        self.cin, self.cout, self.stride, self.eps = cin, cout, stride, eps
        if cin == cout and stride == 1:
            self.rbr_identity = _bn2d(cin, eps)
        else:
            self.rbr_identity = None
        self.rbr_dense = ConvBN(cin, cout, 3, stride, eps)
        self.rbr_1x1 = ConvBN(cin, cout, 1, stride, eps)

    # -- the official fusion (base.py get_equivalent_kernel_bias), in torch float32 --
    @staticmethod
    def _fuse_bn_tensor(branch, cin: int):
        if branch is None:
            return 0, 0
        if isinstance(branch, ConvBN):
            kernel = branch.conv.weight
            bn = branch.bn
        else:
            kernel_value = np.zeros((cin, cin, 3, 3), dtype=np.float32)
            for i in range(cin):
                kernel_value[i, i % cin, 1, 1] = 1
            kernel = torch.from_numpy(kernel_value)
            bn = branch
        running_mean, running_var, gamma, beta, eps = bn.running_mean, bn.running_var, bn.weight, bn.bias, bn.eps
        std = (running_var + eps).sqrt()
        t = (gamma / std).reshape(-1, 1, 1, 1)
        return kernel * t, beta - running_mean * gamma / std

    @torch.no_grad()
    def switch_to_deploy(self) -> None:
        k3, b3 = self._fuse_bn_tensor(self.rbr_dense, self.cin)
        k1, b1 = self._fuse_bn_tensor(self.rbr_1x1, self.cin)
        kid, bid = self._fuse_bn_tensor(self.rbr_identity, self.cin)
        kernel = k3 + F.pad(k1, [1, 1, 1, 1]) + kid
        bias = b3 + b1 + bid
        self.rbr_reparam = nn.Conv2d(self.cin, self.cout, 3, self.stride, 1, bias=True)
        self.rbr_reparam.weight.data = kernel.detach().clone()
        self.rbr_reparam.bias.data = bias.detach().clone()
        del self.rbr_dense
        del self.rbr_1x1
        if hasattr(self, "rbr_identity"):
            del self.rbr_identity


class BasicBlock(nn.Module):
    def __init__(self, c: int, eps: float) -> None:
        super().__init__()
        self.conv1 = RepVGGBlock(c, c, 1, eps)
        self.conv2 = RepVGGBlock(c, c, 1, eps)


class PillarPooling(nn.Module):
    def __init__(self, cin: int, c: int, eps: float) -> None:
        super().__init__()
        self.score_fn = nn.Sequential(nn.Linear(c, c, bias=True), nn.LeakyReLU())
        self.shared_mlps = nn.Sequential(nn.Linear(cin, c, bias=False), nn.BatchNorm1d(c, eps=eps, momentum=0.01), nn.LeakyReLU())


class Backbone(nn.Module):
    def __init__(self, cfg: Cfg) -> None:
        super().__init__()
        self.pillar_pooling1 = PillarPooling(cfg.C + 3, cfg.mape_ch, cfg.mape_eps)
        cin = cfg.mape_ch
        self.stage_names = []
        for st in cfg.stages:
            name, c = st["name"], st["channels"]
            setattr(self, f"{name}_first_block", nn.Sequential(RepVGGBlock(cin, c, st["stride"], cfg.bb_eps)))
            setattr(self, name, nn.Sequential(*[BasicBlock(c, cfg.bb_eps) for _ in range(st["blocks"])]))
            self.stage_names.append(name)
            cin = c


def _neck_block(cin: int, cout: int, layers: int, eps: float) -> nn.Sequential:
    mods = [nn.ZeroPad2d(1), nn.Conv2d(cin, cout, 3, 1, bias=False), _bn2d(cout, eps), nn.LeakyReLU()]
    for _ in range(layers):
        mods += [nn.Conv2d(cout, cout, 3, padding=1, bias=False), _bn2d(cout, eps), nn.LeakyReLU()]
    return nn.Sequential(*mods)


class Neck(nn.Module):
    """RPNV2, modules registered in the official order: block_5, deblock_5, deblock_4, block_4."""

    def __init__(self, cfg: Cfg) -> None:
        super().__init__()
        n, eps = cfg.neck, cfg.neck_eps
        c4, c5 = cfg.stages[-2]["channels"], cfg.stages[-1]["channels"]
        self.block_5 = _neck_block(c5, n["block5_channels"], n["block5_layers"], eps)
        self.deblock_5 = nn.Sequential(
            nn.ConvTranspose2d(n["block5_channels"], n["deblock5_channels"], 2, stride=2, bias=False),
            _bn2d(n["deblock5_channels"], eps), nn.LeakyReLU())
        self.deblock_4 = nn.Sequential(nn.ZeroPad2d(1), nn.Conv2d(c4, n["deblock4_channels"], 3, stride=1, bias=False),
                                       _bn2d(n["deblock4_channels"], eps), nn.LeakyReLU())
        cc = n["deblock4_channels"] + n["deblock5_channels"]
        self.block_4 = _neck_block(cc, cc, n["block4_layers"], eps)


class SepHead(nn.Module):
    def __init__(self, cin: int, head_conv: int, branches: list[tuple[str, int]], eps: float) -> None:
        super().__init__()
        self.names = [b for b, _ in branches]
        for name, ch in branches:
            setattr(self, name, nn.Sequential(
                nn.Conv2d(cin, head_conv, 3, padding=1, bias=True), nn.BatchNorm2d(head_conv, eps=eps),
                nn.LeakyReLU(), nn.Conv2d(head_conv, ch, 3, padding=1, bias=True)))


class Head(nn.Module):
    def __init__(self, cfg: Cfg) -> None:
        super().__init__()
        cin = cfg.neck["deblock4_channels"] + cfg.neck["deblock5_channels"]
        self.shared_conv = nn.Sequential(nn.Conv2d(cin, cfg.shared_ch, 3, padding=1, bias=True),
                                         nn.BatchNorm2d(cfg.shared_ch, eps=cfg.shared_eps), nn.ReLU())
        self.tasks = nn.ModuleList([SepHead(cfg.shared_ch, cfg.head_ch, cfg.task_branches(t), cfg.head_eps)
                                    for t in range(len(cfg.tasks))])


class Model(nn.Module):
    def __init__(self, cfg: Cfg) -> None:
        super().__init__()
        self.backbone = Backbone(cfg)
        self.neck = Neck(cfg)
        self.bbox_head = Head(cfg)


def rep_prefixes(cfg: Cfg) -> list[tuple[str, int, int, int]]:
    out, cin = [], cfg.mape_ch
    for st in cfg.stages:
        out.append((f"backbone.{st['name']}_first_block.0", cin, st["channels"], st["stride"]))
        for b in range(st["blocks"]):
            for c in ("conv1", "conv2"):
                out.append((f"backbone.{st['name']}.{b}.{c}", st["channels"], st["channels"], 1))
        cin = st["channels"]
    return out


# =============================================================================================
# functional forward on a state dict (sd: key -> float32 tensor)
# =============================================================================================


class Net:
    """The forward. ``calibrate``: set each BN's running stats from its input first (recipe)."""

    def __init__(self, cfg: Cfg, sd: dict, calibrate: bool = False, rng: np.random.Generator | None = None) -> None:
        self.cfg, self.sd, self.calibrate, self.rng = cfg, sd, calibrate, rng

    def bn(self, x: torch.Tensor, prefix: str, eps: float) -> torch.Tensor:
        sd = self.sd
        if self.calibrate:
            dims = [0] if x.dim() == 2 else [0, 2, 3]
            mean = x.mean(dim=dims).double()
            var = x.var(dim=dims, unbiased=False).double().clamp_min(1e-6)
            sigma = var.sqrt()
            g = self.rng
            mean = mean + torch.from_numpy(g.uniform(-0.3, 0.3, mean.shape)) * sigma
            var = var * torch.from_numpy(np.exp(g.normal(0.0, 0.3, var.shape)))
            sd[f"{prefix}.running_mean"].copy_(mean.float())
            sd[f"{prefix}.running_var"].copy_(var.float())
        return F.batch_norm(x, sd[f"{prefix}.running_mean"], sd[f"{prefix}.running_var"],
                            sd[f"{prefix}.weight"], sd[f"{prefix}.bias"], training=False, eps=eps)

    # ---- pillarisation + MAPE (spec sections 1-3) ----
    def pillars(self, points: torch.Tensor) -> dict:
        cfg = self.cfg
        x0, y0, z0, x1, y1, z1 = cfg.pc_range
        xyz_rel = points[:, :3] - torch.tensor([x0, y0, z0], dtype=torch.float32)
        P = torch.tensor(cfg.P, dtype=torch.float32)
        cx = xyz_rel[:, 0] / P
        cy = xyz_rel[:, 1] / P
        # C truncation toward zero; x/y only (z never tested)
        keep = (cx > -1) & (cx < cfg.W) & (cy > -1) & (cy < cfg.H)
        idx = torch.nonzero(keep)[:, 0]
        ix = torch.trunc(cx[idx]).to(torch.int64)
        iy = torch.trunc(cy[idx]).to(torch.int64)
        flat = iy * cfg.W + ix
        uniq, inverse = torch.unique(flat, sorted=True, return_inverse=True)
        cxm = (ix.to(torch.float32) + 0.5) * P
        cym = (iy.to(torch.float32) + 0.5) * P
        cz = (z1 - z0) / 2
        rel = xyz_rel[idx]
        feats = torch.cat([points[idx], torch.stack([rel[:, 0] - cxm, rel[:, 1] - cym, rel[:, 2] - cz], 1)], 1)
        return {"point_index": idx, "pillar_index": inverse, "pillar_flat": uniq, "features": feats}

    def mape(self, feats: torch.Tensor, pidx: torch.Tensor, M: int) -> torch.Tensor:
        sd, p = self.sd, "backbone.pillar_pooling1"
        f = F.linear(feats, sd[f"{p}.shared_mlps.0.weight"])
        f = F.leaky_relu(self.bn(f, f"{p}.shared_mlps.1", self.cfg.mape_eps), LRELU)
        s = F.leaky_relu(F.linear(f, sd[f"{p}.score_fn.0.weight"], sd[f"{p}.score_fn.0.bias"]), LRELU)
        C = f.shape[1]
        index = pidx[:, None].expand(-1, C)
        smax = torch.full((M, C), -math.inf).scatter_reduce(0, index, s, "amax", include_self=False)
        e = torch.exp(s - smax.gather(0, index))
        denom = torch.zeros(M, C).scatter_add(0, index, e)
        a = e / denom.gather(0, index)
        p_att = torch.zeros(M, C).scatter_add(0, index, a * f)
        # the official scatter_max writes into a zero-filled output: max clamped at 0
        p_max = torch.zeros(M, C).scatter_reduce(0, index, f, "amax", include_self=True)
        return (p_att + p_max) / 2

    def canvas(self, points: torch.Tensor) -> tuple[torch.Tensor, dict]:
        cfg = self.cfg
        g = self.pillars(points)
        M = int(g["pillar_flat"].numel())
        pf = self.mape(g["features"], g["pillar_index"], M)
        canvas = torch.zeros(pf.shape[1] if M else cfg.mape_ch, cfg.H * cfg.W)
        if M:
            canvas[:, g["pillar_flat"]] = pf.t()
        return canvas.view(1, -1, cfg.H, cfg.W), g

    # ---- dense part ----
    def rep(self, x: torch.Tensor, prefix: str, cin: int, cout: int, stride: int) -> torch.Tensor:
        sd = self.sd
        if f"{prefix}.rbr_reparam.weight" in sd:
            return F.leaky_relu(F.conv2d(x, sd[f"{prefix}.rbr_reparam.weight"], sd[f"{prefix}.rbr_reparam.bias"],
                                         stride=stride, padding=1), LRELU)
        eps = self.cfg.bb_eps
        y = self.bn(F.conv2d(x, sd[f"{prefix}.rbr_dense.conv.weight"], stride=stride, padding=1), f"{prefix}.rbr_dense.bn", eps)
        y = y + self.bn(F.conv2d(x, sd[f"{prefix}.rbr_1x1.conv.weight"], stride=stride, padding=0), f"{prefix}.rbr_1x1.bn", eps)
        if cin == cout and stride == 1:
            y = y + self.bn(x, f"{prefix}.rbr_identity", eps)
        return F.leaky_relu(y, LRELU)

    def backbone(self, x: torch.Tensor, timing: dict | None = None) -> dict:
        out = {}
        for prefix, cin, cout, stride in rep_prefixes(self.cfg):
            stage = prefix.split(".")[1].replace("_first_block", "")
            t0 = time.perf_counter()
            x = self.rep(x, prefix, cin, cout, stride)
            if timing is not None:
                timing[f"backbone.{stage}"] = timing.get(f"backbone.{stage}", 0.0) + time.perf_counter() - t0
            out[f"x_{stage}"] = x
        return out

    def neck_block(self, x: torch.Tensor, name: str, layers: int) -> torch.Tensor:
        eps = self.cfg.neck_eps
        sd = self.sd
        x = F.pad(x, (1, 1, 1, 1))
        x = F.leaky_relu(self.bn(F.conv2d(x, sd[f"neck.{name}.1.weight"]), f"neck.{name}.2", eps), LRELU)
        for j in range(layers):
            i = 4 + 3 * j
            x = F.leaky_relu(self.bn(F.conv2d(x, sd[f"neck.{name}.{i}.weight"], padding=1), f"neck.{name}.{i + 1}", eps), LRELU)
        return x

    def neck(self, x4: torch.Tensor, x5: torch.Tensor) -> torch.Tensor:
        sd, eps, n = self.sd, self.cfg.neck_eps, self.cfg.neck
        up4 = F.leaky_relu(self.bn(F.conv2d(F.pad(x4, (1, 1, 1, 1)), sd["neck.deblock_4.1.weight"]), "neck.deblock_4.2", eps), LRELU)
        x = self.neck_block(x5, "block_5", n["block5_layers"])
        up5 = F.leaky_relu(self.bn(F.conv_transpose2d(x, sd["neck.deblock_5.0.weight"], stride=2), "neck.deblock_5.1", eps), LRELU)
        x = torch.cat([up4, up5], dim=1)
        return self.neck_block(x, "block_4", n["block4_layers"])

    def head(self, x: torch.Tensor, rescale: bool = False) -> list[dict]:
        sd, cfg = self.sd, self.cfg
        x = F.conv2d(x, sd["bbox_head.shared_conv.0.weight"], sd["bbox_head.shared_conv.0.bias"], padding=1)
        x = F.relu(self.bn(x, "bbox_head.shared_conv.1", cfg.shared_eps))
        outs = []
        for t in range(len(cfg.tasks)):
            d = {}
            for name, _ in cfg.task_branches(t):
                p = f"bbox_head.tasks.{t}.{name}"
                y = F.conv2d(x, sd[f"{p}.0.weight"], sd[f"{p}.0.bias"], padding=1)
                y = F.leaky_relu(self.bn(y, f"{p}.1", cfg.head_eps), LRELU)
                if rescale:
                    rescale_final(sd, f"{p}.3", y, name, cfg)
                d[name] = F.conv2d(y, sd[f"{p}.3.weight"], sd[f"{p}.3.bias"], padding=1)
            outs.append(d)
        return outs

    def dense(self, canvas: torch.Tensor, rescale: bool = False) -> dict:
        feats = self.backbone(canvas)
        names = [f"x_{st['name']}" for st in self.cfg.stages]
        x4, x5 = feats[names[-2]], feats[names[-1]]
        neck = self.neck(x4, x5)
        return {"x_conv4": x4, "x_conv5": x5, "neck": neck, "heads": self.head(neck, rescale)}


# target statistics of the raw head outputs (recipe: hm ~ N(-4, 1.2); the rest physically sane)
HEAD_TARGETS = {
    "hm": [(-4.0, 1.2)],
    "reg": [(0.5, 0.25), (0.5, 0.25)],
    "height": [(-1.0, 0.5)],
    "dim": [(0.6, 0.3), (1.3, 0.3), (0.5, 0.2)],
    "rot": [(0.0, 1.0), (0.0, 1.0)],
    "vel": [(0.0, 1.0), (0.0, 1.0)],
    "iou": [(0.2, 0.4)],
}


@torch.no_grad()
def rescale_final(sd: dict, key: str, x: torch.Tensor, name: str, cfg: Cfg) -> None:
    w, b = sd[f"{key}.weight"], sd[f"{key}.bias"]
    y = F.conv2d(x, w, b, padding=1)
    mu = y.mean(dim=(0, 2, 3)).double()
    sd_ = y.std(dim=(0, 2, 3)).double().clamp_min(1e-6)
    targets = HEAD_TARGETS[name]
    for c in range(w.shape[0]):
        m, s = targets[min(c, len(targets) - 1)]
        scale = s / float(sd_[c])
        w[c] *= scale
        b[c] = (float(b[c]) - float(mu[c])) * scale + m


# =============================================================================================
# decode + post-processing (spec sections 8-9)
# =============================================================================================


def decode(cfg: Cfg, t: int, heads: dict) -> dict:
    """Raw (1, C, H, W) maps of task t -> per-cell boxes (H*W, D), hm scores (H*W, ncls), iou."""
    test = cfg.test
    p = {k: v.permute(0, 2, 3, 1).contiguous() for k, v in heads.items()}
    hm = torch.sigmoid(p["hm"])
    dim = torch.exp(torch.clamp(p["dim"], min=-5, max=5))
    if "iou" in p:
        iou = (p["iou"].squeeze(-1) + 1) * 0.5
    else:
        iou = torch.ones(hm.shape[:3])
    rot = torch.atan2(p["rot"][..., 0:1], p["rot"][..., 1:2])
    _, H, W, ncls = hm.shape
    reg = p["reg"].reshape(1, H * W, 2)
    hei = p["height"].reshape(1, H * W, 1)
    rot = rot.reshape(1, H * W, 1)
    dim = dim.reshape(1, H * W, 3)
    hm = hm.reshape(1, H * W, ncls)
    ys, xs = torch.meshgrid([torch.arange(0, H), torch.arange(0, W)], indexing="ij")
    ys = ys.reshape(1, H, W).to(hm)
    xs = xs.reshape(1, H, W).to(hm)
    xs = xs.view(1, -1, 1) + reg[:, :, 0:1]
    ys = ys.view(1, -1, 1) + reg[:, :, 1:2]
    stride = int(cfg.task_strides[t])
    xs = xs * stride * test["voxel_size"][0] + test["decode_origin"][0]
    ys = ys * stride * test["voxel_size"][1] + test["decode_origin"][1]
    if "vel" in p:
        vel = p["vel"].reshape(1, H * W, 2)
        boxes = torch.cat([xs, ys, hei, dim, vel, rot], dim=2)
    else:
        boxes = torch.cat([xs, ys, hei, dim, rot], dim=2)
    return {"boxes": boxes[0], "hm": hm[0], "iou": iou.reshape(-1)}


# ---- rotated BEV IoU, mirroring the pcdet kernel's algorithm in float32 (vectorised) ----

f32 = np.float32


def _corners(b: np.ndarray) -> np.ndarray:
    """(N, 7) pcdet boxes -> (N, 4, 2) corners, kernel order (x1,y1) (x2,y1) (x2,y2) (x1,y2), rotated."""
    cx, cy, dx, dy, h = b[:, 0], b[:, 1], b[:, 3], b[:, 4], b[:, 6]
    hx, hy = dx / f32(2), dy / f32(2)
    x1, y1, x2, y2 = cx - hx, cy - hy, cx + hx, cy + hy
    px = np.stack([x1, x2, x2, x1], 1)
    py = np.stack([y1, y1, y2, y2], 1)
    c, s = np.cos(h)[:, None], np.sin(h)[:, None]
    rx = (px - cx[:, None]) * c + (py - cy[:, None]) * (-s) + cx[:, None]
    ry = (px - cx[:, None]) * s + (py - cy[:, None]) * c + cy[:, None]
    return np.stack([rx, ry], -1).astype(f32)


def _cross3(ax, ay, bx, by, cx, cy):
    return (ax - cx) * (by - cy) - (bx - cx) * (ay - cy)


def _inside(box: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """check_in_box2d with the 1 cm margin; box (P, 7), points (P,)."""
    c, s = np.cos(-box[:, 6]), np.sin(-box[:, 6])
    dx, dy = px - box[:, 0], py - box[:, 1]
    rx = dx * c + dy * (-s)
    ry = dx * s + dy * c
    margin = f32(1e-2)
    return (np.abs(rx) < box[:, 3] / f32(2) + margin) & (np.abs(ry) < box[:, 4] / f32(2) + margin)


def iou_bev_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of pairs (a[k], b[k]); a, b (P, 7) float32 pcdet boxes [x, y, z, dx, dy, dz, heading]."""
    a, b = a.astype(f32), b.astype(f32)
    P = a.shape[0]
    if P == 0:
        return np.zeros(0, f32)
    ca, cb = _corners(a), _corners(b)
    ca5 = np.concatenate([ca, ca[:, :1]], 1)
    cb5 = np.concatenate([cb, cb[:, :1]], 1)
    pts_x, pts_y, valid = [], [], []
    for i in range(4):
        p1x, p1y, p0x, p0y = ca5[:, i + 1, 0], ca5[:, i + 1, 1], ca5[:, i, 0], ca5[:, i, 1]
        for j in range(4):
            q1x, q1y, q0x, q0y = cb5[:, j + 1, 0], cb5[:, j + 1, 1], cb5[:, j, 0], cb5[:, j, 1]
            rect = ((np.minimum(p0x, p1x) <= np.maximum(q0x, q1x)) & (np.minimum(q0x, q1x) <= np.maximum(p0x, p1x))
                    & (np.minimum(p0y, p1y) <= np.maximum(q0y, q1y)) & (np.minimum(q0y, q1y) <= np.maximum(p0y, p1y)))
            s1 = _cross3(q0x, q0y, p1x, p1y, p0x, p0y)
            s2 = _cross3(p1x, p1y, q1x, q1y, p0x, p0y)
            s3 = _cross3(p0x, p0y, q1x, q1y, q0x, q0y)
            s4 = _cross3(q1x, q1y, p1x, p1y, q0x, q0y)
            ok = rect & (s1 * s2 > 0) & (s3 * s4 > 0)
            s5 = _cross3(q1x, q1y, p1x, p1y, p0x, p0y)
            den = s5 - s1
            use_ratio = np.abs(den) > f32(1e-8)
            with np.errstate(divide="ignore", invalid="ignore"):
                xr = (s5 * q0x - s1 * q1x) / den
                yr = (s5 * q0y - s1 * q1y) / den
                a0, b0, c0 = p0y - p1y, p1x - p0x, p0x * p1y - p1x * p0y
                a1, b1, c1 = q0y - q1y, q1x - q0x, q0x * q1y - q1x * q0y
                D = a0 * b1 - a1 * b0
                xl = (b0 * c1 - b1 * c0) / D
                yl = (a1 * c0 - a0 * c1) / D
            pts_x.append(np.where(use_ratio, xr, xl))
            pts_y.append(np.where(use_ratio, yr, yl))
            valid.append(ok)
    for k in range(4):
        for corners, other in ((cb, a), (ca, b)):  # corners of b inside a, then of a inside b
            pts_x.append(corners[:, k, 0])
            pts_y.append(corners[:, k, 1])
            valid.append(_inside(other, corners[:, k, 0], corners[:, k, 1]))
    X = np.stack(pts_x, 1).astype(f32)
    Y = np.stack(pts_y, 1).astype(f32)
    V = np.stack(valid, 1)
    X = np.where(V, X, f32(0))
    Y = np.where(V, Y, f32(0))
    cnt = V.sum(1)
    # poly centre accumulated in discovery order, as the kernel
    sx = np.zeros(P, f32)
    sy = np.zeros(P, f32)
    for k in range(X.shape[1]):
        sx = np.where(V[:, k], sx + X[:, k], sx)
        sy = np.where(V[:, k], sy + Y[:, k], sy)
    with np.errstate(divide="ignore", invalid="ignore"):
        mx = sx / cnt.astype(f32)
        my = sy / cnt.astype(f32)
    ang = np.arctan2(Y - my[:, None], X - mx[:, None]).astype(f32)
    ang = np.where(V, ang, np.inf)
    order = np.argsort(ang, axis=1, kind="stable")  # bubble sort by ascending angle is stable
    Xs = np.take_along_axis(X, order, 1)
    Ys = np.take_along_axis(Y, order, 1)
    area = np.zeros(P, f32)
    for k in range(X.shape[1] - 1):
        use = (k + 1) < cnt
        term = (Xs[:, k] - Xs[:, 0]) * (Ys[:, k + 1] - Ys[:, 0]) - (Xs[:, k + 1] - Xs[:, 0]) * (Ys[:, k] - Ys[:, 0])
        area = np.where(use, area + term.astype(f32), area)
    overlap = np.abs(area) / f32(2)
    overlap = np.where(cnt > 0, overlap, f32(0))
    sa = a[:, 3] * a[:, 4]
    sb = b[:, 3] * b[:, 4]
    return (overlap / np.maximum(sa + sb - overlap, f32(1e-8))).astype(f32)


def nms(boxes_pcdet: np.ndarray, thresh: float) -> np.ndarray:
    """Greedy NMS over boxes already in score order; returns kept indices (pcdet nms_gpu)."""
    n = boxes_pcdet.shape[0]
    if n == 0:
        return np.zeros(0, np.int64)
    b = boxes_pcdet.astype(f32)
    # pairs that can overlap (with the 1 cm margin and slack); all others have IoU 0
    half_diag = np.sqrt(b[:, 3].astype(np.float64) ** 2 + b[:, 4].astype(np.float64) ** 2) / 2 + 0.05
    dist = np.hypot(b[:, None, 0].astype(np.float64) - b[None, :, 0], b[:, None, 1].astype(np.float64) - b[None, :, 1])
    close = dist <= half_diag[:, None] + half_diag[None, :]
    ii, jj = np.nonzero(np.triu(close, 1))
    ious = iou_bev_pairs(b[ii], b[jj])
    over = ious > f32(thresh)
    suppress = [[] for _ in range(n)]
    for i, j in zip(ii[over], jj[over], strict=True):
        suppress[i].append(j)
    removed = np.zeros(n, bool)
    keep = []
    for i in range(n):
        if removed[i]:
            continue
        keep.append(i)
        removed[suppress[i]] = True
    return np.asarray(keep, np.int64)


def rotate_nms_pcdet(boxes7: torch.Tensor, scores: torch.Tensor, thresh: float, pre: int, post: int) -> torch.Tensor:
    """boxes7 [x, y, z, w, l, h, rot] -> pcdet [x, y, z, l, w, h, -rot - pi/2]; sort; NMS; keep."""
    boxes = boxes7[:, [0, 1, 2, 4, 3, 5, 6]].clone()
    boxes[:, -1] = -boxes[:, -1] - np.pi / 2
    order = torch.sort(scores, descending=True, stable=True)[1]
    order = order[:pre]
    keep = nms(boxes[order].numpy(), thresh)
    return order[torch.from_numpy(keep)][:post]


def post_process(cfg: Cfg, t: int, dec: dict, label_offset: int) -> dict:
    test = cfg.test
    boxes, hm, iou = dec["boxes"], dec["hm"], dec["iou"]
    scores, labels = torch.max(hm, dim=-1)
    pcr = torch.tensor(test["post_center_range"], dtype=hm.dtype)
    mask = (scores > test["score_threshold"]) & (boxes[:, :3] >= pcr[:3]).all(1) & (boxes[:, :3] <= pcr[3:]).all(1)
    cells = torch.nonzero(mask)[:, 0]
    boxes, scores, labels = boxes[mask], scores[mask], labels[mask]
    iou = torch.clamp(iou[mask], min=0, max=1.0)
    boxes_for_nms = boxes[:, [0, 1, 2, 3, 4, 5, -1]]
    nms_cfg = test["nms"]
    rect = cfg.per_task(test["rectifier"], t)
    pre = cfg.per_task(nms_cfg["pre_max_size"], t)
    post = cfg.per_task(nms_cfg["post_max_size"], t)
    thr = cfg.per_task(nms_cfg["iou_threshold"], t)
    if not nms_cfg["class_specific"]:
        a = rect[0]
        rscores = torch.pow(scores, 1 - a) * torch.pow(iou, a)
        selected = rotate_nms_pcdet(boxes_for_nms.float(), rscores.float(), thr[0], pre[0], post[0])
    else:
        # class-specific (AFDetV2 / PCDet class_specific_nms): per class in order, rectifier per
        # class, own pre / post sizes and IoU threshold; the classes' selections concatenated.
        rscores = torch.empty_like(scores)
        for c in range(len(cfg.tasks[t])):
            m = labels == c
            rscores[m] = torch.pow(scores[m], 1 - rect[c]) * torch.pow(iou[m], rect[c])
        sel = []
        for c in range(len(cfg.tasks[t])):
            idx = torch.nonzero(labels == c)[:, 0]
            if idx.numel() == 0:
                continue
            s = rotate_nms_pcdet(boxes_for_nms[idx].float(), rscores[idx].float(), thr[c], pre[c], post[c])
            sel.append(idx[s])
        selected = torch.cat(sel) if sel else torch.zeros(0, dtype=torch.int64)
    return {
        "cells": cells, "pre_boxes": boxes, "pre_raw_scores": scores, "pre_scores": rscores,
        "pre_labels": labels + label_offset, "keep": selected,
        "boxes": boxes[selected], "scores": rscores[selected], "labels": labels[selected] + label_offset,
    }


def run_post(cfg: Cfg, heads: list[dict], out: dict) -> None:
    offset = 0
    final_b, final_s, final_l = [], [], []
    for t, h in enumerate(heads):
        dec = decode(cfg, t, h)
        r = post_process(cfg, t, dec, offset)
        offset += len(cfg.tasks[t])
        for k in ("cells", "pre_boxes", "pre_raw_scores", "pre_scores", "pre_labels", "keep"):
            out[f"task{t}_{k}"] = r[k].numpy()
        final_b.append(r["boxes"])
        final_s.append(r["scores"])
        final_l.append(r["labels"])
    D = 9 if any(n == "vel" for n, _ in cfg.branches) else 7
    out["boxes"] = torch.cat(final_b).numpy().reshape(-1, D)
    out["scores"] = torch.cat(final_s).numpy()
    out["labels"] = torch.cat(final_l).numpy().astype(np.int64)


# =============================================================================================
# checkpoints
# =============================================================================================


def load_sd(path: str) -> dict:
    obj = torch.load(path, map_location="cpu", weights_only=False)
    sd = obj["state_dict"] if isinstance(obj, dict) and "state_dict" in obj else obj
    keys = list(sd)
    if keys and keys[0].startswith("module."):
        sd = OrderedDict((k[7:], v) for k, v in sd.items())
    return {k: v.float() if v.is_floating_point() else v for k, v in sd.items()}


def synthetic_points(cfg: Cfg, n: int, seed: int) -> np.ndarray:
    """A cloud with ground, clusters and clutter over (slightly beyond) the range."""
    g = np.random.default_rng(seed)
    x0, y0, z0, x1, y1, z1 = cfg.pc_range
    n_ground, n_obj = n // 2, n // 3
    n_clutter = n - n_ground - n_obj
    ground = np.stack([g.uniform(x0 - 1, x1 + 1, n_ground), g.uniform(y0 - 1, y1 + 1, n_ground),
                       g.normal(z0 + 0.3 * (z1 - z0), 0.1, n_ground)], 1)
    centres = np.stack([g.uniform(x0, x1, 40), g.uniform(y0, y1, 40), g.uniform(z0 + 1, z0 + 4, 40)], 1)
    which = g.integers(0, 40, n_obj)
    obj = centres[which] + g.normal(0, [1.5, 0.8, 0.6], (n_obj, 3))
    clutter = np.stack([g.uniform(x0, x1, n_clutter), g.uniform(y0, y1, n_clutter), g.uniform(z0 - 1, z1 + 1, n_clutter)], 1)
    xyz = np.concatenate([ground, obj, clutter])
    extra = []
    for _ in range(cfg.C - 3):
        extra.append(g.uniform(0, 1, len(xyz)) * (g.uniform(0, 255) if not extra else 0.5))
    pts = np.concatenate([xyz, np.stack(extra, 1)], 1) if extra else xyz
    return pts[g.permutation(len(pts))].astype(np.float32)


@torch.no_grad()
def make_checkpoint(cfg: Cfg, out: str, form: str, fmt: str, seed: int, points: str | None,
                    module_prefix: bool, dump: str | None, also: list[str]) -> None:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = Model(cfg)
    for m in model.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
            nn.init.kaiming_normal_(m.weight, nonlinearity="leaky_relu", a=LRELU)
            if isinstance(m, nn.ConvTranspose2d):
                # kaiming on (Cin, Cout, k, k) uses Cout*k*k as fan-in; use the true fan-in
                fan_in = m.weight.shape[0] * m.weight.shape[2] * m.weight.shape[3] / 4  # stride-2 k2: 1 tap per output
                m.weight.normal_(0, math.sqrt(2.0 / fan_in))
            if m.bias is not None:
                m.bias.normal_(0, 0.1)
        elif isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
            c = m.num_features
            sign = np.where(rng.uniform(size=c) < 0.1, -1.0, 1.0)
            m.weight.copy_(torch.from_numpy(sign * rng.uniform(0.5, 1.5, c)).float())
            m.bias.copy_(torch.from_numpy(rng.normal(1.0, 0.2, c)).float())
            m.num_batches_tracked.fill_(int(rng.integers(1000, 100000)))
    sd = dict(model.state_dict())  # tensors share memory with the model
    calib = np.load(points).astype(np.float32) if points else synthetic_points(cfg, _calib_size(cfg), seed + 1)
    net = Net(cfg, sd, calibrate=True, rng=rng)
    canvas, _ = net.canvas(torch.from_numpy(calib))
    net.dense(canvas, rescale=True)
    variants = [(form, fmt, out, module_prefix, dump)] + [_parse_variant(v) for v in also]
    deployed = None
    for v_form, v_fmt, v_out, v_prefix, v_dump in variants:
        if v_form == "deploy" and deployed is None:
            deployed = copy.deepcopy(model)
            for m in deployed.modules():
                if isinstance(m, RepVGGBlock):
                    m.switch_to_deploy()
        _save_det3d(deployed if v_form == "deploy" else model, v_out, v_fmt, v_prefix, v_dump)


def _parse_variant(text: str) -> tuple:
    """FORM:FORMAT:PATH[:module][:dump=SD.npz]"""
    parts = text.split(":")
    form, fmt, path = parts[:3]
    prefix = "module" in parts[3:]
    dump = next((p[5:] for p in parts[3:] if p.startswith("dump=")), None)
    assert form in ("train", "deploy") and fmt in ("zip", "legacy"), text
    return form, fmt, path, prefix, dump


def _save_det3d(model: nn.Module, out: str, fmt: str, module_prefix: bool, dump: str | None) -> None:
    prefix = "module." if module_prefix else ""
    state = OrderedDict((prefix + k, v.clone()) for k, v in model.state_dict().items())
    # a real Adam state (exp_avg, exp_avg_sq, 0-d step tensors) on copies of a few parameters
    params = [p.detach().clone().requires_grad_(True) for p in list(model.parameters())[:6]]
    opt = torch.optim.Adam(params, lr=1e-3, betas=(0.9, 0.99))
    for p in params:
        p.grad = torch.ones_like(p)
    with torch.enable_grad():
        opt.step()
    osd = opt.state_dict()
    for g in osd["param_groups"]:  # the one-cycle schedule writes numpy.float64 hyper-parameters
        g["lr"] = np.float64(0.0012345)
        g["betas"] = (np.float64(0.95), np.float64(0.99))
    ckpt = {"meta": {"epoch": 20, "iter": 123456}, "state_dict": state, "optimizer": osd}
    torch.save(ckpt, out, _use_new_zipfile_serialization=(fmt == "zip"))
    if dump:
        np.savez(dump, **{k: v.numpy() for k, v in state.items()})


def _calib_size(cfg: Cfg) -> int:
    return int(min(250_000, max(20_000, cfg.H * cfg.W * 0.5)))


# =============================================================================================
# modes
# =============================================================================================


def _heads_to_out(cfg: Cfg, heads: list[dict], out: dict) -> None:
    for t, h in enumerate(heads):
        for name, _ in cfg.task_branches(t):
            out[f"task{t}_{name}"] = h[name][0].numpy()


@torch.no_grad()
def forward_mode(cfg: Cfg, ckpt: str, points: str, out_path: str) -> None:
    sd = load_sd(ckpt)
    net = Net(cfg, sd)
    pts = torch.from_numpy(np.load(points).astype(np.float32))
    canvas, g = net.canvas(pts)
    d = net.dense(canvas)
    out = {"canvas": canvas[0].numpy(), "x_conv4": d["x_conv4"][0].numpy(), "x_conv5": d["x_conv5"][0].numpy(),
           "neck": d["neck"][0].numpy(), "point_index": g["point_index"].numpy(),
           "pillar_index": g["pillar_index"].numpy(), "pillar_flat": g["pillar_flat"].numpy(),
           "point_features": g["features"].numpy()}
    _heads_to_out(cfg, d["heads"], out)
    run_post(cfg, d["heads"], out)
    np.savez(out_path, **out)


@torch.no_grad()
def post_mode(cfg: Cfg, heads_path: str, out_path: str) -> None:
    z = np.load(heads_path)
    heads = []
    for t in range(len(cfg.tasks)):
        heads.append({name: torch.from_numpy(z[f"task{t}_{name}"].astype(np.float32))[None]
                      for name, _ in cfg.task_branches(t)})
    out: dict = {}
    run_post(cfg, heads, out)
    np.savez(out_path, **out)


def keys_mode(cfg: Cfg, out_path: str, form: str, deploy_out: str | None) -> None:
    model = Model(cfg)

    def write(path: str) -> None:
        doc = [[k, str(v.dtype).replace("torch.", ""), list(v.shape)] for k, v in model.state_dict().items()]
        with open(path, "w") as f:
            json.dump(doc, f)

    if form == "train":
        write(out_path)
    if form == "deploy" or deploy_out:
        for m in model.modules():
            if isinstance(m, RepVGGBlock):
                m.switch_to_deploy()
        write(out_path if form == "deploy" else deploy_out)


class DenseModule(nn.Module):
    """Deploy-form dense part as a module (canvas -> flat list of raw head maps), for ONNX / timing."""

    def __init__(self, cfg: Cfg, sd: dict) -> None:
        super().__init__()
        self.cfg = cfg
        self.sd = sd

    def forward(self, canvas: torch.Tensor):
        d = Net(self.cfg, self.sd).dense(canvas)
        outs = [d["x_conv4"], d["x_conv5"], d["neck"]]
        for t, h in enumerate(d["heads"]):
            outs += [h[name] for name, _ in self.cfg.task_branches(t)]
        return tuple(outs)


def _deploy_sd(cfg: Cfg, ckpt: str) -> dict:
    sd = load_sd(ckpt)
    for prefix, *_ in rep_prefixes(cfg):
        if f"{prefix}.rbr_reparam.weight" not in sd:
            raise SystemExit(f"{ckpt}: export-onnx / time-dense need a deploy-form checkpoint ({prefix})")
    return sd


@torch.no_grad()
def export_onnx_mode(cfg: Cfg, ckpt: str, out_path: str) -> None:
    sd = _deploy_sd(cfg, ckpt)
    mod = DenseModule(cfg, sd).eval()
    canvas = torch.zeros(1, cfg.mape_ch, cfg.H, cfg.W)
    names = ["x_conv4", "x_conv5", "neck"] + [f"task{t}_{n}" for t in range(len(cfg.tasks)) for n, _ in cfg.task_branches(t)]
    torch.onnx.export(mod, (canvas,), out_path, input_names=["canvas"], output_names=names, opset_version=17,
                      do_constant_folding=True, dynamo=False)


@torch.no_grad()
def time_dense_mode(cfg: Cfg, ckpt: str, repeat: int, canvas_path: str | None) -> None:
    sd = _deploy_sd(cfg, ckpt)
    if canvas_path:
        canvas = torch.from_numpy(np.load(canvas_path).astype(np.float32))[None]
    else:
        canvas = torch.relu(torch.randn(1, cfg.mape_ch, cfg.H, cfg.W))
    best: dict[str, float] = {}
    runs: list[dict[str, float]] = []
    for _ in range(repeat):
        net = Net(cfg, sd)
        timing: dict[str, float] = {}
        t0 = time.perf_counter()
        feats = net.backbone(canvas, timing)
        names = [f"x_{st['name']}" for st in cfg.stages]
        t1 = time.perf_counter()
        neck = net.neck(feats[names[-2]], feats[names[-1]])
        t2 = time.perf_counter()
        net.head(neck)
        t3 = time.perf_counter()
        timing.update({"backbone": t1 - t0, "neck": t2 - t1, "head": t3 - t2, "dense": t3 - t0})
        runs.append(dict(timing))
        for k, v in timing.items():
            best[k] = min(best.get(k, math.inf), v)
    json.dump({"threads": torch.get_num_threads(), "best_seconds": best, "runs": runs}, sys.stdout)


def time_onnx_mode(cfg: Cfg, onnx_path: str, repeat: int, canvas_path: str | None, threads: int | None,
                   out_path: str | None) -> None:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads or 2
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(onnx_path, sess_options=opts, providers=["CPUExecutionProvider"])
    if canvas_path:
        canvas = np.load(canvas_path).astype(np.float32)[None]
    else:
        canvas = np.maximum(np.random.default_rng(0).standard_normal((1, cfg.mape_ch, cfg.H, cfg.W)), 0).astype(np.float32)
    best = math.inf
    outs = None
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        outs = sess.run(None, {"canvas": canvas})
        runs.append({"dense": time.perf_counter() - t0})
        best = min(best, runs[-1]["dense"])
    if out_path:
        names = [o.name for o in sess.get_outputs()]
        np.savez(out_path, **{n: o[0] for n, o in zip(names, outs, strict=True)})
    json.dump({"threads": opts.intra_op_num_threads, "best_seconds": {"dense": best}, "runs": runs}, sys.stdout)


def iou_mode(a_path: str, b_path: str, out_path: str) -> None:
    np.save(out_path, iou_bev_pairs(np.load(a_path).astype(np.float32), np.load(b_path).astype(np.float32)))


def dump_state_dict_mode(ckpt: str, out_path: str) -> None:
    obj = torch.load(ckpt, map_location="cpu", weights_only=False)
    sd = obj["state_dict"] if isinstance(obj, dict) and "state_dict" in obj else obj
    np.savez(out_path, **{k: v.numpy() for k, v in sd.items()})


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=["make-checkpoint", "keys", "forward", "post", "dump-state-dict", "export-onnx", "time-dense", "time-onnx", "iou"])
    ap.add_argument("args", nargs="+")
    ap.add_argument("--form", choices=["train", "deploy"], default="train")
    ap.add_argument("--format", choices=["zip", "legacy"], default="zip")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--points", default=None)
    ap.add_argument("--module-prefix", action="store_true")
    ap.add_argument("--dump-npz", default=None)
    ap.add_argument("--also", action="append", default=[],
                    help="more variants of the same weights: FORM:FORMAT:PATH[:module][:dump=SD.npz]")
    ap.add_argument("--deploy-out", default=None, help="keys: also write the deploy-form keys here")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--canvas", default=None)
    ap.add_argument("--out", default=None)
    ap.add_argument("--forward", nargs=2, metavar=("POINTS", "OUT"), default=None,
                    help="make-checkpoint: then run 'forward' on the checkpoint just written (read back "
                         "from its file), in this process: one torch start instead of two")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.mode == "dump-state-dict":
        dump_state_dict_mode(a.args[0], a.args[1])
        return
    if a.mode == "iou":
        iou_mode(a.args[0], a.args[1], a.args[2])
        return
    with open(a.args[0]) as f:
        cfg = Cfg(json.load(f))
    if a.mode == "make-checkpoint":
        make_checkpoint(cfg, a.args[1], a.form, a.format, a.seed, a.points, a.module_prefix, a.dump_npz, a.also)
        if a.forward:
            forward_mode(cfg, a.args[1], a.forward[0], a.forward[1])
    elif a.mode == "keys":
        keys_mode(cfg, a.args[1], a.form, a.deploy_out)
    elif a.mode == "forward":
        forward_mode(cfg, a.args[1], a.args[2], a.args[3])
    elif a.mode == "post":
        post_mode(cfg, a.args[1], a.args[2])
    elif a.mode == "export-onnx":
        export_onnx_mode(cfg, a.args[1], a.args[2])
    elif a.mode == "time-dense":
        time_dense_mode(cfg, a.args[1], a.repeat, a.canvas)
    elif a.mode == "time-onnx":
        time_onnx_mode(cfg, a.args[1], a.repeat, a.canvas, a.threads, a.out)


if __name__ == "__main__":
    main()
