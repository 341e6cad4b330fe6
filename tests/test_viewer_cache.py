"""The viewer with the odometry cache and the VIO worker: the whole run at open, seeks within
the computed run, live changes, a worker that dies, bad cache folders and changed logs.

One short simulated drive with images (12 s of ``urban_loop``), run once by ``gvio run`` to make
its cache entry.
"""

from __future__ import annotations

import os
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import simulate_urban_loop

from gvio.app import odom_cache
from gvio.app.cli import main as cli
from gvio.app.config import load_config
from gvio.app.viewer.replay import ReplaySession, _ImageCursor
from gvio.app.viewer.scene import odometry_html


@pytest.fixture(scope="module")
def cached_drive(tmp_path_factory):
    d = tmp_path_factory.mktemp("drive")
    log = d / "ul12.mcap"
    simulate_urban_loop(log, 12)
    cache = d / "cache"
    run = ["run", str(log), "--odom-source", "vio", "--out", str(d / "run"), "--no-progress"]
    assert cli([*run, "--cache-dir", str(cache)]) == 0
    assert len(list((cache / "odometry").glob("*.mcap"))) == 1
    return log, cache


@pytest.fixture
def viewer_cache(cached_drive):
    log, cache = cached_drive
    shutil.rmtree(cache / "viewer-runs", ignore_errors=True)  # computed here, not a stored run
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
    odom_cache.configure_viewer(True, None, vio_worker=False)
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


def _wait(cond, timeout_s: float = 300.0, what: str = "") -> None:
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout_s, f"timed out waiting for {what}"
        time.sleep(0.05)


def _computed(sess: ReplaySession) -> bool:
    return sess.engine.computed.finished


@pytest.fixture(scope="module")
def straight(cached_drive):
    """The global poses of a straight warm replay to the end (the reference of the tests below)."""
    log, cache = cached_drive
    shutil.rmtree(cache / "viewer-runs", ignore_errors=True)
    odom_cache.configure_viewer(False, str(cache))
    try:
        sess = ReplaySession(log, load_config(None, []), odom_source="vio")
        try:
            sess.seek(sess.data.info.duration_s)
            return _global(sess)
        finally:
            sess.close()
    finally:
        odom_cache.configure_viewer(False, None)


def test_seek_within_the_computed_run_reruns_nothing(viewer_cache, straight):
    sess = ReplaySession(viewer_cache, load_config(None, []), odom_source="vio")
    try:
        _wait(lambda: _computed(sess), what="the whole run")
        runs = sess.engine.generation
        end = sess.data.info.duration_s
        walls = []
        for t_s in (0.8 * end, 0.2 * end, end, 0.9 * end):
            t0 = time.perf_counter()
            sess.seek(t_s)
            walls.append(time.perf_counter() - t0)
            t, p = _global(sess)
            sel = straight[0] <= sess.data.info.start_ns + round(t_s * 1e9)
            assert np.array_equal(t, straight[0][sel]) and np.array_equal(p, straight[1][sel])
        assert sess.engine.generation == runs  # the engine did not run again
        assert max(walls) < 1.0, walls
    finally:
        sess.close()


def test_live_change_keeps_what_is_shown_and_a_rerun_reproduces_it(viewer_cache, straight):
    cfg = load_config(None, [])
    sess = ReplaySession(viewer_cache, cfg, odom_source="vio")
    try:
        _wait(lambda: _computed(sess), what="the whole run")
        end = sess.data.info.duration_s
        sess.seek(0.8 * end)
        gen, runs = sess.status()["generation"], sess.engine.generation
        t_before, p_before = _global(sess)
        sess.update_params(huber_k=0.3)
        sess.cut_gnss()
        _wait(lambda: sess.engine.generation > runs and sess._hold is None, 60, "the re-run")
        assert sess.status()["generation"] == gen  # the same results up to the playhead: not redrawn
        assert np.array_equal(_global(sess)[0], t_before) and np.array_equal(_global(sess)[1], p_before)
        sess.seek(end)
        t_changed, p_changed = _global(sess)
        schedule = list(sess.state.param_schedule)
        outages = [(o.start_ns, o.end_ns) for o in sess.state.outages]
        assert sess.status()["figures"]["fixes_cut"] > 0
    finally:
        sess.close()
    # the same schedule in a fresh session (a straight run) gives the same poses
    again = ReplaySession(viewer_cache, cfg, odom_source="vio")
    try:
        again.state.param_schedule = schedule
        again.state.params = schedule[-1][1]
        for a, b in outages:
            again.state.add_outage(a, b, source="live")
        again.seek(end)
        t_again, p_again = _global(again)
    finally:
        again.close()
    assert np.array_equal(t_changed, t_again) and np.array_equal(p_changed, p_again)
    n = len(t_before)
    assert np.array_equal(t_changed[:n], straight[0][:n])
    assert not (len(t_changed) == len(straight[0]) and np.array_equal(p_changed, straight[1]))


