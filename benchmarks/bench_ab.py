"""Paired A/B of the whole pipeline's cost: two checkouts, alternating runs, medians.

    python benchmarks/bench_ab.py --baseline /tmp/base LOG.mcap [-n 3] [--candidate DIR]
        [--out DIR] [--json OUT.json] [--set KEY=VALUE ...]

Runs ``gvio run LOG --odom-source vio`` of a baseline checkout (``--baseline``: a
``git worktree add DIR COMMIT``) and of a candidate (``--candidate``, default: this repository)
alternately, ``-n`` times each (A B A B ... or, with ``--order BA``, B A B A ...), each run in its
own fresh Python process, with the odometry cache off (``--no-cache`` where the checkout
knows the flag; older checkouts have no cache). Each checkout is imported from its own folder
(``app.cli`` for the layout with top-level ``app``/``estimator`` packages, ``gvio.app.cli``
through a temporary ``gvio`` namespace of symlinks for the layout with ``gvio/``); the child
checks that the modules it ran came from that folder.

Per run it takes the CPU seconds of the run loop (``run_cpu_s`` of ``metrics.json``: read,
decode, front-end, VIO, global fusion and the final smoothing, every thread), the CPU seconds of
the whole child process (``wait4`` rusage: with imports, the evo metrics and the writing of the
results), the wall time, and each VIO back-end call's time on keyframes (timed around
``VioEstimator.feed_camera`` in the child: its ``backend_ms`` where ``is_keyframe``). It prints
per checkout the medians: CPU s per s of log, the real-time factor (wall and CPU), the
back-end's median / p99 per keyframe, the cost in reference units (the fixed workload of
``benchmarks/reference_workload.py``, timed in this process before and after the runs), the
global APE; and the candidate/baseline ratio of the medians. Target: ratio <= 0.67.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference_workload import ReferenceWorkload, summarise, time_reference  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TARGET_RATIO = 0.67

# Run inside the child: import the checkout's own cli, time the VIO per camera frame, run.
CHILD = r"""
import json, sys, time
checkout, shim, layout, side, argv = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], json.loads(sys.argv[5])
sys.path.insert(0, shim if layout == "gvio" else checkout)
prefix = "gvio." if layout == "gvio" else ""
import importlib
cli = importlib.import_module(prefix + "app.cli")
vio_mod = importlib.import_module(prefix + "estimator.vio.vio")
import os
real = os.path.realpath
for mod in (cli, vio_mod):
    if not real(mod.__file__).startswith(real(checkout) + os.sep):
        sys.exit(f"{mod.__name__} imported from {mod.__file__}, not from {checkout}")
frames = []
orig = vio_mod.VioEstimator.feed_camera
def feed_camera(self, frame):
    out = orig(self, frame)
    frames.append((bool(out.is_keyframe), float(out.frontend_ms), float(out.backend_ms)))
    return out
vio_mod.VioEstimator.feed_camera = feed_camera
rc = cli.main(argv)
with open(side, "w") as f:
    json.dump({"rc": rc, "frames": frames}, f)
