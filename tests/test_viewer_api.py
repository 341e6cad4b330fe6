"""The viewer's JSON API (FastAPI TestClient) on a simulated log through the real estimator.

Everything is read from the API or the log itself (durations, mode timeline, fix counts), not
from the simulator's constants. The same ``ViewerApp`` also runs its viser scene, so these tests
exercise the scene updater concurrently with the API.
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from fastapi.testclient import TestClient

from gvio.app.viewer.replay import ReplayClock
from gvio.app.viewer.scene import ChunkedPolyline


# ------------------------------------------------------------------------------------------
# fixtures
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    from gvio.app.sim.simulate import simulate

    d = tmp_path_factory.mktemp("viewer_logs")
    simulate("tiny", 1, d / "clean.mcap", images=False, with_faults=False, progress=False)
    shutil.copy(d / "clean.mcap", d / "copy.mcap")
    (d / "notes.txt").write_text("not a log")
    return d


@pytest.fixture(scope="module")
def viewer(logs):
    from gvio.app.config import load_config
    from gvio.app.viewer.server import ViewerApp

    # the online GNSS calibration (issue 6) is off by default; on here so its live readout is tested
    cfg = load_config(
        None,
        ["global_fusion.calibration.estimate_time_offset=true", "global_fusion.calibration.estimate_lever_arm=true"],
    )
    v = ViewerApp(logs / "clean.mcap", config=cfg, speed=1.0, logs_dir=logs)
    yield v
    v.close()


@pytest.fixture(scope="module")
def client(viewer):
    with TestClient(viewer.app) as c:
        yield c


def _status(client) -> dict:
    r = client.get("/api/status")
    assert r.status_code == 200, r.text
    return r.json()


def _run_to_end(client, timeout: float = 60.0) -> dict:
    assert client.post("/api/playback", json={"action": "speed", "speed": "max"}).status_code == 200
    assert client.post("/api/playback", json={"action": "play"}).status_code == 200
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        s = _status(client)
        if s["finished"]:
            return s
        time.sleep(0.05)
    raise AssertionError("replay did not reach the end")


def _seek(client, t_s: float, timeout: float = 60.0) -> dict:
    """Seek and wait until it is shown (the request answers after at most a second, the seek
    still in progress then: ``status.seek``)."""
    r = client.post("/api/playback", json={"action": "seek", "t_s": t_s})
    assert r.status_code == 200, r.text
    s, t0 = r.json(), time.monotonic()
    while s["seek"] is not None:
        assert time.monotonic() - t0 < timeout, "the seek was not shown"
        time.sleep(0.05)
        s = _status(client)
    return s


def _reset(client) -> None:
    """Back to the start with the configured thresholds (a change at t=0 replaces the schedule)."""
    from gvio.app.config import GvioConfig
    from gvio.app.viewer.state import GatingParams

    client.post("/api/playback", json={"action": "pause"})
    _seek(client, 0.0)
    for o in client.get("/api/outages").json()["outages"]:
        client.delete(f"/api/outages/{o['id']}")
    assert (
        client.put("/api/params", json=GatingParams.from_config(GvioConfig().global_fusion).model_dump()).status_code
        == 200
    )


# ------------------------------------------------------------------------------------------
# pure parts
# ------------------------------------------------------------------------------------------
def test_replay_clock_pause_speed_seek():
    now = [100.0]
    c = ReplayClock(start_ns=0, speed=1.0, now=lambda: now[0])
    assert c.target_ns() == 0
    c.play(0)
    now[0] += 2.0
    assert c.target_ns() == pytest.approx(2e9)
    c.set_speed(4.0, int(c.target_ns()))
    now[0] += 1.0
    assert c.target_ns() == pytest.approx(6e9)
    c.pause(int(c.target_ns()))
    now[0] += 10.0
    assert c.target_ns() == pytest.approx(6e9)
    c.seek(1_000_000_000)
    assert c.target_ns() == pytest.approx(1e9)
    c.set_speed(1000.0, 0)
    c.play(0)
    assert math.isinf(c.target_ns())
    with pytest.raises(Exception, match="at least 0.25"):
        c.set_speed(0.1, 0)


def test_viewer_reexpresses_estimator_poses_in_the_log_enu_frame():
    """The viewer's recorder moves a pose from the estimator's ENU frame to the log's with the
    geometry module: the position through geodetic coordinates, the rotation between the tangent
    frames (orthonormal); identity when both frames are the same."""
    import pymap3d

    from gvio.app.viewer.replay import ViewerRecorder

    a = (49.0069, 8.4037, 115.0)
    b = (49.00691, 8.40384, 116.1)
    rec = ViewerRecorder.__new__(ViewerRecorder)
    rec.log_origin = b
    rec.global_estimator = SimpleNamespace(enu_origin_lla=a)
    rec.est_origin, rec._R_log_est = None, None
    rec._note_origin()
    T = np.eye(4)
    T[:3, 3] = (123.0, -45.0, 3.0)
    lat, lon, alt = pymap3d.enu2geodetic(*T[:3, 3], *a)
    T_b = rec.to_log_enu(T)
    assert np.allclose(T_b[:3, 3], pymap3d.geodetic2enu(lat, lon, alt, *b), atol=1e-6)
    assert np.allclose(T_b[:3, :3].T @ T_b[:3, :3], np.eye(3), atol=1e-9)
    rec.log_origin = a
    rec.est_origin, rec._R_log_est = None, None
    rec._note_origin()
    assert rec.to_log_enu(T) is T


class _RecordingScene:
    """Stands in for viser's scene API: records what each call would send."""

    def __init__(self):
        self.added: list[tuple[str, int]] = []
        self.updates: list[int] = []

    def add_line_segments(self, name, points, colors, **kw):
        self.added.append((name, len(points)))
        scene = self

        class H:
            def __setattr__(self, k, v):
                if k == "points":
                    scene.updates.append(len(v))
                object.__setattr__(self, k, v)

            def remove(self):
                pass

        return H()


