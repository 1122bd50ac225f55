"""How far the map reaches, and how well, for range-model settings: keyframe clouds of a synthetic
sequence built by MapFusion from its SGBM disparities at ground-truth poses (every --every-th
frame a keyframe, with --view-every every such frame between them a map view),
so the mapping settings are compared without tracking in the way; each setting's map is scored
point-to-mesh within each --ranges of the keyframes (completeness over the scan points the
keyframes see within that range: ray-cast against the mesh, or with --visibility splat the
occlusion test among the scan's points that a scan without a mesh gets).

    .venv/bin/python tools/map_reach.py --bag data/loop800.bag --every 6 --ranges 8 15 \
        --setting fusion_views=0 --setting fusion_views=8,max_depth_m=20
    .venv/bin/python tools/map_reach.py --bag data/loop150-s7-x1.bag --every 8 --view-every 4 \
        --setting view_interval=null --setting view_interval=4,view_max_depth_std_m=0.15

A setting is comma-separated mapping keys (MappingConfig) on top of the defaults; the sequence
needs NAME.gt_map.ply and NAME.gt_mesh.ply beside the bag (forest-slam synth, tools/synth_mesh.py).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import yaml


def _mesh_disparity(mesh, T_w_c: np.ndarray, camera) -> np.ndarray:
    """The disparity an exact stereo matcher would give: the mesh ray-cast through every pixel."""
    from frontend.geometry import back_project, transform_points

    v, u = np.mgrid[0:camera.height, 0:camera.width]
    rays = back_project(camera.K, np.stack([u.ravel(), v.ravel()], 1), np.ones(u.size))   # z = 1
    t = mesh.first_hit(T_w_c[:3, 3], transform_points(T_w_c, rays))
    z = t / np.linalg.norm(rays, axis=1)
    with np.errstate(divide="ignore"):
        return np.where(np.isfinite(z), camera.fx * camera.baseline / z, np.nan).reshape(u.shape).astype(np.float32)


def _frames(bag: Path, every: int, view_every: int | None, max_frames: int | None, mesh=None):
    """Keyframes (rectified left and right RGB, disparity, ground-truth pose T_w_c of the rectified
    left camera) of every `every`-th frame, map views (rectified left and right RGB, pose, index of
    the keyframe before it) of every `view_every`-th frame in between, and the rectified camera; a
    keyframe's disparity is SGBM's, or the `mesh`'s exact one when given (then without the right
    image: exact disparities are not refined; a map view's is always SGBM's, computed by MapFusion
    as in a run)."""
    import cv2
    from tqdm import tqdm

    from forestslam.config import load_config
    from forestslam.datasets.sequence import open_sequence
    from forestslam.paths import config_path
    from frontend.stereo import StereoMatcher

    cfg = load_config(config_path("synthetic.yaml"))
    if max_frames:
        cfg.dataset.max_frames = max_frames
    seq = open_sequence(bag, cfg.dataset)
    calib, gt = seq.calibration, seq.ground_truth
    camera = calib.rectified_camera
    stereo = StereoMatcher(cfg.stereo, camera)
    poses = dict(zip(np.round(gt.stamps, 6), gt.poses @ calib.T_left_rectleft))
    kfs, views = [], []
    for k, frame in enumerate(tqdm(seq, total=len(seq), desc=bag.stem, unit="frame")):
        is_view = bool(view_every) and k % every and not k % view_every
        if k % every and not is_view:
            continue
        f = calib.rectify(frame)
        T = poses[round(f.stamp, 6)]
        if is_view:
            views.append((f.left, f.right, T, len(kfs) - 1))
            continue
        gl, gr = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (f.left, f.right))
        if mesh is None:
            kfs.append((f.left, f.right, stereo.compute_disparity(gl, gr), T))
        else:
            kfs.append((f.left, None, _mesh_disparity(mesh, T, camera), T))
    return kfs, views, camera, cfg


def _map(kfs, views, camera, cfg, stereo_cfg):
    """The map MapFusion makes of these keyframes and map views at their poses."""
    from types import SimpleNamespace

    from frontend.geometry import inv_T
    from frontend.types import MapView
    from mapping.stage import MapFusion

    if any(right is None for _, right, _, _ in kfs):      # exact disparities: nothing to refine
        cfg = cfg.model_copy(update={"refine_window_px": None})
    mf = MapFusion(cfg, stereo_cfg, camera)
    after: dict[int, list] = {}
    for left, right, T, i in views if cfg.view_interval else []:     # view_interval=null: none
        after.setdefault(i, []).append((left, right, T))
    for i, (img, right, d, T) in enumerate(kfs):
        mf.insert(SimpleNamespace(id=i, T_w_c=T, image_left=img, image_right=right, disparity=d))
        for left, right, Tv in after.get(i, []):
            mf.insert_view(MapView(0, 0.0, i, inv_T(T) @ Tv, Tv, left, right))
    return np.asarray(mf.fuse({i: T for i, (*_, T) in enumerate(kfs)}).points)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bag", type=Path, required=True)
    ap.add_argument("--every", type=int, default=6, help="a keyframe every this many frames")
    ap.add_argument("--view-every", type=int, default=None,
                    help="a map view every this many frames between the keyframes, for the settings "
                         "that set view_interval (mapping.view_interval)")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--ranges", type=float, nargs="+", default=[8.0, 15.0])
    ap.add_argument("--views", type=int, default=30, help="keyframes for the visibility crop")
    ap.add_argument("--setting", action="append", default=[], help="KEY=VALUE[,KEY=VALUE] mapping settings")
    ap.add_argument("--depth", choices=["sgbm", "mesh"], default="sgbm",
                    help="the keyframes' disparities: SGBM's, or exact ones ray-cast from the mesh (what the "
                         "metric gives a perfect stereo matcher)")
    ap.add_argument("--visibility", choices=["raycast", "splat"], default="raycast",
                    help="which scan points the keyframes see: ray-cast against the mesh, or the scan-only test")
    a = ap.parse_args()
    from mapping.evaluate import evaluate_map, raycast_visibility_mask, visibility_mask
    from mapping.fusion import read_gt

    G, N, mesh = read_gt(a.bag.with_suffix(".gt_map.ply"), a.bag.with_suffix(".gt_mesh.ply"))
    kfs, views, camera, full = _frames(a.bag, a.every, a.view_every, a.max_frames, mesh if a.depth == "mesh" else None)
    base = full.mapping
    poses = np.stack([T for *_, T in kfs])
    sub = poses[np.unique(np.linspace(0, len(poses) - 1, min(a.views, len(poses))).round().astype(int))]
    seen = {r: (raycast_visibility_mask(G, sub, camera, r, mesh) if a.visibility == "raycast"
                else visibility_mask(G, sub, camera, r)) for r in a.ranges}
    print(f"| {a.bag.stem} setting | points | " + " | ".join(
        f"{r:g} m: acc med / p90 cm | F@5 / 10 / 20 | R@10" for r in a.ranges) + " | s |")
    print("| --- " * (3 + 3 * len(a.ranges)) + "|")
    for setting in a.setting or [""]:
        upd = {k: yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in setting.split(",") if kv)}
        cfg = base.model_validate({**base.model_dump(), **upd})
        t0 = time.perf_counter()
        P = _map(kfs, views, camera, cfg, full.stereo)
        cells = []
        for r in a.ranges:
            m = evaluate_map(P, G[seen[r]], gt_normals=N[seen[r]], gt_mesh=mesh,
                             observed_positions=poses[:, :3, 3], max_range=r)
            f = m.fscore
            cells.append(f"{m.accuracy_median * 100:.2f} / {m.accuracy_p90 * 100:.1f} | "
                         f"{f['5']:.3f} / {f['10']:.3f} / {f['20']:.3f} | {m.recall['10']:.3f}")
        print(f"| {setting or 'defaults'} | {len(P)} | " + " | ".join(cells) + f" | {time.perf_counter() - t0:.0f} |",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
