"""Sweeps (ablations, leaderboards): independent runs as Ray tasks, results collected into one table.

`run_grid(tasks)` starts a local Ray instance by default (all the machine's cores, one GPU per task
when torch sees one) or joins a cluster with `ray_address`. Each task writes its own run folder and
`task.log` there (the log records, stdout/stderr and any traceback of the task). A failing task
becomes `SweepResult(ok=False, error=..., log_tail=...)`; the others still finish.

The task function must be importable by the Ray workers (module level, in an installed package):
`run_pipeline_task` (the default) runs `forestslam.pipeline.run_sequence`; `evaluate_task`
evaluates TUM files with `forestslam.evaluation.evaluate`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
import traceback
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from forestslam.reporting.tables import markdown_table

log = logging.getLogger(__name__)

LOG_NAME = "task.log"
LOG_TAIL_LINES = 40


@dataclass
class SweepTask:
    """One independent run: what to run (config dict form, bag) and where it writes (`out_dir`)."""

    name: str
    out_dir: str                                   # absolute path of the task's run folder
    params: dict[str, Any] = field(default_factory=dict)   # grid coordinates, e.g. features, blur, bag
    config: dict[str, Any] | None = None           # Config.model_dump(mode="json") with overrides applied
    bag: str | None = None
    kwargs: dict[str, Any] = field(default_factory=dict)   # extra arguments for the task function


@dataclass
class SweepResult:
    name: str
    params: dict[str, Any]
    ok: bool
    out_dir: str
    log_path: str
    metrics: dict[str, Any] | None = None          # what the task function returned (metrics.json dict)
    error: str | None = None                       # "ExceptionType: message"
    log_tail: str = ""                             # last lines of the task's log
    wall_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# --- task functions (module level: importable by Ray workers) ----------------------------------
def run_pipeline_task(task: SweepTask) -> dict[str, Any]:
    """Run the whole pipeline on `task.bag` with `task.config` into `task.out_dir`."""
    from forestslam.config import config_from_dict
    from forestslam.pipeline import run_sequence

    if task.bag is None:
        raise ValueError(f"task {task.name}: no bag given")
    cfg = config_from_dict(task.config or {}, f"<task {task.name}>")
    metrics = run_sequence(cfg, Path(task.bag), Path(task.out_dir), progress=False, atomic=False)  # the study folder is atomic
    for name in task.kwargs.get("peers", ()):
        metrics = peer_metrics(name, cfg, task, metrics)
    if task.kwargs.get("match_pictures"):
        mp = match_pictures(cfg, Path(task.bag), Path(task.out_dir) / "matches")
        if mp is not None:
            metrics = dict(metrics, match_eval=mp)
    return metrics


PEERS = {"orbslam3": "ORB-SLAM3 stereo (pyorbslam3)"}     # other systems a study can run beside ours


def peers_available(no_peers: bool = False) -> list[str]:
    """The peers a study runs beside ours: ORB-SLAM3 when pyorbslam3 is installed (an optional extra)."""
    from forestslam.peers import orbslam3

    if no_peers:
        return []
    why = orbslam3.available()
    if why:
        log.info("no ORB-SLAM3 row: %s", why)
        return []
    return ["orbslam3"]


def peer_metrics(name: str, cfg, task: SweepTask, metrics: dict[str, Any]) -> dict[str, Any]:
    """`metrics` with the peer's trajectory evaluated like ours (metrics['trajectories'][name], plus
    its frames/s) after running it on the task's bag (same images, same blur) into out_dir/<name>.
    A peer that fails is logged and left out (metrics['peer_errors'][name]): it is not our run."""
    from forestslam.datasets.trajectory import Trajectory
    from forestslam.errors import UserError
    from forestslam.evaluation.trajectory import evaluate
    from forestslam.peers import orbslam3

    if name != "orbslam3":
        raise ValueError(f"unknown peer {name!r}; known: {', '.join(PEERS)}")
    out = dict(metrics, trajectories=dict(metrics.get("trajectories") or {}))
    try:
        res = orbslam3.run_orbslam3(task.bag, Path(task.out_dir) / name, dataset=cfg.dataset.model_dump(),
                                    calibration=None if cfg.calibration is None else cfg.calibration.model_dump(),
                                    degradation=cfg.degradation.model_dump())
    except UserError as e:
        log.error("peer %s failed on %s: %s", name, task.bag, e)
        out["peer_errors"] = {**out.get("peer_errors", {}), name: str(e)}
        return out
    if res.ground_truth is not None and "rpe_segment_m" in metrics:
        m = evaluate(Trajectory.read_tum(res.trajectory), Trajectory.read_tum(res.ground_truth),
                     segment_m=metrics["rpe_segment_m"], mono=False, name=name).to_dict()
        out["trajectories"][name] = {**m, "fps": res.fps, "vocabulary": res.vocabulary}
    return out


def match_pictures(cfg, bag: Path, out: Path) -> dict[str, Any] | None:
    """Match pictures (and precision/matching score) of `cfg.features` on `bag` into `out`, through
    `forestslam.evaluation.matching.run_match_eval(cfg, bag, out) -> dict` when that module provides it.
    A failure here is logged, never fatal: the pictures illustrate a run, they are not the run."""
    try:
        from forestslam.evaluation import matching as match_eval
    except ImportError:
        log.warning("match pictures skipped: forestslam.evaluation.matching is not available")
        return None
    fn = getattr(match_eval, "run_match_eval", None)
    if not callable(fn):
        log.warning("match pictures skipped: forestslam.evaluation.matching has no run_match_eval(cfg, bag, out)")
        return None
    try:
        out.mkdir(parents=True, exist_ok=True)
        res = fn(cfg, bag, out)
        return dict(res) if isinstance(res, Mapping) else {"output": str(out)}
    except Exception:
        log.exception("match pictures failed for %s", bag)
        return None


def evaluate_task(task: SweepTask) -> dict[str, Any]:
    """Evaluate `kwargs['est']` (TUM) against `kwargs['gt']` (TUM); kwargs may give segment_m, mono.

    Returns `{"trajectories": {name: TrajectoryMetrics dict}}` (the metrics.json layout) and writes
    it to `<out_dir>/metrics.json`."""
    import json

    from forestslam.evaluation.trajectory import evaluate, segment_length
    from forestslam.datasets.trajectory import Trajectory
    from frontend.io import write_text_atomic

    k = task.kwargs
    gt = Trajectory.read_tum(k["gt"])
    est = Trajectory.read_tum(k["est"])
    seg = float(k["segment_m"]) if k.get("segment_m") else segment_length(gt.path_length())
    name = k.get("name", "estimate")
    m = evaluate(est, gt, segment_m=seg, mono=bool(k.get("mono", False)), name=name)
    log.info("%s: RPE median %s %%, ATE RMSE %s m", task.name, m.rpe_median_pct, m.ate_rmse_m)
    out = {"sequence": task.name, "trajectories": {name: m.to_dict()}}
    write_text_atomic(Path(task.out_dir) / "metrics.json", json.dumps(out, indent=2))
    return out


# --- execution ---------------------------------------------------------------------------------
def _tail(path: Path, n: int = LOG_TAIL_LINES) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join(lines[-n:])


def execute_task(task: SweepTask, func: Callable[[SweepTask], Mapping[str, Any]] | None = None) -> SweepResult:
    """Run one task in this process with its log going to `<out_dir>/task.log`; never raises."""
    func = func or run_pipeline_task
    out = Path(task.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / LOG_NAME
    t0 = time.perf_counter()
    root = logging.getLogger()
    handler = logging.FileHandler(log_path, mode="w", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", "%H:%M:%S"))
    handler.setLevel(logging.INFO)
    old_level = root.level
    root.addHandler(handler)
    if root.level > logging.INFO or root.level == logging.NOTSET:
        root.setLevel(logging.INFO)
    metrics, error = None, None
    try:
        with open(log_path, "a", encoding="utf-8", buffering=1) as stream, \
                contextlib.redirect_stdout(stream), contextlib.redirect_stderr(stream):
            logging.getLogger(__name__).info("task %s: params %s, out %s", task.name, task.params, out)
            try:
                result = func(task)
                metrics = dict(result) if result is not None else {}
            except Exception as e:  # a failed task is a result, not a crash of the sweep
                error = f"{type(e).__name__}: {e}"
                logging.getLogger(__name__).error("task %s failed:\n%s", task.name, traceback.format_exc())
    finally:
        root.removeHandler(handler)
        handler.close()
        root.setLevel(old_level)
    wall = time.perf_counter() - t0
    return SweepResult(name=task.name, params=dict(task.params), ok=error is None, out_dir=str(out),
                       log_path=str(log_path), metrics=metrics, error=error,
                       log_tail=_tail(log_path) if error else "", wall_s=wall)


def _gpus_per_task() -> float:
    try:
        import torch

        return 1.0 if torch.cuda.is_available() else 0.0
    except Exception:  # torch missing or broken CUDA: run on CPU
        return 0.0


def run_grid(tasks: Sequence[SweepTask], *, ray_address: str | None = None, num_cpus: int | None = None,
             func: Callable[[SweepTask], Mapping[str, Any]] | None = None, use_ray: bool = True,
             gpus_per_task: float | None = None) -> list[SweepResult]:
    """Run every task as a Ray remote task and return their results in task order.

    Local Ray by default (`num_cpus` or all cores; one GPU per task when torch sees CUDA), a cluster
    with `ray_address` (whose workers must have this package installed). A Ray instance started
    here is shut down before returning. `use_ray=False` runs the tasks one after the other in this
    process (same results, for debugging)."""
    tasks = list(tasks)
    names = [t.name for t in tasks]
    if len(set(names)) != len(names):
        raise ValueError(f"task names must be unique, got {names}")
    tasks = [replace(t, out_dir=str(Path(t.out_dir).resolve())) for t in tasks]
    if not tasks:
        return []
    if not use_ray:
        return [execute_task(t, func) for t in tasks]

    import ray

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    gpus = _gpus_per_task() if gpus_per_task is None else float(gpus_per_task)
    started = False
    if not ray.is_initialized():
        if ray_address:
            ray.init(address=ray_address, log_to_driver=False, ignore_reinit_error=True)
        else:
            ray.init(num_cpus=num_cpus or os.cpu_count() or 1, num_gpus=int(gpus > 0) if gpus else 0,
                     include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
        started = True
    try:
        remote = ray.remote(execute_task).options(num_cpus=1, num_gpus=gpus, max_retries=0)
        log.info("running %d tasks on Ray (%s, %g GPU per task)", len(tasks), ray_address or "local", gpus)
        refs = [remote.remote(t, func) for t in tasks]
        results: list[SweepResult] = []
        for t, ref in zip(tasks, refs):
            try:
                r = ray.get(ref)
            except Exception as e:  # the worker itself died (crash, out of memory): still a result
                lp = Path(t.out_dir) / LOG_NAME
                r = SweepResult(name=t.name, params=dict(t.params), ok=False, out_dir=t.out_dir, log_path=str(lp),
                                error=f"{type(e).__name__}: {e}", log_tail=_tail(lp))
            if r.ok:
                log.info("task %s done in %.1f s", r.name, r.wall_s)
            else:
                log.error("task %s failed: %s (log: %s)", r.name, r.error, r.log_path)
            results.append(r)
        return results
    finally:
        if started:
            ray.shutdown()


# --- tables ------------------------------------------------------------------------------------
def results_rows(results: Sequence[SweepResult],
                 keys: Sequence[str] = ("rpe_median_pct", "ate_rmse_m")) -> list[dict[str, Any]]:
    """One flat dict per task: name, params, ok, error, and `<trajectory>.<key>` for every trajectory
    in the task's `metrics['trajectories']`."""
    rows = []
    for r in results:
        row: dict[str, Any] = {"task": r.name, **r.params, "ok": r.ok}
        trajs = (r.metrics or {}).get("trajectories") or {}
        for tname, m in trajs.items():
            for k in keys:
                row[f"{tname}.{k}"] = (m or {}).get(k)
        row["error"] = r.error
        row["log"] = r.log_path
        rows.append(row)
    return rows


