"""Re-observations measured against a track's first (anchor) patch.

A keyframe's keypoints that continue a track were found by Lucas-Kanade tracking from the previous
keyframe's patch (`tracker.refine_tracks`), so each re-observation inherits the error of the one
before it and a track drifts off its surface point (on the synthetic forest: 0.6 px at the second
observation, 1.2 px from the sixth on; `tools/backend_replay.py RECORD --truth`). Bundle
adjustment treats the observations as independent, so the drift goes into the poses.

Here every re-observation is measured against the patch of the track's first keyframe instead,
warped into the current view by the homography of the local surface plane: the plane comes from
the anchor's disparity map (in a rectified pair a plane's disparity is affine in the pixel,
d = a u + b v + c), the motion from the odometry poses. The errors of a track's observations are
then independent of each other.
"""

from __future__ import annotations

import numpy as np


def disparity_planes(disparity: np.ndarray | None, uv: np.ndarray, d_centre: np.ndarray,
                     half: int = 6, tol_px: float = 0.75, min_share: float = 0.6
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(N,3) coefficients (a, b, c) of d = a u + b v + c fitted to the disparity map in a
    (2 half + 1)^2 window around each keypoint, using the pixels within `tol_px` (plus 5 %) of the
    keypoint's own disparity `d_centre` (the same surface), and (N,) the share of the window's
    pixels that qualify. Where fewer than `min_share` qualify, or there is no disparity map, the
    plane is fronto-parallel: (0, 0, d) (and the share is NaN without a map or off the image)."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    d_centre = np.asarray(d_centre, np.float64).reshape(-1)
    out = np.column_stack([np.zeros(len(uv)), np.zeros(len(uv)), d_centre])
    share = np.full(len(uv), np.nan)
    if disparity is None or not len(uv):
        return out, share
    h, w = disparity.shape
    r = np.arange(-half, half + 1)
    du, dv = np.meshgrid(r, r)
    du, dv = du.reshape(-1), dv.reshape(-1)
    ui = np.rint(uv[:, 0]).astype(np.int64)
    vi = np.rint(uv[:, 1]).astype(np.int64)
    inside = (ui - half >= 0) & (vi - half >= 0) & (ui + half < w) & (vi + half < h) & np.isfinite(d_centre)
    idx = np.flatnonzero(inside)
    if not idx.size:
        return out, share
    U = ui[idx, None] + du[None, :]
    V = vi[idx, None] + dv[None, :]
    D = disparity[V, U].astype(np.float64)                         # (M, W) NaN where invalid
    with np.errstate(invalid="ignore"):
        use = np.isfinite(D) & (np.abs(D - d_centre[idx, None]) <= tol_px + 0.05 * d_centre[idx, None])
    share[idx] = use.mean(axis=1)
    enough = share[idx] >= min_share
    # weighted least squares per keypoint in coordinates relative to the keypoint
    x = U - uv[idx, 0:1]
    y = V - uv[idx, 1:2]
    wgt = use.astype(np.float64)
    Dz = np.where(use, D, 0.0)
    s = lambda a: np.sum(wgt * a, axis=1)                          # noqa: E731
    A = np.stack([np.stack([s(x * x), s(x * y), s(x)], -1),
                  np.stack([s(x * y), s(y * y), s(y)], -1),
                  np.stack([s(x), s(y), s(np.ones_like(x))], -1)], 1)
    bvec = np.stack([s(x * Dz), s(y * Dz), s(Dz)], -1)
    good = enough & (np.abs(np.linalg.det(A)) > 1e-9)
    if good.any():
        sol = np.linalg.solve(A[good], bvec[good][..., None])[..., 0]   # (a, b, d at the keypoint)
        k = idx[good]
        out[k, 0], out[k, 1] = sol[:, 0], sol[:, 1]
        out[k, 2] = sol[:, 2] - sol[:, 0] * uv[k, 0] - sol[:, 1] * uv[k, 1]
    return out, share


def plane_affines(K: np.ndarray, T_cur_anchor: np.ndarray, planes: np.ndarray, fb: float,
                  uv_anchor: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each anchor keypoint on its disparity plane: the predicted current position (N,2), the
    2x2 Jacobian of the plane homography there (anchor pixel offsets -> current ones, (N,2,2)),
    and whether the prediction is usable (in front of both cameras).

    The plane's homography is H = K R K^-1 + K t [a b c] / fb for T_cur_anchor = [R | t]:
    a rectified pair's disparity a u + b v + c equals fb / z on the plane n.X = d0, so
    n / d0 = [a b c] K / fb."""
    uv = np.asarray(uv_anchor, np.float64).reshape(-1, 2)
    n = len(uv)
    R, t = T_cur_anchor[:3, :3], T_cur_anchor[:3, 3]
    Kinv = np.linalg.inv(K)
    H0 = K @ R @ Kinv                                              # (3,3)
    Kt = K @ t                                                     # (3,)
    H = H0[None] + Kt[None, :, None] * (planes[:, None, :] / fb)   # (N,3,3)
    x = np.column_stack([uv, np.ones(n)])
    y = np.einsum("nij,nj->ni", H, x)
    ok = (y[:, 2] > 1e-9) & np.all(np.isfinite(y), axis=1) & (np.sum(planes * x, axis=1) > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = y[:, :2] / y[:, 2:3]
        # d(p)/d(x) = (H[:2,:2] - p H[2,:2]) / y_z
        J = (H[:, :2, :2] - p[:, :, None] * H[:, None, 2, :2]) / y[:, 2, None, None]
    ok &= np.all(np.isfinite(J.reshape(n, -1)), axis=1)
    return p, J, ok


def track_warped(anchor: np.ndarray, cur: np.ndarray, uv_anchor: np.ndarray, uv_init: np.ndarray,
                 J: np.ndarray, window_px: int = 11, iterations: int = 20, eps_px: float = 0.01,
                 max_px: float = 2.0, min_ncc: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N,2) in `cur` of the anchor patches warped by J (anchor offset = J^-1 current
    offset), by translation-only inverse-compositional Lucas-Kanade started at `uv_init`, with
    the patches' mean and contrast normalised (lighting). Returns (uv, ok): a track is not ok when
    its template is flat or singular, it leaves the image, does not converge, ends more than
    `max_px` from `uv_init`, or the patches' normalised cross-correlation there is below `min_ncc`
    (occlusion, a patch across a depth edge); those rows keep `uv_init`."""
    from frontend import patch_kernels

    uv_init = np.ascontiguousarray(uv_init, np.float64).reshape(-1, 2)
    n = len(uv_init)
    if n == 0:
        return uv_init.copy(), np.zeros(0, bool)
    J = np.asarray(J, np.float64).reshape(n, 2, 2)
    det_j = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    invertible = np.isfinite(det_j) & (np.abs(det_j) > 1e-6)
    Jinv = np.repeat(np.eye(2)[None], n, axis=0)
    Jinv[invertible] = np.linalg.inv(J[invertible])
    return patch_kernels.track_rows(
        np.ascontiguousarray(anchor, np.float32), np.ascontiguousarray(cur, np.float32),
        np.ascontiguousarray(uv_anchor, np.float64).reshape(-1, 2), uv_init, Jinv, invertible,
        int(window_px) // 2, int(iterations), float(eps_px), float(max_px), float(min_ncc))


def track_patches(ref: np.ndarray, cur: np.ndarray, uv_ref: np.ndarray, uv_init: np.ndarray, window_px: int = 11,
                  max_px: float = 2.0, iterations: int = 30, eps_px: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N,2) in `cur` of the `ref` patches around `uv_ref`: `track_warped` with the
    identity warp (translation-only Lucas-Kanade from `uv_init`), each patch's gain and bias
    estimated with it, so a change of exposure between the images moves nothing. Returns (uv, ok)
    as `track_warped`, with no correlation threshold (the callers gate on geometry)."""
    uv_init = np.asarray(uv_init, np.float64).reshape(-1, 2)
    J = np.broadcast_to(np.eye(2), (len(uv_init), 2, 2))
    return track_warped(ref, cur, np.asarray(uv_ref, np.float64).reshape(-1, 2), uv_init, J, window_px,
                        iterations, eps_px, max_px, min_ncc=-1.0)


def photometric_normalised(grey: np.ndarray, mean: float = 128.0, std: float = 48.0) -> np.ndarray:
    """uint8 `grey` mapped affinely to the given mean and standard deviation (clipped to 0..255):
    an exposure change between two images becomes (nearly) none."""
    g = np.asarray(grey, np.float32)
    s = float(g.std())
    if not np.isfinite(s) or s < 1e-6:
        return np.asarray(grey, np.uint8)
    out = (g - np.float32(g.mean())) * np.float32(std / s) + np.float32(mean)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