def _cold_session(log: Path, cache: Path | None) -> ReplaySession:
    odom_cache.configure_viewer(cache is None, None if cache is None else str(cache))
    try:
        return ReplaySession(log, load_config(None, []), odom_source="vio")
    finally:
        odom_cache.configure_viewer(False, None)


def test_dead_vio_worker_is_reported_and_restarted(cached_drive, straight, tmp_path):
    """Kill the VIO worker mid-log: the status and the page say so, a new worker takes over,
    the replay ends with the poses of a straight run and the entry is written (next open warm)."""
    log, _ = cached_drive
    cache = tmp_path / "cache"
    sess = _cold_session(log, cache)
    try:
        o = sess.status()["odometry"]
        assert o["source"] == "vio-worker" and o["worker"]["state"] in ("starting", "running")
        sess.play()  # playing meanwhile: the page must keep going through the death
        feed = sess.engine.feed
        _wait(lambda: len(feed.frames) >= 20, what="20 frames from the worker")
        assert not feed.done  # (240 frames: it is still streaming)
        os.kill(feed.pid, signal.SIGKILL)
        _wait(lambda: sess.status()["odometry"]["worker"]["restarts"] == 1, 60, "the restart")
        o = sess.status()["odometry"]
        assert "died (exit code -9)" in o["worker"]["message"] and "restarted" in o["worker"]["message"]
        html = odometry_html(o)
        assert 'id="gvio-worker-alarm"' in html and "died" in html
        _wait(lambda: _computed(sess), what="the whole run after the restart")
        _wait(lambda: not feed.alive, 120, "the worker writing the entry")
        sess.seek(sess.data.info.duration_s)
        t, p = _global(sess)
        o = sess.status()["odometry"]
    finally:
        sess.close()
    assert np.array_equal(t, straight[0]) and np.array_equal(p, straight[1])
    assert o["worker"]["state"] == "done" and "entry written" in o["worker"]["cache"]
    warm = _cold_session(log, cache)
    try:
        assert warm.status()["odometry"]["source"] == "cache"
        warm.seek(warm.data.info.duration_s)
        assert np.array_equal(_global(warm)[1], straight[1])
    finally:
        warm.close()


def test_two_viewers_writing_the_same_entry(cached_drive, straight, tmp_path):
    log, _ = cached_drive
    cache = tmp_path / "cache"
    sessions = [_cold_session(log, cache) for _ in range(2)]
    try:
        for s in sessions:
            _wait(lambda s=s: _computed(s) and not s.engine.feed.alive, what="both viewers")
            s.seek(s.data.info.duration_s)
            assert np.array_equal(_global(s)[1], straight[1])
            assert "entry written" in s.status()["odometry"]["worker"]["cache"]
    finally:
        for s in sessions:
            s.close()
    entries = list((cache / "odometry").glob("*.mcap"))
    assert len(entries) == 1 and not list((cache / "odometry").glob(".*.tmp"))
    odom_cache.load_entry(entries[0], entries[0].stem)  # whole and valid


def test_unwritable_cache_folder_and_changed_log(cached_drive, straight, tmp_path):
    """A cache folder that cannot be created: the replay is right and the page says it is not
    cached. A log rewritten after it was cached: the old entry is not served, and the page says why."""
    log, cache = cached_drive
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("")
    sess = _cold_session(log, blocker / "cache")
    try:
        _wait(lambda: _computed(sess) and not sess.engine.feed.alive, what="the cold run")
        sess.seek(sess.data.info.duration_s)
        assert np.array_equal(_global(sess)[1], straight[1])
        note = sess.status()["odometry"]["worker"]["cache"]
    finally:
        sess.close()
    assert "cannot be written" in note and "not cached" in note

    moved = tmp_path / "elsewhere" / log.name  # (the file name is part of the content hash)
    moved.parent.mkdir()
    shutil.copy(log, moved)
    mine = tmp_path / "cache2"
    shutil.copytree(cache, mine)
    first = _cold_session(moved, mine)  # the same content elsewhere: a hit
    try:
        assert first.status()["odometry"]["source"] == "cache"
    finally:
        first.close()
    from gvio.app.cli import main as cli

    args = ["simulate", "--scenario", "urban_loop", "--seed", "2", "--duration", "12", "--no-progress"]
    assert cli([*args, "--out", str(moved)]) == 0
    changed = _cold_session(moved, mine)
    try:
        o = changed.status()["odometry"]
    finally:
        changed.close()
    assert o["source"] == "vio-worker" and "changed since it was cached" in o["note"]