def test_chunked_polyline_sends_constant_size_tail():
    sc = _RecordingScene()
    line = ChunkedPolyline(sc, "/t", chunk=100)
    rng = np.random.default_rng(0)
    for _ in range(300):
        p = np.cumsum(rng.normal(size=(7, 3)), axis=0)
        line.extend(p, np.zeros((7, 3), np.uint8))
        line.flush()
    total_segments = 300 * 7 - 1
    frozen = [n for name, n in sc.added if "/c" in name]
    assert sum(frozen) + (sc.updates[-1] if sc.updates else 0) == total_segments
    assert all(n == 100 for n in frozen)
    assert max(sc.updates) <= 100 + 7  # a re-send never grows with the length of the line


# ------------------------------------------------------------------------------------------
# API
# ------------------------------------------------------------------------------------------
def test_page_static_and_openapi(client):
    r = client.get("/")
    assert r.status_code == 200
    assert "<title>gvio viewer</title>" in r.text and "/static/favicon.svg" in r.text
    assert client.get("/static/favicon.svg").status_code == 200
    assert client.get("/static/../app/config.py").status_code == 404
    spec = client.get("/openapi.json").json()
    for path in (
        "/api/status",
        "/api/playback",
        "/api/params",
        "/api/outages",
        "/api/gnss/cut",
        "/api/trajectories/{name}",
        "/api/logs",
        "/api/logs/upload",
        "/api/refuse",
    ):
        assert path in spec["paths"], path
    assert client.get("/docs").status_code == 200


def test_status_before_play(client, viewer):
    _reset(client)
    _seek(client, 0.0)
    s = _status(client)
    assert s["log"] == "clean.mcap" and not s["playing"]
    assert s["t_s"] == pytest.approx(0.0, abs=0.2)
    assert s["duration_s"] == pytest.approx(viewer.session.data.info.duration_s)
    # a fix at the log's start: GNSS-only poses from it until the odometry is aligned
    first_fix_s = (viewer.session.data.fixes[0].t_ns - viewer.session.data.info.start_ns) * 1e-9
    assert s["mode"] == ("GNSS_ONLY" if first_fix_s <= s["t_s"] else "INITIALIZING")


