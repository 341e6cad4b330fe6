"""The package version, and the commit it was built from where that is known."""

from __future__ import annotations

import subprocess
from importlib import metadata
from pathlib import Path

try:
    __version__ = metadata.version("gvio")
except metadata.PackageNotFoundError:  # run from a checkout that is not installed
    __version__ = "0+unknown"


def commit() -> str | None:
    """The git commit: of the checkout this runs from (editable install), else the one the wheel
    was built from (``_build_commit.txt``, written at build time by ``setup.py``), else None."""
    here = Path(__file__).resolve().parent
    try:
        r = subprocess.run(
            ["git", "-C", str(here.parent), "rev-parse", "--short=12", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
        )
        if r.returncode == 0 and r.stdout.strip() and (here.parent / "estimator").is_dir():
            dirty = subprocess.run(
                ["git", "-C", str(here.parent), "status", "--porcelain", "--untracked-files=no"],
                capture_output=True,
                text=True,
                timeout=5,
            ).stdout.strip()
            return r.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    stamp = here / "_build_commit.txt"
    if stamp.exists():
        return stamp.read_text().strip() or None
    return None
