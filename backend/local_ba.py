"""Local bundle adjustment (ORB-SLAM3 LocalMapping::LocalBundleAdjustment) with GTSAM.

The window is the last N keyframes and the landmarks they see; every other keyframe that observes
one of those landmarks enters the graph held fixed (tight prior), and so does the gauge keyframe.
After a robust (Huber) Levenberg-Marquardt pass, observations whose non-robust whitened error
exceeds the chi-square threshold (or that fall behind the camera) are removed and, when gross
outliers were among them, LM runs again without them. Landmark culling follows in `cull_landmarks`.
GTSAM's LM is taken step for step by `backend.schur_ba` (the landmarks eliminated first, in numpy;
the same results at less than half the cost).

Dynamic landmarks (a swaying leaf, a moving shadow) are tested as a whole before that: a landmark
seen by three or more keyframes whose summed whitened error over all its observations exceeds the
chi-square quantile of its degrees of freedom (3 per stereo, 2 per monocular observation, less the
3 of the point) disagrees with the window's rigid motion; it is removed with all its observations,
and, like a gross outlier observation, makes LM run again without it (`backend.dynamic_landmarks`).

Why LM on the window and not iSAM2 (tools/bench_backend.py measures both on a synthetic forward
run, ~500 stereo observations per keyframe): on 150 keyframes iSAM2 over the whole map cost the
same per keyframe and was as accurate, but on 300 keyframes it stopped with an indeterminant
system (Gauss-Newton and Dogleg alike) where damped LM on the window carries on. The window's
cost is bounded by construction (it does not grow with the map), outlier removal and fixed
keyframes are plain graph edits, and a pose-graph correction that moves the whole map needs no
re-elimination of an incremental tree.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
from scipy import special

from backend.graph import L, X, Between, FactorModels, build_ba_problem, observation_chi2, reprojection_chi2, run_lm
from backend.schur_ba import ba_arrays, levenberg_marquardt
from backend.tracks import Tracks

log = logging.getLogger(__name__)


@dataclass
class LocalBAStats:
    """What one `Backend.add_keyframe` did (time_ms covers association, local BA and culling)."""

    kf_id: int
    time_ms: float = 0.0
    optimize_ms: float = 0.0            # the LM passes alone
    n_keyframes_window: int = 0         # optimised poses
    n_fixed: int = 0                    # keyframes held fixed
    n_landmarks_window: int = 0
    n_observations: int = 0             # observation factors in the first pass
    n_new_landmarks: int = 0
    n_reobserved: int = 0               # this keyframe's observations of existing landmarks
    n_removed: int = 0                  # outlier observations removed
    n_dynamic: int = 0                  # landmarks removed whole: their observations disagree with the rigid motion
    n_culled: int = 0                   # landmarks dropped
    between_added: int = 0              # odometry between factors added for poorly connected keyframes
    error_before: float = 0.0
    error_after: float = 0.0
    iterations: int = 0                 # LM iterations, all passes
    passes: int = 0                     # LM passes (a second one follows the removal of gross outliers)
    ok: bool = True                     # False when LM failed and the estimates were left as they were
    odometry_chi2: float = float("nan")  # the guard: this keyframe's link after its local BA (Backend.odometry_disagreement)


def usable_landmark(tracks: Tracks, lm: int) -> bool:
    """A landmark enters BA once two keyframes observe it and at least one of them in stereo."""
    return tracks.n_obs(lm) >= 2 and tracks.has_stereo(lm)


def chi2_median(dof: np.ndarray) -> np.ndarray:
    """The chi-square distribution's median for `dof` degrees of freedom: scipy.stats.chi2.median's
    own formula (its `_ppf` at 0.5), without importing scipy.stats (half a second at startup)."""
    return 2 * special.gammaincinv(np.asarray(dof) / 2, 0.5)


def chi2_isf(p: float, dof: np.ndarray) -> np.ndarray:
    """The chi-square value exceeded with probability `p` at `dof` degrees of freedom:
    scipy.stats.chi2.isf's own formula (its `_isf`)."""
    return special.chdtri(dof, p)


