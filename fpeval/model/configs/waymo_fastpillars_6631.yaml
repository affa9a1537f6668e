# FastPillars on Waymo, reconstructed from the paper's appendix (AAAI 2024, arXiv 2302.02367;
# spec section 14). The official repository ships no Waymo config, no Waymo weights, and not the
# class-specific NMS function: the settings below are the paper's numbers on the released
# 6631 architecture. Schema: docs/model.md.
name: waymo_fastpillars_6631
input:
  # CenterPoint-style Waymo loader, one sweep: x, y, z, tanh(intensity), elongation.
  point_features: [x, y, z, intensity, elongation]
  pc_range: [-75.2, -75.2, -2.0, 75.2, 75.2, 4.0]
  pillar_size: 0.2                  # -> 752 x 752 canvas, 188 x 188 head map (0.8 m cells)
mape:
  channels: 64
  bn_eps: 1.0e-3
backbone:
  bn_eps: 1.0e-3
  stages:
    - {name: conv2, channels: 64, blocks: 6, stride: 1}
    - {name: conv3, channels: 128, blocks: 6, stride: 2}
    - {name: conv4, channels: 256, blocks: 3, stride: 2}
    - {name: conv5, channels: 512, blocks: 1, stride: 2}
neck:
  block5_channels: 256
  block5_layers: 5
  block4_layers: 5
  deblock4_channels: 128
  deblock5_channels: 128
  bn_eps: 1.0e-3
head:
  shared_channels: 64
  head_channels: 64
  shared_bn_eps: 1.0e-5
  bn_eps: 1.0e-5
  branches: {reg: 2, height: 1, dim: 3, rot: 2, iou: 1}   # no velocity: 7-d boxes
  tasks:
    - {class_names: [VEHICLE, PEDESTRIAN, CYCLIST], stride: 8}
test:
  score_threshold: 0.1
  post_center_range: [-80.0, -80.0, -10.0, 80.0, 80.0, 10.0]   # CenterPoint Waymo value
  voxel_size: [0.1, 0.1]
  decode_origin: [-75.2, -75.2]
  rectifier: [0.68, 0.71, 0.65]     # paper: Vehicle, Pedestrian, Cyclist
  nms:
    class_specific: true            # AFDetV2-style class-specific NMS (paper)
    pre_max_size: [2048, 1024, 1024]  # docstring of reorganize_test_cfg_for_multi_tasks
    post_max_size: [300, 150, 150]
    iou_threshold: [0.8, 0.55, 0.55]  # paper
