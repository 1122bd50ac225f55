"""The back end: turns front-end keyframes into a GTSAM factor graph and keeps it optimal.

`Backend.add_keyframe` does what ORB-SLAM3's LocalMapping does for a new keyframe: associate its
keypoints with existing landmarks (through the front end's matches to the previous keyframe),
create landmarks from its other stereo points, link it with an odometry between factor when it
shares too few landmarks, run local bundle adjustment over the window and cull landmarks.
`add_loop` stores loop constraints and `optimize_global` runs the pose graph over all keyframes
(and the optional final full BA); landmarks move rigidly with their anchor keyframe so later local
BA starts from a consistent map.
"""

from __future__ import annotations

import logging
import math
import time

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from backend.config import BackendConfig
from backend.graph import Between, FactorModels
from backend.local_ba import LocalBAStats, cull_landmarks, local_bundle_adjustment, move_with_anchor, usable_landmark
from backend.pose_graph import Loop, full_bundle_adjustment, optimize_pose_graph
from backend.tracks import Observation, Tracks
from frontend.geometry import inv_T, transform_points
from frontend.pnp import pose_information
from frontend.stats import summary
from frontend.types import Keyframe, StereoCamera

log = logging.getLogger(__name__)

# chi-square, 6 dof, 99.9 %: beyond it BA and the front end disagree on a keyframe's relative motion
GUARD_CHI2 = 22.458


def disagreement_summary(chi2: dict[int, float]) -> dict:
    """metrics.json's view of `Backend.odometry_disagreement`: how many links, how many beyond
    GUARD_CHI2 (and the worst of them), the median."""
    beyond = sorted((k for k, c in chi2.items() if c > GUARD_CHI2), key=lambda k: -chi2[k])
    return {"links": len(chi2), "beyond": len(beyond), "chi2_threshold": GUARD_CHI2,
            "median_chi2": float(np.median(list(chi2.values()))) if chi2 else None,
            "worst_keyframes": beyond[:10]}


