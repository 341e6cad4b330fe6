"""GNSS factor with an unknown time offset and lever arm (online calibration).

Model. A fix stamped ``t_fix`` measures the antenna at the true time ``t_fix - t_d``. With a
body state x_k = (R_k, p_k) at ``t_k = t_fix`` and the body-frame velocity ``v_b`` and angular
rate ``w_b`` from the local odometry, to first order in ``t_d``::

    p_antenna(t_k - t_d) = p_k + R_k (L - t_d (v_b + w_b x L))

which is the standard first-order offset model (VINS-Mono's camera-IMU offset, MINS' GNSS
offset), written in the body frame so that it needs no global velocity. The residual is
``h(x_k, t_d, L) - z`` in ENU metres.

Two generalisations used by the estimator (both default to the plain model above):

* ``offset_origin_s`` (t_0): the odometry pose was already propagated to ``t_fix - t_0`` with
  the current estimate t_0, so only the residual ``t_d - t_0`` is first order:
  ``u = L - (t_d - t_0)(v_b + w_b x L)``; the model error then vanishes as the estimate converges.
* ``T_node_body`` (R_r, p_r): the factor sits on a keyframe node, not at the fix time; the fix's
  body pose in the node's frame is (R_r, p_r): ``h = p_k + R_k (p_r + R_r u)``.

Variables: ``Pose3`` (gtsam retraction: p <- p + R dp, R <- R Exp(dtheta)), the offset as a
1-vector (seconds) and the lever arm as a 3-vector (metres, body frame). Jacobians are
analytic; ``tests/test_global_calib_factor.py`` checks them numerically.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache, partial

import gtsam
import numpy as np

from gvio.estimator.geometry import cross3


def antenna_position_enu(
    T_enu_body: gtsam.Pose3,
    t_offset_s: float,
    p_body_gnss_m: np.ndarray,
    v_body_mps: np.ndarray,
    omega_body_radps: np.ndarray,
) -> np.ndarray:
    """Predicted antenna position (ENU, m) at the fix's true time (first-order in the offset)."""
    L = np.asarray(p_body_gnss_m, dtype=float)
    u = L - t_offset_s * (np.asarray(v_body_mps, dtype=float) + np.cross(omega_body_radps, L))
    return np.asarray(T_enu_body.translation()) + T_enu_body.rotation().matrix() @ u


_I3 = np.eye(3)


def _error(
    z_enu_m: np.ndarray,
    v_body_mps: np.ndarray,
    W: np.ndarray,
    fixed_offset_s: float | None,
    fixed_lever_m: np.ndarray | None,
    offset_origin_s: float,
    R_node_body: np.ndarray,
    p_node_body: np.ndarray,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list[np.ndarray] | None,
) -> np.ndarray:
    # called on every relinearisation: plain matrix products only (np.cross is slow); W = [w_b]x
    keys = this.keys()
    pose = values.atPose3(keys[0])
    i = 1
    if fixed_offset_s is None:
        t_d = float(values.atVector(keys[i])[0])
        i += 1
    else:
        t_d = fixed_offset_s
    L = values.atVector(keys[i]) if fixed_lever_m is None else fixed_lever_m
    dt = t_d - offset_origin_s
    R = pose.rotation().matrix()
    RR = R @ R_node_body
    rate = v_body_mps + W @ L
    u = p_node_body + R_node_body @ (L - dt * rate)
    err = pose.translation() + R @ u - z_enu_m
    if H is not None:
        H0 = np.empty((3, 6))
        H0[:, :3] = -R @ gtsam.SO3.Hat(u)
        H0[:, 3:] = R
        H[0] = H0
        j = 1
        if fixed_offset_s is None:
            H[j] = (-RR @ rate).reshape(3, 1)
            j += 1
        if fixed_lever_m is None:
            H[j] = RR @ (_I3 - dt * W)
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
    offset_origin_s: float = 0.0,
    T_node_body: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """A GNSS position factor on ``pose_key`` with an estimated offset and/or lever arm.

    Pass ``offset_key`` (a 1-vector variable, seconds) to estimate the time offset, otherwise
    ``fixed_offset_s`` is used; pass ``lever_key`` (3-vector, body frame, m) to estimate the lever
    arm, otherwise ``fixed_lever_m``. ``offset_origin_s`` and ``T_node_body`` (4x4: the body at
    the (propagated) fix time in the frame of the node) are described in the module docstring;
    ``v_body_mps`` / ``omega_body_radps`` are in the body frame at the fix time.
    """
    keys = [pose_key]
    if offset_key is not None:
        keys.append(offset_key)
    if lever_key is not None:
        keys.append(lever_key)
    elif fixed_lever_m is None:
        raise ValueError("give lever_key or fixed_lever_m")
    T_r = np.eye(4) if T_node_body is None else np.asarray(T_node_body, dtype=float)
    fn = partial(
        _error,
        np.asarray(z_enu_m, dtype=float),
        np.asarray(v_body_mps, dtype=float),
        gtsam.SO3.Hat(np.asarray(omega_body_radps, dtype=float)),
        None if offset_key is not None else float(fixed_offset_s),
        None if lever_key is not None else np.asarray(fixed_lever_m, dtype=float),
        float(offset_origin_s),
        np.ascontiguousarray(T_r[:3, :3]),
        np.ascontiguousarray(T_r[:3, 3]),
    )
    return gtsam.CustomFactor(noise, keys, fn)


