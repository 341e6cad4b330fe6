"""A log's open in the viewer: the log's measurements decoded once (then from the cache), the whole
run's pale trajectory drawn while it is computed, the camera frame readable from the framing view.

One short simulated drive with images and log odometry (8 s of ``urban_loop``), replayed with
``--odom-source log`` (the images come from the log; no VIO runs).
"""

from __future__ import annotations

import shutil
import time

import httpx
import numpy as np
import pytest
from conftest import serving, simulate_urban_loop

from gvio.app import odom_cache
from gvio.app.viewer.replay import default_pipeline_factory
from gvio.app.viewer.server import ViewerApp


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    d = tmp_path_factory.mktemp("viewer_open")
    log = d / "ul8.mcap"
    simulate_urban_loop(log, 8)
    return log


@pytest.fixture
def cache(tmp_path):
    odom_cache.configure_viewer(False, str(tmp_path / "cache"))
    yield tmp_path / "cache"
    odom_cache.configure_viewer(False, None)


def _wait(pred, timeout_s: float = 60.0, what: str = "") -> None:
    t0 = time.monotonic()
    while not pred():
        assert time.monotonic() - t0 < timeout_s, f"timed out waiting for {what}"
        time.sleep(0.02)


def _slow_factory(delay_s: float):
    """The real pipeline, each fed measurement ``delay_s`` slower (a long log on a slow day)."""

    def factory(config, calibration, odom_source):
        pipe = default_pipeline_factory(config, calibration, odom_source)
        feed = pipe.feed

        def slow_feed(m):
            time.sleep(delay_s)
            return feed(m)

        pipe.feed = slow_feed
        return pipe

    return factory


def _global_p(sess) -> np.ndarray:
    with sess.state.lock:
        return sess.engine.computed.results.global_poses.view()[1]


def test_second_open_reads_the_decoded_log_and_gives_the_same_run(drive, cache):
    runs = []
    for _ in range(2):
        shutil.rmtree(cache / "viewer-runs", ignore_errors=True)  # computed, not a stored run
        v = ViewerApp(drive, odom_source="log", with_scene=False)
        try:
            sess = v.session
            _wait(lambda sess=sess: sess.preview.get("state") == "ready", what="the whole run")
            runs.append((sess.data.decoded_hit, sess.status()["odometry"]["decoded"], _global_p(sess)))
        finally:
            v.close()
    (hit0, st0, p0), (hit1, st1, p1) = runs
    assert not hit0 and hit1 and st1 == {"cached": True, "note": ""}
    assert len(list((cache / odom_cache.DECODED_DIR).glob("*.npz"))) == 1
    assert len(p0) > 20 and p0.tobytes() == p1.tobytes()


def test_whole_run_is_drawn_while_it_is_computed(drive, cache):
    v = ViewerApp(drive, odom_source="log", pipeline_factory=_slow_factory(2e-4))
    try:
        sess, scene = v.session, v.scene
        _wait(lambda: sess.preview.get("state") != "running" or scene._preview_n > 0, what="the pale line")
        assert sess.preview.get("state") == "running", "the run finished before any of it was drawn: slow it more"
        drawn_early = scene._preview_n
        assert 0 < drawn_early and sess.shown == 0  # paused at the start: drawn ahead of the playhead
        line = scene.preview_line
        _wait(lambda: sess.preview.get("state") == "ready", what="the whole run")
        _wait(lambda: scene._preview_drawn is sess.preview, what="the scene to take the whole run")
        assert scene.preview_line is line  # the same line, completed, not drawn again
        assert scene._preview_n == len(sess.preview_trajectory) == len(_global_p(sess))
    finally:
        v.close()


def test_camera_frame_is_shown_in_the_panel_after_a_seek(drive, cache):
    v = ViewerApp(drive, odom_source="log")
    try:
        sess, scene = v.session, v.scene
        _wait(lambda: scene._info is not None, what="the scene")
        assert not scene.camera_image.visible  # no frame yet
        sess.seek(0.6 * sess.data.info.duration_s)
        with sess.state.lock:
            t_img = sess.state.results.image_t_ns
        assert t_img > 0
        _wait(lambda: scene._last_image_t == t_img, what="the frame at the seek")
        shown = scene.camera_image.image
        assert scene.camera_image.visible
        assert np.array_equal(shown, scene.frustum.image)
        assert shown.shape[0] > 100 and 40 < float(shown.mean()) < 220  # a picture, not a black plane
    finally:
        v.close()


def test_camera_frame_in_the_page(drive, cache, tmp_path):
    """In Chromium: after a seek, the panel's camera image is the frame, readable (not dark)."""
    pytest.importorskip("playwright")
    from playwright.sync_api import sync_playwright
    from test_viewer_browser import CHROMIUM, _artifacts, launch_chromium

    if not CHROMIUM.exists():
        pytest.skip("no chromium")
    import cv2

    v = ViewerApp(drive, odom_source="log")
    with serving(v) as base, sync_playwright() as p:
        ctx = launch_chromium(p)
        try:
            page = ctx.new_page()
            page.goto(base + "/")
            page.wait_for_selector("#gvio-mode-badge", timeout=30000)
            r = httpx.post(base + "/api/playback", json={"action": "seek", "t_s": 5.0}, timeout=30)
            assert r.status_code == 200
            page.wait_for_function(
                "() => [...document.querySelectorAll('img')].some(i => i.naturalWidth >= 240 && i.offsetWidth > 100)",
                timeout=30000,
            )
            img = page.locator("img").filter(has_not=page.locator("svg")).last
            shot = tmp_path / "camera.png"
            img.screenshot(path=str(shot))
            page.screenshot(path=str(_artifacts() / "viewer_camera_panel.png"))
        finally:
            ctx.close()
    pixels = cv2.imread(str(shot))
    assert pixels is not None and pixels.shape[1] > 100
    assert 40 < float(pixels.mean()) < 220
