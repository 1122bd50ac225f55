"""SuperGlue (Sarlin, DeTone, Malisiewicz, Rabinovich, CVPR 2020): our own implementation whose
state dict has exactly the keys and shapes of Magic Leap's `superglue_outdoor.pth` /
`superglue_indoor.pth` (loaded unchanged, strict=True), and the `superpoint+superglue` front end.

    keypoints (x, y) normalised: centre, divide by 0.7 * max(W, H)
    kenc     MLP 3 -> 32 -> 64 -> 128 -> 256 -> 256 on (x, y, score), added to the descriptors
    gnn      18 attentional layers alternating self / cross, 4 heads of 64 channels
             (channels are split as (head_dim, heads): view(B, 64, 4, N))
    final_proj, scores <d0_i, d1_j> / sqrt(256)                                   B x M x N
    log-space Sinkhorn with one dustbin row and column (score `bin_score`)       B x M+1 x N+1
    mutual nearest neighbours with exp(score) > match_threshold (0.2)

Settings of the original system: 20 Sinkhorn iterations, match threshold 0.2; SuperPoint with
1024 keypoints, NMS radius 4, threshold 0.005, border 4. Preset `outdoor_recommended`: 2048
keypoints, NMS radius 3.
"""

from __future__ import annotations

import copy
import logging

import numpy as np
import torch
from torch import nn

from frontend.features.base import FeatureFrontend, RawFeatures, cached_model, matches_from_pairs
from frontend.features.superpoint import SuperPoint, detect_keypoints, sample_descriptors
from frontend.types import Features, Matches
from frontend.weights import WeightsError, find_all_weights, load_strict

log = logging.getLogger(__name__)


def MLP(channels: list[int], do_bn: bool = True) -> nn.Sequential:
    """1x1 Conv1d layers with BatchNorm + ReLU between them (none after the last)."""
    n = len(channels)
    layers: list[nn.Module] = []
    for i in range(1, n):
        layers.append(nn.Conv1d(channels[i - 1], channels[i], kernel_size=1, bias=True))
        if i < (n - 1):
            if do_bn:
                layers.append(nn.BatchNorm1d(channels[i]))
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def normalize_keypoints(kpts: torch.Tensor, image_size_wh: tuple[float, float]) -> torch.Tensor:
    """B x N x 2 pixels -> centred at the image centre, divided by 0.7 * max(W, H)."""
    width, height = float(image_size_wh[0]), float(image_size_wh[1])
    size = kpts.new_tensor([width, height])
    center = size / 2
    scaling = size.max() * 0.7
    return (kpts - center) / scaling