_I4 = np.eye(4)
_ZERO3 = np.zeros(3)


@lru_cache(maxsize=8)
def _equality_noise(sigma_m: float) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Isotropic.Sigma(3, sigma_m)


def native_gnss_calib_factors(
    pose_key: int,
    e_key: int,
    z_enu_m: np.ndarray,
    noise: gtsam.noiseModel.Base,
    v_body_mps: np.ndarray,
    omega_body_radps: np.ndarray,
    lever0_m: np.ndarray,
    offset_key: int | None = None,
    lever_key: int | None = None,
    offset_origin_s: float = 0.0,
    T_node_body: np.ndarray | None = None,
    equality_sigma_m: float = 1.0e-3,
) -> tuple[list[gtsam.NonlinearFactor], np.ndarray]:
    """The model of ``gnss_calib_factor`` with gtsam's C++ factors only (what the estimator uses).

    h = p_k + R_k e with the *effective lever arm* e = p_r + R_r (L - (t_d - t_0)(v_b + w_b x L))
    is split into ``GPSFactorArmCalib(pose_key, e_key)`` (the measurement with ``noise``) and a
    linear equality between the Point3 ``e_key`` and the calibration keys,
    e = p_r + R_r L - (t_d - t_0) R_r (v_b + w_b x L_0), as a ``LinearContainerFactor`` with
    sigma ``equality_sigma_m`` (far below the fix noise). Linearising the rate at ``lever0_m``
    (L_0, the current estimate) drops (t_d - t_0) w_b x (L - L_0): sub-millimetre once t_0 is the
    current offset estimate. A Python ``CustomFactor`` is re-linearised on most updates of the
    fixed-lag smoother (the cost measured is in docs/global-estimator.md); these are not.
    Returns the two factors and the initial value of ``e_key`` (at t_0, L_0). Without
    ``lever_key`` the lever arm is ``lever0_m``, without ``offset_key`` t_d = t_0.
    """
    T_r = _I4 if T_node_body is None else np.asarray(T_node_body, dtype=float)
    R_r, p_r = T_r[:3, :3], T_r[:3, 3]
    L0 = np.asarray(lever0_m, dtype=float).reshape(3)
    rate = np.asarray(v_body_mps, dtype=float) + cross3(np.asarray(omega_body_radps, dtype=float), L0)
    e0 = p_r + R_r @ L0
    factors: list[gtsam.NonlinearFactor] = [
        gtsam.GPSFactorArmCalib(pose_key, e_key, np.asarray(z_enu_m, dtype=float), noise)
    ]
    lin = gtsam.Values()
    lin.insertPoint3(e_key, e0)
    # A delta = 0: the equality holds exactly at the linearisation point (e0, t_0, L_0); (the
    # stubs' overloads do not match gtsam's constructors of 1-3 (key, block) pairs)
    noise_eq = _equality_noise(equality_sigma_m)
    if offset_key is not None:
        lin.insert(offset_key, np.array([float(offset_origin_s)]))
        b_d = (R_r @ rate).reshape(3, 1)
        if lever_key is not None:
            lin.insert(lever_key, L0.copy())
            jf = gtsam.JacobianFactor(e_key, _I3, offset_key, b_d, lever_key, -R_r, _ZERO3, noise_eq)  # type: ignore[call-overload]
        else:
            jf = gtsam.JacobianFactor(e_key, _I3, offset_key, b_d, _ZERO3, noise_eq)  # type: ignore[call-overload]
    elif lever_key is not None:
        lin.insert(lever_key, L0.copy())
        jf = gtsam.JacobianFactor(e_key, _I3, lever_key, -R_r, _ZERO3, noise_eq)  # type: ignore[call-overload]
    else:
        jf = gtsam.JacobianFactor(e_key, _I3, _ZERO3, noise_eq)  # type: ignore[call-overload]
    factors.append(gtsam.LinearContainerFactor(jf, lin))
    return factors, e0


