"""SuperPoint / SuperGlue: strict loading of official-layout checkpoints, the Sinkhorn layer,
keypoint normalisation, SuperPoint post-processing, the missing-weights error, and the whole
superpoint+superglue extract/match path on random weights with the official keys and shapes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from frontend.config import FeaturesConfig
from frontend.features import create_frontend
from frontend.features.superglue import (SuperGlue, load_superglue, log_optimal_transport, mutual_matches,
                                         normalize_keypoints)
from frontend.features.superpoint import SuperPoint, detect_keypoints, sample_descriptors, simple_nms
from frontend.weights import WeightsError, WeightsMissingError, find_weights, load_strict

torch.set_num_threads(1)

# The official layout (reference/checkpoints.md), written out independently of our modules.
SUPERPOINT_SHAPES = {
    "conv1a": [64, 1, 3, 3], "conv1b": [64, 64, 3, 3],
    "conv2a": [64, 64, 3, 3], "conv2b": [64, 64, 3, 3],
    "conv3a": [128, 64, 3, 3], "conv3b": [128, 128, 3, 3],
    "conv4a": [128, 128, 3, 3], "conv4b": [128, 128, 3, 3],
    "convPa": [256, 128, 3, 3], "convPb": [65, 256, 1, 1],
    "convDa": [256, 128, 3, 3], "convDb": [256, 256, 1, 1],
}


def official_superpoint_shapes() -> dict[str, list[int]]:
    out = {}
    for name, shape in SUPERPOINT_SHAPES.items():
        out[f"{name}.weight"] = shape
        out[f"{name}.bias"] = [shape[0]]
    return out


def official_superglue_shapes() -> dict[str, list[int]]:
    out: dict[str, list[int]] = {"bin_score": []}
    chans = [3, 32, 64, 128, 256, 256]
    for i, (a, b) in enumerate(zip(chans[:-1], chans[1:])):
        out[f"kenc.encoder.{3 * i}.weight"] = [b, a, 1]
        out[f"kenc.encoder.{3 * i}.bias"] = [b]
        if i < 4:
            bn = f"kenc.encoder.{3 * i + 1}"
            out.update({f"{bn}.weight": [b], f"{bn}.bias": [b], f"{bn}.running_mean": [b],
                        f"{bn}.running_var": [b], f"{bn}.num_batches_tracked": []})
    for i in range(18):
        p = f"gnn.layers.{i}"
        for j in range(3):
            out[f"{p}.attn.proj.{j}.weight"] = [256, 256, 1]
            out[f"{p}.attn.proj.{j}.bias"] = [256]
        out[f"{p}.attn.merge.weight"] = [256, 256, 1]
        out[f"{p}.attn.merge.bias"] = [256]
        out[f"{p}.mlp.0.weight"] = [512, 512, 1]
        out[f"{p}.mlp.0.bias"] = [512]
        out.update({f"{p}.mlp.1.weight": [512], f"{p}.mlp.1.bias": [512], f"{p}.mlp.1.running_mean": [512],
                    f"{p}.mlp.1.running_var": [512], f"{p}.mlp.1.num_batches_tracked": []})
        out[f"{p}.mlp.3.weight"] = [256, 512, 1]
        out[f"{p}.mlp.3.bias"] = [256]
    out["final_proj.weight"] = [256, 256, 1]
    out["final_proj.bias"] = [256]
    return out


def random_state_dict(shapes: dict[str, list[int]], seed: int = 0, scale: float = 0.05) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for k, shape in shapes.items():
        if k.endswith("num_batches_tracked"):
            sd[k] = torch.tensor(1000, dtype=torch.long)
        elif k.endswith("running_var"):
            sd[k] = 1.0 + torch.rand(shape, generator=g)
        else:
            sd[k] = scale * torch.randn(shape, generator=g)
    return sd


@pytest.fixture(scope="module")
def weights_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("weights")
    torch.save(random_state_dict(official_superpoint_shapes(), 1), d / "superpoint_v1.pth")
    torch.save(random_state_dict(official_superglue_shapes(), 2), d / "superglue_outdoor.pth")
    return d


def test_our_networks_have_exactly_the_official_keys_and_shapes():
    sp = {k: list(v.shape) for k, v in SuperPoint().state_dict().items()}
    sg = {k: list(v.shape) for k, v in SuperGlue().state_dict().items()}
    assert sp == official_superpoint_shapes()
    assert sg == official_superglue_shapes()


def test_strict_loading_puts_the_file_values_in_the_network(weights_dir):
    sg = load_superglue(weights_dir / "superglue_outdoor.pth")
    file_sd = torch.load(weights_dir / "superglue_outdoor.pth", weights_only=True)
    for k in ("bin_score", "gnn.layers.17.mlp.3.weight", "kenc.encoder.10.running_var"):
        assert torch.equal(sg.state_dict()[k], file_sd[k])
    sp = load_strict(SuperPoint(), weights_dir / "superpoint_v1.pth", "SuperPoint")
    assert torch.equal(sp.convDb.bias, torch.load(weights_dir / "superpoint_v1.pth", weights_only=True)["convDb.bias"])


@pytest.mark.parametrize("model,shapes", [(SuperPoint, official_superpoint_shapes),
                                          (SuperGlue, official_superglue_shapes)])
def test_missing_unexpected_and_wrongly_shaped_keys_are_errors_naming_them(tmp_path, model, shapes):
    base = random_state_dict(shapes(), 3)
    keys = list(base)
    victim = keys[len(keys) // 2]

    sd = dict(base)
    del sd[victim]
    p = tmp_path / "missing.pth"
    torch.save(sd, p)
    with pytest.raises(WeightsError, match="missing key") as e:
        load_strict(model(), p, model.__name__)
    assert victim in str(e.value) and str(p) in str(e.value)

    sd = dict(base)
    sd["module.extra.weight"] = torch.zeros(3)
    p = tmp_path / "unexpected.pth"
    torch.save(sd, p)
    with pytest.raises(WeightsError, match="unexpected key") as e:
        load_strict(model(), p, model.__name__)
    assert "module.extra.weight" in str(e.value) and str(p) in str(e.value)

    sd = dict(base)
    wkey = keys[1] if keys[1].endswith("weight") else keys[-2]
    sd[wkey] = torch.zeros([s + 1 for s in base[wkey].shape] or [2])
    p = tmp_path / "shape.pth"
    torch.save(sd, p)
    with pytest.raises(WeightsError, match="shape mismatch") as e:
        load_strict(model(), p, model.__name__)
    assert wkey in str(e.value) and str(p) in str(e.value)


def test_a_file_that_is_not_a_state_dict_is_an_error_naming_it(tmp_path):
    p = tmp_path / "superpoint_v1.pth"
    p.write_text("<html>404</html>")
    with pytest.raises(WeightsError, match="superpoint_v1.pth"):
        load_strict(SuperPoint(), p, "SuperPoint")


def _numpy_sinkhorn(scores: np.ndarray, alpha: float, iters: int) -> np.ndarray:
    """Plain (not log-space) Sinkhorn scaling with a dustbin, the textbook way."""
    m, n = scores.shape
    c = np.full((m + 1, n + 1), alpha)
    c[:m, :n] = scores
    K = np.exp(c)
    mu = np.r_[np.ones(m), n] / (m + n)
    nu = np.r_[np.ones(n), m] / (m + n)
    u, v = np.ones(m + 1), np.ones(n + 1)
    for _ in range(iters):
        u = mu / (K @ v)
        v = nu / (K.T @ u)
    return np.log(u[:, None] * K * v[None, :] * (m + n))


def test_sinkhorn_equals_a_direct_numpy_implementation_and_has_the_dustbin_marginals():
    rng = np.random.default_rng(0)
    s = rng.normal(size=(3, 4))
    alpha = 0.7
    for iters in (1, 20):
        z = log_optimal_transport(torch.tensor(s[None]), torch.tensor(alpha, dtype=torch.float64), iters)[0].numpy()
        np.testing.assert_allclose(z, _numpy_sinkhorn(s, alpha, iters), rtol=0, atol=1e-10)
    z = log_optimal_transport(torch.tensor(s[None]), torch.tensor(alpha, dtype=torch.float64), 200)[0].numpy()
    p = np.exp(z)
    np.testing.assert_allclose(p.sum(1), [1, 1, 1, 4], atol=1e-9)    # rows: 1 per keypoint, N for the dustbin
    np.testing.assert_allclose(p.sum(0), [1, 1, 1, 1, 3], atol=1e-9)  # columns: 1 per keypoint, M for the dustbin


def test_sinkhorn_hand_computed_cases():
    # 2x2 zero scores, zero dustbin: a rank-one kernel, exact after one iteration:
    # P = mu nu^T with mu = nu = (1, 1, 2) / 4, times M + N = 4.
    z = log_optimal_transport(torch.zeros(1, 2, 2, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64), 1)
    np.testing.assert_allclose(np.exp(z[0].numpy()), [[0.25, 0.25, 0.5], [0.25, 0.25, 0.5], [0.5, 0.5, 1.0]], atol=1e-12)
    # 1x1 score s against dustbin a: the 2x2 plan [[p, 1/2-p], [1/2-p, p]] keeps the cross ratio
    # p^2 / (1/2-p)^2 = e^(s-a), so the match probability 2p = r / (1 + r) with r = e^((s-a)/2).
    # s - a = 2 ln 3: r = 3, probability 3/4.
    z = log_optimal_transport(torch.tensor([[[2 * math.log(3.0)]]], dtype=torch.float64),
                              torch.tensor(0.0, dtype=torch.float64), 100)
    np.testing.assert_allclose(np.exp(z[0].numpy()), [[0.75, 0.25], [0.25, 0.75]], atol=1e-9)


def test_mutual_matches_keep_only_mutual_nearest_neighbours_above_threshold():
    p = torch.tensor([[[0.8, 0.1, 0.1],     # 0 <-> 0 (mutual, 0.8)
                       [0.6, 0.1, 0.3],     # 1 -> 0, but column 0's best is row 0: not mutual
                       [0.0, 0.15, 0.85]]],  # 2 <-> 1 mutual, but 0.15 < threshold
                     dtype=torch.float64)
    logp = torch.log(torch.cat([p, torch.full((1, 1, 3), 0.1, dtype=torch.float64)], 1).clamp_min(1e-12))
    # a 3 x 2 score block plus a dustbin column (above) and row (0.1): B x (M+1) x (N+1) = 1 x 4 x 3
    m0, m1, s0, _ = mutual_matches(logp, 0.2)
    assert m0.tolist() == [[0, -1, -1]]
    assert m1.tolist() == [[0, -1]]
    np.testing.assert_allclose(s0.numpy(), [[0.8, 0.0, 0.15]], atol=1e-12)


def test_keypoint_normalisation_centre_and_0p7_max_side():
    k = torch.tensor([[[320.0, 240.0], [0.0, 0.0], [640.0, 480.0], [100.0, 400.0]]])
    n = normalize_keypoints(k, (640, 480)).numpy()[0]
    # scale 0.7 * 640 = 448
    np.testing.assert_allclose(n, [[0, 0], [-320 / 448, -240 / 448], [320 / 448, 240 / 448],
                                   [-220 / 448, 160 / 448]], atol=1e-7)
    # portrait image: max side is the height
    n = normalize_keypoints(torch.tensor([[[0.0, 0.0]]]), (300, 500)).numpy()[0]
    np.testing.assert_allclose(n, [[-150 / 350, -250 / 350]], atol=1e-7)


def test_superpoint_nms_threshold_border_and_top_k_on_a_synthetic_heatmap():
    h = torch.zeros(1, 40, 48)
    h[0, 10, 10] = 0.9
    h[0, 10, 12] = 0.5     # within radius 4 of a stronger peak: suppressed
    h[0, 20, 30] = 0.6
    h[0, 2, 20] = 0.8      # row 2 < border 4: removed
    h[0, 30, 40] = 0.004   # below the 0.005 threshold
    h[0, 25, 5] = 0.3
    h[0, 36, 20] = 0.7     # row 36 >= 40 - 4: removed
    nms = simple_nms(h, 4)
    assert nms[0, 10, 12] == 0 and nms[0, 10, 10] == pytest.approx(0.9)
    kpts, scores = detect_keypoints(h, 4, 0.005, 4, -1)
    np.testing.assert_array_equal(kpts[0].numpy(), [[10, 10], [30, 20], [5, 25]])   # (x, y), best first
    np.testing.assert_allclose(scores[0].numpy(), [0.9, 0.6, 0.3], rtol=1e-6)
    kpts, scores = detect_keypoints(h, 4, 0.005, 4, 2)
    np.testing.assert_array_equal(kpts[0].numpy(), [[10, 10], [30, 20]])
    # the second NMS round: a peak suppressed by a suppressed peak comes back
    h2 = torch.zeros(1, 30, 40)
    h2[0, 15, 10], h2[0, 15, 13], h2[0, 15, 16] = 0.9, 0.8, 0.7
    kpts, _ = detect_keypoints(h2, 3, 0.005, 4, -1)
    np.testing.assert_array_equal(kpts[0].numpy(), [[10, 15], [16, 15]])


def test_descriptor_sampling_uses_the_original_mapping_of_pixels_to_cells():
    # as in Magic Leap's code: pixel s/2 - 0.5 samples the first cell exactly, the last pixel
    # (w*s - 1) the last cell, linearly in between
    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(1, 8, 5, 6, generator=g), dim=1)
    kp = torch.tensor([[[6 * 8 - 1, 5 * 8 - 1], [3.5, 3.5], [3.5, 5 * 8 - 1]]])
    out = sample_descriptors(kp, d, 8)[0]
    np.testing.assert_allclose(out[:, 0].numpy(), d[0, :, 4, 5].numpy(), atol=1e-6)
    np.testing.assert_allclose(out[:, 1].numpy(), d[0, :, 0, 0].numpy(), atol=1e-6)
    np.testing.assert_allclose(out[:, 2].numpy(), d[0, :, 4, 0].numpy(), atol=1e-6)
    # half-way between first and last pixel-anchors: the normalised mean of the two middle cells (cols 2, 3)
    xm = (3.5 + 47) / 2
    mid = sample_descriptors(torch.tensor([[[xm, 3.5]]]), d, 8)[0][:, 0]
    want = torch.nn.functional.normalize(d[0, :, 0, 2] + d[0, :, 0, 3], dim=0)
    np.testing.assert_allclose(mid.numpy(), want.numpy(), atol=1e-6)


def test_missing_weights_error_says_where_it_looked_the_licence_and_how_to_get_them(tmp_path, monkeypatch):
    cfg_dir, env_dir, home = tmp_path / "cfg", tmp_path / "env", tmp_path / "home"
    monkeypatch.setenv("FORESTSLAM_WEIGHTS", str(env_dir))
    monkeypatch.setenv("HOME", str(home))
    with pytest.raises(WeightsMissingError) as e:
        create_frontend(FeaturesConfig(name="superpoint+superglue", weights_dir=str(cfg_dir)))
    msg = str(e.value)
    for part in (str(cfg_dir), str(env_dir), str(home / ".cache/forestslam/weights"), "superpoint_v1.pth",
                 "non-commercial research", "Magic Leap", "forest-slam weights download", "FORESTSLAM_WEIGHTS"):
        assert part in msg, part


def test_weights_are_found_in_the_folder_order(tmp_path, monkeypatch):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (b / "superpoint_v1.pth").write_bytes(b"x")
    monkeypatch.setenv("FORESTSLAM_WEIGHTS", str(b))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert find_weights("superpoint_v1.pth", a) == b / "superpoint_v1.pth"      # config folder lacks it
    (a / "superpoint_v1.pth").write_bytes(b"y")
    assert find_weights("superpoint_v1.pth", a) == a / "superpoint_v1.pth"      # config folder first


def test_superpoint_superglue_extract_and_match_run_on_random_official_layout_weights(weights_dir):
    rng = np.random.default_rng(0)
    import cv2

    img = cv2.resize((rng.random((40, 60)) * 255).astype(np.uint8), (244, 150), interpolation=cv2.INTER_CUBIC)
    rgb = np.dstack([img, img, img])
    fe = create_frontend(FeaturesConfig(name="superpoint+superglue", weights_dir=str(weights_dir),
                                        match_threshold=0.0, device="cpu"))
    assert fe.descriptor_kind == "float" and fe.device == "cpu"
    assert (fe.conf.nms_radius, fe.conf.keypoint_threshold, fe.conf.sinkhorn_iterations, fe.conf.max_keypoints) == \
        (4, 0.005, 20, 1024)
    f0, f1 = fe.extract_pair(rgb, img[:, ::-1].copy())
    for f in (f0, f1):
        n = len(f)
        assert n > 0
        assert f.keypoints_uv.shape == (n, 2) and f.keypoints_uv.dtype == np.float32
        assert f.descriptors.shape == (n, 256) and f.descriptors.dtype == np.float32
        assert f.scores.shape == (n,) and f.image_size == (244, 150)
        np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)
        assert (f.keypoints_uv >= 4).all() and (f.keypoints_uv[:, 0] < 240 - 4).all()   # 244 -> 30 cells of 8
        assert (np.diff(f.scores) <= 0).all() and (f.scores > 0.005).all()
    # a batched pair equals two single extractions
    g0 = fe.extract(rgb)
    np.testing.assert_allclose(g0.keypoints_uv, f0.keypoints_uv)
    np.testing.assert_allclose(g0.descriptors, f0.descriptors, atol=1e-5)
    m = fe.match(f0, f1)
    assert len(m) > 0   # threshold 0: every mutual nearest neighbour
    assert m.idx0.dtype == np.int64 and m.idx1.dtype == np.int64
    assert len(np.unique(m.idx0)) == len(m) and len(np.unique(m.idx1)) == len(m)
    assert (m.idx0 < len(f0)).all() and (m.idx1 < len(f1)).all()
    assert ((m.confidence > 0) & (m.confidence <= 1)).all()
    # the original threshold 0.2 is a subset of those
    fe2 = create_frontend(FeaturesConfig(name="superpoint+superglue", weights_dir=str(weights_dir), device="cpu"))
    m2 = fe2.match(f0, f1)
    assert set(zip(m2.idx0.tolist(), m2.idx1.tolist())) <= set(zip(m.idx0.tolist(), m.idx1.tolist()))
    assert (m2.confidence > 0.2).all()


def test_outdoor_recommended_preset(weights_dir):
    fe = create_frontend(FeaturesConfig(name="superpoint+superglue", weights_dir=str(weights_dir),
                                        preset="outdoor_recommended", device="cpu"))
    assert (fe.conf.max_keypoints, fe.conf.nms_radius) == (2048, 3)
    # a setting the user changed beats the preset
    fe = create_frontend(FeaturesConfig(name="superpoint+superglue", weights_dir=str(weights_dir),
                                        preset="outdoor_recommended", max_keypoints=500, device="cpu"))
    assert (fe.conf.max_keypoints, fe.conf.nms_radius) == (500, 3)


def test_weights_check_command_reports_present_missing_sha_and_layout(weights_dir, capsys):
    import hashlib

    from forestslam.cli import main

    rc = main(["weights", "check", "--dir", str(weights_dir)])
    out = capsys.readouterr().out
    assert rc == 1   # superglue_indoor.pth is missing
    sha = hashlib.sha256((weights_dir / "superpoint_v1.pth").read_bytes()).hexdigest()
    lines = {ln.split()[0]: ln for ln in out.splitlines() if ln.strip().endswith((".pth", "ok", "WRONG", "-"))
             and ln.split()[0].endswith(".pth")}
    assert "present" in lines["superpoint_v1.pth"] and sha in lines["superpoint_v1.pth"]
    assert "layout ok" in lines["superglue_outdoor.pth"]
    assert "MISSING" in lines["superglue_indoor.pth"]


def test_weights_download_without_network_is_a_clear_error(tmp_path, monkeypatch):
    import urllib.request

    from frontend import weights as W

    def offline(*a, **k):
        raise urllib.error.URLError("Name or service not known")

    monkeypatch.setattr(urllib.request, "urlopen", offline)
    with pytest.raises(WeightsError) as e:
        W.download(tmp_path / "w", ["superpoint_v1.pth"])
    msg = str(e.value)
    assert "github.com/magicleap/SuperGluePretrainedNetwork" in msg and str(tmp_path / "w") in msg
    assert not (tmp_path / "w" / "superpoint_v1.pth").exists()
