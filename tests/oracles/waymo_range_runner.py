"""Oracle runner: the OFFICIAL range-image -> point-cloud code (waymo_open_dataset 1.6.7, TF).

Runs in the waymo oracle venv (never imported by fpeval or its tests). Modes:

  write OUT.tfrecord SEED FAR
      A segment of 2 official ``dataset_pb2.Frame`` records with real-shaped range images
      (TOP 64 x 2650, four side lasers 200 x 600, both returns, zlib-compressed MatrixFloat),
      the TOP per-pixel pose (MatrixFloat [64, 2650, 6]), camera projections (MatrixInt32),
      non-identity extrinsics and frame poses, lasers and calibrations stored out of name
      order. Frame 0: TOP with beam_inclinations, side lasers with min / max only; frame 1 the
      other way round. FAR=1: pose translations of kilometres (as in real segments).
  extract IN.tfrecord OUT.npz
      Per record i: ``f{i}_official_r{k}_l{name}`` (N, 3) from
      ``frame_utils.convert_range_image_to_point_cloud`` (float32, return k = 0 / 1);
      ``f{i}_det3d_xyz`` / ``f{i}_det3d_feat``: the Det3D ``extract_points`` steps (lasers
      and calibrations sorted by name, both returns, ``extract_point_cloud_from_range_image``,
      channels 1..2 kept) with the official default float32; ``f{i}_f64_xyz``: the same steps
      with ``dtype=tf.float64``.
"""

from __future__ import annotations

import os
import sys
import zlib

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402
from waymo_open_dataset import dataset_pb2  # noqa: E402
from waymo_open_dataset.utils import frame_utils, range_image_utils, transform_utils  # noqa: E402

# frame_utils parses ``bytearray(tensor.numpy())``, which this protobuf (upb) refuses ("expected
# bytes, bytearray found"); inside frame_utils only, hand it bytes instead.
frame_utils.bytearray = bytes

SHAPES = {1: (64, 2650), 2: (200, 600), 3: (200, 600), 4: (200, 600), 5: (200, 600)}
MAX_RANGE = {1: 75.0, 2: 20.0, 3: 20.0, 4: 20.0, 5: 20.0}


