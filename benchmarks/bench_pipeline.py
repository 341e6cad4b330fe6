"""Whole-pipeline speed: image decoding, VIO front-end, VIO back-end, global fusion.

    python benchmarks/bench_pipeline.py /tmp/vio/urban_loop_1.mcap [more logs] [--out DIR] [--json OUT]

Runs ``gvio run LOG --odom-source vio`` for each log in this process (the command line's own
entry point), then reads its ``metrics.json``: the real-time factor on the wall clock and in CPU
time (the machine may be shared: CPU time is the fairer figure, gtsam may use both cores), the
time per stage (median / p99 per call, and the total per second of log), and the accuracy of the
global trajectory against the ground truth. Target: at least 3x faster than real time.

Before and after each run, in the same process, it times the fixed reference workload of
``benchmarks/reference_workload.py`` (OpenCV detection and KLT, a gtsam smoothing problem, a
numpy loop) to a stable median, and reports the pipeline's cost in reference units: CPU
seconds per second of log divided by the reference's CPU seconds ("the pipeline used X
reference units per second of log"). A slower or busier machine slows both, so this figure is
comparable between days where the real-time factor is not. Reference figures: docs/vio-backend.md.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference_workload import ReferenceWorkload, summarise, time_reference  # noqa: E402

STAGES = ("read_decode_image", "vio_frontend", "vio_backend", "vio_imu", "global")


def run_one(log: Path, out: Path, extra: list[str]) -> dict:
    """``gvio run LOG --odom-source vio`` in this process; its metrics.json."""
    from gvio.app.cli import main as gvio_main

    argv = ["run", str(log), "--odom-source", "vio", "--out", str(out), "--no-progress"]
    for s in extra:
        argv += ["--set", s]
    with open(os.devnull, "w") as devnull, contextlib.redirect_stdout(devnull):
        rc = gvio_main(argv)
    if rc != 0:
        raise RuntimeError(f"gvio {' '.join(argv)}: exit status {rc}")
    return json.loads((out / "metrics.json").read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="keep the run directories here (default: a temporary one)")
    ap.add_argument("--set", action="append", default=[], help="config override passed to gvio run")
    ap.add_argument("--json", type=Path, default=None, help="write the figures of every log here")
    a = ap.parse_args()
    root = a.out or Path(tempfile.mkdtemp(prefix="gvio-bench-pipeline-"))
    rows, report = [], []
    workload = ReferenceWorkload()
    for log in a.logs:
        if not log.exists():
            print(f"{log}: no such log", file=sys.stderr)
            return 2
        load_before = os.getloadavg()[0]
        ref_before, passes = time_reference(workload=workload)
        m = run_one(log, root / log.stem, a.set)
        ref_after, passes_after = time_reference(workload=workload)
        ref = summarise(passes + passes_after)
        load_after = os.getloadavg()[0]
        dur = m["log_duration_s"]
        st = m.get("stage_time_ms") or {}
        ape = m.get("ape_global") or {}
        aps = m.get("ape_global_smoothed") or {}
        rt_cpu = dur / m["run_cpu_s"] if m.get("run_cpu_s") else float("nan")
        units_cpu = m["run_cpu_s"] / dur / ref.cpu_s
        units_wall = m["run_time_s"] / dur / ref.wall_s
        rows.append((log.stem, m["real_time_factor"], rt_cpu, units_cpu))
        print(
            f"{log.stem}: {dur:.1f} s of log, run {m['run_time_s']:.1f} s wall / {m['run_cpu_s']:.1f} s CPU -> "
            f"x{m['real_time_factor']:.2f} real time (wall), x{rt_cpu:.2f} (CPU); "
            f"global APE causal {ape.get('rmse_m', float('nan')):.3f} m, "
            f"smoothed {aps.get('rmse_m', float('nan')):.3f} m; "
            f"VIO collapses detected {m['vio_collapses_detected']}"
        )
        print(f"  {ref.summary()}")
        print(
            f"    before the run {1e3 * ref_before.cpu_s:.1f} ms CPU / {1e3 * ref_before.wall_s:.1f} ms wall, "
            f"after {1e3 * ref_after.cpu_s:.1f} / {1e3 * ref_after.wall_s:.1f}; "
            f"load average {load_before:.1f} -> {load_after:.1f}"
        )
        print(
            f"  the pipeline used {units_cpu:.2f} reference units (CPU) per second of log "
            f"({units_wall:.2f} on the wall clock: run wall time over the reference's wall time)"
        )
        print(f"  {'stage':18s} {'calls':>7s} {'median ms':>10s} {'p99 ms':>8s} {'max ms':>8s} {'s per s of log':>15s}")
        for k in STAGES:
            if k in st:
                s = st[k]
                print(
                    f"  {k:18s} {s['n']:7d} {s['median']:10.2f} {s['p99']:8.2f} {s['max']:8.1f} "
                    f"{s['total_s'] / dur:15.3f}"
                )
        report.append(
            {
                "log": str(log),
                "log_duration_s": dur,
                "run_time_s": m["run_time_s"],
                "run_cpu_s": m["run_cpu_s"],
                "real_time_factor": m["real_time_factor"],
                "real_time_factor_cpu": rt_cpu,
                "reference_units_per_log_s_cpu": units_cpu,
                "reference_units_per_log_s_wall": units_wall,
                "reference": {k: v for k, v in asdict(ref).items() if k != "passes_cpu_s"},
                "reference_before_cpu_s": ref_before.cpu_s,
                "reference_after_cpu_s": ref_after.cpu_s,
                "load_average_before": load_before,
                "load_average_after": load_after,
            }
        )
    ok = all(r[1] >= 3.0 for r in rows)
    print(
        f"whole pipeline >= 3x real time on the wall clock: {'PASS' if ok else 'FAIL'} "
        f"({', '.join(f'{n} x{w:.2f}' for n, w, _, _ in rows)}); in CPU time: "
        f"{', '.join(f'{n} x{c:.2f}' for n, _, c, _ in rows)}; "
        f"reference units (CPU) per second of log: {', '.join(f'{n} {u:.2f}' for n, _, _, u in rows)}"
    )
    if a.json:
        a.json.write_text(json.dumps(report, indent=1))
    print(f"run directories: {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
