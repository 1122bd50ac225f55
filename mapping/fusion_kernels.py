"""The per-view loop of `mapping.cloud.fused_keyframe_cloud`, compiled (numba).

In NumPy each neighbouring view cost two (N,3) transforms, a projection, a remap and a dozen
more passes over the reference keyframe's points (about 1.2 ms a view at 480x300, 16 views a
keyframe); here one pass a view does it all (about 0.3 ms). Compiled on first use and cached
beside this file.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from frontend.patch_kernels import bilinear


@njit(cache=True, nogil=True)
def add_agreeing_view(X, T, disparity, fx, fy, cx, cy, fb, min_depth, dz_rel, max_diff, S, num):
    """Reference-frame points X (N,3), each on its pixel's ray, in a view at T = T_view_ref with
    float32 `disparity` (NaN: none). Where the view's bilinear disparity at a point's projection
    is within `max_diff` of the predicted fb / z, adds g^2 to S[i] and g r to num[i]: r the
    measured less the predicted disparity, g the predicted disparity's change per metre of the
    reference depth (a relative step `dz_rel` along the ray). Points not beyond `min_depth` in
    the view are left out."""
    e = 1.0 + dz_rel
    for i in range(X.shape[0]):
        x, y, z0 = X[i, 0], X[i, 1], X[i, 2]
        z = T[2, 0] * x + T[2, 1] * y + T[2, 2] * z0 + T[2, 3]
        ze = T[2, 0] * (x * e) + T[2, 1] * (y * e) + T[2, 2] * (z0 * e) + T[2, 3]   # a little deeper on the ray
        if not (z > min_depth and ze > min_depth):
            continue
        iz = 1.0 / z
        u = np.float32(fx * (T[0, 0] * x + T[0, 1] * y + T[0, 2] * z0 + T[0, 3]) * iz + cx)
        v = np.float32(fy * (T[1, 0] * x + T[1, 1] * y + T[1, 2] * z0 + T[1, 3]) * iz + cy)
        r = bilinear(disparity, np.float64(u), np.float64(v)) - fb * iz
        if not abs(r) <= max_diff:                  # (also NaN: no disparity there, or outside the view)
            continue
        g = fb * (1.0 / ze - iz) / (z0 * dz_rel)
        S[i] += g * g
        num[i] += g * r
