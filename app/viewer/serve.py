"""``gvio serve``: replay a log through the estimator and watch, probe and export it in a browser."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from gvio.app import odom_cache

HELP = "replay a log in the interactive web viewer (3D scene + JSON API on one port)"

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "log", nargs="?", default=None, help="log to replay (MCAP file or ROS 2 bag dir); default: the bundled sample"
    )
    parser.add_argument("--port", type=int, default=8080, help="port for the viewer, API and downloads (default 8080)")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    parser.add_argument("--speed", default="1.0", help="replay speed: 0.25 .. 64, or 'max' (default 1.0)")
    parser.add_argument(
        "--logs-dir", type=Path, default=None, help="directory of .mcap logs offered in the viewer's log list"
    )
    parser.add_argument("--config", type=Path, default=None, help="YAML configuration file")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    parser.add_argument(
        "--no-gnss-calibration",
        action="store_true",
        help="do not estimate the GNSS time offset, lever arm and odometry scale",
    )
    parser.add_argument("--max-upload-mb", type=float, default=512.0, help="largest log accepted by upload (MB)")
    parser.add_argument(
        "--odom-source",
        choices=("auto", "log", "vio"),
        default="auto",
        help="local odometry: the log's /odom, our VIO on IMU + images, "
        "or auto (the VIO when the log has images and IMU, else /odom)",
    )
    parser.add_argument("--play", action="store_true", help="start playing immediately")
    odom_cache.add_arguments(parser, worker=False)  # --no-cache, --cache-dir
    parser.add_argument(
        "--no-vio-worker",
        action="store_true",
        help="with no cached odometry, run the VIO in this process instead of a worker process "
        "(the worker runs ahead of the replay on its own core and writes the cache entry)",
    )


def parse_speed(text: str) -> float:
    from gvio.app.errors import UserError

    if str(text).lower() in ("max", "inf", "fastest"):
        return float("inf")
    try:
        return float(text)
    except ValueError:
        raise UserError(f"--speed {text!r}: expected a number (0.25 .. 64) or 'max'") from None


def main(args: argparse.Namespace) -> int:
    import uvicorn

    from gvio.app import SAMPLE_LOG
    from gvio.app.config import load_config
    from gvio.app.errors import UserError
    from gvio.app.run import NO_CALIBRATION
    from gvio.app.viewer.server import ViewerApp

    logging.getLogger("websockets").setLevel(logging.WARNING)  # viser's internal server chatter
    log_path = Path(args.log) if args.log else SAMPLE_LOG
    if not log_path.exists():
        hint = " (the bundled sample is missing: give a log, e.g. from `gvio simulate`)" if args.log is None else ""
        raise UserError(f"{log_path}: no such log{hint}")
    if not (0 < args.port < 65536):
        raise UserError(f"--port {args.port}: must be 1..65535")
    config = load_config(args.config, list(args.set) + (NO_CALIBRATION if args.no_gnss_calibration else []))
    speed = parse_speed(args.speed)
    odom_cache.configure_viewer(args.no_cache, args.cache_dir, vio_worker=not args.no_vio_worker)
    _check_port_free(args.host, args.port)
    print(f"gvio serve: reading {log_path} ...", file=sys.stderr, flush=True)
    viewer = ViewerApp(
        log_path,
        config=config,
        speed=speed,
        logs_dir=args.logs_dir,
        max_upload_mb=args.max_upload_mb,
        autoplay=args.play,
        odom_source=args.odom_source,
    )
    shown_host = "127.0.0.1" if args.host in ("0.0.0.0", "") else args.host
    url = f"http://{shown_host}:{args.port}/"
    print(f"gvio viewer: {url}  (API docs: {url}docs)  replaying {log_path}", flush=True)
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("listening on %s: anyone who can reach this machine can control the viewer", args.host)
    try:
        uvicorn.run(
            viewer.app,
            host=args.host,
            port=args.port,
            log_level="warning",
            ws="websockets-sansio" if _has_sansio() else "auto",
        )
    finally:
        viewer.close()
    return 0


def _has_sansio() -> bool:
    try:
        import uvicorn.protocols.websockets.websockets_sansio_impl  # noqa: F401

        return True
    except ImportError:
        return False


def _check_port_free(host: str, port: int) -> None:
    import socket

    from gvio.app.errors import UserError

    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as e:
            raise UserError(
                f"--host {host} --port {port}: cannot listen there ({e.strerror}); try another --port"
            ) from None