sys.exit(rc)
"""


def layout_of(checkout: Path) -> str:
    """``"gvio"`` (a ``gvio/`` namespace over app/, estimator/) or ``"flat"`` (top-level app/)."""
    if (checkout / "gvio" / "__init__.py").exists() and (checkout / "app" / "cli.py").exists():
        return "gvio"
    if (checkout / "app" / "cli.py").exists() and (checkout / "estimator").is_dir():
        return "flat"
    raise SystemExit(f"{checkout}: neither gvio/ + app/ nor app/ + estimator/: not a gvio checkout")


def make_shim(checkout: Path, root: Path) -> Path:
    """A folder holding ``gvio/`` as the package-dir mapping of pyproject.toml makes it."""
    shim = root / "shim"
    pkg = shim / "gvio"
    pkg.mkdir(parents=True, exist_ok=True)
    for f in (checkout / "gvio").iterdir():
        if f.suffix == ".py":
            (pkg / f.name).symlink_to(f)
    for sub in ("app", "estimator", "static", "sample_data"):
        if (checkout / sub).is_dir():
            (pkg / sub).symlink_to(checkout / sub)
    return shim


def knows_no_cache(checkout: Path) -> bool:
    return (
        "--no-cache" in (checkout / "app" / "run.py").read_text()
        or "--no-cache" in (checkout / "app" / "cli.py").read_text()
    )


def run_once(side: dict, log: Path, out: Path, sets: list[str]) -> dict:
    argv = ["run", str(log), "--odom-source", "vio", "--out", str(out), "--no-progress"]
    if side["no_cache"]:
        argv.append("--no-cache")
    for s in sets:
        argv += ["--set", s]
    sidecar = out.parent / f"{out.name}.frames.json"
    cmd = [sys.executable, "-c", CHILD, str(side["checkout"]), str(side["shim"]), side["layout"], str(sidecar)]
    cmd.append(json.dumps(argv))
    env = dict(os.environ, PYTHONHASHSEED="0", MPLBACKEND="Agg")
    env.pop("PYTHONPATH", None)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _, status, ru = os.wait4(proc.pid, 0)
    wall_s = time.perf_counter() - t0
    stderr = proc.stderr.read() if proc.stderr else ""
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{side['name']}: exit status {proc.returncode}\n{stderr[-2000:]}")
    m = json.loads((out / "metrics.json").read_text())
    frames = json.loads(sidecar.read_text())["frames"]
    kf_ms = [b for is_kf, _, b in frames if is_kf]
    dur = float(m["log_duration_s"])
    return {
        "log_duration_s": dur,
        "run_cpu_s": float(m["run_cpu_s"]),
        "run_wall_s": float(m["run_time_s"]),
        "process_cpu_s": ru.ru_utime + ru.ru_stime,
        "process_wall_s": wall_s,
        "cpu_per_log_s": float(m["run_cpu_s"]) / dur,
        "process_cpu_per_log_s": (ru.ru_utime + ru.ru_stime) / dur,
        "real_time_factor": dur / float(m["run_time_s"]),
        "real_time_factor_cpu": dur / float(m["run_cpu_s"]),
        "n_keyframes": len(kf_ms),
        "backend_kf_median_ms": statistics.median(kf_ms) if kf_ms else float("nan"),
        "backend_kf_p99_ms": _pct(kf_ms, 99),
        "frontend_median_ms": statistics.median([f for _, f, _ in frames]) if frames else float("nan"),
        "ape_causal_m": (m.get("ape_global") or {}).get("rmse_m"),
        "ape_smoothed_m": (m.get("ape_global_smoothed") or {}).get("rmse_m"),
        "vio_collapses_detected": m.get("vio_collapses_detected"),
        "load_average": os.getloadavg()[0],
    }


def _pct(x: list[float], q: float) -> float:
    if not x:
        return float("nan")
    s = sorted(x)
    return s[min(len(s) - 1, round(q / 100 * (len(s) - 1)))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", type=Path)
    ap.add_argument("--baseline", type=Path, required=True, help="checkout of the baseline (git worktree add)")
    ap.add_argument("--candidate", type=Path, default=REPO, help="checkout of the candidate (default: this one)")
    ap.add_argument("-n", type=int, default=3, help="runs of each checkout (default 3)")
    ap.add_argument("--order", choices=("AB", "BA"), default="AB", help="A = baseline first (default)")
    ap.add_argument("--set", action="append", default=[], help="config override passed to both runs")
    ap.add_argument("--out", type=Path, default=None, help="keep the run directories here")
    ap.add_argument("--json", type=Path, default=None, help="write every run's figures here")
    a = ap.parse_args()
    if not a.log.exists():
        print(f"{a.log}: no such log", file=sys.stderr)
        return 2
    root = a.out or Path(tempfile.mkdtemp(prefix="gvio-bench-ab-"))
    root.mkdir(parents=True, exist_ok=True)
    sides = {}
    for name, checkout in (("baseline", a.baseline.resolve()), ("candidate", a.candidate.resolve())):
        layout = layout_of(checkout)
        shim = make_shim(checkout, root / name) if layout == "gvio" else checkout
        sides[name] = {
            "name": name,
            "checkout": checkout,
            "layout": layout,
            "shim": shim,
            "no_cache": knows_no_cache(checkout),
            "runs": [],
        }
        print(f"{name}: {checkout} ({layout} layout, --no-cache {'passed' if sides[name]['no_cache'] else 'unknown'})")
    workload = ReferenceWorkload()
    ref_before, passes = time_reference(workload=workload)
    order = ["baseline", "candidate"] if a.order == "AB" else ["candidate", "baseline"]
    for i in range(a.n):
        for name in order:
            r = run_once(sides[name], a.log, root / f"{name}_{i}", a.set)
            sides[name]["runs"].append(r)
            print(
                f"  run {i + 1} {name:9s}: {r['run_cpu_s']:6.1f} s CPU ({r['cpu_per_log_s']:.3f} per s of log), "
                f"process {r['process_cpu_s']:6.1f} s CPU, wall {r['run_wall_s']:6.1f} s "
                f"(x{r['real_time_factor']:.2f}); "
                f"back-end per keyframe median {r['backend_kf_median_ms']:.1f} / p99 {r['backend_kf_p99_ms']:.1f} ms "
                f"({r['n_keyframes']} keyframes); APE causal {r['ape_causal_m']:.3f} / smoothed "
                f"{r['ape_smoothed_m']:.3f} m; load {r['load_average']:.1f}",
                flush=True,
            )
    ref_after, passes_after = time_reference(workload=workload)
    ref = summarise(passes + passes_after)
    print(f"reference workload: {ref.summary()}")
    print(f"  before the runs {1e3 * ref_before.cpu_s:.1f} ms CPU, after {1e3 * ref_after.cpu_s:.1f} ms")
    keys = (
        ("cpu_per_log_s", "CPU s per s of log (run loop)", "{:.3f}"),
        ("process_cpu_per_log_s", "CPU s per s of log (whole process)", "{:.3f}"),
        ("real_time_factor", "real-time factor (wall)", "x{:.2f}"),
        ("real_time_factor_cpu", "real-time factor (CPU)", "x{:.2f}"),
        ("backend_kf_median_ms", "back-end per keyframe, median ms", "{:.1f}"),
        ("backend_kf_p99_ms", "back-end per keyframe, p99 ms", "{:.1f}"),
        ("frontend_median_ms", "front-end per frame, median ms", "{:.2f}"),
        ("ape_causal_m", "global APE causal m", "{:.3f}"),
        ("ape_smoothed_m", "global APE smoothed m", "{:.3f}"),
    )
    med = {n: {k: statistics.median(r[k] for r in s["runs"]) for k, _, _ in keys} for n, s in sides.items()}
    for n in med:
        med[n]["reference_units_cpu"] = med[n]["cpu_per_log_s"] / ref.cpu_s
    print(
        f"\nmedians of {a.n} runs each on {a.log.name} ({sides['baseline']['runs'][0]['log_duration_s']:.0f} s of log):"
    )
    print(f"  {'':38s} {'baseline':>10s} {'candidate':>10s} {'ratio':>7s}")
    for k, label, fmt in (*keys, ("reference_units_cpu", "reference units (CPU) per s of log", "{:.2f}")):
        b, c = med["baseline"][k], med["candidate"][k]
        ratio = c / b if b else float("nan")
        print(f"  {label:38s} {fmt.format(b):>10s} {fmt.format(c):>10s} {ratio:7.3f}")
    ratio = med["candidate"]["cpu_per_log_s"] / med["baseline"]["cpu_per_log_s"]
    print(
        f"  {'PASS' if ratio <= TARGET_RATIO else 'FAIL'}  candidate CPU per s of log {ratio:.3f}x the "
        f"baseline's (target <= {TARGET_RATIO})"
    )
    if a.json:
        a.json.write_text(
            json.dumps(
                {
                    "log": str(a.log),
                    "reference_cpu_s": ref.cpu_s,
                    "medians": med,
                    "runs": {n: s["runs"] for n, s in sides.items()},
                    "checkouts": {n: str(s["checkout"]) for n, s in sides.items()},
                },
                indent=1,
            )
        )
    print(f"run directories: {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