class Backend:
    """Keyframe poses X(i), stereo landmarks L(j), local BA, loop factors and global optimisation."""

    def __init__(self, cfg: BackendConfig, camera: StereoCamera) -> None:
        self.cfg = cfg
        self.camera = camera
        self.models = FactorModels(cfg, camera)
        self.tracks = Tracks()
        self._poses: dict[int, np.ndarray] = {}          # optimised T_w_c
        self._odometry: dict[int, np.ndarray] = {}       # front-end T_w_c
        self._order: list[int] = []                       # keyframe ids in insertion order
        self._prev: dict[int, tuple[int, np.ndarray]] = {}  # kf -> (previous kf, front-end T_prev_c)
        self._betweens: dict[int, Between] = {}           # kf -> odometry between factor to its previous kf
        self._loops: list[Loop] = []
        self._gauge_kf: int | None = None
        self.stats: list[LocalBAStats] = []
        self._global_ms: list[float] = []
        self._odo_info: dict[int, np.ndarray] = {}        # kf -> information of its front-end link (pose_information)
        self._last_points: tuple[int, np.ndarray] | None = None   # the last keyframe's stereo points (camera frame)

    # --- keyframes -----------------------------------------------------------------------------
    def add_keyframe(self, kf: Keyframe) -> LocalBAStats:
        """Insert a keyframe, associate its observations, run local BA; returns what it did."""
        t0 = time.perf_counter()
        if kf.id in self._poses:
            raise ValueError(f"keyframe {kf.id} was already added")
        stats = LocalBAStats(kf.id)
        T_fe = np.asarray(kf.T_w_c, dtype=float)
        prev = kf.prev_kf_id if kf.prev_kf_id in self._poses else None
        if prev is not None:
            T_prev_c = np.asarray(kf.T_prev_c, float) if kf.T_prev_c is not None else inv_T(self._odometry[prev]) @ T_fe
        elif self._order:            # no front-end link: relate it to the last keyframe by odometry poses
            prev = self._order[-1]
            T_prev_c = inv_T(self._odometry[prev]) @ T_fe
            log.warning("keyframe %d has no previous keyframe; linked to %d by odometry", kf.id, prev)
        if prev is None:
            init = T_fe.copy()
            self._gauge_kf = kf.id
        else:
            init = self._poses[prev] @ T_prev_c
            self._prev[kf.id] = (prev, T_prev_c)
        self._poses[kf.id] = init
        self._odometry[kf.id] = T_fe.copy()
        self._order.append(kf.id)
        self.models.set_keyframe_blur(kf.id, None if kf.blur is None else kf.blur.horizontal_px)

        stats.n_reobserved, stats.n_new_landmarks = self._associate(kf)
        self._store_odometry_information(kf)
        window = self._order[-self.cfg.window_size:]
        stats.between_added = self._ensure_connected(window)
        if self.cfg.odometry_factors == "all":
            stats.between_added += self._odometry_factors([kf.id])
        candidates = {lm for k in window for lm in self.tracks.landmarks_of_keyframe(k)}
        local_bundle_adjustment(self.tracks, self._poses, window, self._gauge_kf, list(self._betweens.values()),
                                self.models, stats)
        if self.cfg.odometry_factors in ("guard", "blurred"):
            beyond = [k for k in window if self._link_chi2(k) > GUARD_CHI2 and self._guarded(k)]
            if added := self._odometry_factors(beyond):
                stats.between_added += added
                local_bundle_adjustment(self.tracks, self._poses, window, self._gauge_kf,
                                        list(self._betweens.values()), self.models, LocalBAStats(kf.id))
        stats.n_culled = cull_landmarks(self.tracks, candidates, kf.id)
        stats.odometry_chi2 = self._link_chi2(kf.id)
        stats.time_ms = (time.perf_counter() - t0) * 1e3
        self.stats.append(stats)
        log.debug("keyframe %d: %s", kf.id, stats)
        return stats

    def _associate(self, kf: Keyframe) -> tuple[int, int]:
        """Re-observe the previous keyframe's landmarks through `matches_prev`; new landmarks from
        the remaining valid stereo points. Returns (re-observations, new landmarks)."""
        cfg = self.cfg
        uv = np.asarray(kf.features.keypoints_uv, dtype=float).reshape(-1, 2)
        n = len(uv)
        st = kf.stereo
        uv_r = np.asarray(st.uv_right, dtype=float).reshape(-1, 2) if n else np.zeros((0, 2))
        P = np.asarray(st.points_c, dtype=float).reshape(-1, 3) if n else np.zeros((0, 3))
        with np.errstate(invalid="ignore"):
            stereo_ok = (np.asarray(st.valid, bool).reshape(-1) & np.isfinite(uv_r[:, 0]) & np.isfinite(P).all(1)
                         & (P[:, 2] > cfg.min_landmark_depth_m) & (P[:, 2] <= cfg.max_landmark_depth_m))
        finite_uv = np.isfinite(uv).all(1)
        used = np.zeros(n, bool)
        n_reobs = 0
        m = kf.matches_prev
        if m is not None and len(m) and kf.prev_kf_id in self._poses:
            for i0, i1 in zip(np.asarray(m.idx0).tolist(), np.asarray(m.idx1).tolist()):
                lm = self.tracks.landmark_of(kf.prev_kf_id, i0)
                if lm is None or used[i1] or not finite_uv[i1]:
                    continue
                if stereo_ok[i1]:
                    obs = Observation(kf.id, i1, uv[i1, 0], uv_r[i1, 0], uv[i1, 1])
                elif cfg.use_mono_observations:
                    obs = Observation(kf.id, i1, uv[i1, 0], math.nan, uv[i1, 1])
                else:
                    continue
                if self.tracks.add_observation(lm, obs):
                    used[i1] = True
                    n_reobs += 1
        new = np.flatnonzero(stereo_ok & finite_uv & ~used)
        if len(new):
            P_w = transform_points(self._poses[kf.id], P[new])
            for r, i in enumerate(new.tolist()):
                self.tracks.new_landmark(P_w[r], Observation(kf.id, i, uv[i, 0], uv_r[i, 0], uv[i, 1]))
        return n_reobs, len(new)

    def _store_odometry_information(self, kf: Keyframe) -> None:
        """How well the front end's correspondences pin down its link from the previous keyframe
        (frontend.pnp.pose_information on the matches it handed over), kept for the guard."""
        prev, m = self._last_points, kf.matches_prev
        if prev is not None and prev[0] == kf.prev_kf_id and kf.T_prev_c is not None and m is not None and len(m):
            uv = np.asarray(kf.features.keypoints_uv, float).reshape(-1, 2)[np.asarray(m.idx1)]
            info, _ = pose_information(inv_T(np.asarray(kf.T_prev_c, float)), prev[1][np.asarray(m.idx0)], uv,
                                       self.camera.K, self.camera.fx * self.camera.baseline)
            if np.any(info):
                self._odo_info[kf.id] = info
        st = kf.stereo
        P = np.asarray(st.points_c, float).reshape(-1, 3).copy()
        P[~np.asarray(st.valid, bool).reshape(-1)] = np.nan
        self._last_points = (kf.id, P)

    def _guarded(self, k: int) -> bool:
        """May the guard act on keyframe k's link? Always in "guard" mode; in "blurred" mode only
        where k or its previous keyframe read motion blur (their disparities weigh less)."""
        if self.cfg.odometry_factors == "guard":
            return True
        return self.models.is_blurred(k) or (k in self._prev and self.models.is_blurred(self._prev[k][0]))

    def _odometry_factors(self, keyframes: list[int]) -> int:
        """A between factor with the front end's own uncertainty (`_odo_info`, times
        cfg.odometry_information_scale) on the link of each of `keyframes` that has that uncertainty
        and no between factor yet (the guard acting). Returns how many were added."""
        added = 0
        for k in keyframes:
            if k in self._betweens or k not in self._odo_info:
                continue
            prev, T_prev_c = self._prev[k]
            info = self._odo_info[k] * self.cfg.odometry_information_scale
            if not np.linalg.eigvalsh(info)[0] > 1e-9:      # a degenerate link (too few or collinear points)
                continue
            self._betweens[k] = Between(prev, k, T_prev_c, gtsam.noiseModel.Gaussian.Information(info))
            added += 1
        return added

    def odometry_disagreement(self) -> dict[int, float]:
        """The guard: kf -> squared Mahalanobis distance between the optimised relative motion from
        its previous keyframe and the front end's, in the front end's own uncertainty (6 dof)."""
        return {k: self._link_chi2(k) for k in self._odo_info}

    def _link_chi2(self, k: int) -> float:
        if k not in self._odo_info:
            return math.nan
        prev, T_prev_c = self._prev[k]
        D = inv_T(self._poses[k]) @ self._poses[prev] @ T_prev_c     # T_c_prev(BA) @ T_c_prev(front end)^-1
        xi = np.concatenate([Rotation.from_matrix(D[:3, :3]).as_rotvec(), D[:3, 3]])
        return float(xi @ self._odo_info[k] @ xi)

    def _ensure_connected(self, window: list[int]) -> int:
        """Add an odometry between factor for each window keyframe that shares fewer than
        cfg.min_observations_between landmarks with other keyframes. Returns how many were added."""
        added = 0
        for k in window:
            if k == self._gauge_kf or k in self._betweens or k not in self._prev:
                continue
            shared = sum(1 for lm in self.tracks.landmarks_of_keyframe(k) if usable_landmark(self.tracks, lm))
            if shared < self.cfg.min_observations_between:
                prev, T_prev_c = self._prev[k]
                self._betweens[k] = Between(prev, k, T_prev_c, self.models.odometry)
                added += 1
                log.debug("keyframe %d shares %d landmarks: odometry between factor to %d", k, shared, prev)
        return added

    # --- loops and global optimisation -------------------------------------------------------
    def add_loop(self, i: int, j: int, T_i_j: np.ndarray, noise=None) -> None:
        """Add a loop constraint: T_i_j maps points of keyframe j into keyframe i. `noise`: None (the
        configured sigmas), (6,) sigmas (rx ry rz in rad, tx ty tz in m) that get the configured
        robust kernel, or a gtsam noise model used as it is. Takes effect in `optimize_global`."""
        for k in (i, j):
            if k not in self._poses:
                raise KeyError(f"loop {i}-{j}: keyframe {k} is not in the back end")
        if i == j:
            raise ValueError(f"loop {i}-{j} connects a keyframe with itself")
        T = np.asarray(T_i_j, dtype=float)
        if isinstance(noise, gtsam.noiseModel.Base):
            self._loops.append(Loop(i, j, T, noise=noise))
        else:
            sig = self.models.loop_sigmas if noise is None else np.asarray(noise, float).reshape(6)
            self._loops.append(Loop(i, j, T, sigmas=sig))

    def optimize_global(self, full_ba: bool | None = None) -> None:
        """LM over the pose graph of all keyframes and loops, landmarks moving with their anchor
        keyframe; then a full BA when `full_ba` (default cfg.final_ba). The pipeline asks for
        the full BA only at the end of the run, not after every loop closure."""
        if len(self._poses) < 2:
            return
        t0 = time.perf_counter()
        edges = [(prev, k) for k, (prev, _) in self._prev.items()]
        old = {k: T.copy() for k, T in self._poses.items()}
        new = optimize_pose_graph(self._poses, edges, self._loops, self._gauge_kf, self.models)
        self._poses.update(new)
        move_with_anchor(self.tracks, self.tracks.ids(), old, self._poses)
        if self.cfg.final_ba if full_ba is None else full_ba:
            lms = [lm for lm in self.tracks.ids() if usable_landmark(self.tracks, lm)]
            old = {k: T.copy() for k, T in self._poses.items()}
            new_poses, new_points = full_bundle_adjustment(self.tracks, self._poses, self._gauge_kf,
                                                           list(self._betweens.values()), self._loops,
                                                           self.models, lms)
            self._poses.update(new_poses)
            for lm, p in new_points.items():
                self.tracks.set_point_w(lm, p)
            move_with_anchor(self.tracks, [lm for lm in self.tracks.ids() if lm not in new_points], old, self._poses)
        self._global_ms.append((time.perf_counter() - t0) * 1e3)

    # --- results -------------------------------------------------------------------------------
    def keyframe_poses(self) -> dict[int, np.ndarray]:
        """kf id -> optimised T_w_c (4x4, copies)."""
        return {k: T.copy() for k, T in self._poses.items()}

    def keyframe_pose(self, kf_id: int) -> np.ndarray:
        """Optimised T_w_c of one keyframe (a copy; cheaper than keyframe_poses() per keyframe)."""
        return self._poses[kf_id].copy()

    def odometry_poses(self) -> dict[int, np.ndarray]:
        """kf id -> the front-end T_w_c it arrived with."""
        return {k: T.copy() for k, T in self._odometry.items()}

    def frame_pose(self, ref_kf_id: int, T_kf_c: np.ndarray) -> np.ndarray:
        """Optimised pose of a non-keyframe tracked against keyframe `ref_kf_id` with relative pose T_kf_c."""
        return self._poses[ref_kf_id] @ np.asarray(T_kf_c, float)

    def landmarks(self) -> tuple[np.ndarray, np.ndarray]:
        """(ids (M,), points_w (M,3)) of all current landmarks."""
        return self.tracks.as_arrays()

    def metrics(self) -> dict:
        return {
            "keyframes": len(self._poses),
            "landmarks": len(self.tracks),
            "observations": self.tracks.n_observations,
            "removed_outliers": int(sum(s.n_removed for s in self.stats)),
            "culled_landmarks": int(sum(s.n_culled for s in self.stats)),
            "dynamic_landmarks": int(sum(s.n_dynamic for s in self.stats)),
            "odometry_between_factors": len(self._betweens),
            "local_ba_failures": int(sum(not s.ok for s in self.stats)),
            "blurred_keyframes": self.models.n_blurred_keyframes,
            "ba_vs_odometry": disagreement_summary(self.odometry_disagreement()),
            "local_ba_ms": summary([s.time_ms for s in self.stats]),
            "global_opt_ms": float(sum(self._global_ms)),
            "global_optimisations": len(self._global_ms),
            "loops": len(self._loops),
            "final_ba": bool(self.cfg.final_ba),
        }
