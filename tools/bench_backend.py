"""Benchmark of the back end on a long synthetic run: per-keyframe local-BA time (first vs last 100
keyframes, to see that the cost does not grow with the map) and accuracy, for the LM-on-window
Backend (its Schur-complement solver, and GTSAM's own elimination for comparison) and iSAM2 over
the whole map with the same observations.

    .venv/bin/python tools/bench_backend.py --keyframes 300 [--solvers lm,lm-gtsam,isam2] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import time

THREAD_VARS = ("OMP_NUM_THREADS", "TBB_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _threads_before_numpy() -> None:
    """--threads into the environment before numpy loads its BLAS (it reads them only then)."""
    early = argparse.ArgumentParser(add_help=False)
    early.add_argument("--threads", type=int, default=1)
    n = early.parse_known_args()[0].threads
    for var in THREAD_VARS:
        os.environ.setdefault(var, str(n))


_threads_before_numpy()
import numpy as np  # noqa: E402 - after the thread counts


def _summary(name: str, times_ms: np.ndarray, errors_m: np.ndarray) -> None:
    n = min(100, len(times_ms) // 2)
    print(f"{name:>10}: per-keyframe ms median first {n}: {np.median(times_ms[:n]):7.1f}   "
          f"last {n}: {np.median(times_ms[-n:]):7.1f}   p95 {np.percentile(times_ms, 95):7.1f}   "
          f"max {times_ms.max():7.1f} | position error m: mean {errors_m.mean():.4f} max {errors_m.max():.4f}")


def run_backend(seq, cfg):
    from backend import Backend
    from frontend.geometry import pose_error

    be = Backend(cfg, seq.camera)
    times = np.array([be.add_keyframe(kf).time_ms for kf in seq.keyframes])
    est = be.keyframe_poses()
    err = np.array([pose_error(seq.poses_true[k], est[k])[0] for k in range(len(seq.poses_true))])
    return be, times, err


def run_isam2(seq, cfg, dogleg: bool = True):
    """iSAM2 over the whole map: every keyframe adds its pose, its stereo factors (true association)
    and new landmarks, then one ISAM2.update. No outlier removal (the data has none)."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    from backend.graph import FactorModels
    from frontend.geometry import pose_error, transform_points

    models = FactorModels(cfg, seq.camera)
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.01)
    if dogleg:   # plain iSAM2 (Gauss-Newton) met an indeterminant system in our runs
        params.setOptimizationParams(gtsam.ISAM2DoglegParams())
    isam = gtsam.ISAM2(params)
    have: set[int] = set()
    est: dict[int, np.ndarray] = {}
    times = []
    for k, kf in enumerate(seq.keyframes):
        t0 = time.perf_counter()
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        T = kf.T_w_c if k == 0 else est[k - 1] @ kf.T_prev_c
        v.insert(X(k), gtsam.Pose3(T))
        if k == 0:
            # a moderate gauge prior: the back end's 1e-6 "fixed" prior made iSAM2 report an
            # indeterminant system after ~80 keyframes
            g.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(T), gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
        uv = kf.features.keypoints_uv.astype(float)
        uR = kf.stereo.uv_right[:, 0].astype(float)
        P_w = transform_points(T, kf.stereo.points_c.astype(float))
        for i, lm in enumerate(seq.landmark_ids[k].tolist()):
            g.add(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(uv[i, 0], uR[i], uv[i, 1]), models.stereo,
                                              X(k), L(lm), models.K_stereo))
            if lm not in have:
                v.insert(L(lm), P_w[i])
                have.add(lm)
        isam.update(g, v)
        est[k] = isam.calculateEstimatePose3(X(k)).matrix()
        times.append((time.perf_counter() - t0) * 1e3)
    final = isam.calculateEstimate()
    err = np.array([pose_error(seq.poses_true[k], final.atPose3(X(k)).matrix())[0] for k in range(len(seq.keyframes))])
    return np.array(times), err


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keyframes", type=int, default=300)
    ap.add_argument("--new-per-kf", type=int, default=25, help="fresh landmarks per keyframe")
    ap.add_argument("--noise", type=float, default=0.5, help="pixel noise (sigma)")
    ap.add_argument("--window", type=int, default=10)
    ap.add_argument("--solvers", default="lm", help="comma list of lm (Backend, LM on the window), lm-gtsam "
                    "(the same with GTSAM's LM solving each step), "
                    "isam2 (iSAM2 over the whole map, Dogleg), isam2-gn (iSAM2, Gauss-Newton)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from backend.config import BackendConfig
    from forestslam.testing.backend_scenes import long_sequence
    from frontend.geometry import pose_error

    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    seq = long_sequence(args.keyframes, rng, new_per_kf=args.new_per_kf, pixel_noise=args.noise)
    n_obs = sum(len(ids) for ids in seq.landmark_ids)
    print(f"synthetic run: {args.keyframes} keyframes, {len(seq.points_w)} landmarks, {n_obs} observations "
          f"({n_obs / args.keyframes:.0f} per keyframe), pixel noise {args.noise}; made in "
          f"{time.perf_counter() - t0:.1f} s")
    odo = np.array([pose_error(T, kf.T_w_c)[0] for T, kf in zip(seq.poses_true, seq.keyframes)])
    print(f"  odometry: position error m: mean {odo.mean():.4f} max {odo.max():.4f}")
    cfg = BackendConfig(window_size=args.window, pixel_sigma=max(args.noise, 0.1))
    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    for name in ("lm", "lm-gtsam"):
        if name not in solvers:
            continue
        be, times, err = run_backend(seq, cfg.model_copy(update={"local_ba_solver": "schur" if name == "lm" else "gtsam"}))
        _summary("LM window" if name == "lm" else "LM GTSAM", times, err)
        m = be.metrics()
        print(f"            landmarks {m['landmarks']}, observations {m['observations']}, removed outliers "
              f"{m['removed_outliers']}, culled {m['culled_landmarks']}, odometry betweens "
              f"{m['odometry_between_factors']}")
        t0 = time.perf_counter()
        be.optimize_global()
        print(f"            global pose graph {1e3 * (time.perf_counter() - t0):.1f} ms")
    for name in ("isam2", "isam2-gn"):
        if name in solvers:
            try:
                t_i, err_i = run_isam2(seq, cfg, dogleg=name == "isam2")
                _summary(name, t_i, err_i)
            except RuntimeError as e:
                print(f"{name:>10}: failed: {str(e).strip().splitlines()[0]} {str(e).strip().splitlines()[1]}")


if __name__ == "__main__":
    main()
