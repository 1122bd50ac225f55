"""The per-patch loop of `frontend.anchored.track_warped`, compiled (numba).

Vectorised over the patches in NumPy, each Gauss-Newton iteration was a dozen array passes and
a remap, and a few patches that converge slowly kept all of them going: most rows stop after 3-6
iterations, a handful run all 30. Here each patch iterates on its own until it stops. The code is
compiled on first use and cached beside this file (`load` compiles or loads it ahead of time).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def bilinear(img, x, y):
    """Bilinear sample of float32 `img` at (x, y), NaN where a neighbour is outside (cv2.remap's
    INTER_LINEAR with a NaN constant border)."""
    h, w = img.shape
    if not (x >= 0.0 and y >= 0.0):               # (also NaN)
        return np.nan
    x0, y0 = int(x), int(y)
    if x0 + 1 > w - 1 or y0 + 1 > h - 1:
        return np.nan
    ax, ay = x - x0, y - y0
    top = (1.0 - ax) * img[y0, x0] + ax * img[y0, x0 + 1]
    bottom = (1.0 - ax) * img[y0 + 1, x0] + ax * img[y0 + 1, x0 + 1]
    return (1.0 - ay) * top + ay * bottom


@njit(cache=True, nogil=True)
def sample_window(img, px, py, half, out):
    """The (2 half + 1)^2 window of float32 `img` centred at (px, py), bilinear, into `out` (row
    by row); returns its mean, NaN when a sample would need a pixel outside (as `bilinear`). All
    samples share one fractional offset, so the weights are computed once."""
    h, w = img.shape
    x, y = px - half, py - half
    if not (x >= 0.0 and y >= 0.0):
        return np.nan
    x0, y0 = int(x), int(y)
    W = 2 * half + 1
    if x0 + W > w - 1 or y0 + W > h - 1:
        return np.nan
    ax, ay = x - x0, y - y0
    w00, w01, w10, w11 = (1.0 - ay) * (1.0 - ax), (1.0 - ay) * ax, ay * (1.0 - ax), ay * ax
    total = 0.0
    for r in range(W):
        for c in range(W):
            v = (w00 * img[y0 + r, x0 + c] + w01 * img[y0 + r, x0 + c + 1]
                 + w10 * img[y0 + r + 1, x0 + c] + w11 * img[y0 + r + 1, x0 + c + 1])
            out[r * W + c] = v
            total += v
    return total / (W * W)


@njit(cache=True, nogil=True)
def track_rows(anchor, cur, ua, uv_init, jinv, usable, half, iterations, eps_px, max_px, min_ncc):
    """track_warped's per-patch work: each row's template, its Gauss-Newton iterations and checks."""
    n = ua.shape[0]
    S = 2 * half + 3                              # the template with one pixel of margin for gradients
    W = 2 * half + 1
    P = W * W
    h, w = cur.shape
    out = uv_init.copy()
    good = np.zeros(n, np.bool_)
    T = np.empty((S, S))
    Tz = np.empty(P)
    gx = np.empty(P)
    gy = np.empty(P)
    I = np.empty(P)
    for i in range(n):
        if not usable[i]:
            continue
        # the anchor's patch, sampled on the current image's pixel grid mapped back by J^-1
        finite = True
        for r in range(S):
            oy = r - half - 1.0
            for c in range(S):
                ox = c - half - 1.0
                v = bilinear(anchor, ua[i, 0] + jinv[i, 0, 0] * ox + jinv[i, 0, 1] * oy,
                              ua[i, 1] + jinv[i, 1, 0] * ox + jinv[i, 1, 1] * oy)
                T[r, c] = v
                if not np.isfinite(v):
                    finite = False
        if not finite:
            continue
        t_mean = 0.0
        for r in range(W):
            for c in range(W):
                t_mean += T[r + 1, c + 1]
        t_mean /= P
        tt = 0.0
        h00 = 0.0
        h01 = 0.0
        h11 = 0.0
        sgx = 0.0
        sgy = 0.0
        sgtx = 0.0
        sgty = 0.0
        for r in range(W):
            for c in range(W):
                k = r * W + c
                tz = T[r + 1, c + 1] - t_mean
                dx = 0.5 * (T[r + 1, c + 2] - T[r + 1, c])
                dy = 0.5 * (T[r + 2, c + 1] - T[r, c + 1])
                Tz[k] = tz
                gx[k] = dx
                gy[k] = dy
                tt += tz * tz
                h00 += dx * dx
                h01 += dx * dy
                h11 += dy * dy
                sgx += dx
                sgy += dy
                sgtx += dx * tz
                sgty += dy * tz
        t_std = np.sqrt(tt / P)
        det = h00 * h11 - h01 * h01
        tr = max(h00 + h11, 1e-12)
        if not (det > 1e-6 * tr * tr and t_std > 1.0):
            continue
        i00, i01, i11 = h11 / det, -h01 / det, h00 / det
        t_std = max(t_std, 1e-9)
        px, py = uv_init[i, 0], uv_init[i, 1]
        converged = False
        for _ in range(iterations):
            m = sample_window(cur, px, py, half, I)
            if np.isnan(m):
                break
            ss = 0.0
            bx = 0.0
            by = 0.0
            for k in range(P):
                iz = I[k] - m
                ss += iz * iz
                bx += gx[k] * I[k]
                by += gy[k] * I[k]
            # Gauss-Newton on e = (I - m) - gain Tz, the patch's bias and gain fitted: the step is
            # H^-1 sum(G e) / gain, with sum(G e) = sum(G I) - m sum(G) - gain sum(G Tz)
            gain = np.sqrt(ss / P) / t_std
            bx = (bx - m * sgx - gain * sgtx) / max(gain, 1e-9)
            by = (by - m * sgy - gain * sgty) / max(gain, 1e-9)
            dpx = i00 * bx + i01 * by
            dpy = i01 * bx + i11 * by
            px -= dpx
            py -= dpy
            if dpx * dpx + dpy * dpy < eps_px * eps_px:
                converged = True
                break
            if not (np.isfinite(px) and np.isfinite(py)):
                break
        if not converged:
            continue
        # the patches' normalised cross-correlation where the track ended
        m = sample_window(cur, px, py, half, I)
        if np.isnan(m):
            continue
        num = 0.0
        ss = 0.0
        for k in range(P):
            iz = I[k] - m
            num += iz * Tz[k]
            ss += iz * iz
        ncc = num / np.sqrt(ss * tt) if ss * tt > 0.0 else np.nan
        if not (ncc >= min_ncc) and not (np.isnan(ncc) and min_ncc <= -1.0):
            continue
        if not (px >= half and py >= half and px < w - half - 1 and py < h - half - 1):
            continue
        if (px - uv_init[i, 0]) ** 2 + (py - uv_init[i, 1]) ** 2 > max_px * max_px:
            continue
        out[i, 0], out[i, 1] = px, py
        good[i] = True
    return out, good


def load() -> None:
    """Compile `track_rows` for track_warped's argument types (or load it from the cache)."""
    img = np.zeros((4, 4), np.float32)
    uv = np.ones((1, 2))
    track_rows(img, img, uv, uv, np.eye(2)[None].copy(), np.ones(1, np.bool_), 1, 1, 1e-3, 1.0, 0.0)
