# FastPillars, released nuScenes model: StiphyJay/FastPillars @ 1dcdcba,
# configs/nusc/fastpillars/nusc_fastpillars_015pillar_res34_2dconv_rep_6631.py (spec sections 1-10).
# Schema: docs/model.md.
name: nuscenes_fastpillars_6631
input:
  # Official loader: key frame + 9 sweeps, intensity on its raw 0-255 scale, time lag appended.
  point_features: [x, y, z, intensity, time_lag]
  pc_range: [-54.0, -54.0, -5.0, 54.0, 54.0, 3.0]
  pillar_size: 0.15                 # pillar_cfg.pool.bev = 0.075 * 2 -> 720 x 720 canvas
mape:
  channels: 64                      # mlps = [6 + num_input_features(2), 64] -> Linear 8 -> 64
  bn_eps: 1.0e-3
backbone:                           # RepMiddlePillarEncoder2X34_6631
  bn_eps: 1.0e-3
  stages:
    - {name: conv2, channels: 64, blocks: 6, stride: 1}
    - {name: conv3, channels: 128, blocks: 6, stride: 2}
    - {name: conv4, channels: 256, blocks: 3, stride: 2}
    - {name: conv5, channels: 512, blocks: 1, stride: 2}
neck:                               # RPNV2(layer_nums=[5,5], ds_num_filters=[256,256], us_num_filters=[128,128])
  block5_channels: 256
  block5_layers: 5
  block4_layers: 5
  deblock4_channels: 128
  deblock5_channels: 128
  bn_eps: 1.0e-3
head:                               # CenterHead_FP(share_conv_channel=64), SepHead(head_conv=64, final_kernel=3)
  shared_channels: 64
  head_channels: 64
  shared_bn_eps: 1.0e-5             # nn.BatchNorm2d default eps
  bn_eps: 1.0e-5
  branches: {reg: 2, height: 1, dim: 3, rot: 2, vel: 2, iou: 1}
  tasks:
    - {class_names: [car], stride: 8}
    - {class_names: [truck, construction_vehicle], stride: 8}
    - {class_names: [bus, trailer], stride: 8}
    - {class_names: [barrier], stride: 8}
    - {class_names: [motorcycle, bicycle], stride: 8}
    - {class_names: [pedestrian, traffic_cone], stride: 8}
test:                               # test_cfg (spec section 10)
  score_threshold: 0.1
  post_center_range: [-61.2, -61.2, -10.0, 61.2, 61.2, 10.0]
  voxel_size: [0.075, 0.075]
  decode_origin: [-54.0, -54.0]     # test_cfg.pc_range
  rectifier: 0.5
  nms:
    class_specific: false           # use_rotate_nms=True, use_multi_class_nms=False
    pre_max_size: 1000
    post_max_size: 83
    iou_threshold: 0.2
