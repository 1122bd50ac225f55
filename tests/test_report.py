"""report.html is one self-contained page whose pictures render in a real headless Chromium."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from forestslam.evaluation.trajectory import evaluate_many
from forestslam.reporting.plots import plot_run
from forestslam.reporting.report import build_report_html, write_report
from forestslam.datasets.trajectory import Trajectory
from frontend.geometry import make_T

CHROMIUM = "/usr/bin/chromium"


def _circle(n: int = 300, radius: float = 8.0, drift: float = 0.0) -> Trajectory:
    a = np.linspace(0, 2 * np.pi * 1.1, n)
    P = []
    for k, ak in enumerate(a):
        c, s = np.cos(ak), np.sin(ak)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        r = radius * (1 + drift * k / n)
        P.append(make_T(R, np.array([r * np.cos(ak), r * np.sin(ak), 0.1 * np.sin(3 * ak)])))
    return Trajectory(10.0 + np.arange(n) * 0.1, np.stack(P), "body")


@pytest.fixture()
def run_dir(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    run.mkdir()
    gt = _circle()
    trajs = {"odometry": _circle(drift=0.08), "slam": _circle(drift=0.01)}
    rows = evaluate_many(trajs, gt, segment_m=10.0)
    # as the pipeline calls it: loops as keyframe ids, located through keyframe id -> frame index
    pics = plot_run(run, trajs, gt, loops=[(0, 7)], kf_frame_index={0: 5, 7: 290},
                    metrics={"rpe_segment_m": 10.0, "trajectories": {r.name: r for r in rows}})
    assert sorted(p.name for p in pics) == ["ate_heatmap_odometry.png", "ate_heatmap_slam.png", "loops.png",
                                            "rpe_along_path.png", "trajectory_topdown.png",
                                            "trajectory_xyz_speed.png"]
    assert all(p.stat().st_size > 5000 for p in pics)
    (run / "map_topdown.png").write_bytes(pics[0].read_bytes())     # a map view, as mapping writes it
    metrics = {
        "sequence": "synthetic <loop>",
        "frames": 300, "keyframes": 42,
        "trajectories": {r.name: r.to_dict() for r in rows},
        "timings": {"total_s": 12.5, "local_ba_ms": {"median": 40.0, "p95": 80.0}},
        "tracking": {"failures": 0},
        "loop": {"accepted": 1, "false": 0},
    }
    (run / "metrics.json").write_text(json.dumps(metrics))
    (run / "config.yaml").write_text("features:\n  name: aliked+lightglue\n")
    return run


def test_report_content_is_self_contained(run_dir: Path):
    page = build_report_html(run_dir)
    n_img = page.count("<img ")
    assert n_img == 7 and page.count('src="data:image/png;base64,') == 7
    assert page.index("trajectory_topdown.png") < page.index("rpe_along_path.png") < page.index("map_topdown.png")
    assert "src=\"http" not in page and "src=\"file" not in page
    assert "synthetic &lt;loop&gt;" in page                 # escaped
    assert "aliked+lightglue" in page and "local_ba_ms.p95" in page
    assert re.search(r"<td>odometry</td><td>\d+\.\d{3}</td>", page)


def test_report_tolerates_an_empty_folder(tmp_path: Path):
    page = build_report_html(tmp_path)
    assert "no metrics.json" in page and "no pictures" in page and "<img " not in page


def test_report_images_render_in_headless_chromium(run_dir: Path, tmp_path: Path):
    if not Path(CHROMIUM).exists() and not shutil.which("chromium"):
        pytest.skip("chromium is not installed (tools/install_system_deps.sh installs it)")
    exe = CHROMIUM if Path(CHROMIUM).exists() else shutil.which("chromium")
    report = write_report(run_dir)
    assert report == run_dir / "report.html" and report.is_file()
    n_img = report.read_text().count("<img ")
    flags = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             "--disable-dev-shm-usage", "--virtual-time-budget=5000"]
    url = report.resolve().as_uri()
    dom = subprocess.run([*flags, f"--user-data-dir={tmp_path / 'profile1'}", "--dump-dom", url],
                         capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    m = re.search(r'<div id="img-check"[^>]*>', dom.stdout)
    assert m, "img-check element missing in the dumped DOM:\n" + dom.stdout[-1000:]
    ok = int(re.search(r'data-ok="(\d+)"', m.group(0)).group(1))
    total = int(re.search(r'data-total="(\d+)"', m.group(0)).group(1))
    assert ok == total == n_img == 7

    shot = tmp_path / "shot.png"
    r = subprocess.run([*flags, f"--user-data-dir={tmp_path / 'profile2'}", f"--screenshot={shot}",
                        "--window-size=1200,1600", url], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and shot.is_file(), r.stderr[-2000:]
    from PIL import Image

    img = np.asarray(Image.open(shot).convert("RGB"), dtype=float)
    assert img.shape[0] >= 1000 and img.shape[1] >= 1000
    assert img.std() > 10.0                      # text, tables and plots, not a blank page
    assert len(np.unique(img.reshape(-1, 3)[::7], axis=0)) > 50   # plot colours present