def rot(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def transform(roll, pitch, yaw, t):
    m = np.eye(4)
    m[:3, :3] = rot(roll, pitch, yaw)
    m[:3, 3] = t
    return m


def matrix_float(arr):
    m = dataset_pb2.MatrixFloat()
    m.data.extend(arr.astype(np.float32).ravel().tolist())
    m.shape.dims.extend(arr.shape)
    return zlib.compress(m.SerializeToString())


def matrix_int32(arr):
    m = dataset_pb2.MatrixInt32()
    m.data.extend(arr.astype(np.int32).ravel().tolist())
    m.shape.dims.extend(arr.shape)
    return zlib.compress(m.SerializeToString())


def range_image(rng, name):
    h, w = SHAPES[name]
    r = rng.uniform(0.3, MAX_RANGE[name], (h, w))
    u = rng.random((h, w))
    r[u < 0.25] = 0.0
    r[(u >= 0.25) & (u < 0.3)] = -1.0  # "no return" as the dataset writes it
    intensity = rng.gamma(1.0, 0.6, (h, w))
    elongation = rng.uniform(0, 1.5, (h, w))
    nlz = np.where(rng.random((h, w)) < 0.05, 1.0, -1.0)
    return np.stack([r, intensity, elongation, nlz], axis=-1)


def make_frame(rng, index, far):
    frame = dataset_pb2.Frame()
    frame.context.name = "oracle_segment_far" if far else "oracle_segment"
    frame.timestamp_micros = 1_550_000_000_000_000 + 100_000 * index
    t = np.array([4123.4, -2871.9, 130.2]) if far else np.array([35.2, -12.7, 1.3])
    t = t + np.array([1.5, 0.4, 0.01]) * index
    yaw0 = 0.7 + 0.02 * index
    pose = transform(0.012, -0.021, yaw0, t)
    frame.pose.transform.extend(pose.ravel().tolist())
    mounts = {1: (0.003, -0.004, 0.0105, (1.43, 0.0, 2.18)), 2: (0.01, 0.02, 0.005, (4.07, 0.0, 0.69)),
              3: (-0.015, 0.01, 1.57, (3.24, 1.03, 0.98)), 4: (0.02, -0.01, -1.575, (3.24, -1.02, 0.98)),
              5: (0.005, 0.015, 3.135, (-1.15, 0.0, 0.46))}
    top_incl = index == 0
    calib_order = [3, 1, 5, 2, 4]
    for name in calib_order:
        c = frame.context.laser_calibrations.add()
        c.name = name
        roll, pitch, yaw, tr = mounts[name]
        c.extrinsic.transform.extend(transform(roll, pitch, yaw, tr).ravel().tolist())
        h = SHAPES[name][0]
        with_list = top_incl if name == 1 else not top_incl
        lo, hi = (-0.31, 0.04) if name == 1 else (-1.57, 0.52)
        c.beam_inclination_min, c.beam_inclination_max = lo, hi
        if with_list:
            incl = np.sort(rng.uniform(lo, hi, h))
            c.beam_inclinations.extend(incl.tolist())
    for name in [2, 4, 1, 5, 3]:
        laser = frame.lasers.add()
        laser.name = name
        h, w = SHAPES[name]
        for k, ret in enumerate((laser.ri_return1, laser.ri_return2)):
            ret.range_image_compressed = matrix_float(range_image(rng, name))
            ret.camera_projection_compressed = matrix_int32(np.zeros((h, w, 6)))
            if name == 1 and k == 0:
                # per-pixel pose: the frame pose moved along the sweep (columns) plus jitter
                drift = np.linspace(-0.5, 0.5, w)[None, :, None] * np.array([1.0, 0.3, 0.02])
                pp = np.zeros((h, w, 6))
                pp[..., 0] = 0.012 + rng.normal(0, 1e-3, (h, w))
                pp[..., 1] = -0.021 + rng.normal(0, 1e-3, (h, w))
                pp[..., 2] = yaw0 + np.linspace(-0.01, 0.01, w)[None, :] + rng.normal(0, 1e-3, (h, w))
                pp[..., 3:] = t + drift
                ret.range_image_pose_compressed = matrix_float(pp)
    for j in range(3):
        lab = frame.laser_labels.add()
        lab.box.center_x, lab.box.center_y, lab.box.center_z = 5.0 + 3 * j, -2.0 + j, 0.8
        lab.box.length, lab.box.width, lab.box.height, lab.box.heading = 4.2, 1.9, 1.6, 0.1 * j
        lab.type = 1 + j % 2
        lab.id = f"obj{index}_{j}"
        lab.num_lidar_points_in_box = 50
    img = frame.images.add()
    img.name = 1
    img.image = rng.bytes(20000)
    return frame


def write(out, seed, far):
    rng = np.random.default_rng(seed)
    with tf.io.TFRecordWriter(out) as w:
        for i in range(2):
            w.write(make_frame(rng, i, far).SerializeToString())


def top_pixel_pose(laser, dtype):
    top_pose = dataset_pb2.MatrixFloat.FromString(zlib.decompress(laser.ri_return1.range_image_pose_compressed))
    t = tf.cast(tf.reshape(tf.convert_to_tensor(top_pose.data), top_pose.shape.dims), dtype)
    r = transform_utils.get_rotation_matrix(t[..., 0], t[..., 1], t[..., 2])
    return transform_utils.get_transform(r, t[..., 3:])


def det3d_steps(frame, dtype):
    """The Det3D extract_points steps on the official utilities, with ``dtype`` inside."""
    xyz_all, feat_all = [], []
    for laser, calib in zip(sorted(frame.lasers, key=lambda x: x.name), sorted(frame.context.laser_calibrations, key=lambda x: x.name), strict=True):
        assert laser.name == calib.name
        pixel_pose = frame_pose = None
        if laser.name == dataset_pb2.LaserName.TOP:
            frame_pose = tf.expand_dims(tf.convert_to_tensor(np.reshape(np.array(frame.pose.transform), [4, 4])), 0)
            pixel_pose = tf.expand_dims(top_pixel_pose(laser, dtype), 0)
        for ret in (laser.ri_return1, laser.ri_return2):
            ri = dataset_pb2.MatrixFloat.FromString(zlib.decompress(ret.range_image_compressed))
            # float32 as Det3D writes it (tf.constant of a list); float64 all through for the f64 run
            const = tf.constant if dtype == tf.float32 else (lambda v: tf.constant(np.array(v, np.float64)))
            if len(calib.beam_inclinations) == 0:
                incl = range_image_utils.compute_inclination(
                    const([calib.beam_inclination_min, calib.beam_inclination_max]), height=ri.shape.dims[0])
            else:
                incl = const(list(calib.beam_inclinations))
            incl = tf.reverse(incl, axis=[-1])
            extrinsic = np.reshape(np.array(calib.extrinsic.transform), [4, 4])
            image = tf.reshape(tf.convert_to_tensor(ri.data), ri.shape.dims)
            mask = image[..., 0] > 0
            # the range image's own dtype is the output dtype: cast it for a float64 run
            cart = range_image_utils.extract_point_cloud_from_range_image(
                tf.expand_dims(tf.cast(image[..., 0], dtype), 0), tf.expand_dims(extrinsic, 0), tf.expand_dims(tf.convert_to_tensor(incl), 0),
                pixel_pose=pixel_pose, frame_pose=frame_pose, dtype=dtype)
            cart = tf.squeeze(cart, 0)
            where = tf.where(mask)
            xyz_all.append(tf.gather_nd(cart, where).numpy())
            feat_all.append(tf.gather_nd(image[..., 1:3], where).numpy())
    return np.concatenate(xyz_all), np.concatenate(feat_all)


def extract(src, out):
    arrays = {}
    for i, record in enumerate(tf.data.TFRecordDataset(src)):
        frame = dataset_pb2.Frame.FromString(record.numpy())
        range_images, cps, _, top_pose = frame_utils.parse_range_image_and_camera_projection(frame)
        calibs = sorted(frame.context.laser_calibrations, key=lambda c: c.name)
        for k in range(2):
            points, _ = frame_utils.convert_range_image_to_point_cloud(frame, range_images, cps, top_pose, ri_index=k)
            for c, p in zip(calibs, points, strict=True):
                arrays[f"f{i}_official_r{k}_l{c.name}"] = np.asarray(p)
        xyz, feat = det3d_steps(frame, tf.float32)
        arrays[f"f{i}_det3d_xyz"] = xyz.astype(np.float32)
        arrays[f"f{i}_det3d_feat"] = feat.astype(np.float32)
        arrays[f"f{i}_f64_xyz"] = det3d_steps(frame, tf.float64)[0]
    np.savez(out, **arrays)


if __name__ == "__main__":
    mode = sys.argv[1]
    if mode == "write":
        write(sys.argv[2], int(sys.argv[3]), sys.argv[4] == "1")
    elif mode == "extract":
        extract(sys.argv[2], sys.argv[3])
    else:
        raise SystemExit(f"unknown mode {mode}")
