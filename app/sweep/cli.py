"""``gvio sweep``: tune and evaluate the estimator over many logs on Ray (docs/sweep.md).

::

    gvio sweep LOGS... --space space.yaml --out sweep.duckdb [--objective ape_global.rmse_m:mean]
               [--search grid|random|tpe] [--trials N] [--validate LOGS...] [--address ADDR]
               [--resume] [--jobs N]
    gvio sweep --simulate urban_canyon --seeds 1-10 --validate-seeds 11-20 --space ... --out ...
    gvio sweep report sweep.duckdb [--html report.html]
    gvio sweep export sweep.duckdb DIR [--format parquet|csv]
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from gvio.app.errors import UserError

HELP = "tune and evaluate settings over many logs on Ray (grid, random, TPE); report, best.yaml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "logs",
        nargs="*",
        metavar="LOGS",
        help="logs to search on (MCAP / ROS 2 bag, on a path every worker sees); "
        "or 'report DB' / 'export DB OUT' for the results of a sweep",
    )
    p.add_argument("--space", help="search space YAML (configuration keys -> values; docs/sweep.md)")
    p.add_argument("--out", help="results database (DuckDB file), e.g. sweep.duckdb")
    p.add_argument(
        "--objective",
        default=None,
        help="metrics.json figure and aggregate over the logs (mean, median, p90, p95, max, min); "
        "default from the space file, else ape_global.rmse_m:mean",
    )
    p.add_argument("--maximize", action="store_true", help="maximise the objective (default: minimise)")
    p.add_argument(
        "--constraint",
        action="append",
        default=[],
        metavar="EXPR",
        help="e.g. 'gnss_available_rate_pct:min >= 80' (repeatable; adds to the space file's)",
    )
    p.add_argument("--search", choices=("grid", "random", "tpe"), default="grid", help="search strategy")
    p.add_argument("--trials", type=int, default=20, help="settings tried by random / tpe (default 20)")
    p.add_argument("--validate", nargs="+", default=[], metavar="LOG", help="logs not used for the search")
    p.add_argument(
        "--validate-top", type=int, default=3, help="best settings run on the validation logs, with the defaults"
    )
    p.add_argument("--simulate", metavar="SCENARIO", help="search on simulated drives of this scenario")
    p.add_argument("--seeds", default="1-10", help="seeds of --simulate, e.g. 1-20 or 1,4,7 (default 1-10)")
    p.add_argument("--validate-seeds", default=None, help="seeds of --simulate for validation, e.g. 11-20")
    p.add_argument("--duration", type=float, default=None, help="simulated drive length (s; default the scenario's)")
    p.add_argument("--log-dir", default=None, help="where simulated logs go (default: next to --out, <out>.logs/)")
    p.add_argument("--address", default=None, help="Ray cluster to join (e.g. 10.0.0.5:6379); default: this machine")
    p.add_argument("--jobs", type=int, default=None, help="parallel runs (local: Ray CPUs; default all cores)")
    p.add_argument("--resume", action="store_true", help="continue the sweep in --out, skipping what is done")
    p.add_argument("--max-retries", type=int, default=3, help="retries of a task whose worker died")
    p.add_argument("--seed", type=int, default=0, help="seed of the random / TPE sampler")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--html", default=None, help="report: HTML page to write (default <db>.report/report.html)")
    p.add_argument("--report-dir", default=None, help="report: folder for best.yaml and the plots")
    p.add_argument("--format", choices=("parquet", "csv"), default="parquet", help="export: file format")


def parse_seeds(text: str) -> list[int]:
    seeds: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                seeds.extend(range(a, b + 1))
            elif part:
                seeds.append(int(part))
    except ValueError:
        raise UserError(f"--seeds {text!r}: expected e.g. 1-20 or 1,4,7") from None
    if not seeds:
        raise UserError(f"--seeds {text!r}: no seeds")
    return seeds


#: what ``gvio sweep`` needs beyond gvio's own dependencies (the ``sweep`` extra)
SWEEP_MODULES = ("ray", "duckdb", "optuna")


def main(args: argparse.Namespace) -> int:
    try:
        return _main(args)
    except ModuleNotFoundError as e:
        if e.name and e.name.split(".")[0] in SWEEP_MODULES:
            raise UserError(
                f"gvio sweep needs {e.name.split('.')[0]}, which is not installed: pip install 'gvio[sweep]' "
                "(from a checkout: pip install '.[sweep]')"
            ) from None
        raise


def _main(args: argparse.Namespace) -> int:
    if args.logs and args.logs[0] == "report":
        if len(args.logs) != 2:
            raise UserError("usage: gvio sweep report sweep.duckdb [--html report.html]")
        from gvio.app.sweep.report import write_report

        out = write_report(args.logs[1], html=args.html, out_dir=args.report_dir)
        print(out.summary_text)
        return 0
    if args.logs and args.logs[0] == "export":
        if len(args.logs) != 3:
            raise UserError("usage: gvio sweep export sweep.duckdb OUT_DIR [--format parquet|csv]")
        from gvio.app.sweep.db import SweepDB

        db_path = Path(args.logs[1])
        if not db_path.exists():
            raise UserError(f"{db_path}: no such sweep database")
        db = SweepDB(db_path, read_only=True)
        try:
            for p in db.export(args.logs[2], fmt=args.format):
                print(p)
        finally:
            db.close()
        return 0
    return _sweep(args)


def _sweep(args: argparse.Namespace) -> int:
    from gvio.app.sweep.driver import LogSpec, SweepPlan, run_sweep
    from gvio.app.sweep.space import Constraint, Objective, load_space

    if not args.space or not args.out:
        raise UserError("gvio sweep needs --space space.yaml and --out sweep.duckdb")
    space = load_space(args.space)  # refuses an unknown key or a value out of range, before any work
    objective = (
        Objective.parse(args.objective, args.maximize)
        if args.objective
        else (space.objective or Objective.parse("ape_global.rmse_m:mean"))
    )
    if args.maximize and not objective.maximize:
        objective = Objective(objective.metric, objective.agg, True)
    constraints = list(space.constraints) + [Constraint.parse(c) for c in args.constraint]
    logs: list[LogSpec] = []
    for role, paths in (("search", args.logs), ("validate", args.validate)):
        for path in paths:
            p = Path(path).resolve()
            logs.append(LogSpec(str(p), str(p), role))  # a missing log becomes a failed row, not an abort
    if args.simulate:
        log_dir = Path(args.log_dir or f"{Path(args.out).resolve()}.logs").resolve()
        for role, text in (("search", args.seeds), ("validate", args.validate_seeds)):
            for seed in parse_seeds(text) if text else []:
                name = f"{args.simulate}_seed{seed}" + (f"_{args.duration:g}s" if args.duration else "")
                logs.append(
                    LogSpec(f"sim:{name}", str(log_dir / f"{name}.mcap"), role, args.simulate, seed, args.duration)
                )
    elif args.validate_seeds:
        raise UserError("--validate-seeds needs --simulate SCENARIO")
    if not any(lg.role == "search" for lg in logs):
        raise UserError("no logs to search on: give LOGS or --simulate SCENARIO --seeds ...")
    ids = [lg.log_id for lg in logs]
    if len(set(ids)) != len(ids):
        raise UserError("a log is given twice (or both for search and validation)")
    plan = SweepPlan(
        logs=logs,
        space=space,
        objective=objective,
        constraints=constraints,
        search=args.search,
        trials=args.trials,
        validate_top=args.validate_top,
        max_retries=args.max_retries,
        sampler_seed=args.seed,
    )
    try:
        summary = run_sweep(
            plan,
            args.out,
            address=args.address,
            jobs=args.jobs,
            resume=args.resume,
            progress=not args.no_progress,
            verbose=getattr(args, "verbose", False),
            command_line=shlex.join(sys.argv),
        )
    except KeyboardInterrupt:
        print(f"gvio sweep: interrupted; {args.out} holds every finished run: --resume continues", file=sys.stderr)
        return 130
    print(
        f"gvio sweep: {summary.rows_written} runs written ({summary.rows_failed} failed, "
        f"{summary.rows_skipped} already done) in {summary.wall_s:.1f} s -> {args.out}"
    )
    if summary.db_write_s:
        ms = 1e3 * sum(summary.db_write_s) / len(summary.db_write_s)
        print(f"  driver: {ms:.1f} ms per database transaction (mean over {len(summary.db_write_s)})")
    print(f"  gvio sweep report {args.out}   # tables, plots, best.yaml")
    return 0
