"""Bad input as a new user makes it (issue 17): every row ends in exit 2 (or a clean exit 0 where
the input is usable), a one-line message that names the file and the reason, no traceback, and an
output folder that is either complete or untouched. Bags are made here, small, never committed."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from forestslam.datasets.bagio import BagWriter, write_stereo_bag
from forestslam.cli import main
from forestslam.runfolder import MARKER, is_complete
from frontend.geometry import make_T

FAST = ["--features", "orb+bf", "-q"]


def cli(capsys, *argv: str) -> tuple[int, str, str]:
    """Run the CLI in this process: (exit code, stdout, stderr)."""
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def error_line(err: str) -> str:
    """The one `error:` line of stderr (log lines may come before it); no traceback anywhere."""
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ": error: " in ln]
    assert len(lines) == 1, err
    return lines[0]


# --- sequences -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """A 30-frame synthetic forest bag (240x150) with calibration, ground truth and scan."""
    from forestslam.datasets.synth import synthesize

    d = tmp_path_factory.mktemp("synth")
    res = synthesize(d, "s", 30, "straight", seed=2, scale=0.25, progress=False, still_s=0.3,
                     map_spacing=0.1, map_radius=6.0)
    return Path(res["bag"])


def copy_seq(bag: Path, dest: Path, name: str = "x", gt_map: bool = False) -> Path:
    """Copy `bag` and its calibration (and scan) to dest/name.*; returns the new bag."""
    dest.mkdir(parents=True, exist_ok=True)
    out = dest / f"{name}.bag"
    shutil.copyfile(bag, out)
    shutil.copyfile(bag.with_suffix(".calib.yaml"), dest / f"{name}.calib.yaml")
    if gt_map:
        shutil.copyfile(bag.with_suffix(".gt_map.ply"), dest / f"{name}.gt_map.ply")
    return out


def small_calib(w: int, h: int) -> dict:
    cam = {"fx": 0.8 * w, "fy": 0.8 * w, "cx": w / 2, "cy": h / 2, "distortion": [0.0, 0.0, 0.0, 0.0],
           "width": w, "height": h}
    return {"calibration": {"left": dict(cam), "right": dict(cam),
                            "T_left_right": make_T(np.eye(3), [0.25, 0, 0]).tolist()}}


def tiny_bag(path: Path, n: int = 10, w: int = 80, h: int = 50, black: bool = False, gt: bool = False) -> Path:
    """n stereo pairs of random texture (or black), 10 Hz, calibration beside the bag."""
    rng = np.random.default_rng(0)

    def frames():
        for k in range(n):
            img = np.zeros((h, w, 3), np.uint8) if black else rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
            yield 100.0 + 0.1 * k, img, img.copy()

    poses = [(100.0 + 0.1 * k, make_T(np.eye(3), [0.1 * k, 0, 0])) for k in range(n)] if gt else None
    write_stereo_bag(path, frames(), poses)
    path.with_suffix(".calib.yaml").write_text(yaml.safe_dump(small_calib(w, h)))
    return path


def corrupt(path: Path, start: int, data: bytes) -> None:
    b = bytearray(path.read_bytes())
    b[start:start + len(data)] = data[: max(0, len(b) - start)]
    path.write_bytes(bytes(b))


# --- row 1: corrupt chunk -------------------------------------------------------------------
def test_corrupt_chunk_is_named_with_its_offset_and_can_be_skipped(synth, tmp_path, capsys):
    bag = copy_seq(synth, tmp_path)
    size = bag.stat().st_size
    corrupt(bag, size // 3, np.random.default_rng(1).integers(0, 256, 1 << 20, dtype=np.uint8).tobytes())
    out = tmp_path / "out"
    for argv in (["info", "--bag", bag], ["run", "--bag", bag, "--out", out, *FAST]):
        code, _, err = cli(capsys, *argv)
        line = error_line(err)
        assert code == 2
        assert f"{bag}: corrupt chunk at byte " in line and "rosbag reindex" in line and "--skip-corrupt" in line
    assert not out.exists() and not list(tmp_path.glob(".out.partial-*"))
    code, stdout, err = cli(capsys, "info", "--bag", bag, "--skip-corrupt")
    assert code == 0, err
    lost = int(stdout.split("'frames_lost_to_corruption': ")[1].split("}")[0].split(",")[0])
    assert 0 < lost < 30 and "'corrupt_chunks': " in stdout


# --- row 2: same topic ------------------------------------------------------------------------
def test_right_topic_equal_to_left_topic(tmp_path, capsys):
    bag = tiny_bag(tmp_path / "t.bag")
    code, _, err = cli(capsys, "info", "--bag", bag, "--set", "dataset.right_topic=/dalsa_rgb/left/image_raw")
    assert code == 2
    assert "left and right topics are the same (/dalsa_rgb/left/image_raw)" in error_line(err)


# --- rows 3-6: calibration -------------------------------------------------------------------
def _bad_calib(synth: Path, tmp_path: Path, edit) -> Path:
    data = yaml.safe_load(synth.with_suffix(".calib.yaml").read_text())
    edit(data["calibration"])
    p = tmp_path / "bad.calib.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def _skew(c):
    c["T_left_right"][0][1] = 0.5
    c["T_left_right"][1][0] = 0.3


def _scale2(c):
    for i in range(3):
        for j in range(3):
            c["T_left_right"][i][j] *= 2


def _body5(c):
    c["T_body_cam"][0][0] = 5


def _flip(c):
    c["T_left_right"][0][3] *= -1


def _missing(c):
    del c["left"]["fx"]


def _extra(c):
    c["right"]["skew"] = 0.0


def _wrongtype(c):
    c["left"]["width"] = "wide"


@pytest.mark.parametrize("edit, expect", [
    (_skew, "calibration.T_left_right: rotation is not orthonormal (max |R^T R - I| = 0.8"),
    (_scale2, "calibration.T_left_right: rotation is not orthonormal (max |R^T R - I| = 3"),
    (_body5, "calibration.T_body_cam: rotation is not orthonormal (max |R^T R - I| = 25)"),
    (_flip, "calibration.T_left_right: baseline sign: the right camera must be at +x of the left camera"),
    (_missing, "calibration.left.fx: missing required key"),
    (_extra, "calibration.right.skew: unknown key"),
    (_wrongtype, "calibration.left.width: Input should be a valid integer"),
])
def test_bad_calibration_is_rejected_on_load(synth, tmp_path, capsys, edit, expect):
    calib = _bad_calib(synth, tmp_path, edit)
    out = tmp_path / "out"
    code, _, err = cli(capsys, "run", "--bag", synth, "--calib", calib, "--out", out, *FAST)
    line = error_line(err)
    assert code == 2
    assert f"invalid config {calib}: " in line and expect in line, line
    assert not out.exists() and not list(tmp_path.glob(".out.*"))


# --- rows 7-8: tracking health --------------------------------------------------------------
@pytest.mark.parametrize("with_map", [False, True])
def test_all_black_frames_fail_with_the_reason(tmp_path, capsys, with_map):
    bag = tiny_bag(tmp_path / "k.bag", n=40, black=True, gt=with_map)
    if with_map:
        from mapping.fusion import write_ply
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).normal(size=(200, 3))))
        write_ply(tmp_path / "k.gt_map.ply", pcd)
    out = tmp_path / "out"
    code, _, err = cli(capsys, "run", "--bag", bag, "--out", out, *FAST)
    line = error_line(err)
    assert code == 2
    assert f"{bag}: tracking never initialised: 40 of 40 frames had fewer than 10 stereo points" in line
    assert not out.exists()     # no trajectory that looks like a result
    partial = list(tmp_path.glob(".out.partial-*"))
    assert len(partial) == 1 and not list(partial[0].glob("*.tum")) and not (partial[0] / MARKER).exists()
    assert "tracking never initialised" in (partial[0] / "run.log").read_text()


def test_failed_fraction_is_configurable(tmp_path, capsys):
    from forestslam.config import load_config
    from forestslam.errors import UserError
    from forestslam.pipeline import check_tracking_health

    cfg = load_config(None, ["odometry.max_failed_fraction=0.25"])
    check_tracking_health({"not_initialised": 0}, 40, 10, cfg, Path("b.bag"))
    with pytest.raises(UserError, match=r"tracking failed on 11 of 40 frames .*max_failed_fraction = 0.25"):
        check_tracking_health({"not_initialised": 0}, 40, 11, cfg, Path("b.bag"))


# --- rows 9, 12: gaps; an earlier run in --out ------------------------------------------------
def drop_frames(src: Path, dst: Path, drop: range) -> Path:
    """Copy a bag without the image pairs whose frame number (in stamp order) is in `drop`."""
    from rosbags.highlevel import AnyReader

    with AnyReader([src]) as r, BagWriter(dst) as w:
        seen: dict[str, int] = {}
        for c, t, raw in r.messages():
            msg = r.deserialize(raw, c.msgtype)
            if c.msgtype.endswith("Image"):
                k = seen.get(c.topic, 0)
                seen[c.topic] = k + 1
                if k in drop:
                    continue
            w.write(c.topic, msg, t * 1e-9, c.msgtype)
    shutil.copyfile(src.with_suffix(".calib.yaml"), dst.with_suffix(".calib.yaml"))
    return dst


def test_stamp_gap_is_counted_and_an_earlier_run_is_refused_then_replaced(synth, tmp_path, capsys, caplog):
    bag = drop_frames(synth, tmp_path / "g.bag", range(15, 26))
    out = tmp_path / "out"
    args = ["run", "--bag", bag, "--out", out, *FAST, "--loop", "off", "--set", "mapping.enabled=false"]
    code, _, err = cli(capsys, *args)
    assert code == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["unpaired"]["stamp_gaps"] == 1 and m["unpaired"]["frames_in_gaps"] == 11
    assert m["stamp_gaps"][0]["after_frame"] == 14 and m["stamp_gaps"][0]["frames_missing"] == 11
    assert "1 stamp gap(s) longer than 1.5 frame periods" in (out / "run.log").read_text()
    assert is_complete(out) and not list(tmp_path.glob(".out.*"))

    (out / "stale.txt").write_text("from an earlier run")
    code, _, err = cli(capsys, *args)
    assert code == 2
    assert f"--out {out}: the folder holds an earlier run" in error_line(err) and "--overwrite" in err
    assert (out / "stale.txt").is_file()
    code, _, err = cli(capsys, *args, "--overwrite")
    assert code == 0, err
    assert not (out / "stale.txt").exists() and is_complete(out) and (out / "trajectory_odometry.tum").is_file()
    assert not list(tmp_path.glob(".out.*"))


def test_motion_model_is_scaled_by_the_gap():
    """The tracker's prediction over a gap repeats the last motion by the gap's length in periods."""
    from frontend.tracker import scale_motion

    T = make_T(np.eye(3), [0.1, 0, 0])
    assert np.allclose(scale_motion(T, 12.0)[:3, 3], [1.2, 0, 0])


# --- rows 10-11: --out that cannot be used --------------------------------------------------
def test_out_naming_a_file(tmp_path, capsys):
    bag = tiny_bag(tmp_path / "t.bag")
    f = tmp_path / "taken"
    f.write_text("x")
    code, _, err = cli(capsys, "run", "--bag", bag, "--out", f, *FAST)
    assert code == 2 and f"--out {f}: exists and is not a folder" in error_line(err)
    assert f.read_text() == "x"


def test_out_inside_a_read_only_folder(tmp_path, capsys, monkeypatch):
    bag = tiny_bag(tmp_path / "t.bag")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    if os.access(ro, os.W_OK):  # root ignores the mode bits: refuse as the file system would
        real = Path.mkdir

        def mkdir(self, *a, **k):
            if self.parent == ro:
                raise PermissionError(13, "Permission denied", str(self))
            return real(self, *a, **k)

        monkeypatch.setattr(Path, "mkdir", mkdir)
    try:
        code, _, err = cli(capsys, "run", "--bag", bag, "--out", ro / "out", *FAST)
    finally:
        ro.chmod(0o755)
    line = error_line(err)
    assert code == 2 and f"--out {ro / 'out'}: cannot write in {ro}: Permission denied (the folder is read-only)" in line
    assert list(ro.iterdir()) == []


# --- row 13: SIGINT ---------------------------------------------------------------------------
def test_sigint_leaves_no_complete_looking_output(synth, tmp_path):
    bag = copy_seq(synth, tmp_path)
    out = tmp_path / "out"
    # the child gets the default SIGINT disposition, as under a terminal: a process started in the
    # background by a shell script inherits SIGINT ignored, and Python then never interrupts
    p = subprocess.Popen([sys.executable, "-m", "forestslam.cli", "run", "--bag", str(bag), "--out", str(out), *FAST],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    log = None
    while time.time() < deadline and p.poll() is None:
        logs = list(tmp_path.glob(".out.partial-*/run.log"))
        if logs and "sequence" in logs[0].read_text():
            log = logs[0]
            break
        time.sleep(0.05)
    assert log is not None, "the run never started"
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err
    assert not out.exists()
    assert "run interrupted" in log.read_text()
    assert not (log.parent / "metrics.json").exists() and not (log.parent / MARKER).exists()


def test_ctrl_c_while_an_extension_loads_is_an_interruption(synth, tmp_path, capsys, monkeypatch):
    """Ctrl-C during `import gtsam` reaches Python as pybind11's ImportError("initialization
    failed") raised from the KeyboardInterrupt: still exit 130 and one line, logged, no --out."""
    import forestslam.pipeline as pipeline

    def interrupted_import(*a, **k):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as e:
            raise ImportError("initialization failed") from e

    monkeypatch.setattr(pipeline, "build_stages", interrupted_import)
    bag = copy_seq(synth, tmp_path)
    out = tmp_path / "out"
    code, _, err = cli(capsys, "run", "--bag", bag, "--out", out, *FAST)
    assert code == 130 and "Traceback" not in err
    assert err.strip().splitlines()[-1] == "forest-slam run: interrupted; no output folder was completed"
    assert not out.exists()
    logs = list(tmp_path.glob(".out.partial-*/run.log"))
    assert len(logs) == 1 and "run interrupted (SIGINT while ImportError)" in logs[0].read_text()


