"""Where the synthetic robot drives: a closed loop with a re-traversal of its start, a figure
eight that crosses itself, or a straight line, at ~1 m/s after a stationary start.

`RobotPath` maps arc length s (metres along the path) to the body position in the ground plane
and the heading tangent to the path; `speed_profile` maps time to s. Revisits (pairs of
arc-length ranges that see the same place) come from the shape, not from a search.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

KINDS = ("loop", "figure8", "straight")
LOOP_OVERLAP = 0.2       # loop: re-traverse the first 20 % of the circuit
FIGURE8_OVERLAP = 0.1    # figure8: and the first 10 % of the figure
MIN_CIRCUIT_M = 30.0     # shorter runs drive part of a circuit of this size


def speed_profile(t: np.ndarray, still_s: float = 1.0, speed: float = 1.0, ramp_s: float = 1.5) -> np.ndarray:
    """Arc length s(t) (metres) for a robot standing still for `still_s`, then accelerating smoothly
    (smoothstep speed) to `speed` over `ramp_s`; t is seconds from the start."""
    t = np.asarray(t, dtype=float)
    x = np.clip((t - still_s) / ramp_s, 0.0, 1.0)
    s_ramp = speed * ramp_s * (x ** 3 - 0.5 * x ** 4)
    return s_ramp + speed * np.maximum(t - still_s - ramp_s, 0.0)


@dataclass
class Revisit:
    """Two arc-length ranges (metres) where the robot sees the same place."""

    a: tuple[float, float]
    b: tuple[float, float]
    kind: str          # "retraverse" (same heading) or "crossing"


@dataclass
class RobotPath:
    kind: str
    shape: Callable[[np.ndarray], np.ndarray] | None   # unit shape f(theta) -> (N,2)
    theta0: float
    theta_span: float
    scale: float
    length: float                     # metres the robot drives
    circuit: float                    # arc length of one circuit (inf for straight)
    revisits: list[Revisit] = field(default_factory=list)
    _cum: np.ndarray | None = None
    _theta: np.ndarray | None = None

    @staticmethod
    def make(kind: str, length: float, rng: np.random.Generator) -> "RobotPath":
        if kind not in KINDS:
            raise ValueError(f"trajectory must be one of {', '.join(KINDS)}, got {kind!r}")
        length = float(max(length, 0.0))
        if kind == "straight":
            return RobotPath(kind, None, 0.0, 0.0, 1.0, length, float("inf"))
        if kind == "loop":
            p1, p2 = rng.uniform(0, 2 * np.pi, 2)
            a1, a2 = rng.uniform(0.04, 0.08), rng.uniform(0.02, 0.05)
            aspect = rng.uniform(0.55, 0.75)

            def shape(th, p1=p1, p2=p2, a1=a1, a2=a2, aspect=aspect):
                r = 1.0 + a1 * np.sin(2 * th + p1) + a2 * np.sin(3 * th + p2)
                return np.stack([r * np.cos(th), aspect * r * np.sin(th)], axis=-1)

            theta0, overlap = 0.0, LOOP_OVERLAP
        else:
            def shape(th):
                return np.stack([np.sin(th), np.sin(th) * np.cos(th)], axis=-1)

            theta0, overlap = 0.5 * np.pi, FIGURE8_OVERLAP  # start at a lobe's tip
        span = 2 * np.pi
        th = theta0 + np.linspace(0.0, span, 20001)
        seg = np.linalg.norm(np.diff(shape(th), axis=0), axis=1)
        unit_cum = np.concatenate([[0.0], np.cumsum(seg)])
        circuit = max(length / (1.0 + overlap), MIN_CIRCUIT_M)
        scale = circuit / unit_cum[-1]
        path = RobotPath(kind, shape, theta0, span, scale, length, circuit, _cum=unit_cum * scale, _theta=th)
        path.revisits = path._revisits(overlap)
        return path

    def _s_of_theta(self, theta: float) -> float:
        return float(np.interp(theta, self._theta, self._cum))

    def _revisits(self, overlap: float) -> list[Revisit]:
        out: list[Revisit] = []
        P = self.circuit
        if self.kind == "figure8":
            s1, s2 = self._s_of_theta(np.pi), self._s_of_theta(2 * np.pi)  # the crossing, twice
            half = 0.04 * P
            if self.length >= s2 + half:
                out.append(Revisit((s1 - half, s1 + half), (s2 - half, s2 + half), "crossing"))
        extra = min(self.length - P, overlap * P)
        if extra > 2.0:
            out.append(Revisit((0.0, extra), (P, P + extra), "retraverse"))
        return out

    def _theta_of_s(self, s: np.ndarray) -> np.ndarray:
        s = np.mod(np.asarray(s, dtype=float), self.circuit)
        return np.interp(s, self._cum, self._theta)

    def xy(self, s: np.ndarray) -> np.ndarray:
        """(N,2) positions at arc lengths s."""
        s = np.asarray(s, dtype=float).reshape(-1)
        if self.kind == "straight":
            return np.stack([s - 0.5 * self.length, np.zeros_like(s)], axis=1)
        th = self._theta_of_s(s)
        return self.scale * (self.shape(th) - self.shape(np.array([self.theta0]))[0])

    def heading(self, s: np.ndarray) -> np.ndarray:
        """(N,) yaw (rad) of the path tangent at arc lengths s, continuous (unwrapped)."""
        s = np.asarray(s, dtype=float).reshape(-1)
        if self.kind == "straight":
            return np.zeros_like(s)
        th = self._theta_of_s(s)
        h = 1e-5
        d = self.shape(th + h) - self.shape(th - h)
        yaw = np.arctan2(d[:, 1], d[:, 0])
        return np.unwrap(yaw) if len(yaw) > 1 else yaw

    def samples(self, step: float = 0.25) -> np.ndarray:
        """Dense (N,2) samples of the driven path (for keeping the corridor free)."""
        n = max(int(np.ceil(self.length / step)), 1)
        return self.xy(np.linspace(0.0, self.length, n + 1))


def body_poses(path: RobotPath, s: np.ndarray, terrain, body_height: float, tilt_gain: float = 0.7) -> np.ndarray:
    """(N,4,4) T_w_body (x forward, y left, z up) at arc lengths s: on the path, heading along it,
    `body_height` above the smooth part of the terrain and tilted with its slope (damped)."""
    s = np.asarray(s, dtype=float).reshape(-1)
    xy = path.xy(s)
    yaw = path.heading(s)
    z = terrain.height(xy[:, 0], xy[:, 1], smooth_only=True) + body_height
    g = tilt_gain * terrain.gradient(xy[:, 0], xy[:, 1], smooth_only=True)
    c, si = np.cos(yaw), np.sin(yaw)
    f = np.stack([c, si, g[:, 0] * c + g[:, 1] * si], axis=1)
    l = np.stack([-si, c, -g[:, 0] * si + g[:, 1] * c], axis=1)
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    l = l - np.sum(l * f, axis=1, keepdims=True) * f
    l /= np.linalg.norm(l, axis=1, keepdims=True)
    u = np.cross(f, l)
    T = np.tile(np.eye(4), (len(s), 1, 1))
    T[:, :3, 0] = f
    T[:, :3, 1] = l
    T[:, :3, 2] = u
    T[:, :3, 3] = np.column_stack([xy, z])
    return T
