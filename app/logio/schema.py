"""ROS 2 message definitions (from rosbags' Humble type store) and conversions to/from dicts."""

from __future__ import annotations

from functools import cache

import numpy as np

from gvio.estimator.geometry import R_from_quat_xyzw, quat_xyzw_from_R

IMU = "sensor_msgs/msg/Imu"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
NAV_SAT_FIX = "sensor_msgs/msg/NavSatFix"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"

ALL_TYPES = (IMU, COMPRESSED_IMAGE, IMAGE, CAMERA_INFO, NAV_SAT_FIX, TF_MESSAGE, ODOMETRY)


@cache
def typestore():
    """rosbags' ROS 2 Humble type store (built once per process, ~0.5 s)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


@cache
def msgdef(msgtype: str) -> str:
    """Concatenated ROS 2 message definition text for ``msgtype`` (as ros2 bag writes it)."""
    text, _ = typestore().generate_msgdef(msgtype, ros_version=2)
    return text


def stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns // 1_000_000_000), "nanosec": int(t_ns % 1_000_000_000)}


def header(t_ns: int, frame_id: str) -> dict:
    return {"stamp": stamp(t_ns), "frame_id": frame_id}


def stamp_ns(st) -> int:
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def T_from_pose(pose) -> np.ndarray:
    """geometry_msgs/Pose (decoded message) -> 4x4 transform."""
    T = np.eye(4)
    q = pose.orientation
    T[:3, :3] = R_from_quat_xyzw((q.x, q.y, q.z, q.w))
    T[:3, 3] = [pose.position.x, pose.position.y, pose.position.z]
    return T


def T_from_transform(tr) -> np.ndarray:
    """geometry_msgs/Transform (decoded message) -> 4x4 transform."""
    T = np.eye(4)
    q = tr.rotation
    T[:3, :3] = R_from_quat_xyzw((q.x, q.y, q.z, q.w))
    T[:3, 3] = [tr.translation.x, tr.translation.y, tr.translation.z]
    return T


def pose_dict(T: np.ndarray) -> dict:
    q = quat_xyzw_from_R(T[:3, :3])
    return {
        "position": {"x": float(T[0, 3]), "y": float(T[1, 3]), "z": float(T[2, 3])},
        "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
    }


def transform_dict(T: np.ndarray) -> dict:
    q = quat_xyzw_from_R(T[:3, :3])
    return {
        "translation": {"x": float(T[0, 3]), "y": float(T[1, 3]), "z": float(T[2, 3])},
        "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
    }


def vec3(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}