# --- rows 14-15: eval -------------------------------------------------------------------------
def tum_rows(n: int = 30) -> list[list[float]]:
    return [[1.0 + 0.1 * k, 0.1 * k, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0] for k in range(n)]


def write_tum(path: Path, rows) -> Path:
    path.write_text("# frame: left_camera\n" + "".join(" ".join(repr(float(v)) for v in r) + "\n" for r in rows))
    return path


@pytest.mark.parametrize("which, edit, expect", [
    ("est", lambda r: r[5].__setitem__(1, float("nan")), "{est}:7: NaN in tx"),
    ("gt", lambda r: r[3].__setitem__(4, float("nan")), "{gt}:5: NaN in qx"),
    ("gt", lambda r: r[3].__setitem__(7, 0.5), "{gt}:5: quaternion (qx qy qz qw) has norm 0.5, not 1"),
    ("est", lambda r: r[8].__setitem__(0, float("nan")), "{est}:10: NaN in t"),
    ("est", lambda r: r[8].__setitem__(0, 0.5), "{est}:10: stamp 0.500000000 is before the stamp 1.700000000 of line 9"),
    ("gt", lambda r: r.insert(4, list(r[3])), "{gt}:6: stamp 1.300000000 repeats the stamp 1.300000000 of line 5"),
    ("est", lambda r: r.__setitem__(slice(4, 6), [r[5], r[4]]), "{est}:7: stamp 1.400000000 is before the stamp 1.500000000 of line 6"),
])
def test_eval_names_file_and_line(tmp_path, capsys, which, edit, expect):
    rows = {"est": tum_rows(), "gt": tum_rows()}
    edit(rows[which])
    est, gt = write_tum(tmp_path / "est.tum", rows["est"]), write_tum(tmp_path / "gt.tum", rows["gt"])
    code, _, err = cli(capsys, "eval", "--est", est, "--gt", gt, "--segment", "1")
    assert code == 2 and expect.format(est=est, gt=gt) in error_line(err)


