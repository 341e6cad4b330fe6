"""Benchmarks of ``gvio sweep`` (docs/sweep.md): worker scaling, Ray's overhead per task, a
4-log x 16-setting sweep, and the gating sweep on urban_canyon with validation seeds.

    python benchmarks/bench_sweep.py scaling  --log /tmp/cmp/logs/urban_canyon_odom.mcap --tasks 4
    python benchmarks/bench_sweep.py overhead --log /tmp/cmp/logs/urban_loop_odom.mcap
    python benchmarks/bench_sweep.py grid4x16 --logs A.mcap B.mcap C.mcap D.mcap --out /tmp/x/g.duckdb
    python benchmarks/bench_sweep.py gating   --out /tmp/x/gating.duckdb --seeds 1-10 --validate-seeds 11-20

Each prints its figures and the load average of the machine before and after (it is shared).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _ray(cpus: int):
    import ray

    ray.init(num_cpus=cpus, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False)
    return ray


def _fuse_batch(ray, fuse, log: str, prepared, n_tasks: int, inflight: int) -> tuple[float, list[dict]]:
    """``n_tasks`` fusions of ``log`` with at most ``inflight`` at once; wall time and results."""
    t0 = time.perf_counter()
    pending, results, submitted = {}, [], 0
    while submitted < n_tasks or pending:
        while submitted < n_tasks and len(pending) < inflight:
            pending[fuse.remote(log, {}, prepared)] = time.perf_counter()
            submitted += 1
        ready, _ = ray.wait(list(pending), num_returns=1)
        for r in ready:
            t_sub = pending.pop(r)
            res = ray.get(r)
            res["driver_time_s"] = time.perf_counter() - t_sub
            results.append(res)
    return time.perf_counter() - t0, results


def scaling(args) -> dict:
    from gvio.app.sweep.driver import _remote
    from gvio.app.sweep.task import prepare_odometry

    load0 = _load()
    ray = _ray(2)
    fuse = _remote("fuse")
    prepared = prepare_odometry(args.log)
    _fuse_batch(ray, fuse, args.log, prepared, 2, 2)  # warm both workers (imports, gtsam)
    t1, r1 = _fuse_batch(ray, fuse, args.log, prepared, args.tasks, 1)
    t2, r2 = _fuse_batch(ray, fuse, args.log, prepared, args.tasks, 2)
    ray.shutdown()
    out = {
        "log": args.log,
        "tasks": args.tasks,
        "wall_1_worker_s": t1,
        "wall_2_workers_s": t2,
        "throughput_ratio": t1 / t2,
        "task_time_1_worker_s": statistics.mean(r["task_time_s"] for r in r1),
        "task_time_2_workers_s": statistics.mean(r["task_time_s"] for r in r2),
        "run_cpu_s": statistics.mean(r["metrics"]["run_cpu_s"] for r in r1 + r2),
        "load_before": load0,
        "load_after": _load(),
    }
    print(json.dumps(out, indent=2))
    return out


def overhead(args) -> dict:
    from gvio.app.sweep.driver import _remote
    from gvio.app.sweep.task import prepare_odometry

    load0 = _load()
    ray = _ray(2)

    @ray.remote(num_cpus=1)
    def noop(x: dict) -> dict:
        return x

    ray.get([noop.remote({}) for _ in range(4)])  # workers up
    payload = {"metrics": {f"k{i}": float(i) for i in range(300)}}  # a metrics dict's size
    t0 = time.perf_counter()
    for _ in range(args.noop):
        ray.get(noop.remote(payload))
    noop_s = (time.perf_counter() - t0) / args.noop
    fuse = _remote("fuse")
    prepared = prepare_odometry(args.log)
    _fuse_batch(ray, fuse, args.log, prepared, 1, 1)  # warm
    _, res = _fuse_batch(ray, fuse, args.log, prepared, args.tasks, 1)
    ray.shutdown()
    fusion_s = statistics.mean(r["task_time_s"] for r in res)
    gap_s = statistics.mean(r["driver_time_s"] - r["task_time_s"] for r in res)
    out = {
        "log": args.log,
        "log_duration_s": res[0]["metrics"]["log_duration_s"],
        "fusion_task_s": fusion_s,
        "gvio_run_time_s": statistics.mean(r["metrics"]["run_time_s"] for r in res),
        "noop_round_trip_ms": noop_s * 1e3,
        "driver_minus_task_ms": gap_s * 1e3,
        "overhead_pct_noop": 100 * noop_s / fusion_s,
        "overhead_pct_driver_gap": 100 * gap_s / fusion_s,
        "load_before": load0,
        "load_after": _load(),
    }
    print(json.dumps(out, indent=2))
    return out


def _sweep_cli(argv: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "gvio.app.cli", "sweep", *argv], check=True)
    return time.perf_counter() - t0


def grid4x16(args) -> dict:
    space = Path(args.out).with_suffix(".space.yaml")
    space.write_text(
        "parameters:\n"
        "  global_fusion.gating.chi2_confidence: [0.9, 0.99, 0.999]\n"
        "  global_fusion.huber_k: [0.8, 1.0, 1.345, 2.0, 3.0]\n"
    )  # 15 settings + the defaults = 16
    load0 = _load()
    wall = _sweep_cli([*args.logs, "--space", str(space), "--out", args.out, "--jobs", "2", "--no-progress"])
    out = {"logs": args.logs, "settings": 16, "runs": 16 * len(args.logs), "wall_s": wall}
    out |= _db_figures(args.out) | {"load_before": load0, "load_after": _load()}
    print(json.dumps(out, indent=2))
    return out


def gating(args) -> dict:
    space = Path(args.out).with_suffix(".space.yaml")
    space.write_text(
        "parameters:\n"
        "  global_fusion.gating.chi2_confidence: [0.9, 0.99, 0.999]\n"
        "  global_fusion.gating.sigma_rms_threshold_m: [3.0, 8.0]\n"
        "objective: ape_global.rmse_m:mean\n"
    )
    load0 = _load()
    argv = ["--simulate", "urban_canyon", "--seeds", args.seeds, "--validate-seeds", args.validate_seeds]
    argv += ["--space", str(space), "--out", args.out, "--jobs", "2", "--validate-top", str(args.validate_top)]
    argv += ["--no-progress"] + (["--resume"] if args.resume else [])
    wall = _sweep_cli(argv)
    rep = subprocess.run(
        [sys.executable, "-m", "gvio.app.cli", "sweep", "report", args.out], check=True, capture_output=True, text=True
    )
    print(rep.stdout)
    out = {"wall_s": wall} | _db_figures(args.out) | {"load_before": load0, "load_after": _load()}
    print(json.dumps(out, indent=2))
    return out


def _db_figures(db_path: str) -> dict:
    import duckdb

    con = duckdb.connect(db_path, read_only=True)
    n, failed, task_s, run_s, drv_s = con.execute(
        "SELECT count(*), count(*) FILTER (status = 'failed'), avg(task_time_s), avg(run_time_s), avg(driver_time_s) "
        "FROM runs"
    ).fetchone()
    con.close()
    return {"rows": n, "failed": failed, "mean_task_s": task_s, "mean_gvio_run_s": run_s, "mean_driver_s": drv_s}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    s = sub.add_parser("scaling")
    s.add_argument("--log", default="/tmp/cmp/logs/urban_canyon_odom.mcap")
    s.add_argument("--tasks", type=int, default=4)
    o = sub.add_parser("overhead")
    o.add_argument("--log", default="/tmp/cmp/logs/urban_loop_odom.mcap")
    o.add_argument("--tasks", type=int, default=2)
    o.add_argument("--noop", type=int, default=200)
    g = sub.add_parser("grid4x16")
    g.add_argument("--logs", nargs=4, required=True)
    g.add_argument("--out", required=True)
    t = sub.add_parser("gating")
    t.add_argument("--out", required=True)
    t.add_argument("--seeds", default="1-10")
    t.add_argument("--validate-seeds", default="11-20")
    t.add_argument("--validate-top", type=int, default=2)
    t.add_argument("--resume", action="store_true", help="continue an interrupted gating sweep")
    p.add_argument("--json", default=None, help="append the figures to this JSON-lines file")
    args = p.parse_args()
    out = {"scaling": scaling, "overhead": overhead, "grid4x16": grid4x16, "gating": gating}[args.what](args)
    if args.json:
        with open(args.json, "a") as f:
            f.write(json.dumps({"bench": args.what, "date_utc": time.strftime("%Y-%m-%d %H:%M")} | out) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
