"""The VIO worker's death as the user sees it: Debian chromium (Playwright) on ``gvio serve``'s app
with a cold cache, the worker killed mid-log. The page must say so (``#gvio-worker-alarm``), keep
answering, and the replay must go on with the new worker. Screenshot in ``$GVIO_TEST_ARTIFACTS``.
"""

from __future__ import annotations

import os
import signal

import httpx
import pytest
from conftest import serving, simulate_urban_loop
from test_viewer_browser import _artifacts, _wait, launch_chromium, pytestmark  # noqa: F401 (pytestmark: the same marks)


@pytest.fixture(scope="module")
def served_cold(tmp_path_factory):
    from gvio.app import odom_cache
    from gvio.app.viewer.server import ViewerApp

    d = tmp_path_factory.mktemp("viewer_worker")
    # 30 s (600 frames): the worker must still be streaming when the test kills it, on a fast machine too
    log = d / "ul30.mcap"
    simulate_urban_loop(log, 30)
    odom_cache.configure_viewer(False, str(d / "cache"))
    try:
        viewer = ViewerApp(log, speed=1.0, odom_source="vio")
    finally:
        odom_cache.configure_viewer(False, None)
    with serving(viewer) as base:
        yield viewer, base


def _alarm(page) -> str:
    return page.evaluate(
        "() => { const a = document.querySelector('#gvio-worker-alarm'); return a ? a.innerText : '' }"
    )


def test_dead_worker_is_shown_and_the_replay_recovers(served_cold):
    from playwright.sync_api import sync_playwright

    viewer, base = served_cold
    api = httpx.Client(base_url=base, timeout=30)
    assert api.get("/api/status").json()["odometry"]["source"] == "vio-worker"
    with sync_playwright() as p:
        ctx = launch_chromium(p)
        try:
            page = ctx.new_page()
            page.goto(base + "/")
            page.wait_for_selector("#gvio-mode-badge", timeout=30000)
            page.get_by_role("button", name="Play", exact=True).click()
            seen: dict = {}

            def streaming() -> bool:  # frames and pid from one status, while the worker runs
                w = api.get("/api/status").json()["odometry"]["worker"]
                seen.update(w)
                assert w["state"] != "done", f"the worker finished before the test could kill it: {w}"
                return w["frames"] >= 30 and w["pid"] is not None

            _wait(streaming, 120, "30 frames")
            pid = seen["pid"]
            os.kill(pid, signal.SIGKILL)
            _wait(lambda: "died" in _alarm(page), 30, "the page to show the dead worker")
            assert "restarted" in _alarm(page)
            page.screenshot(path=str(_artifacts() / "viewer_worker_died.png"))
            w = api.get("/api/status").json()["odometry"]["worker"]
            assert w["restarts"] == 1 and w["pid"] != pid
            # the replay goes on with the new worker, to the end of the log
            api.post("/api/playback", json={"action": "speed", "speed": "max"})
            _wait(lambda: api.get("/api/status").json()["finished"], 300, "the replay to reach the end")
            s = api.get("/api/status").json()
            assert s["figures"]["global_poses"] > 10 and s["t_s"] == pytest.approx(s["duration_s"], abs=0.1)
            _wait(lambda: "entry written" in (_alarm(page) + page.inner_text("#gvio-status")), 60, "the cache line")
            page.screenshot(path=str(_artifacts() / "viewer_worker_recovered.png"))
        finally:
            ctx.close()
