"""Whole-pipeline speed (issue 4): image decoding, VIO front-end, VIO back-end, global fusion.

    python benchmarks/bench_pipeline.py /tmp/vio/urban_loop_1.mcap [more logs] [--out DIR]

Runs ``gvio run LOG --odom-source vio`` in a fresh process for each log (what a user runs), then
reads its ``metrics.json``: the real-time factor on the wall clock and in CPU time (the machine
may be shared: CPU time is the fairer figure, gtsam may use both cores), the time per stage
(median / p99 per call, and the total per second of log), and the accuracy of the global
trajectory against the ground truth. Target: at least 3x faster than real time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

STAGES = ("read_decode_image", "vio_frontend", "vio_backend", "vio_imu", "global")


def run_one(log: Path, out: Path, extra: list[str]) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "gvio.app.cli",
        "run",
        str(log),
        "--odom-source",
        "vio",
        "--out",
        str(out),
        "--no-progress",
    ]
    for s in extra:
        cmd += ["--set", s]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return json.loads((out / "metrics.json").read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="keep the run directories here (default: a temporary one)")
    ap.add_argument("--set", action="append", default=[], help="config override passed to gvio run")
    a = ap.parse_args()
    root = a.out or Path(tempfile.mkdtemp(prefix="gvio-bench-pipeline-"))
    rows = []
    for log in a.logs:
        if not log.exists():
            print(f"{log}: no such log", file=sys.stderr)
            return 2
        m = run_one(log, root / log.stem, a.set)
        dur = m["log_duration_s"]
        st = m.get("stage_time_ms") or {}
        ape = m.get("ape_global") or {}
        aps = m.get("ape_global_smoothed") or {}
        rt_cpu = dur / m["run_cpu_s"] if m.get("run_cpu_s") else float("nan")
        rows.append((log.stem, m["real_time_factor"], rt_cpu))
        print(
            f"{log.stem}: {dur:.1f} s of log, run {m['run_time_s']:.1f} s wall / {m['run_cpu_s']:.1f} s CPU -> "
            f"x{m['real_time_factor']:.2f} real time (wall), x{rt_cpu:.2f} (CPU); "
            f"global APE causal {ape.get('rmse_m', float('nan')):.3f} m, smoothed {aps.get('rmse_m', float('nan')):.3f} m; "
            f"VIO collapses detected {m['vio_collapses_detected']}"
        )
        print(f"  {'stage':18s} {'calls':>7s} {'median ms':>10s} {'p99 ms':>8s} {'max ms':>8s} {'s per s of log':>15s}")
        for k in STAGES:
            if k in st:
                s = st[k]
                print(
                    f"  {k:18s} {s['n']:7d} {s['median']:10.2f} {s['p99']:8.2f} {s['max']:8.1f} {s['total_s'] / dur:15.3f}"
                )
    ok = all(r[1] >= 3.0 for r in rows)
    print(
        f"whole pipeline >= 3x real time on the wall clock: {'PASS' if ok else 'FAIL'} "
        f"({', '.join(f'{n} x{w:.2f}' for n, w, _ in rows)}); in CPU time: "
        f"{', '.join(f'{n} x{c:.2f}' for n, _, c in rows)}"
    )
    print(f"run directories: {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
