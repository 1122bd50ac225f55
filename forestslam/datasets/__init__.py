"""Datasets: sequences (ROS bags, image folders), trajectories (TUM, KITTI, EuRoC), calibrations (ours
and Kalibr) and the synthetic forest renderer. Nothing here imports the SLAM stages."""