def test_run_to_end_produces_figures(client, viewer):
    _reset(client)
    s = _run_to_end(client)
    f = s["figures"]
    n_fixes = len(viewer.session.data.fixes)
    assert f["fixes_received"] + f["fixes_cut"] == n_fixes
    assert f["global_poses"] > 0
    assert 0 < f["global_rmse_m"] < 1e3 and 0 < f["local_rmse_m"] < 1e3
    assert 0 < f["gnss_available_rate"] <= 1
    modes = client.get("/api/modes").json()
    assert modes and modes[-1]["mode"] == s["mode"]
    assert any(m["mode"] == "FUSED" for m in modes)
    cal = s["gnss_calibration"]  # online GNSS time offset / lever arm (issue 6), live in the status
    assert cal is not None and cal["estimating_time_offset"] and cal["time_offset_sigma_s"] > 0
    from gvio.app.viewer.scene import figures_html

    assert "GNSS time offset" in figures_html(s) and "GNSS lever arm" in figures_html(s)


def test_backwards_seek_reruns_deterministically(client):
    _reset(client)
    dur = _status(client)["duration_s"]
    _seek(client, 0.8 * dur)
    first = client.get("/api/trajectories/global?format=tum").text
    gen = _status(client)["generation"]
    s = _seek(client, 0.3 * dur)
    assert s["generation"] == gen + 1 and s["t_s"] <= 0.3 * dur + 0.1
    _seek(client, 0.8 * dur)
    again = client.get("/api/trajectories/global?format=tum").text
    assert first == again and len(first.splitlines()) > 10


def test_step_advances_one_global_pose(client):
    _reset(client)
    dur = _status(client)["duration_s"]
    _seek(client, 0.6 * dur)
    n0 = _status(client)["figures"]["global_poses"]
    s = client.post("/api/playback", json={"action": "step"}).json()
    assert s["figures"]["global_poses"] == n0 + 1 and not s["playing"]


def test_params_get_set_and_validation(client, viewer):
    _reset(client)
    body = client.get("/api/params").json()
    assert set(body["bounds"]) == set(body["params"])
    r = client.patch("/api/params", json={"sigma_rms_threshold_m": 3.5, "huber_k": 2.0})
    assert r.status_code == 200
    assert r.json()["params"]["sigma_rms_threshold_m"] == 3.5
    assert client.get("/api/params").json()["params"]["huber_k"] == 2.0
    assert viewer.scene is not None
    time.sleep(0.3)  # the scene updater mirrors API changes into the sliders
    assert viewer.scene.sliders["sigma_rms_threshold_m"].value == pytest.approx(3.5)
    assert client.patch("/api/params", json={"chi2_confidence": 1.5}).status_code == 422
    assert client.put("/api/params", json={"huber_k": 1.0}).status_code == 422  # PUT needs every field
    assert client.get("/api/params").json()["params"]["sigma_rms_threshold_m"] == 3.5


def test_concurrent_param_changes_do_not_deadlock(client):
    _reset(client)
    _seek(client, 0.0)
    client.post("/api/playback", json={"action": "speed", "speed": 2.0})
    client.post("/api/playback", json={"action": "play"})
    errors: list[str] = []
    sent: list[float] = []

    def hammer(k: int) -> None:
        for i in range(15):
            v = 1.0 + (k * 15 + i) % 40 * 0.25
            sent.append(v)
            r = client.patch("/api/params", json={"sigma_rms_threshold_m": v, "chi2_window": 1 + i % 3})
            if r.status_code != 200:
                errors.append(r.text)

    threads = [threading.Thread(target=hammer, args=(k,)) for k in range(6)]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not any(t.is_alive() for t in threads), "parameter changes deadlocked"
    assert not errors
    assert time.monotonic() - t0 < 30
    final = client.get("/api/params").json()["params"]["sigma_rms_threshold_m"]
    assert final in sent
    t1 = _status(client)["t_s"]
    time.sleep(0.5)
    s = _status(client)
    assert s["t_s"] > t1 or s["finished"], "replay stopped moving"
    client.post("/api/playback", json={"action": "pause"})


