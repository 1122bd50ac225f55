# BotanicGarden RGB stereo at 960x600 (downsampled bags). Values: ../shared/reference/botanicgarden.md
name: botanic_garden
mode: stereo
calibration:
  body_name: xsens
  left:   # rgb0
    fx: 642.9165664800531
    fy: 641.9171825800378
    cx: 460.1840658156501
    cy: 308.5846449100310
    distortion: [-0.060164620903866, 0.094005180631043, 0.0, 0.0]
    width: 960
    height: 600
  right:  # rgb1
    fx: 644.4385505412966
    fy: 643.5879520187435
    cx: 455.1775919513420
    cy: 304.1616226347153
    distortion: [-0.057705696896734, 0.086955444511364, 0.0, 0.0]
    width: 960
    height: 600
  T_left_right:   # T_rgb0_rgb1
    - [0.999994564612669, -0.00327143011166783, -0.000410475508767800, 0.253736175410149]
    - [0.00326819763481066, 0.999965451959397, -0.00764289028177120, -0.000362553856124796]
    - [0.000435464509051199, 0.00764150722461529, 0.999970708440001, -0.000621002717451192]
    - [0.0, 0.0, 0.0, 1.0]
  T_body_cam:     # T_xsens_rgb0
    - [-0.00140533, -0.00896721, 0.99995881, 0.18377395]
    - [-0.99999022, 0.0042065, -0.00136765, 0.14789743]
    - [-0.00419407, -0.99995095, -0.00897304, -0.0087318]
    - [0.0, 0.0, 0.0, 1.0]
dataset:
  left_topic: /dalsa_rgb/left/image_raw
  right_topic: /dalsa_rgb/right/image_raw
  gt_topic: /gt_poses
  lidar_topic: /velodyne_points
  pair_tolerance_s: 0.005
eval:
  rpe_segment_m: auto        # leaderboard: 100 m segments, 20 m below 300 m path length
  rpe_short_segment_m: 20.0
  rpe_long_segment_m: 100.0
  rpe_short_path_m: 300.0
