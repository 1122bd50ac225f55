"""Stereo depth at the left keypoints of a rectified pair: semi-global matching (the original
system's StereoSGBM settings) or left-right keypoint matching along rectified rows.

Invalid disparities are NaN (never a small positive stand-in), depths outside
[min_depth_m, max_depth_m] are invalid, and keypoints get a sub-pixel disparity by bilinear
interpolation of the disparity map where its four neighbours are valid and agree.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from frontend.anchored import disparity_planes, track_patches, track_warped
from frontend.config import StereoConfig
from frontend.geometry import back_project
from frontend.types import Features, Matches, StereoCamera, StereoPoints

log = logging.getLogger(__name__)


def grey_image(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def local_std(grey: np.ndarray, size: int) -> np.ndarray:
    """Standard deviation of the grey values in a size x size window around every pixel."""
    g = grey.astype(np.float32)
    m = cv2.boxFilter(g, -1, (size, size), borderType=cv2.BORDER_REFLECT101)
    m2 = cv2.boxFilter(g * g, -1, (size, size), borderType=cv2.BORDER_REFLECT101)
    return np.sqrt(np.maximum(m2 - m * m, 0.0))


def empty_stereo(n: int) -> StereoPoints:
    """StereoPoints for n keypoints, none with depth."""
    return StereoPoints(np.full((n, 2), np.nan), np.full((n, 3), np.nan), np.zeros(n, bool))


def refine_disparity(left: np.ndarray, right: np.ndarray, disparity: np.ndarray, window: int,
                     iterations: int = 2, max_step_px: float = 1.0) -> np.ndarray:
    """A dense disparity map refined to sub-pixel accuracy by Lucas-Kanade along the rows.

    SGBM's sub-pixel step is biased (about -0.1 px on our forests: tools/map_disparity_error.py) and
    coarse; here each valid pixel's disparity is the one that best aligns its `window` x `window`
    patch of the left grey image with the right one, a constant disparity over the patch and the
    patch's brightness offset estimated along (zero-mean residuals). All patches at once: with R
    the right image warped by every pixel's own disparity d(x), residual e = L - R and gradient G
    of R, the patch around p moved by d(p) has residual e + G (d(p) - d) to first order, so the
    Gauss-Newton step is a ratio of box-filtered covariances,
        d(p) <- [cov(G, G d) - cov(G, e)] / var(G)     over the patch's valid pixels,
    iterated `iterations` times. A pixel whose disparity leaves its input by more than
    `max_step_px` (a patch across a depth edge, an SGBM mismatch) becomes invalid, and invalid
    (NaN) pixels stay so and take no part. `left` and `right` are grey images of one exposure
    (StereoMatcher.match_exposure)."""
    if window < 3 or window % 2 == 0:
        raise ValueError(f"disparity refinement window must be odd and at least 3, got {window}")
    L = np.asarray(grey_image(left), np.float32)
    R = np.asarray(grey_image(right), np.float32)
    d0 = np.asarray(disparity, np.float32)
    if L.shape != R.shape or L.shape != d0.shape:
        raise ValueError(f"left {L.shape}, right {R.shape} and disparity {d0.shape} differ in size")
    h, w = L.shape
    gx = cv2.Sobel(R, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)          # central difference
    u = np.broadcast_to(np.arange(w, dtype=np.float32)[None, :], (h, w))
    v = np.ascontiguousarray(np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)))
    ok = np.isfinite(d0)
    d = np.where(ok, d0, np.float32(0.0))

    def box(x: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(x, -1, (window, window), normalize=False, borderType=cv2.BORDER_CONSTANT)

    for _ in range(iterations):
        m = ok.astype(np.float32)
        mu = np.ascontiguousarray(u - d)
        Rw = cv2.remap(R, mu, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        G = cv2.remap(gx, mu, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0) * m
        e = (L - Rw) * m
        n = np.maximum(box(m), np.float32(1.0))
        sg = box(G)
        var = box(G * G) - sg * sg / n
        cov_gd = box(G * G * d) - sg * box(G * d) / n
        cov_ge = box(G * e) - sg * box(e) / n
        with np.errstate(invalid="ignore", divide="ignore"):
            d_new = (cov_gd - cov_ge) / var
        ok &= (var > 1e-3) & np.isfinite(d_new) & (np.abs(d_new - d0) <= max_step_px)
        d = np.where(ok, d_new, np.float32(0.0)).astype(np.float32)
    return np.where(ok, d, np.float32(np.nan)).astype(np.float32)


class StereoMatcher:
    """Depth for one rectified pair with `camera`'s intrinsics and baseline."""

    def __init__(self, cfg: StereoConfig, camera: StereoCamera) -> None:
        if cfg.num_disparities <= 0 or cfg.num_disparities % 16:
            raise ValueError(f"stereo.num_disparities must be a positive multiple of 16, got {cfg.num_disparities}")
        if cfg.block_size < 1 or cfg.block_size % 2 == 0:
            raise ValueError(f"stereo.block_size must be odd, got {cfg.block_size}")
        if camera.baseline <= 0:
            raise ValueError(f"stereo baseline must be positive (right camera to the right), got {camera.baseline}")
        self.cfg = cfg
        self.camera = camera
        self.fb = camera.fx * camera.baseline            # disparity (px) = fb / depth (m)
        self.d_min = self.fb / cfg.max_depth_m           # smallest disparity kept
        self.d_max = self.fb / cfg.min_depth_m
        self._sgbm = cv2.StereoSGBM_create(
            minDisparity=cfg.min_disparity, numDisparities=cfg.num_disparities, blockSize=cfg.block_size,
            P1=cfg.p1, P2=cfg.p2, disp12MaxDiff=cfg.disp12_max_diff, uniquenessRatio=cfg.uniqueness_ratio,
            speckleWindowSize=cfg.speckle_window_size, speckleRange=cfg.speckle_range,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)

    # --- dense ----------------------------------------------------------------------------
    def compute_disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """HxW float32 disparity (pixels, left image) with NaN where invalid.

        Invalid: SGBM's "no match" (<= minDisparity, which includes its speckle-filtered
        regions), disparities whose depth falls outside the configured depth range, and
        textureless pixels (grey standard deviation in the block below `min_texture`), where
        SGBM only propagates its neighbours' disparities.
        With `pad_left`, both images are padded on the left by num_disparities columns so
        that the left border (which SGBM never matches) gets disparities too."""
        gl, gr = grey_image(left), grey_image(right)
        if gl.shape != gr.shape:
            raise ValueError(f"left and right images differ in size: {gl.shape} vs {gr.shape}")
        gr = self.match_exposure(gl, gr)
        pad = self.cfg.num_disparities + self.cfg.min_disparity if self.cfg.pad_left else 0
        if pad > 0:
            gl = cv2.copyMakeBorder(gl, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
            gr = cv2.copyMakeBorder(gr, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
        raw = self._sgbm.compute(gl, gr)
        if pad > 0:
            raw = raw[:, pad:]
        disp = raw.astype(np.float32) / 16.0
        invalid = (raw <= self.cfg.min_disparity * 16) | (disp < self.d_min) | (disp > self.d_max)
        if self.cfg.min_texture > 0:
            invalid |= local_std(grey_image(left), self.cfg.block_size) < self.cfg.min_texture
        if pad > 0:
            # a left-border pixel can only match inside the right image: d <= u
            u = np.arange(disp.shape[1], dtype=np.float32)[None, :]
            invalid |= disp > u
        disp[invalid] = np.nan
        return disp

    def refine(self, left: np.ndarray, right: np.ndarray, disparity: np.ndarray, window: int,
               iterations: int = 2) -> np.ndarray:
        """`disparity` of this pair refined densely (`refine_disparity`, the right image first
        mapped onto the left's exposure); depths outside the configured range become invalid."""
        gl, gr = grey_image(left), grey_image(right)
        d = refine_disparity(gl, self.match_exposure(gl, gr), disparity, window, iterations)
        with np.errstate(invalid="ignore"):
            d[(d < self.d_min) | (d > self.d_max)] = np.nan
        return d

    def match_exposure(self, gl: np.ndarray, gr: np.ndarray) -> np.ndarray:
        """The right grey image mapped affinely onto the left's mean and contrast (SGBM's cost
        compares raw intensities; the cameras' gains differ from frame to frame). The statistics
        leave out the strips one camera sees and the other does not (half the disparity range)."""
        strip = min(self.cfg.num_disparities // 2, gl.shape[1] // 4)
        a = gl[:, strip:].astype(np.float32)
        b = gr[:, : gr.shape[1] - strip].astype(np.float32)
        sa, sb = float(a.std()), float(b.std())
        if not (np.isfinite(sa) and np.isfinite(sb)) or sa < 1e-6 or sb < 1e-6:
            return gr
        gain = sa / sb
        out = (gr.astype(np.float32) - np.float32(b.mean())) * np.float32(gain) + np.float32(a.mean())
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)

    def points_from_disparity(self, features: Features, disparity: np.ndarray, left: np.ndarray | None = None,
                              right: np.ndarray | None = None) -> StereoPoints:
        """Stereo points at the left keypoints from a disparity map (bilinear sub-pixel lookup).

        A keypoint is valid when its four neighbouring disparities are valid, differ by at most
        `subpixel_max_spread_px`, and the interpolated depth is inside the depth range. With the
        rectified images given and `refine_subpixel`, each disparity is refined by 1-D Lucas-Kanade
        tracking of the keypoint's patch into the right image (SGBM's sub-pixel step is biased low
        by a few hundredths of a pixel at short range; see tools/stereo_bias.py), and with
        `refine_plane` once more with the patch sheared by the local disparity plane (slanted
        ground). Keypoints whose plane window lies less than `min_surface_share` on their own
        surface (a depth edge) get no depth."""
        uv = np.asarray(features.keypoints_uv, np.float64).reshape(-1, 2)
        n = uv.shape[0]
        out = empty_stereo(n)
        if n == 0:
            return out
        h, w = disparity.shape
        u0 = np.floor(uv[:, 0]).astype(np.int64)
        v0 = np.floor(uv[:, 1]).astype(np.int64)
        inside = (u0 >= 0) & (v0 >= 0) & (u0 + 1 < w) & (v0 + 1 < h)
        # keypoints exactly on the last row/column: use the last cell
        edge = ~inside & (u0 >= 0) & (v0 >= 0) & (u0 < w) & (v0 < h)
        u0 = np.where(edge, np.minimum(u0, w - 2), u0)
        v0 = np.where(edge, np.minimum(v0, h - 2), v0)
        inside |= edge
        idx = np.flatnonzero(inside)
        if idx.size == 0:
            return out
        a, b = u0[idx], v0[idx]
        fu = np.clip(uv[idx, 0] - a, 0.0, 1.0)
        fv = np.clip(uv[idx, 1] - b, 0.0, 1.0)
        d00, d10 = disparity[b, a], disparity[b, a + 1]
        d01, d11 = disparity[b + 1, a], disparity[b + 1, a + 1]
        corners = np.stack([d00, d10, d01, d11], axis=1).astype(np.float64)
        ok = np.all(np.isfinite(corners), axis=1)
        spread = corners.max(axis=1) - corners.min(axis=1)          # NaN where a corner is invalid
        ok &= np.nan_to_num(spread, nan=np.inf) <= self.cfg.subpixel_max_spread_px
        d = (d00 * (1 - fu) * (1 - fv) + d10 * fu * (1 - fv) + d01 * (1 - fu) * fv + d11 * fu * fv)
        ok &= np.isfinite(d) & (d >= self.d_min) & (d <= self.d_max) & (d > 0)
        sel = idx[ok]
        d = d[ok]
        planes = None
        if sel.size and (self.cfg.min_surface_share > 0 or self.cfg.refine_plane):
            planes, share = disparity_planes(disparity, uv[sel], d, self.cfg.plane_window_px // 2)
            keep = ~(share < self.cfg.min_surface_share)         # NaN (window off the image) stays
            sel, d, planes = sel[keep], d[keep], planes[keep]
        if self.cfg.refine_subpixel and left is not None and right is not None and sel.size:
            gl, gr = grey_image(left), grey_image(right)
            d = self._refine(gl, gr, uv[sel], d)
            if self.cfg.refine_plane:
                d = self._refine_sheared(gl, gr, uv[sel], d, planes)
            keep = np.isfinite(d) & (d >= self.d_min) & (d <= self.d_max)
            sel, d = sel[keep], d[keep]
        self._fill(out, sel, uv[sel], d, uv[sel, 1])
        return out

    def _refine(self, gl: np.ndarray, gr: np.ndarray, uv: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Disparities refined by Lucas-Kanade from (u - d, v) in the right image, each patch's
        gain and bias estimated along (the cameras' exposures differ); a keypoint whose track
        fails, leaves its row by 0.5 px or moves by more than 1 px keeps the SGBM value."""
        start = np.column_stack([uv[:, 0] - d, uv[:, 1]])
        p1, ok = track_patches(gl, gr, uv, start, int(self.cfg.refine_window_px), max_px=np.inf)
        d_ref = uv[:, 0] - p1[:, 0]
        ok &= (np.abs(p1[:, 1] - uv[:, 1]) < 0.5) & (np.abs(d_ref - d) < 1.0)
        return np.where(ok, d_ref, d)

    def _refine_sheared(self, gl: np.ndarray, gr: np.ndarray, uv: np.ndarray, d: np.ndarray,
                        planes: np.ndarray) -> np.ndarray:
        """Disparities refined by Lucas-Kanade of the left patch warped by its disparity plane
        d = a u + b v + c (a left offset (x, y) lands at (x - a x - b y, y) in the right image);
        a keypoint whose track fails, leaves its row by 0.5 px or moves by more than 1 px keeps d."""
        n = len(uv)
        J = np.zeros((n, 2, 2))
        J[:, 0, 0] = 1.0 - planes[:, 0]
        J[:, 0, 1] = -planes[:, 1]
        J[:, 1, 1] = 1.0
        start = np.column_stack([uv[:, 0] - d, uv[:, 1]])
        p, ok = track_warped(gl, gr, uv, start, J, int(self.cfg.refine_window_px), max_px=1.0, min_ncc=0.0)
        ok &= np.abs(p[:, 1] - uv[:, 1]) < 0.5
        return np.where(ok, uv[:, 0] - p[:, 0], d)

    # --- sparse ---------------------------------------------------------------------------
    def points_from_matches(self, feat_left: Features, feat_right: Features, matches: Matches) -> StereoPoints:
        """Stereo points at the left keypoints from left-right keypoint matches.

        A match is kept when it lies on the same rectified row (|vL - vR| <= row_tolerance_px)
        and its disparity uL - uR is positive with a depth inside the depth range; a left
        keypoint matched more than once keeps its most confident match."""
        n = len(feat_left)
        out = empty_stereo(n)
        if len(matches) == 0 or n == 0:
            return out
        i0 = np.asarray(matches.idx0, np.int64)
        i1 = np.asarray(matches.idx1, np.int64)
        uvl = np.asarray(feat_left.keypoints_uv, np.float64)[i0]
        uvr = np.asarray(feat_right.keypoints_uv, np.float64)[i1]
        d = uvl[:, 0] - uvr[:, 0]
        ok = (np.abs(uvl[:, 1] - uvr[:, 1]) <= self.cfg.row_tolerance_px) & (d > 0)
        ok &= (d >= self.d_min) & (d <= self.d_max)
        if not np.any(ok):
            return out
        conf = np.asarray(matches.confidence, np.float64)
        order = np.flatnonzero(ok)
        order = order[np.argsort(-conf[order], kind="stable")]
        _, first = np.unique(i0[order], return_index=True)
        keep = order[first]
        # the row of a rectified correspondence: the mean of both measurements
        v = 0.5 * (uvl[keep, 1] + uvr[keep, 1])
        self._fill(out, i0[keep], uvl[keep], d[keep], v, uv_right=uvr[keep])
        return out

    def _fill(self, out: StereoPoints, sel: np.ndarray, uv_left: np.ndarray, d: np.ndarray, v: np.ndarray,
              uv_right: np.ndarray | None = None) -> None:
        if sel.size == 0:
            return
        z = self.fb / d
        uv = np.stack([uv_left[:, 0], v], axis=1)
        out.points_c[sel] = back_project(self.camera.K, uv, z)
        out.uv_right[sel] = uv_right if uv_right is not None else np.stack([uv_left[:, 0] - d, v], axis=1)
        out.valid[sel] = True
