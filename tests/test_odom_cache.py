"""The odometry cache: a warm ``gvio run`` gives the cold run's bytes; bad entries and folders never cost the result.

One short simulated drive with images (12 s of ``urban_loop``: the VIO initialises after the
stationary start and tracks for ~5 s) is run once without the cache as the reference.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import simulate_urban_loop

from gvio.app import odom_cache
from gvio.app.cli import main as cli
from gvio.app.config import load_config

BYTE_FILES = ("global.tum", "global_smoothed.tum", "local.tum", "gnss.csv", "modes.csv", "global_lla.csv")
TIMING_KEYS = {"run_time_s", "real_time_factor", "run_cpu_s", "stage_time_ms", "update_time_ms", "log"}


def _figures(m: dict) -> dict:
    return {k: v for k, v in m.items() if k not in TIMING_KEYS}


def _same_outputs(a: Path, b: Path) -> None:
    """Trajectories, decisions and modes byte for byte; metrics figure for figure (timings aside)."""
    for f in BYTE_FILES:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    ma, mb = (_figures(json.loads((d / "metrics.json").read_text())) for d in (a, b))
    assert ma == mb


def _run(log: Path, out: Path, cache_dir: Path | None, *extra: str) -> None:
    cache = ["--no-cache"] if cache_dir is None else ["--cache-dir", str(cache_dir)]
    assert cli(["run", str(log), "--odom-source", "vio", "--out", str(out), "--no-progress", *cache, *extra]) == 0


def _entries(cache_dir: Path) -> list[Path]:
    return sorted((cache_dir / "odometry").glob("*.mcap"))


def _leftovers(cache_dir: Path) -> list[Path]:
    return [p for p in (cache_dir / "odometry").iterdir() if p.suffix == ".tmp"]


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    d = tmp_path_factory.mktemp("drive")
    log = d / "ul12.mcap"
    simulate_urban_loop(log, 12)
    ref = d / "ref"
    _run(log, ref, None)
    assert len((ref / "local.tum").read_text().splitlines()) > 50  # the VIO tracked
    assert len((ref / "global.tum").read_text().splitlines()) > 10
    return log, ref


@pytest.fixture(scope="module")
def warm_cache(drive, tmp_path_factory):
    """A cache folder holding the drive's entry (made by a cold run, checked against the reference)."""
    log, ref = drive
    cache = tmp_path_factory.mktemp("cache")
    cold = tmp_path_factory.mktemp("cold")
    _run(log, cold, cache)
    _same_outputs(ref, cold)
    assert len(_entries(cache)) == 1 and not _leftovers(cache)
    return cache


def test_warm_run_gives_the_cold_runs_bytes(drive, warm_cache, tmp_path, caplog):
    log, ref = drive
    with caplog.at_level(logging.INFO, logger="gvio.app.odom_cache"):
        _run(log, tmp_path / "warm", warm_cache)
    assert "odometry cache: hit" in caplog.text
    _same_outputs(ref, tmp_path / "warm")
    # fusion settings are not part of the key: another gating threshold is still a hit
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="gvio.app.odom_cache"):
        _run(log, tmp_path / "warm99", warm_cache, "--set", "global_fusion.gating.chi2_confidence=0.99")
    assert "odometry cache: hit" in caplog.text


def test_entry_is_a_log_that_fuses_to_the_same_result(drive, warm_cache, tmp_path):
    """``--odom-source log`` on the entry, with the fusion settings of the VIO source, gives the same bytes."""
    from gvio.app.logio.reader import open_log
    from gvio.app.odometry_sources import effective_config

    _, ref = drive
    entry = _entries(warm_cache)[0]
    reader = open_log(entry)
    assert reader.has("odom") and reader.has("gnss") and reader.has("imu") and not reader.has("image")
    cfg = effective_config(load_config(None, []), "log", reader.metadata)
    assert cfg.global_fusion.odom_covariance == "absolute"
    topics = {t.topic: t.msgtype for t in reader.summary().topics}
    assert topics["/vio/status"] == "diagnostic_msgs/msg/DiagnosticArray"
    assert topics["/vio/tracks"] == "visualization_msgs/msg/ImageMarker"
    out = tmp_path / "fromlog"
    args = ["--no-gnss-calibration", "--set", "global_fusion.odom_covariance=ignore"]
    assert cli(["run", str(entry), "--odom-source", "log", "--out", str(out), "--no-progress", *args]) == 0
    for f in ("global.tum", "global_smoothed.tum", "local.tum", "gnss.csv", "modes.csv"):
        assert (out / f).read_bytes() == (ref / f).read_bytes(), f


