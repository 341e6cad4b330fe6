"""The sweep's results file: an embedded DuckDB database, written by the driver only.

Tables (docs/sweep.md has the column list):

- ``meta``: key/value: the space file, objective, search, code version, command line.
- ``logs``: one row per log: path, role (search / validate), scenario and seed when simulated,
  the odometry source, the error when the log cannot be used.
- ``settings``: one row per setting: id, overrides (JSON), where it came from (defaults, grid,
  random, tpe), trial number.
- ``runs``: one row per (setting, log): status, error, the main figures as columns, every figure
  of metrics.json as JSON, NEES, run time, task time, worker, code version.
- ``aggregates``: one row per (setting, role): the objective, constraint check, spread over logs.

Each finished task is one transaction (its run row and its setting's aggregate row), so an
interrupted sweep leaves whole rows only and ``--resume`` continues from them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import duckdb
import numpy as np

from gvio.app.sweep.space import Constraint, Objective

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key VARCHAR PRIMARY KEY, value VARCHAR);
CREATE TABLE IF NOT EXISTS logs (
    log_id VARCHAR PRIMARY KEY, path VARCHAR, role VARCHAR, scenario VARCHAR, seed INTEGER,
    odom_source VARCHAR, error VARCHAR);
CREATE TABLE IF NOT EXISTS settings (
    setting_id VARCHAR PRIMARY KEY, overrides JSON, origin VARCHAR, trial INTEGER);
CREATE TABLE IF NOT EXISTS runs (
    setting_id VARCHAR, log_id VARCHAR, role VARCHAR, status VARCHAR, error VARCHAR,
    ape_global_rmse_m DOUBLE, ape_global_horizontal_rmse_m DOUBLE, ape_global_max_m DOUBLE,
    ape_global_smoothed_rmse_m DOUBLE, gnss_available_rate_pct DOUBLE,
    vio_collapses_detected INTEGER, mode_changes INTEGER, time_to_first_global_pose_s DOUBLE,
    nees_mean DOUBLE, nees_in_bounds_pct DOUBLE, objective_value DOUBLE,
    run_time_s DOUBLE, task_time_s DOUBLE, driver_time_s DOUBLE, worker VARCHAR,
    gvio_version VARCHAR, gvio_commit VARCHAR, finished_at TIMESTAMP DEFAULT current_timestamp,
    metrics JSON, nees_series JSON,
    PRIMARY KEY (setting_id, log_id));
CREATE TABLE IF NOT EXISTS aggregates (
    setting_id VARCHAR, role VARCHAR, n_logs INTEGER, n_ok INTEGER, n_failed INTEGER,
    objective DOUBLE, feasible BOOLEAN, obj_mean DOUBLE, obj_median DOUBLE, obj_p90 DOUBLE,
    obj_p95 DOUBLE, obj_max DOUBLE, obj_min DOUBLE, obj_std DOUBLE,
    rmse_mean_m DOUBLE, rmse_p95_m DOUBLE, rmse_max_m DOUBLE,
    nees_mean DOUBLE, nees_in_bounds_pct DOUBLE, anees_in_bounds_pct DOUBLE,
    PRIMARY KEY (setting_id, role));
"""

#: column <- dotted metrics.json path
MAIN_FIGURES = {
    "ape_global_rmse_m": "ape_global.rmse_m",
    "ape_global_horizontal_rmse_m": "ape_global.horizontal_rmse_m",
    "ape_global_max_m": "ape_global.max_m",
    "ape_global_smoothed_rmse_m": "ape_global_smoothed.rmse_m",
    "gnss_available_rate_pct": "gnss_available_rate_pct",
    "vio_collapses_detected": "vio_collapses_detected",
    "mode_changes": "mode_changes",
    "time_to_first_global_pose_s": "time_to_first_global_pose_s",
}


def figure(metrics: dict | None, dotted: str) -> float | None:
    """A number at a dotted path of a metrics dict (``nees.mean`` reads the sweep's NEES), or None."""
    node: Any = metrics
    for k in dotted.split("."):
        if not isinstance(node, dict) or k not in node:
            return None
        node = node[k]
    if isinstance(node, bool):
        return float(node)
    if isinstance(node, (int, float)) and math.isfinite(node):
        return float(node)
    return None


