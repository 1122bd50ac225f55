"""Evaluation pictures (matplotlib, Agg, PNG, written atomically): trajectories against ground truth.

Top-down view, x/y/z and speed over time (the original's Figures 5.7 and 5.8), RPE along the path,
the trajectory coloured by ATE (heatmap), accepted loops drawn on the trajectory. Figures are built
with `matplotlib.figure.Figure` on an Agg canvas (no pyplot state, no display needed).

`write_standard_plots` draws all of them for one run from `TrajectoryMetrics.detail`.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from forestslam.datasets.trajectory import Trajectory
from frontend.io import write_bytes_atomic

log = logging.getLogger(__name__)

# file names the report knows (in this order), with their captions
PLOT_FILES: dict[str, str] = {
    "trajectory_topdown.png": "Trajectories against ground truth (top-down, aligned)",
    "trajectory_xyz_speed.png": "Position and speed over time",
    "rpe_along_path.png": "RPE along the path",
    "ate_heatmap_{name}.png": "Trajectory coloured by ATE: {name}",
    "loops.png": "Accepted loop closures",
    "map_topdown.png": "Map (top-down)",
    "map_error.png": "Map coloured by error against the ground-truth scan",
    "local_ba.png": "Local bundle adjustment per keyframe: time and problem size",
}
_COLORS = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink"]
_AXES = "xyz"


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: str | Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    write_bytes_atomic(path, buf.getvalue())
    log.debug("wrote %s", path)
    return Path(path)


def _positions(t: Trajectory | np.ndarray) -> np.ndarray:
    return t.positions if isinstance(t, Trajectory) else np.asarray(t, dtype=float).reshape(-1, 3)


def topdown_axes(positions: np.ndarray) -> tuple[int, int]:
    """The two world axes of the top-down view: drop the axis along which the path varies least
    (z for a z-up world, y for an OpenCV camera world whose y points down)."""
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    if len(p) < 2:
        return 0, 1
    keep = sorted(int(i) for i in np.argsort(np.ptp(p, axis=0))[1:])
    return keep[0], keep[1]


def plot_trajectories_topdown(trajectories: Mapping[str, Trajectory | np.ndarray], gt: Trajectory | np.ndarray | None,
                              path: str | Path, *, title: str = "") -> Path:
    """Every trajectory (already aligned to the ground truth) and the ground truth seen from above."""
    ref = _positions(gt) if gt is not None else next(iter(trajectories.values()), np.zeros((0, 3)))
    a, b = topdown_axes(_positions(ref))
    fig = _figure(7, 6)
    ax = fig.add_subplot(111)
    if gt is not None:
        g = _positions(gt)
        ax.plot(g[:, a], g[:, b], "--", color="0.2", lw=1.5, label="ground truth")
    for k, (name, t) in enumerate(trajectories.items()):
        p = _positions(t)
        ax.plot(p[:, a], p[:, b], color=_COLORS[k % len(_COLORS)], lw=1.2, label=name)
        if len(p):
            ax.plot(p[0, a], p[0, b], "o", color=_COLORS[k % len(_COLORS)], ms=4)
    ax.set_xlabel(f"{_AXES[a]} [m]")
    ax.set_ylabel(f"{_AXES[b]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or "trajectories (top-down)")
    return _save(fig, path)


def _speed(stamps: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if len(p) < 2:
        return np.zeros(0), np.zeros(0)
    dt = np.diff(stamps)
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.where(dt > 0, dt, np.nan)
    return 0.5 * (stamps[1:] + stamps[:-1]), v


def plot_xyz_speed(trajectories: Mapping[str, Trajectory], gt: Trajectory | None, path: str | Path, *,
                   title: str = "") -> Path:
    """Four panels over time (seconds from the first ground-truth stamp): x, y, z and speed."""
    t0 = gt.stamps[0] if gt is not None and len(gt) else min((t.stamps[0] for t in trajectories.values() if len(t)),
                                                              default=0.0)
    fig = _figure(8, 9)
    axs = [fig.add_subplot(4, 1, i + 1) for i in range(4)]
    series = ([("ground truth", gt, "0.2", "--")] if gt is not None else []) + [
        (n, t, _COLORS[k % len(_COLORS)], "-") for k, (n, t) in enumerate(trajectories.items())]
    for name, t, color, ls in series:
        p, s = t.positions, t.stamps - t0
        for i in range(3):
            axs[i].plot(s, p[:, i], ls, color=color, lw=1.1, label=name)
        ts, v = _speed(t.stamps, p)
        axs[3].plot(ts - t0, v, ls, color=color, lw=1.0, label=name)
    for i, lab in enumerate(["x [m]", "y [m]", "z [m]", "speed [m/s]"]):
        axs[i].set_ylabel(lab)
        axs[i].grid(alpha=0.3)
    axs[3].set_xlabel("time [s]")
    axs[0].legend(loc="best", fontsize=8)
    axs[0].set_title(title or "position and speed over time")
    return _save(fig, path)


def plot_rpe_along_path(rpe: Mapping[str, tuple[np.ndarray, np.ndarray]], path: str | Path, *,
                        segment_m: float | None = None, title: str = "") -> Path:
    """RPE per segment against the ground-truth distance travelled at the segment's end.

    `rpe`: name -> (distances_m (M,), errors_pct (M,)) e.g. from `EvalDetail.rpe_distances_m/rpe_errors_pct`."""
    fig = _figure(8, 4)
    ax = fig.add_subplot(111)
    for k, (name, (d, e)) in enumerate(rpe.items()):
        d, e = np.asarray(d, float), np.asarray(e, float)
        if len(e) == 0:
            continue
        c = _COLORS[k % len(_COLORS)]
        ax.plot(d, e, "o-", color=c, lw=1.0, ms=4, label=f"{name} (median {np.median(e):.2f} %)")
        ax.axhline(float(np.median(e)), color=c, lw=0.8, ls=":")
    ax.set_xlabel("distance travelled [m]")
    ax.set_ylabel("RPE [% of segment]")
    ax.grid(alpha=0.3)
    if ax.has_data():
        ax.legend(loc="best", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no complete segment", ha="center", va="center", transform=ax.transAxes)
    seg = f" ({segment_m:g} m segments)" if segment_m else ""
    ax.set_title(title or f"RPE along the path{seg}")
    return _save(fig, path)


def plot_ate_heatmap(est_positions: np.ndarray, errors_m: np.ndarray, path: str | Path, *,
                     gt_positions: np.ndarray | None = None, title: str = "") -> Path:
    """The (aligned) trajectory from above, each pose coloured by its translation error."""
    p = np.asarray(est_positions, float).reshape(-1, 3)
    e = np.asarray(errors_m, float).reshape(-1)
    a, b = topdown_axes(gt_positions if gt_positions is not None else p)
    fig = _figure(7, 6)
    ax = fig.add_subplot(111)
    if gt_positions is not None:
        g = np.asarray(gt_positions, float)
        ax.plot(g[:, a], g[:, b], "--", color="0.5", lw=1.0, label="ground truth")
    if len(p):
        sc = ax.scatter(p[:, a], p[:, b], c=e, cmap="jet", s=8, vmin=0.0, vmax=max(float(e.max()), 1e-9))
        fig.colorbar(sc, ax=ax, label="ATE [m]")
    ax.set_xlabel(f"{_AXES[a]} [m]")
    ax.set_ylabel(f"{_AXES[b]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.set_title(title or "trajectory coloured by ATE")
    return _save(fig, path)


def plot_loops(trajectory: Trajectory | np.ndarray, loops: Sequence[tuple[Sequence[float], Sequence[float]]],
               path: str | Path, *, gt: Trajectory | np.ndarray | None = None, title: str = "") -> Path:
    """Accepted loops as lines between the two keyframe positions (i_position, j_position), on the trajectory."""
    p = _positions(trajectory)
    L = np.asarray(loops, float).reshape(-1, 2, 3) if len(loops) else np.zeros((0, 2, 3))
    a, b = topdown_axes(_positions(gt) if gt is not None else p)
    fig = _figure(7, 6)
    ax = fig.add_subplot(111)
    if gt is not None:
        g = _positions(gt)
        ax.plot(g[:, a], g[:, b], "--", color="0.5", lw=1.0, label="ground truth")
    ax.plot(p[:, a], p[:, b], color="tab:blue", lw=1.2, label="trajectory")
    for k, (pi, pj) in enumerate(L):
        ax.plot([pi[a], pj[a]], [pi[b], pj[b]], "-", color="tab:red", lw=1.5, label="loop" if k == 0 else None)
        ax.plot([pi[a], pj[a]], [pi[b], pj[b]], "o", color="tab:red", ms=3)
    ax.set_xlabel(f"{_AXES[a]} [m]")
    ax.set_ylabel(f"{_AXES[b]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or f"{len(L)} accepted loop closure{'s' if len(L) != 1 else ''}")
    return _save(fig, path)


def write_standard_plots(out_dir: str | Path, rows: Sequence, *, loops: Sequence | None = None,
                         loop_trajectory: str | None = None) -> list[Path]:
    """All evaluation pictures of one run from `TrajectoryMetrics` rows carrying `detail`.

    Writes trajectory_topdown.png, trajectory_xyz_speed.png, rpe_along_path.png,
    ate_heatmap_<name>.png per trajectory, and loops.png when `loops` is given (positions in the
    world frame of the trajectory `loop_trajectory`, drawn after that trajectory's ATE alignment)."""
    out = Path(out_dir)
    rows = [r for r in rows if getattr(r, "detail", None) is not None and len(r.detail.stamps)]
    written: list[Path] = []
    if not rows:
        return written
    gt = rows[0].detail.gt
    ests = {r.name or f"trajectory {k}": r.detail.est for k, r in enumerate(rows)}
    written.append(plot_trajectories_topdown(ests, gt, out / "trajectory_topdown.png"))
    written.append(plot_xyz_speed(ests, gt, out / "trajectory_xyz_speed.png"))
    written.append(plot_rpe_along_path({r.name: (r.detail.rpe_distances_m, r.detail.rpe_errors_pct) for r in rows},
                                       out / "rpe_along_path.png", segment_m=rows[0].segment_m))
    for r in rows:
        if r.detail.ape_errors_m is not None:
            written.append(plot_ate_heatmap(r.detail.est_positions, r.detail.ape_errors_m,
                                            out / f"ate_heatmap_{r.name}.png", gt_positions=r.detail.gt_positions,
                                            title=f"{r.name}: ATE RMSE {r.ate_rmse_m:.3f} m"))
    if loops is not None:
        r = next((x for x in rows if x.name == loop_trajectory), rows[-1])
        T = r.detail.T_align
        L = np.asarray(loops, float).reshape(-1, 2, 3) if len(loops) else np.zeros((0, 2, 3))
        L = L @ T[:3, :3].T + T[:3, 3]
        written.append(plot_loops(r.detail.est, L, out / "loops.png", gt=gt))
    return written


def plot_local_ba(kf_ids: np.ndarray, time_ms: np.ndarray, n_observations: np.ndarray, path: str | Path) -> Path:
    """Local BA time per keyframe against the keyframe id, with the number of observation factors
    in the window: the cost should follow the window, not the map."""
    fig = _figure(8, 3.6)
    ax = fig.add_subplot(111)
    ax.plot(kf_ids, time_ms, ".", color=_COLORS[0], ms=4, label="local BA time")
    if len(time_ms) >= 9:
        k = 9
        smooth = np.convolve(time_ms, np.ones(k) / k, mode="valid")
        ax.plot(kf_ids[k // 2:len(kf_ids) - k // 2], smooth, "-", color=_COLORS[0], lw=1.5, label=f"running mean ({k})")
    ax.set_xlabel("keyframe")
    ax.set_ylabel("time per keyframe (ms)", color=_COLORS[0])
    ax.set_ylim(bottom=0)
    ax2 = ax.twinx()
    ax2.plot(kf_ids, n_observations, "-", color=_COLORS[1], lw=1, alpha=0.8, label="observations in the window")
    ax2.set_ylabel("observation factors in the window", color=_COLORS[1])
    ax2.set_ylim(bottom=0)
    lines = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    ax.legend(lines, [ln.get_label() for ln in lines], loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_run(out_dir: str | Path, trajectories: Mapping[str, Trajectory], gt: Trajectory | None, *,
             loops: Sequence[tuple[int, int]] | None = None, kf_frame_index: Mapping[int, int] | None = None,
             metrics: Mapping | None = None) -> list[Path]:
    """The pictures of one pipeline run.

    `trajectories`: name -> per-frame trajectory (odometry, ba, slam); `loops`: accepted loops as
    keyframe id pairs (i, j), located on the trajectory through `kf_frame_index` (keyframe id ->
    frame index, i.e. pose index in the trajectories); `metrics`: the run's metrics, whose
    `trajectories` entries are reused when they are `TrajectoryMetrics` with `detail` (else the
    trajectories are evaluated again with `rpe_segment_m`). Without ground truth: top-down and
    position/speed pictures of the raw trajectories, and the loops."""
    from forestslam.evaluation.trajectory import TrajectoryMetrics, evaluate, segment_length

    out = Path(out_dir)
    trajectories = {n: t for n, t in trajectories.items() if len(t)}
    if not trajectories:
        return []
    loop_name = "slam" if "slam" in trajectories else list(trajectories)[-1]
    loop_pos = None
    if loops:
        idx = dict(kf_frame_index or {})
        P = trajectories[loop_name].positions
        pairs = [(idx.get(int(i), int(i)), idx.get(int(j), int(j))) for i, j in loops]
        pairs = [(a, b) for a, b in pairs if 0 <= a < len(P) and 0 <= b < len(P)]
        if len(pairs) < len(loops):
            log.warning("%d of %d loops could not be placed on the %s trajectory", len(loops) - len(pairs),
                        len(loops), loop_name)
        loop_pos = np.array([(P[a], P[b]) for a, b in pairs]).reshape(-1, 2, 3)
    if gt is None or not len(gt):
        written = [plot_trajectories_topdown(trajectories, None, out / "trajectory_topdown.png",
                                             title="trajectories (no ground truth)"),
                   plot_xyz_speed(trajectories, None, out / "trajectory_xyz_speed.png")]
        if loop_pos is not None:
            written.append(plot_loops(trajectories[loop_name], loop_pos, out / "loops.png"))
        return written
    given = dict((metrics or {}).get("trajectories") or {})
    seg = (metrics or {}).get("rpe_segment_m") or segment_length(gt.path_length())
    mono = (metrics or {}).get("mode") == "mono"
    rows = []
    for name, traj in trajectories.items():
        m = given.get(name)
        if not (isinstance(m, TrajectoryMetrics) and m.detail is not None):
            m = evaluate(traj, gt, segment_m=float(seg), mono=mono, name=name)
        rows.append(m)
    return write_standard_plots(out, rows, loops=loop_pos, loop_trajectory=loop_name)
