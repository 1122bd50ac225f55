"""`report.html`: one self-contained page per run folder (metrics, pictures, settings, timings).

Reads what the pipeline left in the run folder: `metrics.json` (keys `sequence`, `frames`,
`keyframes`, `trajectories` {name: TrajectoryMetrics dict}, `timings`, `backend`, `loop`, `map`,
`tracking`; every key optional), `config.yaml` (the resolved config) and every PNG in the folder
and its subfolders. Pictures are embedded as base64 data URIs, so the page can be mailed or
archived alone. A tiny inline script counts the images that decoded (`#img-check`), which the
browser test reads.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import logging
from pathlib import Path
from typing import Any, Mapping

from forestslam.evaluation.trajectory import table_cells
from forestslam.reporting.plots import PLOT_FILES
from forestslam.reporting.tables import ba_only_note
from frontend.io import write_text_atomic

log = logging.getLogger(__name__)

REPORT_NAME = "report.html"
MAX_IMAGES = 60

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2em auto;max-width:1200px;color:#222;padding:0 1em}
h1{margin-bottom:.2em} h2{border-bottom:1px solid #ddd;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;margin:.5em 0;font-size:.92em}
th,td{border:1px solid #ccc;padding:.3em .6em;text-align:right} th{background:#f3f3f3}
td:first-child,th:first-child{text-align:left}
.kv td{text-align:left} .muted{color:#777;font-size:.9em}
figure{display:inline-block;margin:.6em;vertical-align:top;max-width:48%}
figure img{max-width:100%;border:1px solid #ddd} figcaption{font-size:.9em;color:#444}
pre{background:#f7f7f7;border:1px solid #ddd;padding:.8em;overflow:auto;max-height:40em;font-size:.85em}
ul.notes{color:#a33;font-size:.9em}
"""

_CHECK_JS = """
window.addEventListener('load', function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) { if (imgs[i].complete && imgs[i].naturalWidth > 0) ok++; }
  var d = document.getElementById('img-check');
  d.setAttribute('data-ok', String(ok));
  d.setAttribute('data-total', String(imgs.length));
  d.textContent = ok + ' of ' + imgs.length + ' pictures rendered';
});
"""


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e5 else f"{v:.0f}"
    if isinstance(v, (list, tuple)) and len(v) > 8:
        return f"[{len(v)} values]"
    return str(v)