def rows_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """A markdown table over the union of the rows' keys (in first-seen order)."""
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]

    def cell(v: Any) -> str:
        if v is None:
            return "—"
        if isinstance(v, float):
            return f"{v:.3f}"
        return str(v)

    return markdown_table(cols, [[cell(r.get(c)) for c in cols] for r in rows]) + "\n"


def relocate_results(results: Sequence[SweepResult], tmp: Path, out: Path) -> list[SweepResult]:
    """The results with paths under the temporary study folder `tmp` moved to `out` (its final name)."""
    a, b = str(Path(tmp).resolve()), str(Path(out).resolve())

    def mv(p: str | None) -> str | None:
        return p if p is None or not p.startswith(a) else b + p[len(a):]

    return [replace(r, out_dir=mv(r.out_dir), log_path=mv(r.log_path)) for r in results]


def write_study(out: Path, stem: str, md: str, data: Any, results: Sequence[SweepResult],
                shown: Path | None = None) -> int:
    """Write `<stem>.md` / `<stem>.json` (tables and runs) into `out`, print them; exit code 1 if a task failed.

    `shown`: the folder name to print (the final name when `out` is a temporary folder)."""
    import json

    from frontend.io import write_text_atomic

    runs = results_table_markdown(results)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / f"{stem}.md", md + "\nRuns\n\n" + runs)
    write_text_atomic(out / f"{stem}.json", json.dumps(
        {"tables": data, "runs": [r.to_dict() for r in results]}, indent=2, default=str))
    print(md)
    print(runs, end="")
    print(f"tables: {(shown or out) / (stem + '.md')}")
    return 0 if all(r.ok for r in results) else 1


