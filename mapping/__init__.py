"""Mapping: per-keyframe dense clouds, Open3D fusion, PLY export and comparison with ground-truth scans."""
