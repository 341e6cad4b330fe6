"""ROS 2 message definitions (from rosbags' Humble type store) and conversions to/from dicts."""

from __future__ import annotations

from functools import cache

import numpy as np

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


def quat_xyzw_from_R(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (x, y, z, w) with w >= 0 (Shepperd's method)."""
    m = np.asarray(R, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def R_from_quat_xyzw(q) -> np.ndarray:
    x, y, z, w = (float(v) for v in q)
    n = x * x + y * y + z * z + w * w
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError("quaternion has zero or non-finite norm")
    s = 2.0 / n
    return np.array(
        [
            [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
            [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
            [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
        ]
    )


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
