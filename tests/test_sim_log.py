"""Simulated logs: determinism, MCAP round trip (mcap_ros2 and rosbags), rates, metadata, images, CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sim_support import read_log

from gvio.app.cli import main as gvio_main
from gvio.app.sim.simulate import simulate

CHECK_LOG = Path(__file__).resolve().parents[2] / "shared" / "tools" / "check_log.py"


@pytest.fixture(scope="module")
def tiny_images(tmp_path_factory):
    a = tmp_path_factory.mktemp("sim") / "a.mcap"
    simulate("tiny", 7, a, progress=False)
    return a


def test_same_seed_same_bytes(tmp_path):
    a, b, c, d = (tmp_path / f"{x}.mcap" for x in "abcd")
    simulate("tiny", 7, a, duration_s=19.0, progress=False)  # 19 s: includes the blackout
    simulate("tiny", 7, b, duration_s=19.0, progress=False)
    assert a.read_bytes() == b.read_bytes()
    simulate("tiny", 7, c, duration_s=19.0, images=False, progress=False)
    simulate("tiny", 8, d, duration_s=19.0, images=False, progress=False)
    assert c.read_bytes() != d.read_bytes()
    # images off leaves every other sensor stream unchanged (independent random streams)
    la, lc = read_log(a, topics=["/imu", "/gnss/fix", "/odom"]), read_log(c, topics=["/imu", "/gnss/fix", "/odom"])
    assert np.array_equal(la.accel, lc.accel) and np.array_equal(la.gnss_lla, lc.gnss_lla)
    assert np.array_equal(la.odom_p, lc.odom_p)


def test_round_trip_with_rosbags(tiny_images):
    from rosbags.highlevel import AnyReader

    a = tiny_images
    L = read_log(a)
    counts: dict[str, int] = {}
    with AnyReader([a]) as r:
        types = {c.topic: c.msgtype for c in r.connections}
        gyro = []
        for c, _t, raw in r.messages(connections=r.connections):
            counts[c.topic] = counts.get(c.topic, 0) + 1
            if c.topic == "/imu":
                m = r.deserialize(raw, c.msgtype)
                gyro.append([m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z])
    assert counts == L.topics
    assert types == {
        "/imu": "sensor_msgs/msg/Imu",
        "/ground_truth/odom": "nav_msgs/msg/Odometry",
        "/odom": "nav_msgs/msg/Odometry",
        "/gnss/fix": "sensor_msgs/msg/NavSatFix",
        "/tf_static": "tf2_msgs/msg/TFMessage",
        "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
        "/camera/image/compressed": "sensor_msgs/msg/CompressedImage",
    }
    np.testing.assert_array_equal(np.array(gyro), L.gyro)


def test_rates_metadata_and_calibration(tiny_images):
    a = tiny_images
    L = read_log(a, decode_images=True)
    m = L.meta
    dur = float(m["duration_s"])
    assert 20.0 <= dur <= 30.0
    for t, hz in ((L.imu_t, 100.0), (L.gt_t, 100.0), (L.odom_t, 20.0), (L.image_t, 20.0)):
        assert np.all(np.diff(t) > 0)
        assert np.median(np.diff(t)) == pytest.approx(1e9 / hz)
        assert len(t) == pytest.approx(dur * hz + 1, abs=1)
    for key in (
        "enu_origin_lat_deg",
        "enu_origin_lon_deg",
        "enu_origin_alt_m",
        "gravity_mps2",
        "seed",
        "gyro_random_walk_radps2_rthz",
        "accel_random_walk_mps3_rthz",
        "gnss_time_offset_s",
    ):
        float(m[key])
    assert m["scenario"] == "tiny" and int(m["seed"]) == 7
    cfg = json.loads(m["sim_config"])
    assert cfg["imu"]["gyro_noise_sigma_radps"] == 0.001 and cfg["imu"]["accel_noise_sigma_mps2"] == 0.01
    assert L.imu_cov[0][0] == pytest.approx(1e-6) and L.imu_cov[1][0] == pytest.approx(1e-4)
    assert np.linalg.norm(json.loads(m["imu_gyro_bias_init_radps"])) > 0  # non-zero initial biases
    # camera: info, extrinsics (looking forward, ~1.5 m above the road)
    ci = L.camera_info
    assert (ci.width, ci.height) == (320, 240)
    fx = ci.k[0]
    assert fx == pytest.approx(160.0)  # 90 deg horizontal field of view
    tf = L.tf[("base_link", "camera")]
    assert tf.translation.x > 0 and tf.translation.z + 0.5 == pytest.approx(1.5)
    T_bc = np.array(json.loads(m["T_body_camera"]))
    np.testing.assert_allclose(T_bc[:3, 2], [1, 0, 0], atol=1e-12)  # optical z = body x
    # images: textured, except the blackout
    black = next(f for f in L.fault_list() if f["kind"] == "camera_blackout")
    dark = (L.image_t >= black["t_start_ns"]) & (L.image_t < black["t_end_ns"])
    assert dark.sum() >= 20
    means = np.array([im.mean() for im in L.images])
    assert means[dark].max() < 10
    import cv2

    corners = []
    for i in np.flatnonzero(~dark)[::40]:
        c = cv2.goodFeaturesToTrack(L.images[i], 300, 0.01, 8)
        corners.append(0 if c is None else len(c))
    assert min(corners) > 50
    assert L.images[0].shape == (240, 320)


def test_check_log_conforms(tiny_images):
    if not CHECK_LOG.exists():
        pytest.skip(f"conformance checker {CHECK_LOG} not present")
    a = tiny_images
    r = subprocess.run([sys.executable, str(CHECK_LOG), str(a)], capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "conforms" in r.stdout


def test_cli(tmp_path, capsys):
    assert gvio_main(["simulate", "--list"]) == 0
    assert "urban_canyon" in capsys.readouterr().out
    assert gvio_main(["simulate", "--scenario", "tiny"]) == 2
    assert "--out" in capsys.readouterr().err
    assert gvio_main(["simulate", "--scenario", "nope", "--out", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err
    assert "unknown scenario 'nope'" in err and "urban_loop" in err and "tiny" in err
    assert (
        gvio_main(
            [
                "simulate",
                "--scenario",
                "tiny",
                "--set",
                "imu.rate_hz=-3",
                "--no-images",
                "--out",
                str(tmp_path / "x.mcap"),
            ]
        )
        == 2
    )
    assert "rate_hz" in capsys.readouterr().err
    out = tmp_path / "t.mcap"
    assert (
        gvio_main(
            [
                "simulate",
                "--scenario",
                "tiny",
                "--seed",
                "1",
                "--duration",
                "12",
                "--no-images",
                "--no-progress",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    L = read_log(out, topics=["/imu"])
    assert float(L.meta["duration_s"]) == 12.0 and len(L.imu_t) == 1201
    assert [f["t_start_s"] for f in L.fault_list()] == sorted(f["t_start_s"] for f in L.fault_list())
    assert all(f["t_start_s"] < 12.0 for f in L.fault_list())


SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "sample.mcap"


def test_bundled_sample():
    """The bundled sample is what its README says, made with the config next to it."""
    import yaml
    from mcap.reader import make_reader

    assert SAMPLE.exists(), "sample_data/sample.mcap is part of the repository"
    assert SAMPLE.stat().st_size <= 25e6
    with open(SAMPLE, "rb") as f:
        r = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}["gvio"]
        stats = r.get_summary().statistics
        counts = {ch.topic: stats.channel_message_counts[cid] for cid, ch in r.get_summary().channels.items()}
    assert meta["scenario"] == "sample" and int(meta["seed"]) == 1
    assert 30.0 <= float(meta["duration_s"]) <= 60.0
    kinds = {f["kind"] for f in json.loads(meta["faults"])}
    assert {"gnss_outage", "gnss_multipath"} <= kinds
    cfg = json.loads(meta["sim_config"])
    assert (cfg["camera"]["width_px"], cfg["camera"]["height_px"]) == (800, 600) and not cfg["camera"]["colour"]
    assert counts["/camera/image/compressed"] == round(float(meta["duration_s"]) * 20) + 1
    assert yaml.safe_load((SAMPLE.parent / "sample.yaml").read_text()) == cfg
    assert (
        "gvio simulate --scenario sample --seed 1 --config sample_data/sample.yaml"
        in (SAMPLE.parent / "README.md").read_text()
    )
