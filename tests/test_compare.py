"""`forest-slam compare`: other systems' files (TUM, KITTI, EuRoC) and a run folder in one table and page."""

import numpy as np
import pytest

from forestslam.cli import main
from forestslam.datasets.trajectory import Trajectory
from frontend.geometry import R_to_quat_xyzw, make_T

D = 0.05   # the perturbation: every pose lifted or lowered by 5 cm, alternately


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


@pytest.fixture()
def files(tmp_path):
    n = 400                                   # a 63 m circle at 10 Hz: three 20 m RPE segments
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    stamps = 100.0 + 0.1 * np.arange(n)
    P = np.stack([make_T(_rot_z(x + np.pi / 2), [10 * np.cos(x), 10 * np.sin(x), 0.0]) for x in a])
    gt = Trajectory(stamps, P, "body")
    gt.write_tum(tmp_path / "gt.tum")
    gt.write_tum(tmp_path / "copy.tum")
    Q = P.copy()
    Q[:, 2, 3] += D * np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    Trajectory(stamps, Q, "body").write_tum(tmp_path / "perturbed.tum")
    # the same poses as KITTI (no stamps) and EuRoC (ns, w x y z)
    (tmp_path / "perturbed.kitti").write_text("".join(" ".join(f"{v:.9f}" for v in T[:3].reshape(-1)) + "\n" for T in Q))
    rows = ["#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"]
    for t, T in zip(stamps, Q):
        q = R_to_quat_xyzw(T[:3, :3])
        rows.append(f"{int(round(t * 1e9))},{T[0, 3]:.9f},{T[1, 3]:.9f},{T[2, 3]:.9f},{q[3]:.9f},{q[0]:.9f},"
                    f"{q[1]:.9f},{q[2]:.9f}")
    (tmp_path / "perturbed.csv").write_text("\n".join(rows) + "\n")
    return tmp_path


def _row(md: str, name: str) -> list[str]:
    line = next(ln for ln in md.splitlines() if ln.startswith(f"| {name} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_exact_copy_has_zero_ate_and_perturbed_the_expected_one(files, capsys):
    out = files / "cmp"
    assert main(["compare", "--gt", str(files / "gt.tum"), "--est", f"copy={files / 'copy.tum'}",
                 f"bumpy={files / 'perturbed.tum'}", "--out", str(out)]) == 0
    md = capsys.readouterr().out
    header = [c.strip() for c in md.splitlines()[0].strip("|").split("|")]
    assert header[:5] == ["trajectory", "RPE median %", "RPE median % all pairs", "ATE RMSE m", "path m"]
    copy, bumpy = _row(md, "copy"), _row(md, "bumpy")
    assert float(copy[3]) == 0.0 and float(copy[1]) == 0.0
    assert float(bumpy[3]) == pytest.approx(D, abs=1e-3)
    assert float(copy[4]) == pytest.approx(2 * np.pi * 10 * 399 / 400, abs=0.1)
    import json

    m = json.loads((out / "metrics.json").read_text())["trajectories"]
    assert m["copy"]["ate_rmse_m"] < 1e-9
    assert m["bumpy"]["ate_rmse_m"] == pytest.approx(D, rel=0.01)
    assert (out / "compare.md").read_text().startswith("| trajectory |")
    page = (out / "compare.html").read_text()
    assert "data:image/png;base64," in page and "bumpy" in page and "copy" in page
    assert (out / "trajectory_topdown.png").is_file()


@pytest.mark.parametrize("fmt,suffix", [("kitti", "kitti"), ("euroc", "csv")])
def test_kitti_and_euroc_files_give_the_same_numbers(files, capsys, fmt, suffix):
    assert main(["compare", "--gt", str(files / "gt.tum"), "--gt-format", "tum", "--format", fmt,
                 "--est", f"x={files / f'perturbed.{suffix}'}"]) == 0
    md = capsys.readouterr().out
    assert float(_row(md, "x")[3]) == pytest.approx(D, abs=1e-3)
    if fmt == "kitti":
        assert "ground truth's k-th stamp" in md


def test_kitti_with_another_pose_count_is_a_clear_error(files, capsys):
    short = files / "short.kitti"
    short.write_text("".join((files / "perturbed.kitti").read_text().splitlines(keepends=True)[:50]))
    assert main(["compare", "--gt", str(files / "gt.tum"), "--format", "kitti", "--est", f"s={short}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "short.kitti" in err[0] and "50 KITTI poses but 400 stamps" in err[0]


def test_run_folder_trajectories_are_added(files, capsys):
    run = files / "run"
    run.mkdir()
    gt = Trajectory.read_tum(files / "gt.tum")
    Trajectory(gt.stamps, gt.poses, "body").write_tum(run / "trajectory_odometry.tum")
    Trajectory(gt.stamps, gt.poses, "body").write_tum(run / "trajectory_ba.tum")
    assert main(["compare", "--gt", str(files / "gt.tum"), "--run", str(run),
                 "--est", f"bumpy={files / 'perturbed.tum'}"]) == 0
    md = capsys.readouterr().out
    assert float(_row(md, "forestslam-odometry")[3]) == 0.0 and float(_row(md, "forestslam-ba")[3]) == 0.0
    assert "forestslam-slam" not in md


def test_a_run_folder_of_an_older_version_still_compares(files, capsys):
    """Its config.yaml holds keys this version no longer has: only its calibration is read."""
    run = files / "old_run"
    run.mkdir()
    gt = Trajectory.read_tum(files / "gt.tum")
    Trajectory(gt.stamps, gt.poses, "body").write_tum(run / "trajectory_odometry.tum")
    (run / "config.yaml").write_text("name: synthetic\nseed: 0\nbackend:\n  solver: lm\ncalibration: null\n"
                                     "dataset:\n  lidar_topic: /velodyne_points\nloop:\n  sigma_rot_deg: 0.5\n"
                                     "mapping:\n  T_cam_lidar: null\n")
    assert main(["compare", "--gt", str(files / "gt.tum"), "--run", str(run)]) == 0
    assert float(_row(capsys.readouterr().out, "forestslam-odometry")[3]) == 0.0


def test_an_earlier_comparison_is_refused_without_overwrite(files, capsys):
    args = ["compare", "--gt", str(files / "gt.tum"), "--est", f"c={files / 'copy.tum'}", "--out", str(files / "o")]
    assert main(args) == 0
    assert main(args) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(args + ["--overwrite"]) == 0


def test_bad_kitti_and_euroc_rows_are_named(files):
    from forestslam.datasets.trajectory import TrajectoryError

    bad = files / "bad.kitti"
    bad.write_text("2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(TrajectoryError, match=r"bad.kitti:1: the 3x3 part is not a rotation"):
        Trajectory.read_kitti(bad, [0.0])
    bad = files / "bad.csv"
    bad.write_text("1000,0,0,0,1,0,0,0\n1000,0,0,0,1,0,0,0\n")
    with pytest.raises(TrajectoryError, match=r"bad.csv:2: timestamp 1000 ns does not follow"):
        Trajectory.read_euroc(bad)
