"""``gvio cache list|clear|info``: the odometry cache folder (see ``gvio.app.odom_cache``)."""

from __future__ import annotations

import argparse
import json
import time

from gvio.app.odom_cache import OdomCache, read_entry_meta

HELP = "list, inspect or clear the odometry cache (the VIO's output kept per log)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("list", "clear", "info"), help="list entries, delete them all, or show one")
    p.add_argument("entry", nargs="?", help="for info: an entry file or key (prefix)")
    p.add_argument("--cache-dir", default=None, help="cache folder (default: $GVIO_CACHE_DIR or ~/.cache/gvio)")


def main(args: argparse.Namespace) -> int:
    from gvio.app.errors import UserError

    cache = OdomCache(args.cache_dir)
    if args.action == "clear":
        n, freed = cache.clear()
        print(f"gvio cache: removed {n} file(s), {freed / 2**20:.1f} MB, from {cache.dir}")
        return 0
    entries = cache.entries()
    if args.action == "list":
        total = sum(e.size_bytes for e in entries)
        print(f"{cache.dir}: {len(entries)} entries, {total / 2**20:.1f} MB (bound {cache.limit_bytes / 2**20:.0f} MB)")
        for e in sorted(entries, key=lambda e: -e.used):
            used = time.strftime("%Y-%m-%d %H:%M", time.localtime(e.used))
            what = (
                f"{e.meta.get('frames', '?')} frames  {e.meta.get('source', '?')}" if e.meta else "INCOMPLETE/CORRUPT"
            )
            print(f"  {e.path.stem[:12]}  {e.size_bytes / 2**20:7.1f} MB  used {used}  {what}")
        decoded = sorted(cache.decoded_dir.glob("*.npz")) if cache.decoded_dir.is_dir() else []
        if decoded:
            size = sum(p.stat().st_size for p in decoded if p.exists())
            print(f"{cache.decoded_dir}: {len(decoded)} decoded logs (the viewer's open), {size / 2**20:.1f} MB")
        return 0
    if not args.entry:
        raise UserError("gvio cache info: give an entry (file or key prefix; see `gvio cache list`)")
    match = [e.path for e in entries if e.path.stem.startswith(args.entry) or str(e.path) == args.entry]
    if len(match) != 1:
        raise UserError(f"gvio cache info: {args.entry!r} matches {len(match)} entries")
    meta = read_entry_meta(match[0])
    print(match[0])
    for k, v in meta.items():
        if k == "vio_config":
            v = json.dumps(json.loads(v).get("vio", {}), sort_keys=True)[:200] + " ..."
        print(f"  {k:26s} {v}")
    return 0
