"""The ground-truth mesh of a synthetic sequence rendered before `synth` wrote one: the world is
rebuilt from NAME.meta.json (frames, trajectory, seed, scale, still time; the scene depends on
nothing else) and its triangles in the scan's region are written as NAME.gt_mesh.ply, after
checking that the sequence's scan lies on them (a scene from another code version would not).

    .venv/bin/python tools/synth_mesh.py data/loop800.meta.json [--out DIR]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("meta", type=Path, help="NAME.meta.json written by forest-slam synth")
    ap.add_argument("--out", type=Path, default=None, help="folder for NAME.gt_mesh.ply (default: beside the meta)")
    a = ap.parse_args()
    import open3d as o3d

    from forestslam.datasets.synth import ForestWorld
    from forestslam.datasets.synth.writer import write_mesh_ply
    from mapping.evaluate import MeshSurface

    meta = json.loads(a.meta.read_text())
    world = ForestWorld(meta["frames"], meta["trajectory"], meta["seed"], meta["scale"], still_s=meta["still_s"])
    g = meta["gt_map"]
    V, F, _ = world.ground_truth_mesh(g["radius_m"], g["max_height_m"])
    scan = a.meta.with_name(meta["files"]["gt_map"])
    pts = np.asarray(o3d.io.read_point_cloud(str(scan)).points)
    d = MeshSurface((V, F)).distances(pts)
    p999 = float(np.percentile(d, 99.9))
    print(f"{scan.name}: {len(pts)} scan points, distance to the rebuilt mesh median {np.median(d):.2e} m, "
          f"p99.9 {p999:.2e} m")
    if p999 > 1e-3:
        raise SystemExit(f"{scan}: the scan does not lie on the rebuilt scene (p99.9 {p999:.3f} m): not written")
    out = (a.out or a.meta.parent) / f"{meta['name']}.gt_mesh.ply"
    write_mesh_ply(out, V, F)
    print(f"wrote {out} ({len(F)} triangles)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
