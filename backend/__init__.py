"""Back end: the GTSAM keyframe factor graph (local BA over stereo landmarks, loop factors, global optimisation)."""
