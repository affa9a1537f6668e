# A tiny FastPillars for tests and the demo: same architecture family, 128 x 128 canvas, narrow
# layers, one block per stage (a full forward takes well under a second). Not a trained model.
name: tiny
input:
  point_features: [x, y, z, intensity, time_lag]
  pc_range: [-9.6, -9.6, -5.0, 9.6, 9.6, 3.0]
  pillar_size: 0.15                 # -> 128 x 128 canvas, 32 x 32 head map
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
  branches: {reg: 2, height: 1, dim: 3, rot: 2, vel: 2, iou: 1}
  tasks:
    - {class_names: [car], stride: 8}
    - {class_names: [pedestrian, bicycle], stride: 8}
test:
  score_threshold: 0.1
  post_center_range: [-12.0, -12.0, -10.0, 12.0, 12.0, 10.0]
  voxel_size: [0.075, 0.075]
  decode_origin: [-9.6, -9.6]
  rectifier: 0.5
  nms:
    class_specific: false
    pre_max_size: 200
    post_max_size: 40
    iou_threshold: 0.2