def test_entry_opens_with_rosbags(warm_cache):
    """A second MCAP implementation reads the entry's messages (what Foxglove-like tools rely on)."""
    from rosbags.highlevel import AnyReader

    entry = _entries(warm_cache)[0]
    with AnyReader([entry]) as r:
        conns = [c for c in r.connections if c.topic in ("/odom", "/vio/status", "/vio/tracks")]
        n = {}
        for conn, _t, raw in r.messages(connections=conns):
            msg = r.deserialize(raw, conn.msgtype)
            n[conn.topic] = n.get(conn.topic, 0) + 1
            if conn.topic == "/vio/tracks":
                assert msg.type == 8 and len(msg.points) == len(msg.outline_colors)
    assert n["/odom"] > 50 and n["/vio/status"] == n["/vio/tracks"]


def test_truncated_entry_is_recomputed(drive, warm_cache, tmp_path, caplog):
    log, ref = drive
    cache = tmp_path / "cache"
    shutil.copytree(warm_cache, cache)
    entry = _entries(cache)[0]
    data = entry.read_bytes()
    entry.write_bytes(data[: len(data) // 2])
    with caplog.at_level(logging.INFO, logger="gvio.app.odom_cache"):
        _run(log, tmp_path / "out", cache)
    assert "unusable" in caplog.text and "odometry cache: hit" not in caplog.text
    _same_outputs(ref, tmp_path / "out")
    entry = _entries(cache)[0]
    assert entry.stat().st_size > len(data) // 2
    odom_cache.load_entry(entry, entry.stem)  # written again, whole


def test_corrupt_entry_is_detected(warm_cache, tmp_path):
    """A flipped byte in the replay data, or an entry for another key, is never read as a result."""
    entry = _entries(warm_cache)[0]
    key = entry.stem
    meta, _ = odom_cache.load_entry(entry, key)
    data = bytearray(entry.read_bytes())
    at = data.find(b"vio_replay.npz") + 200  # inside the attachment's payload
    data[at] ^= 0xFF
    bad = tmp_path / f"{key}.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(odom_cache.CacheEntryInvalid):
        odom_cache.load_entry(bad, key)
    with pytest.raises(odom_cache.CacheEntryInvalid):
        odom_cache.load_entry(entry, "0" * 32)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 100)
    with pytest.raises(odom_cache.CacheEntryInvalid):
        odom_cache.load_entry(junk, key)
    assert meta["frames"] == str(int(meta["frames"]))


def _unwritable_dir(tmp_path: Path) -> Path:
    """A cache folder that cannot be created or written, as root too (its parent is a file)."""
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        return ro / "cache"
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("")
    return blocker / "cache"


def test_read_only_cache_gives_the_result_and_one_warning(drive, tmp_path, caplog):
    log, ref = drive
    with caplog.at_level(logging.WARNING, logger="gvio.app.odom_cache"):
        _run(log, tmp_path / "out", _unwritable_dir(tmp_path))
    _same_outputs(ref, tmp_path / "out")
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "not cached" in warnings[0].getMessage()


def test_full_cache_gives_the_result_and_one_warning(drive, tmp_path, caplog, monkeypatch):
    log, ref = drive
    real = odom_cache.write_entry

    def disk_full(stream, *a, **k):
        stream.write(b"\x89MCAP0\r\n" + b"\0" * 4096)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(odom_cache, "write_entry", disk_full)
    cache = tmp_path / "cache"
    with caplog.at_level(logging.WARNING, logger="gvio.app.odom_cache"):
        _run(log, tmp_path / "out", cache)
    monkeypatch.setattr(odom_cache, "write_entry", real)
    _same_outputs(ref, tmp_path / "out")
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "is full" in warnings[0] and "No space left" in warnings[0]
    assert not _entries(cache) and not _leftovers(cache)


def test_two_writers_at_once(drive, tmp_path):
    """Two processes computing and storing the same entry: both results right, one whole entry."""
    log, ref = drive
    cache = tmp_path / "cache"
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "gvio.app.cli",
                "run",
                str(log),
                "--odom-source",
                "vio",
                "--no-progress",
                "--cache-dir",
                str(cache),
                "--out",
                str(tmp_path / f"out{i}"),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )  # fmt: skip
        for i in range(2)
    ]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err.decode()[-2000:]
    for i in range(2):
        _same_outputs(ref, tmp_path / f"out{i}")
    entries = _entries(cache)
    assert len(entries) == 1 and not _leftovers(cache)
    odom_cache.load_entry(entries[0], entries[0].stem)  # whole and valid
    _run(log, tmp_path / "warm", cache)
    _same_outputs(ref, tmp_path / "warm")


