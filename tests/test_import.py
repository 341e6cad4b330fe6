"""``gvio import`` of ROS bags: frames, topic mapping, determinism, errors, the robot_localization bag."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gvio.app import REPO_ROOT, cli
from gvio.app.errors import UserError
from gvio.app.importer import TfTree, parse_tf
from gvio.app.logio.reader import open_log

DATA = REPO_ROOT.parent / "shared" / "data"
CHECKER = REPO_ROOT.parent / "shared" / "tools" / "check_log.py"
RL_BAG = DATA / "robot_localization_test1" / "test1.bag"
#: robot_localization's own launch file for this bag (test_ekf_localization_node_bag1.test):
#: static_transform_publisher 0 -0.3 0.52 -1.570796327 0 1.570796327 base_link imu_link
RL_IMU_TF = "0 -0.3 0.52 -1.570796327 0 1.570796327"

T0 = 1_600_000_000_000_000_000
# IMU mounted rotated: R_base_imu, at p_base_imu
R_BASE_IMU = Rotation.from_euler("ZYX", [-np.pi / 2, 0.0, np.pi / 2]).as_matrix()
P_BASE_IMU = np.array([0.0, -0.3, 0.52])
P_BASE_GPS = np.array([0.4, 0.1, 1.0])
R_BASE_CAM = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)  # optical frame
P_BASE_CAM = np.array([1.2, 0.0, 0.8])


def _ros1_bag(path: Path, *, tf: bool = True, n: int = 120, extra_topic: bool = False) -> None:
    """A ROS 1 bag like a real robot's: rotated IMU in imu_link, fix in gps, wheel odom, camera, TF."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    if "tf2_msgs/msg/TFMessage" not in ts.types:  # not in rosbags' noetic store: register its one-line definition
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    V3, Q, P3 = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Point"]

    def hdr(t_ns: int, frame: str, seq: int = 0):
        return Header(seq=seq, stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id=frame)

    def quat(R):
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        return Q(x=x, y=y, z=z, w=w)

    def tfs(t_ns, parent, child, R, p):
        return T["geometry_msgs/msg/TransformStamped"](
            header=hdr(t_ns, parent),
            child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](translation=V3(x=p[0], y=p[1], z=p[2]), rotation=quat(R)),
        )

    with Writer(path) as w:
        c_imu = w.add_connection("/imu/data", "sensor_msgs/msg/Imu", typestore=ts)
        c_fix = w.add_connection("/fix", "sensor_msgs/msg/NavSatFix", typestore=ts)
        c_odom = w.add_connection("/husky_velocity_controller/odom", "nav_msgs/msg/Odometry", typestore=ts)
        c_img = w.add_connection("/cam/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        c_info = w.add_connection("/cam/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        c_tf = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=ts) if tf else None
        c_x = w.add_connection("/rosout_like", "std_msgs/msg/String", typestore=ts) if extra_topic else None
        if tf:
            msg = T["tf2_msgs/msg/TFMessage"](
                transforms=[
                    tfs(T0, "base_link", "imu_link", R_BASE_IMU, P_BASE_IMU),
                    tfs(T0, "base_link", "gps", np.eye(3), P_BASE_GPS),
                    tfs(T0, "base_link", "cam_mount", np.eye(3), P_BASE_CAM),
                    tfs(T0, "cam_mount", "cam_optical", R_BASE_CAM, np.zeros(3)),
                ]
            )
            w.write(c_tf, T0, ts.serialize_ros1(msg, "tf2_msgs/msg/TFMessage"))
        f_imu = np.array([0.2, 0.0, 9.81])  # base frame specific force
        w_base = np.array([0.0, 0.0, 0.1])  # turning left at 0.1 rad/s
        for i in range(n):
            t = T0 + i * 10_000_000
            a_imu = R_BASE_IMU.T @ f_imu
            g_imu = R_BASE_IMU.T @ w_base
            imu = T["sensor_msgs/msg/Imu"](
                header=hdr(t, "imu_link", i),
                orientation=Q(x=0, y=0, z=0, w=1),
                orientation_covariance=np.array([-1.0] + [0.0] * 8),
                angular_velocity=V3(x=g_imu[0], y=g_imu[1], z=g_imu[2]),
                angular_velocity_covariance=np.diag([4e-4] * 3).ravel(),
                linear_acceleration=V3(x=a_imu[0], y=a_imu[1], z=a_imu[2]),
                linear_acceleration_covariance=np.diag([1e-2] * 3).ravel(),
            )
            # the bag is in receive order: IMU messages arrive 3 ms after their stamp
            w.write(c_imu, t + 3_000_000, ts.serialize_ros1(imu, "sensor_msgs/msg/Imu"))
            if i % 10 == 0:
                st = T["sensor_msgs/msg/NavSatStatus"](status=0, service=1)
                fix = T["sensor_msgs/msg/NavSatFix"](
                    header=hdr(t, "/gps", i),
                    status=st,
                    latitude=42.0 + i * 1e-7,
                    longitude=-71.0,
                    altitude=10.0,
                    position_covariance=np.diag([0.81, 0.81, 3.24]).ravel(),
                    position_covariance_type=2,
                )
                w.write(c_fix, t + 50_000_000, ts.serialize_ros1(fix, "sensor_msgs/msg/NavSatFix"))
                yaw = 0.1 * i * 0.01
                Rb = Rotation.from_euler("z", yaw).as_matrix()
                pose = T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](position=P3(x=0.01 * i, y=0.0, z=0.0), orientation=quat(Rb)),
                    covariance=np.diag([1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 0.03]).ravel(),
                )
                twist = T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=V3(x=1.0, y=0, z=0), angular=V3(x=0, y=0, z=0.1)),
                    covariance=np.zeros(36),
                )
                od = T["nav_msgs/msg/Odometry"](
                    header=hdr(t, "odom", i), child_frame_id="base_link", pose=pose, twist=twist
                )
                w.write(c_odom, t + 1_000_000, ts.serialize_ros1(od, "nav_msgs/msg/Odometry"))
            if i % 20 == 0:
                rgb = np.zeros((24, 32, 3), np.uint8)
                rgb[..., 0] = 200  # red
                img = T["sensor_msgs/msg/Image"](
                    header=hdr(t, "cam_optical", i),
                    height=24,
                    width=32,
                    encoding="rgb8",
                    is_bigendian=0,
                    step=96,
                    data=rgb.ravel(),
                )
                w.write(c_img, t + 2_000_000, ts.serialize_ros1(img, "sensor_msgs/msg/Image"))
                roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
                info = T["sensor_msgs/msg/CameraInfo"](
                    header=hdr(t, "cam_optical", i),
                    height=24,
                    width=32,
                    distortion_model="plumb_bob",
                    D=np.array([0.1, -0.02, 0.0, 0.0, 0.0]),
                    K=np.array([30.0, 0, 16, 0, 31.0, 12, 0, 0, 1]),
                    R=np.eye(3).ravel(),
                    P=np.array([30.0, 0, 16, 0, 0, 31.0, 12, 0, 0, 0, 1, 0]),
                    binning_x=0,
                    binning_y=0,
                    roi=roi,
                )
                w.write(c_info, t + 2_000_000, ts.serialize_ros1(info, "sensor_msgs/msg/CameraInfo"))
            if c_x is not None and i == 5:
                w.write(c_x, t, ts.serialize_ros1(T["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("bag") / "robot.bag"
    _ros1_bag(p, extra_topic=True)
    return p


MAP = [
    "/imu/data=/imu",
    "/fix=/gnss/fix",
    "/husky_velocity_controller/odom=/odom",
    "/cam/image_raw=/camera/image/compressed",
    "/cam/camera_info=/camera/camera_info",
]


def _import(bag: Path, out: Path, *extra: str) -> int:
    args = ["import", "--no-progress", str(bag), str(out)]
    for m in MAP:
        args += ["--map", m]
    return cli.main(args + list(extra))


def test_frames_and_mapping(bag, tmp_path, capsys):
    out = tmp_path / "robot.mcap"
    assert _import(bag, out) == 0
    text = capsys.readouterr().out
    assert "skipped 1 x /rosout_like (std_msgs/msg/String): type not converted" in text
    r = open_log(out)
    imu = list(r.measurements(kinds=("imu",)))
    assert len(imu) == 120
    # IMU rotated into the base axes: gravity reaction on +z, yaw rate on z
    np.testing.assert_allclose(imu[0].accel_mps2, [0.2, 0.0, 9.81], atol=1e-9)
    np.testing.assert_allclose(imu[0].gyro_radps, [0.0, 0.0, 0.1], atol=1e-9)
    assert all(b.t_ns > a.t_ns for a, b in zip(imu, imu[1:]))
    cal = r.calibration
    # body origin = IMU: lever arm and camera re-expressed relative to it, chain cam_mount -> cam_optical composed
    np.testing.assert_allclose(cal.p_body_gnss_m, P_BASE_GPS - P_BASE_IMU, atol=1e-9)
    np.testing.assert_allclose(cal.T_body_camera[:3, 3], P_BASE_CAM - P_BASE_IMU, atol=1e-9)
    np.testing.assert_allclose(cal.T_body_camera[:3, :3], R_BASE_CAM, atol=1e-9)
    assert cal.camera.fx_px == 30.0 and cal.camera.fy_px == 31.0 and cal.camera.distortion[0] == 0.1
    assert cal.imu_noise.gyro_noise_density_radps_rthz == pytest.approx(np.sqrt(4e-4 / 100.0), rel=1e-3)
    # odometry moved to the IMU origin: p_body = p_base + R p_base_imu, covariance grown by the yaw variance
    odom = list(r.measurements(kinds=("odom",)))
    o = odom[5]
    Rb = o.T_odom_body[:3, :3]
    np.testing.assert_allclose(o.T_odom_body[:3, 3], np.array([0.5, 0, 0]) + Rb @ P_BASE_IMU, atol=1e-9)
    d = Rb @ P_BASE_IMU
    assert o.cov_pose[0, 0] == pytest.approx(1e-3 + 0.03 * d[1] ** 2 + 1e-3 * d[2] ** 2, rel=1e-6)
    assert o.cov_pose[5, 5] == pytest.approx(0.03)
    # rigid-body velocity at the IMU: v + w x p
    np.testing.assert_allclose(Rb.T @ o.v_odom_mps, [1.0, 0, 0] + np.cross([0, 0, 0.1], P_BASE_IMU), atol=1e-9)
    # images: rgb8 -> JPEG; red becomes a mid grey (0.299 * 200)
    frames = list(r.measurements(kinds=("image",)))
    assert len(frames) == 6 and abs(int(frames[0].image_gray.mean()) - 60) <= 3
    fixes = list(r.measurements(kinds=("gnss",)))
    assert len(fixes) == 12 and fixes[0].cov_enu_m2[2, 2] == 3.24 and fixes[0].covariance_type == 2
    md = r.metadata
    assert md["source"] == "rosbag robot.bag" and "import" in md["import_command"]
    assert md["lever_arm_source"] == "tf"
    assert not r.problems


def test_import_is_deterministic(bag, tmp_path, capsys):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    assert _import(bag, a) == 0 and _import(bag, b) == 0
    capsys.readouterr()
    # the metadata holds the command (paths differ); everything else is byte-identical
    ra, rb = open_log(a), open_log(b)
    ma, mb = dict(ra.metadata), dict(rb.metadata)
    ma.pop("import_command"), mb.pop("import_command")
    assert ma == mb
    import re

    strip = lambda p: re.sub(rb"gvio import[^\x00]*?\.mcap", b"", p.read_bytes())  # noqa: E731
    assert len(a.read_bytes()) == len(b.read_bytes())
    assert strip(a) == strip(b)


def test_no_tf_uses_flags_and_warns(tmp_path, capsys):
    p = tmp_path / "notf.bag"
    _ros1_bag(p, tf=False, n=40)
    out = tmp_path / "notf.mcap"
    assert _import(p, out) == 0
    text = capsys.readouterr().out
    assert "no transform base_link -> imu_link" in text and "from +z" in text  # gravity check caught the mount
    assert "lever arm unknown" in text
    out2 = tmp_path / "notf_flags.mcap"
    tf = " ".join(str(x) for x in P_BASE_IMU) + " -1.5707963267948966 0 1.5707963267948966"
    assert _import(p, out2, "--imu-tf", tf, "--lever-arm", "0.4,0.1,1.0") == 0
    text = capsys.readouterr().out
    assert "from +z" not in text
    r = open_log(out2)
    np.testing.assert_allclose(next(iter(r.measurements(kinds=("imu",)))).accel_mps2, [0.2, 0, 9.81], atol=1e-9)
    np.testing.assert_allclose(r.calibration.p_body_gnss_m, P_BASE_GPS - P_BASE_IMU, atol=1e-9)
    assert r.metadata["lever_arm_source"] == "--lever-arm"


def test_tf_tree_and_parse_tf():
    tf = TfTree()
    A = parse_tf("1 2 3 0.3 0.2 0.1", "t")
    B = parse_tf("0 0 1 0 0 0.7071067811865476 0.7071067811865476", "t")
    tf.add("/base_link", "a", A)
    tf.add("a", "b", B)
    tf.add("base_link", "c", np.eye(4))
    np.testing.assert_allclose(tf.lookup("base_link", "b"), A @ B)
    np.testing.assert_allclose(tf.lookup("c", "b"), A @ B)  # through the common ancestor
    np.testing.assert_allclose(tf.lookup("b", "base_link"), np.linalg.inv(A @ B))
    assert tf.lookup("base_link", "unknown") is None
    R = Rotation.from_euler("ZYX", [0.3, 0.2, 0.1]).as_matrix()
    np.testing.assert_allclose(A[:3, :3], R)
    with pytest.raises(UserError):
        parse_tf("1 2 3", "--imu-tf")
    with pytest.raises(UserError):
        parse_tf("1 2 3 a b c", "--imu-tf")


def test_bad_inputs_give_one_line(tmp_path, bag, capsys):
    notbag = tmp_path / "x.bag"
    notbag.write_bytes(b"definitely not a bag")
    assert cli.main(["import", "--no-progress", str(notbag), str(tmp_path / "o.mcap")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and str(notbag) in err and "cannot be read as a ROS bag" in err
    assert cli.main(["import", "--no-progress", str(bag), str(tmp_path / "o.mcap"), "--map", "/nope=/imu"]) == 2
    err = capsys.readouterr().err
    assert "the bag has no topic /nope" in err and "/imu/data" in err
    assert cli.main(["import", "--no-progress", str(bag), str(tmp_path / "o.mcap"), "--map", "/fix=/odom"]) == 2
    assert "must go to /gnss/fix" in capsys.readouterr().err
    assert cli.main(["import", str(tmp_path / "missing.bag"), str(tmp_path / "o.mcap")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert cli.main(["import", str(bag), str(tmp_path / "nodir" / "o.mcap")]) == 2
    assert "output directory does not exist" in capsys.readouterr().err


def test_ros2_bag_directory_import(bag, tmp_path, capsys):
    """The same importer reads ROS 2 bags (rosbags converts them the same way)."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts2 = get_typestore(Stores.ROS2_HUMBLE)
    d = tmp_path / "ros2bag"
    with AnyReader([bag]) as r, Writer(d, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for c in r.connections:
            if c.msgtype == "std_msgs/msg/String":
                continue
            conns[c.id] = w.add_connection(c.topic, c.msgtype, typestore=ts2)
        for c, t, raw in r.messages():
            if c.id in conns:
                msg = r.deserialize(raw, c.msgtype)
                w.write(conns[c.id], t, ts2.serialize_cdr(_ros2ify(msg, ts2), c.msgtype))
    out = tmp_path / "from_ros2.mcap"
    assert _import(d, out) == 0
    capsys.readouterr()
    r = open_log(out)
    assert len(list(r.measurements(kinds=("imu",)))) == 120
    np.testing.assert_allclose(r.calibration.p_body_gnss_m, P_BASE_GPS - P_BASE_IMU, atol=1e-9)


def _ros2ify(msg, ts2):
    """A ROS 1 message object (rosbags) -> the ROS 2 Humble type (drops seq, renames K/D/R/P)."""
    import dataclasses

    name = msg.__msgtype__
    cls = ts2.types[name]
    kw = {}
    src = {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}
    for f in dataclasses.fields(cls):
        if f.name == "__msgtype__":
            continue
        v = src.get(f.name, src.get(f.name.upper()))
        if hasattr(v, "__msgtype__"):
            v = _ros2ify(v, ts2)
        elif isinstance(v, list):
            v = [_ros2ify(x, ts2) if hasattr(x, "__msgtype__") else x for x in v]
        kw[f.name] = v
    return cls(**kw)


# ------------------------------------------------------------------------------ real data
@pytest.mark.skipif(not RL_BAG.exists(), reason=f"robot_localization bag not present at {RL_BAG}")
def test_robot_localization_bag(tmp_path, capsys):
    out = tmp_path / "rl.mcap"
    rc = cli.main(["import", "--no-progress", str(RL_BAG), str(out), "--imu-tf", RL_IMU_TF])
    text = capsys.readouterr().out
    assert rc == 0
    assert "/imu: 11865 messages" in text and "/gnss/fix: 989 messages" in text and "/odom: 3952 messages" in text
    r = open_log(out)
    imu = [m for _, m in zip(range(100), r.measurements(kinds=("imu",)))]
    f = np.mean([m.accel_mps2 for m in imu], axis=0)
    assert (
        f[2] > 9.7 and np.hypot(f[0], f[1]) < 0.15
    )  # the mount from robot_localization's launch file puts gravity on +z
    fixes = list(r.measurements(kinds=("gnss",)))
    assert len(fixes) == 989 and fixes[0].status == 1 and fixes[0].cov_enu_m2[0, 0] == pytest.approx(0.81)
    assert not r.problems
    if CHECKER.exists():
        res = subprocess.run([sys.executable, str(CHECKER), str(out)], capture_output=True, text=True, timeout=120)
        assert res.returncode == 0 and "conforms" in res.stdout, res.stdout + res.stderr
