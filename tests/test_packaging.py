"""The distribution: one ``gvio`` namespace over the repository's folders, with its data."""

from __future__ import annotations

import tomllib
from pathlib import Path

import gvio
from gvio.app import SAMPLE_LOG, STATIC_DIR

ROOT = Path(__file__).resolve().parent.parent


def _config() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_package_folder_is_listed():
    """A folder with an ``__init__.py`` under a mapped folder that pyproject.toml does not list
    would be missing from the wheel."""
    cfg = _config()
    listed = set(cfg["packages"])
    dirs = cfg["package-dir"]
    missing = []
    for pkg, folder in dirs.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            name = ".".join([pkg, *rel.parts]) if rel.parts else pkg
            if "__pycache__" not in rel.parts and name not in listed:
                missing.append(name)
    assert not missing, f"packages not listed in pyproject.toml [tool.setuptools] packages: {missing}"
    assert all(p.split(".")[0] == "gvio" for p in listed)


def test_package_data_is_found():
    assert SAMPLE_LOG.is_file() and SAMPLE_LOG.stat().st_size > 1_000_000
    assert (STATIC_DIR / "gvio.css").is_file()


def test_version_string():
    assert gvio.__version__ and gvio.__version__[0].isdigit()
    sha = gvio.commit()
    assert sha is None or len(sha.split("-")[0]) >= 7