def _flatten(d: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out += _flatten(v, key + ".")
        else:
            out.append((key, v))
    return out


def _kv_table(d: Any) -> str:
    if not isinstance(d, Mapping) or not d:
        return '<p class="muted">none recorded</p>'
    rows = "".join(f"<tr><td>{_e(k)}</td><td>{_e(_fmt(v))}</td></tr>" for k, v in _flatten(d))
    return f'<table class="kv">{rows}</table>'


def _metrics_section(trajs: Any, columns=None) -> str:
    if not isinstance(trajs, Mapping) or not trajs:
        return '<p class="muted">no trajectory metrics (no ground truth?)</p>'
    rows = []
    for name, d in trajs.items():
        d = dict(d) if isinstance(d, Mapping) else {}
        d.setdefault("name", name)
        d["name"] = d["name"] or name
        rows.append(d)
    headers, body, notes = table_cells(rows, columns)
    head = "".join(f"<th>{_e(h)}</th>" for h in headers)
    trs = "".join("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in cells) + "</tr>" for cells in body)
    segs = sorted({d.get("segment_m") for d in rows if d.get("segment_m")})
    proto = ""
    if segs:
        proto = (f'<p class="muted">RPE: evo point_distance_error_ratio over {", ".join(f"{s:g}" for s in segs)} m '
                 f"segments (median reported, as the BotanicGarden leaderboard); ATE: translation RMSE after "
                 f"Umeyama alignment.</p>")
    note_html = ("<ul class=\"notes\">" + "".join(f"<li>{_e(n)}</li>" for n in notes) + "</ul>") if notes else ""
    return f"<table><tr>{head}</tr>{trs}</table>{proto}{note_html}"


def _caption(rel: Path) -> str:
    name = rel.name
    if name in PLOT_FILES:
        return PLOT_FILES[name]
    if name.startswith("ate_heatmap_") and name.endswith(".png"):
        return PLOT_FILES["ate_heatmap_{name}.png"].format(name=name[len("ate_heatmap_"):-4])
    return str(rel.with_suffix("")).replace("_", " ")


def find_pictures(run_dir: Path) -> list[Path]:
    """PNGs in the run folder and below (no hidden or temporary files): the known plots first, in
    report order, then the rest by path."""
    pics = [p for p in run_dir.rglob("*.png")
            if p.is_file() and not any(part.startswith(".") for part in p.relative_to(run_dir).parts)]
    order = list(PLOT_FILES)

    def key(p: Path) -> tuple:
        rel = p.relative_to(run_dir)
        n = rel.name
        if len(rel.parts) == 1:
            if n in PLOT_FILES:
                return (0, order.index(n), n)
            if n.startswith("ate_heatmap_"):
                return (0, order.index("ate_heatmap_{name}.png"), n)
        return (1, 0, str(rel))

    return sorted(pics, key=key)


def _figure(p: Path, run_dir: Path) -> str:
    data = base64.b64encode(p.read_bytes()).decode("ascii")
    rel = p.relative_to(run_dir)
    cap = _caption(rel)
    return (f'<figure><img alt="{_e(cap)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{_e(cap)} <span class=\"muted\">({_e(rel)})</span></figcaption></figure>")


def build_report_html(run_dir: str | Path) -> str:
    """The report page as a string (see module doc); missing files and keys are tolerated."""
    run = Path(run_dir)
    metrics: dict[str, Any] = {}
    problems: list[str] = []
    mpath = run / "metrics.json"
    if mpath.is_file():
        try:
            metrics = json.loads(mpath.read_text())
            if not isinstance(metrics, dict):
                problems.append("metrics.json is not a JSON object")
                metrics = {}
        except (OSError, json.JSONDecodeError) as e:
            problems.append(f"metrics.json could not be read: {e}")
    else:
        problems.append("no metrics.json in the run folder")

    seq = metrics.get("sequence") or run.name
    summary = {k: metrics.get(k) for k in ("sequence", "frames", "keyframes", "mode", "features") if k in metrics}
    if isinstance(metrics.get("tracking"), Mapping):
        summary["tracking"] = metrics["tracking"]

    pics = find_pictures(run)
    omitted = max(0, len(pics) - MAX_IMAGES)
    figs = "".join(_figure(p, run) for p in pics[:MAX_IMAGES])
    if not pics:
        figs = '<p class="muted">no pictures in the run folder</p>'
    if omitted:
        figs += f'<p class="muted">{omitted} more pictures in the folder not shown.</p>'

    cfg_path = run / "config.yaml"
    cfg = cfg_path.read_text() if cfg_path.is_file() else None

    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>Forest SLAM report: {_e(seq)}</title><style>{_CSS}</style></head><body>",
        f"<h1>Forest SLAM: {_e(seq)}</h1>",
        f'<p class="muted">run folder {_e(run.resolve())} · report written '
        f'{_e(_dt.datetime.now().isoformat(timespec="seconds"))}</p>',
    ]
    if problems:
        parts.append('<ul class="notes">' + "".join(f"<li>{_e(p)}</li>" for p in problems) + "</ul>")
    parts += [
        "<h2>Trajectory metrics</h2>", _metrics_section(metrics.get("trajectories")),
        *([f'<p class="muted">{_e(n)}</p>'] if (n := ba_only_note(metrics.get("trajectories"))) else []),
        "<h2>Run</h2>", _kv_table(summary),
        "<h2>Pictures</h2>", f"<div>{figs}</div>",
    ]
    for key, title in (("backend", "Back end"), ("loop", "Loop closure"), ("map", "Map")):
        if key in metrics:
            parts += [f"<h2>{title}</h2>", _kv_table(metrics.get(key))]
    parts += ["<h2>Timings</h2>", _kv_table(metrics.get("timings"))]
    extra = {k: v for k, v in metrics.items() if k not in {"sequence", "frames", "keyframes", "mode", "features",
                                                          "tracking", "trajectories", "timings", "backend",
                                                          "loop", "map"}}
    if extra:
        parts += ["<h2>Other</h2>", _kv_table(extra)]
    parts += ["<h2>Run settings (resolved config.yaml)</h2>",
              f"<pre>{_e(cfg)}</pre>" if cfg is not None else '<p class="muted">no config.yaml in the run folder</p>']
    parts += [f'<div id="img-check" class="muted" data-ok="0" data-total="{min(len(pics), MAX_IMAGES)}">'
              "pictures not checked (scripts off)</div>",
              f"<script>{_CHECK_JS}</script>", "</body></html>"]
    return "\n".join(parts) + "\n"


def build_compare_html(title: str, trajectories: Mapping[str, Any], pictures: list[Path], base: Path, *,
                       columns=None, notes: list[str] | None = None) -> str:
    """A self-contained page comparing trajectories: the metrics table (`columns` of it) and the
    given pictures (embedded), with free-text `notes` (what was compared, how stamps were found)."""
    figs = "".join(_figure(p, base) for p in pictures) or '<p class="muted">no pictures</p>'
    note_html = "".join(f"<li>{_e(n)}</li>" for n in notes or [])
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>Forest SLAM comparison: {_e(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>Comparison: {_e(title)}</h1>",
        f'<p class="muted">written {_e(_dt.datetime.now().isoformat(timespec="seconds"))}</p>',
        "<h2>Trajectory metrics</h2>", _metrics_section(trajectories, columns),
    ]
    if note_html:
        parts.append(f'<ul class="kv">{note_html}</ul>')
    parts += ["<h2>Pictures</h2>", f"<div>{figs}</div>",
              f'<div id="img-check" class="muted" data-ok="0" data-total="{len(pictures)}">'
              "pictures not checked (scripts off)</div>", f"<script>{_CHECK_JS}</script>", "</body></html>"]
    return "\n".join(parts) + "\n"


def write_report(run_dir: str | Path) -> Path:
    """Write `<run_dir>/report.html` (atomically) and return its path."""
    run = Path(run_dir)
    if not run.is_dir():
        raise FileNotFoundError(f"run folder not found: {run}")
    out = run / REPORT_NAME
    write_text_atomic(out, build_report_html(run))
    log.info("report: %s", out)
    return out
