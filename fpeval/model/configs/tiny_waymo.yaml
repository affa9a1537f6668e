# A tiny Waymo-style FastPillars for tests: one 3-class task, no velocity branch, class-specific
# NMS with per-class settings (the path of waymo_fastpillars_6631.yaml at toy size).
name: tiny_waymo
input:
  point_features: [x, y, z, intensity, elongation]
  pc_range: [-12.8, -12.8, -2.0, 12.8, 12.8, 4.0]
  pillar_size: 0.2                  # -> 128 x 128 canvas, 32 x 32 head map
mape:
  channels: 16
  bn_eps: 1.0e-3
backbone:
  bn_eps: 1.0e-3
  stages:
    - {name: conv2, channels: 16, blocks: 1, stride: 1}
    - {name: conv3, channels: 24, blocks: 1, stride: 2}
    - {name: conv4, channels: 32, blocks: 1, stride: 2}
    - {name: conv5, channels: 48, blocks: 1, stride: 2}
neck:
  block5_channels: 32
  block5_layers: 1
  block4_layers: 1
  deblock4_channels: 16
  deblock5_channels: 16
  bn_eps: 1.0e-3
head:
  shared_channels: 16
  head_channels: 16
  shared_bn_eps: 1.0e-5
  bn_eps: 1.0e-5
  branches: {reg: 2, height: 1, dim: 3, rot: 2, iou: 1}
  tasks:
    - {class_names: [VEHICLE, PEDESTRIAN, CYCLIST], stride: 8}
test:
  score_threshold: 0.1
  post_center_range: [-16.0, -16.0, -10.0, 16.0, 16.0, 10.0]
  voxel_size: [0.1, 0.1]
  decode_origin: [-12.8, -12.8]
  rectifier: [0.68, 0.71, 0.65]
  nms:
    class_specific: true
    pre_max_size: [300, 200, 200]
    post_max_size: [60, 40, 40]
    iou_threshold: [0.8, 0.55, 0.55]
