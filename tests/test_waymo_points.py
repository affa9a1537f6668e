"""Waymo LiDAR points without TensorFlow: range-image decoder (twin + official oracle), points from
segments for ``fpeval infer --dataset``, ``convert waymo --points``, Det3D point pickles, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from fpeval.converters import waymo_range_images as wr
from fpeval.converters import waymo_tfrecord as wt
from tests.oracles import run_oracle
from tests.waymo_lidar_data import make_frame, write_segment
from tests.waymo_range_twin import inclination_f32, range_image_points_twin


# ---- kernel vs twin ---------------------------------------------------------------------------
@pytest.mark.parametrize("fused", [False, True], ids=["split_products", "fused_products"])
@pytest.mark.parametrize("with_pose", [False, True])
def test_kernel_matches_numpy_twin(with_pose, fused):
    """Both of TensorFlow's product roundings (wr.FUSED_PRODUCTS picks this machine's)."""
    rng = np.random.default_rng(0)
    f = make_frame(rng, "ctx", 0, top=(32, 300))
    top = next(laser for laser in f.lasers if laser.name == 1)
    incl = rng.uniform(-0.3, 0.05, 32)
    args = (top.images[0], top.extrinsic, incl, top.pixel_pose if with_pose else None, f.pose if with_pose else None)
    xyz, feat = wr.range_image_points(*args, fused=fused)
    t_xyz, t_feat = range_image_points_twin(*args, fused=fused)
    assert len(xyz) == int((top.images[0][..., 0] > 0).sum()) > 0
    np.testing.assert_array_equal(xyz, t_xyz)  # the same float32 steps: bit for bit
    np.testing.assert_array_equal(feat, t_feat)
    other, _ = wr.range_image_points(*args, fused=not fused)
    assert (other != xyz).any()  # the two roundings are told apart by these inputs


def test_tensorflow_products_choice_follows_the_override(monkeypatch):
    monkeypatch.setenv("FPEVAL_TF_PRODUCTS", "fused")
    assert wr._tensorflow_fuses_products() is True
    monkeypatch.setenv("FPEVAL_TF_PRODUCTS", "split")
    assert wr._tensorflow_fuses_products() is False


def test_sincos_and_inverse_helpers_are_close_to_float64():
    x = np.random.default_rng(2).uniform(-7, 7, 10_000).astype(np.float32)
    s, c = wr.sincos_f32(x)
    np.testing.assert_allclose(s, np.sin(x.astype(np.float64)), atol=2.5e-7, rtol=0)
    np.testing.assert_allclose(c, np.cos(x.astype(np.float64)), atol=2.5e-7, rtol=0)
    m = np.array([[0.6, -0.8, 0, 4123.4], [0.8, 0.6, 0, -2871.9], [0, 0, 1, 130.2], [0, 0, 0, 1]], np.float32)
    np.testing.assert_allclose(wr.inverse_f32(m).astype(np.float64), np.linalg.inv(m.astype(np.float64)), atol=2e-3, rtol=0)


def test_inclinations_uniform_when_absent_then_reversed():
    c = wr.Calibration(1, np.zeros(0), -0.3, 0.1, np.eye(4))
    incl = wr.beam_inclinations(c, 4)
    assert incl.dtype == np.float32
    np.testing.assert_allclose(incl, ((0.5 + np.arange(4)) / 4 * 0.4 - 0.3)[::-1], atol=1e-7, rtol=0)
    np.testing.assert_array_equal(incl, inclination_f32([], -0.3, 0.1, 4))
    c.beam_inclinations = np.array([0.1, 0.2, 0.3])
    np.testing.assert_array_equal(wr.beam_inclinations(c, 3), np.float32([0.3, 0.2, 0.1]))


def test_matrix_parser_packed_and_unpacked():
    from tests.waymo_lidar_data import ld, matrix_float, matrix_int32, tag, vint

    a = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    np.testing.assert_array_equal(wr.parse_matrix(matrix_float(a)), a)
    unpacked = b"".join(tag(1, 5) + np.float32(v).tobytes() for v in a.ravel()) + ld(2, b"".join(vint(1, d) for d in a.shape))
    np.testing.assert_array_equal(wr.parse_matrix(unpacked), a)
    i = np.array([[1, -2, 3]], dtype=np.int32)
    np.testing.assert_array_equal(wr.parse_matrix(matrix_int32(i), "<i4"), i)
    with pytest.raises(wr.WireError, match="needs 6"):
        wr.parse_matrix(ld(1, np.zeros(5, "<f4").tobytes()) + ld(2, vint(1, 2) + vint(1, 3)))


def test_generated_frame_decodes_like_the_twin_laser_by_laser(tmp_path):
    rng = np.random.default_rng(1)
    spec = make_frame(rng, "ctx", 0)
    seg = write_segment(tmp_path / "s.tfrecord", [spec])
    data = next(wt.iter_records(seg))[1]
    fp = wr.frame_points(wr.parse_frame_lidar(data))
    parts_xyz, parts_feat = [], []
    for laser in sorted(spec.lasers, key=lambda x: x.name):
        h = laser.images[0].shape[0]
        incl = inclination_f32(laser.inclinations if laser.inclinations is not None else [], *laser.incl_range, h)
        for k in range(2):
            x, f = range_image_points_twin(laser.images[k], laser.extrinsic, incl, laser.pixel_pose,
                                           spec.pose if laser.pixel_pose is not None else None, fused=wr.FUSED_PRODUCTS)
            parts_xyz.append(x)
            parts_feat.append(f)
    np.testing.assert_array_equal(fp.points_xyz, np.concatenate(parts_xyz))
    np.testing.assert_array_equal(fp.points_feature, np.concatenate(parts_feat))
    m = fp.model_input()
    assert m.shape == (len(fp.points_xyz), 5) and m.dtype == np.float32
    np.testing.assert_array_equal(m[:, 3], np.tanh(fp.points_feature[:, 0]))


# ---- the official code ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def oracle_segments(tmp_path_factory):
    root = tmp_path_factory.mktemp("range_oracle")
    out = {}
    for far in (0, 1):
        seg = root / f"seg{far}.tfrecord"
        run_oracle("waymo", "waymo_range_runner.py", "write", seg, 5 + far, far)
        run_oracle("waymo", "waymo_range_runner.py", "extract", seg, root / f"ref{far}.npz")
        with np.load(root / f"ref{far}.npz") as z:
            out[far] = (seg, {k: z[k] for k in z.files})
    return out


@pytest.mark.oracle
@pytest.mark.parametrize("far", [0, 1], ids=["vehicle_scale_poses", "km_scale_poses"])
def test_decoder_matches_the_official_tensorflow_code(oracle_segments, far):
    """Real-shaped range images (TOP 64 x 2650, sides 200 x 600, both returns; beam_inclinations
    on TOP in frame 0 and on the side lasers in frame 1, min / max otherwise), non-identity
    extrinsics and poses, lasers and calibrations stored out of order.

    Against the official default float32 (``frame_utils`` and the Det3D ``extract_points``
    steps): < 1e-4 m at both pose scales (in practice bit for bit: the decoder rounds as
    TensorFlow's CPU kernels do). Against the official code run with ``dtype=tf.float64`` the
    gap is the official float32 rounding itself: ~4e-5 m with vehicle-scale poses, ~1e-3 m with
    km-scale translations (float32 spacing at 4 km is 5e-4 m); printed, bounded loosely.
    """
    seg, ref = oracle_segments[far]
    offsets = []
    for i, (_, data) in enumerate(wt.iter_records(seg)):
        fp = wr.frame_points(wr.parse_frame_lidar(data))
        f64 = ref[f"f{i}_f64_xyz"]
        det3d = ref[f"f{i}_det3d_xyz"]
        assert fp.points_xyz.shape == det3d.shape and len(det3d) > 800_000
        err64 = np.abs(fp.points_xyz - f64).max()
        err32 = np.abs(fp.points_xyz - det3d).max()
        print(f"frame {i} {'km' if far else 'vehicle'}-scale poses: max |ours - official float32| {err32:.3g} m, "
              f"|ours - official float64| {err64:.3g} m, |official float32 - float64| {np.abs(det3d - f64).max():.3g} m")
        assert err32 < 1e-4, err32
        assert err64 < (5e-3 if far else 1e-4), err64  # informational: the float32 rounding's size
        np.testing.assert_array_equal(fp.points_feature, ref[f"f{i}_det3d_feat"])
        start = 0
        for name in (1, 2, 3, 4, 5):
            for r in (1, 2):
                n = fp.counts[(name, r)]
                official = ref[f"f{i}_official_r{r - 1}_l{name}"]
                assert official.shape == (n, 3)
                e = np.abs(fp.points_xyz[start:start + n] - official).max()
                assert e < 1e-4, (name, r, e)
                start += n
        offsets.append(i)
    assert offsets == [0, 1]
    # the converter records where each frame is, and seeking there decodes the same points
    ds = wt.read_tfrecords([seg])
    assert list(ds.frames["source_file"]) == [seg.name] * 2 and ds.frames["record_offset"][0] == 0
    fp1 = wr.segment_frame_points(seg, int(ds.frames["record_offset"][1]), str(ds.frame_id[1]))
    np.testing.assert_array_equal(fp1.points_xyz, wr.frame_points(wr.parse_frame_lidar(list(wt.iter_records(seg))[1][1])).points_xyz)
    assert np.abs(fp1.points_xyz - ref["f1_det3d_xyz"]).max() < 1e-4


# ---- segments -> infer --dataset -> score ---------------------------------------------------
def _segments(root, rng):
    segs = root / "segs"
    segs.mkdir()
    write_segment(segs / "segment-a.tfrecord", [make_frame(rng, "ctx_a", i) for i in range(2)])
    write_segment(segs / "segment-b.tfrecord", [make_frame(rng, "ctx_b", 0, top_inclinations=False)])
    return segs


@pytest.fixture(scope="module")
def waymo_run(tmp_path_factory):
    from fpeval.model.config import load_config
    from fpeval.model.weights_npz import export_fused
    from tests.test_model_forward import random_fused, run_cli

    root = tmp_path_factory.mktemp("waymo_infer")
    segs = _segments(root, np.random.default_rng(11))
    cfg = load_config("tiny_waymo")
    model = root / "tiny_waymo.npz"
    export_fused(model, random_fused(cfg, seed=3), cfg)
    r = run_cli("convert", "waymo", segs, "-o", root / "gt.npz", "-q")
    assert r.returncode == 0, r.stderr
    r = run_cli("infer", "--numpy", "--weights", model, "--dataset", root / "gt.npz", "--dataroot", segs, "-o", root / "preds.npz", "-q")
    assert r.returncode == 0, r.stderr
    return root, segs, model, cfg, run_cli


def test_infer_dataset_reads_points_from_segments_and_scores(waymo_run):
    import json

    from fpeval import dataset as fds
    from fpeval.api import dataset_clouds

    root, segs, model, cfg, run_cli = waymo_run
    gt, preds = fds.load(root / "gt.npz"), fds.load(root / "preds.npz")
    assert list(gt.frames["source_file"]) == ["segment-a.tfrecord", "segment-a.tfrecord", "segment-b.tfrecord"]
    assert gt.frames["record_offset"][0] == 0 and gt.frames["record_offset"][1] > 0
    assert preds.meta.kind == "pred" and preds.meta.dataset == "waymo" and preds.meta.box_frame == "ego"
    np.testing.assert_array_equal(preds.frame_id, gt.frame_id)
    assert preds.num_boxes > 0
    # the model input of a frame is the decoder's Det3D points of its record
    cloud = dataset_clouds(gt, segs, cfg).load(1)
    data = [d for _, d in wt.iter_records(segs / "segment-a.tfrecord")][1]
    np.testing.assert_array_equal(cloud.points, wr.frame_points(wr.parse_frame_lidar(data)).model_input())
    r = run_cli("score", root / "preds.npz", root / "gt.npz", "--json")
    assert r.returncode == 0, r.stderr
    assert "VEHICLE" in json.dumps(json.loads(r.stdout))


def test_convert_points_then_infer_from_the_files_gives_the_same_boxes(waymo_run):
    from fpeval import dataset as fds

    root, segs, model, cfg, run_cli = waymo_run
    r = run_cli("convert", "waymo", segs, "-o", root / "gt_pts.npz", "--points", root / "pts", "-q")
    assert r.returncode == 0, r.stderr
    gt = fds.load(root / "gt_pts.npz")
    assert [str(p) for p in gt.frames["lidar_path"]] == [f"{f}.npy" for f in gt.frame_id]
    assert all((root / "pts" / p).is_file() for p in gt.frames["lidar_path"])
    r = run_cli("infer", "--numpy", "--weights", model, "--dataset", root / "gt_pts.npz", "--dataroot", root / "pts", "-o", root / "p2.npz", "-q")
    assert r.returncode == 0, r.stderr
    a, b = fds.load(root / "preds.npz"), fds.load(root / "p2.npz")
    for k in ("center", "size", "yaw", "score", "label"):
        np.testing.assert_array_equal(a.boxes[k], b.boxes[k])
    r = run_cli("convert", "waymo", root / "gt.npz", "-o", root / "x.npz", "--points", root / "pts2")
    assert r.returncode == 2 and "--points" in r.stderr


def test_det3d_point_pickles_as_input(waymo_run, tmp_path):
    import pickle

    from fpeval import dataset as fds

    root, segs, model, cfg, run_cli = waymo_run
    lidar = tmp_path / "lidar"
    lidar.mkdir()
    fps = [wr.frame_points(wr.parse_frame_lidar(d)) for _, d in wt.iter_records(segs / "segment-a.tfrecord")]
    for j, fp in enumerate(fps):
        obj = {"scene_name": "ctx_a", "frame_name": f"ctx_a_{j}", "lidars": {"points_xyz": fp.points_xyz, "points_feature": fp.points_feature},
               "objects": [{"id": 0, "name": "obj0", "label": 1, "box": np.zeros(7, np.float32)}]}
        (lidar / f"seq_0_frame_{j}.pkl").write_bytes(pickle.dumps(obj))
    r = run_cli("infer", "--numpy", "--weights", model, "--points", lidar, "-o", tmp_path / "p.npz", "-q")
    assert r.returncode == 0, r.stderr
    p, a = fds.load(tmp_path / "p.npz"), fds.load(root / "preds.npz")
    assert list(p.frame_id) == ["seq_0_frame_0", "seq_0_frame_1"]
    for row in (0, 1):  # vehicle frame both ways: the same boxes as from the segment
        np.testing.assert_array_equal(p.center[p.frame_boxes(row)], a.center[a.frame_boxes(row)])
    from fpeval.model.inputs import read_point_file

    pts = read_point_file(lidar / "seq_0_frame_0.pkl")
    np.testing.assert_array_equal(pts[:, 3], np.tanh(fps[0].points_feature[:, 0]))

    class Evil:
        def __reduce__(self):
            import os
            return (os.system, ("echo pwned",))

    (tmp_path / "evil").mkdir()
    (tmp_path / "evil" / "x.pkl").write_bytes(pickle.dumps({"lidars": Evil()}))
    r = run_cli("infer", "--numpy", "--weights", model, "--points", tmp_path / "evil", "-o", tmp_path / "e.npz", "-q")
    assert r.returncode == 1 and "pwned" not in r.stdout and len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.mark.parametrize("case", ["no_range_images", "corrupt_zlib", "missing_calibration", "no_lasers"])
def test_bad_lidar_input_is_one_line_naming_segment_frame_and_laser(waymo_run, tmp_path, case):
    root, segs, model, cfg, run_cli = waymo_run
    rng = np.random.default_rng(4)
    good = make_frame(rng, "ctx_bad", 0)
    bad = make_frame(rng, "ctx_bad", 1)
    laser = next(x for x in bad.lasers if x.name == 3)
    needles = ["seg-bad.tfrecord", "frame ctx_bad_1550000000100000"]
    if case == "no_range_images":
        laser.compressed = [None, None]
        needles += ["laser SIDE_LEFT", "a frame without range images"]
    elif case == "corrupt_zlib":
        laser.compressed = [b"x\x9cnot zlib at all", b"x\x9c"]
        needles += ["laser SIDE_LEFT", "corrupt zlib stream in ri_return1.range_image_compressed"]
    elif case == "missing_calibration":
        bad.calibrations = [1, 2, 4, 5]
        needles += ["laser SIDE_LEFT", "no laser calibration"]
    else:
        bad.lasers = []
        bad.calibrations = []
        needles += ["no lasers"]
    d = tmp_path / "segs"
    d.mkdir()
    write_segment(d / "seg-bad.tfrecord", [good, bad])
    r = run_cli("convert", "waymo", d, "-o", tmp_path / "gt.npz", "-q")
    assert r.returncode == 0, r.stderr  # labels and poses convert; the lidar is read on use
    r = run_cli("infer", "--numpy", "--weights", model, "--dataset", tmp_path / "gt.npz", "--dataroot", d, "-o", tmp_path / "p.npz", "-q")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(lines) == 1, r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    assert not (tmp_path / "p.npz").exists()
    r = run_cli("convert", "waymo", d, "-o", tmp_path / "gt2.npz", "--points", tmp_path / "pts", "-q")
    assert r.returncode == 1 and all(n in r.stderr for n in needles) and not (tmp_path / "gt2.npz").exists(), r.stderr
