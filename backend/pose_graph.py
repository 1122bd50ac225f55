"""Global optimisation: the pose graph over all keyframes (relative poses of consecutive keyframes
from the current, locally bundle-adjusted estimates, plus robust loop factors, a prior on the gauge
keyframe), and the optional full bundle adjustment over every keyframe and landmark.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import gtsam
import numpy as np

from backend.graph import L, X, Between, FactorModels, build_ba_problem, run_lm
from backend.schur_ba import ba_arrays, levenberg_marquardt
from backend.tracks import Tracks
from frontend.geometry import inv_T

log = logging.getLogger(__name__)

# The final BA's Schur solver factors a dense system of 6 rows per keyframe, (6K)^3: 0.02 s an
# iteration at 189 keyframes, 0.16 s and 46 MB at 400, 2 s and 288 MB at 1000, where GTSAM's sparse
# elimination grows about linearly (docs/experiments.md); beyond this, "auto" leaves the final BA to
# GTSAM (the same steps either way).
SCHUR_MAX_KEYFRAMES = 400


@dataclass
class Loop:
    """A loop constraint T_i_j between keyframes i and j. `sigmas` (6,) (rotation rad first) get the
    configured robust kernel; a caller-given gtsam `noise` model is used as it is."""

    i: int
    j: int
    T_i_j: np.ndarray
    sigmas: np.ndarray | None = None
    noise: gtsam.noiseModel.Base | None = None

    def factor(self, models: FactorModels, scale: float = 1.0) -> gtsam.BetweenFactorPose3:
        noise = self.noise if self.noise is not None else models.loop_noise(self.sigmas, scale)
        return gtsam.BetweenFactorPose3(X(self.i), X(self.j), gtsam.Pose3(self.T_i_j), noise)


def optimize_pose_graph(poses: dict[int, np.ndarray], edges: list[tuple[int, int]], loops: list[Loop],
                        gauge_kf: int, models: FactorModels) -> dict[int, np.ndarray]:
    """New T_w_c of every keyframe in `poses`. `edges` (a, b) get between factors with the relative
    pose of the current estimates; the loop kernel is annealed over cfg.loop_kernel_annealing."""
    cfg = models.cfg
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, T in poses.items():
        values.insert(X(k), gtsam.Pose3(T))
    graph.add(gtsam.PriorFactorPose3(X(gauge_kf), gtsam.Pose3(poses[gauge_kf]), models.fixed))
    for a, b in edges:
        graph.add(gtsam.BetweenFactorPose3(X(a), X(b), gtsam.Pose3(inv_T(poses[a]) @ poses[b]), models.pose_graph))
    scales = list(cfg.loop_kernel_annealing) if loops else [1.0]
    n_base = graph.size()
    for scale in scales:
        g = gtsam.NonlinearFactorGraph(graph)
        for lp in loops:
            g.add(lp.factor(models, scale))
        values, e0, e1, iters = run_lm(g, values, cfg.global_iterations)
        log.debug("pose graph (loop kernel x%g): error %.4g -> %.4g in %d iterations", scale, e0, e1, iters)
    log.info("pose graph: %d keyframes, %d edges, %d loops", len(poses), n_base - 1, len(loops))
    return {k: values.atPose3(X(k)).matrix() for k in poses}


def full_bundle_adjustment(tracks: Tracks, poses: dict[int, np.ndarray], gauge_kf: int,
                           betweens: list[Between], loops: list[Loop], models: FactorModels,
                           landmarks: list[int]) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """Robust BA over every keyframe and `landmarks` (+ odometry betweens and loop factors).
    Returns (new poses, new landmark positions)."""
    cfg = models.cfg
    variable = [k for k in poses if k != gauge_kf]
    extra = [lp.factor(models) for lp in loops]
    new_poses = dict(poses)
    if cfg.final_ba_solver == "schur" or (cfg.final_ba_solver == "auto" and len(poses) <= SCHUR_MAX_KEYFRAMES):
        arrays, obs = ba_arrays(tracks, poses, models, variable, [gauge_kf], landmarks, betweens, extra)
        T, P, e0, e1, iters = levenberg_marquardt(arrays, models.camera, cfg.huber_k, cfg.final_ba_iterations,
                                                  cfg.final_ba_relative_tol)
        new_poses.update(zip(variable, T))
        new_points = dict(zip(landmarks, P))
    else:
        prob = build_ba_problem(tracks, poses, models, variable, [gauge_kf], landmarks, betweens, extra_factors=extra)
        result, e0, e1, iters = run_lm(prob.graph, prob.values, cfg.final_ba_iterations, cfg.final_ba_relative_tol)
        obs = prob.obs
        new_poses.update((k, result.atPose3(X(k)).matrix()) for k in variable)
        new_points = {lm: result.atPoint3(L(lm)) for lm in landmarks}
    log.info("final BA: %d keyframes, %d landmarks, %d observations: error %.4g -> %.4g (%d iterations)",
             len(poses), len(landmarks), len(obs), e0, e1, iters)
    return new_poses, new_points