def dynamic_landmarks(obs: list[tuple[int, int]], chi2: np.ndarray, stereo: np.ndarray, p_value: float,
                      min_observations: int = 3) -> list[int]:
    """Landmarks whose observations (`obs` rows of (landmark, kf), non-robust `chi2`, `stereo`
    flags) jointly disagree with the poses: summed chi2 above the (1 - p_value) quantile of
    3 per stereo + 2 per monocular observation - 3 degrees of freedom. Where the window's
    residuals are larger than the modelled noise (median chi2 above the chi-square median), the
    chi2 are first divided by that ratio, so noisier images than the sigma assumes do not turn
    static landmarks into dynamic ones; it never divides by less than 1. Observations behind the
    camera (inf) are left to the per-observation test."""
    if not len(obs):
        return []
    lms = np.fromiter((lm for lm, _ in obs), np.int64, len(obs))
    finite = np.isfinite(chi2)
    ratio = chi2[finite] / chi2_median(np.where(stereo[finite], 3, 2))
    if len(ratio):
        chi2 = chi2 / max(1.0, float(np.median(ratio)))
    ids, inv = np.unique(lms, return_inverse=True)
    total = np.bincount(inv, weights=np.where(finite, chi2, 0.0), minlength=len(ids))
    dof = np.bincount(inv, weights=np.where(finite, np.where(stereo, 3.0, 2.0), 0.0), minlength=len(ids)) - 3.0
    count = np.bincount(inv, weights=finite.astype(float), minlength=len(ids))
    test = (count >= min_observations) & (dof > 0)
    bad = np.zeros(len(ids), bool)
    bad[test] = total[test] > chi2_isf(p_value, dof[test])
    return [int(i) for i in ids[bad]]


def move_with_anchor(tracks: Tracks, landmarks, old_poses: dict[int, np.ndarray],
                     new_poses: dict[int, np.ndarray]) -> None:
    """Move landmarks rigidly with their anchor keyframe (those whose anchor is in old_poses)."""
    corr: dict[int, np.ndarray] = {}
    for lm in landmarks:
        a = tracks.anchor(lm)
        if a not in old_poses:
            continue
        C = corr.get(a)
        if C is None:
            C = corr[a] = new_poses[a] @ np.linalg.inv(old_poses[a])
        p = tracks.point_w(lm)
        tracks.set_point_w(lm, C[:3, :3] @ p + C[:3, 3])


def local_bundle_adjustment(tracks: Tracks, poses: dict[int, np.ndarray], window: list[int],
                            gauge_kf: int, betweens: list[Between], models: FactorModels,
                            stats: LocalBAStats) -> None:
    """Optimise the poses of `window` (except the gauge keyframe) and their landmarks in place."""
    cfg = models.cfg
    window_set = set(window)
    touched = {lm for k in window for lm in tracks.landmarks_of_keyframe(k)}
    local_lms = {lm for lm in touched if usable_landmark(tracks, lm)}
    fixed: set[int] = set()
    for lm in local_lms:
        fixed.update(tracks.observations(lm))
    fixed -= window_set
    for b in betweens:                       # keep odometry links to keyframes outside the window
        if (b.a in window_set) != (b.b in window_set):
            fixed.add(b.b if b.a in window_set else b.a)
    variable = set(window_set)
    if gauge_kf in variable:
        variable.discard(gauge_kf)
        fixed.add(gauge_kf)
    if not fixed and variable:               # nothing outside holds the window: fix its oldest keyframe
        oldest = min(variable, key=window.index)
        variable.discard(oldest)
        fixed.add(oldest)
    stats.n_keyframes_window = len(variable)
    stats.n_fixed = len(fixed)
    stats.n_landmarks_window = len(local_lms)
    if not variable:
        return
    variable_l = sorted(variable)
    fixed_l = sorted(fixed)
    old_poses = {k: poses[k].copy() for k in variable_l}
    t0 = time.perf_counter()
    n_removed_total = 0
    lms = sorted(local_lms)
    optimise = _optimise_schur if cfg.local_ba_solver == "schur" else _optimise_gtsam
    for pass_no in range(2):
        try:
            obs, e0, e1, iters, chi2, stereo = optimise(tracks, poses, models, variable_l, fixed_l, lms, betweens)
        except RuntimeError as e:          # e.g. an indeterminant system: keep the estimates
            log.warning("local BA at keyframe %d failed (%s); estimates kept", stats.kf_id, e)
            stats.ok = False
            break
        if pass_no == 0:
            stats.n_observations = len(obs)
            stats.error_before = e0
        stats.passes += 1
        stats.error_after = e1
        stats.iterations += iters
        # outlier observations: by the non-robust chi2 of every observation factor in the graph
        dynamic = set()
        if cfg.dynamic_landmarks and pass_no == 0:
            dynamic = set(dynamic_landmarks(obs, chi2, stereo, cfg.dynamic_p_value))
            for lm in dynamic:
                tracks.remove_landmark(lm)
            stats.n_dynamic += len(dynamic)
        in_dynamic = np.array([lm in dynamic for lm, _ in obs], bool)
        bad = np.where(stereo, chi2 > cfg.chi2_threshold, chi2 > cfg.chi2_threshold_mono) & ~in_dynamic
        for r in np.flatnonzero(bad):
            lm, kf = obs[r]
            tracks.remove_observation(lm, kf)
        n_removed_total += int(bad.sum())
        removed = bad | in_dynamic
        if pass_no == 1 or not np.any(chi2[removed] > (cfg.reoptimize_error_px / cfg.pixel_sigma) ** 2):
            break
        lms = [lm for lm in lms if lm in tracks and usable_landmark(tracks, lm)]
    stats.n_removed = n_removed_total
    stats.optimize_ms = (time.perf_counter() - t0) * 1e3
    # landmarks that were not optimised (seen once so far) move with their anchor keyframe
    move_with_anchor(tracks, [lm for lm in touched - local_lms if lm in tracks and tracks.n_obs(lm) > 0],
                     old_poses, poses)


