"""GNSS factor with an unknown time offset and lever arm (online calibration, issue 6).

Model. A fix stamped ``t_fix`` measures the antenna at the true time ``t_fix - t_d``. With a
body state x_k = (R_k, p_k) at ``t_k = t_fix`` and the body-frame velocity ``v_b`` and angular
rate ``w_b`` from the local odometry, to first order in ``t_d``::

    p_antenna(t_k - t_d) = p_k + R_k (L - t_d (v_b + w_b x L))

which is the standard first-order offset model (VINS-Mono's camera-IMU offset, MINS' GNSS
offset), written in the body frame so that it needs no global velocity. The residual is
``h(x_k, t_d, L) - z`` in ENU metres.

Variables: ``Pose3`` (gtsam retraction: p <- p + R dp, R <- R Exp(dtheta)), the offset as a
1-vector (seconds) and the lever arm as a 3-vector (metres, body frame). Jacobians are
analytic; ``tests/test_global_calib_factor.py`` checks them numerically.
"""
from __future__ import annotations

from functools import partial

import gtsam
import numpy as np


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def antenna_position_enu(
    T_enu_body: gtsam.Pose3, t_offset_s: float, p_body_gnss_m: np.ndarray, v_body_mps: np.ndarray, omega_body_radps: np.ndarray
) -> np.ndarray:
    """Predicted antenna position (ENU, m) at the fix's true time (first-order in the offset)."""
    L = np.asarray(p_body_gnss_m, dtype=float)
    u = L - t_offset_s * (np.asarray(v_body_mps, dtype=float) + np.cross(omega_body_radps, L))
    return np.asarray(T_enu_body.translation()) + T_enu_body.rotation().matrix() @ u


def _error(
    z_enu_m: np.ndarray,
    v_body_mps: np.ndarray,
    omega_body_radps: np.ndarray,
    fixed_offset_s: float | None,
    fixed_lever_m: np.ndarray | None,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list[np.ndarray] | None,
) -> np.ndarray:
    keys = this.keys()
    pose = values.atPose3(keys[0])
    i = 1
    if fixed_offset_s is None:
        t_d = float(values.atVector(keys[i])[0])
        i += 1
    else:
        t_d = fixed_offset_s
    L = np.asarray(values.atVector(keys[i]), dtype=float) if fixed_lever_m is None else fixed_lever_m
    R = pose.rotation().matrix()
    rate = v_body_mps + np.cross(omega_body_radps, L)
    u = L - t_d * rate
    err = np.asarray(pose.translation()) + R @ u - z_enu_m
    if H is not None:
        H[0] = np.hstack([-R @ _skew(u), R])
        j = 1
        if fixed_offset_s is None:
            H[j] = (-R @ rate).reshape(3, 1)
            j += 1
        if fixed_lever_m is None:
            H[j] = R @ (np.eye(3) - t_d * _skew(omega_body_radps))
    return err


def gnss_calib_factor(
    pose_key: int,
    z_enu_m: np.ndarray,
    noise: gtsam.noiseModel.Base,
    v_body_mps: np.ndarray,
    omega_body_radps: np.ndarray,
    offset_key: int | None = None,
    lever_key: int | None = None,
    fixed_offset_s: float = 0.0,
    fixed_lever_m: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """A GNSS position factor on ``pose_key`` with an estimated offset and/or lever arm.

    Pass ``offset_key`` (a 1-vector variable, seconds) to estimate the time offset, otherwise
    ``fixed_offset_s`` is used; pass ``lever_key`` (3-vector, body frame, m) to estimate the lever
    arm, otherwise ``fixed_lever_m``.
    """
    keys = [pose_key]
    if offset_key is not None:
        keys.append(offset_key)
    if lever_key is not None:
        keys.append(lever_key)
    elif fixed_lever_m is None:
        raise ValueError("give lever_key or fixed_lever_m")
    fn = partial(
        _error,
        np.asarray(z_enu_m, dtype=float),
        np.asarray(v_body_mps, dtype=float),
        np.asarray(omega_body_radps, dtype=float),
        None if offset_key is not None else float(fixed_offset_s),
        None if lever_key is not None else np.asarray(fixed_lever_m, dtype=float),
    )
    return gtsam.CustomFactor(noise, keys, fn)
