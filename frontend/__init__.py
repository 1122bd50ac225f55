"""Front end: what one stereo frame pair becomes (features, matches, depth, odometry, keyframes)."""
