"""First estimate of the odometry frame {W} in the ENU frame {G}.

Roll and pitch of {W} come from gravity (static accelerometer mean rotated into {W}) when the
IMU is available, otherwise {W} is taken as gravity-aligned (true of VIO and wheel odometry).
Yaw and translation come from a robust (Huber IRLS) weighted 4-DOF fit of the antenna track in
{W} to the GNSS fixes in {G}, once the vehicle has moved far enough for yaw to be observable.
The graph refines the result afterwards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gvio.estimator.geometry import rot_z


def tilt_from_gravity(f_body_mean: np.ndarray, R_odom_body: np.ndarray) -> np.ndarray:
    """Rotation ``R_level_odom`` that makes {W} gravity-aligned.

    ``f_body_mean`` is the mean specific force at rest (points up, ~ +g z on a level body).
    """
    u = R_odom_body @ (f_body_mean / np.linalg.norm(f_body_mean))
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(u, z)
    s = float(np.linalg.norm(axis))
    c = float(np.clip(u @ z, -1.0, 1.0))
    if s < 1e-9:
        return np.eye(3)
    k = axis / s
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    ang = math.atan2(s, c)
    return np.eye(3) + math.sin(ang) * K + (1.0 - math.cos(ang)) * (K @ K)


@dataclass(frozen=True, slots=True)
class AlignmentFit:
    """``T_enu_odom`` and the fit quality."""

    T_enu_odom: np.ndarray
    inliers: np.ndarray  # bool per pair
    rms_normalized: float  # RMS of sigma-normalised residuals of the inliers
    yaw_sigma_rad: float  # rough 1-sigma of the yaw from the track geometry


def fit_alignment(
    p_odom_antenna: np.ndarray,
    p_enu_antenna: np.ndarray,
    sigma_m: np.ndarray,
    R_level_odom: np.ndarray | None = None,
    huber: float = 1.345,
    inlier_gate: float = 3.5,
    iterations: int = 8,
) -> AlignmentFit:
    """Robust weighted fit ``p_enu = Rz(yaw) R_level_odom p_odom + t``.

    ``sigma_m`` is a per-pair isotropic standard deviation (sigma_RMS of the fix).
    """
    R_lv = np.eye(3) if R_level_odom is None else R_level_odom
    a = np.asarray(p_odom_antenna, dtype=float) @ R_lv.T
    b = np.asarray(p_enu_antenna, dtype=float)
    sig = np.maximum(np.asarray(sigma_m, dtype=float), 1e-3)
    w_base = 1.0 / sig**2
    w = w_base.copy()
    R = np.eye(3)
    t = np.zeros(3)
    for _ in range(iterations):
        wn = w / w.sum()
        ca = wn @ a
        cb = wn @ b
        A = a - ca
        B = b - cb
        num = float(np.sum(wn * (B[:, 1] * A[:, 0] - B[:, 0] * A[:, 1])))
        den = float(np.sum(wn * (B[:, 0] * A[:, 0] + B[:, 1] * A[:, 1])))
        yaw = math.atan2(num, den)
        R = rot_z(yaw)
        t = cb - R @ ca
        res = np.linalg.norm(b - (a @ R.T + t), axis=1) / sig
        hw = np.where(res <= huber, 1.0, huber / np.maximum(res, 1e-12))
        w = w_base * hw
    inl = res <= inlier_gate
    rms = float(np.sqrt(np.mean(res[inl] ** 2))) if inl.any() else float("inf")
    A = a[inl] - a[inl].mean(axis=0) if inl.sum() > 1 else np.zeros((1, 3))
    spread = float(np.sqrt(np.mean(np.sum(A[:, :2] ** 2, axis=1)))) if len(A) else 0.0
    n = max(int(inl.sum()), 1)
    yaw_sigma = float(np.median(sig) / max(spread, 1e-3) / math.sqrt(n))
    T = np.eye(4)
    T[:3, :3] = R @ R_lv
    T[:3, 3] = t
    return AlignmentFit(T, inl, rms, yaw_sigma)
