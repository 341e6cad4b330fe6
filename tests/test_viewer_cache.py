"""The viewer with the odometry cache: the whole run at open, seeks over the entry, lazy images.

One short simulated drive with images (12 s of ``urban_loop``), run once by ``gvio run`` to make
its cache entry.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from gvio.app import odom_cache
from gvio.app.cli import main as cli
from gvio.app.config import load_config
from gvio.app.viewer.replay import ReplaySession, _ImageCursor
from gvio.app.viewer.scene import odometry_html


@pytest.fixture(scope="module")
def cached_drive(tmp_path_factory):
    d = tmp_path_factory.mktemp("drive")
    log = d / "ul12.mcap"
    args = ["simulate", "--scenario", "urban_loop", "--seed", "1", "--duration", "12", "--no-progress"]
    assert cli([*args, "--out", str(log)]) == 0
    cache = d / "cache"
    run = ["run", str(log), "--odom-source", "vio", "--out", str(d / "run"), "--no-progress"]
    assert cli([*run, "--cache-dir", str(cache)]) == 0
    assert len(list((cache / "odometry").glob("*.mcap"))) == 1
    return log, cache


@pytest.fixture
def viewer_cache(cached_drive):
    log, cache = cached_drive
    odom_cache.configure_viewer(False, str(cache))
    yield log
    odom_cache.configure_viewer(False, None)


def _wait_preview(sess: ReplaySession, timeout_s: float = 120.0) -> None:
    t0 = time.monotonic()
    while sess.preview.get("state") == "running" and time.monotonic() - t0 < timeout_s:
        time.sleep(0.05)


def _global(sess: ReplaySession) -> tuple[np.ndarray, np.ndarray]:
    with sess.state.lock:
        t, p, _, _ = sess.state.results.global_poses.view()
        return t.copy(), p.copy()


def test_whole_run_at_open_is_what_the_replay_draws(viewer_cache):
    sess = ReplaySession(viewer_cache, load_config(None, []), odom_source="vio")
    try:
        st = sess.status()["odometry"]
        assert st["source"] == "cache" and st["preview"]["state"] in ("running", "ready")
        _wait_preview(sess)
        assert sess.preview["state"] == "ready", sess.preview
        preview = sess.preview_trajectory
        assert len(preview) > 10
        sess.seek(sess.data.info.duration_s)
        t, p = _global(sess)
    finally:
        sess.close()
    t_pv = np.array([x[0] for x in preview])
    p_pv = np.array([T[:3, 3] for _, T in preview])
    assert np.array_equal(t, t_pv)
    assert np.abs(p - p_pv).max() < 1e-6


def test_seek_back_and_forth_gives_the_straight_runs_poses(viewer_cache):
    sess = ReplaySession(viewer_cache, load_config(None, []), odom_source="vio")
    try:
        end = sess.data.info.duration_s
        sess.seek(end)
        t_straight, p_straight = _global(sess)
        sess.seek(0.9 * end)  # the first global poses come ~9 s in
        t_mid, _ = _global(sess)
        sess.seek(end)
        t_again, p_again = _global(sess)
    finally:
        sess.close()
    assert 0 < len(t_mid) < len(t_straight)
    assert np.array_equal(t_straight, t_again) and np.array_equal(p_straight, p_again)


def test_image_cursor_decodes_the_frame_asked_for(viewer_cache):
    from gvio.app.logio import ReaderSettings, open_log

    cfg = load_config(None, [])
    reader = open_log(viewer_cache, cfg.topics, ReaderSettings.from_config(cfg))
    frames = [m for m, _ in zip(reader.measurements(kinds=("image",)), range(40))]
    cur = _ImageCursor(Path(viewer_cache), cfg)
    for f in (frames[30], frames[5], frames[6]):  # backwards re-opens, forwards walks on
        img = cur.image_at(f.t_ns)
        assert img is not None and np.array_equal(img, f.image_gray)
    assert cur.image_at(frames[7].t_ns + 1) is None  # no frame at that stamp


def test_cold_viewer_reports_the_live_vio(cached_drive):
    log, _ = cached_drive
    odom_cache.configure_viewer(True, None)
    try:
        sess = ReplaySession(log, load_config(None, []), odom_source="vio")
        try:
            o = sess.status()["odometry"]
        finally:
            sess.close()
    finally:
        odom_cache.configure_viewer(False, None)
    assert o["source"] == "vio-live" and sess.preview == {"state": "none"}
    assert "VIO running live" in odometry_html({**o, "rate_x": 0.42})
    assert "0.42x real time" in odometry_html({**o, "rate_x": 0.42})
    assert odometry_html({"source": "log"}) == ""
