"""Cold vs warm ``gvio run`` with the odometry cache: wall time, real-time factor, identical outputs.

    python benchmarks/bench_odom_cache.py --log /tmp/cmp/logs/urban_loop_vio60.mcap --out /tmp/bench_cache

The cold run starts from an empty cache folder (``--cache-dir``, default ``OUT/cache``) and
writes the entry; each warm run replays it. Wall time is the whole ``gvio run`` process (start-up,
reading, hashing, fusion, writing the outputs and, cold, the entry); the real-time factor is the
log's duration over it. Every warm run's trajectories, ``gnss.csv`` and ``modes.csv`` must equal
the cold run's byte for byte and ``metrics.json`` figure for figure (timings aside), as
``benchmarks/compare_outputs.py`` compares them; ``--reference DIR`` also compares with a run
made without the cache (e.g. by the code before the cache).

``--cold-out DIR --cold-wall-s S`` reuses a cold run already made into ``--cache-dir`` (a 300 s
log takes minutes cold).
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare_outputs import BYTE_FILES, _diff_json, _strip  # noqa: E402


def compare_dirs(ref: Path, new: Path) -> list[str]:
    """What differs between two ``gvio run`` output folders (compare_outputs.py's rule)."""
    problems = []
    for f in BYTE_FILES:
        a, b = ref / f, new / f
        if a.exists() != b.exists() or (a.exists() and a.read_bytes() != b.read_bytes()):
            problems.append(f"{f} differs")
    ma, mb = (_strip(json.loads((d / "metrics.json").read_text())) for d in (ref, new))
    return problems + [f"metrics.json{d}" for d in _diff_json(ma, mb)]


def run(log: Path, out: Path, cache_dir: Path, extra: list[str]) -> float:
    cmd = ["gvio", "run", str(log), "--odom-source", "vio", "--out", str(out), "--no-progress"]
    cmd += ["--cache-dir", str(cache_dir), *extra]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        sys.exit(f"failed: {shlex.join(cmd)}\n{p.stderr[-3000:]}")
    hit = "odometry cache: hit" in p.stderr
    print(f"  {'warm' if hit else 'cold'} {wall:7.2f} s  {shlex.join(cmd)}", flush=True)
    return wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--log", required=True, type=Path, help="a log with images and IMU")
    ap.add_argument("--out", required=True, type=Path, help="output folder (cold/, warmN/, cache/)")
    ap.add_argument("--cache-dir", type=Path, help="cache folder (default OUT/cache, emptied first)")
    ap.add_argument("--warm-runs", type=int, default=3)
    ap.add_argument("--reference", type=Path, help="outputs of a run without the cache, compared too")
    ap.add_argument("--cold-out", type=Path, help="reuse this cold run's outputs (its entry is in --cache-dir)")
    ap.add_argument("--cold-wall-s", type=float, help="the reused cold run's wall time")
    ap.add_argument("--set", action="append", default=[], help="extra gvio run --set (same for all runs)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    cache = args.cache_dir or args.out / "cache"
    extra = [x for s in args.set for x in ("--set", s)]
    print(f"{args.log} ({args.log.stat().st_size / 2**20:.1f} MB)")
    if args.cold_out is None:
        shutil.rmtree(cache, ignore_errors=True)
        cold_dir = args.out / "cold"
        cold_wall = run(args.log, cold_dir, cache, extra)
    else:
        cold_dir, cold_wall = args.cold_out, args.cold_wall_s
    duration = json.loads((cold_dir / "metrics.json").read_text())["log_duration_s"]
    warm = []
    ok = True
    for i in range(args.warm_runs):
        d = args.out / f"warm{i}"
        warm.append(run(args.log, d, cache, extra))
        for ref in [cold_dir] + ([args.reference] if args.reference else []):
            problems = compare_dirs(ref, d)
            if problems:
                ok = False
                print(f"  warm{i} differs from {ref}: " + "; ".join(problems[:5]))
    warm_med = sorted(warm)[len(warm) // 2]
    entry = sorted((cache / "odometry").glob("*.mcap"))
    res = {
        "log": str(args.log),
        "log_duration_s": duration,
        "cold_wall_s": cold_wall,
        "cold_real_time_factor": duration / cold_wall if cold_wall else None,
        "warm_wall_s": warm,
        "warm_median_wall_s": warm_med,
        "warm_real_time_factor": duration / warm_med,
        "entry_mb": entry[0].stat().st_size / 2**20 if entry else None,
        "identical": ok,
    }
    (args.out / "bench_odom_cache.json").write_text(json.dumps(res, indent=2) + "\n")
    cold_txt = f"{cold_wall:.1f} s (x{duration / cold_wall:.2f})" if cold_wall else "n/a"
    print(
        f"log {duration:.1f} s: cold {cold_txt}, warm median {warm_med:.2f} s "
        f"(x{duration / warm_med:.1f} real time), entry {res['entry_mb'] or 0:.1f} MB, "
        f"outputs {'identical' if ok else 'DIFFERENT'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