def test_gnss_cut_gives_vio_only_and_restore_gives_fused(client, viewer):
    _reset(client)
    _run_to_end(client)
    fused_at = next(m["t_s"] for m in client.get("/api/modes").json() if m["mode"] == "FUSED")
    timeout_s = viewer.config.global_fusion.gnss_timeout_s
    dur = _status(client)["duration_s"]
    t_cut = fused_at + 1.0
    assert t_cut + 3 * timeout_s < dur
    _seek(client, t_cut)
    assert _status(client)["mode"] == "FUSED"
    out = client.post("/api/gnss/cut").json()
    assert out["gnss_cut"] and out["outages"][-1]["end_s"] is None
    s = _seek(client, t_cut + timeout_s + 1.0)
    assert s["gnss_cut"] and s["mode"] == "VIO_ONLY", s
    assert s["figures"]["fixes_cut"] > 0
    out = client.post("/api/gnss/restore").json()
    assert not out["gnss_cut"] and out["outages"][-1]["end_s"] == pytest.approx(t_cut + timeout_s + 1.0, abs=0.2)
    s = _seek(client, min(t_cut + 3 * timeout_s + 2.0, dur))
    assert not s["gnss_cut"] and s["mode"] == "FUSED", s
    # the cut is now an interval: a re-run from the start reproduces the VIO-only stretch
    _seek(client, 0.0)
    s = _run_to_end(client)
    modes = client.get("/api/modes").json()
    assert any(m["mode"] == "VIO_ONLY" and t_cut <= m["t_s"] <= t_cut + timeout_s + 0.5 for m in modes)
    assert s["figures"]["fixes_cut"] > 0


def test_outage_intervals_add_remove_and_apply_on_rerun(client):
    _reset(client)
    s = _run_to_end(client)
    dur = s["duration_s"]
    fused_at = next(m["t_s"] for m in client.get("/api/modes").json() if m["mode"] == "FUSED")
    a, b = fused_at + 1.0, min(fused_at + 6.0, dur - 1.0)
    r = client.post("/api/outages", json={"start_s": a, "end_s": b})
    assert r.status_code == 200
    oid = r.json()["outages"][-1]["id"]
    assert client.post("/api/outages", json={"start_s": 5.0, "end_s": 2.0}).status_code == 400
    client.post("/api/playback", json={"action": "restart"})
    s = _run_to_end(client)
    assert s["figures"]["fixes_cut"] > 0
    modes = client.get("/api/modes").json()
    assert any(m["mode"] == "VIO_ONLY" and a <= m["t_s"] <= b for m in modes)
    gnss = client.get("/api/trajectories/gnss?format=geojson").json()
    cut = [f for f in gnss["features"] if f["properties"]["cut"]]
    start_ns = _status(client)["t_ns"] - round(dur * 1e9)
    assert cut and all(a - 1e-6 <= (f["properties"]["t_ns"] - start_ns) / 1e9 < b + 1e-6 for f in cut)
    assert client.delete(f"/api/outages/{oid}").status_code == 200
    assert client.delete(f"/api/outages/{oid}").status_code == 404


