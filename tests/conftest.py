"""Test-wide setup: the odometry cache goes to a temporary folder, never the user's. And
``serving``, the viewer's app behind a real uvicorn for the tests that need one, and
``simulate_urban_loop``, the short simulated drive with images the viewer and cache tests use."""

from __future__ import annotations

import contextlib
import os
import threading
import time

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


def simulate_urban_loop(out, duration_s: float) -> None:
    """``gvio simulate`` of ``urban_loop`` seed 1, ``duration_s`` long, with images, to ``out``."""
    from gvio.app.cli import main as cli

    args = ["simulate", "--scenario", "urban_loop", "--seed", "1", "--duration", f"{duration_s:g}", "--no-progress"]
    assert cli([*args, "--out", str(out)]) == 0


@contextlib.contextmanager
def serving(viewer, close: bool = True):
    """``viewer``'s app (``ViewerApp``) on a free local port (uvicorn on a thread) for the test's
    duration; its base URL. The viewer is closed afterwards unless ``close`` is False."""
    import uvicorn

    from gvio.app.viewer.server import free_port

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(viewer.app, host="127.0.0.1", port=port, log_level="warning"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    t0 = time.monotonic()
    while not server.started:
        assert time.monotonic() - t0 < 20, "uvicorn did not start"
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        th.join(10)
        if close:
            viewer.close()