def _same_results(a, b) -> None:
    """Two RunResults hold the same values."""
    for name in ("global_poses", "local_poses"):
        for x, y in zip(getattr(a, name).view(), getattr(b, name).view()):
            assert np.array_equal(x, y), name
    assert len(a.gnss) == len(b.gnss)
    for x, y in zip(a.gnss, b.gnss):
        assert (x.t_ns, x.accepted, x.cut, x.reason, x.revises_t_ns) == (
            y.t_ns,
            y.accepted,
            y.cut,
            y.reason,
            y.revises_t_ns,
        )
        assert np.array_equal(x.p_enu_m, y.p_enu_m, equal_nan=True) and np.array_equal(x.cov_enu_m2, y.cov_enu_m2)
        assert np.array_equal(
            [x.sigma_rms_m, x.chi2_stat, x.chi2_threshold],
            [y.sigma_rms_m, y.chi2_stat, y.chi2_threshold],
            equal_nan=True,
        )
    assert [(m.t_ns, m.mode, m.phi, m.psi, m.reason) for m in a.mode_changes] == [
        (m.t_ns, m.mode, m.phi, m.psi, m.reason) for m in b.mode_changes
    ]
    assert (a.err_t_ns, a.err_global_m, a.err_dist_m) == (b.err_t_ns, b.err_global_m, b.err_dist_m)
    for name in (
        "sq_err_sum",
        "sq_err_n",
        "fixes_received",
        "fixes_accepted",
        "fixes_cut",
        "vio_collapses",
        "mode",
        "last_reason",
        "image_t_ns",
        "vio_status",
        "processed_t_ns",
        "finished",
        "gnss_calibration",
    ):
        assert getattr(a, name) == getattr(b, name), name
    assert (a.tracks_px is None) == (b.tracks_px is None)
    if a.tracks_px is not None:
        assert np.array_equal(a.tracks_px, b.tracks_px)
    assert a.seg_T_enu_odom.keys() == b.seg_T_enu_odom.keys()
    assert all(np.array_equal(a.seg_T_enu_odom[k], b.seg_T_enu_odom[k]) for k in a.seg_T_enu_odom)