def test_exports_every_trajectory_and_format(client, viewer):
    _reset(client)
    s = _run_to_end(client)
    listing = client.get("/api/trajectories").json()
    names = [t["name"] for t in listing]
    client.post("/api/refuse")
    for name in names:
        for fmt in ("tum", "csv", "geojson", "kml"):
            r = client.get(f"/api/trajectories/{name}?format={fmt}")
            assert r.status_code == 200, (name, fmt, r.text)
            assert "attachment" in r.headers["content-disposition"]
            text = r.text
            if fmt == "tum":
                rows = np.loadtxt(text.splitlines(), ndmin=2)
                assert rows.shape[1] == 8
                assert np.allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-6)
                if name == "global":
                    assert len(rows) == s["figures"]["global_poses"]
            elif fmt == "csv":
                assert text.splitlines()[0].startswith("t_ns,t,east_m,north_m,up_m")
            elif fmt == "geojson":
                g = json.loads(text)
                assert g["type"] == "FeatureCollection" and g["features"]
                c = g["features"][0]["geometry"]["coordinates"]
                lon, lat = (c[0] if isinstance(c[0], list) else c)[:2]
                o = viewer.session.data.enu_origin_lla
                assert abs(lat - o[0]) < 0.05 and abs(lon - o[1]) < 0.05
            else:
                root = ET.fromstring(text.encode())
                assert root.tag.endswith("kml")
    # ground truth export equals the log's ground truth
    from gvio.app.logio import open_log

    gt = list(open_log(viewer.session.data.path).measurements(kinds=("ground_truth",)))
    rows = np.loadtxt(client.get("/api/trajectories/ground_truth?format=tum").text.splitlines())
    assert len(rows) == len(gt)
    assert np.allclose(rows[:, 1:4], [g.T_enu_body[:3, 3] for g in gt], atol=1e-5)
    assert client.get("/api/trajectories/global?format=xml").status_code == 400
    assert client.get("/api/trajectories/nope?format=tum").status_code == 404


def test_refuse_reports_new_beside_old(client):
    _reset(client)
    _run_to_end(client)
    r1 = client.post("/api/refuse")
    assert r1.status_code == 200, r1.text
    a = r1.json()
    assert a["n_poses"] > 0 and a["new_rmse_m"] > 0 and a["old_rmse_m"] > 0
    client.patch("/api/params", json={"huber_k": 0.5, "sigma_rms_threshold_m": 1.0})
    b = client.post("/api/refuse").json()
    assert b["old_rmse_m"] == pytest.approx(a["new_rmse_m"])
    assert b["params"]["huber_k"] == 0.5


def test_refuse_shows_progress_while_the_replay_answers(client, viewer, monkeypatch):
    """A re-fuse runs on its own thread: the status answers and shows its progress meanwhile,
    and the replay can be sought while it runs."""
    import threading

    from gvio.app.viewer import replay as replay_mod

    real = replay_mod.refusion

    def slow_refusion(*args, on_step=None, **kw):  # the same re-fusion, slowed down to be watched
        def step(m, out):
            time.sleep(0.001)
            on_step(m, out)

        return real(*args, on_step=step, **kw)

    monkeypatch.setattr(replay_mod, "refusion", slow_refusion)
    _reset(client)
    _run_to_end(client)
    dur = _status(client)["duration_s"]
    done = {}
    # (the session's own call on the thread: one TestClient is not for two threads at once)
    th = threading.Thread(target=lambda: done.update(r=viewer.session.refuse()))
    th.start()
    seen, walls = [], []
    while th.is_alive():
        t0 = time.perf_counter()
        s = _status(client)
        walls.append(time.perf_counter() - t0)
        if s["refuse"]["running"] and s["refuse"]["progress"]:
            seen.append(dict(s["refuse"]["progress"]))
        time.sleep(0.05)
    th.join()
    assert done["r"].n_poses > 0
    assert len(seen) >= 3 and max(walls) < 1.0
    p = seen[-1]
    assert 0 < p["done"] <= p["total"] and p["phase"] and p["runs"] in (1, 2)
    assert [q["done"] for q in seen if q["run"] == p["run"]] == sorted(q["done"] for q in seen if q["run"] == p["run"])
    assert not _status(client)["refuse"]["running"]
    from gvio.app.viewer.scene import refuse_progress_html

    assert "%" in refuse_progress_html(p)
    _seek(client, 0.5 * dur)  # (and the replay is not blocked after it)