def aggregate(values: Iterable[float], agg: str) -> float | None:
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if a.size == 0:
        return None
    return float(
        {
            "mean": np.mean,
            "median": np.median,
            "p90": lambda x: np.percentile(x, 90),
            "p95": lambda x: np.percentile(x, 95),
            "max": np.max,
            "min": np.min,
        }[agg](a)
    )


class SweepDB:
    def __init__(self, path: str | Path, read_only: bool = False):
        self.path = Path(path)
        self.con = duckdb.connect(str(self.path), read_only=read_only)
        if not read_only:
            self.con.execute(SCHEMA)

    def close(self) -> None:
        self.con.close()

    # ---- meta, logs, settings -------------------------------------------------------------
    def set_meta(self, **kv: Any) -> None:
        with self.transaction():
            for k, v in kv.items():
                self.con.execute(
                    "INSERT OR REPLACE INTO meta VALUES (?, ?)", [k, v if isinstance(v, str) else json.dumps(v)]
                )

    def meta(self) -> dict[str, str]:
        return dict(self.con.execute("SELECT key, value FROM meta").fetchall())

    def add_log(self, log_id: str, path: str, role: str, scenario: str | None = None, seed: int | None = None) -> None:
        self.con.execute(
            "INSERT INTO logs (log_id, path, role, scenario, seed) VALUES (?, ?, ?, ?, ?) ON CONFLICT DO NOTHING",
            [log_id, path, role, scenario, seed],
        )

    def set_log_prepared(self, log_id: str, odom_source: str | None, error: str | None) -> None:
        self.con.execute("UPDATE logs SET odom_source = ?, error = ? WHERE log_id = ?", [odom_source, error, log_id])

    def add_setting(self, setting_id: str, overrides: dict, origin: str, trial: int | None = None) -> None:
        self.con.execute(
            "INSERT INTO settings VALUES (?, ?, ?, ?) ON CONFLICT DO NOTHING",
            [setting_id, json.dumps(overrides, sort_keys=True), origin, trial],
        )

    def settings(self) -> dict[str, dict]:
        rows = self.con.execute(
            "SELECT setting_id, overrides, origin, trial FROM settings ORDER BY trial NULLS FIRST"
        ).fetchall()
        return {r[0]: {"overrides": json.loads(r[1]), "origin": r[2], "trial": r[3]} for r in rows}

    def done(self) -> set[tuple[str, str]]:
        return set(self.con.execute("SELECT setting_id, log_id FROM runs").fetchall())

    def transaction(self):
        return _Transaction(self.con)

    # ---- results --------------------------------------------------------------------------
    def write_run(
        self,
        setting_id: str,
        log_id: str,
        role: str,
        result: dict,
        objective: Objective,
        code_version: tuple[str, str | None],
        driver_time_s: float | None = None,
    ) -> None:
        m = result.get("metrics") if result.get("ok") else None
        nees = result.get("nees") or {}
        row = {
            "setting_id": setting_id,
            "log_id": log_id,
            "role": role,
            "status": "ok" if result.get("ok") else "failed",
            "error": result.get("error"),
            **{col: figure(m, path) for col, path in MAIN_FIGURES.items()},
            "nees_mean": nees.get("mean"),
            "nees_in_bounds_pct": nees.get("in_bounds_pct"),
            "objective_value": figure(_with_nees(m, nees), objective.metric),
            "run_time_s": figure(m, "run_time_s"),
            "task_time_s": result.get("task_time_s"),
            "driver_time_s": driver_time_s,
            "worker": result.get("worker"),
            "gvio_version": result.get("gvio_version") or code_version[0],
            "gvio_commit": result.get("gvio_commit") or code_version[1],
            "metrics": json.dumps(m) if m is not None else None,
            "nees_series": json.dumps(nees.get("series_1hz")) if nees.get("series_1hz") else None,
        }
        cols = ", ".join(row)
        marks = ", ".join("?" for _ in row)
        self.con.execute(f"INSERT OR REPLACE INTO runs ({cols}) VALUES ({marks})", list(row.values()))

    def update_aggregate(self, setting_id: str, role: str, objective: Objective, constraints: list[Constraint]) -> dict:
        rows = self.con.execute(
            "SELECT status, metrics, nees_mean, nees_in_bounds_pct, nees_series FROM runs "
            "WHERE setting_id = ? AND role = ?",
            [setting_id, role],
        ).fetchall()
        ok = [(json.loads(r[1]), r[2], r[3], r[4]) for r in rows if r[0] == "ok" and r[1] is not None]
        nees = [{"mean": r[1], "in_bounds_pct": r[2]} for r in ok]
        obj_vals = [figure(_with_nees(m, n), objective.metric) for (m, *_), n in zip(ok, nees)]
        rmse = [figure(m, "ape_global.rmse_m") for m, *_ in ok]
        n_failed = sum(r[0] != "ok" for r in rows)
        feasible = n_failed == 0 and all(
            c.holds(aggregate([figure(_with_nees(m, n), c.metric) for (m, *_), n in zip(ok, nees)], c.agg))
            for c in constraints
        )
        obj = aggregate(obj_vals, objective.agg)
        if n_failed:  # a setting that breaks a log is never best: its objective cannot be compared
            obj = None
        agg = {
            "setting_id": setting_id,
            "role": role,
            "n_logs": len(rows),
            "n_ok": len(ok),
            "n_failed": n_failed,
            "objective": obj,
            "feasible": feasible,
            **{f"obj_{a}": aggregate(obj_vals, a) for a in ("mean", "median", "p90", "p95", "max", "min")},
            "obj_std": float(np.std([v for v in obj_vals if v is not None]))
            if any(v is not None for v in obj_vals)
            else None,
            "rmse_mean_m": aggregate(rmse, "mean"),
            "rmse_p95_m": aggregate(rmse, "p95"),
            "rmse_max_m": aggregate(rmse, "max"),
            "nees_mean": aggregate([r[1] for r in ok], "mean"),
            "nees_in_bounds_pct": aggregate([r[2] for r in ok], "mean"),
            "anees_in_bounds_pct": anees_in_bounds_pct([json.loads(r[3]) for r in ok if r[3]]),
        }
        cols = ", ".join(agg)
        marks = ", ".join("?" for _ in agg)
        self.con.execute(f"INSERT OR REPLACE INTO aggregates ({cols}) VALUES ({marks})", list(agg.values()))
        return agg

    def export(self, out_dir: str | Path, fmt: str = "parquet") -> list[Path]:
        """Every table to ``out_dir``/<table>.parquet (or .csv)."""
        directory = Path(out_dir)
        directory.mkdir(parents=True, exist_ok=True)
        written = []
        for table in ("meta", "logs", "settings", "runs", "aggregates"):
            p = directory / f"{table}.{fmt}"
            opts = "(FORMAT parquet)" if fmt == "parquet" else "(HEADER, DELIMITER ',')"
            self.con.execute(f"COPY {table} TO '{p}' {opts}")
            written.append(p)
        return written


