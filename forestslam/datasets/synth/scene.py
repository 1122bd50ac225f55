"""Geometry of the synthetic forest: an analytic heightfield, tree trunks with crowns, bushes,
rocks and fallen logs, merged into one triangle mesh for Open3D's ray caster.

Every triangle carries a material and an object id; vertices carry smooth normals and, for
cylinders (trunks, logs), surface coordinates in metres (around, along) so that bark is fixed
on the object. Objects keep out of a corridor around the robot's path.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

# materials (per triangle)
GROUND, BARK, BUSH, CROWN, LOG, ROCK = range(6)
MATERIAL_NAMES = ["ground", "bark", "bush", "crown", "log", "rock"]


@dataclass
class Terrain:
    """Smooth ground height h(x, y) as a sum of random plane waves (fractal-ish, metres)."""

    k: np.ndarray        # (M,2) wave vectors (rad/m)
    amp: np.ndarray      # (M,)
    phase: np.ndarray    # (M,)
    smooth: np.ndarray   # (M,) bool: waves long enough for the robot's suspension to follow

    @staticmethod
    def random(rng: np.random.Generator) -> "Terrain":
        ks, amps, smooth = [], [], []
        # (wavelength m, amplitude m, count)
        for lam, a, n in ((60.0, 1.2, 3), (25.0, 0.5, 4), (11.0, 0.18, 5), (4.5, 0.05, 6), (1.7, 0.015, 6)):
            ang = rng.uniform(0, 2 * np.pi, n)
            lam_i = lam * rng.uniform(0.8, 1.25, n)
            k = (2 * np.pi / lam_i)[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
            ks.append(k)
            amps.append(a * rng.uniform(0.6, 1.0, n) / np.sqrt(n))
            smooth.append(np.full(n, lam >= 11.0))
        k = np.concatenate(ks)
        return Terrain(k, np.concatenate(amps), rng.uniform(0, 2 * np.pi, len(k)), np.concatenate(smooth))

    def height(self, x: np.ndarray, y: np.ndarray, smooth_only: bool = False) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        sel = self.smooth if smooth_only else np.ones(len(self.amp), bool)
        arg = np.multiply.outer(x, self.k[sel, 0]) + np.multiply.outer(y, self.k[sel, 1]) + self.phase[sel]
        return (np.cos(arg) * self.amp[sel]).sum(axis=-1)

    def gradient(self, x: np.ndarray, y: np.ndarray, smooth_only: bool = False) -> np.ndarray:
        """(..., 2) gradient dh/dx, dh/dy."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        sel = self.smooth if smooth_only else np.ones(len(self.amp), bool)
        arg = np.multiply.outer(x, self.k[sel, 0]) + np.multiply.outer(y, self.k[sel, 1]) + self.phase[sel]
        s = -np.sin(arg) * self.amp[sel]
        return np.stack([(s * self.k[sel, 0]).sum(axis=-1), (s * self.k[sel, 1]).sum(axis=-1)], axis=-1)


@dataclass
class MeshParts:
    """Accumulates triangle meshes with per-vertex normals/uv and per-triangle material/object."""

    vertices: list = field(default_factory=list)
    normals: list = field(default_factory=list)
    uvs: list = field(default_factory=list)
    faces: list = field(default_factory=list)
    material: list = field(default_factory=list)
    obj: list = field(default_factory=list)
    n_vertices: int = 0
    n_objects: int = 0

    def add(self, V: np.ndarray, F: np.ndarray, material: int, N: np.ndarray | None = None,
            uv: np.ndarray | None = None) -> int:
        """Add one object; returns its object id."""
        V = np.asarray(V, dtype=np.float64)
        F = np.asarray(F, dtype=np.int64)
        if N is None:
            N = vertex_normals(V, F)
        if uv is None:
            uv = np.zeros((len(V), 2))
        self.vertices.append(V)
        self.normals.append(np.asarray(N, dtype=np.float64))
        self.uvs.append(np.asarray(uv, dtype=np.float64))
        self.faces.append(F + self.n_vertices)
        self.material.append(np.full(len(F), material, np.int8))
        oid = self.n_objects
        self.obj.append(np.full(len(F), oid, np.int32))
        self.n_vertices += len(V)
        self.n_objects += 1
        return oid


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])  # area weighted
    idx = F.ravel()
    w = np.repeat(fn, 3, axis=0)
    N = np.stack([np.bincount(idx, weights=w[:, c], minlength=len(V)) for c in range(3)], axis=1)
    return N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)


