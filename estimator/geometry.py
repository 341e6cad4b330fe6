"""Geometry shared by the estimator and the app: rotations, SE(3) on 4x4 numpy matrices (gtsam
for the Lie-group maps), quaternions, covariance orderings and ENU frames.

One module for all of it: nothing else in the project writes its own rotation, quaternion or ENU
re-expression helper.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pymap3d


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform."""
    Rt = T[:3, :3].T
    out = np.empty((4, 4))
    out[:3, :3] = Rt
    out[:3, 3] = -(Rt @ T[:3, 3])
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def skew(v) -> np.ndarray:
    """``[v]x``: the cross-product matrix of a 3-vector."""
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], dtype=float)


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (np.cross costs ~30 us of argument handling per call; the products of
    Python floats are those of float64 scalars, without their per-operation overhead)."""
    ax, ay, az = np.asarray(a, dtype=float).tolist()
    bx, by, bz = np.asarray(b, dtype=float).tolist()
    return np.array([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx])


def pose3(T: np.ndarray) -> gtsam.Pose3:
    """numpy 4x4 -> gtsam.Pose3 (rotation re-orthonormalised by gtsam)."""
    return gtsam.Pose3(gtsam.Rot3(np.asarray(T[:3, :3], dtype=float)), np.asarray(T[:3, 3], dtype=float))


def relative_T(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """``T_a^-1 T_b``: pose of b in the frame of a."""
    return inv_T(T_a) @ T_b


def twist_T(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """The twist ``Log(T_a^-1 T_b)`` (Pose3 tangent: rot, trans) that carries a to b."""
    return gtsam.Pose3.Logmap(pose3(relative_T(T_a, T_b)))


def interpolate_T(T_a: np.ndarray, T_b: np.ndarray, s: float, xi_a_b: np.ndarray | None = None) -> np.ndarray:
    """Constant-twist interpolation (s in [0, 1]) or extrapolation (s > 1) from a towards b.

    ``xi_a_b``: ``twist_T(T_a, T_b)`` when the caller has it (the same pair asked again)."""
    xi = twist_T(T_a, T_b) if xi_a_b is None else xi_a_b
    return T_a @ gtsam.Pose3.Expmap(s * xi).matrix()


def rotation_angle_rad(R: np.ndarray) -> float:
    """Angle of a rotation matrix (0..pi)."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(math.acos(max(-1.0, min(1.0, c))))


def rotation_angle_between_rad(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of ``R_a^T R_b`` (0..pi), from its trace ``sum(R_a * R_b)`` without the product."""
    c = 0.5 * (float(np.vdot(R_a, R_b)) - 1.0)
    return float(math.acos(max(-1.0, min(1.0, c))))


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees (0..180)."""
    return math.degrees(rotation_angle_rad(R))


def yaw_of(R: np.ndarray) -> float:
    """Heading of the body x axis in the x-y plane of the parent frame (rad, from +x towards +y)."""
    return float(math.atan2(R[1, 0], R[0, 0]))


def rot_z(yaw_rad: float) -> np.ndarray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def roll_pitch_yaw_T(roll: float, pitch: float, yaw: float, p: np.ndarray) -> np.ndarray:
    """Transform from ZYX Euler angles (rad) and a translation."""
    T = np.eye(4)
    T[:3, :3] = gtsam.Rot3.Ypr(yaw, pitch, roll).matrix()
    T[:3, 3] = p
    return T


def level_with_yaw(R: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Rotation that keeps roll and pitch of R but has the given heading."""
    rpy = gtsam.Rot3(R).rpy()
    return gtsam.Rot3.Ypr(yaw_rad, float(rpy[1]), float(rpy[0])).matrix()


def antenna_jacobian(R_enu_body: np.ndarray, lever_body_m: np.ndarray) -> np.ndarray:
    """3x6 Jacobian of the antenna ENU position w.r.t. a Pose3 tangent (rot, trans; body frame).

    With ``X' = X Exp([w, v])``: ``p_ant' = t + R v + R Exp(w) l``, so
    ``d p_ant = R v - R [l]x w``.
    """
    lx, ly, lz = lever_body_m
    skew = np.array([[0.0, -lz, ly], [lz, 0.0, -lx], [-ly, lx, 0.0]])
    J = np.zeros((3, 6))
    J[:, :3] = -R_enu_body @ skew
    J[:, 3:] = R_enu_body
    return J


def ros_to_tangent_cov(cov_ros: np.ndarray) -> np.ndarray:
    """6x6 covariance in ROS order (trans, rot) -> gtsam Pose3 order (rot, trans)."""
    return np.asarray(cov_ros, dtype=float)[_PERM][:, _PERM]


_PERM = np.array([3, 4, 5, 0, 1, 2])


def is_pd(P: np.ndarray) -> bool:
    """Finite and positive definite (diagonal matrices without a factorisation)."""
    if not np.isfinite(P).all():
        return False
    d = np.diag(P)
    if not np.count_nonzero(P - np.diag(d)):
        return bool(d.min() > 1e-12)
    if d.min() <= 0.0:  # a positive definite matrix has a positive diagonal (no factorisation needed)
        return False
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return True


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
    """Unit (or any non-zero) quaternion (x, y, z, w) -> rotation matrix; ValueError for a zero one."""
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


def enu_rotation(from_origin, to_origin) -> np.ndarray:
    """``R_to_from``: the rotation between the ENU tangent frames at two WGS84 origins
    (lat, lon, alt), through ECEF."""
    cols = []
    for axis in np.eye(3):
        x, y, z = pymap3d.enu2uvw(axis[0], axis[1], axis[2], from_origin[0], from_origin[1])
        cols.append(pymap3d.uvw2enu(x, y, z, to_origin[0], to_origin[1]))
    return np.array(cols, dtype=float).T


def reexpress_enu_points(p_from_m, from_origin, to_origin) -> np.ndarray:
    """(N, 3) positions in the ENU frame at ``from_origin`` -> the ENU frame at ``to_origin``,
    through geodetic coordinates (pymap3d)."""
    P = np.asarray(p_from_m, dtype=float).reshape(-1, 3)
    lat, lon, alt = pymap3d.enu2geodetic(P[:, 0], P[:, 1], P[:, 2], *from_origin)
    e, n, u = pymap3d.geodetic2enu(lat, lon, alt, *to_origin)
    return np.column_stack([e, n, u])


def reexpress_enu(poses, from_origin, to_origin) -> list[tuple[int, np.ndarray]]:
    """``(t_ns, T_enuA_body)`` in the ENU frame at ``from_origin`` (lat, lon, alt) -> the ENU
    frame at ``to_origin``: positions through geodetic coordinates, rotations through ECEF."""
    if not poses:
        return []
    if tuple(from_origin) == tuple(to_origin):
        return list(poses)
    p_to = reexpress_enu_points([T[:3, 3] for _, T in poses], from_origin, to_origin)
    R_to_from = enu_rotation(from_origin, to_origin)
    out = []
    for i, (t_ns, T) in enumerate(poses):
        T2 = np.eye(4)
        T2[:3, :3] = R_to_from @ T[:3, :3]
        T2[:3, 3] = p_to[i]
        out.append((t_ns, T2))
    return out
