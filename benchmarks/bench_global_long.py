"""Bounded cost over a long drive: update time first vs last 5 minutes, memory growth.

    python benchmarks/bench_global_long.py --seed 1            # long_drive, one hour

Simulates ``long_drive`` once (cached), then runs its odometry and fixes through the run loop
(``estimator.run.refusion``), recording the wall time of every pose-graph update (with its log
time), of every step, and the process RSS every 5 minutes of log time.
Target: p99 update time over the last 5 minutes within 2x that of the first 5 minutes.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_global import cached_log  # noqa: E402

from gvio.estimator.config import EstimatorConfig  # noqa: E402
from gvio.estimator.pipeline import Pipeline  # noqa: E402
from gvio.estimator.run import merge_streams, run  # noqa: E402


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="long_drive")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cache", default="/tmp/gvio_bench")
    ap.add_argument("--window-s", type=float, default=300.0)
    args = ap.parse_args()
    odo, fixes, gt, cal, origin, md = cached_log(Path(args.cache), args.scenario, args.seed)
    span_s = (odo[-1].t_ns - odo[0].t_ns) * 1e-9
    if span_s < 3 * args.window_s:
        raise SystemExit(f"log covers only {span_s:.0f} s (truncated? delete it from {args.cache} and rerun)")
    pipeline = Pipeline(EstimatorConfig(), cal)
    ge = pipeline.global_estimator
    t0 = odo[0].t_ns
    feed_t, feed_dt = [], []
    rss = [(0.0, rss_mb())]
    next_mark = args.window_s
    t_prev = [time.perf_counter()]

    def on_step(m, step) -> None:  # wall time since the previous step: the step itself
        now = time.perf_counter()
        feed_dt.append(now - t_prev[0])
        ts = (m.t_ns - t0) * 1e-9
        feed_t.append(ts)
        nonlocal next_mark
        if ts >= next_mark:
            rss.append((ts, rss_mb()))
            next_mark += args.window_s
        t_prev[0] = time.perf_counter()

    c0 = time.process_time()
    run(pipeline, merge_streams(odo, fixes), on_step=on_step)
    cpu = time.process_time() - c0
    ut = np.asarray(ge._graph.update_times_s) * 1e3
    us = np.asarray(ge._graph.update_stamps_s) - t0 * 1e-9
    ft, fd = np.asarray(feed_t), np.asarray(feed_dt) * 1e3
    T = ft[-1]
    w = args.window_s
    first, last = us < w, us > T - w
    ff, fl = ft < w, ft > T - w
    p99 = lambda a: float(np.percentile(a, 99))  # noqa: E731
    print(
        f"{args.scenario} seed {args.seed}: {T:.0f} s of log, {len(odo)} odometry, {len(fixes)} fixes, "
        f"{len(ut)} graph updates, CPU {cpu:.1f} s (x{T / cpu:.0f} real time), solver failures {ge.solver_failures}"
    )
    print(
        f"  graph update ms: first {w:.0f} s median {np.median(ut[first]):.2f} p99 {p99(ut[first]):.2f}; "
        f"last {w:.0f} s median {np.median(ut[last]):.2f} p99 {p99(ut[last]):.2f}; ratio p99 "
        f"{p99(ut[last]) / p99(ut[first]):.2f}"
    )
    print(
        f"  feed call ms:    first median {np.median(fd[ff]):.3f} p99 {p99(fd[ff]):.2f}; "
        f"last median {np.median(fd[fl]):.3f} p99 {p99(fd[fl]):.2f}; ratio p99 {p99(fd[fl]) / p99(fd[ff]):.2f}"
    )
    edges = np.arange(0.0, T + w, w)
    rows = []
    for a, b in zip(edges[:-1], edges[1:]):
        sel = (us >= a) & (us < b)
        if sel.sum() > 10:
            rows.append(f"{a:.0f}-{b:.0f}s p99 {p99(ut[sel]):.2f}")
    print("  graph update p99 ms per window (faults differ between windows): " + ", ".join(rows))
    print("  RSS MB by log time: " + ", ".join(f"{t:.0f}s {r:.0f}" for t, r in rss))
    growth = (rss[-1][1] - rss[1][1]) / max(rss[-1][0] - rss[1][0], 1.0) * 3600.0 if len(rss) > 2 else float("nan")
    print(
        f"  memory growth after the first {w:.0f} s: {growth:.1f} MB per hour (the causal/smoothed trajectory is kept)"
    )
    ok = p99(ut[last]) <= 2.0 * p99(ut[first])
    print(f"  {'PASS' if ok else 'FAIL'}  p99 update time last {w:.0f} s <= 2x first {w:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
