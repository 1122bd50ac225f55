"""Exact synthetic scenes for tests and benchmarks: textured planes ray-cast by a stereo camera with a
known motion (planar_scene), keyframe/landmark sequences for the back end (backend_scenes), and
the shifted texture pair of the feature front ends (textures)."""
