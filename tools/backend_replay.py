"""Record a sequence's front-end output once, then replay it through the back end in about a
minute per setting: per-keyframe local-BA cost (first/last 100 keyframes, quarters, LM iterations
and passes) and the odometry-only and BA-only trajectories against the ground truth (median RPE,
ATE, and the signed chord error of all pairs one RPE segment apart). On a synthetic bag,
--truth adds each back-end observation's error against the ray-cast surface point under its
landmark's first observation, by track age and by depth.

    .venv/bin/python tools/backend_replay.py record --bag loop800.bag --out loop800.frontend.pkl
    .venv/bin/python tools/backend_replay.py replay loop800.frontend.pkl [--set backend.KEY=VALUE] [--truth]

The replay uses this code's back-end defaults (with --set on top), so a recording outlives changes
to the back end; with the same back-end settings it gives the same BA-only trajectory as
`forest-slam run --loop off` on that bag. The recording is a pickle of this code version's packets
(keyframes without descriptors and thumbnails): re-record after changing the front end.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
import time
from pathlib import Path

import numpy as np


def record(a: argparse.Namespace) -> None:
    from tqdm import tqdm

    from forestslam.config import load_config
    from forestslam.evaluation.trajectory import segment_length
    from forestslam.pipeline import RunState, _FrameRecord, _make_frontend, find_calibration
    from forestslam.datasets.sequence import open_sequence
    from frontend.degrade import apply_degradation
    from frontend.tracker import Tracker

    bag = Path(a.bag)
    cfg = load_config(a.config, a.set)
    seq = open_sequence(bag, cfg.dataset, calibration=find_calibration(cfg, bag, None))
    if seq.calibration is None:
        raise SystemExit(f"{bag}: no calibration (put {bag.stem}.calib.yaml beside it)")
    if seq.ground_truth is None:
        raise SystemExit(f"{bag}: no ground truth to evaluate against")
    camera = seq.calibration.rectified_camera
    tracker = Tracker(_make_frontend(cfg), camera, cfg.stereo, cfg.odometry)
    state = RunState()
    keyframes = []
    for frame in tqdm(seq, total=len(seq), desc="front end", unit="frame"):
        frame = seq.calibration.rectify(apply_degradation(frame, cfg.degradation))
        res = tracker.track(frame)
        if res is None:
            continue
        state.frames.append(_FrameRecord.from_result(res))
        kf = res.keyframe
        if kf is not None:
            state.kf_odometry[kf.id] = kf.T_w_c.copy()
            keyframes.append(dataclasses.replace(kf, features=dataclasses.replace(kf.features, descriptors=None),
                                                 thumbnail=None))
    meta_path = bag.with_suffix(".meta.json")
    data = {"bag": str(bag), "cfg": cfg, "keyframes": keyframes, "state": state, "gt": seq.ground_truth,
            "calibration": seq.calibration, "segment_m": segment_length(seq.ground_truth.path_length(), cfg.eval),
            "synth": json.loads(meta_path.read_text()) if meta_path.exists() else None}
    tmp = Path(a.out).with_suffix(".tmp")
    with open(tmp, "wb") as f:
        pickle.dump(data, f)
    tmp.replace(a.out)
    print(f"{a.out}: {len(keyframes)} keyframes of {len(state.frames)} frames")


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
    from forestslam.config import load_config
    from forestslam.evaluation.trajectory import evaluate
    from forestslam.pipeline import anchored_trajectory
    from forestslam.datasets.trajectory import Trajectory
    from frontend.geometry import inv_T

    with open(a.recording, "rb") as f:
        d = pickle.load(f)
    for kv in a.set:
        if not kv.startswith("backend."):
            raise SystemExit(f"--set {kv!r}: only backend.KEY=VALUE settings can be replayed")
    cfg = load_config(None, a.set).backend    # this code's back-end defaults, not the recording's
    calib = d["calibration"]
    be = Backend(cfg, calib.rectified_camera)
    t0 = time.perf_counter()
    for kf in d["keyframes"]:
        be.add_keyframe(kf)
    t_local = time.perf_counter() - t0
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

    T_rect_left = inv_T(calib.T_left_rectleft)
    state = d["state"]
    trajs = {"odometry": (np.array([f.stamp for f in state.frames]), np.stack([f.T_w_c for f in state.frames])),
             "ba": anchored_trajectory(state, be.keyframe_poses())}
    for name, (stamps, P) in trajs.items():
        tr = Trajectory(stamps, P, "left_camera").transformed(T_right=T_rect_left, frame="left_camera")
        m = evaluate(tr, d["gt"], segment_m=d["segment_m"], name=name)
        c = _chord_errors(tr, d["gt"], d["segment_m"])
        rpe = "n/a" if m.rpe_median_pct is None else f"{m.rpe_median_pct:.4f} % ({m.rpe_n_segments} segments)"
        ate = "n/a" if m.ate_rmse_m is None else f"{m.ate_rmse_m:.4f} m"
        chords = (f"chords {len(c)}: signed mean {c.mean():+.4f} %, std {c.std():.4f} %, median |e| "
                  f"{np.median(np.abs(c)):.4f} %" if len(c) else "no chord of one segment")
        print(f"  {name:9s} median RPE {rpe}, {d['segment_m']:g} m segments; ATE {ate} | {chords}")
        if a.segments and m.detail is not None and len(m.detail.rpe_pairs):
            dt = m.detail
            err = ", ".join(f"{e:.3f}" for e in dt.rpe_errors_pct)
            print(f"            leaderboard segments (ends at GT path m {', '.join(f'{x:.0f}' for x in dt.rpe_distances_m)})"
                  f": |error| % {err}")
    if a.truth:
        _truth_report(d, be)


def _truth_report(d: dict, be) -> None:
    from forestslam.datasets.synth.world import ForestWorld, default_calibration

    meta = d["synth"]
    if not meta:
        raise SystemExit(f"--truth needs a synthetic bag ({d['bag']} has no .meta.json beside it)")
    calib = default_calibration(meta["scale"])
    world = ForestWorld(meta["frames"], meta["trajectory"], seed=meta["seed"], scale=meta["scale"],
                        calibration=calib, still_s=meta.get("still_s", 1.0), sway=meta.get("sway", 0.0))
    cam = d["calibration"].rectified_camera
    T_lr = calib.T_left_rectleft
    frame_of = {kf.id: kf.frame_index for kf in d["keyframes"]}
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
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="run the front end over a bag and save what the back end gets")
    r.add_argument("--bag", required=True)
    r.add_argument("--out", required=True)
    r.add_argument("--config", default=None)
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p = sub.add_parser("replay", help="replay a recording through the back end")
    p.add_argument("recording")
    p.add_argument("--set", action="append", default=[], metavar="backend.KEY=VALUE")
    p.add_argument("--truth", action="store_true", help="observation errors against the synthetic world")
    p.add_argument("--segments", action="store_true", help="print each leaderboard RPE segment's error")
    a = ap.parse_args()
    record(a) if a.cmd == "record" else replay(a)


if __name__ == "__main__":
    main()
