"""``LogWriter``: writes gvio logs (MCAP, ROS 2 profile, CDR, standard message types)."""

from __future__ import annotations

from pathlib import Path
from typing import IO

import cv2
import numpy as np
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer as McapRos2Writer

from gvio.app.config import FramesConfig, TopicsConfig
from gvio.app.logio import schema as S
from gvio.estimator.types import (
    CameraFrame,
    CameraIntrinsics,
    GnssFix,
    GroundTruthPose,
    ImuSample,
    OdometrySample,
)

METADATA_NAME = "gvio"


class LogWriter:
    """Writes measurements to an MCAP log. Call in log-time order; ``close()`` when done.

    ``imu_gyro_var_radps2`` / ``imu_accel_var_mps2_2`` set the per-sample variances written into
    every Imu message's covariance diagonals (the reader derives noise densities from them).
    """

    def __init__(
        self,
        path_or_stream: str | Path | IO[bytes],
        topics: TopicsConfig | None = None,
        frames: FramesConfig | None = None,
        chunk_size: int = 4 * 1024 * 1024,
    ) -> None:
        self.topics = topics or TopicsConfig()
        self.frames = frames or FramesConfig()
        if isinstance(path_or_stream, (str, Path)):
            self._file: IO[bytes] | None = open(path_or_stream, "wb")
            stream = self._file
        else:
            self._file = None
            stream = path_or_stream
        self._w = McapRos2Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._schemas: dict[str, object] = {}
        self._imu_cov = ([0.0] * 9, [0.0] * 9)
        self._seq: dict[str, int] = {}
        self._raw_channels: dict[str, int] = {}
        self.closed = False

    # ---------------------------------------------------------------- plumbing
    def _schema(self, msgtype: str):
        sch = self._schemas.get(msgtype)
        if sch is None:
            sch = self._w.register_msgdef(msgtype, S.msgdef(msgtype))
            self._schemas[msgtype] = sch
        return sch

    def _write(self, topic: str, msgtype: str, msg: dict, t_ns: int) -> None:
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._w.write_message(
            topic, self._schema(msgtype), msg, log_time=int(t_ns), publish_time=int(t_ns), sequence=seq
        )

    def write_message(self, topic: str, msgtype: str, msg: dict, t_ns: int) -> None:
        """Any ROS 2 message type of rosbags' Humble store, given as a dict."""
        self._write(topic, msgtype, msg, t_ns)

    def write_raw(self, topic: str, msgtype: str, schema_text: str, cdr: bytes, t_ns: int) -> None:
        """An already CDR-encoded message (copied from another log) on its own channel."""
        ch = self._raw_channels.get(topic)
        if ch is None:
            mw = self._w._writer  # mcap_ros2 registers channels only for messages it encodes
            sid = mw.register_schema(msgtype, "ros2msg", schema_text.encode())
            ch = self._raw_channels[topic] = mw.register_channel(topic=topic, message_encoding="cdr", schema_id=sid)
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._w._writer.add_message(
            channel_id=ch, log_time=int(t_ns), publish_time=int(t_ns), sequence=seq, data=bytes(cdr)
        )

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream") -> None:
        """An MCAP attachment (a file carried in the log, with its own CRC)."""
        self._w.add_attachment(0, 0, name, media_type, data)

    def add_metadata(self, metadata: dict[str, object], name: str = METADATA_NAME) -> None:
        """A metadata record; values are stringified (floats with repr, so they round-trip)."""
        self._w.add_metadata(name, {str(k): (repr(v) if isinstance(v, float) else str(v)) for k, v in metadata.items()})

    # ---------------------------------------------------------------- messages
    def set_imu_noise(self, gyro_var_radps2: float, accel_var_mps2_2: float) -> None:
        """Per-sample variances written into the Imu covariance diagonals."""
        g = [0.0] * 9
        a = [0.0] * 9
        for i in (0, 4, 8):
            g[i] = float(gyro_var_radps2)
            a[i] = float(accel_var_mps2_2)
        self._imu_cov = (g, a)

    def write_imu(self, s: ImuSample) -> None:
        msg = {
            "header": S.header(s.t_ns, self.frames.body),
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            "orientation_covariance": [-1.0] + [0.0] * 8,  # ROS: -1 = orientation not provided
            "angular_velocity": S.vec3(s.gyro_radps),
            "angular_velocity_covariance": self._imu_cov[0],
            "linear_acceleration": S.vec3(s.accel_mps2),
            "linear_acceleration_covariance": self._imu_cov[1],
        }
        self._write(self.topics.imu, S.IMU, msg, s.t_ns)

    def write_image_jpeg(self, t_ns: int, jpeg: bytes) -> None:
        msg = {"header": S.header(t_ns, self.frames.camera), "format": "jpeg", "data": jpeg}
        self._write(self.topics.image_compressed, S.COMPRESSED_IMAGE, msg, t_ns)

    def write_image(self, frame: CameraFrame, jpeg_quality: int = 80) -> None:
        """Encodes ``frame.image_gray`` (or a BGR image) as JPEG on the compressed topic."""
        ok, buf = cv2.imencode(".jpg", frame.image_gray, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise ValueError(f"JPEG encoding failed for the frame at t_ns={frame.t_ns}")
        self.write_image_jpeg(frame.t_ns, buf.tobytes())

    def write_image_raw(self, t_ns: int, image: np.ndarray) -> None:
        """Uncompressed sensor_msgs/Image: mono8 for HxW, bgr8 for HxWx3."""
        img = np.ascontiguousarray(image, dtype=np.uint8)
        enc, ch = ("mono8", 1) if img.ndim == 2 else ("bgr8", 3)
        msg = {
            "header": S.header(t_ns, self.frames.camera),
            "height": img.shape[0],
            "width": img.shape[1],
            "encoding": enc,
            "is_bigendian": 0,
            "step": img.shape[1] * ch,
            "data": img.tobytes(),
        }
        self._write(self.topics.image_raw, S.IMAGE, msg, t_ns)

    def write_camera_info(self, t_ns: int, intr: CameraIntrinsics) -> None:
        K = intr.K
        P = np.hstack([K, np.zeros((3, 1))])
        msg = {
            "header": S.header(t_ns, self.frames.camera),
            "height": int(intr.height_px),
            "width": int(intr.width_px),
            "distortion_model": intr.distortion_model,
            "d": [float(x) for x in intr.distortion],
            "k": [float(x) for x in K.ravel()],
            "r": [float(x) for x in np.eye(3).ravel()],
            "p": [float(x) for x in P.ravel()],
            "binning_x": 0,
            "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
        }
        self._write(self.topics.camera_info, S.CAMERA_INFO, msg, t_ns)

    def write_tf_static(self, t_ns: int, T_body_camera: np.ndarray | None, p_body_gnss_m: np.ndarray) -> None:
        """``base_link -> camera`` (when there is a camera) and ``base_link -> gnss`` (lever arm)."""
        transforms = []
        if T_body_camera is not None:
            transforms.append(
                {
                    "header": S.header(t_ns, self.frames.body),
                    "child_frame_id": self.frames.camera,
                    "transform": S.transform_dict(np.asarray(T_body_camera)),
                }
            )
        T_gnss = np.eye(4)
        T_gnss[:3, 3] = p_body_gnss_m
        transforms.append(
            {
                "header": S.header(t_ns, self.frames.body),
                "child_frame_id": self.frames.gnss,
                "transform": S.transform_dict(T_gnss),
            }
        )
        self._write(self.topics.tf_static, S.TF_MESSAGE, {"transforms": transforms}, t_ns)

    def write_gnss(self, fix: GnssFix) -> None:
        msg = {
            "header": S.header(fix.t_ns, self.frames.gnss),
            "status": {"status": int(fix.status), "service": 1},
            "latitude": float(fix.lat_deg),
            "longitude": float(fix.lon_deg),
            "altitude": float(fix.alt_m),
            "position_covariance": [float(x) for x in np.asarray(fix.cov_enu_m2, dtype=float).ravel()],
            "position_covariance_type": int(fix.covariance_type),
        }
        self._write(self.topics.gnss, S.NAV_SAT_FIX, msg, fix.t_ns)

    def _odometry(
        self,
        topic: str,
        t_ns: int,
        frame_id: str,
        T: np.ndarray,
        cov: np.ndarray | None,
        v_parent: np.ndarray | None,
        w_body: np.ndarray | None,
        extra_child: str,
    ) -> None:
        R = T[:3, :3]
        v_body = R.T @ v_parent if v_parent is not None else np.zeros(3)  # ROS twist is in child frame
        msg = {
            "header": S.header(t_ns, frame_id),
            "child_frame_id": extra_child,
            "pose": {
                "pose": S.pose_dict(T),
                "covariance": [float(x) for x in (np.zeros(36) if cov is None else np.asarray(cov).ravel())],
            },
            "twist": {
                "twist": {"linear": S.vec3(v_body), "angular": S.vec3(w_body if w_body is not None else np.zeros(3))},
                "covariance": [0.0] * 36,
            },
        }
        self._write(topic, S.ODOMETRY, msg, t_ns)

    def write_odom(self, o: OdometrySample, frame_id: str | None = None) -> None:
        """Local odometry; the segment id is carried in ``header.frame_id`` as ``odom_<id>``, or
        ``frame_id`` is written for every pose (a source that does not name its restarts).

        A failure flag is signalled by a child frame ``<body>_failed`` (a source that has no such
        flag just writes ``base_link``).
        """
        child = self.frames.body + ("_failed" if o.failed else "")
        frame = frame_id if frame_id is not None else f"odom_{int(o.segment_id)}"
        self._odometry(self.topics.odom, o.t_ns, frame, o.T_odom_body, o.cov_pose, o.v_odom_mps, None, child)

    def write_ground_truth(self, gt: GroundTruthPose) -> None:
        self._odometry(
            self.topics.ground_truth,
            gt.t_ns,
            self.frames.enu,
            gt.T_enu_body,
            None,
            gt.v_enu_mps,
            gt.omega_body_radps,
            self.frames.body,
        )

    def close(self) -> None:
        if self.closed:
            return
        self._w.finish()
        if self._file is not None:
            self._file.close()
        self.closed = True

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
