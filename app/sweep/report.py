"""``gvio sweep report DB``: the best settings against the defaults, per-parameter plots,
the logs where the best setting is worst, the validation logs, and ``best.yaml``."""

from __future__ import annotations

import html as html_lib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from gvio.app.errors import UserError
from gvio.app.sweep.db import SweepDB
from gvio.app.sweep.space import overrides_to_tree

TOP = 10


@dataclass
class Report:
    best_id: str | None
    best_overrides: dict
    best_yaml: Path | None
    html: Path
    summary_text: str
    validation_beats_defaults: bool | None = None
    tables: dict[str, list[dict]] = field(default_factory=dict)


def _fmt(v, nd=3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def _rows(con, sql: str, params=()) -> list[dict]:
    cur = con.execute(sql, list(params))
    cols = [d[0] for d in cur.description]
    return [dict(zip(cols, r)) for r in cur.fetchall()]


def write_report(db_path: str | Path, html: str | Path | None = None, out_dir: str | Path | None = None) -> Report:
    db_path = Path(db_path)
    if not db_path.exists():
        raise UserError(f"{db_path}: no such sweep database")
    db = SweepDB(db_path, read_only=True)
    try:
        return _report(db, db_path, html, out_dir)
    finally:
        db.close()


def _report(db: SweepDB, db_path: Path, html, out_dir) -> Report:
    con = db.con
    meta = db.meta()
    objective = meta.get("objective", "?")
    maximize = "(maximised)" in objective
    out_dir = Path(out_dir) if out_dir else db_path.with_suffix(".report")
    out_dir.mkdir(parents=True, exist_ok=True)
    html_path = Path(html) if html else out_dir / "report.html"
    settings = db.settings()
    order = "DESC" if maximize else "ASC"
    agg = _rows(
        con,
        f"SELECT * FROM aggregates WHERE role = 'search' ORDER BY (feasible AND objective IS NOT NULL) DESC, "
        f"objective {order} NULLS LAST, setting_id",
    )
    ranked = [a for a in agg if a["feasible"] and a["objective"] is not None]
    defaults = next((a for a in agg if a["setting_id"] == "defaults"), None)
    best = ranked[0] if ranked else None
    # the best setting other than the defaults: what the validation logs test
    tuned = next((a for a in ranked if a["setting_id"] != "defaults"), None)
    lines = [f"sweep {db_path}: objective {objective}, {len(settings)} settings, search {meta.get('search', '?')}"]
    counts = con.execute("SELECT role, status, count(*) FROM runs GROUP BY ALL ORDER BY ALL").fetchall()
    lines.append("  runs: " + ", ".join(f"{r} {s} {n}" for r, s, n in counts))

    # best settings against the defaults
    top = []
    for a in ranked[:TOP] + ([defaults] if defaults and defaults not in ranked[:TOP] else []):
        d = defaults["objective"] if defaults and defaults["objective"] is not None else None
        top.append(
            a
            | {
                "overrides": settings.get(a["setting_id"], {}).get("overrides", {}),
                "vs_defaults": (a["objective"] - d) if d is not None and a["objective"] is not None else None,
            }
        )
    lines.append(
        f"  {'setting':<12} {'objective':>9} {'vs dflt':>8} {'median':>8} {'p90':>8} {'max':>8} {'std':>7} "
        "ok/failed  overrides"
    )
    for a in top:
        lines.append(
            f"  {a['setting_id']:<12} {_fmt(a['objective']):>9} {_fmt(a['vs_defaults']):>8} {_fmt(a['obj_median']):>8} "
            f"{_fmt(a['obj_p90']):>8} {_fmt(a['obj_max']):>8} {_fmt(a['obj_std']):>7} {a['n_ok']}/{a['n_failed']}  "
            f"{json.dumps(a['overrides'], sort_keys=True)}"
        )
    failed_settings = [a for a in agg if a["n_failed"]]
    if failed_settings:
        lines.append(f"  {len(failed_settings)} setting(s) with failed runs (never best); reasons:")
        for r in _rows(
            con,
            "SELECT log_id, any_value(error) AS error, count(*) AS n FROM runs WHERE status = 'failed' GROUP BY log_id",
        ):
            lines.append(f"    {r['log_id']}: {r['n']} failed: {r['error']}")

    # logs where the best setting is worst
    worst = []
    if best:
        worst = _rows(
            con,
            f"SELECT b.log_id, b.objective_value AS best, d.objective_value AS defaults, "
            f"b.objective_value - d.objective_value AS delta FROM runs b LEFT JOIN runs d "
            f"ON d.log_id = b.log_id AND d.setting_id = 'defaults' WHERE b.setting_id = ? AND b.role = 'search' "
            f"ORDER BY b.objective_value {'ASC' if maximize else 'DESC'} NULLS FIRST LIMIT 5",
            [best["setting_id"]],
        )
        lines.append(
            f"  logs where the best setting ({best['setting_id']}) is worst (its value, the defaults', delta):"
        )
        for w in worst:
            lines.append(f"    {w['log_id']}: {_fmt(w['best'])}  {_fmt(w['defaults'])}  {_fmt(w['delta'])}")

    # Monte Carlo / consistency figures, search and validation
    mc = _rows(
        con,
        "SELECT setting_id, role, n_ok, rmse_mean_m, rmse_p95_m, rmse_max_m, nees_mean, nees_in_bounds_pct, "
        "anees_in_bounds_pct, objective FROM aggregates WHERE setting_id IN (?, ?, 'defaults') "
        "ORDER BY role, setting_id",
        [best["setting_id"] if best else "defaults", tuned["setting_id"] if tuned else "defaults"],
    )
    lines.append("  RMSE over logs (mean / p95 / worst m), NEES (mean; % in 95 % chi2(3) bounds; ANEES % in bounds):")
    for r in mc:
        lines.append(
            f"    {r['role']:<8} {r['setting_id']:<12} {_fmt(r['rmse_mean_m'])} / {_fmt(r['rmse_p95_m'])} / "
            f"{_fmt(r['rmse_max_m'])}   NEES {_fmt(r['nees_mean'], 2)}; {_fmt(r['nees_in_bounds_pct'], 1)}; "
            f"{_fmt(r['anees_in_bounds_pct'], 1)}{'' if r['anees_in_bounds_pct'] is None else ' %'}   (n {r['n_ok']})"
        )

    # validation
    val = _rows(con, f"SELECT * FROM aggregates WHERE role = 'validate' ORDER BY objective {order} NULLS LAST")
    beats = None
    if val:
        vd = next((v for v in val if v["setting_id"] == "defaults"), None)
        vb = next((v for v in val if tuned and v["setting_id"] == tuned["setting_id"]), None)
        lines.append("  validation logs (not used for the search):")
        for v in val:
            lines.append(
                f"    {v['setting_id']:<12} objective {_fmt(v['objective'])} "
                f"(search {_fmt(_search_obj(agg, v['setting_id']))})"
                f"  median {_fmt(v['obj_median'])} max {_fmt(v['obj_max'])}  ok/failed {v['n_ok']}/{v['n_failed']}"
            )
        if vd and vb and vd["objective"] is not None and vb["objective"] is not None:
            beats = vb["objective"] > vd["objective"] if maximize else vb["objective"] < vd["objective"]
            lines.append(
                f"  best tuned setting {vb['setting_id']} on the validation logs: {_fmt(vb['objective'])} "
                f"against the defaults' "
                f"{_fmt(vd['objective'])}: {'beats' if beats else 'does NOT beat'} the defaults"
            )

    # best.yaml
    best_yaml = None
    best_overrides = settings[best["setting_id"]]["overrides"] if best else {}
    if best:
        best_yaml = out_dir / "best.yaml"
        best_yaml.write_text(
            f"# gvio sweep {db_path.name}: best setting {best['setting_id']}, {objective} = {best['objective']:.6g}\n"
            f"# gvio run LOG --config {best_yaml.name}\n"
            + yaml.safe_dump(overrides_to_tree(best_overrides), sort_keys=True)
        )
        lines.append(f"  best.yaml: {best_yaml}  (gvio run LOG --config {best_yaml})")

    plots = _plots(con, settings, agg, defaults, out_dir, objective)
    _write_html(html_path, lines, top, worst, val, mc, plots, objective)
    lines.append(f"  report: {html_path}" + (f" ({len(plots)} plots)" if plots else " (no matplotlib: no plots)"))
    return Report(
        best["setting_id"] if best else None,
        best_overrides,
        best_yaml,
        html_path,
        "\n".join(lines),
        beats,
        {"top": top, "worst": worst, "validate": val, "monte_carlo": mc},
    )


def _search_obj(agg: list[dict], sid: str):
    return next((a["objective"] for a in agg if a["setting_id"] == sid), None)


def _plots(con, settings: dict, agg: list[dict], defaults, out_dir: Path, objective: str) -> list[Path]:
    """Per parameter: each setting's objective (and its per-log values) against the parameter's value."""
    try:
        os.environ.setdefault("MPLBACKEND", "Agg")
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    keys = sorted({k for s in settings.values() for k in s["overrides"]})
    per_log = {}
    for sid, v in con.execute("SELECT setting_id, objective_value FROM runs WHERE role = 'search'").fetchall():
        per_log.setdefault(sid, []).append(v)
    out = []
    for key in keys:
        xs, ys, lx, ly = [], [], [], []
        for a in agg:
            ov = settings.get(a["setting_id"], {}).get("overrides", {})
            if key not in ov or not isinstance(ov[key], (int, float)) or a["objective"] is None:
                continue
            xs.append(float(ov[key]))
            ys.append(a["objective"])
            for v in per_log.get(a["setting_id"], []):
                if v is not None:
                    lx.append(float(ov[key]))
                    ly.append(v)
        if not xs:
            continue
        fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
        ax.scatter(lx, ly, s=8, alpha=0.25, color="grey", label="per log")
        ax.scatter(xs, ys, s=28, color="C0", label="setting (aggregate)")
        if defaults and defaults["objective"] is not None:
            ax.axhline(defaults["objective"], color="C3", ls="--", lw=1, label="defaults")
        ax.set_xlabel(key)
        ax.set_ylabel(objective)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = out_dir / f"param_{key.replace('.', '_')}.png"
        fig.savefig(p)
        plt.close(fig)
        out.append(p)
    return out


def _cell(v) -> str:
    return json.dumps(v, sort_keys=True) if isinstance(v, dict) else _fmt(v)


def _table(rows: list[dict], cols: list[str]) -> str:
    if not rows:
        return "<p>none</p>"
    head = "".join(f"<th>{html_lib.escape(c)}</th>" for c in cols)
    body = "".join(
        "<tr>" + "".join(f"<td>{html_lib.escape(_cell(r.get(c)))}</td>" for c in cols) + "</tr>" for r in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def _write_html(path: Path, lines, top, worst, val, mc, plots, objective) -> None:
    rel = [os.path.relpath(p, path.parent) for p in plots]
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>gvio sweep report</title>",
        "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse;margin:1em 0}"
        "td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px}th{background:#eee}</style></head><body>",
        f"<h1>gvio sweep report</h1><p>objective: <b>{html_lib.escape(objective)}</b></p>",
        "<h2>Best settings against the defaults (search logs)</h2>",
        _table(
            top,
            [
                "setting_id",
                "objective",
                "vs_defaults",
                "obj_median",
                "obj_p90",
                "obj_max",
                "obj_std",
                "n_ok",
                "n_failed",
                "overrides",
            ],
        ),
        "<h2>Logs where the best setting is worst</h2>",
        _table(worst, ["log_id", "best", "defaults", "delta"]),
        "<h2>RMSE over logs and covariance consistency (NEES)</h2>",
        _table(
            mc,
            [
                "role",
                "setting_id",
                "n_ok",
                "rmse_mean_m",
                "rmse_p95_m",
                "rmse_max_m",
                "nees_mean",
                "nees_in_bounds_pct",
                "anees_in_bounds_pct",
            ],
        ),
        "<h2>Validation logs</h2>",
        _table(val, ["setting_id", "objective", "obj_median", "obj_p90", "obj_max", "n_ok", "n_failed"]),
        "<h2>Objective against each parameter</h2>",
        "".join(f"<img src='{html_lib.escape(r)}' style='max-width:48%'>" for r in rel) or "<p>no plots</p>",
        "<h2>Summary</h2><pre>" + html_lib.escape("\n".join(lines)) + "</pre></body></html>",
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(parts))
