# The motion-blur ablation (the original's Table 5.4): odometry-only runs, so the front end alone
# is compared. Use with
#   forest-slam ablate --bag B --config configs/ablation_blur.yaml \
#       --features orb+bf,superpoint+superglue,aliked+lightglue --blur 0,10,20 --out runs/ablate
# On short synthetic sequences the 20 m leaderboard segment leaves one or two segments: 5 m here.
name: ablation_blur
mode: stereo
dataset:
  max_frames: 200
  lidar_topic: null
loop:
  enabled: false
mapping:
  enabled: false
eval:
  rpe_segment_m: 5.0
