"""The decoded-log cache: a log's non-image measurements and calibration kept beside the odometry
entries, so that the viewer's next open of the log decodes nothing. What it gives back is what the
reader gives, measurement for measurement and bit for bit; a damaged file, a changed log and a
folder that cannot take it cost the speed-up, never the result.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from gvio.app import odom_cache
from gvio.app.config import GvioConfig
from gvio.app.logio import ReaderSettings, open_log
from gvio.estimator.types import ImuSample, OdometrySample


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    from log_support import rewrite_log

    from gvio.app.sim.simulate import simulate

    d = tmp_path_factory.mktemp("decoded")
    simulate("tiny", 1, d / "sim.mcap", images=False, progress=False)
    seen = {"imu": 0, "odom": 0}

    def change(m):  # some IMU samples the reader skips (counted), some odometry without covariance or velocity
        if isinstance(m, ImuSample):
            seen["imu"] += 1
            return ImuSample(m.t_ns, np.full(3, np.nan), m.accel_mps2) if seen["imu"] % 50 == 0 else m
        if isinstance(m, OdometrySample):
            seen["odom"] += 1
            return dataclasses.replace(m, cov_pose=None, v_odom_mps=None) if seen["odom"] % 7 == 0 else m
        return m

    return rewrite_log(d / "sim.mcap", d / "tiny.mcap", change=change)


def _reader(log: Path):
    cfg = GvioConfig()
    return open_log(log, cfg.topics, ReaderSettings.from_config(cfg))


def _same_value(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and a.tobytes() == b.tobytes()
        )
    return type(a) is type(b) and a == b


def _same_measurements(xs: list, ys: list) -> None:
    assert len(xs) == len(ys)
    for x, y in zip(xs, ys, strict=True):
        assert type(x) is type(y)
        for name in x.__slots__:
            assert _same_value(getattr(x, name), getattr(y, name)), (type(x).__name__, x.t_ns, name)


def _decoded_files(cache: Path) -> list[Path]:
    return sorted((cache / odom_cache.DECODED_DIR).glob("*.npz"))


def test_decoded_log_is_what_the_reader_gives(drive, tmp_path):
    fresh = _reader(drive)
    expected = list(fresh.measurements(kinds=odom_cache.DECODED_KINDS))
    assert any(isinstance(m, OdometrySample) for m in expected)
    first = odom_cache.decoded_log(_reader(drive), cache_dir=tmp_path, no_cache=False)
    assert not first.hit and first.path is not None and _decoded_files(tmp_path) == [first.path]
    again = odom_cache.decoded_log(_reader(drive), cache_dir=tmp_path, no_cache=False)
    assert again.hit and again.path == first.path
    _same_measurements(again.measurements, expected)
    _same_measurements(first.measurements, expected)
    for name in fresh.calibration.__slots__:
        assert _same_value(getattr(again.calibration, name), getattr(fresh.calibration, name)), name
    assert again.problems == first.problems
    assert first.problems == fresh.problems  # the faults' skipped messages, counted as the reader counts them
    assert sum(first.problems.values()) > 0
    odom = [m for m in expected if isinstance(m, OdometrySample)]
    assert any(m.cov_pose is None for m in odom) and any(m.cov_pose is not None for m in odom)


def test_a_kinds_stream_is_the_decoded_logs_filtered(drive, tmp_path):
    """The viewer's engine streams ``LogData.stream(kinds)``: the reader asked for those kinds alone
    gives the same measurements in the same order."""
    from gvio.app.viewer.replay import load_log

    odom_cache.configure_viewer(False, str(tmp_path))
    try:
        for _ in range(2):  # decoded, then from the cache
            data = load_log(drive, GvioConfig())
            direct = list(_reader(drive).measurements(kinds=data.kinds))
            _same_measurements(data.stream(data.kinds), direct)
        assert data.decoded_hit
    finally:
        odom_cache.configure_viewer(False, None)


@pytest.mark.parametrize("damage", ["truncated", "flipped byte", "other key"])
def test_damaged_decoded_log_is_decoded_again(drive, tmp_path, caplog, damage):
    first = odom_cache.decoded_log(_reader(drive), cache_dir=tmp_path, no_cache=False)
    p = first.path
    data = p.read_bytes()
    if damage == "truncated":
        p.write_bytes(data[: len(data) // 2])
    elif damage == "flipped byte":
        i = len(data) // 3
        p.write_bytes(data[:i] + bytes([data[i] ^ 0x40]) + data[i + 1 :])
    else:
        arrays = dict(np.load(p, allow_pickle=False))
        arrays[odom_cache._DECODED_META] = np.array(str(arrays[odom_cache._DECODED_META]).replace(p.stem, "0" * 32))
        with open(p, "wb") as f:
            np.savez(f, **arrays)
    with caplog.at_level(logging.WARNING):
        again = odom_cache.decoded_log(_reader(drive), cache_dir=tmp_path, no_cache=False)
    assert not again.hit and "is unusable" in caplog.text and "decoded again" in again.note
    _same_measurements(again.measurements, first.measurements)
    assert odom_cache.decoded_log(_reader(drive), cache_dir=tmp_path, no_cache=False).hit  # rewritten whole


def test_changed_log_gets_another_key(drive, tmp_path):
    from gvio.app.sim.simulate import simulate

    log = tmp_path / "drive.mcap"
    shutil.copy(drive, log)
    cache = tmp_path / "cache"
    first = odom_cache.decoded_log(_reader(log), cache_dir=cache, no_cache=False)
    st = log.stat()
    simulate("tiny", 2, log, images=False, progress=False)  # rewritten in place, another drive
    os.utime(log, ns=(st.st_atime_ns, st.st_mtime_ns))  # even with the old mtime
    again = odom_cache.decoded_log(_reader(log), cache_dir=cache, no_cache=False)
    assert not again.hit and again.path != first.path
    _same_measurements(again.measurements, list(_reader(log).measurements(kinds=odom_cache.DECODED_KINDS)))


def test_folder_that_cannot_take_it_costs_only_the_speed_up(drive, tmp_path, monkeypatch):
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("x")
    out = odom_cache.decoded_log(_reader(drive), cache_dir=not_a_dir, no_cache=False)
    assert out.path is None and "decoded log not kept" in out.note
    _same_measurements(out.measurements, list(_reader(drive).measurements(kinds=odom_cache.DECODED_KINDS)))
    monkeypatch.setenv(odom_cache.ENV_MAX_MB, "0.001")  # above the bound: not kept
    out = odom_cache.decoded_log(_reader(drive), cache_dir=tmp_path / "small", no_cache=False)
    assert out.path is None and "larger than the bound" in out.note
    assert not list((tmp_path / "small" / odom_cache.DECODED_DIR).glob("*"))  # no temporary file left
    off = odom_cache.decoded_log(_reader(drive), cache_dir=tmp_path / "off", no_cache=True)
    assert off.path is None and not (tmp_path / "off").exists()


def test_decoded_logs_share_the_lru_bound(tmp_path):
    cache = odom_cache.OdomCache(tmp_path, limit_bytes=2500)
    cache.dir.mkdir(parents=True)
    cache.decoded_dir.mkdir(parents=True)
    for i, p in enumerate([cache.dir / "a.mcap", cache.decoded_dir / "b.npz", cache.dir / "c.mcap"]):
        p.write_bytes(b"x" * 1000)
        os.utime(p, (1000 + i, 1000 + i))
    assert [p.name for p in cache.evict()] == ["a.mcap"]
    cache.touch(cache.decoded_dir / "b.npz")
    cache.limit_bytes = 1500
    assert [p.name for p in cache.evict()] == ["c.mcap"]
    assert cache.clear() == (1, 1000)
