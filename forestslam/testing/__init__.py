"""Exact synthetic scenes for tests and benchmarks: textured planes ray-cast by a stereo camera with a
known motion (planar_scene), and keyframe/landmark sequences for the back end (backend_scenes)."""
