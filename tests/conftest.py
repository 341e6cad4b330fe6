"""Test-wide setup: the odometry cache goes to a temporary folder, never the user's."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(autouse=True, scope="session")
def _private_odometry_cache(tmp_path_factory):
    old = os.environ.get("GVIO_CACHE_DIR")
    os.environ["GVIO_CACHE_DIR"] = str(tmp_path_factory.mktemp("gvio-cache"))
    yield
    if old is None:
        os.environ.pop("GVIO_CACHE_DIR", None)
    else:
        os.environ["GVIO_CACHE_DIR"] = old
