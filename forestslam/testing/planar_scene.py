"""A tiny exact stereo renderer for front-end tests: random-textured planes, ray-cast per pixel.

Every pixel's ray is intersected with every plane (nearest hit wins) and the plane's noise
texture is sampled bilinearly at the hit, so the ground-truth depth (and disparity) of every
pixel is known exactly. Rectified stereo: the right camera is the left one moved by the
baseline along its x axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter

from frontend.geometry import make_T
from frontend.types import StereoCamera, StereoFrame


def noise_texture(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A (size, size) float32 multi-scale noise texture in [0, 255], periodic (wraps)."""
    tex = np.zeros((size, size), np.float32)
    for sigma, w in ((1.0, 1.0), (2.5, 1.0), (6.0, 0.8), (15.0, 0.6)):
        n = rng.standard_normal((size, size)).astype(np.float32)
        n = gaussian_filter(n, sigma, mode="wrap")
        tex += w * n / (n.std() + 1e-9)
    tex = (tex - tex.mean()) / (tex.std() + 1e-9)
    return np.clip(128.0 + 45.0 * tex, 0.0, 255.0).astype(np.float32)


@dataclass
class Plane:
    """Points X with n . (X - origin) = 0, textured along the in-plane axes a1, a2."""

    origin: np.ndarray
    a1: np.ndarray
    a2: np.ndarray
    texture: np.ndarray
    texel_m: float
    half_extent: tuple[float, float] | None = None   # None: infinite

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.a1, self.a2)
        return n / np.linalg.norm(n)


class PlanarScene:
    def __init__(self, planes: list[Plane]) -> None:
        self.planes = planes

    def render(self, camera: StereoCamera, T_w_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grey uint8 image and float64 depth (z in the camera, inf where no plane) seen from T_w_c."""
        w, h = camera.width, camera.height
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays_c = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], axis=-1)
        R, C = T_w_c[:3, :3], T_w_c[:3, 3]
        rays_w = rays_c @ R.T
        depth = np.full((h, w), np.inf)
        image = np.full((h, w), 128.0, np.float32)
        for pl in self.planes:
            n = pl.normal
            denom = rays_w @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                t = ((pl.origin - C) @ n) / denom        # ray parameter = depth z (rays have z_c = 1)
            X = C + rays_w * t[..., None]
            s1 = (X - pl.origin) @ pl.a1
            s2 = (X - pl.origin) @ pl.a2
            hit = np.isfinite(t) & (t > 1e-6) & (t < depth)
            if pl.half_extent is not None:
                hit &= (np.abs(s1) <= pl.half_extent[0]) & (np.abs(s2) <= pl.half_extent[1])
            if not np.any(hit):
                continue
            size = pl.texture.shape[0]
            mx = np.mod(s1 / pl.texel_m, size).astype(np.float32)
            my = np.mod(s2 / pl.texel_m, size).astype(np.float32)
            val = cv2.remap(pl.texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            image[hit] = val[hit]
            depth[hit] = t[hit]
        return np.clip(np.rint(image), 0, 255).astype(np.uint8), depth

    def render_stereo(self, camera: StereoCamera, T_w_c: np.ndarray, index: int = 0, stamp: float = 0.0
                      ) -> tuple[StereoFrame, np.ndarray]:
        """A rectified StereoFrame (grey images) and the left depth."""
        left, depth = self.render(camera, T_w_c)
        right, _ = self.render(camera, T_w_c @ make_T(np.eye(3), [camera.baseline, 0.0, 0.0]))
        return StereoFrame(index, stamp, left, right, rectified=True), depth


def small_camera(width: int = 320, height: int = 200, f: float = 240.0, baseline: float = 0.25) -> StereoCamera:
    return StereoCamera(f, f, (width - 1) / 2.0, (height - 1) / 2.0, baseline, width, height)


def forest_like_scene(seed: int = 0, fx: float = 240.0, near: float = 4.0, far: float = 16.0,
                      backdrop: float = 30.0) -> PlanarScene:
    """Fronto-parallel boards at several depths ("trunks"), a ground plane and a far backdrop.

    Texel sizes keep texture detail near one pixel at the board's depth (little aliasing)."""
    rng = np.random.default_rng(seed)
    ex, ey, ez = np.eye(3)
    planes = [Plane(np.array([0.0, 0.0, backdrop]), ex, ey, noise_texture(rng), backdrop / fx)]   # backdrop
    planes.append(Plane(np.array([0.0, 1.6, 0.0]), ex, ez, noise_texture(rng), 0.02))              # ground (y down)
    for k in range(24):
        z = rng.uniform(near, far)
        x = rng.uniform(-6.0, 6.0)
        y = rng.uniform(-1.5, 0.5)
        planes.append(Plane(np.array([x, y, z]), ex, ey, noise_texture(rng, 256), z / fx * 0.8,
                            half_extent=(rng.uniform(0.2, 0.7), rng.uniform(1.0, 3.0))))
    return PlanarScene(planes)


def trajectory(n: int, step_m: float = 0.15, yaw_deg_per_frame: float = 0.4) -> list[np.ndarray]:
    """T_w_c for n frames: forward along z with a gentle sideways sway and yaw."""
    from scipy.spatial.transform import Rotation

    poses = []
    for i in range(n):
        yaw = np.radians(yaw_deg_per_frame * i)
        R = Rotation.from_euler("y", yaw).as_matrix()
        t = np.array([0.3 * np.sin(0.25 * i), 0.02 * np.sin(0.5 * i), step_m * i])
        poses.append(make_T(R, t))
    return poses