def test_stored_whole_run_is_the_computed_one_and_seeks_at_once(cached_drive, straight, tmp_path):
    """The first whole run of the open's thresholds is stored next to the cache; the next open
    shows it at once (a seek anywhere right after the open is a prefix) and holds the same values
    at every measurement; a live change then re-runs the estimator as usual."""
    log, cache = cached_drive
    mine = tmp_path / "cache"
    shutil.copytree(cache, mine)
    first = _cold_session(log, mine)
    try:
        _wait(lambda: _computed(first), what="the whole run")
        runs = mine / "viewer-runs"
        _wait(lambda: len(list(runs.glob("*.npz"))) == 1, 60, "the stored run")
        comp_a = first.engine.computed
        smoothed_a = first.engine.smoothed_trajectory()
    finally:
        first.close()
    second = _cold_session(log, mine)
    try:
        assert second.engine.stored is not None and second.engine.computed.finished
        assert second.preview["state"] == "ready"
        comp_b = second.engine.computed
        assert np.array_equal(comp_a.t_ns, comp_b.t_ns)
        n = len(comp_a)
        for k in sorted({0, 1, n // 7, n // 3, n // 2, (3 * n) // 4, n - 1, n}):
            _same_results(comp_a.prefix(k, 5, 0), comp_b.prefix(k, 5, 0))
        assert [t for t, _ in second.engine.smoothed_trajectory()] == [t for t, _ in smoothed_a]
        assert all(np.array_equal(x[1], y[1]) for x, y in zip(second.engine.smoothed_trajectory(), smoothed_a))
        end = second.data.info.duration_s
        t0 = time.perf_counter()
        second.seek(0.8 * end)
        assert time.perf_counter() - t0 < 1.0
        sel = straight[0] <= second.data.info.start_ns + round(0.8 * end * 1e9)
        assert np.array_equal(_global(second)[1], straight[1][sel])
        # a live change: the estimator runs again (from the cache entry), the shown part stays
        gen = second.status()["generation"]
        second.cut_gnss()
        _wait(lambda: second.engine.stored is None and second._hold is None, 60, "the re-run")
        assert second.status()["generation"] == gen and second.status()["odometry"]["source"] == "cache"
        second.seek(end)
        assert second.status()["figures"]["fixes_cut"] > 0
    finally:
        second.close()


def test_unusable_stored_run_is_recomputed(cached_drive, straight, tmp_path, caplog):
    """A stored run cut short or overwritten: a warning, deleted, the run computed as without it."""
    import logging

    log, cache = cached_drive
    mine = tmp_path / "cache"
    shutil.copytree(cache, mine)
    first = _cold_session(log, mine)
    try:
        _wait(lambda: _computed(first), what="the whole run")
    finally:
        first.close()
    (stored,) = list((mine / "viewer-runs").glob("*.npz"))
    stored.write_bytes(stored.read_bytes()[: stored.stat().st_size // 2])
    with caplog.at_level(logging.WARNING, logger="gvio.app.viewer.replay"):
        sess = _cold_session(log, mine)
    try:
        assert sess.engine.stored is None and "is unusable" in caplog.text
        sess.seek(sess.data.info.duration_s)
        assert np.array_equal(_global(sess)[1], straight[1])
    finally:
        sess.close()


def _tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = np.loadtxt(path, ndmin=2)
    return rows[:, 0], rows[:, 1:4]


def _stored_and_computed(log: Path, cache: Path, odom_source: str) -> tuple[ReplaySession, ReplaySession]:
    """A session opened on the run ``gvio run`` stored in ``cache``, and one computing it (no stored run)."""
    odom_cache.configure_viewer(False, str(cache))
    try:
        stored = ReplaySession(log, load_config(None, []), odom_source=odom_source)
        shutil.rmtree(cache / "viewer-runs")
        computed = ReplaySession(log, load_config(None, []), odom_source=odom_source)
    finally:
        odom_cache.configure_viewer(False, None)
    return stored, computed


def test_gvio_run_does_not_record_a_stored_run_again(cached_drive, tmp_path, monkeypatch):
    """A second ``gvio run`` of the same log, configuration and code finds the viewer's run stored:
    it neither records nor writes it again, marks it used (the folder keeps the newest), and its
    own outputs are those of the first run."""
    import os

    from gvio.app.viewer import runstore

    log, cache = cached_drive
    mine = tmp_path / "cache"
    shutil.copytree(cache / "odometry", mine / "odometry")
    args = ["run", str(log), "--odom-source", "vio", "--no-progress", "--cache-dir", str(mine)]
    assert cli([*args, "--out", str(tmp_path / "a")]) == 0
    (stored,) = list((mine / "viewer-runs").glob("*.npz"))
    os.utime(stored, (1.0e9, 1.0e9))
    saves = []
    monkeypatch.setattr(runstore, "save", lambda *a, **k: saves.append(a))
    assert cli([*args, "--out", str(tmp_path / "b")]) == 0
    assert saves == [] and list((mine / "viewer-runs").glob("*.npz")) == [stored]
    assert stored.stat().st_mtime > 1.0e9
    assert (tmp_path / "a" / "global.tum").read_bytes() == (tmp_path / "b" / "global.tum").read_bytes()


@pytest.mark.parametrize("odom_source", ["vio", "log"])
def test_gvio_run_stores_the_viewers_whole_run(cached_drive, tmp_path, odom_source):
    """``gvio run`` stores the viewer's whole run: the next ``gvio serve`` of the log opens with it
    (a seek anywhere at once) and it holds what the viewer computes itself at every sampled
    measurement, and the run's own global trajectories (global.tum, global_smoothed.tum)."""
    from gvio.estimator.geometry import reexpress_enu

    log, cache = cached_drive
    mine = tmp_path / "cache"
    shutil.copytree(cache / "odometry", mine / "odometry")  # the odometry entry, no stored run
    if odom_source == "log":
        log = tmp_path / "odom.mcap"
        sim = ["simulate", "--scenario", "urban_loop", "--seed", "3", "--duration", "30", "--no-images"]
        assert cli([*sim, "--no-progress", "--out", str(log)]) == 0
    out = tmp_path / "run"
    assert cli(["run", str(log), "--odom-source", odom_source, "--out", str(out), "--cache-dir", str(mine)]) == 0
    assert len(list((mine / "viewer-runs").glob("*.npz"))) == 1
    stored, computed = _stored_and_computed(log, mine, odom_source)
    try:
        assert stored.engine.stored is not None and stored.preview["state"] == "ready"
        t0 = time.perf_counter()
        stored.seek(0.8 * stored.data.info.duration_s)
        assert time.perf_counter() - t0 < 1.0
        assert computed.engine.stored is None
        _wait(lambda: _computed(computed), what="the whole run")
        a, b = stored.engine.computed, computed.engine.computed
        assert np.array_equal(a.t_ns, b.t_ns)
        n = len(a)
        for k in sorted({0, 1, n // 7, n // 3, n // 2, (3 * n) // 4, n - 1, n}):
            _same_results(a.prefix(k, 5, 0), b.prefix(k, 5, 0))
        sm_a, sm_b = stored.engine.smoothed_trajectory(), computed.engine.smoothed_trajectory()
        assert [t for t, _ in sm_a] == [t for t, _ in sm_b]
        assert all(np.array_equal(x[1], y[1]) for x, y in zip(sm_a, sm_b))
        metrics = __import__("json").loads((out / "metrics.json").read_text())
        est, log_origin = tuple(metrics["enu_origin_lla"]), stored.data.enu_origin_lla
        g = a.results.global_poses
        for name, (t_v, p_v) in {
            "global.tum": (g.t_ns[: g.n], g.p[: g.n]),
            "global_smoothed.tum": (np.array([t for t, _ in sm_a]), np.array([T[:3, 3] for _, T in sm_a])),
        }.items():
            t_run, p_run = _tum(out / name)
            assert len(t_run) == len(t_v) and np.abs(t_run - t_v * 1e-9).max() < 1e-6, name
            poses = [(int(t), np.block([[np.eye(3), p[:, None]], [np.zeros((1, 3)), 1]])) for t, p in zip(t_v, p_run)]
            p_log = np.array([T[:3, 3] for _, T in reexpress_enu(poses, est, log_origin)])
            assert np.abs(p_log - p_v).max() < 1e-6, name
    finally:
        stored.close()
        computed.close()


def test_full_cache_folder_gives_the_result_and_says_so(cached_drive, straight, tmp_path, monkeypatch):
    """A full cache folder: the odometry entry is larger than the folder's size bound (the worker
    process reads the bound), and the disk is full when the whole run is stored. The replay is
    right, the page says what was not kept and why, and nothing is left behind."""
    import errno

    log, _ = cached_drive
    cache = tmp_path / "cache"
    monkeypatch.setenv(odom_cache.ENV_MAX_MB, "0.001")

    def disk_full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez", disk_full)
    sess = _cold_session(log, cache)
    try:
        _wait(lambda: _computed(sess) and not sess.engine.feed.alive, what="the cold run")
        _wait(lambda: "store_note" in sess.preview, 60, "the stored run's note")
        sess.seek(sess.data.info.duration_s)
        assert np.array_equal(_global(sess)[1], straight[1])
        o = sess.status()["odometry"]
    finally:
        sess.close()
    assert "larger than the bound" in o["worker"]["cache"] and "not cached" in o["worker"]["cache"]
    assert "No space left on device" in o["preview"]["store_note"]
    page = odometry_html(o)
    assert "not cached" in page and "whole run not stored" in page and "No space left" in page
    assert not list(cache.rglob("*.mcap")) and not list(cache.rglob("*.npz")) and not list(cache.rglob("*.tmp"))


def test_a_failing_viewer_recording_leaves_gvio_runs_own(caplog):
    """The viewer's recorder in ``gvio run``: when its part fails, it stops and says so when the
    run ends; the run's own recording (fixes fed, stamps) goes on."""
    import logging

    from gvio.app.viewer.run_entry import ViewerRun, _NoLock, _RunRecorder
    from gvio.app.viewer.state import ComputedRun
    from gvio.estimator.pipeline import StepOutput
    from gvio.estimator.types import GnssFix

    class _Estimator:
        enu_origin_lla, collapses, calibration_estimate = None, 0, None

    pipeline = type("P", (), {"global_estimator": _Estimator()})()
    rec = _RunRecorder(_NoLock(), pipeline, ComputedRun(), None)

    def broken(*a):
        raise ValueError("a broken step")

    rec._draw = broken
    for t in (1, 2, 3):
        rec.add(GnssFix(t, 49.0, 8.4, 115.0, np.eye(3)), StepOutput())
    assert rec.failed == "ValueError: a broken step"
    assert (rec.fixes_fed, rec.first_t_ns, rec.last_t_ns) == (3, 1, 3)
    with caplog.at_level(logging.WARNING, logger="gvio.app.viewer.run_entry"):
        assert ViewerRun(Path("/nonexistent/run.npz"), rec).store(None) is None
    assert "its recording failed: ValueError: a broken step" in caplog.text
