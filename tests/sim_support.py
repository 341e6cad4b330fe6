"""Helpers for the simulator tests: read a log with mcap_ros2 into arrays, integrate an IMU."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

NS = 1_000_000_000


def stamp_ns(h) -> int:
    return int(h.stamp.sec) * NS + int(h.stamp.nanosec)


def quat_to_R(q) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass
class Log:
    meta: dict
    topics: dict[str, int] = field(default_factory=dict)
    imu_t: np.ndarray = None
    gyro: np.ndarray = None
    accel: np.ndarray = None
    imu_cov: tuple = None
    gt_t: np.ndarray = None
    gt_p: np.ndarray = None
    gt_R: np.ndarray = None
    gt_v_body: np.ndarray = None
    gt_w_body: np.ndarray = None
    gnss_t: np.ndarray = None
    gnss_lla: np.ndarray = None
    gnss_cov: np.ndarray = None
    gnss_status: np.ndarray = None
    gnss_covtype: np.ndarray = None
    odom_t: np.ndarray = None
    odom_p: np.ndarray = None
    odom_R: np.ndarray = None
    odom_frame: list = None
    odom_child: list = None
    odom_cov: np.ndarray = None
    image_t: np.ndarray = None
    images: list = None
    camera_info: object = None
    tf: dict = None

    def fault_list(self) -> list[dict]:
        return json.loads(self.meta["faults"])

    def jmeta(self, key: str):
        return json.loads(self.meta[key])


def read_log(path: str | Path, decode_images: bool = False, topics: list[str] | None = None) -> Log:
    """Every message of a gvio log, decoded with mcap_ros2 (independent of app.logio.reader)."""
    import cv2

    cols: dict[str, list] = {}
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}["gvio"]
        L = Log(meta=meta)
        for _schema, ch, _msg, m in r.iter_decoded_messages(topics=topics):
            L.topics[ch.topic] = L.topics.get(ch.topic, 0) + 1
            c = cols.setdefault(ch.topic, [])
            if ch.topic == "/imu":
                c.append(
                    (
                        stamp_ns(m.header),
                        [m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z],
                        [m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z],
                    )
                )
                L.imu_cov = (list(m.angular_velocity_covariance), list(m.linear_acceleration_covariance))
            elif ch.topic in ("/ground_truth/odom", "/odom"):
                po = m.pose.pose
                c.append(
                    (
                        stamp_ns(m.header),
                        [po.position.x, po.position.y, po.position.z],
                        quat_to_R(po.orientation),
                        [m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z],
                        [m.twist.twist.angular.x, m.twist.twist.angular.y, m.twist.twist.angular.z],
                        m.header.frame_id,
                        m.child_frame_id,
                        np.array(m.pose.covariance).reshape(6, 6),
                    )
                )
            elif ch.topic == "/gnss/fix":
                c.append(
                    (
                        stamp_ns(m.header),
                        [m.latitude, m.longitude, m.altitude],
                        np.array(m.position_covariance).reshape(3, 3),
                        m.status.status,
                        m.position_covariance_type,
                    )
                )
            elif ch.topic == "/camera/image/compressed":
                img = (
                    cv2.imdecode(np.frombuffer(bytes(m.data), np.uint8), cv2.IMREAD_UNCHANGED)
                    if decode_images
                    else None
                )
                c.append((stamp_ns(m.header), img))
            elif ch.topic == "/camera/camera_info":
                L.camera_info = m
            elif ch.topic == "/tf_static":
                L.tf = {(t.header.frame_id, t.child_frame_id): t.transform for t in m.transforms}
    if "/imu" in cols:
        t, g, a = zip(*cols["/imu"])
        L.imu_t, L.gyro, L.accel = np.array(t), np.array(g), np.array(a)
    if "/ground_truth/odom" in cols:
        t, p, R, v, w, *_ = zip(*cols["/ground_truth/odom"])
        L.gt_t, L.gt_p, L.gt_R, L.gt_v_body, L.gt_w_body = (
            np.array(t),
            np.array(p),
            np.array(R),
            np.array(v),
            np.array(w),
        )
    if "/odom" in cols:
        t, p, R, _v, _w, fr, chd, cov = zip(*cols["/odom"])
        L.odom_t, L.odom_p, L.odom_R = np.array(t), np.array(p), np.array(R)
        L.odom_frame, L.odom_child, L.odom_cov = list(fr), list(chd), np.array(cov)
    if "/gnss/fix" in cols:
        t, lla, cov, st, ct = zip(*cols["/gnss/fix"])
        L.gnss_t, L.gnss_lla, L.gnss_cov = np.array(t), np.array(lla), np.array(cov)
        L.gnss_status, L.gnss_covtype = np.array(st), np.array(ct)
    if "/camera/image/compressed" in cols:
        t, imgs = zip(*cols["/camera/image/compressed"])
        L.image_t, L.images = np.array(t), list(imgs)
    return L


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def _q2R(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _R2q(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def integrate_imu_rk4(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, p0, v0, R0, gravity: float):
    """RK4 strapdown integration with step 2*dt: samples k, k+1, k+2 are the RK4 start, midpoint
    and end values. Returns positions at samples 0, 2, 4, ... and those sample indices."""
    g = np.array([0.0, 0.0, -gravity])
    q = _R2q(np.asarray(R0))
    p = np.asarray(p0, float).copy()
    v = np.asarray(v0, float).copy()

    def deriv(q, v, w, f):
        dq = 0.5 * _qmul(q, np.concatenate([[0.0], w]))
        a = _q2R(q) @ f + g
        return dq, a, v

    out = [p.copy()]
    idx = [0]
    for k in range(0, len(t_ns) - 2, 2):
        h = (t_ns[k + 2] - t_ns[k]) / NS
        w0, w1, w2 = gyro[k], gyro[k + 1], gyro[k + 2]
        f0, f1, f2 = accel[k], accel[k + 1], accel[k + 2]
        dq1, dv1, dp1 = deriv(q, v, w0, f0)
        dq2, dv2, dp2 = deriv(q + 0.5 * h * dq1, v + 0.5 * h * dv1, w1, f1)
        dq3, dv3, dp3 = deriv(q + 0.5 * h * dq2, v + 0.5 * h * dv2, w1, f1)
        dq4, dv4, dp4 = deriv(q + h * dq3, v + h * dv3, w2, f2)
        q = q + h / 6 * (dq1 + 2 * dq2 + 2 * dq3 + dq4)
        q /= np.linalg.norm(q)
        v = v + h / 6 * (dv1 + 2 * dv2 + 2 * dv3 + dv4)
        p = p + h / 6 * (dp1 + 2 * dp2 + 2 * dp3 + dp4)
        out.append(p.copy())
        idx.append(k + 2)
    return np.array(out), np.array(idx)