def test_websocket_proxy_and_disconnect_keeps_replay(client, viewer):
    """A browser-like websocket client through the proxy (real uvicorn), then it disconnects."""
    import asyncio

    import websockets
    from conftest import serving

    _reset(client)
    with serving(viewer, close=False) as base, _paused_after(client):
        port = int(base.rsplit(":", 1)[1])
        client.post("/api/playback", json={"action": "speed", "speed": 1.0})
        client.post("/api/playback", json={"action": "play"})

        async def connect_and_drop() -> list[bytes]:
            async with websockets.connect(
                f"ws://127.0.0.1:{port}/", subprotocols=["viser-v1.1.1"], max_size=None
            ) as ws:
                assert ws.subprotocol == "viser-v1.1.1"
                return [await asyncio.wait_for(ws.recv(), 10) for _ in range(3)]

        frames = asyncio.run(connect_and_drop())
        assert all(len(f) > 16 for f in frames)  # viser's framing: two 8-byte sizes, then the payload
        t1 = _status(client)["t_s"]
        time.sleep(0.6)
        s = _status(client)
        assert s["playing"] and s["t_s"] > t1

        # a client without viser's subprotocol is refused, the server keeps serving
        async def no_protocol():
            with pytest.raises(websockets.exceptions.InvalidHandshake):
                async with websockets.connect(f"ws://127.0.0.1:{port}/") as ws:
                    await asyncio.wait_for(ws.recv(), 5)

        asyncio.run(no_protocol())
        assert _status(client)["playing"]


@contextlib.contextmanager
def _paused_after(client):
    try:
        yield
    finally:
        client.post("/api/playback", json={"action": "pause"})


def test_logs_listing_open_and_traversal(client, logs):
    body = client.get("/api/logs").json()
    names = [e["name"] for e in body["logs"]]
    assert names[:2] == ["clean.mcap", "copy.mcap"] and "notes.txt" not in names
    for bad in ("../clean.mcap", "/etc/passwd", "..", "a/../../b.mcap", "..\\x.mcap"):
        r = client.post("/api/logs/open", json={"name": bad})
        assert r.status_code == 400, (bad, r.text)
    assert client.post("/api/logs/open", json={"name": "missing.mcap"}).status_code == 404
    assert client.post("/api/logs/open", json={"name": "notes.txt"}).status_code == 404
    r = client.post("/api/logs/open", json={"name": "copy.mcap"})
    assert r.status_code == 200 and r.json()["log"] == "copy.mcap"
    r = client.post("/api/logs/open", json={"name": "clean.mcap"})
    assert r.status_code == 200 and r.json()["log"] == "clean.mcap"


def test_bad_uploads_are_rejected_and_server_keeps_serving(client, viewer, logs):
    good = (logs / "clean.mcap").read_bytes()
    cases = [
        ("text.mcap", b"hello, not a log", 415),
        ("empty.mcap", b"", 415),
        ("truncated.mcap", good[:300], 422),
    ]
    for name, data, code in cases:
        r = client.post("/api/logs/upload", files={"file": (name, data, "application/octet-stream")})
        assert r.status_code == code, (name, r.text)
        assert r.json()["detail"]
    old = viewer.max_upload_bytes
    viewer.max_upload_bytes = 1000
    try:
        r = client.post("/api/logs/upload", files={"file": ("big.mcap", good, "application/octet-stream")})
        assert r.status_code == 413
    finally:
        viewer.max_upload_bytes = old
    assert _status(client)["log"] == "clean.mcap"
    r = client.post("/api/logs/upload", files={"file": ("../../evil name.mcap", good, "application/octet-stream")})
    assert r.status_code == 200, r.text
    assert r.json()["log"].startswith("uploaded/") and "/.." not in r.json()["log"]
    listed = [e["name"] for e in client.get("/api/logs").json()["logs"]]
    assert r.json()["log"] in listed
    assert all(p.parent == viewer.upload_dir for p in viewer.upload_dir.iterdir())
    assert client.post("/api/logs/open", json={"name": "clean.mcap"}).status_code == 200


