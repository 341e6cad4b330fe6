"""``gvio simulate``: generate a drive of a named scenario into an MCAP log."""

from __future__ import annotations

import argparse
import logging

from gvio.app.sim.config import VARIANTS
from gvio.app.sim.scenarios import SCENARIOS

HELP = "simulate a drive (IMU, camera, GNSS with faults, synthetic odometry, ground truth) into an MCAP log"

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario", default="urban_loop", help=f"scenario name ({', '.join(sorted(SCENARIOS))}; default urban_loop)"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same file byte for byte)")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="length of the drive in seconds (default: the scenario's own; longer adds laps)",
    )
    p.add_argument("--no-noise", action="store_true", help="turn every sensor noise, bias and odometry drift off")
    p.add_argument("--no-faults", action="store_true", help="drop the scenario's scripted sensor faults")
    p.add_argument("--no-images", action="store_true", help="do not render camera images (fast)")
    p.add_argument("--colour", action="store_true", help="colour (BGR) JPEG images instead of grey")
    p.add_argument("--jpeg-quality", type=int, default=None, metavar="Q", help="JPEG quality 1-100 (default 80)")
    p.add_argument("--config", default=None, metavar="FILE", help="YAML file overriding the simulator config")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one simulator config value, e.g. gnss.latency_s=0.15 (repeatable)",
    )
    p.add_argument(
        "--variant",
        default=None,
        metavar="NAME",
        help=f"a preset of config overrides applied over the scenario's ({', '.join(sorted(VARIANTS))}; "
        "docs/simulator.md); --config and --set override it",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    p.add_argument("--out", default=None, metavar="FILE.mcap", help="output log (required)")


def main(args: argparse.Namespace) -> int:
    from gvio.app.errors import UserError
    from gvio.app.sim.simulate import simulate

    if args.list:
        for name in sorted(SCENARIOS):
            print(f"{name:<13} {SCENARIOS[name].description}")
        return 0
    if not args.out:
        raise UserError("--out FILE.mcap is required")

    res = simulate(
        args.scenario,
        args.seed,
        args.out,
        duration_s=args.duration,
        noise=not args.no_noise,
        images=not args.no_images,
        with_faults=not args.no_faults,
        colour=True if args.colour else None,
        jpeg_quality=args.jpeg_quality,
        config_path=args.config,
        sets=args.set,
        progress=not args.no_progress,
        variant=args.variant,
    )
    size_mb = res.path.stat().st_size / 1e6
    counts = ", ".join(f"{k} {v}" for k, v in res.counts.items())
    print(
        f"wrote {res.path} ({size_mb:.1f} MB, {res.duration_s:.1f} s, "
        f"{res.metadata['trajectory_length_m']} m): {counts}"
    )
    return 0