def test_changed_log_is_not_served_the_old_entry(drive, warm_cache, tmp_path, caplog):
    """The same path rewritten with another drive: a miss, and the new drive's result."""
    log, _ = drive
    moved = tmp_path / "ul12.mcap"
    shutil.copy(log, moved)
    cache = tmp_path / "cache"
    shutil.copytree(warm_cache, cache)
    _run(moved, tmp_path / "first", cache)  # a hit: same content at another path
    args = ["simulate", "--scenario", "urban_loop", "--seed", "2", "--duration", "12", "--no-progress"]
    assert cli([*args, "--out", str(moved)]) == 0
    with caplog.at_level(logging.INFO, logger="gvio.app.odom_cache"):
        _run(moved, tmp_path / "second", cache)
    assert "odometry cache: miss" in caplog.text
    _run(moved, tmp_path / "ref2", None)
    _same_outputs(tmp_path / "ref2", tmp_path / "second")
    assert len(_entries(cache)) == 2


def test_content_hash_sees_an_in_place_change_with_the_old_mtime(tmp_path):
    cache = odom_cache.OdomCache(tmp_path / "cache")
    f = tmp_path / "log.mcap"
    f.write_bytes(b"a" * 10000)
    st = f.stat()
    h1 = odom_cache.content_hash([f], cache)
    assert odom_cache.content_hash([f], cache) == h1  # memoised
    with open(f, "r+b") as fh:
        fh.seek(5000)
        fh.write(b"b")
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))  # same size, same mtime: ctime still moves
    assert odom_cache.content_hash([f], cache) != h1


def test_key_follows_the_vio_config_not_the_fusion():
    base = load_config(None, [])
    k = odom_cache.entry_key("c", base, "v")
    assert odom_cache.entry_key("c", load_config(None, ["global_fusion.huber_k=2.0"]), "v") == k
    assert odom_cache.entry_key("c", load_config(None, ["vio.max_features=77"]), "v") != k
    assert odom_cache.entry_key("d", base, "v") != k and odom_cache.entry_key("c", base, "w") != k


