"""Foliage that sways in the wind, and the ray caster that sees the scene at a time.

A share of the foliage elements (bushes and crown clumps: the leafy objects of scene.py) sways:
each element's vertices move along one (mostly horizontal) direction by
`A w(v) sin(2 pi f t + phase + k . v)`, with amplitude A (4-15 cm), frequency f (0.3-1.2 Hz),
phase and a long spatial wave k (a few metres, so an element bends rather than shifts) drawn per
element; w is 0 at a bush's foot and 1 at its top (rooted in the ground) and 1 for a crown
clump. The draws are made for every foliage element, whatever the share, so a larger share adds
elements and keeps the earlier ones' motion; everything follows from the seed.

`SceneCaster` casts rays against the static triangles (one Open3D scene, built once) and, with a
sway, against the swaying ones displaced to the asked time (a second, small scene, rebuilt when
the time changes); hits name the scene's triangle ids either way. Without a sway it is the one
static scene, so the renders are the same bytes as before swaying existed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from forestslam.datasets.synth import scene as sc

AMPLITUDE_M = (0.04, 0.15)       # peak displacement at an element's top
FREQUENCY_HZ = (0.3, 1.2)
WAVELENGTH_M = (2.0, 6.0)        # of the phase across an element (it bends, the parts do not move alike)
FOLIAGE = (sc.BUSH, sc.CROWN)


@dataclass
class FoliageSway:
    """The swaying triangles of a scene and the motion of their vertices."""

    tri: np.ndarray          # (T,) scene triangle ids that sway
    faces: np.ndarray        # (T,3) their faces, indices into `rest`
    rest: np.ndarray         # (M,3) rest positions of their vertices
    direction: np.ndarray    # (M,3) unit displacement direction per vertex (its element's)
    amplitude: np.ndarray    # (M,) peak displacement per vertex (element amplitude x height weight)
    omega: np.ndarray        # (M,) 2 pi f of the vertex's element
    phase: np.ndarray        # (M,) phase at the vertex (element phase + k . rest)
    elements: int            # swaying elements
    foliage: int             # foliage elements in the scene

    @staticmethod
    def build(scene: sc.ForestScene, share: float, rng: np.random.Generator) -> "FoliageSway | None":
        """The sway of a `share` (0..1) of the foliage elements of `scene`; None for share 0."""
        if share <= 0:
            return None
        mat_of_obj = _object_materials(scene)
        leafy = foliage_objects(scene)
        n = len(leafy)
        pick = rng.random(n) < share
        amp = rng.uniform(*AMPLITUDE_M, n)
        freq = rng.uniform(*FREQUENCY_HZ, n)
        phase = rng.uniform(0.0, 2 * np.pi, n)
        az = rng.uniform(0.0, 2 * np.pi, n)
        direction = np.column_stack([np.cos(az), np.sin(az), rng.uniform(-0.25, 0.25, n)])
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        k_dir = rng.normal(size=(n, 3))
        k = k_dir / np.linalg.norm(k_dir, axis=1, keepdims=True) * (2 * np.pi / rng.uniform(*WAVELENGTH_M, n))[:, None]
        element = np.full(len(mat_of_obj), -1, np.int64)
        element[leafy[pick]] = np.flatnonzero(pick)
        tri = np.flatnonzero(element[scene.obj] >= 0)
        verts, faces = np.unique(scene.faces[tri], return_inverse=True)
        faces = faces.reshape(-1, 3)
        rest = scene.vertices[verts]
        e = np.zeros(len(verts), np.int64)
        e[faces.ravel()] = np.repeat(element[scene.obj[tri]], 3)
        weight = _height_weight(rest, e, mat_of_obj[leafy][e] == sc.BUSH)
        return FoliageSway(tri, faces, rest, direction[e], amp[e] * weight, 2 * np.pi * freq[e],
                           phase[e] + np.einsum("ij,ij->i", k[e], rest), int(pick.sum()), n)

    def vertices(self, t: float | None) -> np.ndarray:
        """(M,3) vertex positions at time `t` (seconds); the rest positions for None."""
        if t is None:
            return self.rest
        s = self.amplitude * np.sin(self.omega * float(t) + self.phase)
        return self.rest + s[:, None] * self.direction

    def displacement(self, t: float) -> np.ndarray:
        """(M,) displacement magnitude of every swaying vertex at time `t` (signed along its direction)."""
        return self.amplitude * np.sin(self.omega * float(t) + self.phase)


def _object_materials(scene: sc.ForestScene) -> np.ndarray:
    """(O,) material of every object of `scene` (-1 for an id without triangles)."""
    mat_of_obj = np.full(int(scene.obj.max()) + 1, -1, np.int64)
    mat_of_obj[scene.obj] = scene.material
    return mat_of_obj


def foliage_objects(scene: sc.ForestScene) -> np.ndarray:
    """Object ids of the foliage elements of `scene` (bushes and crown clumps), ascending."""
    return np.flatnonzero(np.isin(_object_materials(scene), FOLIAGE))


def _height_weight(rest: np.ndarray, element: np.ndarray, rooted: np.ndarray) -> np.ndarray:
    """(M,) 0 at the lowest vertex of a rooted element (a bush) rising to 1 at its highest; 1 for
    the vertices of elements that are not rooted (crown clumps)."""
    z = rest[:, 2]
    lo = np.full(element.max() + 1, np.inf)
    hi = np.full(element.max() + 1, -np.inf)
    np.minimum.at(lo, element, z)
    np.maximum.at(hi, element, z)
    w = (z - lo[element]) / np.maximum(hi[element] - lo[element], 1e-9)
    return np.where(rooted, np.clip(w, 0.0, 1.0), 1.0)


class SceneCaster:
    """Rays against the scene at a time (see module doc). `cast_rays` and `test_occlusions` take
    (N,6) float32 rays (origin, direction) and a time in seconds (None: the rest pose)."""

    def __init__(self, scene: sc.ForestScene, sway: FoliageSway | None, nthreads: int = 0) -> None:
        import open3d as o3d

        self.sway = sway
        self._nthreads = nthreads
        if sway is None:
            self.static = scene.raycasting_scene(nthreads)
            self._static_ids = None
        else:
            keep = np.ones(len(scene.faces), bool)
            keep[sway.tri] = False
            self._static_ids = np.flatnonzero(keep)
            self.static = o3d.t.geometry.RaycastingScene(nthreads=nthreads)
            self.static.add_triangles(o3d.core.Tensor(scene.vertices.astype(np.float32)),
                                      o3d.core.Tensor(scene.faces[keep].astype(np.uint32)))
        self._t: object = ()             # time of the swaying scene built last (() = none yet)
        self._moving = None

    def moving(self, t: float | None):
        """The Open3D scene of the swaying triangles at time `t` (built when `t` changes)."""
        import open3d as o3d

        if self._t != t:
            self._moving = o3d.t.geometry.RaycastingScene(nthreads=self._nthreads)
            self._moving.add_triangles(o3d.core.Tensor(self.sway.vertices(t).astype(np.float32)),
                                       o3d.core.Tensor(self.sway.faces.astype(np.uint32)))
            self._t = t
        return self._moving

    def cast_rays(self, rays: np.ndarray, t: float | None) -> dict[str, np.ndarray]:
        """t_hit (N,) float32 (inf: nothing), primitive_ids (N,) scene triangle ids, primitive_uvs
        (N,2) and primitive_normals (N,3) of the first hit of each ray."""
        import open3d as o3d

        rays_t = o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays, np.float32))
        res = {k: v.numpy() for k, v in self.static.cast_rays(rays_t).items()}
        if self.sway is None:
            return res
        hit = np.isfinite(res["t_hit"])
        ids = res["primitive_ids"].astype(np.int64)
        ids[hit] = self._static_ids[ids[hit]]
        dyn = {k: v.numpy() for k, v in self.moving(t).cast_rays(rays_t).items()}
        nearer = dyn["t_hit"] < res["t_hit"]
        ids[nearer] = self.sway.tri[dyn["primitive_ids"][nearer].astype(np.int64)]
        out = {"t_hit": np.where(nearer, dyn["t_hit"], res["t_hit"]), "primitive_ids": ids}
        for k in ("primitive_uvs", "primitive_normals"):
            out[k] = np.where(nearer[:, None], dyn[k], res[k])
        return out

    def test_occlusions(self, rays: np.ndarray, t: float | None, moving_only: bool = False) -> np.ndarray:
        """(N,) bool: something lies along the ray (the swaying triangles only, with `moving_only`)."""
        import open3d as o3d

        rays_t = o3d.core.Tensor(np.ascontiguousarray(rays, np.float32))
        if moving_only:
            if self.sway is None:
                return np.zeros(len(rays), bool)
            return self.moving(t).test_occlusions(rays_t).numpy()
        occ = self.static.test_occlusions(rays_t).numpy()
        if self.sway is not None:
            occ = occ | self.moving(t).test_occlusions(rays_t).numpy()
        return occ

    def is_swaying(self, tri: np.ndarray) -> np.ndarray:
        """(N,) bool: the scene triangles `tri` sway."""
        if self.sway is None:
            return np.zeros(len(tri), bool)
        return np.isin(tri, self.sway.tri)
