"""``gvio`` command line: one sub-command per module, each exposing ``add_arguments`` and ``main``."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

#: sub-command -> module implementing it (``HELP``, ``add_arguments(parser)``, ``main(args) -> int``)
COMMANDS: dict[str, str] = {
    "simulate": "gvio.app.sim.cli",
    "info": "gvio.app.info",
    "import": "gvio.app.importer",
    "run": "gvio.app.run",
    "eval": "gvio.app.evaluate",
    "serve": "gvio.app.viewer.serve",
    "cache": "gvio.app.cache_cmd",
    "sweep": "gvio.app.sweep.cli",
}


def _version_string() -> str:
    import gvio

    sha = gvio.commit()
    return f"gvio {gvio.__version__}" + (f" (commit {sha})" if sha else "")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gvio",
        description="Camera + IMU + GNSS localisation for land vehicles: simulate, inspect, run, evaluate, serve.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("--version", action="version", version=_version_string())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as e:
            if e.name and module_name.startswith(e.name):  # not built (yet): leave it out of the menu
                continue
            raise
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "_module", None):
        parser.print_help()
        return 2
    from gvio.app.errors import UserError

    try:
        return int(args._module.main(args) or 0)
    except UserError as e:
        print(f"gvio {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