def results_table_markdown(results: Sequence[SweepResult]) -> str:
    """The sweep's results as one markdown table, failures listed below it with their log tails."""
    md = rows_markdown(results_rows(results))
    failed = [r for r in results if not r.ok]
    for r in failed:
        md += f"\nFAILED {r.name}: {r.error}\n  log: {r.log_path}\n"
        md += "".join(f"    {line}\n" for line in r.log_tail.splitlines()[-10:])
    return md


# --- study tables (ablation: Table 5.4 layout; leaderboard: BotanicGarden layout) ----------------
TRAJECTORY_ORDER = ("odometry", "ba", "slam")


def _label(trajectory: str) -> str:
    """Column or row name of a trajectory in a study table: ours, or a peer system's."""
    return PEERS.get(trajectory, f"ours {trajectory}")


def _trajectory_names(results: Sequence[SweepResult]) -> list[str]:
    names: list[str] = []
    for r in results:
        names += [n for n in ((r.metrics or {}).get("trajectories") or {}) if n not in names]
    return [n for n in TRAJECTORY_ORDER if n in names] + [n for n in names if n not in TRAJECTORY_ORDER]


def _value(r: SweepResult | None, trajectory: str, key: str) -> float | None:
    if r is None or not r.ok:
        return None
    m = ((r.metrics or {}).get("trajectories") or {}).get(trajectory) or {}
    v = m.get(key)
    return None if v is None else float(v)