def test_lru_eviction_and_the_cache_command(tmp_path, capsys):
    cache = odom_cache.OdomCache(tmp_path, limit_bytes=2500)
    cache.dir.mkdir(parents=True)
    for i, name in enumerate(["old", "mid", "new"]):
        p = cache.dir / f"{name}.mcap"
        p.write_bytes(b"x" * 1000)
        os.utime(p, (1000 + i, 1000 + i))
    cache.touch(cache.dir / "old.mcap")  # used now: the least recently used is "mid"
    removed = cache.evict()
    assert [p.stem for p in removed] == ["mid"]
    assert cli(["cache", "list", "--cache-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "2 entries" in out and "INCOMPLETE/CORRUPT" in out
    assert cli(["cache", "clear", "--cache-dir", str(tmp_path)]) == 0
    assert "removed 2 file(s)" in capsys.readouterr().out
    assert not list(cache.dir.glob("*.mcap"))


def _viewer_replay(log: Path, cfg) -> tuple[np.ndarray, np.ndarray, list]:
    """Run the viewer's replay engine over the whole log: (global t, global p, VIO statuses)."""
    from gvio.app.viewer.replay import ReplayEngine, load_log
    from gvio.app.viewer.state import ViewerState

    data = load_log(log, cfg, odom_source="vio")
    engine = ReplayEngine(ViewerState(cfg.global_fusion), data, cfg)
    engine.restart()
    statuses = []
    while engine.feed_next():
        statuses.append(engine.results.vio_status)
    t, p, _, _ = engine.results.global_poses.view()
    return t.copy(), p.copy(), statuses


def test_viewer_replays_the_entry(drive, warm_cache, caplog):
    """``gvio serve`` with an entry: the recorded VIO outputs, the same global poses as live."""
    log, _ = drive
    cfg = load_config(None, [])
    try:
        odom_cache.configure_viewer(True, None, vio_worker=False)  # the VIO in this process
        t_live, p_live, s_live = _viewer_replay(log, cfg)
        odom_cache.configure_viewer(False, str(warm_cache))
        with caplog.at_level(logging.INFO, logger="gvio.app.odom_cache"):
            t_warm, p_warm, s_warm = _viewer_replay(log, cfg)
    finally:
        odom_cache.configure_viewer(False, None)
    assert "the viewer replays" in caplog.text
    assert len(t_live) > 10 and np.array_equal(t_live, t_warm) and np.array_equal(p_live, p_warm)
    assert s_live == s_warm


def test_vio_worker_gives_the_same_bytes_and_the_entry(drive, tmp_path, caplog):
    """``--vio-worker``: the VIO in another process, pipelined; same outputs; it writes the entry."""
    log, ref = drive
    cache = tmp_path / "cache"
    _run(log, tmp_path / "worker", cache, "--vio-worker")
    _same_outputs(ref, tmp_path / "worker")
    assert len(_entries(cache)) == 1
    with caplog.at_level(logging.INFO, logger="gvio.app.odom_cache"):
        _run(log, tmp_path / "warm", cache)
    assert "odometry cache: hit" in caplog.text
    _same_outputs(ref, tmp_path / "warm")


def test_dead_vio_worker_is_reported(drive):
    from gvio.app.errors import UserError
    from gvio.app.logio.reader import open_log
    from gvio.app.vio_worker import WorkerSession

    log, _ = drive
    cfg = load_config(None, [])
    reader = open_log(log, cfg.topics)

    class Pipe:
        vio = None

    # the worker cannot open this log: it dies at once, and the run says so instead of waiting
    session = WorkerSession(log.parent / "missing.mcap", cfg, reader, Pipe(), None, None, {})
    with pytest.raises(UserError, match=r"VIO worker process died \(exit code 1\)"):
        for _ in session.measurements(odom_cache.CACHED_KINDS):
            pass


def test_sweep_runs_the_vio_once_per_log_and_its_fusion_tasks_replay_it(drive, tmp_path, monkeypatch):
    """``gvio sweep``'s per-log preparation writes the entry; a fusion task with another gating
    setting replays it (no VIO) and gives what ``gvio run --set ...`` gives."""
    from gvio.app.sweep.task import prepare_odometry, run_one

    log, _ = drive
    cache = tmp_path / "cache"
    monkeypatch.setenv("GVIO_CACHE_DIR", str(cache))
    prepared = prepare_odometry(str(log))
    assert prepared["ok"] and prepared["odom_source"] == "vio" and prepared["odom_cache"] == "warmed"
    assert len(_entries(cache)) == 1
    setting = {"global_fusion.gating.chi2_confidence": 0.99}
    calls = []
    monkeypatch.setattr(odom_cache.Replay, "measurements", _spy(odom_cache.Replay.measurements, calls))
    row = run_one(str(log), setting, prepared["odom_source"])
    assert calls, "the fusion task did not replay the cached VIO output"
    ref = tmp_path / "ref"
    _run(log, ref, None, "--set", "global_fusion.gating.chi2_confidence=0.99")
    assert _figures(row["metrics"]) == _figures(json.loads((ref / "metrics.json").read_text()))


def _spy(fn, calls):
    def wrapped(self, *a, **k):
        calls.append(1)
        return fn(self, *a, **k)

    return wrapped