def _orthonormal(axis: np.ndarray, ref: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    a = axis / np.linalg.norm(axis)
    ref = np.array([1.0, 0.0, 0.0]) if ref is None else ref
    if abs(a @ ref) > 0.9:
        ref = np.array([0.0, 1.0, 0.0])
    e1 = ref - (ref @ a) * a
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


def tapered_cylinder(p0: np.ndarray, axis: np.ndarray, heights: np.ndarray, radii: np.ndarray, seg: int,
                     uv_offset: tuple[float, float] = (0.0, 0.0), cap_end: bool = False,
                     cap_start: bool = False, around_tile_m: float = 0.5):
    """A surface of revolution about `axis` from `p0`: rings at `heights` with `radii`.

    Returns V, F, N, uv (uv = metres around the circumference, metres along the axis, offset), with
    a duplicated seam so uv is continuous; the circumference is divided into a whole number of
    texture tiles of about `around_tile_m`, so the seam is invisible."""
    a = axis / np.linalg.norm(axis)
    e1, e2 = _orthonormal(a)
    th = np.linspace(0.0, 2 * np.pi, seg + 1)
    heights = np.asarray(heights, dtype=float)
    radii = np.asarray(radii, dtype=float)
    nring = len(heights)
    r_mean = float(np.mean(radii))
    n_tiles = max(1, int(round(2 * np.pi * r_mean / around_tile_m)))
    u_len = n_tiles * around_tile_m  # metres of texture around
    # slope of the radius at each ring, for the cone's normals
    j0 = np.maximum(np.arange(nring) - 1, 0)
    j1 = np.minimum(np.arange(nring) + 1, nring - 1)
    dr = (radii[j1] - radii[j0]) / np.maximum(heights[j1] - heights[j0], 1e-9)
    radial = np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2                  # (S+1,3)
    V = (p0 + heights[:, None, None] * a + radii[:, None, None] * radial[None]).reshape(-1, 3)
    N = radial[None] - dr[:, None, None] * a
    N = (N / np.linalg.norm(N, axis=2, keepdims=True)).reshape(-1, 3)
    UV = np.stack([np.broadcast_to(th / (2 * np.pi) * u_len + uv_offset[0], (nring, seg + 1)),
                   np.broadcast_to((heights + uv_offset[1])[:, None], (nring, seg + 1))], axis=-1).reshape(-1, 2)
    j = np.arange(seg)
    b0 = (np.arange(nring - 1) * (seg + 1))[:, None]
    b1 = b0 + seg + 1
    F = np.concatenate([np.stack([b0 + j, b0 + j + 1, b1 + j + 1], axis=-1).reshape(-1, 3),
                        np.stack([b0 + j, b1 + j + 1, b1 + j], axis=-1).reshape(-1, 3)])
    for cap, ring, sign in ((cap_start, 0, -1.0), (cap_end, nring - 1, 1.0)):
        if not cap:
            continue
        c = len(V)
        centre = p0 + heights[ring] * a
        ring_v = V[ring * (seg + 1): ring * (seg + 1) + seg + 1]
        V = np.concatenate([V, [centre], ring_v])
        N = np.concatenate([N, np.tile(sign * a, (seg + 2, 1))])
        cap_uv = (ring_v - centre) @ np.stack([e1, e2], axis=1)
        UV = np.concatenate([UV, [[uv_offset[0], uv_offset[1]]], cap_uv + np.array(uv_offset)])
        k = np.arange(seg)
        tri = np.stack([np.full(seg, c), c + 1 + k, c + 2 + k], axis=1)
        if sign < 0:  # the ring runs anticlockwise about the axis: flip the start cap to face -axis
            tri = tri[:, [0, 2, 1]]
        F = np.concatenate([F, tri])
    return V, F, N, UV


@functools.lru_cache(maxsize=None)
def _sphere(rings: int, seg: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit UV sphere: (V,3) directions and outward-facing (F,3) triangles."""
    th = np.linspace(0, np.pi, rings + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, seg, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    d = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=-1).reshape(-1, 3)
    d = np.concatenate([d, [[0, 0, 1.0], [0, 0, -1.0]]])
    top, bot = len(d) - 2, len(d) - 1
    F = []
    j = np.arange(seg)
    jn = (j + 1) % seg
    for i in range(rings - 2):
        b0, b1 = i * seg, (i + 1) * seg
        F.append(np.stack([b0 + j, b1 + j, b1 + jn], axis=1))
        F.append(np.stack([b0 + j, b1 + jn, b0 + jn], axis=1))
    F.append(np.stack([np.full(seg, top), j, jn], axis=1))
    last = (rings - 2) * seg
    F.append(np.stack([np.full(seg, bot), last + jn, last + j], axis=1))
    F = np.concatenate(F)
    fn = np.cross(d[F[:, 1]] - d[F[:, 0]], d[F[:, 2]] - d[F[:, 0]])
    if np.sum(fn * d[F].mean(axis=1)) < 0:
        F = F[:, [0, 2, 1]]
    d.setflags(write=False)
    F.setflags(write=False)
    return d, F


_BLOB_BANDS = np.repeat([[1.5, 3.0, 1.0], [3.0, 6.0, 0.5], [6.0, 10.0, 0.25]], 4, axis=0)


def blob(rng: np.random.Generator, centre: np.ndarray, radii: np.ndarray, rings: int = 9, seg: int = 16,
         bumpiness: float = 0.22):
    """A deformed ellipsoid (bush, crown, rock): UV sphere with smooth random radial displacement
    (12 plane waves over the sphere in three frequency bands)."""
    d, F = _sphere(rings, seg)
    k = rng.normal(size=(len(_BLOB_BANDS), 3))
    k *= (rng.uniform(_BLOB_BANDS[:, 0], _BLOB_BANDS[:, 1]) / np.linalg.norm(k, axis=1))[:, None]
    phase = rng.uniform(0, 2 * np.pi, len(_BLOB_BANDS))
    disp = np.cos(d @ k.T + phase) @ _BLOB_BANDS[:, 2]
    disp = 1.0 + bumpiness * disp / np.sqrt(4 * 1.3125)
    V = centre + d * disp[:, None] * radii
    return V, F


@dataclass
class ForestScene:
    """The merged mesh and what the shader and the ground-truth scan need to know about it."""

    vertices: np.ndarray      # (V,3) float64 world
    normals: np.ndarray       # (V,3) smooth vertex normals
    uvs: np.ndarray           # (V,2) surface coordinates in metres (cylinders)
    faces: np.ndarray         # (F,3) int64
    material: np.ndarray      # (F,) int8
    obj: np.ndarray           # (F,) int32 object id
    obj_tint: np.ndarray      # (O,3) per-object colour multiplier
    obj_shift: np.ndarray     # (O,2) per-object texture offset (metres)
    terrain: Terrain
    extent: tuple[float, float, float, float]   # xmin, xmax, ymin, ymax of the ground
    counts: dict
    ground_z: np.ndarray                        # (ny+1, nx+1) heights of the ground mesh's grid
    ground_step: float

    def ground_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height of the ground mesh at (x, y) (bilinear in its grid cell; the mesh's two
        triangles per cell differ from this by well under a millimetre)."""
        gx = (np.asarray(x, dtype=np.float64) - self.extent[0]) / self.ground_step
        gy = (np.asarray(y, dtype=np.float64) - self.extent[2]) / self.ground_step
        ny, nx = self.ground_z.shape
        ix = np.clip(np.floor(gx).astype(np.int64), 0, nx - 2)
        iy = np.clip(np.floor(gy).astype(np.int64), 0, ny - 2)
        fx = np.clip(gx - ix, 0.0, 1.0)
        fy = np.clip(gy - iy, 0.0, 1.0)
        Z = self.ground_z
        a = Z[iy, ix] * (1 - fx) + Z[iy, ix + 1] * fx
        b = Z[iy + 1, ix] * (1 - fx) + Z[iy + 1, ix + 1] * fx
        return a * (1 - fy) + b * fy

    def raycasting_scene(self, nthreads: int = 0):
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene(nthreads=nthreads)
        scene.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                            o3d.core.Tensor(self.faces.astype(np.uint32)))
        return scene


def _poisson_sample(rng: np.random.Generator, n: int, extent, min_dist: float, keep) -> np.ndarray:
    """Up to n points in extent, at least min_dist apart, for which keep(xy, r) is True (dart throwing)."""
    xmin, xmax, ymin, ymax = extent
    cand = np.stack([rng.uniform(xmin, xmax, 4 * n), rng.uniform(ymin, ymax, 4 * n)], axis=1)
    cell = min_dist / np.sqrt(2)
    grid: dict[tuple[int, int], int] = {}
    out: list[np.ndarray] = []
    ok = keep(cand)
    for p, good in zip(cand, ok):
        if not good:
            continue
        gx, gy = int(p[0] // cell), int(p[1] // cell)
        clash = False
        for dx in range(-2, 3):
            for dy in range(-2, 3):
                q = grid.get((gx + dx, gy + dy))
                if q is not None and np.hypot(*(out[q] - p)) < min_dist:
                    clash = True
                    break
            if clash:
                break
        if clash:
            continue
        grid[(gx, gy)] = len(out)
        out.append(p)
        if len(out) >= n:
            break
    return np.array(out).reshape(-1, 2)


def build_scene(rng: np.random.Generator, path_xy: np.ndarray, terrain: Terrain, *, margin: float = 40.0,
                min_size: float = 100.0, ground_step: float = 0.5, tree_density: float = 0.045, bush_density: float = 0.03,
                log_density: float = 0.004, rock_density: float = 0.006, corridor: float = 1.5) -> ForestScene:
    """Build the forest on `terrain` around a robot path (N,2 xy samples); nothing stands within
    `corridor` m of it."""
    extent = _scene_extent(path_xy, margin, min_size)
    path_tree = cKDTree(path_xy)

    def path_dist(xy: np.ndarray) -> np.ndarray:
        return path_tree.query(np.asarray(xy).reshape(-1, 2))[0]

    objs = _SceneObjects(rng)
    extent, Z = _add_ground(objs, terrain, extent, ground_step)
    area = (extent[1] - extent[0]) * (extent[3] - extent[2])
    n_trunks, n_crowns = _add_trees(objs, terrain, extent, int(tree_density * area), path_dist, corridor)
    count_bush = _add_bushes(objs, terrain, extent, int(bush_density * area), path_dist, corridor)
    count_rock = _add_rocks(objs, terrain, extent, int(rock_density * area), path_dist, corridor)
    count_log = _add_logs(objs, terrain, extent, int(log_density * area), path_dist, corridor)

    parts = objs.parts
    return ForestScene(
        vertices=np.concatenate(parts.vertices), normals=np.concatenate(parts.normals),
        uvs=np.concatenate(parts.uvs), faces=np.concatenate(parts.faces),
        material=np.concatenate(parts.material), obj=np.concatenate(parts.obj),
        obj_tint=np.stack(objs.tints), obj_shift=np.stack(objs.shifts), terrain=terrain, extent=extent,
        counts={"trunks": n_trunks, "crowns": n_crowns, "bushes": count_bush, "rocks": count_rock,
                "logs": count_log, "triangles": int(sum(len(f) for f in parts.faces))},
        ground_z=Z, ground_step=ground_step)


@dataclass
class _SceneObjects:
    """The scene's objects as they are added: meshes, per-object tints and texture offsets."""

    rng: np.random.Generator
    parts: MeshParts = field(default_factory=MeshParts)
    tints: list = field(default_factory=list)
    shifts: list = field(default_factory=list)

    def add(self, V, F, mat, N=None, uv=None, tint=(1.0, 1.0, 1.0)) -> None:
        """Add one object; its texture offset is drawn from `rng` after the object's own draws."""
        self.parts.add(V, F, mat, N, uv)
        self.tints.append(np.asarray(tint, dtype=float))
        self.shifts.append(self.rng.uniform(0, 50, 2))


def _scene_extent(path_xy: np.ndarray, margin: float, min_size: float) -> tuple[float, float, float, float]:
    """xmin, xmax, ymin, ymax: the path's bounding box grown by `margin`, at least `min_size` wide."""
    lo = path_xy.min(axis=0)
    hi = path_xy.max(axis=0)
    centre = 0.5 * (lo + hi)
    half = np.maximum(0.5 * (hi - lo) + margin, 0.5 * min_size)
    return (centre[0] - half[0], centre[0] + half[0], centre[1] - half[1], centre[1] + half[1])


def _add_ground(objs: _SceneObjects, terrain: Terrain, extent, ground_step: float):
    """The ground as a regular grid heightfield over `extent` (grown to whole cells): returns
    that extent and the grid's heights."""
    nx = int(np.ceil((extent[1] - extent[0]) / ground_step))
    ny = int(np.ceil((extent[3] - extent[2]) / ground_step))
    extent = (extent[0], extent[0] + nx * ground_step, extent[2], extent[2] + ny * ground_step)
    xs = extent[0] + ground_step * np.arange(nx + 1)
    ys = extent[2] + ground_step * np.arange(ny + 1)
    X, Y = np.meshgrid(xs, ys)
    Z = terrain.height(X, Y)
    G = terrain.gradient(X, Y)
    Vg = np.stack([X, Y, Z], axis=-1).reshape(-1, 3)
    Ng = np.stack([-G[..., 0], -G[..., 1], np.ones_like(Z)], axis=-1).reshape(-1, 3)
    Ng /= np.linalg.norm(Ng, axis=1, keepdims=True)
    i = (np.arange(ny)[:, None] * (nx + 1) + np.arange(nx)[None, :]).ravel()
    Fg = np.concatenate([np.stack([i, i + 1, i + nx + 2], axis=1), np.stack([i, i + nx + 2, i + nx + 1], axis=1)])
    objs.add(Vg, Fg, GROUND, Ng, Vg[:, :2])
    return extent, Z


def _add_trees(objs: _SceneObjects, terrain: Terrain, extent, n_trees: int, path_dist, corridor: float):
    """Up to `n_trees` trees (a trunk, 60 % of them with a crown), 1.3 m apart, clear of the
    corridor: returns the numbers of trunks and crowns."""
    rng = objs.rng
    trees = _poisson_sample(rng, n_trees, extent, 1.3, lambda xy: path_dist(xy) > corridor + 0.6)
    radii = np.clip(rng.lognormal(np.log(0.22), 0.4, len(trees)), 0.1, 0.5)   # base radius (m)
    n_trunks = n_crowns = 0
    for (x, y), r in zip(trees, radii):
        if path_dist([x, y])[0] < corridor + 1.35 * r:   # the flared foot stays out of the corridor
            continue
        p0, axis, height = _add_trunk(objs, terrain, x, y, r)
        n_trunks += 1
        if rng.random() < 0.6:  # a crown of a few leafy clumps around the top
            _add_crown(objs, p0 + (0.4 + height) * axis, height)
            n_crowns += 1
    return n_trunks, n_crowns


def _add_trunk(objs: _SceneObjects, terrain: Terrain, x: float, y: float, r: float):
    """A tapered, slightly tilted trunk with a flared foot, base radius `r`, standing at (x, y):
    returns its foot point, axis and height."""
    rng = objs.rng
    height = rng.uniform(8.0, 15.0)
    tilt = np.radians(rng.uniform(0.0, 6.0))
    az = rng.uniform(0, 2 * np.pi)
    axis = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
    z0 = float(terrain.height(x, y))
    p0 = np.array([x, y, z0 - 0.4])
    top = rng.uniform(0.45, 0.7)
    # flared foot, then a straight taper cut into short rings (tight boxes for the ray caster)
    n_up = int(np.ceil((height - 2.1) / 1.5))
    h_up = np.linspace(2.5, 0.4 + height, n_up + 1)
    hs = np.concatenate([[0.0, 0.4, 0.9], h_up])
    r_up = (1.0 - 0.1 * (1 - top)) + (top - (1.0 - 0.1 * (1 - top))) * (h_up - 2.5) / (h_up[-1] - 2.5)
    rs = r * np.concatenate([[1.35, 1.3, 1.05], r_up])
    seg = 18 if r < 0.25 else 24
    V, F, N, uv = tapered_cylinder(p0, axis, hs, rs, seg, tuple(rng.uniform(0, 20, 2)), cap_end=True)
    bark = rng.uniform(0.85, 1.15) * np.array([1.0, rng.uniform(0.9, 1.05), rng.uniform(0.85, 1.05)])
    objs.add(V, F, BARK, N, uv, bark)
    return p0, axis, height


def _add_crown(objs: _SceneObjects, top_p: np.ndarray, height: float) -> None:
    """A crown of 2 to 4 leafy clumps around `top_p`, the top of a trunk `height` m tall."""
    rng = objs.rng
    tint = rng.uniform(0.8, 1.15) * np.array([rng.uniform(0.9, 1.1), 1.0, rng.uniform(0.9, 1.1)])
    for _ in range(int(rng.integers(2, 5))):
        cr = min(rng.uniform(1.0, 2.2), (height - 4.0) / 2.0)  # lowest leaves >= ~4 m up
        c = top_p + np.array([*rng.normal(0, 0.8, 2), rng.uniform(-1.5, 0.3)])
        Vc, Fc = blob(rng, c, np.array([cr, cr * rng.uniform(0.8, 1.2), cr * rng.uniform(0.6, 1.0)]),
                      rings=11, seg=20, bumpiness=0.35)
        objs.add(Vc, Fc, CROWN, tint=tint)


def _add_bushes(objs: _SceneObjects, terrain: Terrain, extent, n_bush: int, path_dist, corridor: float) -> int:
    """Of `n_bush` bushes at random places, those clear of the corridor: returns how many."""
    rng = objs.rng
    bush_xy = np.stack([rng.uniform(extent[0], extent[1], n_bush), rng.uniform(extent[2], extent[3], n_bush)], axis=1)
    bush_r = rng.uniform(0.3, 1.1, n_bush)
    ok = path_dist(bush_xy) > corridor - 0.3 + 1.2 * bush_r
    count_bush = 0
    for (x, y), r, good in zip(bush_xy, bush_r, ok):
        if not good:
            continue
        rz = r * rng.uniform(0.5, 0.9)
        c = np.array([x, y, float(terrain.height(x, y)) + 0.45 * rz])
        V, F = blob(rng, c, np.array([r, r * rng.uniform(0.7, 1.3), rz]), rings=9, seg=16, bumpiness=0.28)
        objs.add(V, F, BUSH,
                 tint=rng.uniform(0.75, 1.2) * np.array([rng.uniform(0.85, 1.2), 1.0, rng.uniform(0.8, 1.1)]))
        count_bush += 1
    return count_bush


def _add_rocks(objs: _SceneObjects, terrain: Terrain, extent, n_rock: int, path_dist, corridor: float) -> int:
    """Of `n_rock` rocks at random places, those clear of the corridor: returns how many."""
    rng = objs.rng
    count_rock = 0
    for _ in range(n_rock):
        x, y = rng.uniform(extent[0], extent[1]), rng.uniform(extent[2], extent[3])
        r = rng.uniform(0.15, 0.6)
        if path_dist([x, y])[0] < corridor - 0.3 + 1.2 * r:
            continue
        rz = r * rng.uniform(0.4, 0.8)
        c = np.array([x, y, float(terrain.height(x, y)) + 0.2 * rz])
        V, F = blob(rng, c, np.array([r, r * rng.uniform(0.7, 1.2), rz]), rings=8, seg=14, bumpiness=0.18)
        objs.add(V, F, ROCK, tint=rng.uniform(0.8, 1.2) * np.ones(3))
        count_rock += 1
    return count_rock


def _add_logs(objs: _SceneObjects, terrain: Terrain, extent, n_log: int, path_dist, corridor: float) -> int:
    """Of `n_log` fallen logs (lying capped cylinders that follow the ground) at random places,
    those clear of the corridor: returns how many."""
    rng = objs.rng
    count_log = 0
    for _ in range(n_log):
        x, y = rng.uniform(extent[0], extent[1]), rng.uniform(extent[2], extent[3])
        length = rng.uniform(2.0, 6.0)
        r = rng.uniform(0.12, 0.35)
        az = rng.uniform(0, 2 * np.pi)
        d = np.array([np.cos(az), np.sin(az)])
        ends = np.array([[x, y] - 0.5 * length * d, [x, y] + 0.5 * length * d])
        along = ends[0] + np.linspace(0, 1, 9)[:, None] * (ends[1] - ends[0])
        if np.min(path_dist(along)) < corridor - 0.2 + r:
            continue
        z = terrain.height(ends[:, 0], ends[:, 1]) + 0.6 * r
        p_a = np.array([ends[0, 0], ends[0, 1], z[0]])
        p_b = np.array([ends[1, 0], ends[1, 1], z[1]])
        ax = p_b - p_a
        L = float(np.linalg.norm(ax))
        V, F, N, uv = tapered_cylinder(p_a, ax, np.array([0.0, L]), np.array([r, r * rng.uniform(0.8, 1.0)]), 16,
                                       tuple(rng.uniform(0, 20, 2)), cap_end=True, cap_start=True)
        objs.add(V, F, LOG, N, uv, rng.uniform(0.8, 1.15) * np.ones(3))
        count_log += 1
    return count_log
