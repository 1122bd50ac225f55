# Synthetic forest bags written by `forest-slam synth`. The calibration comes from the
# `<name>.calib.yaml` written beside each bag (found automatically by `forest-slam run`).
name: synthetic
mode: stereo
dataset:
  left_topic: /dalsa_rgb/left/image_raw
  right_topic: /dalsa_rgb/right/image_raw
  gt_topic: /gt_poses
  lidar_topic: /velodyne_points    # written by `synth --lidar`; used by mapping.source lidar|both and mono runs
mapping:
  lidar_max_range_m: 14.0           # the ground-truth scan reaches 15 m from the path
eval:
  rpe_segment_m: auto