def _scaled_between_error(
    R_m: gtsam.Rot3,
    d_m: np.ndarray,
    c_m: np.ndarray,
    keys: tuple[int, int, int],
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list[np.ndarray] | None,
) -> np.ndarray:
    # called at every (re)linearisation: the keys come with the partial (``this.keys()`` converts
    # a KeyVector each time)
    Xi, Xj = values.atPose3(keys[0]), values.atPose3(keys[1])
    ds = float(values.atVector(keys[2])[0])
    hx = Xi.between(Xj)
    E = gtsam.Pose3(R_m, (1.0 + ds) * d_m).between(hx)  # Z(ds)^-1 Xi^-1 Xj
    e = gtsam.Pose3.Logmap(E)
    if H is not None:
        J = gtsam.Pose3.LogmapDerivative(E)  # Logmap(E Exp(x)) = e + J x
        H[0] = -J @ hx.inverse().AdjointMap()  # Xi Exp(x): hx -> hx Exp(-Ad(hx^-1) x)
        H[1] = J  # Xj Exp(x): E -> E Exp(x)
        # Z(ds + x) = Z(ds) Exp([0, x c]), c = R_m^T d_m: E -> E Exp(-Ad(E^-1) [0, x c])
        H[2] = -J @ (E.inverse().AdjointMap()[:, 3:] @ c_m).reshape(6, 1)
    return e


def scaled_between_factor(
    key_i: int, key_j: int, scale_key: int, T_i_j: np.ndarray, noise: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """Odometry between-factor whose translation is scaled by ``1 + ds`` (``scale_key``, Vector1).

    Residual ``Logmap(Z(ds)^-1 X_i^-1 X_j)`` with ``Z(ds) = (R_ij, (1 + ds) t_ij)``: the
    ``BetweenFactorPose3`` of the measured relative pose ``T_i_j`` (4x4, odometry) when ds = 0.
    ds is the odometry's scale error (true distance / odometry distance - 1), a variable per epoch
    of each odometry piece (``OnlineCalibration.add_between``), so that the graph estimates it
    jointly with the GNSS time offset (an unmodelled scale looks like
    an offset while the speed changes). Analytic Jacobians (``tests/test_global_calib_factor.py``).
    """
    T = np.asarray(T_i_j, dtype=float)
    R_m = gtsam.Rot3(T[:3, :3])
    d_m = np.ascontiguousarray(T[:3, 3])
    keys = (key_i, key_j, scale_key)
    fn = partial(_scaled_between_error, R_m, d_m, np.ascontiguousarray(T[:3, :3].T @ d_m), keys)
    return gtsam.CustomFactor(noise, list(keys), fn)


@dataclass(frozen=True)
class GnssCalibrationEstimate:
    """The online estimate of the GNSS time offset and lever arm at one time.

    ``time_offset_s`` (fix stamp = true time + t_d) and ``lever_arm_m`` (p_body_gnss, body
    frame) with their marginal standard deviations (NaN until the first marginal is computed;
    for a quantity that is not estimated: its fixed value and std 0). ``corr_offset_lever``: the
    correlation of t_d with each lever-arm axis. ``time_offset_trusted`` /
    ``lever_arm_trusted``: std below the configured thresholds and, for the offset, separable
    from the along-track lever arm. ``note`` says why an estimate is not yet trustworthy.
    ``odom_scale`` (true distance / odometry distance of the newest odometry piece) and its std:
    1 and 0 when the scale is not estimated (``estimating_odom_scale``).
    """

    t_ns: int
    time_offset_s: float
    time_offset_sigma_s: float
    lever_arm_m: np.ndarray
    lever_arm_sigma_m: np.ndarray
    corr_offset_lever: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    estimating_time_offset: bool = True
    estimating_lever_arm: bool = True
    time_offset_trusted: bool = False
    lever_arm_trusted: bool = False
    separable: bool = False
    note: str = ""
    odom_scale: float = 1.0  # true distance / odometry distance of the newest odometry piece
    odom_scale_sigma: float = 0.0
    estimating_odom_scale: bool = False

    def as_dict(self) -> dict:
        """JSON-friendly form (metrics.json, the viewer)."""

        def f(x):
            x = float(x)
            return x if np.isfinite(x) else None

        return {
            "t_s": self.t_ns * 1e-9,
            "estimating_time_offset": self.estimating_time_offset,
            "estimating_lever_arm": self.estimating_lever_arm,
            "time_offset_s": f(self.time_offset_s),
            "time_offset_sigma_s": f(self.time_offset_sigma_s),
            "lever_arm_m": [f(v) for v in self.lever_arm_m],
            "lever_arm_sigma_m": [f(v) for v in self.lever_arm_sigma_m],
            "corr_offset_lever": [f(v) for v in self.corr_offset_lever],
            "time_offset_trusted": self.time_offset_trusted,
            "lever_arm_trusted": self.lever_arm_trusted,
            "separable": self.separable,
            "note": self.note,
            "estimating_odom_scale": self.estimating_odom_scale,
            "odom_scale": f(self.odom_scale),
            "odom_scale_sigma": f(self.odom_scale_sigma),
        }