# --- row 16: weights --------------------------------------------------------------------------
def test_weights_every_missing_or_empty_file_is_named(tmp_path, capsys, monkeypatch):
    bag = tiny_bag(tmp_path / "t.bag")
    wdir = tmp_path / "w"
    wdir.mkdir()
    monkeypatch.setenv("FORESTSLAM_WEIGHTS", str(tmp_path / "none"))
    monkeypatch.setenv("HOME", str(tmp_path))
    args = ["run", "--bag", bag, "--out", tmp_path / "o", "--features", "superpoint+superglue", "-q",
            "--set", f"features.weights_dir={wdir}"]
    code, _, err = cli(capsys, *args)
    assert code == 2 and "weights file(s) not found: superpoint_v1.pth, superglue_outdoor.pth" in err
    (wdir / "superpoint_v1.pth").write_bytes(b"")
    (wdir / "superglue_outdoor.pth").write_bytes(b"")
    code, _, err = cli(capsys, *args)
    line = error_line(err)
    assert code == 2
    for f in ("superpoint_v1.pth", "superglue_outdoor.pth"):
        assert f"{wdir / f}: the file is empty (0 bytes" in line
    assert not (tmp_path / "o").exists()


# --- fuzz -------------------------------------------------------------------------------------
class _Hang(Exception):
    pass


