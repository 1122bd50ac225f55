"""SuperPoint (DeTone, Malisiewicz, Rabinovich, CVPRW 2018): our own implementation whose
state dict has exactly the keys and shapes of Magic Leap's `superpoint_v1.pth`, so that file
loads unchanged with strict=True (see frontend/weights.py: load_strict).

    encoder  VGG-style: conv1a conv1b pool conv2a conv2b pool conv3a conv3b pool conv4a conv4b
             (3x3 convs, ReLU, no batch norm)       grey B x 1 x H x W -> B x 128 x H/8 x W/8
    detector convPa (3x3, 256) -> convPb (1x1, 65): softmax over 64 cell positions + dustbin;
             the dustbin is dropped and the 8x8 cells unfolded to a B x H x W heatmap
    descriptor convDa (3x3, 256) -> convDb (1x1, 256), L2-normalised: B x 256 x H/8 x W/8,
             sampled bilinearly at the keypoints and L2-normalised again

Post-processing (the original defaults): NMS radius 4, keypoint threshold 0.005, border 4 px,
the best `max_keypoints` (1024; -1 keeps all). An image whose side is not a multiple of 8 is
handled as in the original: the last (H mod 8) rows / (W mod 8) columns get no keypoints.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def simple_nms(scores: torch.Tensor, nms_radius: int) -> torch.Tensor:
    """Keep the local maxima of `scores` (B x H x W) within a (2r+1)^2 window, zero elsewhere.

    Two rounds of suppression as in the original: maxima suppressed by a stronger neighbour
    free their surroundings, where new maxima may appear."""
    assert nms_radius >= 0

    def max_pool(x: torch.Tensor) -> torch.Tensor:
        return F.max_pool2d(x, kernel_size=nms_radius * 2 + 1, stride=1, padding=nms_radius)

    zeros = torch.zeros_like(scores)
    max_mask = scores == max_pool(scores)
    for _ in range(2):
        supp_mask = max_pool(max_mask.float()) > 0
        supp_scores = torch.where(supp_mask, zeros, scores)
        new_max_mask = supp_scores == max_pool(supp_scores)
        max_mask = max_mask | (new_max_mask & (~supp_mask))
    return torch.where(max_mask, scores, zeros)


def remove_borders(keypoints_yx: torch.Tensor, scores: torch.Tensor, border: int, height: int, width: int):
    """Drop keypoints (N x 2, row/col) closer than `border` pixels to the image edge."""
    mask_h = (keypoints_yx[:, 0] >= border) & (keypoints_yx[:, 0] < (height - border))
    mask_w = (keypoints_yx[:, 1] >= border) & (keypoints_yx[:, 1] < (width - border))
    mask = mask_h & mask_w
    return keypoints_yx[mask], scores[mask]


def top_k_keypoints(keypoints: torch.Tensor, scores: torch.Tensor, k: int):
    """The k best-scoring keypoints (all when k < 0 or fewer than k), best first."""
    if k < 0 or k >= len(keypoints):
        order = torch.argsort(scores, descending=True)
        return keypoints[order], scores[order]
    scores, indices = torch.topk(scores, k, dim=0)
    return keypoints[indices], scores


def sample_descriptors(keypoints_xy: torch.Tensor, descriptors: torch.Tensor, s: int = 8) -> torch.Tensor:
    """Bilinear descriptors at keypoints (1 x N x 2, x/y pixels) from a 1 x C x h x w map at
    stride `s`, L2-normalised: 1 x C x N. The mapping is the original code's: pixel s/2 - 0.5
    samples the first cell, the last pixel (w*s - 1) the last cell, linearly in between."""
    b, c, h, w = descriptors.shape
    keypoints = keypoints_xy - s / 2 + 0.5
    keypoints = keypoints / torch.tensor([(w * s - s / 2 - 0.5), (h * s - s / 2 - 0.5)]).to(keypoints)[None]
    keypoints = keypoints * 2 - 1  # (-1, 1)
    out = F.grid_sample(descriptors, keypoints.view(b, 1, -1, 2), mode="bilinear", align_corners=True)
    return F.normalize(out.reshape(b, c, -1), p=2, dim=1)


def detect_keypoints(heatmap: torch.Tensor, nms_radius: int, threshold: float, border: int,
                     max_keypoints: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """NMS, threshold, border removal and top-k on a B x H x W heatmap.

    Returns per image keypoints N x 2 (x, y) float and their scores N, best first."""
    nms = simple_nms(heatmap, nms_radius)
    _, h, w = heatmap.shape
    kpts, kscores = [], []
    for s in nms:
        yx = torch.nonzero(s > threshold)
        sc = s[tuple(yx.t())]
        yx, sc = remove_borders(yx, sc, border, h, w)
        yx, sc = top_k_keypoints(yx, sc, max_keypoints)
        kpts.append(torch.flip(yx, [1]).float())     # (x, y)
        kscores.append(sc)
    return kpts, kscores


class SuperPoint(nn.Module):
    """SuperPoint network + post-processing. forward(image B x 1 x H x W in [0,1]) returns lists
    (one entry per image) of keypoints N x 2 (x, y pixels), scores N, descriptors N x 256."""

    default_config = {
        "descriptor_dim": 256,
        "nms_radius": 4,
        "keypoint_threshold": 0.005,
        "max_keypoints": 1024,
        "remove_borders": 4,
    }

    def __init__(self, config: dict | None = None) -> None:
        super().__init__()
        self.config = {**self.default_config, **(config or {})}
        self.relu = nn.ReLU(inplace=True)
        self.pool = nn.MaxPool2d(kernel_size=2, stride=2)
        c1, c2, c3, c4, c5 = 64, 64, 128, 128, 256

        self.conv1a = nn.Conv2d(1, c1, kernel_size=3, stride=1, padding=1)    # [64,1,3,3]
        self.conv1b = nn.Conv2d(c1, c1, kernel_size=3, stride=1, padding=1)   # [64,64,3,3]
        self.conv2a = nn.Conv2d(c1, c2, kernel_size=3, stride=1, padding=1)   # [64,64,3,3]
        self.conv2b = nn.Conv2d(c2, c2, kernel_size=3, stride=1, padding=1)   # [64,64,3,3]
        self.conv3a = nn.Conv2d(c2, c3, kernel_size=3, stride=1, padding=1)   # [128,64,3,3]
        self.conv3b = nn.Conv2d(c3, c3, kernel_size=3, stride=1, padding=1)   # [128,128,3,3]
        self.conv4a = nn.Conv2d(c3, c4, kernel_size=3, stride=1, padding=1)   # [128,128,3,3]
        self.conv4b = nn.Conv2d(c4, c4, kernel_size=3, stride=1, padding=1)   # [128,128,3,3]

        self.convPa = nn.Conv2d(c4, c5, kernel_size=3, stride=1, padding=1)   # [256,128,3,3]
        self.convPb = nn.Conv2d(c5, 65, kernel_size=1, stride=1, padding=0)   # [65,256,1,1]

        self.convDa = nn.Conv2d(c4, c5, kernel_size=3, stride=1, padding=1)   # [256,128,3,3]
        self.convDb = nn.Conv2d(c5, self.config["descriptor_dim"], kernel_size=1, stride=1, padding=0)  # [256,256,1,1]

    def dense(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Heatmap B x 8h x 8w (h = H // 8) and dense descriptors B x 256 x h x w (L2-normalised)."""
        x = self.relu(self.conv1a(image))
        x = self.relu(self.conv1b(x))
        x = self.pool(x)
        x = self.relu(self.conv2a(x))
        x = self.relu(self.conv2b(x))
        x = self.pool(x)
        x = self.relu(self.conv3a(x))
        x = self.relu(self.conv3b(x))
        x = self.pool(x)
        x = self.relu(self.conv4a(x))
        x = self.relu(self.conv4b(x))                     # B x 128 x h x w

        cPa = self.relu(self.convPa(x))
        scores = self.convPb(cPa)                         # B x 65 x h x w
        scores = F.softmax(scores, 1)[:, :-1]             # B x 64 x h x w (dustbin dropped)
        b, _, h, w = scores.shape
        scores = scores.permute(0, 2, 3, 1).reshape(b, h, w, 8, 8)
        scores = scores.permute(0, 1, 3, 2, 4).reshape(b, h * 8, w * 8)   # B x 8h x 8w

        cDa = self.relu(self.convDa(x))
        descriptors = F.normalize(self.convDb(cDa), p=2, dim=1)           # B x 256 x h x w
        return scores, descriptors

    def detect(self, heatmap: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """`detect_keypoints` with this network's settings."""
        c = self.config
        return detect_keypoints(heatmap, int(c["nms_radius"]), float(c["keypoint_threshold"]),
                                int(c["remove_borders"]), int(c["max_keypoints"]))

    def forward(self, image: torch.Tensor) -> dict[str, list[torch.Tensor]]:
        heatmap, dense_desc = self.dense(image)
        keypoints, scores = self.detect(heatmap)
        descriptors = [sample_descriptors(k[None], d[None], 8)[0].t()      # N x 256
                       for k, d in zip(keypoints, dense_desc)]
        return {"keypoints": keypoints, "scores": scores, "descriptors": descriptors}
