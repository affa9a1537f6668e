"""The NumPy FastPillars forward: kernels against their NumPy twins, decode / NMS, box mapping, inputs, CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fpeval import dataset as fds
from fpeval.model import layers
from fpeval.model.config import load_config
from fpeval.model.decode import (
    decode_task,
    det3d_to_fpeval,
    fpeval_to_det3d,
    pcdet_boxes,
    postprocess,
    postprocess_task,
    rotate_nms,
)
from fpeval.model.fusion import fused_key_shapes
from fpeval.model.infer import boxes_to_frame, parse_shard, select_frames
from fpeval.model.inputs import multi_sweep_cloud, remove_close
from fpeval.model.network import FastPillarsNet
from fpeval.model.nms import iou_bev, iou_bev_matrix, nms_sorted
from fpeval.model.pillars import mape, pillarize, scatter_to_canvas
from fpeval.model.weights_npz import export_fused
from tests.cli import CliResult, invoke
from tests.model_twins import (
    bev_iou_shapely,
    conv3x3_twin,
    corner_near_edge,
    deconv2x2_twin,
    greedy_nms_twin,
    mape_twin,
    pillarize_twin,
    quat_conj,
    quat_matrix,
    quat_mul,
    yaw_quat,
)

TINY = load_config("tiny")


def random_fused(cfg, seed=0):
    """Random fused weights of the right shapes, scaled so activations stay O(1)."""
    rng = np.random.default_rng(seed)
    out = {}
    for k, shape in fused_key_shapes(cfg).items():
        if len(shape) > 1:
            fan_in = int(np.prod(shape[1:])) if not k.startswith("neck.deblock_5") else shape[0]
            out[k] = (rng.standard_normal(shape) * np.sqrt(1.0 / fan_in)).astype(np.float32)
        else:
            out[k] = rng.normal(0.2, 0.1, shape).astype(np.float32)
    return out


def random_cloud(n, extent=11.0, seed=1, columns=5):
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(-extent, extent, (n, 2)), rng.uniform(-6, 4, n), rng.uniform(0, 255, n),
                           rng.uniform(0, 0.5, n)])[:, :columns]
    return pts.astype(np.float32)


# ---- pillars ----------------------------------------------------------------------------------
def test_pillarize_matches_twin_bit_exact():
    pts = random_cloud(20000)
    # points just below the lower edge (truncation toward zero keeps them in cell 0) and just above
    pts[:4, :2] = [[-9.6 - 0.1, 0.0], [-9.6 - 0.16, 0.0], [0.0, 9.6 + 0.001], [9.6 - 1e-4, -9.6 - 0.149]]
    got = pillarize(pts, TINY.input.pc_range, TINY.input.pillar_size, TINY.input.grid_shape)
    pi, pp, cells, feats = pillarize_twin(pts, TINY.input.pc_range, TINY.input.pillar_size, TINY.input.grid_shape)
    np.testing.assert_array_equal(got.point_index, pi)
    np.testing.assert_array_equal(got.pillar_index, pp)
    np.testing.assert_array_equal(got.pillar_cells, cells)
    np.testing.assert_array_equal(got.features, feats)
    assert 0 in got.point_index  # 0.1 m below x0: kept, cell ix = 0
    assert 1 not in got.point_index and 2 not in got.point_index
    assert got.features.shape[1] == 8
    # z is never tested: points below z0 / above z1 are encoded
    z = pts[got.point_index, 2]
    assert (z < -5).any() and (z > 3).any()


def test_mape_matches_twin_and_clamps_max_at_zero():
    cfg = TINY
    pts = random_cloud(5000)
    fused = random_fused(cfg)
    p = pillarize(pts, cfg.input.pc_range, cfg.input.pillar_size, cfg.input.grid_shape)
    w1, b1 = fused["backbone.pillar_pooling1.shared_mlps.0.weight"], fused["backbone.pillar_pooling1.shared_mlps.0.bias"]
    ws, bs = fused["backbone.pillar_pooling1.score_fn.0.weight"], fused["backbone.pillar_pooling1.score_fn.0.bias"]
    b1 = b1 - 1.0  # push many pre-activations negative so the zero clamp is exercised
    got = mape(p, w1, b1, ws, bs)
    want = mape_twin(p.features, p.pillar_index, p.num_pillars, w1, b1, ws, bs)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    # the clamp: a plain max would be negative for some (pillar, channel) pairs
    f = np.where(p.features @ w1.T + b1 > 0, p.features @ w1.T + b1, 0.01 * (p.features @ w1.T + b1))
    plain_max = np.full(got.shape, -np.inf)
    np.maximum.at(plain_max, p.pillar_index, f)
    assert (plain_max < 0).mean() > 0.05
    canvas = scatter_to_canvas(got, p.pillar_cells, cfg.input.grid_shape)
    h, w = cfg.input.grid_shape
    flat = canvas[1:-1, 1:-1].reshape(h * w, -1)
    np.testing.assert_array_equal(flat[p.pillar_cells], got)
    empty = np.setdiff1d(np.arange(h * w), p.pillar_cells)
    assert not flat[empty].any() and not canvas[0].any() and not canvas[:, -1].any()


# ---- layers -----------------------------------------------------------------------------------
@pytest.mark.parametrize("stride,act,shape", [(1, "lrelu", (37, 23)), (2, "relu", (37, 23)), (2, None, (40, 40)), (1, None, (5, 70))])
def test_conv3x3_matches_twin(stride, act, shape, monkeypatch):
    monkeypatch.setattr(layers, "TILE_PIXELS", 64)  # several tiles, and a ragged last one
    rng = np.random.default_rng(3)
    ci, co = 12, 7
    x = rng.standard_normal((ci, *shape)).astype(np.float32)
    w = rng.standard_normal((co, ci, 3, 3)).astype(np.float32)
    b = rng.standard_normal(co).astype(np.float32)
    xp = layers.padded_zeros(*shape, ci)
    xp[1:-1, 1:-1] = x.transpose(1, 2, 0)
    out = layers.conv3x3(xp, layers.prepare_conv3x3(w, b), stride, act)
    want = conv3x3_twin(x, w, b, stride, act)
    np.testing.assert_allclose(out[1:-1, 1:-1].transpose(2, 0, 1), want, rtol=1e-5, atol=1e-5)
    assert not out[0].any() and not out[-1].any() and not out[:, 0].any() and not out[:, -1].any()


def test_conv_into_channel_slice_and_narrow_and_deconv():
    rng = np.random.default_rng(4)
    x = rng.standard_normal((6, 9, 11)).astype(np.float32)
    xp = layers.padded_zeros(9, 11, 6)
    xp[1:-1, 1:-1] = x.transpose(1, 2, 0)
    w = rng.standard_normal((3, 6, 3, 3)).astype(np.float32)
    b = rng.standard_normal(3).astype(np.float32)
    buf = layers.padded_zeros(9, 11, 8)
    layers.conv3x3(xp, layers.prepare_conv3x3(w, b), 1, "lrelu", out=buf, channel0=5)
    np.testing.assert_allclose(buf[1:-1, 1:-1, 5:].transpose(2, 0, 1), conv3x3_twin(x, w, b, 1, "lrelu"), rtol=1e-5, atol=1e-5)
    assert not buf[..., :5].any()
    narrow = layers.conv3x3_narrow(buf[..., 2:8], layers.prepare_conv3x3_narrow(rng.standard_normal((2, 6, 3, 3)).astype(np.float32), b[:2]))
    assert narrow.shape == (9, 11, 2)
    w2 = rng.standard_normal((2, 6, 3, 3)).astype(np.float32)
    narrow = layers.conv3x3_narrow(buf[..., 2:8], layers.prepare_conv3x3_narrow(w2, b[:2]))
    np.testing.assert_allclose(narrow.transpose(2, 0, 1), conv3x3_twin(buf[1:-1, 1:-1, 2:8].transpose(2, 0, 1), w2, b[:2]), rtol=1e-5, atol=1e-5)
    wd = rng.standard_normal((6, 4, 2, 2)).astype(np.float32)
    bd = rng.standard_normal(4).astype(np.float32)
    up = layers.deconv2x2(xp, layers.prepare_deconv2x2(wd, bd), "lrelu")
    np.testing.assert_allclose(up[1:-1, 1:-1].transpose(2, 0, 1), deconv2x2_twin(x, wd, bd, "lrelu"), rtol=1e-5, atol=1e-5)


# ---- whole network vs a twin built from the twins ---------------------------------------------
def network_twin(cfg, fused, points):
    """float64 forward from the twins only: returns {tap: (C, H, W)}."""
    pi, pp, cells, feats = pillarize_twin(points, cfg.input.pc_range, cfg.input.pillar_size, cfg.input.grid_shape)
    pre = "backbone.pillar_pooling1"
    pf = mape_twin(feats, pp, len(cells), fused[f"{pre}.shared_mlps.0.weight"], fused[f"{pre}.shared_mlps.0.bias"],
                   fused[f"{pre}.score_fn.0.weight"], fused[f"{pre}.score_fn.0.bias"])
    h, w = cfg.input.grid_shape
    canvas = np.zeros((pf.shape[1], h * w))
    canvas[:, cells] = pf.T
    x = canvas.reshape(-1, h, w)
    taps = {"canvas": x}

    def c(x, key, stride=1, act="lrelu"):
        return conv3x3_twin(x, fused[f"{key}.weight"], fused[f"{key}.bias"], stride, act)

    for st in cfg.backbone.stages:
        x = c(x, f"backbone.{st.name}_first_block.0.rbr_reparam", st.stride)
        for i in range(st.blocks):
            x = c(c(x, f"backbone.{st.name}.{i}.conv1.rbr_reparam"), f"backbone.{st.name}.{i}.conv2.rbr_reparam")
        taps[f"x_{st.name}"] = x
    names = [s.name for s in cfg.backbone.stages]
    x4, x5 = taps[f"x_{names[-2]}"], taps[f"x_{names[-1]}"]
    b5 = x5
    for k in range(cfg.neck.block5_layers + 1):
        b5 = c(b5, f"neck.block_5.{1 + 3 * k}")
    up = deconv2x2_twin(b5, fused["neck.deblock_5.0.weight"], fused["neck.deblock_5.0.bias"], "lrelu")
    y = np.concatenate([c(x4, "neck.deblock_4.1"), up])
    for k in range(cfg.neck.block4_layers + 1):
        y = c(y, f"neck.block_4.{1 + 3 * k}")
    taps["neck"] = y
    shared = c(y, "bbox_head.shared_conv.0", act="relu")
    for t in range(len(cfg.head.tasks)):
        for b, _ in cfg.head.task_branches(t):
            taps[f"task{t}_{b}"] = c(c(shared, f"bbox_head.tasks.{t}.{b}.0"), f"bbox_head.tasks.{t}.{b}.3", act=None)
    return taps


def test_network_matches_twin_on_every_tap():
    fused = random_fused(TINY)
    net = FastPillarsNet(TINY, fused)
    pts = random_cloud(8000)
    res = net.forward(pts, net.tap_names())
    want = network_twin(TINY, fused, pts)
    assert set(want) == set(res.taps)
    for name, ref in want.items():
        got = res.taps[name]
        assert got.shape == ref.shape, name
        scale = np.abs(ref).max()
        assert scale > 0, name
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-4 * scale, err_msg=name)
    assert res.heads[1]["hm"].shape == (32, 32, 2)


def test_empty_and_out_of_range_clouds_give_zero_boxes():
    net = FastPillarsNet(TINY, random_fused(TINY))
    for pts in (np.zeros((0, 5), np.float32), np.array([[500.0, 0, 0, 1, 0]], np.float32)):
        res = net.forward(pts, ["canvas"])
        assert res.num_pillars == 0 and not res.taps["canvas"].any()
        from fpeval.model.backends.numpy import NumpyBackend
        from fpeval.model.infer import run_frame
        from fpeval.model.inputs import PointCloud

        fr = run_frame(NumpyBackend(TINY, net._fused), PointCloud(pts))
        assert len(fr.detections) == 0 and fr.detections.boxes.shape == (0, 9)
    # whereas the heads alone, on the all-zero canvas, would produce bias-driven "boxes"
    det, _ = postprocess(res.heads, TINY)
    assert len(det) > 0


# ---- decode and NMS ---------------------------------------------------------------------------
def test_decode_one_cell_by_hand():
    h, w = 32, 32
    raw = {"reg": np.zeros((h, w, 2), np.float32), "height": np.zeros((h, w, 1), np.float32),
           "dim": np.zeros((h, w, 3), np.float32), "rot": np.zeros((h, w, 2), np.float32),
           "vel": np.zeros((h, w, 2), np.float32), "iou": np.zeros((h, w, 1), np.float32),
           "hm": np.full((h, w, 1), -10.0, np.float32)}
    row, col = 5, 7
    raw["reg"][row, col] = [0.25, 0.5]
    raw["height"][row, col] = 1.5
    raw["dim"][row, col] = [np.log(2.0), np.log(4.0), 9.0]  # 9 is clamped to 5
    raw["rot"][row, col] = [1.0, 0.0]  # sin, cos -> pi/2
    raw["vel"][row, col] = [3.0, -1.0]
    raw["iou"][row, col] = 0.2  # (0.2 + 1) / 2 = 0.6
    raw["hm"][row, col] = 2.0
    dec = decode_task(raw, TINY, 0)
    i = row * w + col
    cell = 8 * 0.075
    np.testing.assert_allclose(dec.boxes[i], [(col + 0.25) * cell - 9.6, (row + 0.5) * cell - 9.6, 1.5, 2.0, 4.0, np.exp(5.0), 3.0, -1.0, np.pi / 2], rtol=1e-6)
    sel = postprocess_task(dec, TINY, 0)
    assert sel.mask.sum() == 1 and sel.mask[i]
    score = 1 / (1 + np.exp(-2.0))
    np.testing.assert_allclose(sel.scores, [np.sqrt(score * 0.6)], rtol=1e-6)
    np.testing.assert_array_equal(sel.keep, [0])


def test_iou_kernel_matches_shapely_and_keeps_the_margin():
    rng = np.random.default_rng(5)
    n = 60
    boxes = np.column_stack([rng.normal(0, 2, (n, 2)), np.zeros(n), rng.uniform(0.5, 5, (n, 2)), np.ones(n), rng.uniform(-np.pi, np.pi, n)]).astype(np.float32)
    got = iou_bev_matrix(boxes, boxes)
    want = np.array([[bev_iou_shapely(a, b) for b in boxes] for a in boxes])
    # exact geometry wherever no corner lies within the kernel's 1 cm margin of the other box
    near = np.array([[corner_near_edge(a, b, 0.02) for b in boxes] for a in boxes])
    np.fill_diagonal(near, False)
    np.testing.assert_allclose(got[~near], want[~near], atol=2e-5)
    np.testing.assert_allclose(got[near], want[near], atol=2e-2)
    assert (want[~near] > 0.05).sum() > n  # real overlaps were tested
    a = np.array([0, 0, 0, 2, 2, 1, 0], np.float32)
    gap5mm = np.array([2.005, 0, 0, 2, 2, 1, 0], np.float32)
    gap2cm = np.array([2.02, 0, 0, 2, 2, 1, 0], np.float32)
    # the kernel's 1 cm margin admits corners 5 mm outside: a sliver of "overlap" between disjoint boxes
    assert iou_bev(a, gap5mm) > 0 and bev_iou_shapely(a, gap5mm) == 0
    assert iou_bev(a, gap2cm) == 0
    assert iou_bev(a, a) == pytest.approx(1.0, abs=1e-6)


def test_nms_matches_greedy_twin_with_strict_threshold():
    rng = np.random.default_rng(6)
    n = 300
    boxes = np.column_stack([rng.normal(0, 6, (n, 2)), np.zeros(n), rng.uniform(1, 5, (n, 2)), np.ones(n), rng.uniform(-np.pi, np.pi, n)]).astype(np.float32)
    for thr in (0.0, 0.2, 0.5):
        keep = nms_sorted(boxes, np.float32(thr))
        np.testing.assert_array_equal(keep, greedy_nms_twin(iou_bev_matrix(boxes, boxes), np.float32(thr)))
    # strict >: two boxes whose IoU is exactly the threshold both survive
    a = np.array([[0, 0, 0, 2, 1, 1, 0], [1, 0, 0, 2, 1, 1, 0]], np.float32)  # IoU = 1/3
    iou = iou_bev(a[0], a[1])
    assert len(nms_sorted(a, np.float32(iou))) == 2
    assert len(nms_sorted(a, np.nextafter(iou, np.float32(0)))) == 1


def test_rotate_nms_order_pre_and_post_sizes():
    rng = np.random.default_rng(7)
    n = 50
    det = np.column_stack([rng.uniform(-20, 20, (n, 2)), np.zeros(n), np.full((n, 3), 1.0), np.zeros((n, 2)), rng.uniform(-3, 3, n)]).astype(np.float32)
    scores = rng.permutation(n).astype(np.float32) / n
    order, keep = rotate_nms(det, scores, 0.2, 30, 10)
    np.testing.assert_array_equal(order, np.argsort(-scores)[:30])
    assert len(keep) == 10 and set(keep) <= set(order)
    assert (np.diff(scores[keep]) < 0).all()
    # pcdet form: dx = l, dy = w, heading -rot - pi/2
    pc = pcdet_boxes(np.array([[1, 2, 3, 0.5, 4.0, 1.5, 0, 0, 0.3]], np.float32))
    np.testing.assert_allclose(pc, [[1, 2, 3, 4.0, 0.5, 1.5, -0.3 - np.pi / 2]], rtol=1e-6)


def test_class_specific_nms_is_per_class():
    cfg = load_config("tiny_waymo")
    assert cfg.test.nms.class_specific
    h, w = cfg.head_shape
    ncls = len(cfg.head.tasks[0].class_names)
    raw = {b: np.zeros((h, w, n), np.float32) for b, n in cfg.head.task_branches(0)}
    raw["hm"][:] = -10
    raw["dim"][:] = np.log(3.0)
    # two overlapping cells of different classes: class-specific NMS keeps both
    raw["hm"][4, 4, 0] = 3.0
    raw["hm"][4, 5, min(1, ncls - 1)] = 2.0
    raw["reg"][4, 5, 0] = -0.9  # nearly the same centre
    det, _ = postprocess([raw], cfg)
    assert len(det) == (2 if ncls > 1 else 1)


# ---- box mapping ------------------------------------------------------------------------------
def test_det3d_box_mapping_round_trip_and_convention():
    center = np.array([[1.0, 2.0, 3.0]])
    size = np.array([[4.5, 1.9, 1.6]])  # l, w, h
    yaw = np.array([0.3])
    det = fpeval_to_det3d(center, size, yaw, np.array([[1.0, 0.5]]))
    np.testing.assert_allclose(det[0, 3:6], [1.9, 4.5, 1.6])  # det3d w, l, h
    np.testing.assert_allclose(det[0, -1], -0.3 - np.pi / 2)
    c2, s2, y2, v2 = det3d_to_fpeval(det)
    np.testing.assert_allclose(c2, center)
    np.testing.assert_allclose(s2, size)
    np.testing.assert_allclose(y2, yaw)
    np.testing.assert_allclose(v2, [[1.0, 0.5]])


def test_det3d_boxes_built_from_converted_gt_map_back_to_it():
    """A det3d GT box (as det3d's nuScenes infos build it, in the lidar frame) -> fpeval global == the GT box."""
    rng = np.random.default_rng(8)
    # nuScenes-like calibration: LIDAR_TOP is rotated ~90 deg about z on the ego
    cs_q, cs_t = yaw_quat(-np.pi / 2 + 0.01), np.array([0.94, 0.0, 1.84])
    pose_q, pose_t = yaw_quat(2.1), np.array([411.3, 1180.9, 0.0])
    lidar_to_ego = np.eye(4)
    lidar_to_ego[:3, :3], lidar_to_ego[:3, 3] = quat_matrix(cs_q), cs_t
    ego_pose = np.eye(4)
    ego_pose[:3, :3], ego_pose[:3, 3] = quat_matrix(pose_q), pose_t
    for _ in range(20):
        # a converted GT box: translation, devkit wlh, quaternion, velocity (global)
        trans = pose_t + np.append(rng.uniform(-40, 40, 2), rng.uniform(-1, 2))
        wlh = rng.uniform(0.5, 6, 3)
        q = yaw_quat(rng.uniform(-np.pi, np.pi))
        vel = np.append(rng.normal(0, 3, 2), 0.0)
        gt_center, gt_size = trans, np.array([wlh[1], wlh[0], wlh[2]])
        r = quat_matrix(q)
        gt_yaw = np.arctan2(r[1, 0], r[0, 0])
        # det3d: box.translate(-pose_t); box.rotate(pose_q.inverse); then the same with the calibration
        c = quat_matrix(quat_conj(pose_q)) @ (trans - pose_t)
        c = quat_matrix(quat_conj(cs_q)) @ (c - cs_t)
        orient = quat_mul(quat_conj(cs_q), quat_mul(quat_conj(pose_q), q))
        v = quat_matrix(quat_conj(cs_q)) @ (quat_matrix(quat_conj(pose_q)) @ vel)
        ro = quat_matrix(orient)
        rot = -np.arctan2(ro[1, 0], ro[0, 0]) - np.pi / 2  # gt_boxes[:, -1] = -rots - pi/2
        det3d = np.array([[*c, wlh[0], wlh[1], wlh[2], v[0], v[1], rot]])
        got = boxes_to_frame(det3d, ego_pose @ lidar_to_ego)
        np.testing.assert_allclose(got["center"][0], gt_center, atol=1e-9)
        np.testing.assert_allclose(got["size"][0], gt_size, atol=1e-12)
        assert abs((got["yaw"][0] - gt_yaw + np.pi) % (2 * np.pi) - np.pi) < 1e-9
        np.testing.assert_allclose(got["velocity"][0], vel[:2], atol=1e-9)
        qq = got["rotation"][0]
        np.testing.assert_allclose(min(np.abs(qq - q).max(), np.abs(qq + q).max()), 0, atol=1e-9)


# ---- inputs -----------------------------------------------------------------------------------
def test_multi_sweep_cloud_follows_the_official_loader(tmp_path):
    rng = np.random.default_rng(9)

    def write(name, n):
        xy = rng.uniform(1.2, 3, (n, 2)) * rng.choice([-1, 1], (n, 2))  # never close to the sensor
        pts = np.column_stack([xy, rng.uniform(-3, 3, n), rng.uniform(0, 255, n), np.arange(n) % 32]).astype(np.float32)
        pts[:5, :2] = [[0.5, 0.5], [-0.9, 0.2], [0.5, 1.5], [1.5, 0.1], [0.0, -0.99]]  # 3 close, 2 not
        pts.tofile(tmp_path / name)
        return pts

    key = write("key.bin", 100)
    s1 = write("s1.bin", 80)
    tf = np.eye(4)
    tf[:3, :3] = quat_matrix(yaw_quat(0.2))
    tf[:3, 3] = [1.0, -2.0, 0.1]
    cloud = multi_sweep_cloud(tmp_path / "key.bin", [(tmp_path / "s1.bin", tf, 0.05)], nsweeps=3)
    pts = cloud.points
    assert pts.shape[1] == 5 and pts.dtype == np.float32
    np.testing.assert_array_equal(pts[:100, :4], key[:, :4])  # the key frame keeps its close points
    assert (pts[:100, 4] == 0).all()
    kept = remove_close(s1[:, :4])
    assert len(kept) == 77
    moved = (tf @ np.vstack([kept[:, :3].T.astype(np.float64), np.ones(len(kept))]))[:3].T.astype(np.float32)
    np.testing.assert_array_equal(pts[100:177, :3], moved)
    np.testing.assert_array_equal(pts[100:177, 4], np.float32(0.05))
    # det3d pads a missing sweep with a copy of the last one
    np.testing.assert_array_equal(pts[177:254], pts[100:177])
    assert len(pts) == 254
    # no sweep at all: the key frame itself (close points removed, lag 0), repeated
    alone = multi_sweep_cloud(tmp_path / "key.bin", [], nsweeps=3).points
    assert len(alone) == 100 + 2 * 97


# ---- CLI --------------------------------------------------------------------------------------
def run_cli(*args, cwd=None) -> CliResult:
    """``fpeval ARGS`` in-process (:func:`tests.cli.invoke`); ``cwd``: where relative paths resolve."""
    return invoke(*args, cwd=cwd)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "tiny.npz"
    export_fused(path, random_fused(TINY), TINY)
    return path


def nuscenes_like_split(tmp_path, n_frames=4):
    """A converted-nuScenes-like GT split with point files under tmp_path/data."""
    (tmp_path / "data").mkdir(exist_ok=True)
    names = ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone")
    attrs = ("pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing", "cycle.with_rider",
             "cycle.without_rider", "vehicle.moving", "vehicle.parked", "vehicle.stopped")
    frames = {"frame_id": np.array([f"tok{i}" for i in range(n_frames)]), "timestamp_us": np.arange(n_frames) * 500000,
              "ego_pose": np.repeat(np.eye(4)[None], n_frames, 0), "lidar_to_ego": np.repeat(np.eye(4)[None], n_frames, 0),
              "lidar_path": np.array([f"k{i}.bin" for i in range(n_frames)])}
    frames["ego_pose"][:, 0, 3] = np.arange(n_frames) * 10.0
    sweeps = {"sweep_path": [], "sweep_to_lidar": [], "sweep_time_lag": []}
    counts = []
    for i in range(n_frames):
        random_cloud(3000, seed=100 + i).tofile(tmp_path / "data" / f"k{i}.bin")
        for j in range(i % 3):
            random_cloud(2000, seed=200 + 10 * i + j).tofile(tmp_path / "data" / f"s{i}_{j}.bin")
            sweeps["sweep_path"].append(f"s{i}_{j}.bin")
            sweeps["sweep_to_lidar"].append(np.eye(4))
            sweeps["sweep_time_lag"].append(0.05 * (j + 1))
        counts.append(i % 3)
    meta = fds.Meta(kind="gt", dataset="nuscenes", box_frame="global", class_names=names, attribute_names=attrs)
    ds = fds.make_dataset(meta, frames, boxes={"center": np.zeros((1, 3)), "size": np.ones((1, 3)), "yaw": np.zeros(1), "label": np.zeros(1)},
                          box_frame=np.zeros(1), sweeps={k: np.asarray(v) for k, v in sweeps.items()},
                          sweep_offsets=fds.offsets_from_counts(counts))
    fds.save(ds, tmp_path / "gt.npz")
    return tmp_path / "gt.npz", tmp_path / "data"


def test_cli_dataset_shards_merge_to_the_whole_run(tmp_path, tiny_model):
    gt, root = nuscenes_like_split(tmp_path)
    common = ["infer", "--numpy", "--weights", tiny_model, "--dataset", gt, "--dataroot", root, "--nsweeps", 3, "-q"]
    whole = run_cli(*common, "-o", tmp_path / "all.npz")
    assert whole.returncode == 0, whole.stderr
    for k in (1, 2):
        r = run_cli(*common, "--shard", f"{k}/2", "-o", tmp_path / f"p{k}.npz")
        assert r.returncode == 0, r.stderr
    r = run_cli("merge", tmp_path / "p1.npz", tmp_path / "p2.npz", "-o", tmp_path / "merged.npz")
    assert r.returncode == 0, r.stderr
    a, b = fds.load(tmp_path / "all.npz"), fds.load(tmp_path / "merged.npz")
    assert a.meta.kind == "pred" and a.meta.box_frame == "global" and a.num_frames == 4
    np.testing.assert_array_equal(a.frame_id, b.frame_id)
    for k in ("center", "size", "yaw", "score", "label", "attribute"):
        np.testing.assert_array_equal(a.boxes[k], b.boxes[k])
    assert a.num_boxes > 0 and (a.boxes["attribute"] >= 0).all()
    # boxes were moved by the ego pose (x + 10 m per frame): frame 3's boxes centre around x = 30
    f3 = a.center[a.frame_boxes(3)]
    assert abs(np.median(f3[:, 0]) - 30.0) < 8.0
    # class names are the GT file's; the tiny model's classes map into them by name
    assert set(np.unique(a.label)) <= {a.meta.class_names.index(c) for c in TINY.class_names}
    lim = run_cli(*common, "--limit", 1, "-o", tmp_path / "one.npz")
    assert lim.returncode == 0 and fds.load(tmp_path / "one.npz").num_frames == 1
    dup = run_cli("merge", tmp_path / "p1.npz", tmp_path / "p1.npz", "-o", tmp_path / "dup.npz")
    assert dup.returncode == 1 and "duplicate frame id" in dup.stderr and not (tmp_path / "dup.npz").exists()


def test_cli_points_nan_and_dump_raw(tmp_path, tiny_model):
    pts = random_cloud(4000)
    pts[:3, 0] = [np.nan, np.inf, -np.inf]
    np.save(tmp_path / "a.npy", pts)
    np.save(tmp_path / "b.npy", random_cloud(500))
    r = run_cli("infer", "--numpy", "--weights", tiny_model, "--points", tmp_path / "a.npy", "--points", tmp_path / "b.npy",
                "-o", tmp_path / "p.npz", "--dump-raw", tmp_path / "raw.npz")
    assert r.returncode == 0, r.stderr
    assert "dropped 3 non-finite points" in r.stderr
    p = fds.load(tmp_path / "p.npz")
    assert list(p.frame_id) == ["a", "b"] and p.meta.box_frame == "lidar"
    raw = np.load(tmp_path / "raw.npz")
    for k in ("canvas", "x_conv4", "x_conv5", "neck", "task0_hm", "task1_vel", "boxes", "scores", "labels"):
        assert k in raw.files
    assert raw["canvas"].shape == (16, 128, 128) and raw["boxes"].shape[1] == 9
    np.testing.assert_allclose(raw["scores"], p.score[p.frame_boxes(0)], rtol=1e-7)


@pytest.mark.parametrize("args,needle", [
    (["--points", "nope.bin"], "no such point file"),
    (["--points", "bad.bin"], "not a whole number"),
    (["--points", "odd.bin"], "203 bytes is not a whole number"),
    (["--points", "empty.bin"], "empty point file (0 bytes"),
    (["--points", "int.npy"], "float array"),
    (["--points", "wide.npy"], "columns, the model takes 5"),
])
def test_cli_bad_input_is_one_line_exit_1(tmp_path, tiny_model, args, needle):
    np.zeros(7, np.float32).tofile(tmp_path / "bad.bin")
    (tmp_path / "odd.bin").write_bytes(bytes(203))  # 10 points and 3 bytes: not read as 10 points
    (tmp_path / "empty.bin").write_bytes(b"")
    np.save(tmp_path / "int.npy", np.zeros((10, 5), np.int32))  # never cast silently
    np.save(tmp_path / "wide.npy", np.zeros((10, 7), np.float32))
    np.save(tmp_path / "a.npy", random_cloud(100))
    r = run_cli("infer", "--numpy", "--weights", tiny_model, *args, "-o", tmp_path / "out.npz", cwd=tmp_path)
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fpeval: error:") and needle in lines[0], r.stderr
    assert not (tmp_path / "out.npz").exists()


@pytest.mark.parametrize("args,needle", [
    (["--points", "a.npy", "--dataset", "gt.npz"], "exactly one of"),
    ([], "exactly one of"),
    (["--points", "a.npy", "--shard", "3/2"], "1 <= K <= N"),
    (["--points", "a.npy", "--shard", "x"], "K/N"),
    (["--dataset", "gt.npz"], "--dataroot"),
    (["--points", "a.npy", "--limit", "-1"], "--limit"),
])
def test_cli_usage_errors_exit_2(tmp_path, tiny_model, args, needle):
    np.save(tmp_path / "a.npy", random_cloud(100))
    r = run_cli("infer", "--numpy", "--weights", tiny_model, *args, "-o", tmp_path / "out.npz", cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert "Usage:" in r.stderr and needle in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "out.npz").exists()


def test_cli_weights_that_do_not_fit_the_config(tmp_path, tiny_model):
    r = run_cli("infer", "--numpy", "--weights", tiny_model, "--config", "nuscenes_fastpillars_6631",
                "--points", Path(tmp_path / "x.npy"), "-o", tmp_path / "o.npz")
    assert r.returncode == 1 and r.stderr.startswith("fpeval: error:") and len(r.stderr.strip().splitlines()) == 1


def test_select_frames_and_shards():
    rows = [select_frames(10, None, (k, 3)) for k in (1, 2, 3)]
    np.testing.assert_array_equal(np.concatenate(rows), np.arange(10))
    np.testing.assert_array_equal(select_frames(10, 4, (2, 2)), [2, 3])
    assert parse_shard("2/5") == (2, 5)


def test_demo_step_runs_the_tiny_model(tmp_path):
    from fpeval.demo import STEPS
    from fpeval.demo.model import step_model

    assert step_model in STEPS
    section = step_model(tmp_path)
    preds = fds.load(section.files["pred"])
    assert preds.meta.kind == "pred" and preds.num_boxes == section.metrics["boxes"] > 0
    assert [r[0] for r in section.rows] == list(TINY.class_names)
    assert any("Random weights detect nothing useful" in n for n in section.notes)