class KeypointEncoder(nn.Module):
    """(x, y, score) -> feature_dim, with an MLP: kenc.encoder.{0,3,6,9,12} convs, {1,4,7,10} BN."""

    def __init__(self, feature_dim: int, layers: list[int]) -> None:
        super().__init__()
        self.encoder = MLP([3] + layers + [feature_dim])
        nn.init.constant_(self.encoder[-1].bias, 0.0)

    def forward(self, kpts: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        inputs = [kpts.transpose(1, 2), scores.unsqueeze(1)]          # B x 2 x N, B x 1 x N
        return self.encoder(torch.cat(inputs, dim=1))                 # B x D x N


def attention(query: torch.Tensor, key: torch.Tensor, value: torch.Tensor):
    """Scaled dot-product attention on B x d x H x N tensors (d per-head channels, H heads)."""
    dim = query.shape[1]
    scores = torch.einsum("bdhn,bdhm->bhnm", query, key) / dim ** 0.5   # B x H x N x M
    prob = torch.nn.functional.softmax(scores, dim=-1)
    return torch.einsum("bhnm,bdhm->bdhn", prob, value), prob


class MultiHeadedAttention(nn.Module):
    """attn.proj.{0,1,2} (query, key, value) and attn.merge: Conv1d 256 -> 256."""

    def __init__(self, num_heads: int, d_model: int) -> None:
        super().__init__()
        assert d_model % num_heads == 0
        self.dim = d_model // num_heads
        self.num_heads = num_heads
        self.merge = nn.Conv1d(d_model, d_model, kernel_size=1)
        self.proj = nn.ModuleList([copy.deepcopy(self.merge) for _ in range(3)])

    def forward(self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        b = query.size(0)
        query, key, value = [layer(x).view(b, self.dim, self.num_heads, -1)      # B x 64 x 4 x N
                             for layer, x in zip(self.proj, (query, key, value))]
        x, _ = attention(query, key, value)
        return self.merge(x.contiguous().view(b, self.dim * self.num_heads, -1))


class AttentionalPropagation(nn.Module):
    """One GNN layer: message from `source` by attention, mlp.{0,1,3}: [x | message] 512 -> 512 -> 256."""

    def __init__(self, feature_dim: int, num_heads: int) -> None:
        super().__init__()
        self.attn = MultiHeadedAttention(num_heads, feature_dim)
        self.mlp = MLP([feature_dim * 2, feature_dim * 2, feature_dim])
        nn.init.constant_(self.mlp[-1].bias, 0.0)

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        message = self.attn(x, source, source)
        return self.mlp(torch.cat([x, message], dim=1))


class AttentionalGNN(nn.Module):
    def __init__(self, feature_dim: int, layer_names: list[str]) -> None:
        super().__init__()
        self.layers = nn.ModuleList([AttentionalPropagation(feature_dim, 4) for _ in range(len(layer_names))])
        self.names = layer_names

    def forward(self, desc0: torch.Tensor, desc1: torch.Tensor):
        for layer, name in zip(self.layers, self.names):
            if name == "cross":
                src0, src1 = desc1, desc0
            else:  # self
                src0, src1 = desc0, desc1
            delta0, delta1 = layer(desc0, src0), layer(desc1, src1)
            desc0, desc1 = (desc0 + delta0), (desc1 + delta1)
        return desc0, desc1


def log_sinkhorn_iterations(Z: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor, iters: int) -> torch.Tensor:
    """Sinkhorn normalisation in log space: rows to `log_mu`, columns to `log_nu` (B x M+1 x N+1)."""
    u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
    for _ in range(iters):
        u = log_mu - torch.logsumexp(Z + v.unsqueeze(1), dim=2)
        v = log_nu - torch.logsumexp(Z + u.unsqueeze(2), dim=1)
    return Z + u.unsqueeze(2) + v.unsqueeze(1)


def log_optimal_transport(scores: torch.Tensor, alpha: torch.Tensor, iters: int) -> torch.Tensor:
    """Differentiable optimal transport in log space with a dustbin row and column.

    scores B x M x N, alpha the dustbin score. The marginals are 1 for every keypoint, N for
    the dustbin row and M for the dustbin column (all divided by M + N during the iterations and
    multiplied back at the end), so after convergence exp(result) has row sums 1 (real rows) and
    N (dustbin row), column sums 1 and M. Returns B x M+1 x N+1 log assignment."""
    b, m, n = scores.shape
    one = scores.new_tensor(1)
    ms, ns = (m * one).to(scores), (n * one).to(scores)

    bins0 = alpha.expand(b, m, 1)
    bins1 = alpha.expand(b, 1, n)
    alpha = alpha.expand(b, 1, 1)
    couplings = torch.cat([torch.cat([scores, bins0], -1),
                           torch.cat([bins1, alpha], -1)], 1)

    norm = -(ms + ns).log()
    log_mu = torch.cat([norm.expand(m), ns.log()[None] + norm])
    log_nu = torch.cat([norm.expand(n), ms.log()[None] + norm])
    log_mu, log_nu = log_mu[None].expand(b, -1), log_nu[None].expand(b, -1)

    Z = log_sinkhorn_iterations(couplings, log_mu, log_nu, iters)
    return Z - norm  # multiply probabilities by M + N


def mutual_matches(scores: torch.Tensor, match_threshold: float):
    """From a B x M+1 x N+1 log assignment: indices0 (B x M, -1 unmatched), indices1 (B x N) and
    the matching confidences mscores0 / mscores1 (exp of the score, 0 where not mutual)."""
    max0, max1 = scores[:, :-1, :-1].max(2), scores[:, :-1, :-1].max(1)
    indices0, indices1 = max0.indices, max1.indices
    ar0 = torch.arange(indices0.shape[1], device=scores.device)[None]
    ar1 = torch.arange(indices1.shape[1], device=scores.device)[None]
    mutual0 = ar0 == indices1.gather(1, indices0)
    mutual1 = ar1 == indices0.gather(1, indices1)
    zero = scores.new_tensor(0)
    mscores0 = torch.where(mutual0, max0.values.exp(), zero)
    mscores1 = torch.where(mutual1, mscores0.gather(1, indices1), zero)
    valid0 = mutual0 & (mscores0 > match_threshold)
    valid1 = mutual1 & valid0.gather(1, indices1)
    indices0 = torch.where(valid0, indices0, indices0.new_tensor(-1))
    indices1 = torch.where(valid1, indices1, indices1.new_tensor(-1))
    return indices0, indices1, mscores0, mscores1


class SuperGlue(nn.Module):
    """SuperGlue matcher. forward(data) with keypoints0/1 (B x N x 2 pixels), scores0/1 (B x N),
    descriptors0/1 (B x 256 x N), image_size0/1 (w, h) returns matches0/1 and matching_scores0/1."""

    default_config = {
        "descriptor_dim": 256,
        "keypoint_encoder": [32, 64, 128, 256],
        "GNN_layers": ["self", "cross"] * 9,
        "sinkhorn_iterations": 20,
        "match_threshold": 0.2,
    }

    def __init__(self, config: dict | None = None) -> None:
        super().__init__()
        self.config = {**self.default_config, **(config or {})}
        d = self.config["descriptor_dim"]
        self.kenc = KeypointEncoder(d, self.config["keypoint_encoder"])
        self.gnn = AttentionalGNN(d, self.config["GNN_layers"])
        self.final_proj = nn.Conv1d(d, d, kernel_size=1, bias=True)
        self.register_parameter("bin_score", nn.Parameter(torch.tensor(1.0)))

    def log_assignment(self, data: dict, sinkhorn_iterations: int | None = None) -> torch.Tensor:
        """B x M+1 x N+1 log assignment (scores after optimal transport)."""
        iters = int(self.config["sinkhorn_iterations"] if sinkhorn_iterations is None else sinkhorn_iterations)
        desc0, desc1 = data["descriptors0"], data["descriptors1"]                  # B x D x M/N
        kpts0 = normalize_keypoints(data["keypoints0"], data["image_size0"])
        kpts1 = normalize_keypoints(data["keypoints1"], data["image_size1"])
        desc0 = desc0 + self.kenc(kpts0, data["scores0"])
        desc1 = desc1 + self.kenc(kpts1, data["scores1"])
        desc0, desc1 = self.gnn(desc0, desc1)
        mdesc0, mdesc1 = self.final_proj(desc0), self.final_proj(desc1)
        scores = torch.einsum("bdn,bdm->bnm", mdesc0, mdesc1)                      # B x M x N
        scores = scores / self.config["descriptor_dim"] ** 0.5
        return log_optimal_transport(scores, self.bin_score, iters)

    def forward(self, data: dict, sinkhorn_iterations: int | None = None,
                match_threshold: float | None = None) -> dict[str, torch.Tensor]:
        th = float(self.config["match_threshold"] if match_threshold is None else match_threshold)
        scores = self.log_assignment(data, sinkhorn_iterations)
        m0, m1, s0, s1 = mutual_matches(scores, th)
        return {"matches0": m0, "matches1": m1, "matching_scores0": s0, "matching_scores1": s1}


# -- the `superpoint+superglue` front end ----------------------------------------------------

def load_superpoint(path) -> SuperPoint:
    return load_strict(SuperPoint(), path, "SuperPoint")


def load_superglue(path) -> SuperGlue:
    return load_strict(SuperGlue(), path, "SuperGlue")


class SuperPointSuperGlue(FeatureFrontend):
    """SuperPoint keypoints matched by SuperGlue, from the official checkpoints in the weights
    folder (frontend.weights); a missing file is a WeightsMissingError saying where it looked."""

    batchable = True
    color = "grey"
    default_conf = {
        "max_keypoints": 1024,
        "nms_radius": 4,
        "keypoint_threshold": 0.005,
        "remove_borders": 4,
        "sinkhorn_iterations": 20,
        "match_threshold": 0.2,
        "superglue_weights": "outdoor",
        "superpoint_file": "superpoint_v1.pth",
    }

    def __init__(self, name, conf, device) -> None:
        super().__init__(name, conf, device)
        c = self.conf
        wdir = getattr(c, "weights_dir", None)
        sp_path, sg_path = find_all_weights([c.superpoint_file, f"superglue_{c.superglue_weights}.pth"], wdir)
        log.info("superpoint+superglue weights: %s, %s", sp_path, sg_path)
        problems = []
        for attr, key, path, load in (("_superpoint", "superpoint", sp_path, load_superpoint),
                                      ("_superglue", "superglue", sg_path, load_superglue)):
            try:
                setattr(self, attr, cached_model(key, path, device, lambda: load(path)))
            except WeightsError as e:
                problems.append(str(e))
        if problems:  # every unusable file at once
            raise WeightsError("\n".join(problems))

    def _detect(self, images: list[np.ndarray]) -> list[RawFeatures]:
        c = self.conf
        x = torch.from_numpy(np.stack(images)).to(self.device)[:, None].float().div_(255.0)  # B x 1 x H x W
        with torch.inference_mode():
            heatmap, dense = self._superpoint.dense(x)
            kpts, scores = detect_keypoints(heatmap, int(c.nms_radius), float(c.keypoint_threshold),
                                            int(c.remove_borders), int(c.max_keypoints))
            out = []
            for k, s, d in zip(kpts, scores, dense):
                desc = sample_descriptors(k[None], d[None], 8)[0].t()              # N x 256
                out.append(RawFeatures(k.cpu().numpy().astype(np.float32), desc.float().cpu().numpy(),
                                       s.float().cpu().numpy()))
        return out

    def match(self, f0: Features, f1: Features) -> Matches:
        if len(f0) == 0 or len(f1) == 0:
            return Matches.empty()
        dev = self.device

        def t(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a, np.float32))[None].to(dev)

        data = {"keypoints0": t(f0.keypoints_uv), "keypoints1": t(f1.keypoints_uv),
                "scores0": t(f0.scores), "scores1": t(f1.scores),
                "descriptors0": t(f0.descriptors).transpose(1, 2), "descriptors1": t(f1.descriptors).transpose(1, 2),
                "image_size0": f0.image_size, "image_size1": f1.image_size}
        with torch.inference_mode():
            out = self._superglue(data, int(self.conf.sinkhorn_iterations), float(self.conf.match_threshold))
        m0 = out["matches0"][0].cpu().numpy()
        s0 = out["matching_scores0"][0].float().cpu().numpy()
        idx0 = np.nonzero(m0 > -1)[0]
        return matches_from_pairs(idx0, m0[idx0], s0[idx0])
