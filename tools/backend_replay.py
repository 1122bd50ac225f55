"""Replay a record of the front end's output (`forest-slam run --record FILE`) through the back end
alone in about a minute per setting: per-keyframe local-BA cost (first/last 100 keyframes,
quarters, LM iterations and passes) and the odometry-only and BA-only trajectories against the
ground truth (median RPE, ATE, and the signed chord error of all pairs one RPE segment apart). On
a synthetic bag, --truth adds each back-end observation's error against the ray-cast surface
point under its landmark's first observation, by track age and by depth.

    .venv/bin/forest-slam run --bag loop800.bag --config configs/synthetic.yaml --out runs/loop800 \
        --record loop800.record.npz
    .venv/bin/python tools/backend_replay.py loop800.record.npz [--config C] [--set backend.KEY=VALUE] [--truth]

The replay uses this code's back-end defaults (or those of --config, with --set on top), so a
record outlives changes to the back end; with the recording run's back-end settings it gives that
run's BA-only trajectory (`forest-slam run --loop off`). `forest-slam replay` runs all the later
stages (loops, map, every output) from the same record.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _chord_errors(traj, gt, segment_m: float) -> np.ndarray:
    """Signed chord-length error (%) of every pair of poses one segment apart along the GT path."""
    from evo.core import sync

    g, e = sync.associate_trajectories(gt.to_evo(), traj.to_evo(), max_diff=0.01)
    G, E = g.positions_xyz, e.positions_xyz
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(G, axis=0), axis=1))])
    j = np.searchsorted(dist, dist + segment_m)
    i = np.flatnonzero(j < len(G))
    j = j[i]
    cg = np.linalg.norm(G[j] - G[i], axis=1)
    return 100.0 * (np.linalg.norm(E[j] - E[i], axis=1) - cg) / cg


def replay(a: argparse.Namespace) -> None:
    from backend import Backend
    from forestslam.config import config_from_dict, load_config
    from forestslam.evaluation.trajectory import evaluate, segment_length
    from forestslam.pipeline import RunState, anchored_trajectory
    from forestslam.datasets.trajectory import Trajectory
    from forestslam.record import Record, RecordError
    from frontend.geometry import inv_T
    from frontend.types import StereoCamera

    try:
        rec = Record(a.record)
    except RecordError as e:
        raise SystemExit(f"error: {e}") from None
    for kv in a.set:
        if not kv.startswith("backend."):
            raise SystemExit(f"--set {kv!r}: only backend.KEY=VALUE settings can be replayed")
    cfg = load_config(a.config, a.set).backend    # this code's back-end defaults, not the recording's
    gt = rec.ground_truth
    if gt is None:
        raise SystemExit(f"{a.record}: the recorded sequence has no ground truth to evaluate against")
    h = rec.header
    camera = StereoCamera(**h.camera)
    be = Backend(cfg, camera)
    state = RunState(frames=rec.frames)
    frame_of = {}
    t_local = 0.0
    for kf in rec.keyframes():
        state.kf_odometry[kf.id] = kf.T_w_c.copy()
        frame_of[kf.id] = kf.frame_index
        t0 = time.perf_counter()
        be.add_keyframe(kf)
        t_local += time.perf_counter() - t0
    t0 = time.perf_counter()
    be.optimize_global()
    t_global = time.perf_counter() - t0

    st = be.stats
    ms = np.array([s.time_ms for s in st])
    n = min(100, max(1, len(st) // 2))
    print(f"{len(st)} keyframes, back end: defaults{' + ' + ' '.join(a.set) if a.set else ''}")
    print(f"local BA ms per keyframe: median first {n} {np.median(ms[:n]):.0f}, last {n} {np.median(ms[-n:]):.0f}; "
          f"all keyframes {t_local:.1f} s, global optimisation {t_global:.1f} s")
    print("  quarter   median ms  LM ms  iterations  passes  observations  removed")
    for q, idx in enumerate(np.array_split(np.arange(len(st)), 4)):
        sub = [st[i] for i in idx]
        med = lambda f: float(np.median([f(s) for s in sub]))  # noqa: E731
        print(f"  {q + 1:7d} {med(lambda s: s.time_ms):11.0f} {med(lambda s: s.optimize_ms):6.0f} "
              f"{med(lambda s: s.iterations):11.0f} {np.mean([s.passes for s in sub]):7.2f} "
              f"{med(lambda s: s.n_observations):13.0f} {med(lambda s: s.n_removed):8.0f}")

    T_rect_left = inv_T(np.asarray(h.T_left_rect))
    segment_m = segment_length(gt.path_length(), config_from_dict(h.config, str(a.record)).eval)
    trajs = {"odometry": (np.array([f.stamp for f in state.frames]), np.stack([f.T_w_c for f in state.frames])),
             "ba": anchored_trajectory(state, be.keyframe_poses())}
    for name, (stamps, P) in trajs.items():
        tr = Trajectory(stamps, P, "left_camera").transformed(T_right=T_rect_left, frame="left_camera")
        m = evaluate(tr, gt, segment_m=segment_m, name=name)
        c = _chord_errors(tr, gt, segment_m)
        rpe = "n/a" if m.rpe_median_pct is None else f"{m.rpe_median_pct:.4f} % ({m.rpe_n_segments} segments)"
        ate = "n/a" if m.ate_rmse_m is None else f"{m.ate_rmse_m:.4f} m"
        chords = (f"chords {len(c)}: signed mean {c.mean():+.4f} %, std {c.std():.4f} %, median |e| "
                  f"{np.median(np.abs(c)):.4f} %" if len(c) else "no chord of one segment")
        print(f"  {name:9s} median RPE {rpe}, {segment_m:g} m segments; ATE {ate} | {chords}")
        if a.segments and m.detail is not None and len(m.detail.rpe_pairs):
            dt = m.detail
            err = ", ".join(f"{e:.3f}" for e in dt.rpe_errors_pct)
            print(f"            leaderboard segments (ends at GT path m {', '.join(f'{x:.0f}' for x in dt.rpe_distances_m)})"
                  f": |error| % {err}")
    if a.truth:
        _truth_report(h, camera, frame_of, be)


def _truth_report(h, cam, frame_of: dict[int, int], be) -> None:
    import json
    from pathlib import Path

    from forestslam.datasets.synth.world import ForestWorld, default_calibration

    meta_path = Path(h.sequence_path).with_suffix(".meta.json")
    if not meta_path.is_file():
        raise SystemExit(f"--truth needs a synthetic bag ({h.sequence_path} has no .meta.json beside it)")
    meta = json.loads(meta_path.read_text())
    calib = default_calibration(meta["scale"])
    world = ForestWorld(meta["frames"], meta["trajectory"], seed=meta["seed"], scale=meta["scale"],
                        calibration=calib, still_s=meta.get("still_s", 1.0), sway=meta.get("sway", 0.0))
    T_lr = calib.T_left_rectleft
    tracks = be.tracks
    by_anchor: dict[int, list[int]] = {}
    for lm in tracks.ids():
        by_anchor.setdefault(tracks.anchor(lm), []).append(lm)
    rows = []    # age, du, dv, disparity error, true depth, flow u, flow v
    for a_kf, lms in by_anchor.items():
        first = [tracks.observations(lm)[a_kf] for lm in lms]
        rays = np.array([[(o.uL - cam.cx) / cam.fx, (o.v - cam.cy) / cam.fy, 1.0] for o in first])
        z = world.ray_depth(world.T_w_cam(frame_of[a_kf], "left"), rays @ T_lr[:3, :3].T, world.time_s(frame_of[a_kf]))
        T_a = world.T_w_cam(frame_of[a_kf], "left") @ T_lr
        for lm, ray, zz in zip(lms, rays, z):
            if not np.isfinite(zz):
                continue
            P = T_a[:3, :3] @ (ray * zz) + T_a[:3, 3]
            prev = None
            for age, (k, o) in enumerate(sorted(tracks.observations(lm).items())):
                T = world.T_w_cam(frame_of[k], "left") @ T_lr
                p = T[:3, :3].T @ (P - T[:3, 3])
                u, v = cam.fx * p[0] / p[2] + cam.cx, cam.fy * p[1] / p[2] + cam.cy
                dd = (o.uL - o.uR) - cam.fx * cam.baseline / p[2] if o.is_stereo else np.nan
                flow = (u - prev[0], v - prev[1]) if prev else (np.nan, np.nan)
                rows.append((age, o.uL - u, o.v - v, dd, p[2], *flow))
                prev = (u, v)
    R = np.array(rows)
    print("observation error against the surface point under the landmark's first observation (px):")
    print("  track age  observations  median |error|  median du  median dv  along-flow mean  disparity error median")
    for age in range(6):
        s = R[R[:, 0] == age] if age < 5 else R[R[:, 0] >= 5]
        if not len(s):
            continue
        fl = np.hypot(s[:, 5], s[:, 6])
        ok = fl > 1
        along = (s[ok, 1] * s[ok, 5] + s[ok, 2] * s[ok, 6]) / fl[ok] if ok.any() else np.array([np.nan])
        dd = s[np.isfinite(s[:, 3]), 3]
        print(f"  {age:>8}{'+' if age == 5 else ' '} {len(s):13d} {np.median(np.hypot(s[:, 1], s[:, 2])):15.3f} "
              f"{np.median(s[:, 1]):+10.3f} {np.median(s[:, 2]):+10.3f} {along.mean():+16.3f} "
              f"{np.median(dd) if len(dd) else np.nan:+23.4f}")
    print("  disparity error by true depth: depth m, observations, median px, median relative % (+ = too near)")
    dd = R[np.isfinite(R[:, 3])]
    for lo, hi in ((0, 3), (3, 6), (6, 10), (10, 20), (20, 40)):
        s = dd[(dd[:, 4] >= lo) & (dd[:, 4] < hi)]
        if len(s):
            rel = s[:, 3] / (cam.fx * cam.baseline / s[:, 4])
            print(f"  {lo:2d}-{hi:2d} {len(s):8d} {np.median(s[:, 3]):+9.4f} {100 * np.median(rel):+9.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("record", help="a record written by `forest-slam run --record FILE`")
    ap.add_argument("--config", default=None, help="back-end settings of this config (default: this code's defaults)")
    ap.add_argument("--set", action="append", default=[], metavar="backend.KEY=VALUE")
    ap.add_argument("--truth", action="store_true", help="observation errors against the synthetic world")
    ap.add_argument("--segments", action="store_true", help="print each leaderboard RPE segment's error")
    replay(ap.parse_args())


if __name__ == "__main__":
    main()
