"""Time ``gvio simulate`` for each scenario (with and without images) and print sizes.

usage: python benchmarks/bench_simulate.py [--quick] [--only NAME ...] [--out-dir DIR]

Runs in this process, one scenario after the other (one core). ``--quick`` skips the runs with
images. The target: urban_loop at 800x600 with images in < 300 s.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gvio.app.sim.simulate import simulate

RUNS = [  # (scenario, images)
    ("tiny", False),
    ("tiny", True),
    ("sample", True),
    ("urban_loop", False),
    ("urban_loop", True),
    ("urban_canyon", False),
    ("urban_canyon", True),
    ("long_drive", False),
]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip the runs with images")
    ap.add_argument("--only", nargs="*", default=None, help="scenarios to run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out-dir", default=None, help="keep the logs here (default: a temporary directory)")
    args = ap.parse_args(argv)
    tmp = tempfile.TemporaryDirectory() if args.out_dir is None else None
    out_dir = Path(args.out_dir or tmp.name)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    print(
        f"{'scenario':<13} {'images':<6} {'drive_s':>8} {'wall_s':>8} {'cpu_s':>8} {'x_real':>7} {'MB':>8} "
        f"{'ms/frame':>9} {'length_m':>9}",
        flush=True,
    )
    for name, images in RUNS:
        if args.only and name not in args.only:
            continue
        if images and args.quick:
            continue
        path = out_dir / f"{name}{'' if images else '_noimg'}.mcap"
        w0, c0 = time.perf_counter(), time.process_time()
        res = simulate(name, args.seed, path, images=images, progress=False)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        mb = path.stat().st_size / 1e6
        frames = res.counts.get("image", 0)
        row = {
            "scenario": name,
            "images": images,
            "drive_s": round(res.duration_s, 1),
            "wall_s": round(wall, 1),
            "cpu_s": round(cpu, 1),
            "realtime_factor": round(res.duration_s / wall, 1),
            "size_mb": round(mb, 2),
            "ms_per_frame": round(1000 * wall / frames, 1) if frames else None,
            "length_m": res.metadata["trajectory_length_m"],
            "counts": res.counts,
        }
        rows.append(row)
        print(
            f"{name:<13} {images!s:<6} {row['drive_s']:>8} {row['wall_s']:>8} {row['cpu_s']:>8} "
            f"{row['realtime_factor']:>7} {row['size_mb']:>8} {row['ms_per_frame']!s:>9} {row['length_m']:>9}",
            flush=True,
        )
    print(json.dumps(rows))
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