def _with_nees(metrics: dict | None, nees: dict | None) -> dict | None:
    """The metrics with the sweep's NEES under ``nees`` (so ``nees.mean`` can be an objective)."""
    if metrics is None:
        return None
    return metrics | {"nees": {"mean": (nees or {}).get("mean"), "in_bounds_pct": (nees or {}).get("in_bounds_pct")}}


def anees_in_bounds_pct(series: list[list[list[float]]], confidence: float = 0.95) -> float | None:
    """Share of the seconds where the NEES averaged over the logs lies in its chi-square bounds.

    With N logs (seeds), N x ANEES at one epoch is chi-square with 3N degrees of freedom for a
    consistent covariance (Bar-Shalom's ANEES test); only seconds every log has are used.
    """
    if len(series) < 2:
        return None
    from scipy.stats import chi2

    maps = [{int(t): v for t, v in s} for s in series]
    common = set(maps[0]).intersection(*maps[1:])
    if not common:
        return None
    n = len(maps)
    lo, hi = chi2.ppf([(1 - confidence) / 2, (1 + confidence) / 2], 3 * n) / n
    anees = np.array([np.mean([m[t] for m in maps]) for t in sorted(common)])
    return float(100.0 * np.mean((anees >= lo) & (anees <= hi)))


class _Transaction:
    def __init__(self, con):
        self.con = con

    def __enter__(self):
        self.con.execute("BEGIN TRANSACTION")
        return self.con

    def __exit__(self, exc_type, exc, tb):
        self.con.execute("ROLLBACK" if exc_type else "COMMIT")
        return False
