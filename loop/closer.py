"""LoopClosing: keyframes in, verified and confirmed loop constraints out.

    lc = LoopCloser(cfg.loop, frontend, camera)
    for kf in keyframes:
        for c in lc.process(kf, T_w_c_estimate, pose_sigma_m):
            backend.add_loop(c.i, c.j, c.T_i_j)     # the back end's loop noise (backend.loop_sigma_*)

Each keyframe is stored in the place database, earlier keyframes outside the recent window are
ranked (loop.database), the best candidates are verified with the matcher, PnP and the stereo
cross-check (loop.verify), and a verified loop is accepted only when it is confirmed: a
neighbouring keyframe (the candidate's i±1 or the query's previous keyframe) verifies too with a
consistent relative transform, or the loop agrees with another verified loop nearby in i and j
(an earlier accepted one, or one still pending). Unconfirmed loops wait `pending_max_age_kf`
keyframes for a confirmation, then are dropped.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from frontend.geometry import inv_T, pose_error
from frontend.stats import summary
from frontend.types import Keyframe, LoopConstraint, StereoCamera
from loop.config import LoopConfig
from loop.database import KeyframeDatabase, matchable_features
from loop.verify import Verification, verify_pair

log = logging.getLogger(__name__)


@dataclass(eq=False)          # identity: membership tests must not compare numpy fields
class _Loop:
    v: Verification
    confirmed_by: str = ""


class LoopCloser:
    """Place recognition + verification + consistency over a stream of keyframes.

    `matcher`: the feature front end (only `.match` and `.descriptor_kind` are used); the
    verification's PnP settings are in LoopConfig."""

    def __init__(self, cfg: LoopConfig, matcher, camera: StereoCamera):
        self.cfg = cfg
        self.matcher = matcher
        self.camera = camera
        self.db = KeyframeDatabase(cfg, getattr(matcher, "descriptor_kind", "float"))
        self.accepted: list[_Loop] = []
        self.pending: list[_Loop] = []
        self._n = {"queries": 0, "candidates": 0, "verified": 0, "accepted": 0, "confirmations_tried": 0,
                   "pending_expired": 0}
        self._reasons: dict[str, int] = {}
        self._detect_ms: list[float] = []
        self._verify_ms: list[float] = []
        self._candidate_log: list[dict] = []

    # ------------------------------------------------------------------ helpers
    def update_poses(self, poses: dict[int, np.ndarray]) -> None:
        """Replace the stored pose estimates used by the pose prior (e.g. after global optimisation):
        {kf id: T_w_c}. Consistency checks use the front-end poses and are not affected."""
        for k, T in poses.items():
            self.db.update_pose(int(k), T)

    def _rel(self, a: int, b: int) -> np.ndarray:
        """T_a_b between nearby keyframes from their front-end (odometry) poses: locally accurate,
        and unaffected by global optimisations between their insertions."""
        return inv_T(self.db.entries[a].T_w_odo) @ self.db.entries[b].T_w_odo

    def _agree(self, T_pred: np.ndarray, T_meas: np.ndarray) -> bool:
        dt, dr = pose_error(T_pred, T_meas)
        return dt <= self.cfg.consistency_trans_m and dr <= self.cfg.consistency_rot_deg

    def _reject(self, reason: str) -> None:
        self._reasons[reason] = self._reasons.get(reason, 0) + 1

    def _verify(self, i: int, j: int) -> Verification:
        a, b = self.db.entries[i], self.db.entries[j]
        return verify_pair(i, matchable_features(a.features), a.stereo, j, matchable_features(b.features), b.stereo,
                           self.matcher, self.camera, self.cfg)

    def _agrees_with(self, v: Verification, loops: list[_Loop]) -> _Loop | None:
        W = self.cfg.consistency_window_kf
        pos = self.db.pos
        for L in loops:
            o = L.v
            if (o.i, o.j) == (v.i, v.j) or o.i not in pos or o.j not in pos:
                continue
            if abs(pos[o.i] - pos[v.i]) > W or abs(pos[o.j] - pos[v.j]) > W:
                continue
            T_pred = self._rel(v.i, o.i) @ o.T_i_j @ self._rel(o.j, v.j)
            if self._agree(T_pred, v.T_i_j):
                return L
        return None

    def _confirm_by_neighbours(self, v: Verification) -> str:
        """Verify i±n against j and i against j's previous keyframe; '' if none confirms."""
        order = self.db.order
        n = self.cfg.confirm_neighbors
        if n == 0:
            return ""
        pi, pj = self.db.pos[v.i], self.db.pos[v.j]
        tries: list[tuple[int, int]] = []
        for d in range(1, n + 1):
            for p in (pi + d, pi - d):
                if 0 <= p < len(order) and order[p] != v.j and p < pj:
                    tries.append((order[p], v.j))
            if pj - d >= 0 and order[pj - d] != v.i:
                tries.append((v.i, order[pj - d]))
        for a, b in tries:
            self._n["confirmations_tried"] += 1
            w = self._verify(a, b)
            if not w.ok:
                continue
            # predicted T_a_b from the loop v and the local odometry chains
            T_pred = self._rel(a, v.i) @ v.T_i_j @ self._rel(v.j, b)
            if self._agree(T_pred, w.T_i_j):
                return f"neighbour {a}-{b}"
        return ""

    # ------------------------------------------------------------------ main
    def process(self, kf: Keyframe, T_w_c_estimate: np.ndarray | None = None,
                pose_sigma_m: float | None = None) -> list[LoopConstraint]:
        """Add `kf` and return the loops accepted now (T_i_j maps points of the query j into i)."""
        if not self.cfg.enabled:
            return []
        t0 = time.perf_counter()
        self.db.add(kf, T_w_c_estimate)
        cands = self.db.query(kf.id, T_w_c_estimate, pose_sigma_m)
        self._detect_ms.append((time.perf_counter() - t0) * 1e3)
        self._n["queries"] += 1
        self._n["candidates"] += len(cands)

        t1 = time.perf_counter()
        out: list[LoopConstraint] = []
        # drop pending loops that waited too long
        keep = []
        now = self.db.pos[kf.id]
        for L in self.pending:
            if now - self.db.pos[L.v.j] > self.cfg.pending_max_age_kf:
                self._n["pending_expired"] += 1
                self._reject("unconfirmed")
            else:
                keep.append(L)
        self.pending = keep

        n_acc = 0
        for c in cands:
            if n_acc >= self.cfg.max_loops_per_query:
                break
            v = self._verify(c.match_id, kf.id)
            self._candidate_log.append({"i": c.match_id, "j": kf.id, "score": c.score, "ok": v.ok,
                                        "reason": v.reason, "n_inliers": v.n_inliers,
                                        "inlier_ratio": v.inlier_ratio, "stereo_ratio": v.stereo_ratio})
            if not v.ok:
                self._reject(v.reason)
                continue
            self._n["verified"] += 1
            if not self.cfg.require_consistency:
                out.append(self._accept(_Loop(v, "not required")))
                n_acc += 1
                continue
            other = self._agrees_with(v, self.accepted) or self._agrees_with(v, self.pending)
            if other is not None:
                if any(other is L for L in self.pending):
                    self.pending = [L for L in self.pending if L is not other]
                    other.confirmed_by = f"loop {v.i}-{v.j}"
                    out.append(self._accept(other))
                out.append(self._accept(_Loop(v, f"loop {other.v.i}-{other.v.j}")))
                n_acc += 1
                continue
            how = self._confirm_by_neighbours(v)
            if how:
                out.append(self._accept(_Loop(v, how)))
                n_acc += 1
            else:
                self.pending.append(_Loop(v))
        self._verify_ms.append((time.perf_counter() - t1) * 1e3)
        return out

    def _accept(self, L: _Loop) -> LoopConstraint:
        self.accepted.append(L)
        self._n["accepted"] += 1
        v = L.v
        log.info("loop accepted: kf %d <- kf %d (%d inliers, ratio %.2f, %.2f px, stereo %.2f; %s)",
                 v.i, v.j, v.n_inliers, v.inlier_ratio, v.reproj_rmse_px, v.stereo_ratio, L.confirmed_by)
        return v.constraint(accepted=True, reason="")

    def metrics(self) -> dict:
        """Loop statistics for metrics.json (counts, reasons, timings per keyframe, accepted loops)."""
        acc = []
        for L in self.accepted:
            v = L.v
            ei, ej = self.db.entries.get(v.i), self.db.entries.get(v.j)
            acc.append({"i": v.i, "j": v.j, "stamp_i": ei.stamp if ei else None, "stamp_j": ej.stamp if ej else None,
                        "n_inliers": v.n_inliers, "inlier_ratio": v.inlier_ratio,
                        "reproj_error_px": v.reproj_rmse_px, "stereo_ratio": v.stereo_ratio,
                        "confirmed_by": L.confirmed_by})
        return {
            **self._n,
            "pending": len(self.pending),
            "rejected_by_reason": dict(sorted(self._reasons.items())),
            "place_method": self.cfg.place_method,
            "vocabulary_builds": list(self.db.vocab_builds),
            "detect_ms": summary(self._detect_ms),
            "verify_ms": summary(self._verify_ms),
            "accepted_loops": acc,
        }

    def candidate_log(self) -> list[dict]:
        """Every verified candidate (primary verifications): i, j, score, ok, reason, inliers."""
        return list(self._candidate_log)

    def diagnostics(self) -> dict:
        """Everything tools/loop_diagnostics.py needs (JSON-ready): keyframe stamps, the candidate
        log and the accepted loops with their transforms."""
        return {
            "keyframe_stamps": [[k, self.db.entries[k].stamp] for k in self.db.order],
            "candidates": self.candidate_log(),
            "accepted": [{"i": L.v.i, "j": L.v.j, "T_i_j": L.v.T_i_j.tolist(), "n_inliers": L.v.n_inliers,
                          "confirmed_by": L.confirmed_by} for L in self.accepted],
        }

