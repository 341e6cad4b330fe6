"""Small SE(3) helpers on 4x4 numpy matrices (gtsam for the Lie-group maps)."""

from __future__ import annotations

import math

import gtsam
import numpy as np


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform."""
    Rt = T[:3, :3].T
    out = np.empty((4, 4))
    out[:3, :3] = Rt
    out[:3, 3] = -(Rt @ T[:3, 3])
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (np.cross costs ~30 us of argument handling per call)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def pose3(T: np.ndarray) -> gtsam.Pose3:
    """numpy 4x4 -> gtsam.Pose3 (rotation re-orthonormalised by gtsam)."""
    return gtsam.Pose3(gtsam.Rot3(np.asarray(T[:3, :3], dtype=float)), np.asarray(T[:3, 3], dtype=float))


def relative_T(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """``T_a^-1 T_b``: pose of b in the frame of a."""
    return inv_T(T_a) @ T_b


def interpolate_T(T_a: np.ndarray, T_b: np.ndarray, s: float) -> np.ndarray:
    """Constant-twist interpolation (s in [0, 1]) or extrapolation (s > 1) from a towards b."""
    xi = gtsam.Pose3.Logmap(pose3(relative_T(T_a, T_b)))
    return T_a @ gtsam.Pose3.Expmap(s * xi).matrix()


def rotation_angle_rad(R: np.ndarray) -> float:
    """Angle of a rotation matrix (0..pi)."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(math.acos(max(-1.0, min(1.0, c))))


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
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return True