def test_log_without_odometry_opens_gnss_only_and_one_with_nothing_is_refused(client, tmp_path):
    """A GNSS-only log (no /odom, no images) replays GNSS-only, as ``gvio run`` runs it; a valid
    MCAP with nothing the replay can use (IMU only) -> 422 naming what is missing, old log kept."""
    from gvio.app.logio import LogWriter
    from gvio.estimator.types import GnssFix, ImuSample

    imu_only = tmp_path / "imu_only.mcap"
    with LogWriter(imu_only) as w:
        for i in range(20):
            w.write_imu(ImuSample(1_700_000_000_000_000_000 + i * 10_000_000, np.zeros(3), np.array([0, 0, 9.81])))
    r = client.post(
        "/api/logs/upload", files={"file": ("imu_only.mcap", imu_only.read_bytes(), "application/octet-stream")}
    )
    assert r.status_code == 422 and "odom" in r.json()["detail"] and "GNSS" in r.json()["detail"]
    assert _status(client)["log"] == "clean.mcap"
    path = tmp_path / "gnss_only.mcap"
    with LogWriter(path) as w:
        for i in range(20):
            w.write_gnss(GnssFix(1_700_000_000_000_000_000 + i * 100_000_000, 49.0, 8.4, 100.0, np.eye(3)))
    r = client.post(
        "/api/logs/upload", files={"file": ("gnss_only.mcap", path.read_bytes(), "application/octet-stream")}
    )
    assert r.status_code == 200, r.text
    assert _status(client)["log"].endswith("gnss_only.mcap")


def test_seek_beyond_the_computed_run_answers_at_once_and_lands(logs, tmp_path, monkeypatch):
    """A seek the run has not reached (the estimator slowed to ~50 measurements a second from
    2 s into the log until the test lets it go; no stored run of the log, whose whole run another
    test may have stored): the request answers within about a second with the seek in progress
    (target, how far computed), the API answers meanwhile, the page says how far it is, and once
    the estimator goes at full speed the playhead lands on the target."""
    import threading

    from gvio.app.viewer.replay import default_pipeline_factory
    from gvio.app.viewer.scene import status_html
    from gvio.app.viewer.server import ViewerApp

    release = threading.Event()
    first_t_ns: list[int] = []

    def held_pipeline(cfg, calibration, odom_source):
        p = default_pipeline_factory(cfg, calibration, odom_source)
        feed = p.feed

        def held_feed(m):
            first_t_ns[:1] = first_t_ns[:1] or [m.t_ns]
            if m.t_ns - first_t_ns[0] > 2 * 10**9 and not release.is_set():
                time.sleep(0.02)  # between measurements the engine's thread still serves commands
            return feed(m)

        p.feed = held_feed
        return p

    monkeypatch.setenv("GVIO_CACHE_DIR", str(tmp_path / "cache"))
    v = ViewerApp(logs / "clean.mcap", pipeline_factory=held_pipeline, with_scene=False)
    try:
        with TestClient(v.app) as c:
            target = 0.9 * _status(c)["duration_s"]
            t0 = time.monotonic()
            r = c.post("/api/playback", json={"action": "seek", "t_s": target})
            assert r.status_code == 200 and time.monotonic() - t0 < 2.5
            s = r.json()
            assert s["seek"] is not None and s["seek"]["target_s"] == pytest.approx(target)
            assert s["seek"]["computed_s"] < target
            assert "computing the run to" in status_html(s)
            t1 = time.monotonic()
            assert _status(c)["seek"] is not None and time.monotonic() - t1 < 0.5
            release.set()
            s = _seek(c, target)  # waits until it is shown
            assert s["seek"] is None and target - 0.5 <= s["t_s"] <= target
            assert s["figures"]["global_poses"] > 0 and "computing the run" not in status_html(s)
    finally:
        release.set()
        v.close()
