"""A ROS 2 bag recorded by someone else: other topic names (``/imu/data_raw``, ``/gps/fix``,
``/camera/image_raw/compressed``), no camera info, no static transforms, no metadata record.
``gvio info`` and ``gvio run`` find the topics by type, say in one line what the VIO lacks and
the run goes on with what it can do."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from log_support import rewrite_log

from gvio.app import cli
from gvio.app.config import TopicsConfig
from gvio.app.logio.reader import open_log
from gvio.app.logio.writer import LogWriter
from gvio.app.sim.simulate import simulate

FOREIGN = TopicsConfig(imu="/imu/data_raw", gnss="/gps/fix", image_compressed="/camera/image_raw/compressed")


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("drive") / "tiny.mcap"
    simulate("tiny", 2, p, duration_s=6.0, progress=False)
    return p


@pytest.fixture(scope="module")
def foreign_bag(drive, tmp_path_factory) -> Path:
    """A ROS 2 bag directory (one MCAP file in it) without camera info, tf_static or metadata."""
    bag = tmp_path_factory.mktemp("bags") / "foreign_bag"
    rewrite_log(
        drive,
        bag / "foreign_bag_0.mcap",
        topics=FOREIGN,
        kinds=("imu", "gnss", "image"),
        camera_info=False,
        tf_static=False,
        metadata=False,
    )
    return bag


def test_reader_finds_the_topics_by_type(foreign_bag):
    r = open_log(foreign_bag)
    assert r.topic("imu") == "/imu/data_raw" and r.topic("gnss") == "/gps/fix"
    assert r.topic("image") == "/camera/image_raw/compressed"
    assert r.topics.gnss == "/gps/fix" and r.configured_topics.gnss == "/gnss/fix"
    assert len(r.topic_notes) == 3
    missing = r.missing_for_vio()
    assert [m.split(" (")[0] for m in missing] == ["camera intrinsics", "camera extrinsics"]
    assert "--set topics.camera_info=TOPIC" in missing[0]
    assert sum(1 for _ in r.measurements(("gnss",))) == 61


def test_gvio_info_opens_it(foreign_bag, capsys):
    rc = cli.main(["info", str(foreign_bag)])
    out, err = capsys.readouterr()
    assert rc in (0, 1) and "Traceback" not in out + err
    assert "/gps/fix (sensor_msgs/msg/NavSatFix) used for the absent /gnss/fix" in out
    vio = [line for line in out.splitlines() if line.startswith("VIO:")]
    assert len(vio) == 1 and "camera intrinsics" in vio[0] and "camera extrinsics" in vio[0]


def test_gvio_run_goes_on_gnss_only(foreign_bag, tmp_path, capsys, caplog):
    out_dir = tmp_path / "run"
    with caplog.at_level(logging.WARNING):
        rc = cli.main(["run", str(foreign_bag), "--out", str(out_dir), "--no-progress"])
    out, err = capsys.readouterr()
    assert rc == 0 and "Traceback" not in out + err
    said = [r.getMessage() for r in caplog.records if "VIO cannot run" in r.getMessage()]
    assert len(said) == 1 and "GNSS only" in said[0]
    m = json.loads((out_dir / "metrics.json").read_text())
    assert m["fusion"] == "gnss-only" and m["odom_source"] == "log"
    assert len((out_dir / "global.tum").read_text().splitlines()) == 61
    # every GNSS-only pose carries the position covariance of its fix (positive, finite)
    lla = np.genfromtxt(out_dir / "global_lla.csv", delimiter=",", names=True)
    for name in ("cov_ee_m2", "cov_nn_m2", "cov_uu_m2"):
        assert np.all(np.isfinite(lla[name])) and np.all(lla[name] > 0)


def test_gvio_run_with_the_vio_asked_for_says_what_is_missing(foreign_bag, tmp_path, capsys):
    rc = cli.main(["run", str(foreign_bag), "--out", str(tmp_path / "r"), "--odom-source", "vio", "--no-progress"])
    out, err = capsys.readouterr()
    assert rc != 0 and "Traceback" not in out + err
    assert "the VIO cannot run, missing camera intrinsics" in err


def test_bag_with_odometry_fuses_it(drive, tmp_path, capsys):
    """Images without camera info, but /odom present: the VIO cannot run, the log's odometry is fused."""
    p = rewrite_log(drive, tmp_path / "with_odom.mcap", topics=FOREIGN, camera_info=False)
    rc = cli.main(["run", str(p), "--out", str(tmp_path / "r"), "--no-progress"])
    capsys.readouterr()
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert rc == 0 and m["odom_source"] == "log" and m["fusion"] == "adaptive"


def test_several_candidates_are_named(drive, tmp_path):
    two = tmp_path / "two_imus.mcap"
    r = open_log(drive)
    with LogWriter(two, topics=FOREIGN) as w:
        w.add_metadata(r.metadata)
        for m in r.measurements(("imu", "gnss")):
            if hasattr(m, "gyro_radps"):
                w.write_imu(m)
                w._w.write_message(  # a second Imu topic, as a bag with /imu/data and /imu/data_raw has
                    "/imu/data",
                    w._schema("sensor_msgs/msg/Imu"),
                    {
                        "header": {"stamp": {"sec": m.t_ns // 10**9, "nanosec": m.t_ns % 10**9}, "frame_id": "imu"},
                        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                        "orientation_covariance": [0.0] * 9,
                        "angular_velocity": {"x": 0.0, "y": 0.0, "z": 0.0},
                        "angular_velocity_covariance": [0.0] * 9,
                        "linear_acceleration": {"x": 0.0, "y": 0.0, "z": 9.8},
                        "linear_acceleration_covariance": [0.0] * 9,
                    },
                    log_time=m.t_ns,
                    publish_time=m.t_ns,
                )
            else:
                w.write_gnss(m)
    r2 = open_log(two)
    assert r2.topic("imu") is None and r2.topic("gnss") == "/gps/fix"
    (note,) = [n for n in r2.topic_notes if n.startswith("imu:")]
    assert "/imu/data, /imu/data_raw" in note and "--set topics.imu=TOPIC" in note
    r3 = open_log(two, FOREIGN.model_copy(update={"imu": "/imu/data_raw"}))
    assert r3.topic("imu") == "/imu/data_raw" and not any(n.startswith("imu:") for n in r3.topic_notes)


def test_viewer_opens_it_gnss_only(foreign_bag):
    """The viewer replays what ``gvio run`` runs: GNSS-only global poses, the same count."""
    from gvio.app.config import GvioConfig
    from gvio.app.viewer.replay import load_log
    from gvio.estimator.pipeline import Pipeline
    from gvio.estimator.run import merge_streams, run

    data = load_log(foreign_bag, GvioConfig())
    assert data.gnss_only and data.odom_source == "log" and not data.odometry
    cfg = data.config_for(GvioConfig())
    assert cfg.global_fusion.fusion == "gnss-only"
    result = run(Pipeline(cfg, data.calibration, odom_source="log"), merge_streams(data.fixes))
    assert len(result.poses) == 61
