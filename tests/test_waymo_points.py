"""Waymo LiDAR points without TensorFlow: range-image decoder (twin + official oracle), points from
segments for ``fpeval infer --dataset``, ``convert waymo --points``, Det3D point pickles, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from fpeval.converters import waymo_range_images as wr
from fpeval.converters import waymo_tfrecord as wt
from tests.oracles import run_oracle
from tests.waymo_lidar_data import make_frame, write_segment
from tests.waymo_range_twin import range_image_points_twin

ORACLE_FAR_TOLERANCE = 5e-3  # the official float32 path rounds km-scale world coordinates (see below)


# ---- kernel vs twin ---------------------------------------------------------------------------
@pytest.mark.parametrize("with_pose", [False, True])
def test_kernel_matches_numpy_twin(with_pose):
    rng = np.random.default_rng(0)
    f = make_frame(rng, "ctx", 0, top=(32, 300))
    top = next(laser for laser in f.lasers if laser.name == 1)
    incl = rng.uniform(-0.3, 0.05, 32)
    args = (top.images[0], top.extrinsic, incl, top.pixel_pose if with_pose else None, f.pose if with_pose else None)
    xyz, feat = wr.range_image_points(*args)
    t_xyz, t_feat = range_image_points_twin(*args)
    assert len(xyz) == int((top.images[0][..., 0] > 0).sum()) > 0
    np.testing.assert_allclose(xyz, t_xyz, atol=2e-5, rtol=0)
    np.testing.assert_array_equal(feat, t_feat)


def test_inclinations_uniform_when_absent_then_reversed():
    c = wr.Calibration(1, np.zeros(0), -0.3, 0.1, np.eye(4))
    incl = wr.beam_inclinations(c, 4)
    np.testing.assert_allclose(incl, ((0.5 + np.arange(4)) / 4 * 0.4 - 0.3)[::-1])
    c.beam_inclinations = np.array([0.1, 0.2, 0.3])
    np.testing.assert_array_equal(wr.beam_inclinations(c, 3), [0.3, 0.2, 0.1])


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
        incl = laser.inclinations if laser.inclinations is not None else \
            (0.5 + np.arange(h)) / h * (laser.incl_range[1] - laser.incl_range[0]) + laser.incl_range[0]
        for k in range(2):
            x, f = range_image_points_twin(laser.images[k], laser.extrinsic, incl[::-1], laser.pixel_pose,
                                           spec.pose if laser.pixel_pose is not None else None)
            parts_xyz.append(x)
            parts_feat.append(f)
    np.testing.assert_allclose(fp.points_xyz, np.concatenate(parts_xyz), atol=1e-5, rtol=0)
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

    Against the official code run in float64: < 1e-5 m always (our float32 output rounding).
    Against the official default float32 (``frame_utils`` and the Det3D ``extract_points``
    steps): < 1e-4 m with vehicle-scale poses; with km-scale pose translations the official
    float32 arithmetic itself is off by ~1e-3 m, and ours is the closer one to the float64 code.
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
        assert err64 < 1e-5, err64
        np.testing.assert_array_equal(fp.points_feature, ref[f"f{i}_det3d_feat"])
        start = 0
        for name in (1, 2, 3, 4, 5):
            for r in (1, 2):
                n = fp.counts[(name, r)]
                official = ref[f"f{i}_official_r{r - 1}_l{name}"]
                assert official.shape == (n, 3)
                e = np.abs(fp.points_xyz[start:start + n] - official).max()
                assert e < (1e-4 if not far else ORACLE_FAR_TOLERANCE), (name, r, e)
                start += n
        if far:
            assert np.abs(det3d - f64).max() > err64  # the float32 official is the rounded one
        else:
            assert err32 < 1e-4, err32
        offsets.append(i)
    assert offsets == [0, 1]
    # the converter records where each frame is, and seeking there decodes the same points
    ds = wt.read_tfrecords([seg])
    assert list(ds.frames["source_file"]) == [seg.name] * 2 and ds.frames["record_offset"][0] == 0
    fp1 = wr.segment_frame_points(seg, int(ds.frames["record_offset"][1]), str(ds.frame_id[1]))
    assert np.abs(fp1.points_xyz - ref["f1_f64_xyz"]).max() < 1e-5