def test_fuzz_random_byte_corruptions_of_a_tiny_bag(tmp_path, capsys):
    """Random byte ranges overwritten in a 10-frame bag: `info` ends in exit 0 (skipped frames
    counted) or exit 2 with a message naming the bag; never a traceback, never a hang."""
    clean = tiny_bag(tmp_path / "clean.bag", n=10, w=80, h=50, gt=True)
    data = clean.read_bytes()
    rng = np.random.default_rng(17)

    def alarm(*_):
        raise _Hang()

    old = signal.signal(signal.SIGALRM, alarm)
    outcomes = {0: 0, 2: 0}
    try:
        for case in range(24):
            bag = tmp_path / f"f{case}.bag"
            shutil.copyfile(clean.with_suffix(".calib.yaml"), bag.with_suffix(".calib.yaml"))
            b = bytearray(data)
            start = int(rng.integers(0, len(b)))
            n = int(rng.choice([1, 4, 64, 4096, 65536]))
            b[start:start + n] = rng.integers(0, 256, len(b[start:start + n]), dtype=np.uint8).tobytes()
            bag.write_bytes(bytes(b))
            for extra in ([], ["--skip-corrupt"]):
                signal.alarm(20)
                try:
                    code = main(["info", "--bag", str(bag), *extra])
                except _Hang:
                    pytest.fail(f"case {case} (bytes {start}+{n}, {extra}): hang")
                finally:
                    signal.alarm(0)
                _, err = capsys.readouterr()
                assert code in (0, 2), (case, start, n, err)
                assert "Traceback" not in err, (case, start, n, err)
                if code == 2:
                    assert str(bag) in error_line(err), (case, start, n, err)
                outcomes[code] += 1
    finally:
        signal.signal(signal.SIGALRM, old)
    assert outcomes[2] > 0      # the corruptions did hit something
