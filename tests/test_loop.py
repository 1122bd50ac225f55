"""Loop closing: look-alike places (same textures and tree species, other geometry) are rejected by
verification, a true revisit is accepted with the right transform and pulls a drifted chain back
toward the ground truth, the place database ranks a revisit first, consistency gates acceptance.

Data: keyframes rendered from the synthetic forest (`loop` trajectory, 320x200) with ORB features
and SGBM stereo: place A (first lap, s = 4..8 m), its revisit B (second lap, 0.25 m further along
the same path) and 18 other places W of the same world.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from backend.backend import Backend
from backend.config import BackendConfig
from forestslam.datasets.synth import ForestWorld
from frontend.config import FeaturesConfig, StereoConfig
from frontend.features import create_frontend
from frontend.geometry import inv_T, make_T, pose_error
from frontend.stereo import StereoMatcher
from frontend.types import Features, Keyframe, StereoFrame, StereoPoints
from loop.closer import LoopCloser
from loop.config import LoopConfig
from loop.database import KeyframeDatabase, descriptors_as_float, kmeans, vlad
from loop.evaluation import Thresholds, evaluate_loops
from loop.verify import verify_pair

GEOMETRIC_REASONS = {"pnp_failed", "few_inliers", "low_inlier_ratio", "reproj_error", "clustered_inliers",
                     "few_stereo", "stereo_inconsistent", "too_far"}
A_S = [4.0, 5.0, 6.0, 7.0, 8.0]
B_OFFSET = 0.25
W_S = [18.0 + 3.0 * k for k in range(18)]


class Forest:
    """Rendered keyframes of one synthetic forest: ground truth, features, stereo points."""

    def __init__(self) -> None:
        self.world = ForestWorld(900, "loop", seed=0, scale=1 / 3)
        self.calib = self.world.calibration
        self.cam = self.calib.rectified_camera
        self.T_l_rl = self.calib.T_left_rectleft
        self.fe = create_frontend(FeaturesConfig(name="orb+bf", max_keypoints=1000))
        self.stereo = StereoMatcher(StereoConfig(num_disparities=48, block_size=5), self.cam)
        self.P = self.world.path.circuit
        self._cache: dict[int, Keyframe] = {}

    def frame(self, s: float) -> int:
        return int(np.argmin(np.abs(self.world.arc_length - s)))

    def gt(self, i: int) -> np.ndarray:
        return self.world.T_w_cam(i) @ self.T_l_rl

    def keyframe(self, i: int) -> Keyframe:
        """Keyframe (id = frame index, ground-truth pose) of frame i."""
        if i not in self._cache:
            left, right = self.world.render(i)
            fr = self.calib.rectify(StereoFrame(i, float(self.world.stamps[i]), left, right))
            f = self.fe.extract(fr.left)
            st = self.stereo.points_from_disparity(f, self.stereo.compute_disparity(fr.left, fr.right))
            self._cache[i] = Keyframe(i, i, float(self.world.stamps[i]), self.gt(i), f, st)
        return self._cache[i]

    def pose_only(self, i: int) -> Keyframe:
        w, h = self.cam.width, self.cam.height
        f = Features(np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8), np.zeros(0, np.float32), (w, h))
        st = StereoPoints(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, bool))
        return Keyframe(i, i, float(self.world.stamps[i]), self.gt(i), f, st)


@pytest.fixture(scope="module")
def forest() -> Forest:
    F = Forest()
    F.A = [F.frame(s) for s in A_S]
    F.B = [F.frame(F.P + s + B_OFFSET) for s in A_S]
    F.W = [F.frame(s) for s in W_S]
    for i in F.A + F.W + F.B:
        F.keyframe(i)
    return F


def _nearest_A(F: Forest, j: int) -> int:
    return min(F.A, key=lambda i: pose_error(F.gt(i), F.gt(j))[0])


def _verify(F: Forest, i: int, j: int, cfg: LoopConfig | None = None):
    a, b = F.keyframe(i), F.keyframe(j)
    return verify_pair(i, a.features, a.stereo, j, b.features, b.stereo, F.fe, F.cam, cfg or LoopConfig())


# ------------------------------------------------------------------------------ verification
def test_true_revisit_verifies_with_the_ground_truth_transform(forest):
    F = forest
    for j in F.B:
        i = _nearest_A(F, j)
        v = _verify(F, i, j)
        assert v.ok, (i, j, v)
        T_gt = inv_T(F.gt(i)) @ F.gt(j)
        dt, dr = pose_error(T_gt, v.T_i_j)
        assert dt < 0.05 and dr < 0.5, (i, j, dt, dr)
        assert v.n_inliers >= 100 and v.stereo_ratio > 0.9


def test_look_alike_places_are_rejected_by_geometry(forest):
    """Every place W of the same forest (same textures, same tree species) against every query B:
    the matcher finds enough descriptor matches to pass a count test, geometry rejects them all."""
    F = forest
    cfg = LoopConfig()
    reasons = {}
    for j in F.B:
        for i in F.W:
            v = _verify(F, i, j, cfg)
            assert not v.ok, (i, j, v)
            assert v.n_matches >= cfg.min_inliers, (i, j, v.n_matches)   # rejected by geometry, not by count
            assert v.reason in GEOMETRIC_REASONS, v.reason
            reasons[v.reason] = reasons.get(v.reason, 0) + 1
    assert sum(reasons.values()) == len(F.B) * len(F.W)


def test_forced_wrong_candidates_through_the_closer_accept_nothing(forest):
    """With the revisited place absent, every look-alike place W is forced through verification
    for every query B (no score floor, top_k above the database size)."""
    F = forest
    cfg = LoopConfig(top_k=50, min_score=-1.0, min_score_ratio=0.0, group_radius_kf=0, exclude_recent_kf=1,
                     exclude_recent_s=6.0, vocab_min_kf=5)      # B keyframes are 1 s apart: never each other
    lc = LoopCloser(cfg, F.fe, F.cam)
    for i in F.W:
        lc.db.add(F.keyframe(i))
    out = []
    for j in F.B:
        out += lc.process(F.keyframe(j))
    m = lc.metrics()
    assert out == [] and m["accepted"] == 0 and m["verified"] == 0
    pairs = [(c["i"], c["j"]) for c in lc.candidate_log()]
    expected = [(i, j) for j in F.B for i in F.W if (i, j) != (F.W[-1], F.B[0])]   # B0's previous kf is W[-1]
    assert sorted(pairs) == sorted(expected)
    assert m["candidates"] == len(expected) == sum(m["rejected_by_reason"].values())
    assert set(m["rejected_by_reason"]) <= GEOMETRIC_REASONS


def test_stereo_cross_check_rejects_geometry_that_pnp_alone_accepts(forest):
    """The query's own stereo depths shuffled among its keypoints (the same image, other geometry):
    PnP of the candidate's points against the query's pixels still fits, the 3D-3D check does not."""
    F = forest
    cfg = LoopConfig()
    rng = np.random.default_rng(0)
    for j in F.B:
        i = _nearest_A(F, j)
        a, b = F.keyframe(i), F.keyframe(j)
        st = b.stereo
        p = rng.permutation(len(st.valid))
        uv = b.features.keypoints_uv.astype(float)
        d = (uv[:, 0] - st.uv_right[:, 0])[p]
        fake = StereoPoints(np.stack([uv[:, 0] - d, uv[:, 1]], axis=1), st.points_c[p], st.valid[p])
        v = verify_pair(i, a.features, a.stereo, j, b.features, fake, F.fe, F.cam, cfg)
        assert v.reason == "stereo_inconsistent", v
        assert v.n_inliers >= cfg.min_inliers and v.stereo_ratio < 0.5
        off = verify_pair(i, a.features, a.stereo, j, b.features, fake, F.fe, F.cam,
                          cfg.model_copy(update={"stereo_check": False}))
        assert off.ok


def test_twin_textures_on_other_geometry_are_rejected():
    """Textured boards: the same texture set pasted on boards of another arrangement is rejected,
    the same arrangement seen from a nearby viewpoint is accepted."""
    from forestslam.testing.planar_scene import Plane, PlanarScene, noise_texture, small_camera

    def scene(layout_seed: int) -> PlanarScene:
        rt, rl = np.random.default_rng(0), np.random.default_rng(layout_seed)
        ex, ey, ez = np.eye(3)
        texs = [noise_texture(rt) for _ in range(2)] + [noise_texture(rt, 256) for _ in range(24)]
        planes = [Plane(np.array([0.0, 0.0, 30.0]), ex, ey, texs[0], 30 / 240.0),
                  Plane(np.array([0.0, 1.6, 0.0]), ex, ez, texs[1], 0.02)]
        for k in range(24):
            z = rl.uniform(4, 16)
            planes.append(Plane(np.array([rl.uniform(-6, 6), rl.uniform(-1.5, 0.5), z]), ex, ey, texs[2 + k],
                                z / 240.0 * 0.8, half_extent=(rl.uniform(0.2, 0.7), rl.uniform(1.0, 3.0))))
        return PlanarScene(planes)

    cam = small_camera()
    fe = create_frontend(FeaturesConfig(name="orb+bf", max_keypoints=1000))
    sm = StereoMatcher(StereoConfig(num_disparities=64, block_size=5), cam)

    def kf(sc: PlanarScene, T: np.ndarray):
        fr, _ = sc.render_stereo(cam, T)
        f = fe.extract(fr.left)
        return f, sm.points_from_disparity(f, sm.compute_disparity(fr.left, fr.right))

    A, B = scene(1), scene(2)
    T1 = make_T(Rotation.from_euler("y", 6, degrees=True).as_matrix(), [0.4, 0.0, 0.5])
    fa, sa = kf(A, np.eye(4))
    cfg = LoopConfig()
    for sc, T, ok in ((A, T1, True), (B, np.eye(4), False), (B, T1, False)):
        fb, sb = kf(sc, T)
        v = verify_pair(0, fa, sa, 1, fb, sb, fe, cam, cfg)
        assert v.ok == ok, v
        if ok:
            dt, dr = pose_error(T1, v.T_i_j)
            assert dt < 0.03 and dr < 0.3
        else:
            assert v.n_matches >= cfg.min_inliers and v.reason in GEOMETRIC_REASONS


# ------------------------------------------------------------------------------ place database
@pytest.mark.parametrize("method", ["vlad", "bow"])
def test_database_ranks_a_true_revisit_first(forest, method):
    F = forest
    cfg = LoopConfig(place_method=method, bow_words=256, exclude_recent_kf=len(F.B), exclude_recent_s=0.0,
                     vocab_min_kf=10, top_k=3, min_score_ratio=0.0)
    db = KeyframeDatabase(cfg, F.fe.descriptor_kind)
    for i in F.A + F.W:
        db.add(F.keyframe(i))
    for j in F.B:
        db.add(F.keyframe(j))
        cands = db.query(j)
        # the first candidate is a true revisit: a place of the first lap within 1 m (which of the
        # neighbouring places 1 m apart wins depends on the summation order of the library build)
        assert cands and cands[0].match_id in F.A, (j, cands)
        assert pose_error(F.gt(cands[0].match_id), F.gt(j))[0] < 1.0, (j, cands)
        s = db.scores(j, F.A + F.W)
        assert s[:len(F.A)].max() > s[len(F.A):].max()     # the revisit beats every look-alike place


def test_vlad_of_identical_descriptor_sets_is_identical_and_unit_norm():
    rng = np.random.default_rng(0)
    x = descriptors_as_float(rng.integers(0, 256, (300, 32), dtype=np.uint8), "binary")
    assert x.shape == (300, 256) and set(np.unique(x)) <= {0.0, 1.0}
    c = kmeans(descriptors_as_float(rng.integers(0, 256, (500, 32), dtype=np.uint8), "binary"), 8, 10, 0)
    d2 = ((x[:, None, :] - c[None]) ** 2).sum(-1)
    w = d2.argmin(1)
    v1, v2 = vlad(x, c, w), vlad(x[::-1].copy(), c, w[::-1].copy())
    np.testing.assert_allclose(v1, v2, atol=1e-5)    # float32 sums in another order: ~1e-6 apart
    assert abs(np.linalg.norm(v1) - 1.0) < 1e-6


def test_the_vocabulary_is_the_same_at_every_thread_count_and_run():
    """k-means is OpenCV's, seeded: the same descriptors give the same centres with 1, 2 or 4
    OpenCV threads, and again on a second run; another seed gives another vocabulary."""
    import cv2

    rng = np.random.default_rng(3)
    x = np.concatenate([rng.normal(m, 1.0, (700, 64)) for m in rng.normal(0, 4, (12, 64))]).astype(np.float32)
    before = cv2.getNumThreads()
    try:
        runs = []
        for n in (1, 2, 4, 2):
            cv2.setNumThreads(n)
            runs.append(kmeans(x, 32, 12, seed=5))
    finally:
        cv2.setNumThreads(before)
    assert runs[0].shape == (32, 64) and runs[0].dtype == np.float32
    for c in runs[1:]:
        assert np.array_equal(c, runs[0])
    assert not np.array_equal(kmeans(x, 32, 12, seed=6), runs[0])
    # twelve well separated blobs, twelve words: each word is one blob's mean
    c = kmeans(x, 12, 50, seed=5)
    blob_means = x.reshape(12, 700, 64).mean(1)
    d = np.linalg.norm(c[:, None] - blob_means[None], axis=2)
    assert sorted(d.argmin(1)) == list(range(12)) and d.min(1).max() < 0.1


# ------------------------------------------------------------------------------ consistency
def test_a_verified_loop_waits_for_confirmation(forest):
    """Without neighbour verification, the first verified loop stays pending; the next query's
    consistent loop confirms both."""
    F = forest
    cfg = LoopConfig(confirm_neighbors=0, exclude_recent_kf=len(F.B), exclude_recent_s=0.0, vocab_min_kf=5)
    lc = LoopCloser(cfg, F.fe, F.cam)
    for i in F.A + F.W:
        assert lc.process(F.keyframe(i)) == []
    assert lc.process(F.keyframe(F.B[0])) == []
    assert lc.metrics()["pending"] == 1
    out = lc.process(F.keyframe(F.B[1]))
    assert sorted(c.j for c in out) == [F.B[0], F.B[1]]
    assert all(c.i in F.A for c in out)


def test_an_unconfirmed_loop_expires(forest):
    """A single verified loop with nothing to confirm it is never accepted."""
    F = forest
    cfg = LoopConfig(confirm_neighbors=0, pending_max_age_kf=2, exclude_recent_kf=len(F.B),
                     exclude_recent_s=0.0, vocab_min_kf=5)
    lc = LoopCloser(cfg, F.fe, F.cam)
    for i in F.A + F.W:
        lc.process(F.keyframe(i))
    j = F.B[0]
    assert lc.process(F.keyframe(j)) == [] and lc.metrics()["pending"] == 1
    out = []
    for k in range(1, 4):                      # keyframes without features: nothing confirms it
        out += lc.process(F.pose_only(j + k))
    m = lc.metrics()
    assert out == [] and m["accepted"] == 0 and m["pending"] == 0 and m["pending_expired"] == 1
    assert m["rejected_by_reason"].get("unconfirmed") == 1


# ------------------------------------------------------------------------------ closing the loop
def test_revisit_closes_the_loop_of_a_drifted_chain(forest):
    """A chain of keyframes every metre around the loop with odometry drift (yaw bias, scale
    error); the closer accepts the revisit B -> A with the ground-truth transform, and after
    add_loop + optimize_global the poses around the loop are much closer to the ground truth."""
    F = forest
    rendered = set(F.A + F.W + F.B)
    grid = {F.frame(s) for s in np.arange(0.0, F.P + A_S[-1] + B_OFFSET + 0.01, 1.0)}
    chain = sorted(grid | rendered)
    drift = make_T(Rotation.from_euler("y", 0.25, degrees=True).as_matrix(), np.zeros(3))
    lc = LoopCloser(LoopConfig(), F.fe, F.cam)
    be = Backend(BackendConfig(), F.cam)
    T_odo = F.gt(chain[0])
    odo = {}
    accepted = []
    for n, i in enumerate(chain):
        prev, T_prev_c = (chain[n - 1], None) if n else (None, None)
        if n:
            T_gt_rel = inv_T(F.gt(prev)) @ F.gt(i)
            T_prev_c = T_gt_rel @ drift
            T_prev_c[:3, 3] = 1.02 * T_gt_rel[:3, 3]
            T_odo = T_odo @ T_prev_c
        odo[i] = T_odo.copy()
        src = F.keyframe(i) if i in rendered else F.pose_only(i)
        kf = Keyframe(i, i, src.stamp, T_odo.copy(), src.features, src.stereo, prev_kf_id=prev, T_prev_c=T_prev_c)
        po = F.pose_only(i)
        be.add_keyframe(Keyframe(i, i, src.stamp, T_odo.copy(), po.features, po.stereo, prev_kf_id=prev,
                                 T_prev_c=T_prev_c))
        accepted += lc.process(kf, T_odo)
    assert accepted, lc.metrics()
    for c in accepted:
        assert c.i in F.A and c.j in F.B, (c.i, c.j)
        dt, dr = pose_error(inv_T(F.gt(c.i)) @ F.gt(c.j), c.T_i_j)
        assert dt < 0.05 and dr < 0.5, (c.i, c.j, dt, dr)
    ev = evaluate_loops({i: float(F.world.stamps[i]) for i in chain}, {i: F.gt(i) for i in chain},
                        [{"i": c.i, "j": c.j, "T_i_j": c.T_i_j} for c in accepted], Thresholds())
    assert ev["accepted_false"] == 0 and ev["accepted_wrong_transform"] == 0
    assert ev["revisit_events"] == 1 and ev["revisit_events_found"] == 1

    for c in accepted:
        be.add_loop(c.i, c.j, c.T_i_j)
    be.optimize_global()
    opt = be.keyframe_poses()
    err_before = {i: pose_error(F.gt(i), odo[i])[0] for i in chain}
    err_after = {i: pose_error(F.gt(i), opt[i])[0] for i in chain}
    for j in F.B:                                   # around the loop: the drift is mostly removed
        assert err_before[j] > 2.0 and err_after[j] < 0.2 * err_before[j], (j, err_before[j], err_after[j])
    rmse = lambda e: float(np.sqrt(np.mean(np.square(list(e.values())))))  # noqa: E731
    assert rmse(err_after) < 0.5 * rmse(err_before), (rmse(err_before), rmse(err_after))


# ------------------------------------------------------------------------------ evaluation
def test_evaluation_counts_true_and_false_loops_and_revisit_events():
    """100 keyframes 1 m apart on a circle of 60 m, then the first 20 m again: keyframes 60..79
    revisit 0..19 (one event). Loops: two true, one between far places, one with a wrong transform."""
    n_circ, R = 60, 60 / (2 * np.pi)
    ids = list(range(80))
    gt = {}
    for k in ids:
        a = 2 * np.pi * (k % n_circ) / n_circ
        yaw = Rotation.from_euler("y", -a).as_matrix()
        gt[k] = make_T(yaw, [R * np.cos(a), 0.0, R * np.sin(a)])
    stamps = {k: 2.0 * k for k in ids}
    rel = lambda i, j: inv_T(gt[i]) @ gt[j]  # noqa: E731
    wrong = rel(5, 65) @ make_T(np.eye(3), [1.0, 0.0, 0.0])
    accepted = [{"i": 3, "j": 63, "T_i_j": rel(3, 63)}, {"i": 10, "j": 70, "T_i_j": rel(10, 70)},
                {"i": 30, "j": 75, "T_i_j": rel(30, 75)}, {"i": 5, "j": 65, "T_i_j": wrong}]
    rep = evaluate_loops(stamps, gt, accepted, Thresholds(max_dist_m=0.5, exclude_kf=30, exclude_s=20.0))
    assert rep["true_revisit_keyframes"] == 20 and rep["revisit_events"] == 1
    assert rep["accepted_true"] == 3 and rep["accepted_false"] == 1 and rep["accepted_wrong_transform"] == 1
    # true loops have j = 63, 65, 70 -> keyframes 61..72 are within 2 of one
    assert rep["true_revisit_keyframes_found"] == 12 and rep["revisit_events_found"] == 1
    assert rep["constraint_err_m_median"] == pytest.approx(0.0, abs=1e-9)