def _optimise_gtsam(tracks: Tracks, poses: dict[int, np.ndarray], models: FactorModels, variable: list[int],
                    fixed: list[int], lms: list[int], betweens: list[Between]
                    ) -> tuple[list[tuple[int, int]], float, float, int, np.ndarray, np.ndarray]:
    """One LM pass on the GTSAM graph; poses and landmarks are updated in place. Returns the
    (landmark, kf id) of each observation factor, the errors before and after, the iterations, and
    each observation's non-robust chi2 after it and whether it is a stereo one (`observation_chi2`)."""
    cfg = models.cfg
    prob = build_ba_problem(tracks, poses, models, variable, fixed, lms, betweens)
    result, e0, e1, iters = run_lm(prob.graph, prob.values, cfg.local_ba_iterations, cfg.local_ba_relative_tol)
    for k in variable:
        poses[k] = result.atPose3(X(k)).matrix()
    points = {lm: result.atPoint3(L(lm)) for lm in lms}
    for lm, p in points.items():
        tracks.set_point_w(lm, p)
    chi2, stereo = observation_chi2(tracks, poses, points, prob.obs, models.camera, cfg.pixel_sigma,
                                    models.right_sigma)
    return prob.obs, e0, e1, iters, chi2, stereo


def _optimise_schur(tracks: Tracks, poses: dict[int, np.ndarray], models: FactorModels, variable: list[int],
                    fixed: list[int], lms: list[int], betweens: list[Between]
                    ) -> tuple[list[tuple[int, int]], float, float, int, np.ndarray, np.ndarray]:
    """The same pass as `_optimise_gtsam` with the Schur-complement solver (the chi2 from its arrays)."""
    cfg = models.cfg
    arrays, obs = ba_arrays(tracks, poses, models, variable, fixed, lms, betweens)
    T, P, e0, e1, iters = levenberg_marquardt(arrays, models.camera, cfg.huber_k, cfg.local_ba_iterations,
                                              cfg.local_ba_relative_tol)
    for i, k in enumerate(variable):
        poses[k] = T[i]
    for lm, p in zip(lms, P):
        tracks.set_point_w(lm, p)
    T[len(variable):] = arrays.T_w_c[len(variable):]      # the fixed keyframes stay where they were
    chi2 = reprojection_chi2(T[arrays.kf], P[arrays.lm], arrays.meas, arrays.sigma, models.camera)
    return obs, e0, e1, iters, chi2, ~np.isnan(arrays.meas[:, 1])


def cull_landmarks(tracks: Tracks, candidates, newest_kf: int) -> int:
    """Drop landmarks with fewer than two observations, or none in stereo (a monocular-only track
    has no depth of its own). A landmark seen only by the newest keyframe is kept: the next
    keyframe can still re-observe it (association is to the previous keyframe only, so a landmark
    that the next keyframe misses is dropped then). Returns the number dropped."""
    n = 0
    for lm in candidates:
        if lm not in tracks:
            continue
        obs = tracks.observations(lm)
        keep = len(obs) >= 2 or (len(obs) == 1 and newest_kf in obs)
        if keep and tracks.has_stereo(lm):
            continue
        tracks.remove_landmark(lm)
        n += 1
    return n
