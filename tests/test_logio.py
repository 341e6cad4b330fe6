"""Writer/reader round trip, checked with our reader, mcap_ros2 and rosbags (a second implementation)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from gvio.app.logio import LogWriter, open_log
from gvio.app.logio import schema as S
from gvio.estimator import geometry
from gvio.estimator.types import (
    CameraFrame,
    CameraIntrinsics,
    GnssFix,
    GroundTruthPose,
    ImuSample,
    OdometrySample,
)


def _pose(rng) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(1 << 30)).as_matrix()
    T[:3, 3] = rng.normal(size=3) * 10
    return T


@pytest.fixture()
def small_log(tmp_path):
    rng = np.random.default_rng(7)
    path = tmp_path / "small.mcap"
    data = {"imu": [], "gnss": [], "odom": [], "gt": [], "img": []}
    intr = CameraIntrinsics(64, 48, 40.0, 41.0, 32.0, 24.0, distortion=(0.01, -0.002, 0.0, 0.0, 0.0))
    T_body_camera = _pose(rng)
    with LogWriter(path) as w:
        w.add_metadata(
            {
                "enu_origin_lat_deg": 22.3,
                "enu_origin_lon_deg": 114.17,
                "enu_origin_alt_m": 5.5,
                "imu_gyro_random_walk_radps2_rthz": 2e-5,
                "gravity_mps2": 9.79,
            }
        )
        w.set_imu_noise(1e-6, 1e-4)
        w.write_tf_static(0, T_body_camera, np.array([0.3, -0.1, 1.2]))
        w.write_camera_info(0, intr)
        for i in range(200):
            t = 1_000_000_000 + i * 10_000_000
            s = ImuSample(t, rng.normal(size=3), rng.normal(size=3) + [0, 0, 9.8])
            w.write_imu(s)
            data["imu"].append(s)
            gt = GroundTruthPose(t, _pose(rng), rng.normal(size=3), rng.normal(size=3))
            w.write_ground_truth(gt)
            data["gt"].append(gt)
            if i % 10 == 0:
                cov = np.diag(rng.uniform(0.5, 2.0, size=3))
                f = GnssFix(t, 22.3 + rng.normal() * 1e-4, 114.17 + rng.normal() * 1e-4, 5 + rng.normal(), cov, 0, 2)
                w.write_gnss(f)
                data["gnss"].append(f)
                o = OdometrySample(
                    t,
                    _pose(rng),
                    segment_id=i // 100,
                    cov_pose=np.eye(6) * 0.01,
                    v_odom_mps=rng.normal(size=3),
                    failed=(i == 150),
                )
                w.write_odom(o)
                data["odom"].append(o)
            if i % 20 == 0:
                img = rng.integers(0, 255, size=(48, 64), dtype=np.uint8)
                w.write_image_raw(t, img)
                data["img"].append((t, img))
    return path, data, intr, T_body_camera


def test_round_trip_with_our_reader(small_log):
    path, data, intr, T_body_camera = small_log
    log = open_log(path)
    assert log.enu_origin == (22.3, 114.17, 5.5)
    cal = log.calibration
    np.testing.assert_allclose(cal.T_body_camera, T_body_camera, atol=1e-12)
    np.testing.assert_allclose(cal.p_body_gnss_m, [0.3, -0.1, 1.2])
    assert cal.camera == intr
    assert cal.imu_rate_hz == pytest.approx(100.0)
    assert cal.imu_noise.gyro_noise_density_radps_rthz == pytest.approx(1e-4)  # sqrt(1e-6 / 100 Hz)
    assert cal.imu_noise.accel_noise_density_mps2_rthz == pytest.approx(1e-3)
    assert cal.imu_noise.gyro_random_walk_radps2_rthz == pytest.approx(2e-5)
    assert cal.gravity_mps2 == pytest.approx(9.79)
    got = list(log.measurements())
    ts = [m.t_ns for m in got]
    assert ts == sorted(ts)
    imu = [m for m in got if isinstance(m, ImuSample)]
    assert len(imu) == 200
    np.testing.assert_array_equal(imu[5].gyro_radps, data["imu"][5].gyro_radps)
    fixes = [m for m in got if isinstance(m, GnssFix)]
    assert [f.lat_deg for f in fixes] == [f.lat_deg for f in data["gnss"]]
    np.testing.assert_array_equal(fixes[3].cov_enu_m2, data["gnss"][3].cov_enu_m2)
    odo = [m for m in got if isinstance(m, OdometrySample)]
    assert [o.segment_id for o in odo] == [o.segment_id for o in data["odom"]]
    assert [o.failed for o in odo] == [o.failed for o in data["odom"]]
    for a, b in zip(odo, data["odom"]):
        np.testing.assert_allclose(a.T_odom_body, b.T_odom_body, atol=1e-12)
        np.testing.assert_allclose(a.v_odom_mps, b.v_odom_mps, atol=1e-12)
    gts = [m for m in got if isinstance(m, GroundTruthPose)]
    np.testing.assert_allclose(gts[17].v_enu_mps, data["gt"][17].v_enu_mps, atol=1e-12)
    np.testing.assert_allclose(gts[17].omega_body_radps, data["gt"][17].omega_body_radps, atol=1e-12)
    imgs = [m for m in got if isinstance(m, CameraFrame)]
    assert len(imgs) == len(data["img"])
    np.testing.assert_array_equal(imgs[2].image_gray, data["img"][2][1])
    assert not log.problems


def test_second_implementation_rosbags(small_log):
    from rosbags.highlevel import AnyReader

    path, data, *_ = small_log
    with AnyReader([path]) as r:
        types = {c.topic: c.msgtype for c in r.connections}
        assert types["/imu"] == "sensor_msgs/msg/Imu"
        assert types["/gnss/fix"] == "sensor_msgs/msg/NavSatFix"
        assert types["/tf_static"] == "tf2_msgs/msg/TFMessage"
        conns = [c for c in r.connections if c.topic == "/gnss/fix"]
        lats = [r.deserialize(raw, c.msgtype).latitude for c, _t, raw in r.messages(connections=conns)]
    assert lats == [f.lat_deg for f in data["gnss"]]


def test_jpeg_frames_decode_to_grey(tmp_path):
    path = tmp_path / "jpg.mcap"
    img = np.tile(np.arange(64, dtype=np.uint8) * 4, (48, 1))
    with LogWriter(path) as w:
        w.write_tf_static(0, np.eye(4), np.zeros(3))
        w.write_image(CameraFrame(5, img), jpeg_quality=95)
        w.write_image(CameraFrame(6, np.dstack([img, img, img])), jpeg_quality=95)
    frames = list(open_log(path).measurements(["image"]))
    assert len(frames) == 2
    for f in frames:
        assert f.image_gray.shape == (48, 64)
        assert np.abs(f.image_gray.astype(int) - img).mean() < 3


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: sum(x * x for x in q) > 1e-3))
def test_quaternion_conversion_matches_scipy(q):
    q = np.asarray(q) / np.linalg.norm(q)
    R = Rotation.from_quat(q).as_matrix()
    np.testing.assert_allclose(geometry.R_from_quat_xyzw(q), R, atol=1e-9)
    q2 = geometry.quat_xyzw_from_R(R)
    assert q2[3] >= 0
    np.testing.assert_allclose(Rotation.from_quat(q2).as_matrix(), R, atol=1e-9)


def test_ros2_bag_directory(small_log, tmp_path):
    path, data, *_ = small_log
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "bag_0.mcap").write_bytes(path.read_bytes())
    (bag / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n"
        "  relative_file_paths:\n  - bag_0.mcap\n"
    )
    n = sum(1 for m in open_log(bag).measurements(["gnss"]))
    assert n == len(data["gnss"])


def test_fast_decoders_match_the_generic_one(small_log, monkeypatch):
    """rosbags' deserialisers (standard Imu / Odometry schemas) and mcap_ros2's decoder give the same measurements."""
    from gvio.app.logio import reader as R

    path, *_ = small_log
    used = []
    real = R._fast_decoder

    def spy(schema):
        dec = real(schema)
        if dec is not None:
            used.append(schema.name)
        return dec

    monkeypatch.setattr(R, "_fast_decoder", spy)
    fast = list(open_log(path).measurements())
    assert sorted(set(used)) == sorted({S.IMU, S.ODOMETRY})  # /odom and /ground_truth/odom, /imu
    monkeypatch.setattr(R, "_fast_decoder", lambda schema: None)
    slow = list(open_log(path).measurements())
    assert len(fast) == len(slow) > 0
    for a, b in zip(fast, slow):
        assert type(a) is type(b) and a.t_ns == b.t_ns
        for fld in dataclasses.fields(a):
            k = fld.name
            v, w = getattr(a, k), getattr(b, k)
            if isinstance(v, np.ndarray):
                np.testing.assert_array_equal(v, w)
            else:
                assert v == w, k


def test_fast_decoder_only_for_the_standard_schema():
    from mcap.records import Schema

    from gvio.app.logio.reader import _fast_decoder

    std = S.msgdef(S.IMU).encode()
    assert _fast_decoder(Schema(id=1, name=S.IMU, encoding="ros2msg", data=std)) is not None
    vendor = std.replace(b"float64[9] orientation_covariance", b"float32[9] orientation_covariance")
    assert vendor != std
    assert _fast_decoder(Schema(id=1, name=S.IMU, encoding="ros2msg", data=vendor)) is None
    assert (
        _fast_decoder(Schema(id=1, name=S.CAMERA_INFO, encoding="ros2msg", data=S.msgdef(S.CAMERA_INFO).encode()))
        is None
    )
    assert _fast_decoder(Schema(id=1, name=S.IMU, encoding="ros2idl", data=std)) is None
