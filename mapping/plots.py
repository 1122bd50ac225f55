"""Pictures of maps (matplotlib, Agg, no display): top-down map with trajectories, map coloured by error.

"Top-down" looks along the up axis: given (`up="z"`, `"-y"` for OpenCV camera worlds, ...) or
guessed as the axis along which the map is thinnest (`"auto"`).
"""

from __future__ import annotations

import os

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from frontend.io import atomic_path

# (right, forward) axes seen from above for each up axis, so that right x forward = up (no mirror image)
_PLANE = {"x": (1, 2), "-x": (2, 1), "y": (2, 0), "-y": (0, 2), "z": (0, 1), "-z": (1, 0)}
_AXIS = "xyz"


def plan_axes(points: np.ndarray, up: str = "auto") -> tuple[int, int, int, float, str]:
    """(right index, forward index, up index, up sign, up name) for a top-down view.

    `auto` takes the axis of the smallest 5-95 % extent; for y it assumes the OpenCV convention
    (y down, so up = -y), for x and z up is +."""
    if up == "auto":
        p = np.asarray(points, float).reshape(-1, 3)
        if len(p) < 10:
            up = "z"
        else:
            ext = np.percentile(p, 95, axis=0) - np.percentile(p, 5, axis=0)
            up = {0: "x", 1: "-y", 2: "z"}[int(np.argmin(ext))]
    if up not in _PLANE:
        raise ValueError(f"up must be auto or one of {sorted(_PLANE)}, got {up!r}")
    a, b = _PLANE[up]
    return a, b, _AXIS.index(up[-1]), (-1.0 if up.startswith("-") else 1.0), up


def _marker_size(n: int) -> float:
    """Scatter marker area (pt^2): big for sparse maps, small for dense ones."""
    return float(np.clip(6e4 / max(n, 1), 0.5, 4.0))


def _subsample(n: int, max_points: int) -> np.ndarray:
    if n <= max_points:
        return np.arange(n)
    return np.sort(np.random.default_rng(0).choice(n, size=max_points, replace=False))


def _save(fig: Figure, path: str | os.PathLike) -> None:
    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=fig.dpi, bbox_inches="tight")


def _labels(ax, a: int, b: int, up: str) -> None:
    ax.set_xlabel(f"{_AXIS[a]} (m)")
    ax.set_ylabel(f"{_AXIS[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.text(0.01, 0.01, f"view from {up}", transform=ax.transAxes, fontsize=7, alpha=0.7)


_TRAJ_STYLE = [dict(color="tab:red", lw=1.6), dict(color="tab:blue", lw=1.2), dict(color="tab:orange", lw=1.2),
               dict(color="tab:purple", lw=1.2)]


def _draw_trajectories(ax, trajectories: dict[str, np.ndarray] | None, gt: np.ndarray | None,
                       a: int, b: int) -> None:
    for i, (name, pos) in enumerate((trajectories or {}).items()):
        pos = np.asarray(pos, float).reshape(-1, 3)
        if len(pos):
            ax.plot(pos[:, a], pos[:, b], label=name, **_TRAJ_STYLE[i % len(_TRAJ_STYLE)])
    if gt is not None and len(gt):
        g = np.asarray(gt, float).reshape(-1, 3)
        ax.plot(g[:, a], g[:, b], "k--", lw=1.2, label="ground truth")
    if trajectories or (gt is not None and len(gt)):
        ax.legend(loc="upper right", fontsize=8)


def top_down(path: str | os.PathLike, map_points: np.ndarray, colors: np.ndarray | None,
             trajectories: dict[str, np.ndarray] | None = None, gt: np.ndarray | None = None, *,
             up: str = "auto", max_points: int = 400_000, title: str | None = None) -> None:
    """PNG of the map seen from above in its own colours (highest points drawn last), with each
    trajectory ((N,3) camera positions, same frame as the map) and the ground-truth trajectory `gt`."""
    pts = np.asarray(map_points, float).reshape(-1, 3)
    ref = pts if len(pts) >= 10 else np.concatenate([np.asarray(t, float).reshape(-1, 3)
                                                     for t in (trajectories or {}).values()] + [pts])
    a, b, k, sgn, upname = plan_axes(ref, up)
    fig = Figure(figsize=(8, 8), dpi=120)
    ax = fig.add_subplot(1, 1, 1)
    if len(pts):
        idx = _subsample(len(pts), max_points)
        idx = idx[np.argsort(sgn * pts[idx, k], kind="stable")]
        if colors is not None and len(colors) == len(pts):
            c = np.asarray(colors)[idx]
            c = c / 255.0 if c.dtype == np.uint8 else np.clip(c, 0, 1)
        else:
            c = "0.4"
        ax.scatter(pts[idx, a], pts[idx, b], c=c, s=_marker_size(len(idx)), marker=".", linewidths=0,
                   rasterized=True)
    _draw_trajectories(ax, trajectories, gt, a, b)
    _labels(ax, a, b, upname)
    ax.set_title(title or f"map ({len(pts)} points), top-down")
    _save(fig, path)


def error_image(path: str | os.PathLike, points: np.ndarray, errors: np.ndarray, *, max_error: float = 0.20,
                up: str = "auto", trajectories: dict[str, np.ndarray] | None = None,
                max_points: int = 400_000, title: str | None = None) -> None:
    """PNG of the map seen from above, each point coloured by its error (m), clipped at `max_error`;
    the worst points are drawn last so they stay visible."""
    pts = np.asarray(points, float).reshape(-1, 3)
    err = np.asarray(errors, float).reshape(-1)
    if len(err) != len(pts):
        raise ValueError(f"{len(pts)} points but {len(err)} errors")
    a, b, _, _, upname = plan_axes(pts, up)
    fig = Figure(figsize=(8, 8), dpi=120)
    ax = fig.add_subplot(1, 1, 1)
    if len(pts):
        idx = _subsample(len(pts), max_points)
        idx = idx[np.argsort(err[idx], kind="stable")]
        sc = ax.scatter(pts[idx, a], pts[idx, b], c=np.clip(err[idx], 0, max_error), cmap="viridis",
                        vmin=0.0, vmax=max_error, s=_marker_size(len(idx)), marker=".", linewidths=0,
                        rasterized=True)
        fig.colorbar(sc, ax=ax, shrink=0.8, label=f"distance to ground truth (m), clipped at {max_error:g}")
    _draw_trajectories(ax, trajectories, None, a, b)
    _labels(ax, a, b, upname)
    med = float(np.median(err)) if len(err) else float("nan")
    ax.set_title(title or f"map error (accuracy), median {med:.3f} m, {len(pts)} points")
    _save(fig, path)
