"""Bad input (issue 2): every damaged or odd log gets one clear message naming the file, topic and
message index, and the reader / ``gvio info`` either stops with a non-zero exit code or skips
with a counted warning. Never a traceback.

All logs are synthetic, written with ``LogWriter`` (or the raw mcap writer for things LogWriter
refuses to produce) into ``tmp_path``.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter

from gvio.app import REPO_ROOT, cli
from gvio.app.config import TopicsConfig
from gvio.app.errors import LogError
from gvio.app.logio import schema as S
from gvio.app.logio.reader import ReaderSettings, open_log
from gvio.app.logio.writer import LogWriter
from gvio.estimator.types import CameraFrame, CameraIntrinsics, GnssFix, GroundTruthPose, ImuSample, OdometrySample

T0 = 1_000_000_000
N_IMU = 600  # 6 s at 100 Hz


def write_log(
    path: Path,
    *,
    n_imu: int = N_IMU,
    chunk_size: int = 16 * 1024,
    images: bool = True,
    tf_static: bool = True,
    camera_info: bool = True,
    imu_stamps: list[int] | None = None,
    imu_bad: dict[int, float] | None = None,
    gnss_bad: dict[int, float] | None = None,
    odom_bad: set[int] | None = None,
    topics: TopicsConfig | None = None,
) -> dict[str, int]:
    """A small drive: IMU 100 Hz, images 10 Hz (64x48 JPEG), GNSS/odom/ground truth 10 Hz.

    ``imu_bad`` / ``gnss_bad``: message index -> value put into the first field (NaN, inf);
    ``imu_stamps``: explicit IMU stamps (to make duplicates or backwards steps).
    Returns the number of messages written per kind.
    """
    rng = np.random.default_rng(1)
    counts = {"imu": 0, "image": 0, "gnss": 0, "odom": 0, "ground_truth": 0}
    with LogWriter(path, topics=topics, chunk_size=chunk_size) as w:
        w.add_metadata(
            {
                "enu_origin_lat_deg": 48.1,
                "enu_origin_lon_deg": 11.5,
                "enu_origin_alt_m": 520.0,
                "source": "test_reader_bad_input",
            }
        )
        if tf_static:
            T_bc = np.eye(4)
            T_bc[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
            w.write_tf_static(0, T_bc, np.array([0.2, 0.0, 1.1]))
        if camera_info and images:
            w.write_camera_info(0, CameraIntrinsics(64, 48, 50.0, 50.0, 32.0, 24.0))
        gi = 0
        for i in range(n_imu):
            t = imu_stamps[i] if imu_stamps is not None else T0 + i * 10_000_000
            gyro = np.array([0.01, -0.02, 0.03])
            if imu_bad and i in imu_bad:
                gyro = np.array([imu_bad[i], 0.0, 0.0])
            w.write_imu(ImuSample(t, gyro, np.array([0.1, 0.0, 9.81])))
            counts["imu"] += 1
            if i % 10 == 0:
                tt = T0 + i * 10_000_000
                if images:
                    w.write_image(CameraFrame(tt, rng.integers(0, 255, (48, 64), dtype=np.uint8)))
                    counts["image"] += 1
                lat = 48.1 + gi * 1e-6
                if gnss_bad and gi in gnss_bad:
                    lat = gnss_bad[gi]
                w.write_gnss(GnssFix(tt, lat, 11.5, 520.0, np.diag([1.0, 1.0, 4.0])))
                counts["gnss"] += 1
                T = np.eye(4)
                T[0, 3] = gi * 0.5
                if odom_bad and gi in odom_bad:
                    T[1, 3] = np.nan
                w.write_odom(OdometrySample(tt, T, 0))
                counts["odom"] += 1
                w.write_ground_truth(GroundTruthPose(tt, T))
                counts["ground_truth"] += 1
                gi += 1
    return counts


def count_kinds(reader) -> dict[str, int]:
    out: dict[str, int] = {}
    names = {
        "ImuSample": "imu",
        "CameraFrame": "image",
        "GnssFix": "gnss",
        "OdometrySample": "odom",
        "GroundTruthPose": "ground_truth",
    }
    for m in reader.measurements():
        k = names[type(m).__name__]
        out[k] = out.get(k, 0) + 1
    return out


def problem_texts(reader) -> str:
    return "\n".join(reader.problem_examples)


def run_info(path: Path, capsys, *extra: str) -> tuple[int, str, str]:
    """``gvio info`` in-process; any exception escaping ``cli.main`` fails the test (= a traceback)."""
    rc = cli.main(["info", str(path), *extra])
    out, err = capsys.readouterr()
    assert "Traceback" not in err and "Traceback" not in out
    return rc, out, err


@pytest.fixture(scope="module")
def good_log(tmp_path_factory) -> tuple[Path, dict[str, int]]:
    p = tmp_path_factory.mktemp("good") / "good.mcap"
    counts = write_log(p)
    return p, counts


# --------------------------------------------------------------------------- the intact reference
def test_intact_log_reads_completely(good_log, capsys):
    path, counts = good_log
    r = open_log(path)
    assert count_kinds(r) == counts
    assert not r.problems
    assert r.indexed
    rc, out, err = run_info(path, capsys)
    assert rc == 0, err
    assert "problems:  none" in out


# --------------------------------------------------------------------------- truncation
@pytest.mark.parametrize("cut", [0.03, 0.35, 0.7, 0.97, -1])
def test_truncated_mcap(good_log, tmp_path, capsys, cut):
    path, counts = good_log
    data = path.read_bytes()
    n = len(data) - 1 if cut == -1 else int(len(data) * cut)
    bad = tmp_path / f"cut_{n}.mcap"
    bad.write_bytes(data[:n])
    try:
        r = open_log(bad)
    except LogError as e:
        msg = str(e)
        assert str(bad) in msg and "truncated" in msg
        rc, _out, err = run_info(bad, capsys)
        assert rc == 2 and str(bad) in err and "truncated" in err
        return
    got = count_kinds(r)
    total = sum(got.values())
    assert 0 < total <= sum(counts.values())
    # what survives is a prefix: every kind that was read is read from its start, in order
    assert not r.indexed
    texts = problem_texts(r)
    assert str(bad) in texts and ("no summary" in texts or "truncated" in texts)
    if cut == -1:  # only the footer is damaged: every message is still there
        assert got == counts
    rc, out, _err = run_info(bad, capsys)
    assert rc == 1
    assert "no summary section" in out


def test_truncation_keeps_every_complete_chunk(good_log, tmp_path):
    path, counts = good_log
    data = path.read_bytes()
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 4, "the test log must span several chunks"
    third = chunks[2]
    bad = tmp_path / "cut_in_third_chunk.mcap"
    bad.write_bytes(data[: third.chunk_start_offset + third.chunk_length // 2])
    r = open_log(bad)
    n_imu = sum(1 for m in r.measurements(kinds=("imu",)))
    # the first two chunks are complete: everything logged before the third chunk starts is there
    expected = sum(1 for i in range(N_IMU) if T0 + i * 10_000_000 < third.message_start_time)
    assert n_imu >= expected > 0
    assert f"byte {third.chunk_start_offset}" in problem_texts(r)


# --------------------------------------------------------------------------- corruption
def _chunk_offsets(path: Path):
    with open(path, "rb") as f:
        return sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def test_corrupt_bytes_in_a_chunk_skip_only_that_chunk(good_log, tmp_path, capsys):
    path, counts = good_log
    chunks = _chunk_offsets(path)
    victim = chunks[1]
    data = bytearray(path.read_bytes())
    mid = victim.chunk_start_offset + victim.chunk_length // 2
    data[mid : mid + 32] = bytes(range(32))  # random JPEG bytes do not compress: this hits message data
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    r = open_log(bad)
    got = count_kinds(r)
    assert 0 < sum(got.values()) < sum(counts.values())
    texts = problem_texts(r)
    assert f"{bad}" in texts and f"chunk at byte {victim.chunk_start_offset}" in texts
    assert "CRC mismatch" in texts
    # the chunks after the damaged one are read: the last IMU sample is there
    last = [m.t_ns for m in open_log(bad).measurements(kinds=("imu",))][-1]
    assert last == T0 + (N_IMU - 1) * 10_000_000
    rc, out, _ = run_info(bad, capsys)
    assert rc == 1 and "CRC mismatch" in out


def test_corrupt_compressed_chunk(tmp_path, capsys):
    """A chunk whose zstd stream is broken (IMU data compresses well, so this hits the zstd frame)."""
    p = tmp_path / "imu_only.mcap"
    write_log(p, images=False, n_imu=3000, chunk_size=8 * 1024)
    chunks = _chunk_offsets(p)
    assert len(chunks) >= 3
    data = bytearray(p.read_bytes())
    victim = chunks[1]
    start = victim.chunk_start_offset + 9 + 8 * 3 + 4 + 4 + len("zstd") + 8  # start of compressed data
    data[start : start + 16] = b"\xff" * 16
    bad = tmp_path / "zstd_broken.mcap"
    bad.write_bytes(bytes(data))
    r = open_log(bad)
    imu = [m.t_ns for m in r.measurements(kinds=("imu",))]
    assert 0 < len(imu) < 3000
    assert imu[-1] == T0 + 2999 * 10_000_000  # reading continues after the broken chunk
    assert f"chunk at byte {victim.chunk_start_offset}" in problem_texts(r)
    rc, out, _ = run_info(bad, capsys)
    assert rc == 1


def test_message_numbers_survive_a_skipped_chunk(tmp_path):
    """After a damaged chunk, later problems still name the true index of the message in its topic."""
    p = tmp_path / "nan_late.mcap"
    write_log(p, images=False, n_imu=3000, chunk_size=8 * 1024, imu_bad={2900: float("nan")})
    chunks = _chunk_offsets(p)
    data = bytearray(p.read_bytes())
    victim = chunks[1]
    start = victim.chunk_start_offset + 9 + 8 * 3 + 4 + 4 + len("zstd") + 8
    data[start : start + 16] = b"\xff" * 16
    bad = tmp_path / "nan_late_broken.mcap"
    bad.write_bytes(bytes(data))
    r = open_log(bad)
    list(r.measurements(kinds=("imu",)))
    assert "/imu message 2900: NaN or infinite" in problem_texts(r)


def test_undecodable_payload_is_a_counted_skip(tmp_path, capsys):
    p = tmp_path / "garbage_payload.mcap"
    with open(p, "wb") as f:
        w = McapWriter(f)
        w.start(profile="ros2", library="test")
        sid = w.register_schema(S.IMU, "ros2msg", S.msgdef(S.IMU).encode())
        cid = w.register_channel("/imu", "cdr", sid)
        good = _imu_cdr()
        for i in range(20):
            payload = b"\x00\x01\x00\x00\x07" if i == 5 else good(i)
            w.add_message(cid, T0 + i * 10_000_000, payload, T0 + i * 10_000_000)
        w.finish()
    r = open_log(p)
    n = sum(1 for _ in r.measurements(kinds=("imu",)))
    assert n == 19
    assert "/imu message 5: cannot be decoded as sensor_msgs/msg/Imu" in problem_texts(r)
    rc, out, _ = run_info(p, capsys)
    assert rc == 1 and "/imu message 5" in out


def _imu_cdr():
    """A function i -> CDR bytes of a valid Imu message (encoded by mcap_ros2, read back)."""
    import io

    from mcap_ros2.writer import Writer as Ros2Writer

    def encode(i: int) -> bytes:
        b = io.BytesIO()
        w = Ros2Writer(b)
        w.write_message("/imu", w.register_msgdef(S.IMU, S.msgdef(S.IMU)), _imu_msg(T0 + i * 10_000_000), log_time=0)
        w.finish()
        b.seek(0)
        return next(iter(make_reader(b).iter_messages()))[2].data

    return encode


# --------------------------------------------------------------------------- topics and types
def test_no_expected_topics(tmp_path, capsys):
    p = tmp_path / "other_topics.mcap"
    write_log(
        p,
        topics=TopicsConfig(
            imu="/foo/imu",
            gnss="/foo/fix",
            odom="/foo/odom",
            ground_truth="/foo/gt",
            image_compressed="/foo/img",
            camera_info="/foo/info",
            tf_static="/foo/tf",
        ),
    )
    with pytest.raises(LogError) as e:
        open_log(p, settings=ReaderSettings(find_topics_by_type=False))
    msg = str(e.value)
    assert str(p) in msg and "none of the expected topics" in msg and "/foo/imu (sensor_msgs/msg/Imu)" in msg
    # by default the absent topics are found by their type, one candidate per kind
    r = open_log(p)
    assert r.topic("imu") == "/foo/imu" and r.topic("gnss") == "/foo/fix"
    assert r.topics.imu == "/foo/imu" and any("--set topics.imu=TOPIC" in n for n in r.topic_notes)
    # two Odometry topics: neither is taken, both are named with the flag that picks one
    assert r.topic("odom") is None
    assert any("/foo/gt, /foo/odom" in n and "--set topics.odom=TOPIC" in n for n in r.topic_notes)
    assert r.topic("tf_static") is None  # /foo/tf may carry moving frames: not taken for /tf_static
    rc, out, _ = run_info(p, capsys)
    assert rc in (0, 1) and "/foo/imu (sensor_msgs/msg/Imu) used for the absent /imu" in out
    # the same log is fine once the topics are mapped
    rc, out, _ = run_info(p, capsys, "--set", "topics.imu=/foo/imu", "--set", "topics.gnss=/foo/fix")
    assert rc in (0, 1) and "/foo/imu" in out


def test_wrong_type_on_a_topic(tmp_path, capsys):
    """NavSatFix written on /imu: the topic is ignored with a message, the rest is read."""
    p = tmp_path / "wrong_type.mcap"
    write_log(p, images=False, topics=TopicsConfig(imu="/gnss/fix", gnss="/imu"))
    r = open_log(p)
    got = count_kinds(r)
    assert "imu" not in got and "gnss" not in got and got["odom"] > 0
    texts = problem_texts(r)
    assert "/imu: has type 'sensor_msgs/msg/NavSatFix', expected sensor_msgs/msg/Imu" in texts
    assert "/gnss/fix: has type 'sensor_msgs/msg/Imu'" in texts
    rc, out, _ = run_info(p, capsys)
    assert rc == 1 and "expected sensor_msgs/msg/Imu" in out


# --------------------------------------------------------------------------- values
def test_nan_and_inf_values_are_counted_skips(tmp_path, capsys):
    p = tmp_path / "nan.mcap"
    counts = write_log(
        p, imu_bad={7: float("nan"), 8: float("inf"), 300: float("-inf")}, gnss_bad={3: float("nan")}, odom_bad={4, 5}
    )
    r = open_log(p)
    got = count_kinds(r)
    assert got["imu"] == counts["imu"] - 3
    assert got["gnss"] == counts["gnss"] - 1
    assert got["odom"] == counts["odom"] - 2
    assert r.problems[("/imu", "NaN or infinite angular_velocity/linear_acceleration: skipped")] == 3
    texts = problem_texts(r)
    assert f"{p}: /imu message 7: NaN or infinite" in texts
    assert "/gnss/fix message 3: NaN or infinite latitude" in texts
    assert "/odom message 4: NaN or infinite pose" in texts
    rc, out, _ = run_info(p, capsys)
    assert rc == 1
    assert "     3 x  " in out and "/imu message 7" in out


def _imu_msg(stamp_ns: int) -> dict:
    return {
        "header": S.header(stamp_ns, "base_link"),
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        "orientation_covariance": [-1.0] + [0.0] * 8,
        "angular_velocity": S.vec3([0, 0, 0]),
        "angular_velocity_covariance": [0.0] * 9,
        "linear_acceleration": S.vec3([0, 0, 9.81]),
        "linear_acceleration_covariance": [0.0] * 9,
    }


def test_duplicate_and_backwards_stamps(tmp_path, capsys):
    """Header stamps that repeat or go back while the log (receive) time moves on, as a recorder sees."""
    from mcap_ros2.writer import Writer as Ros2Writer

    stamps = [T0 + i * 10_000_000 for i in range(200)]
    stamps[10] = stamps[9]  # duplicate
    stamps[20] = stamps[15]  # backwards
    p = tmp_path / "stamps.mcap"
    with open(p, "wb") as f:
        w = Ros2Writer(f)
        sch = w.register_msgdef(S.IMU, S.msgdef(S.IMU))
        for i, st in enumerate(stamps):
            w.write_message("/imu", sch, _imu_msg(st), log_time=T0 + i * 10_000_000 + 2_000_000)
        w.finish()
    r = open_log(p)
    imu = [m.t_ns for m in r.measurements(kinds=("imu",))]
    assert len(imu) == 200 - 2
    assert all(b > a for a, b in zip(imu, imu[1:]))
    texts = problem_texts(r)
    assert "/imu message 10: duplicate header stamp" in texts
    assert "/imu message 20: backwards header stamp" in texts
    rc, out, _ = run_info(p, capsys)
    assert rc == 1 and "duplicate header stamp" in out and "backwards header stamp" in out


def test_image_stamp_problems_found_without_decoding(tmp_path, capsys):
    """``gvio info`` reads image header stamps from the CDR bytes; backwards ones are reported."""
    import cv2
    from mcap_ros2.writer import Writer as Ros2Writer

    p = tmp_path / "img_stamps.mcap"
    jpeg = cv2.imencode(".jpg", np.zeros((8, 8), np.uint8))[1].tobytes()
    with open(p, "wb") as f:
        w = Ros2Writer(f)
        sch = w.register_msgdef(S.COMPRESSED_IMAGE, S.msgdef(S.COMPRESSED_IMAGE))
        for i, k in enumerate([0, 1, 2, 1, 4, 5]):
            msg = {"header": S.header(T0 + k * 50_000_000, "camera"), "format": "jpeg", "data": jpeg}
            w.write_message("/camera/image/compressed", sch, msg, log_time=T0 + i * 50_000_000 + 1000)
        w.finish()
    rc, out, _ = run_info(p, capsys)
    assert rc == 1 and "/camera/image/compressed message 3: backwards header stamp" in out


# --------------------------------------------------------------------------- calibration
def test_missing_tf_static_and_camera_info(tmp_path, capsys):
    p = tmp_path / "no_calib.mcap"
    write_log(p, tf_static=False, camera_info=False)
    r = open_log(p)
    cal = r.calibration
    assert cal.camera is None
    np.testing.assert_allclose(cal.p_body_gnss_m, r.settings.calibration_defaults.p_body_gnss_m)
    joined = "\n".join(r.calibration_problems)
    assert "no /tf_static" in joined and "no usable /camera/camera_info" in joined
    assert str(p) in joined
    assert count_kinds(r)["imu"] == N_IMU  # measurements are still usable
    rc, out, _ = run_info(p, capsys)
    assert rc == 1
    assert "not in the log (config default)" in out and "camera: none" in out


def test_invalid_camera_info(tmp_path):
    p = tmp_path / "bad_k.mcap"
    with LogWriter(p) as w:
        w.write_tf_static(0, np.eye(4), np.zeros(3))
        w.write_camera_info(0, CameraIntrinsics(64, 48, float("nan"), 50.0, 32.0, 24.0))
        w.write_imu(ImuSample(T0, np.zeros(3), np.array([0, 0, 9.81])))
        w.write_image(CameraFrame(T0, np.zeros((48, 64), np.uint8)))
    r = open_log(p)
    assert r.calibration.camera is None
    assert "/camera/camera_info message 0: camera info with invalid K or size" in problem_texts(r)


# --------------------------------------------------------------------------- not a log at all
@pytest.mark.parametrize(
    "content, words",
    [
        (b"", "empty file"),
        (b"hello, this is text and not a log\n", "not an MCAP file"),
        (b"#ROSBAG V2.0\n" + b"\x00" * 64, "gvio import"),
        (b"\x89MCAP0\r\n", "no readable message"),
    ],
)
def test_not_an_mcap(tmp_path, capsys, content, words):
    p = tmp_path / "bad.mcap"
    p.write_bytes(content)
    with pytest.raises(LogError) as e:
        open_log(p)
    assert str(p) in str(e.value) and words in str(e.value)
    rc, out, err = run_info(p, capsys)
    assert rc == 2 and words in err and str(p) in err and out == ""


def test_missing_path(tmp_path, capsys):
    p = tmp_path / "nothing_here.mcap"
    rc, _, err = run_info(p, capsys)
    assert rc == 2 and "no such file" in err and str(p) in err


# --------------------------------------------------------------------------- ROS 2 bag directory
def test_ros2_bag_directory_read_correctly(tmp_path, good_log):
    """A real ROS 2 bag (metadata.yaml + .mcap) written by rosbags is read like the bare file."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    path, counts = good_log
    ts = get_typestore(Stores.ROS2_HUMBLE)
    bag = tmp_path / "bag"
    with open(path, "rb") as f, Writer(bag, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        reader = make_reader(f)
        summary = reader.get_summary()
        for ch in summary.channels.values():
            conns[ch.id] = w.add_connection(ch.topic, summary.schemas[ch.schema_id].name, typestore=ts)
        for _s, ch, m in reader.iter_messages():
            w.write(conns[ch.id], m.log_time, m.data)
    assert (bag / "metadata.yaml").exists() and list(bag.glob("*.mcap"))
    r = open_log(bag)
    got = count_kinds(r)
    assert got == counts
    ref = list(open_log(path).measurements(kinds=("gnss",)))
    bagged = list(r.measurements(kinds=("gnss",)))
    assert [(m.t_ns, m.lat_deg) for m in ref] == [(m.t_ns, m.lat_deg) for m in bagged]
    assert r.calibration.camera is not None and r.calibration.camera.fx_px == 50.0


def test_ros2_bag_directory_problems(tmp_path, capsys):
    empty = tmp_path / "empty_dir"
    empty.mkdir()
    rc, _, err = run_info(empty, capsys)
    assert rc == 2 and "without .mcap files" in err
    listed = tmp_path / "listed"
    listed.mkdir()
    (listed / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  version: 8\n  storage_identifier: mcap\n  relative_file_paths: [gone_0.mcap]\n"
    )
    rc, _, err = run_info(listed, capsys)
    assert rc == 2 and "gone_0.mcap" in err
    broken = tmp_path / "broken_yaml"
    broken.mkdir()
    (broken / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    rc, _, err = run_info(broken, capsys)
    assert rc == 2 and "not valid YAML" in err


# --------------------------------------------------------------------------- the real entry point
def test_console_script_never_prints_a_traceback(tmp_path, good_log):
    """Through a subprocess, as a user runs it: truncated, corrupt and non-MCAP inputs."""
    path, _ = good_log
    data = path.read_bytes()
    cases = {"half.mcap": data[: len(data) // 2], "text.mcap": b"not a log"}
    for name, content in cases.items():
        p = tmp_path / name
        p.write_bytes(content)
        res = subprocess.run(
            [sys.executable, "-m", "gvio.app.cli", "info", str(p)],
            capture_output=True,
            text=True,
            cwd=REPO_ROOT,
            timeout=120,
        )
        assert "Traceback" not in res.stderr, res.stderr
        assert res.returncode in (1, 2)
        assert str(p) in res.stderr + res.stdout


def test_random_damage_never_raises_anything_but_logerror(tmp_path):
    """Seeded mutations (bit flips, bursts, zeroed runs, insertions, cuts) of a small multi-chunk log."""
    import random

    from gvio.app.info import inspect_log

    src = tmp_path / "src.mcap"
    write_log(src, n_imu=200, chunk_size=4096)
    data = src.read_bytes()
    rng = random.Random(1234)
    outcomes = {"readable": 0, "LogError": 0}
    for it in range(40):
        b = bytearray(data)
        mode = it % 5
        i = rng.randrange(len(b))
        if mode == 0:
            for _ in range(4):
                j = rng.randrange(len(b))
                b[j] ^= 1 << rng.randrange(8)
        elif mode == 1:
            b[i : i + 100] = bytes(rng.randrange(256) for _ in range(100))
        elif mode == 2:
            b[i : i + 64] = bytes(64)
        elif mode == 3:
            b[i:i] = bytes(rng.randrange(256) for _ in range(20))
        else:
            b = b[:i]
        p = tmp_path / f"m{it}.mcap"
        p.write_bytes(bytes(b))
        try:
            info = inspect_log(p, check_images=True)
        except LogError as e:
            assert str(p) in str(e)
            outcomes["LogError"] += 1
            continue
        outcomes["readable"] += 1
        for text, n in info.problems:
            assert n >= 1 and text
    assert outcomes["readable"] > 0


def test_broken_schema_is_one_counted_problem(tmp_path, capsys):
    p = tmp_path / "bad_schema.mcap"
    with open(p, "wb") as f:
        w = McapWriter(f)
        w.start(profile="ros2", library="test")
        sid = w.register_schema(
            S.IMU, "ros2msg", S.msgdef(S.IMU).replace("std_msgs/Header", "std_-sgs/Header").encode()
        )
        cid = w.register_channel("/imu", "cdr", sid)
        good = _imu_cdr()
        for i in range(30):
            w.add_message(cid, T0 + i * 10_000_000, good(i), T0 + i * 10_000_000)
        w.finish()
    r = open_log(p)
    assert list(r.measurements(kinds=("imu",))) == []
    ((key, n),) = r.problems.items()
    assert key[0] == "/imu" and key[1].startswith("schema 'sensor_msgs/msg/Imu' cannot be parsed") and n == 30
    assert "/imu message 0: schema" in problem_texts(r)
    rc, out, err = run_info(p, capsys)
    assert rc == 2 and "no message could be read" in err  # every message of the only topic is unusable
    assert "Error processing" not in err  # the schema parser's own stderr chatter is swallowed
    assert "cannot be parsed" in out
