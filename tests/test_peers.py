"""The ORB-SLAM3 peer: the vocabulary we train is a valid DBoW2 text file; without pyorbslam3 the
command says how to install it; with it (installed separately, GPL-3.0) a stereo run gives a TUM
trajectory close to the ground truth."""

import numpy as np
import pytest

from forestslam.cli import main
from forestslam.peers import orbslam3 as peer


def test_trained_vocabulary_is_a_dbow2_text_file(tmp_path):
    rng = np.random.default_rng(0)
    descs = [rng.integers(0, 256, (300, 32), dtype=np.uint8) for _ in range(6)]
    n_words = peer.train_vocabulary(descs, tmp_path / "voc.txt", k=5, levels=2)
    lines = (tmp_path / "voc.txt").read_text().split("\n")
    assert lines[0] == "5 2 0 0" and lines[-1] != ""                  # header; no empty last node
    nodes = [ln.split() for ln in lines[1:]]
    assert all(len(n) == 2 + 32 + 1 for n in nodes)                   # parent, leaf, 32 bytes, weight
    parents = [int(n[0]) for n in nodes]
    assert all(p < i + 1 for i, p in enumerate(parents))              # a parent is written before its children
    assert sum(int(n[1]) for n in nodes) == n_words == 25             # 5 x 5 leaves
    assert all(0 <= int(x) <= 255 for n in nodes for x in n[2:34])
    inner = {p for p in parents}
    assert all((int(n[1]) == 1) == (i + 1 not in inner) for i, n in enumerate(nodes))   # leaves have no children


def test_without_pyorbslam3_the_command_says_how_to_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(peer, "available", lambda: "the ORB-SLAM3 peer needs the pyorbslam3 package")
    bag = tmp_path / "x.bag"
    bag.write_bytes(b"")
    assert main(["peer", "orbslam3", "--bag", str(bag), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pyorbslam3" in err[0]


def test_orbslam3_stereo_run_gives_a_trajectory(tmp_path, capsys):
    pytest.importorskip("pyorbslam3")
    from forestslam.datasets.synth import synthesize
    from forestslam.datasets.trajectory import Trajectory

    res = synthesize(tmp_path / "seq", "p", frames=16, trajectory="loop", seed=7, scale=0.5, progress=False,
                     still_s=0.2, map_spacing=0.1, map_radius=8.0)
    out = tmp_path / "peer"
    assert main(["peer", "orbslam3", "--bag", str(res["bag"]), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "ORB-SLAM3: 16 frames" in text and "trained here" in text and "frames/s" in text
    gt = Trajectory.read_tum(out / peer.GT_FILE)
    from forestslam.evaluation.trajectory import evaluate

    import json

    info = json.loads((out / peer.INFO_FILE).read_text())             # what the run printed, for benchmarks
    assert info["frames"] == 16 and info["fps"] > 0 and sum(info["states"].values()) == 16
    for name in (peer.TRAJECTORY_FILE, peer.ONLINE_FILE):          # final and online, both in our world
        est = Trajectory.read_tum(out / name)
        assert len(est) >= 12 and est.frame == "left_camera"
        m = evaluate(est, gt, segment_m=1.0)
        assert m.ate_rmse_m is not None and m.ate_rmse_m < 0.05, name


def test_vocabulary_command_trains_from_bags_and_keeps_an_existing_file(tmp_path, capsys):
    from forestslam.datasets.synth import synthesize

    res = synthesize(tmp_path / "seq", "v", frames=6, trajectory="loop", seed=3, scale=0.5, progress=False,
                     still_s=0.0, map_spacing=0.2, map_radius=6.0)
    voc = tmp_path / "voc.txt"
    args = ["peer", "orbslam3-vocab", "--bags", str(res["bag"]), "--out", str(voc), "--step", "2",
            "--k", "4", "--levels", "3"]
    assert main(args) == 0
    assert "3 images of 1 sequence(s)" in capsys.readouterr().out
    lines = voc.read_text().split("\n")
    assert lines[0] == "4 3 0 0" and 1 < sum(int(ln.split()[1]) for ln in lines[1:]) <= 64
    before = voc.read_bytes()
    assert main(args) == 2                                              # exists: refused, kept
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--overwrite" in err[0] and voc.read_bytes() == before
    assert main(args[:5] + [str(tmp_path / "voc.bin")] + args[6:]) == 2   # DBoW2 text only
    assert ".txt" in capsys.readouterr().err


def test_peer_blur_reaches_orbslam3_like_the_run(tmp_path, capsys, monkeypatch):
    bag = tmp_path / "x.bag"
    bag.write_bytes(b"")                                                 # never opened: the runner is a stand-in
    seen = {}

    def fake(bag, out, **kw):
        seen.update(kw)
        raise peer.UserError("stop here")

    monkeypatch.setattr(peer, "available", lambda: None)
    monkeypatch.setattr(peer, "run_orbslam3", fake)
    assert main(["peer", "orbslam3", "--bag", str(bag), "--out", str(tmp_path / "o"), "--blur", "10",
                 "--max-frames", "3"]) == 2
    assert seen["degradation"]["blur_kernel"] == 10 and seen["dataset"]["max_frames"] == 3
    assert "stop here" in capsys.readouterr().err and not (tmp_path / "o").exists()
