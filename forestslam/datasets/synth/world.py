"""The synthetic forest as a whole: scene, robot trajectory, calibrated stereo rig and renderer.

`ForestWorld(frames, trajectory, seed, scale)` is deterministic in its arguments. `render(i)`
gives the raw (distorted) stereo pair of frame i, ray cast with Open3D through every pixel's
undistorted ray, shaded with world-fixed textures, sun with shadows, sky and fog; `depth(i)` the
z-depth of the same rays; `ground_truth_scan()` points sampled on the surfaces near the path,
`ground_truth_mesh()` the triangles of the same region.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from forestslam.datasets.calibration import PinholeCamera, StereoCalibration
from forestslam.datasets.synth import scene as sc
from forestslam.datasets.synth.path import RobotPath, body_poses, speed_profile
from forestslam.datasets.synth.sway import FoliageSway, SceneCaster
from forestslam.datasets.synth.textures import TextureSet, triplanar

log = logging.getLogger(__name__)

CAMERA_HEIGHT_M = 1.3
FPS = 10.0
GT_RATE_FACTOR = 2           # /gt_poses at twice the image rate
START_STAMP_S = 1000.0
FOG_M = 70.0                 # distance at which 63 % of the colour is fog
NOISE_DN = 1.0               # sensor noise (std, 8-bit levels)

_EDGE_SUBPIXELS = ((-1 / 3, -1 / 6), (1 / 3, 1 / 6))  # with the centre: 3 samples per silhouette pixel
_GAMMA_LUT = (255.0 * np.linspace(0.0, 1.0, 16384) ** (1 / 2.2)).astype(np.float32)  # linear -> 8-bit

SKY_HORIZON = np.array([0.62, 0.70, 0.78], np.float32)
SKY_ZENITH = np.array([0.20, 0.36, 0.70], np.float32)
SUN_RGB = np.array([1.9, 1.78, 1.55], np.float32)
AMBIENT_RGB = np.array([0.66, 0.72, 0.85], np.float32)


def default_calibration(scale: float) -> StereoCalibration:
    from forestslam.config import load_config
    from forestslam.paths import config_path

    cfg = load_config(config_path("botanic_garden.yaml"))
    return StereoCalibration.from_config(cfg.calibration).scaled(scale)


def pixel_rays(cam: PinholeCamera) -> np.ndarray:
    """(H*W,3) camera-frame ray directions (x, y, 1) through the centres of the raw (distorted)
    pixels, row-major: the undistorted normalised coordinates of each pixel."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
    pts = np.stack([u, v], axis=-1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    n = cv2.undistortPoints(pts, cam.K, cam.dist, None, np.eye(3), np.eye(3), crit).reshape(-1, 2)
    return np.column_stack([n, np.ones(len(n))])


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


class GroundShadow:
    """Sun visibility (0..1) of the ground, cast once on a fine grid and looked up bilinearly.

    The scene and the sun are static, so the ground's shadows are a map; bilinear lookups give a
    soft edge about the size of the sun's penumbra. The map is filled lazily in tiles, only where
    something looks (a tile's values do not depend on the order in which tiles are filled)."""

    TILE = 128

    def __init__(self, scene: sc.ForestScene, rc, sun_dir: np.ndarray, step: float = 0.08) -> None:
        xmin, xmax, ymin, ymax = scene.extent
        self.scene, self.rc, self.sun_dir, self.step = scene, rc, np.asarray(sun_dir, float), step
        self.x0, self.y0 = xmin, ymin
        self.nx = int(np.ceil((xmax - xmin) / step)) + 1
        self.ny = int(np.ceil((ymax - ymin) / step)) + 1
        self.vis = np.zeros((self.ny, self.nx), np.float32)
        self.done = np.zeros((-(-self.ny // self.TILE), -(-self.nx // self.TILE)), bool)

    def _fill(self, tiles: np.ndarray) -> None:
        import open3d as o3d

        T = self.TILE
        blocks, origins = [], []
        for ty, tx in tiles:
            r = np.arange(ty * T, min((ty + 1) * T, self.ny))
            c = np.arange(tx * T, min((tx + 1) * T, self.nx))
            Y, X = np.meshgrid(self.y0 + r * self.step, self.x0 + c * self.step, indexing="ij")
            Z = self.scene.ground_height(X, Y)
            origins.append(np.stack([X, Y, Z + 0.05], axis=-1).reshape(-1, 3))
            blocks.append((r, c))
        o = np.concatenate(origins)
        rays = np.concatenate([o, np.broadcast_to(self.sun_dir, o.shape)], axis=1).astype(np.float32)
        occ = self.rc.test_occlusions(o3d.core.Tensor(rays)).numpy()
        k = 0
        for (ty, tx), (r, c) in zip(tiles, blocks):
            n = len(r) * len(c)
            self.vis[r[0]:r[-1] + 1, c[0]:c[-1] + 1] = np.where(occ[k:k + n], 0.0, 1.0).reshape(len(r), len(c))
            self.done[ty, tx] = True
            k += n

    def __call__(self, p: np.ndarray) -> np.ndarray:
        gx = (np.asarray(p[:, 0], np.float64) - self.x0) / self.step
        gy = (np.asarray(p[:, 1], np.float64) - self.y0) / self.step
        ix = np.clip(gx.astype(np.int64), 0, self.nx - 2)
        iy = np.clip(gy.astype(np.int64), 0, self.ny - 2)
        T = self.TILE
        ntx = self.done.shape[1]
        want = np.zeros(self.done.size, bool)
        for ty in (iy // T, (iy + 1) // T):
            for tx in (ix // T, (ix + 1) // T):
                want[ty * ntx + tx] = True
        missing = np.nonzero(want & ~self.done.ravel())[0]
        if len(missing):
            self._fill(np.stack([missing // ntx, missing % ntx], axis=1))
        fx = np.clip(gx - ix, 0.0, 1.0).astype(np.float32)
        fy = np.clip(gy - iy, 0.0, 1.0).astype(np.float32)
        flat = self.vis.ravel()
        k = iy * self.nx + ix
        a = flat[k] + (flat[k + 1] - flat[k]) * fx
        b = flat[k + self.nx] + (flat[k + self.nx + 1] - flat[k + self.nx]) * fx
        return a + (b - a) * fy


@dataclass
class Hits:
    """What the rays of one image hit."""

    depth: np.ndarray       # (H*W,) float32 z in the camera frame (inf: sky)
    hit: np.ndarray         # (H*W,) bool
    points_w: np.ndarray    # (M,3) float32 hit points of the rays that hit
    tri: np.ndarray         # (M,) triangle ids
    bary: np.ndarray        # (M,2) barycentric (u, v) of the hit in its triangle
    dist: np.ndarray        # (M,) euclidean distance camera -> hit
    view_w: np.ndarray      # (M,3) unit ray directions of the hits, world
    rays_w: np.ndarray      # (H*W,3) ray directions (camera z = 1), world
    ray_norm: np.ndarray    # (H*W,) their lengths


class ForestWorld:
    """A deterministic synthetic forest sequence (see module doc)."""

    def __init__(self, frames: int, trajectory: str = "loop", seed: int = 0, scale: float = 0.5, *,
                 still_s: float = 1.0, speed: float = 1.0, fps: float = FPS, nthreads: int = 0,
                 calibration: StereoCalibration | None = None, sway: float = 0.0) -> None:
        if frames < 1:
            raise ValueError(f"frames must be >= 1, got {frames}")
        if not 0.0 <= sway <= 1.0:
            raise ValueError(f"sway (share of the foliage that sways) must be in [0, 1], got {sway}")
        self.sway_share = float(sway)
        self.frames = int(frames)
        self.kind = trajectory
        self.seed = int(seed)
        self.scale = float(scale)
        self.fps = float(fps)
        self.calibration = calibration if calibration is not None else default_calibration(scale)
        # independent streams, so that what is built lazily does not depend on what was asked first
        rng_path, rng_terrain, rng_sun = (np.random.default_rng([self.seed, k]) for k in (0, 3, 6))
        self._nthreads = nthreads

        # time and arc length
        self.stamps = START_STAMP_S + np.arange(self.frames) / self.fps
        n_gt = (self.frames - 1) * GT_RATE_FACTOR + 1
        self.gt_stamps = START_STAMP_S + np.arange(n_gt) / (self.fps * GT_RATE_FACTOR)
        s_img = speed_profile(self.stamps - START_STAMP_S, still_s, speed)
        s_gt = speed_profile(self.gt_stamps - START_STAMP_S, still_s, speed)
        self.arc_length = s_img
        self.path = RobotPath.make(trajectory, float(s_gt[-1]), rng_path)
        self.terrain = sc.Terrain.random(rng_terrain)
        sun_az = rng_sun.uniform(0, 2 * np.pi)
        sun_el = np.radians(rng_sun.uniform(35.0, 55.0))
        self.sun_dir = np.array([np.cos(sun_el) * np.cos(sun_az), np.cos(sun_el) * np.sin(sun_az), np.sin(sun_el)])

        T_body_cam = self.calibration.T_body_cam
        body_h = CAMERA_HEIGHT_M - T_body_cam[2, 3]
        self.T_w_body = body_poses(self.path, s_img, self.terrain, body_h)
        self.gt_T_w_body = body_poses(self.path, s_gt, self.terrain, body_h)
        self.T_w_left = self.T_w_body @ T_body_cam
        self.T_w_right = self.T_w_left @ self.calibration.T_left_right
        self.path_length_m = float(np.linalg.norm(np.diff(self.gt_T_w_body[:, :3, 3], axis=0), axis=1).sum())
        self._scene: sc.ForestScene | None = None

    def _build(self) -> None:
        """The scene, textures, ray caster and per-pixel rays (built on first use: trajectories and
        metadata need none of it)."""
        if self._scene is not None:
            return
        self._scene = sc.build_scene(np.random.default_rng([self.seed, 4]), self.path.samples(), self.terrain)
        self._textures = TextureSet.build(np.random.default_rng([self.seed, 5]))
        self._faces = self._scene.faces
        self._normals32 = self._scene.normals.astype(np.float32)
        self._uvs32 = self._scene.uvs.astype(np.float32)
        self._rays = {}
        self._ray_grad = {}
        for cam in ("left", "right"):
            pin = self.camera(cam)
            r = pixel_rays(pin)
            self._rays[cam] = (r.astype(np.float32), np.linalg.norm(r, axis=1).astype(np.float32))
            # d ray / d pixel (central differences), for the sub-pixel rays of anti-aliasing
            g = r.reshape(pin.height, pin.width, 3)
            du = np.gradient(g, axis=1).reshape(-1, 3) if pin.width > 1 else np.zeros_like(r)
            dv = np.gradient(g, axis=0).reshape(-1, 3) if pin.height > 1 else np.zeros_like(r)
            self._ray_grad[cam] = (du.astype(np.float32), dv.astype(np.float32))
        self._sway = FoliageSway.build(self._scene, self.sway_share, np.random.default_rng([self.seed, 9]))
        self._caster = SceneCaster(self._scene, self._sway, self._nthreads)
        self._rc = self._caster.static      # the static triangles (all of them without a sway)
        # the ground's shadow map holds the static scene's shadows; swaying foliage casts its own per frame
        self._shadow = GroundShadow(self._scene, self._rc, self.sun_dir)
        log.info("synthetic forest: %s, path %.1f m", self._scene.counts, self.path_length_m)

    @property
    def scene(self) -> sc.ForestScene:
        self._build()
        return self._scene

    @property
    def textures(self) -> TextureSet:
        self._build()
        return self._textures

    @property
    def foliage_sway(self) -> FoliageSway | None:
        """The swaying foliage (None without a sway)."""
        self._build()
        return self._sway

    def time_s(self, i: int) -> float:
        """Time of frame i since the start (the swaying foliage's clock)."""
        return float(self.stamps[i] - START_STAMP_S)

    # --- geometry --------------------------------------------------------------------------
    def camera(self, camera: str) -> PinholeCamera:
        return self.calibration.left if camera == "left" else self.calibration.right

    def T_w_cam(self, i: int, camera: str = "left") -> np.ndarray:
        if camera not in ("left", "right"):
            raise ValueError(f"camera must be 'left' or 'right', got {camera!r}")
        return (self.T_w_left if camera == "left" else self.T_w_right)[i]

    def cast(self, T_w_c: np.ndarray, camera: str = "left", t_s: float | None = None) -> Hits:
        """Cast the rays of every raw pixel of `camera` placed at T_w_c, the foliage swayed to
        time `t_s` (None: at rest)."""
        self._build()
        rays_c, norm = self._rays[camera]
        return self._cast(T_w_c, rays_c, norm, t_s)

    def _cast(self, T_w_c: np.ndarray, rays_c: np.ndarray, norm: np.ndarray, t_s: float | None = None) -> Hits:
        """Cast camera-frame rays (N,3) float32 with z = 1 (lengths `norm`) from a camera at T_w_c."""
        R = T_w_c[:3, :3].astype(np.float32)
        rays = np.empty((len(rays_c), 6), np.float32)
        rays[:, :3] = T_w_c[:3, 3]
        # R @ (x, y, 1) per ray, written as broadcasts (much faster than a (N,3)x(3,3) matmul)
        rays[:, 3:] = rays_c[:, 0:1] * R[:, 0] + rays_c[:, 1:2] * R[:, 1] + R[:, 2]
        res = self._caster.cast_rays(rays, t_s)
        t = res["t_hit"]
        hit = np.isfinite(t)
        tri = res["primitive_ids"][hit].astype(np.int64)
        bary = res["primitive_uvs"][hit]
        d_hit = rays[hit, 3:]
        th = t[hit]
        p = rays[hit, :3] + d_hit * th[:, None]
        return Hits(t, hit, p, tri, bary, th * norm[hit], d_hit / norm[hit, None], rays[:, 3:], norm)

    def ray_depth(self, T_w_c: np.ndarray, rays_c: np.ndarray, t_s: float | None = None) -> np.ndarray:
        """Ray parameter t where camera-frame rays (N,3) from a camera at T_w_c first hit the scene
        (foliage swayed to time `t_s`; None: at rest), inf where nothing is hit; for rays with
        z = 1, t is the z-depth."""
        self._build()
        d = np.asarray(rays_c, dtype=np.float64).reshape(-1, 3) @ T_w_c[:3, :3].T
        rays = np.empty((len(d), 6), np.float32)
        rays[:, :3] = T_w_c[:3, 3]
        rays[:, 3:] = d
        return self._caster.cast_rays(rays, t_s)["t_hit"].astype(np.float64)

    def depth(self, i: int, camera: str = "left") -> np.ndarray:
        """(H,W) float32 z-depth (metres, camera frame) of the raw pixels of frame i (at its
        time); inf for sky."""
        cam = self.camera(camera)
        h = self.cast(self.T_w_cam(i, camera), camera, self.time_s(i))
        return h.depth.reshape(cam.height, cam.width)

    # --- shading ---------------------------------------------------------------------------
    def _normals(self, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
        F = self._faces[tri]
        N = self._normals32
        b0 = (1.0 - bary[:, 0] - bary[:, 1])[:, None]
        n = b0 * N[F[:, 0]] + bary[:, 0:1] * N[F[:, 1]] + bary[:, 1:2] * N[F[:, 2]]
        return (n / np.maximum(np.sqrt(np.einsum("ij,ij->i", n, n)), 1e-9)[:, None]).astype(np.float32)

    def _uv(self, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
        F = self._faces[tri]
        U = self._uvs32
        b0 = (1.0 - bary[:, 0] - bary[:, 1])[:, None]
        return b0 * U[F[:, 0]] + bary[:, 0:1] * U[F[:, 1]] + bary[:, 1:2] * U[F[:, 2]]

    def albedo(self, p: np.ndarray, n: np.ndarray, tri: np.ndarray, bary: np.ndarray,
               footprint: np.ndarray) -> np.ndarray:
        """(M,3) linear reflectance of surface points (world-fixed textures, filtered for footprint)."""
        tx = self.textures
        mat = self.scene.material[tri]
        obj = self.scene.obj[tri]
        out = np.zeros((len(p), 3), np.float32)

        sel = np.nonzero(mat == sc.GROUND)[0]
        if len(sel):
            x, y, fp = p[sel, 0], p[sel, 1], footprint[sel]
            ma = tx.macro_a.sample(x, y, fp)
            mb = tx.macro_b.sample(0.8 * x + 0.6 * y, -0.6 * x + 0.8 * y, fp)
            g = tx.grass.sample(x, y, fp)
            gr = tx.gravel.sample(0.8 * x - 0.6 * y, 0.6 * x + 0.8 * y, fp)
            dt = tx.dirt.sample(0.34 * x + 0.94 * y, -0.94 * x + 0.34 * y, fp)
            fn = tx.fine.sample(0.5 * x - 0.87 * y, 0.87 * x + 0.5 * y, fp)
            w = _smoothstep(0.40, 0.62, ma + 0.45 * (mb - 0.5))[:, None]
            litter = np.array([0.30, 0.21, 0.12], np.float32) * (0.1 + 1.8 * (0.6 * gr + 0.4 * dt))[:, None]
            grass = np.array([0.15, 0.24, 0.06], np.float32) * (0.05 + 1.9 * g)[:, None]
            base = litter * (1 - w) + grass * w
            out[sel] = base * (0.6 + 0.8 * mb)[:, None] * (0.6 + 0.8 * fn)[:, None]

        sel = np.nonzero((mat == sc.BARK) | (mat == sc.LOG))[0]
        if len(sel):
            uv = self._uv(tri[sel], bary[sel]) + self.scene.obj_shift[obj[sel]]
            u, v, fp = uv[:, 0], uv[:, 1], footprint[sel]
            b1 = tx.bark.sample(u, v, fp)
            b2 = tx.bark_photo.sample(u, v, fp)
            mm = tx.macro_b.sample(3.0 * u, v, fp)
            is_log = (mat[sel] == sc.LOG)[:, None]
            bark = np.array([0.26, 0.19, 0.13], np.float32) * (0.05 + 1.9 * (0.6 * b1 + 0.4 * b2))[:, None]
            moss = np.array([0.13, 0.18, 0.06], np.float32) * (0.2 + 1.6 * b2)[:, None]
            wm = _smoothstep(0.58, 0.75, mm + np.where(is_log[:, 0], 0.12, 0.0))[:, None]
            col = bark * (1 - wm) + moss * wm
            out[sel] = col * self.scene.obj_tint[obj[sel]] * np.where(is_log, 0.8, 1.0)

        sel = np.nonzero((mat == sc.BUSH) | (mat == sc.CROWN))[0]
        if len(sel):
            q = p[sel] + np.column_stack([self.scene.obj_shift[obj[sel]], np.zeros(len(sel))])
            lf = triplanar(tx.leaves, q, n[sel], footprint[sel])
            mb = triplanar(tx.foliage, q, n[sel], footprint[sel])
            crown = (mat[sel] == sc.CROWN)[:, None]
            green = np.where(crown, np.array([0.08, 0.17, 0.05], np.float32), np.array([0.11, 0.22, 0.05], np.float32))
            out[sel] = green * (0.05 + 1.9 * lf)[:, None] * (0.15 + 1.7 * mb)[:, None] * self.scene.obj_tint[obj[sel]]

        sel = np.nonzero(mat == sc.ROCK)[0]
        if len(sel):
            q = p[sel] + np.column_stack([self.scene.obj_shift[obj[sel]], np.zeros(len(sel))])
            a = triplanar(tx.dirt, q, n[sel], footprint[sel])
            b = triplanar(tx.gravel, q, n[sel], footprint[sel])
            out[sel] = np.array([0.30, 0.29, 0.27], np.float32) * (0.3 + 1.2 * (0.5 * a + 0.5 * b))[:, None] \
                * self.scene.obj_tint[obj[sel]]
        return out

    def lit(self, p: np.ndarray, n: np.ndarray, tri: np.ndarray, bary: np.ndarray, footprint: np.ndarray,
            view_dir: np.ndarray | None = None, t_s: float | None = None) -> np.ndarray:
        """(M,3) linear radiance: albedo x (sky ambient + sun with cast shadows), the foliage
        swayed to time `t_s` (None: at rest; its textures move with it)."""
        if view_dir is not None:  # shade the side facing the camera (thin caps, back faces)
            flip = np.einsum("ij,ij->i", n, view_dir) > 0
            n = np.where(flip[:, None], -n, n)
        alb = self.albedo(self._texture_points(p, tri, bary), n, tri, bary, footprint)
        ndl = n @ self.sun_dir.astype(np.float32)
        vis = np.zeros(len(p), np.float32)
        ground = self.scene.material[tri] == sc.GROUND
        if np.any(ground):
            vis[ground] = self._shadow(p[ground])
            if self._sway is not None:      # the swaying foliage's own, moving shadows
                o = p[ground] + np.float32(0.05) * self.sun_dir.astype(np.float32)
                rays = np.concatenate([o, np.broadcast_to(self.sun_dir, o.shape)], axis=1).astype(np.float32)
                vis[ground] *= ~self._caster.test_occlusions(rays, t_s, moving_only=True)
        other = (ndl > 0) & ~ground
        if np.any(other):
            o = p[other] + 0.02 * n[other]
            rays = np.concatenate([o, np.broadcast_to(self.sun_dir, o.shape)], axis=1).astype(np.float32)
            occ = self._caster.test_occlusions(rays, t_s)
            vis[other] = np.where(occ, 0.0, 1.0)
        sun = (np.maximum(ndl, 0.0) * vis)[:, None] * SUN_RGB
        amb = (0.55 + 0.45 * n[:, 2])[:, None] * AMBIENT_RGB
        return alb * (amb + sun)

    def _texture_points(self, p: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Where the world-fixed textures are looked up for surface points p: p itself, and for a
        point on swaying foliage its rest position (the texture moves with the leaves)."""
        if self._sway is None:
            return p
        moving = np.flatnonzero(self._caster.is_swaying(tri))
        if not len(moving):
            return p
        V = self._scene.vertices
        F = self._faces[tri[moving]]
        b = bary[moving].astype(np.float64)
        q = p.copy()
        q[moving] = (1 - b[:, 0:1] - b[:, 1:2]) * V[F[:, 0]] + b[:, 0:1] * V[F[:, 1]] + b[:, 1:2] * V[F[:, 2]]
        return q

    def _radiance(self, h: Hits, fx: float, t_s: float | None = None) -> np.ndarray:
        """(N,3) float32 linear radiance along the rays of `h`: shaded surface with fog, or sky."""
        elev = np.clip(h.rays_w[:, 2] / h.ray_norm, 0.0, 1.0) ** 0.6
        img = SKY_HORIZON[None] + (SKY_ZENITH - SKY_HORIZON)[None] * elev[:, None]
        if len(h.tri):
            n = self._normals(h.tri, h.bary)
            cos = np.abs(np.einsum("ij,ij->i", n, h.view_w))
            footprint = h.dist * np.float32(1.0 / fx) / np.sqrt(np.maximum(cos, 0.1))
            col = self.lit(h.points_w, n, h.tri, h.bary, footprint, view_dir=h.view_w, t_s=t_s)
            fog = np.exp(h.dist * np.float32(-1.0 / FOG_M))[:, None]
            img[h.hit] = col * fog + SKY_HORIZON[None] * (1 - fog)
        return img

    def _edge_pixels(self, h: Hits, shape: tuple[int, int]) -> np.ndarray:
        """Flat indices of pixels on a silhouette: a 4-neighbour shows another object (or sky), or
        lies more than 10 % nearer or farther."""
        obj = np.full(len(h.hit), -1, np.int64)
        obj[h.hit] = self._scene.obj[h.tri]
        obj = obj.reshape(shape)
        z = np.where(h.hit, h.depth, 1e4).reshape(shape)
        edge = np.zeros(shape, bool)
        for a, b in (((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                     ((slice(1, None), slice(None)), (slice(None, -1), slice(None)))):
            e = (obj[a] != obj[b]) | (np.abs(z[a] - z[b]) > 0.1 * np.minimum(z[a], z[b]))
            edge[a] |= e
            edge[b] |= e
        return np.flatnonzero(edge)

    def render_linear(self, T_w_c: np.ndarray, camera: str = "left",
                      t_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(H,W,3) float32 linear radiance and (H,W) depth of `camera` placed at T_w_c, the
        foliage swayed to time `t_s` (None: at rest).

        One ray per pixel centre; pixels on silhouettes are the mean of the centre and two more
        sub-pixel rays (softer stair steps, as a real pixel integrates an edge; tests use the
        depth of the centre rays)."""
        self._build()
        cam = self.camera(camera)
        rays_c, norm = self._rays[camera]
        h = self._cast(T_w_c, rays_c, norm, t_s)
        img = self._radiance(h, cam.K[0, 0], t_s)
        edge = self._edge_pixels(h, (cam.height, cam.width))
        if len(edge):
            du, dv = self._ray_grad[camera]
            acc = img[edge].copy()
            for ox, oy in _EDGE_SUBPIXELS:
                sub = rays_c[edge] + np.float32(ox) * du[edge] + np.float32(oy) * dv[edge]
                sub[:, 2] = 1.0
                sub_norm = np.sqrt(np.einsum("ij,ij->i", sub, sub))
                acc += self._radiance(self._cast(T_w_c, sub, sub_norm, t_s), cam.K[0, 0], t_s)
            img[edge] = acc * np.float32(1.0 / (1 + len(_EDGE_SUBPIXELS)))
        return img.reshape(cam.height, cam.width, 3), h.depth.reshape(cam.height, cam.width)

    def exposure_gains(self, i: int, exposure_jitter: float) -> tuple[float, float]:
        """(left, right) exposure gains of frame i: exp(G n + G/4 n_cam) with n shared by both
        cameras and n_cam per camera, standard normal, drawn per frame from (seed, i); 1 for G = 0."""
        if exposure_jitter <= 0:
            return 1.0, 1.0
        n = np.random.default_rng([self.seed, 8, int(i)]).standard_normal(3)
        g = float(exposure_jitter)
        return float(np.exp(g * n[0] + 0.25 * g * n[1])), float(np.exp(g * n[0] + 0.25 * g * n[2]))

    def render(self, i: int, blur: int = 0, exposure_jitter: float = 0.0,
               noise_dn: float = NOISE_DN) -> tuple[np.ndarray, np.ndarray]:
        """Raw (distorted) RGB uint8 stereo pair of frame i, both cameras at the frame's time (the
        swaying foliage); exposure (`exposure_gains`), blur and noise are seeded by (seed, i), so a
        frame is the same whatever else is rendered."""
        rng = np.random.default_rng([self.seed, 1, int(i)])
        rng.random(3)           # the draws of the earlier uniform exposure model: the noise keeps its bytes
        out = []
        for camera, gain in zip(("left", "right"), self.exposure_gains(i, exposure_jitter)):
            lin, _ = self.render_linear(self.T_w_cam(i, camera), camera, self.time_s(i))
            out.append(self.to_8bit(lin, gain, blur, noise_dn, rng))
        return out[0], out[1]

    @staticmethod
    def to_8bit(lin: np.ndarray, gain: float, blur: int, noise_dn: float, rng: np.random.Generator) -> np.ndarray:
        """Exposure, soft highlight roll-off, sRGB-like gamma, optional motion blur, sensor noise."""
        x = lin * np.float32(gain)
        x = x / (np.float32(1.0) + np.float32(0.15) * x)
        idx = (np.clip(x, 0.0, 1.0) * np.float32(len(_GAMMA_LUT) - 1) + np.float32(0.5)).astype(np.int32)
        img = _GAMMA_LUT[idx]
        if blur and blur > 1:
            from frontend.degrade import motion_blur

            img = motion_blur(img, int(blur), 0.0)
        if noise_dn > 0:
            img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(noise_dn)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    # --- ground-truth scan -----------------------------------------------------------------
    def ground_truth_scan(self, spacing: float = 0.05, radius: float = 15.0,
                          max_height: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
        """(N,3) float64 points sampled uniformly (about one per spacing^2) on the surfaces within
        `radius` m (horizontally) of the driven path and up to `max_height` m above the ground (the
        camera sees no higher there), and (N,3) uint8 colours (lit, no fog). Parts of objects below
        the ground are left out."""
        from scipy.spatial import cKDTree

        rng = np.random.default_rng([self.seed, 2])
        self._build()
        V, F = self.scene.vertices, self.scene.faces
        path_xy = self.path.samples(0.2)
        tree = cKDTree(path_xy)
        cen = V[F].mean(axis=1)
        near = tree.query(cen[:, :2], distance_upper_bound=radius + 2.0)[0] < radius + 2.0
        if self._sway is not None:      # the moving foliage is no ground truth
            near[self._sway.tri] = False
        tri_ids = np.nonzero(near)[0]
        a, b, c = V[F[tri_ids, 0]], V[F[tri_ids, 1]], V[F[tri_ids, 2]]
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        expect = area / spacing ** 2
        count = np.floor(expect + rng.random(len(expect))).astype(np.int64)
        tri = np.repeat(tri_ids, count)
        r1 = np.sqrt(rng.random(len(tri)))
        r2 = rng.random(len(tri))
        bary = np.column_stack([r1 * (1 - r2), r1 * r2])  # weights of vertices 1 and 2
        Ft = F[tri]
        p = ((1 - bary[:, 0] - bary[:, 1])[:, None] * V[Ft[:, 0]] + bary[:, 0:1] * V[Ft[:, 1]]
             + bary[:, 1:2] * V[Ft[:, 2]])
        keep = tree.query(p[:, :2], distance_upper_bound=radius)[0] <= radius
        above = self.scene.material[tri] == sc.GROUND
        not_ground = ~above
        if np.any(not_ground & keep):
            idx = np.nonzero(not_ground & keep)[0]
            above[idx] = p[idx, 2] >= self.scene.ground_height(p[idx, 0], p[idx, 1]) - 0.005
        keep &= above
        if np.any(keep & not_ground):
            idx = np.nonzero(keep & not_ground)[0]
            keep[idx] = p[idx, 2] <= self.scene.ground_height(p[idx, 0], p[idx, 1]) + max_height
        p, tri, bary = p[keep], tri[keep], bary[keep]
        n = self._normals(tri, bary)
        outside = ~self._inside_objects(p, n)
        p, tri, bary, n = p[outside], tri[outside], bary[outside], n[outside]
        col = np.zeros((len(p), 3), np.float32)
        chunk = 500_000
        for s in range(0, len(p), chunk):
            e = s + chunk
            lin = self.lit(p[s:e], n[s:e], tri[s:e], bary[s:e], np.full(len(p[s:e]), spacing))
            col[s:e] = lin
        rgb = self.to_8bit(col[None], 1.0, 0, 0.0, rng)[0]
        return p, rgb

    def ground_truth_mesh(self, radius: float = 15.0, max_height: float = 8.0,
                          margin: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The scene's triangles in the region `ground_truth_scan` samples, for point-to-mesh
        evaluation: (V,3) float64 vertices, (F,3) int64 faces, (F,) int8 materials. A triangle is
        kept whole when its centroid lies within `radius` + `margin` m (horizontally) of the path
        and (objects) its lowest vertex is at most `max_height` + `margin` m above the ground, so a
        map point at the scan's border still finds its own surface; the scene does not move."""
        from scipy.spatial import cKDTree

        self._build()
        V, F = self.scene.vertices, self.scene.faces
        cen = V[F].mean(axis=1)
        lim = radius + margin
        keep = cKDTree(self.path.samples(0.2)).query(cen[:, :2], distance_upper_bound=lim)[0] <= lim
        obj = keep & (self.scene.material != sc.GROUND)
        idx = np.nonzero(obj)[0]
        low = V[F[idx]].min(axis=1)
        keep[idx] = low[:, 2] <= self.scene.ground_height(low[:, 0], low[:, 1]) + max_height + margin
        used, F_new = np.unique(F[keep], return_inverse=True)
        return V[used], F_new.reshape(-1, 3).astype(np.int64), self.scene.material[keep]

    def _inside_objects(self, p: np.ndarray, n: np.ndarray, chunk: int = 1_000_000) -> np.ndarray:
        """(N,) bool: surface points enclosed by another (closed) object, e.g. ground under a bush
        or a trunk's top inside its crown: a ray along the normal meets the inside of a surface."""
        out = np.zeros(len(p), bool)
        for s in range(0, len(p), chunk):
            nn = n[s:s + chunk].astype(np.float64)
            rays = np.concatenate([p[s:s + chunk] + 0.01 * nn, nn], axis=1).astype(np.float32)
            res = self._caster.cast_rays(rays, None)
            t = res["t_hit"]
            back = np.einsum("ij,ij->i", res["primitive_normals"], nn) > 0
            out[s:s + chunk] = np.isfinite(t) & (t < 10.0) & back
        return out

    # --- trajectories ----------------------------------------------------------------------
    def frame_range(self, s_lo: float, s_hi: float) -> tuple[int, int] | None:
        """First and last frame whose arc length lies in [s_lo, s_hi] (None if none)."""
        idx = np.nonzero((self.arc_length >= s_lo - 1e-9) & (self.arc_length <= s_hi + 1e-9))[0]
        if len(idx) == 0:
            return None
        return int(idx[0]), int(idx[-1])

    def revisit_ranges(self) -> list[dict]:
        """Pairs of frame ranges (first, last) that see the same place: `retraverse` (same heading)
        or `crossing` (figure8, ~90 degrees apart), with their arc-length ranges."""
        out = []
        for r in self.path.revisits:
            fa, fb = self.frame_range(*r.a), self.frame_range(*r.b)
            if fa is None or fb is None:
                continue
            ya = self.path.heading(np.array([0.5 * (r.a[0] + r.a[1])]))[0]
            yb = self.path.heading(np.array([0.5 * (r.b[0] + r.b[1])]))[0]
            dyaw = float(np.degrees(abs((yb - ya + np.pi) % (2 * np.pi) - np.pi)))
            out.append({"kind": r.kind, "a": list(fa), "b": list(fb), "heading_diff_deg": round(dyaw, 1),
                        "a_arc_m": [round(x, 3) for x in r.a], "b_arc_m": [round(x, 3) for x in r.b]})
        return out
