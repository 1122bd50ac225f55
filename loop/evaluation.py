"""Loop closing against ground truth: which keyframes are true revisits, which accepted loops are
true, which revisits were found, and (with the closer's candidate log) why a missed revisit was
missed. Pure numpy on keyframe ids, stamps and ground-truth poses; no files.

A pair (i, j), i earlier than j, is a true revisit when the ground-truth cameras are within
`max_dist_m` and `max_angle_deg` of each other and i lies outside the loop closer's recent
window of j (more than `exclude_kf` keyframes and more than `exclude_s` seconds earlier).
Consecutive revisit query keyframes (gaps of up to `event_gap_kf`) form one revisit event.
Independently of the revisit thresholds, an accepted loop whose transform T_i_j is off the
ground truth by more than `wrong_trans_m` / `wrong_rot_deg` is a wrong constraint (what ruins a map).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from frontend.geometry import inv_T, pose_error


@dataclass
class Thresholds:
    max_dist_m: float = 3.0
    max_angle_deg: float = 30.0
    exclude_kf: int = 30
    exclude_s: float = 20.0
    event_gap_kf: int = 2
    found_within_kf: int = 2      # a revisit keyframe counts as found if a true loop has j this close
    wrong_trans_m: float = 0.5    # a loop whose T_i_j is off the ground truth by more is a wrong constraint
    wrong_rot_deg: float = 5.0


def _angle_deg(Ta: np.ndarray, Tb: np.ndarray) -> float:
    return pose_error(Ta, Tb)[1]


def true_revisits(ids: list[int], stamps: np.ndarray, gt: dict[int, np.ndarray], th: Thresholds
                  ) -> dict[int, list[int]]:
    """Query keyframe j -> earlier keyframes i that are true revisits of it (see module doc)."""
    ids = list(ids)
    pos = np.stack([gt[i][:3, 3] for i in ids]) if ids else np.zeros((0, 3))
    out: dict[int, list[int]] = {}
    for k, j in enumerate(ids):
        m = np.arange(k)
        ok = (k - m > th.exclude_kf) & (stamps[k] - stamps[m] > th.exclude_s)
        ok &= np.linalg.norm(pos[:k] - pos[k], axis=1) <= th.max_dist_m
        hits = [ids[n] for n in np.flatnonzero(ok) if _angle_deg(gt[ids[n]], gt[j]) <= th.max_angle_deg]
        if hits:
            out[j] = hits
    return out


def _events(revisit_js: list[int], order: dict[int, int], gap: int) -> list[list[int]]:
    ev: list[list[int]] = []
    for j in sorted(revisit_js, key=lambda x: order[x]):
        if ev and order[j] - order[ev[-1][-1]] <= gap:
            ev[-1].append(j)
        else:
            ev.append([j])
    return ev


def evaluate_loops(kf_stamps: dict[int, float], gt: dict[int, np.ndarray], accepted: list[dict],
                   th: Thresholds | None = None, candidates: list[dict] | None = None) -> dict:
    """Report accepted loops (dicts with i, j and optionally T_i_j) and revisit coverage.

    `kf_stamps`: kf id -> stamp; `gt`: kf id -> ground-truth T_w_c of the camera the loops refer
    to (keyframes without ground truth are left out). `candidates` (optional): the closer's
    candidate log (dicts i, j, ok, reason)."""
    th = th or Thresholds()
    ids = sorted(i for i in kf_stamps if i in gt)
    stamps = np.array([kf_stamps[i] for i in ids], float)
    order = {k: n for n, k in enumerate(ids)}
    rev = true_revisits(ids, stamps, gt, th)

    acc_rows = []
    for lp in accepted:
        i, j = int(lp["i"]), int(lp["j"])
        row = {"i": i, "j": j}
        if i in gt and j in gt:
            d, a = pose_error(gt[i], gt[j])
            row.update(gt_dist_m=d, gt_angle_deg=a, true=bool(d <= th.max_dist_m and a <= th.max_angle_deg))
            if lp.get("T_i_j") is not None:
                T_gt = inv_T(gt[i]) @ gt[j]
                et, er = pose_error(T_gt, np.asarray(lp["T_i_j"], float))
                row.update(constraint_err_m=et, constraint_err_deg=er,
                           wrong=bool(et > th.wrong_trans_m or er > th.wrong_rot_deg))
        else:
            row.update(true=None)
        acc_rows.append(row)
    true_js = [r["j"] for r in acc_rows if r.get("true")]

    def found(j: int) -> bool:
        return any(abs(order.get(f, -10**9) - order[j]) <= th.found_within_kf for f in true_js)

    events = []
    cand_by_j: dict[int, list[dict]] = {}
    for c in candidates or []:
        cand_by_j.setdefault(int(c["j"]), []).append(c)
    for ev in _events(list(rev), order, th.event_gap_kf):
        e = {"first_kf": ev[0], "last_kf": ev[-1], "n_kf": len(ev),
             "stamps": [float(stamps[order[ev[0]]]), float(stamps[order[ev[-1]]])],
             "found": any(found(j) for j in ev), "n_kf_found": sum(found(j) for j in ev)}
        if candidates is not None:
            n_true_cand, reasons = 0, {}
            for j in ev:
                truth = set(rev[j])
                for c in cand_by_j.get(j, []):
                    if int(c["i"]) in truth:
                        n_true_cand += 1
                        r = c.get("reason") or "verified"
                        reasons[r] = reasons.get(r, 0) + 1
            e["true_candidates_proposed"] = n_true_cand
            e["true_candidate_outcomes"] = reasons
        events.append(e)
    n_true = sum(1 for r in acc_rows if r.get("true"))
    n_false = sum(1 for r in acc_rows if r.get("true") is False)
    errs_t = [r["constraint_err_m"] for r in acc_rows if "constraint_err_m" in r and r.get("true")]
    errs_r = [r["constraint_err_deg"] for r in acc_rows if "constraint_err_deg" in r and r.get("true")]
    return {
        "thresholds": vars(th),
        "accepted": len(acc_rows), "accepted_true": n_true, "accepted_false": n_false,
        "accepted_wrong_transform": sum(1 for r in acc_rows if r.get("wrong")),
        "true_revisit_keyframes": len(rev),
        "true_revisit_keyframes_found": sum(found(j) for j in rev),
        "revisit_events": len(events), "revisit_events_found": sum(e["found"] for e in events),
        "constraint_err_m_median": float(np.median(errs_t)) if errs_t else None,
        "constraint_err_deg_median": float(np.median(errs_r)) if errs_r else None,
        "events": events,
        "loops": acc_rows,
    }
