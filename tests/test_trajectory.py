"""Trajectory: TUM round trip, header frame, evo conversion, interpolation."""

import numpy as np
import pytest

from forestslam.datasets.trajectory import Trajectory, TrajectoryError
from frontend.geometry import make_T, pose_error
from scipy.spatial.transform import Rotation, Slerp


def _traj(n=20):
    stamps = 100.0 + 0.1 * np.arange(n)
    poses = np.stack([make_T(Rotation.from_euler("z", 3 * i, degrees=True).as_matrix(), [0.1 * i, 0.02 * i, 0.0])
                      for i in range(n)])
    return Trajectory(stamps, poses, "body")


def test_tum_round_trip_keeps_frame_and_poses(tmp_path):
    t = _traj()
    p = tmp_path / "t.tum"
    t.write_tum(p)
    assert p.read_text().startswith("# frame: body")
    r = Trajectory.read_tum(p)
    assert r.frame == "body"
    np.testing.assert_allclose(r.stamps, t.stamps)
    np.testing.assert_allclose(r.poses, t.poses, atol=1e-8)
    e = r.to_evo()
    back = Trajectory.from_evo(e, "body")
    np.testing.assert_allclose(back.poses, t.poses, atol=1e-8)


def test_interpolation_halfway_and_outside():
    t = _traj()
    s = np.array([99.0, 100.05, 101.0])
    it, covered = t.interpolate(s)
    assert covered.tolist() == [False, True, True]
    expected = make_T(Rotation.from_euler("z", 1.5, degrees=True).as_matrix(), [0.05, 0.01, 0.0])
    d, a = pose_error(it.poses[0], expected)
    assert d < 1e-9 and a < 1e-6


def test_interpolation_is_each_neighbour_pairs_slerp_and_skips_gaps():
    t = _traj()
    t.stamps[12:] += 1.0                      # a 1.1 s gap between poses 11 and 12
    s = np.array([100.05, 100.0, 101.05, 101.6, 102.25, 102.9, 104.0])
    it, covered = t.interpolate(s, max_gap_s=0.5)
    assert covered.tolist() == [True, True, True, False, True, True, False]
    np.testing.assert_array_equal(it.stamps, s[covered])
    for q, T in zip(it.stamps, it.poses):
        k = min(max(int(np.searchsorted(t.stamps, q, side="right")), 1), len(t) - 1)
        a = (q - t.stamps[k - 1]) / (t.stamps[k] - t.stamps[k - 1])
        R = Slerp([0.0, 1.0], Rotation.from_matrix(t.poses[k - 1:k + 1, :3, :3]))([a]).as_matrix()[0]
        np.testing.assert_allclose(T[:3, :3], R, atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], (1 - a) * t.poses[k - 1, :3, 3] + a * t.poses[k, :3, 3], atol=1e-12)
    _, covered = t.interpolate(s)             # no gap limit: everything inside the span
    assert covered.tolist() == [True, True, True, True, True, True, False]


def test_bad_tum_line_names_file_and_line(tmp_path):
    p = tmp_path / "bad.tum"
    p.write_text("1 2 3\n")
    with pytest.raises(TrajectoryError, match=r"bad.tum:1"):
        Trajectory.read_tum(p)
