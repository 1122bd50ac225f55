"""Map accuracy measures the map, not the scan's sampling: exact cases for point-to-mesh and
point-to-plane against a ground truth sampled at 10 cm, beside the point-to-point figure they replace."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from mapping.evaluate import MeshSurface, evaluate_map, point_to_plane_distances, scan_normals, scan_spacing

SPACING = 0.10


def _plane_mesh(size: float = 4.0):
    """The plane z = 0 over [0, size]^2 as two triangles."""
    V = np.array([[0, 0, 0], [size, 0, 0], [size, size, 0], [0, size, 0]], float)
    return V, np.array([[0, 1, 2], [0, 2, 3]])


def _grid_scan(size: float = 4.0, spacing: float = SPACING) -> np.ndarray:
    g = np.arange(0.0, size + 1e-9, spacing)
    x, y = np.meshgrid(g, g)
    return np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]


def _map_on_plane(n: int = 20000, offset: float = 0.0, seed: int = 0) -> np.ndarray:
    """A zero-noise map sampled densely on the plane's interior, `offset` m along its normal."""
    xy = np.random.default_rng(seed).uniform(0.5, 3.5, (n, 2))
    return np.c_[xy, np.full(n, offset)]


def _cylinder_mesh(radius: float = 0.3, height: float = 2.0, seg: int = 256, rings: int = 20):
    """A finely tessellated open cylinder about the z axis (a trunk)."""
    a = np.linspace(0, 2 * np.pi, seg, endpoint=False)
    z = np.linspace(0, height, rings + 1)
    V = np.array([[radius * np.cos(t), radius * np.sin(t), h] for h in z for t in a])
    F = []
    for r in range(rings):
        for s in range(seg):
            i, j = r * seg + s, r * seg + (s + 1) % seg
            F += [[i, j, j + seg], [i, j + seg, i + seg]]
    return V, np.array(F)


def _sample_cylinder(n: int, radius: float, offset: float, rng, z=(0.0, 2.0)) -> np.ndarray:
    t = rng.uniform(0, 2 * np.pi, n)
    r = radius + offset
    return np.c_[r * np.cos(t), r * np.sin(t), rng.uniform(*z, n)]


def test_a_perfect_map_scores_below_a_millimetre_where_point_to_point_scores_centimetres():
    gt, mesh = _grid_scan(), _plane_mesh()
    on = _map_on_plane()
    m_plane = evaluate_map(on, gt)
    m_mesh = evaluate_map(on, gt, gt_mesh=mesh)
    assert m_plane.accuracy_method == "point_to_plane" and m_mesh.accuracy_method == "point_to_mesh"
    for m in (m_plane, m_mesh):
        assert m.accuracy_mean < 0.001 and m.accuracy_median < 0.001 and m.accuracy_p90 < 0.001
        assert m.precision["5"] == 1.0
        # the published tables' figure counts the 10 cm sampling as error: ~3.8 cm for a random point
        pp = m.accuracy_by_method["point_to_point"]
        assert 0.02 < pp["median"] < 0.06 and pp["mean"] > 0.02
        assert m.fscore_point_to_point["5"] < m.fscore["5"]
    assert set(m_mesh.accuracy_by_method) == {"point_to_point", "point_to_plane", "point_to_mesh"}
    assert set(m_plane.accuracy_by_method) == {"point_to_point", "point_to_plane"}


@pytest.mark.parametrize("offset", [0.05, -0.05])
def test_a_map_offset_along_the_normal_scores_the_offset(offset):
    gt, mesh = _grid_scan(), _plane_mesh()
    off = _map_on_plane(offset=offset)
    for m in (evaluate_map(off, gt), evaluate_map(off, gt, gt_mesh=mesh)):
        assert m.accuracy_mean == pytest.approx(0.05, abs=0.001)
        assert m.accuracy_median == pytest.approx(0.05, abs=0.001)
        assert m.accuracy_p90 == pytest.approx(0.05, abs=0.001)
    # point-to-point adds the sampling: sqrt(0.05^2 + lateral^2)
    assert evaluate_map(off, gt).accuracy_by_method["point_to_point"]["median"] > 0.055


def test_a_curved_surface_point_to_mesh_is_exact_and_point_to_plane_close():
    rng = np.random.default_rng(1)
    R = 0.3
    mesh = _cylinder_mesh(R)
    area = 2 * np.pi * R * 2.0
    gt = _sample_cylinder(int(area / SPACING ** 2), R, 0.0, rng)      # a random scan, 10 cm spacing
    tess = R * (1 - np.cos(np.pi / 256))                                # the tessellation's chord sag, 14 um
    on = _sample_cylinder(20000, R, 0.0, rng, z=(0.2, 1.8))
    out = _sample_cylinder(20000, R, 0.05, rng, z=(0.2, 1.8))          # 5 cm outside, along the normal
    m_on, m_out = evaluate_map(on, gt, gt_mesh=mesh), evaluate_map(out, gt, gt_mesh=mesh)
    assert m_on.accuracy_median < 0.001 and m_on.accuracy_p90 < 0.001
    assert m_out.accuracy_median == pytest.approx(0.05, abs=0.001) and m_out.accuracy_p90 == pytest.approx(0.05, abs=0.001 + tess)
    # point-to-plane (normals estimated from the scan) on a 30 cm trunk: the nearest sample's tangent
    # plane falls away by t^2 / 2R (t ~ 4.7 cm median at 10 cm spacing): millimetres, not centimetres
    p_on = evaluate_map(on, gt).accuracy_by_method["point_to_plane"]
    p_out = evaluate_map(out, gt).accuracy_by_method["point_to_plane"]
    assert p_on["median"] < 0.005 and p_out["median"] == pytest.approx(0.05, abs=0.005)
    assert m_on.accuracy_by_method["point_to_point"]["median"] > 0.02


