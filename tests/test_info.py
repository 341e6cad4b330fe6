"""``gvio info``: counts, rates, duration, gaps, metadata, calibration, exit codes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gvio.app import cli
from gvio.app.info import _cdr_stamp_ns, inspect_log
from gvio.app.logio.writer import LogWriter
from gvio.estimator.types import CameraFrame, CameraIntrinsics, GnssFix, GroundTruthPose, ImuSample, OdometrySample

T0 = 5_000_000_000


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    """20 s: IMU 200 Hz, camera 20 Hz with a 1.5 s blackout, GNSS 5 Hz with a 4 s outage at 8 s."""
    p = tmp_path_factory.mktemp("info") / "drive.mcap"
    rng = np.random.default_rng(3)
    T_bc = np.eye(4)
    T_bc[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    T_bc[:3, 3] = [1.5, 0.0, 1.2]
    with LogWriter(p, chunk_size=64 * 1024) as w:
        w.add_metadata(
            {
                "enu_origin_lat_deg": 37.0,
                "enu_origin_lon_deg": -122.0,
                "enu_origin_alt_m": 10.0,
                "scenario": "unit",
                "fault_intervals": '[{"kind": "outage", "t0_s": 8.0, "t1_s": 12.0}]',
                "imu_gyro_noise_density_radps_rthz": 2e-4,
                "imu_accel_noise_density_mps2_rthz": 3e-3,
            }
        )
        w.write_tf_static(T0, T_bc, np.array([0.3, -0.1, 1.4]))
        w.write_camera_info(T0, CameraIntrinsics(32, 24, 20.0, 21.0, 16.0, 12.0, distortion=(0.1, -0.01, 0, 0, 0)))
        for i in range(4000):  # 200 Hz
            t = T0 + i * 5_000_000
            w.write_imu(ImuSample(t, np.zeros(3), np.array([0.0, 0.0, 9.81])))
            if i % 10 == 0 and not (2000 <= i < 2300):  # 20 Hz, blackout 10.0-11.5 s
                w.write_image(CameraFrame(t, rng.integers(0, 255, (24, 32), dtype=np.uint8)))
            if i % 40 == 0:
                T = np.eye(4)
                T[0, 3] = i * 0.01
                w.write_odom(OdometrySample(t, T, 0))
                w.write_ground_truth(GroundTruthPose(t, T))
                if not (1600 <= i < 2400):  # 5 Hz, outage 8-12 s
                    w.write_gnss(GnssFix(t, 37.0, -122.0, 10.0, np.eye(3)))
    return p


def _topic(info, name):
    return next(t for t in info.topics if t.topic == name)


def test_counts_rates_duration_and_gaps(drive):
    info = inspect_log(drive)
    assert info.problems == []
    imu = _topic(info, "/imu")
    assert imu.count == 4000 and imu.rate_hz == pytest.approx(200.0, rel=1e-6) and imu.n_gaps == 0
    assert imu.duration_s == pytest.approx(3999 * 0.005)
    gnss = _topic(info, "/gnss/fix")
    assert gnss.count == 100 - 20
    assert gnss.rate_hz == pytest.approx(5.0, rel=1e-6)
    assert gnss.n_gaps == 1
    start, length = gnss.gaps[0]
    assert start - T0 * 1e-9 == pytest.approx(7.8) and length == pytest.approx(4.2)
    cam = _topic(info, "/camera/image/compressed")
    assert cam.count == 400 - 30 and cam.stamps == "header"  # stamps read from the CDR bytes
    assert cam.n_gaps == 1 and cam.gaps[0][1] == pytest.approx(1.55)
    assert info.duration_s == pytest.approx(3999 * 0.005)
    assert info.metadata["gvio"]["scenario"] == "unit"


def test_calibration_and_sources(drive):
    info = inspect_log(drive)
    cal = info.calibration
    np.testing.assert_allclose(cal.p_body_gnss_m, [0.3, -0.1, 1.4])
    np.testing.assert_allclose(cal.T_body_camera[:3, 3], [1.5, 0.0, 1.2])
    assert cal.camera.fy_px == 21.0 and cal.camera.distortion[0] == 0.1
    assert cal.imu_rate_hz == pytest.approx(200.0)
    assert cal.imu_noise.gyro_noise_density_radps_rthz == 2e-4
    src = info.calibration_sources
    assert src["T_body_camera"] == "/tf_static" and src["p_body_gnss_m"] == "/tf_static"
    assert src["imu_noise"] == "metadata" and src["imu_random_walk"] == "config default"
    assert ("base_link", "gnss") in info.static_transforms


def test_cli_text_and_exit_code(drive, capsys):
    rc = cli.main(["info", str(drive)])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "/gnss/fix" in out and "1: 4.20 s at 7.80" in out
    assert "fault_intervals" in out and '"kind": "outage"' in out  # JSON values pretty-printed
    assert "p_body_gnss_m (lever arm) [/tf_static]: (0.3000, -0.1000, 1.4000) m" in out
    assert "rpy = (-90.00, 0.00, -90.00) deg" in out
    assert "problems:  none" in out


def test_cli_json(drive, capsys):
    rc = cli.main(["info", str(drive), "--json", "--gaps", "1"])
    out, _ = capsys.readouterr()
    assert rc == 0
    doc = json.loads(out)
    topics = {t["topic"]: t for t in doc["topics"]}
    assert topics["/imu"]["count"] == 4000
    assert len(topics["/gnss/fix"]["gaps"]) == 1
    assert doc["calibration"]["camera"]["width_px"] == 32
    assert doc["problems"] == []


def test_check_images_counts_undecodable_jpeg(tmp_path, capsys):
    p = tmp_path / "bad_jpeg.mcap"
    with LogWriter(p) as w:
        w.write_tf_static(0, np.eye(4), np.zeros(3))
        w.write_camera_info(0, CameraIntrinsics(8, 8, 5.0, 5.0, 4.0, 4.0))
        for i in range(5):
            if i == 2:
                w.write_image_jpeg(T0 + i * 50_000_000, b"\xff\xd8 this is no jpeg")
            else:
                w.write_image(CameraFrame(T0 + i * 50_000_000, np.zeros((8, 8), np.uint8)))
    assert cli.main(["info", str(p)]) == 0  # not decoded by default
    capsys.readouterr()
    rc = cli.main(["info", str(p), "--check-images"])
    out, _ = capsys.readouterr()
    assert rc == 1 and "/camera/image/compressed message 2: image data cannot be decoded" in out


def test_cdr_stamp_matches_decoder(drive):
    from gvio.app.logio.reader import open_log

    r = open_log(drive)
    for _topic, _msgtype, i, _t, data in r.iter_raw_undecoded(["/gnss/fix"]):
        full = next(m for m in r.iter_raw(["/gnss/fix"]) if m.index == i)
        st = full.msg.header.stamp
        assert _cdr_stamp_ns(bytes(data)) == st.sec * 1_000_000_000 + st.nanosec
        break
    assert _cdr_stamp_ns(b"\x00\x01") is None


def test_sample_log_when_present(capsys):
    from gvio.app import SAMPLE_LOG

    if not SAMPLE_LOG.exists():
        pytest.skip(f"no bundled sample at {SAMPLE_LOG} yet")
    rc = cli.main(["info"])
    out, err = capsys.readouterr()
    assert rc in (0, 1) and "Traceback" not in err
    assert "/imu" in out