def _cell(r: SweepResult | None, trajectory: str, key: str) -> str:
    if r is None:
        return ""
    if not r.ok:
        return "failed"
    v = _value(r, trajectory, key)
    return "—" if v is None else f"{v:.3f}"


def _md(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    return markdown_table(headers, rows) + "\n"


def _mean(vals: Sequence[float | None]) -> float | None:
    v = [x for x in vals if x is not None]
    return float(np.mean(v)) if v else None


def ablation_tables(results: Sequence[SweepResult], *, features: Sequence[str], blurs: Sequence[int],
                    trajectories: Sequence[str] = TRAJECTORY_ORDER) -> tuple[str, dict[str, Any]]:
    """The original's Table 5.4 layout per bag and trajectory (rows: features, columns: blur kernel
    K, cells: median RPE %), then the same for ATE RMSE; the published 1018-00 rows beside ours when
    the bag is that sequence; the mean over bags when there are several; last, the whole system in
    one ATE table (cells: odometry / BA only / full SLAM). Tasks carry params bag/features/blur.
    Trajectories that no run wrote (e.g. BA with the back end off) are left out.

    Returns (markdown, data) with data[metric][trajectory][bag][features][K] = value or None."""
    by_key = {(r.params.get("bag"), r.params.get("features"), int(r.params.get("blur", 0))): r for r in results}
    bags = list(dict.fromkeys(r.params.get("bag") for r in results))
    found = _trajectory_names(results)
    trajs = [t for t in trajectories if t in found] or found[:1] or ["odometry"]
    cols = ["features"] + [f"K={k}" for k in blurs]
    md: list[str] = []
    data: dict[str, Any] = {"trajectories": trajs, "rpe_median_pct": {}, "ate_rmse_m": {}}
    for key, title in (("rpe_median_pct", "median RPE %"), ("ate_rmse_m", "ATE RMSE m")):
        for traj in trajs:
            vals = {b: {f: {k: _value(by_key.get((b, f, k)), traj, key) for k in blurs} for f in features}
                    for b in bags}
            data[key][traj] = vals
            for bag in bags:
                rows = [[f] + [_cell(by_key.get((bag, f, k)), traj, key) for k in blurs] for f in features]
                rows += _peer_ablation_rows(by_key, bag, features, blurs, found, key, data)
                rows += _published_ablation_rows(bag, blurs) if key == "rpe_median_pct" and traj == "odometry" else []
                md.append(f"{title} by motion-blur kernel size K ({traj} trajectory) on {bag}\n\n" + _md(cols, rows))
            if len(bags) > 1:
                rows = [[f] + [_fmt(_mean([vals[b][f][k] for b in bags])) for k in blurs] for f in features]
                md.append(f"{title} by K ({traj} trajectory), mean over {len(bags)} bags\n\n" + _md(cols, rows))
    if len(trajs) > 1:
        md.append(_whole_system_table(data["ate_rmse_m"], trajs, bags, features, blurs))
    return "\n".join(md), data


def _fmt(v: float | None) -> str:
    return "—" if v is None else f"{v:.3f}"


def _peer_ablation_rows(by_key: Mapping, bag: str, features: Sequence[str], blurs: Sequence[int],
                        found: Sequence[str], key: str, data: dict[str, Any]) -> list[list[str]]:
    """A row per peer system (ORB-SLAM3), which ran once per (bag, K) beside one of the feature
    runs; its values also go to data[key][peer][bag][K]."""
    rows = []
    for peer in (p for p in PEERS if p in found):
        cells = {k: next((r for f in features if _value(r := by_key.get((bag, f, k)), peer, key) is not None), None)
                 for k in blurs}
        rows.append([PEERS[peer]] + [_cell(cells[k], peer, key) if cells[k] else "—" for k in blurs])
        data[key].setdefault(peer, {})[bag] = {k: _value(cells[k], peer, key) for k in blurs}
    return rows


def _published_ablation_rows(bag: str, blurs: Sequence[int]) -> list[list[str]]:
    from forestslam.evaluation import published

    seq = published.match_sequence(bag)
    if seq != published.ABLATION_SEQUENCE:
        return []
    return [[f"{f} (published, {seq})"] + [f"{vals[k]:.3f}" if k in vals else "" for k in blurs]
            for f, vals in published.ABLATION_RPE_MEDIAN_PCT.items()]


def _whole_system_table(ate: Mapping[str, Any], trajs: Sequence[str], bags: Sequence[str],
                        features: Sequence[str], blurs: Sequence[int]) -> str:
    """One row per (bag, features), cells 'odometry / BA / SLAM' ATE RMSE (m, 4 decimals) per K."""
    rows = []
    for bag in bags:
        for f in features:
            cells = [" / ".join("—" if (v := ate[t][bag][f][k]) is None else f"{v:.4f}" for t in trajs)
                     for k in blurs]
            rows.append([bag, f] + cells)
    return (f"ATE RMSE m of the whole system ({' / '.join(trajs)}) by K\n\n"
            + _md(["sequence", "features"] + [f"K={k}" for k in blurs], rows))


def condition_tables(results: Sequence[SweepResult], *, conditions: Sequence[str], features: Sequence[str],
                     blurs: Sequence[int]) -> tuple[str, dict[str, Any]]:
    """Forest conditions (sharp / exposure / sway / both) as rows, one table per blur kernel K:
    ATE RMSE of every trajectory and the median RPE of the last, each the mean over the seeds
    (and the worst seed), with the number of seeds that ran. Tasks carry params
    condition/seed/features/blur.

    Returns (markdown, data) with data[K][condition][features][metric] = {"mean", "max", "seeds"}."""
    trajs = _trajectory_names(results)
    metrics = [(t, "ate_rmse_m", f"{t} ATE m") for t in trajs] + \
        ([(trajs[-1], "rpe_median_pct", f"{trajs[-1]} RPE %")] if trajs else [])
    groups: dict[tuple, list[SweepResult]] = {}
    for r in results:
        key = (r.params.get("condition"), r.params.get("features"), int(r.params.get("blur", 0)))
        groups.setdefault(key, []).append(r)
    md: list[str] = []
    data: dict[str, Any] = {}
    for k in blurs:
        rows = []
        for c in conditions:
            for f in features:
                rs = groups.get((c, f, k), [])
                cells, stats = [], {}
                for traj, key, label in metrics:
                    vals = [v for v in (_value(r, traj, key) for r in rs) if v is not None]
                    stats[label] = {"mean": _mean(vals), "max": max(vals) if vals else None, "seeds": len(vals)}
                    nd = 4 if key == "ate_rmse_m" else 3
                    cells.append(f"{np.mean(vals):.{nd}f} ({max(vals):.{nd}f})" if vals else "failed")
                ok = sum(r.ok for r in rs)
                rows.append([c, f] + cells + [f"{ok}/{len(rs)}"])
                data.setdefault(str(k), {}).setdefault(c, {})[f] = stats
        md.append(f"forest conditions, motion blur K={k}: mean over seeds (worst seed)\n\n"
                  + _md(["condition", "features"] + [m[2] for m in metrics] + ["seeds ok"], rows))
    return "\n".join(md), data


def leaderboard_tables(results: Sequence[SweepResult]) -> tuple[str, dict[str, Any]]:
    """Per-sequence and average median RPE % in the BotanicGarden leaderboard layout (rows:
    sequences, columns: systems): our trajectories (odometry-only, BA-only, full SLAM), and the
    published systems for the sequences that are real BotanicGarden ones; then ATE RMSE per
    sequence. Tasks carry params `sequence` (the bag name)."""
    from forestslam.evaluation import published

    trajs = _trajectory_names(results) or ["odometry"]
    seqs = [(r.params.get("sequence") or r.name, published.match_sequence(r.params.get("sequence") or r.name), r)
            for r in results]
    systems = list(published.LEADERBOARD_RPE_MEDIAN_PCT) if any(s for _, s, _ in seqs) else []
    headers = ["sequence", "path m", "segment m"] + [_label(t) for t in trajs] + systems
    rows, data = [], {"sequences": {}, "average": {}}
    ours: dict[str, list[float | None]] = {t: [] for t in trajs}
    pub: dict[str, list[float | None]] = {s: [] for s in systems}
    for name, seq, r in seqs:
        m0 = next(iter(((r.metrics or {}).get("trajectories") or {}).values()), {}) if r.ok else {}
        length = m0.get("path_length_m")
        seg = m0.get("segment_m") or (r.metrics or {}).get("rpe_segment_m")
        row = [name + (f" ({seq})" if seq and seq not in name else ""),
               "—" if length is None else f"{length:.1f}", "—" if seg is None else f"{seg:g}"]
        row += [_cell(r, t, "rpe_median_pct") for t in trajs]
        entry = {"published_sequence": seq, "ok": r.ok, "error": r.error,
                 **{t: _value(r, t, "rpe_median_pct") for t in trajs}}
        for t in trajs:
            ours[t].append(_value(r, t, "rpe_median_pct"))
        for s in systems:
            v = published.LEADERBOARD_RPE_MEDIAN_PCT[s].get(seq) if seq else None
            row.append("" if not seq else ("failed" if v is None else f"{v:.3f}"))
            if seq:
                pub[s].append(v)
            entry[s] = v
        rows.append(row)
        data["sequences"][name] = entry
    def avg_cells(vals: list[float | None]) -> str:
        m, n = _mean(vals), sum(v is not None for v in vals)
        return "—" if m is None else f"{m:.3f}" + (f" ({n}/{len(vals)})" if n < len(vals) else "")

    matched = [k for k, (_, seq, _) in enumerate(seqs) if seq]
    all_real = len(matched) == len(seqs)
    # average over every sequence; published columns only when every sequence is a real one
    rows.append([f"average ({len(seqs)})", "", ""] + [avg_cells(ours[t]) for t in trajs]
                + [avg_cells(pub[s]) if all_real else "" for s in systems])
    data["average"] = {_label(t): _mean(ours[t]) for t in trajs}
    if matched and not all_real:   # the comparable average: ours and theirs over the same sequences
        rows.append([f"average ({len(matched)} BotanicGarden)", "", ""]
                    + [avg_cells([ours[t][k] for k in matched]) for t in trajs] + [avg_cells(pub[s]) for s in systems])
    if matched:
        data["average_botanicgarden"] = {**{_label(t): _mean([ours[t][k] for k in matched]) for t in trajs},
                                         **{s: _mean(pub[s]) for s in systems}}
    md = "Median RPE % (evo point_distance_error_ratio; 20 m segments below a 300 m path, else 100 m)\n\n"
    md += _md(headers, rows)
    if systems:
        n_pub = len({s for _, s, _ in seqs if s})
        md += (f"\nPublished columns from the BotanicGarden reference for the {n_pub} matching sequence(s); "
               "their averages as published over all seven: "
               + ", ".join(f"{s} {v:.3f}" for s, v in published.LEADERBOARD_AVERAGE_PCT.items()) + ".\n")
    ate_rows = [[name] + [_cell(r, t, "ate_rmse_m") for t in trajs] for name, _, r in seqs]
    ate_rows.append(["average"] + ["—" if (m := _mean([_value(r, t, "ate_rmse_m") for _, _, r in seqs])) is None
                                   else f"{m:.3f}" for t in trajs])
    md += "\nATE RMSE m (Umeyama SE(3); Sim(3) for monocular)\n\n" + _md(["sequence"] + [_label(t) for t in trajs],
                                                                         ate_rows)
    return md, data


def task_config(base: Mapping[str, Any], overrides: Sequence[str] = ()) -> dict[str, Any]:
    """`base` (Config dict form) with `key=value` overrides applied, validated (a bad key fails here,
    before any task starts) and returned in dict form for a `SweepTask`."""
    from forestslam.config import apply_overrides, config_from_dict

    d = apply_overrides(dict(base), list(overrides))
    return config_from_dict(d, "<sweep task config>").model_dump(mode="json")