def test_point_to_plane_grows_beside_the_scan_and_across_gaps():
    gt = _grid_scan()
    n = scan_normals(gt, SPACING)
    beside = np.array([[5.0, 2.0, 0.0], [2.0, -1.0, 0.0]])             # 1 m past the scan's border, in its plane
    d = point_to_plane_distances(beside, gt, n, SPACING)
    assert np.all(d > 0.8) and np.all(d <= 1.0 + 1e-9)


def test_the_scan_spacing_is_stated_and_small_thresholds_are_warned(caplog):
    gt = _grid_scan()
    assert scan_spacing(gt) == pytest.approx(SPACING, rel=0.15)
    rng = np.random.default_rng(0)
    random_scan = np.c_[rng.uniform(0, 4, (1600, 2)), np.zeros(1600)]   # one point per 10 x 10 cm, at random
    assert scan_spacing(random_scan) == pytest.approx(SPACING, rel=0.15)
    with caplog.at_level("WARNING", logger="mapping.evaluate"):
        m = evaluate_map(_map_on_plane(2000), gt, thresholds=(0.05, 0.10, 0.20, 0.30))
    assert m.gt_spacing_m == pytest.approx(SPACING, rel=0.15)
    warned = " ".join(m.warnings)
    assert len(m.warnings) == 3 and "5 cm" in warned and "10 cm" in warned and "20 cm" in warned
    assert "30 cm" not in warned and "30 cm" not in caplog.text and "20 cm" in caplog.text
    assert "ground-truth spacing" in m.table() and "warning" in m.table()
    assert evaluate_map(_map_on_plane(2000), _grid_scan(spacing=0.02)).warnings == []


def test_accuracy_counts_the_map_within_range_of_the_cameras():
    gt, mesh = _grid_scan(), _plane_mesh()
    on = _map_on_plane(4000)
    far = np.array([[0.0, 0.0, 3.0]] * 1000) + [3.5, 3.5, 0.0]         # 3 m above the far corner
    cams = np.array([[0.5, 0.5, 0.5]])
    m = evaluate_map(np.concatenate([on, far]), gt, gt_mesh=mesh, observed_positions=cams, max_range=3.5)
    within = np.linalg.norm(on - cams, axis=1) <= 3.5
    assert m.n_map == 5000 and m.n_map_evaluated == within.sum() and m.accuracy_p90 < 0.001
    m_all = evaluate_map(np.concatenate([on, far]), gt, gt_mesh=mesh)
    assert m_all.n_map_evaluated == 5000 and m_all.accuracy_p90 > 2.9


def test_mesh_far_from_the_origin_keeps_sub_millimetre_distances():
    V, F = _plane_mesh()
    shift = np.array([412345.0, 5312345.0, 310.0])                      # UTM-like coordinates
    surf = MeshSurface((V + shift, F))
    d = surf.distances(_map_on_plane(1000, offset=0.0012) + shift)
    np.testing.assert_allclose(d, 0.0012, atol=5e-5)


def _write(path, pts, normals=None):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(normals)
    assert o3d.io.write_point_cloud(str(path), pcd)


def test_map_eval_finds_the_mesh_beside_the_scan(tmp_path, capsys):
    from forestslam.cli import main
    from forestslam.datasets.synth.writer import write_mesh_ply

    _write(tmp_path / "seq.gt_map.ply", _grid_scan())
    _write(tmp_path / "map.ply", _map_on_plane(3000, offset=0.05))
    base = ["map-eval", "--map", str(tmp_path / "map.ply"), "--gt", str(tmp_path / "seq.gt_map.ply")]
    assert main(base + ["--out", str(tmp_path / "plane")]) == 0
    write_mesh_ply(tmp_path / "seq.gt_mesh.ply", *_plane_mesh())
    assert main(base + ["--out", str(tmp_path / "mesh")]) == 0
    assert main(base + ["--no-mesh", "--out", str(tmp_path / "nomesh")]) == 0
    out = capsys.readouterr().out
    assert "point-to-mesh" in out and "ground-truth spacing" in out
    plane, mesh, nomesh = (json.loads((tmp_path / d / "map_eval.json").read_text()) for d in ("plane", "mesh", "nomesh"))
    assert plane["accuracy_method"] == nomesh["accuracy_method"] == "point_to_plane" and plane["gt_mesh"] is None
    assert mesh["accuracy_method"] == "point_to_mesh" and mesh["gt_mesh"].endswith("seq.gt_mesh.ply")
    for d in (plane, mesh):
        assert d["accuracy_median"] == pytest.approx(0.05, abs=0.001)
        assert d["gt_spacing_m"] == pytest.approx(SPACING, rel=0.15) and d["warnings"]
    # a mesh that is not a mesh is one line naming the file
    (tmp_path / "bad.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    assert main(base + ["--gt-mesh", str(tmp_path / "bad.ply")]) == 2
    assert "bad.ply" in capsys.readouterr().err
