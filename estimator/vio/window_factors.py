"""The factors of the sliding window (paper Eqs. 17-18) and :class:`FactorBuilder`, which makes
them with the window's camera, noise models and priors."""

from __future__ import annotations

import gtsam
import numpy as np

from gvio.estimator.config import VioConfig
from gvio.estimator.types import NS_PER_S, Calibration
from gvio.estimator.vio.frontend import TrackedFrame
from gvio.estimator.vio.preintegration import PreintegratedImu, bias_random_walks
from gvio.estimator.vio.records import KeyframeState, LandmarkPrior, Stage1Force

__all__ = ["B", "L", "V", "X", "FactorBuilder", "nonholonomic_factor", "static_specific_force_factor"]

X = gtsam.symbol_shorthand.X
V = gtsam.symbol_shorthand.V
B = gtsam.symbol_shorthand.B
L = gtsam.symbol_shorthand.L


def nonholonomic_factor(pose_key: int, vel_key: int, sigma_mps: float) -> gtsam.CustomFactor:
    """Land-vehicle motion constraint: the body velocity has no lateral (y) or vertical (z) part.

    Residual ``[R^T v]_{y,z}`` with ``R`` the body attitude in {W} and ``v`` the velocity in
    {W}; Jacobians with gtsam's Pose3 retraction ``R Exp(dtheta)``, ``t + R dt``:
    d(R^T v)/dtheta = [R^T v]x, d/dt = 0, d/dv = R^T.
    """
    # Huber: the constraint holds at the rear axle; an IMU ahead of it slides sideways in turns.
    noise = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(1.345), gtsam.noiseModel.Isotropic.Sigma(2, sigma_mps)
    )

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        pose = values.atPose3(this.keys()[0])
        v = values.atVector(this.keys()[1])
        R = pose.rotation().matrix()
        u = R.T @ v
        if H is not None:
            Jp = np.zeros((2, 6))
            Jp[:, :3] = gtsam.SO3.Hat(u)[1:]
            H[0] = Jp
            H[1] = R.T[1:]
        return u[1:]

    return gtsam.CustomFactor(noise, [pose_key, vel_key], error)


def static_specific_force_factor(
    pose_key: int, bias_key: int, R_ref_body: np.ndarray, f_ref_mps2: np.ndarray, gravity_mps2: float, sigma_mps2: float
) -> gtsam.CustomFactor:
    """Stage 1's measurement, kept whole: the specific force at the standstill.

    At rest the accelerometer reads ``R_s^T g_up + b_a``; stage 1 measured it (``f_ref``, in
    the standstill body frame) but cannot split it into tilt and horizontal bias. With
    ``R_ref_body`` the gyro rotation from the standstill body to this keyframe's body, the
    residual is ``R_ref_body R^T (G e_z) + b_a - f_ref``: the sum is held to stage 1's noise,
    tilt and horizontal bias each only by weak priors, so that the first turns separate them
    (a horizontal bias frozen into the tilt leaks gravity after every turn). Jacobians with
    gtsam's retractions: d/dtheta = R_ref_body [R^T g]x, d/db_a = I (bias tangent: accel, gyro).
    """
    noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma_mps2)
    R_rb = np.asarray(R_ref_body, float)
    f_ref = np.asarray(f_ref_mps2, float)
    g_up = np.array([0.0, 0.0, float(gravity_mps2)])

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        R = values.atPose3(this.keys()[0]).rotation().matrix()
        b = values.atConstantBias(this.keys()[1])
        u = R.T @ g_up
        if H is not None:
            Jp = np.zeros((3, 6))
            Jp[:, :3] = R_rb @ gtsam.SO3.Hat(u)
            Jb = np.zeros((3, 6))
            Jb[:, :3] = np.eye(3)
            H[0] = Jp
            H[1] = Jb
        return R_rb @ u + np.asarray(b.accelerometer(), float) - f_ref

    return gtsam.CustomFactor(noise, [pose_key, bias_key], error)


class FactorBuilder:
    """Projection factors, landmark priors, the priors of a first or restarted window and the
    motion factors between keyframes, with the segment's camera and noise models."""

    def __init__(self, calibration: Calibration, config: VioConfig, landmark_prior: LandmarkPrior) -> None:
        cam = calibration.camera
        if cam is None:
            raise ValueError("calibration has no camera intrinsics")
        self.config = config
        self.landmark_prior = landmark_prior
        self.K = gtsam.Cal3_S2(cam.fx_px, cam.fy_px, 0.0, cam.cx_px, cam.cy_px)
        self.T_body_camera = np.asarray(calibration.T_body_camera, dtype=float)
        self.body_P_cam = gtsam.Pose3(self.T_body_camera)
        self.gravity_mps2 = float(calibration.gravity_mps2)
        self.accel_rw, self.gyro_rw = bias_random_walks(calibration.imu_noise, config)
        base = gtsam.noiseModel.Isotropic.Sigma(2, config.window.pixel_sigma_px)
        self.pixel_noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(config.window.huber_k), base
        )

    def pixels(self, frame: TrackedFrame) -> np.ndarray:
        """The frame's undistorted features in pixels of the calibrated pinhole."""
        xy = np.asarray(frame.xy_norm, dtype=float)
        return np.stack([self.K.fx() * xy[:, 0] + self.K.px(), self.K.fy() * xy[:, 1] + self.K.py()], axis=1)

    def projection(self, uv: np.ndarray, k: int, track: int) -> gtsam.GenericProjectionFactorCal3_S2:
        """Observation ``uv`` (px) of landmark ``track`` from keyframe ``k`` (Huber kernel)."""
        return gtsam.GenericProjectionFactorCal3_S2(
            np.asarray(uv, float), self.pixel_noise, X(k), L(track), self.K, False, False, self.body_P_cam
        )

    def landmark(
        self, track: int, p_w: np.ndarray, depth_m: float, prior: LandmarkPrior | None = None
    ) -> gtsam.PriorFactorPoint3:
        """Weak prior on a new landmark at ``p_w`` in {W}: isotropic sigma max(floor, fraction x
        depth), ``prior`` = (floor m, fraction), default the segment's ``landmark_prior``."""
        floor_m, fraction = prior or self.landmark_prior
        sigma = max(floor_m, fraction * depth_m)
        return gtsam.PriorFactorPoint3(L(track), p_w, gtsam.noiseModel.Isotropic.Sigma(3, sigma))

    def add_initial_priors(
        self,
        graph: gtsam.NonlinearFactorGraph,
        pose0: gtsam.Pose3,
        R_w_body0: np.ndarray,
        v_w_mps0: np.ndarray,
        bias: gtsam.imuBias.ConstantBias,
        accel_bias_prior_sigma_mps2: float | None,
        gyro_bias_prior_sigma_radps: float | None,
        stage1_force: Stage1Force | None,
    ) -> None:
        """Priors on the first keyframe of the first window: pose, bias (or stage 1's specific
        force with weak tilt and bias priors), velocity (see ``SlidingWindow.initialize``)."""
        cfg = self.config
        sg = (
            cfg.initialisation.prior_gyro_bias_sigma_radps
            if gyro_bias_prior_sigma_radps is None
            else gyro_bias_prior_sigma_radps
        )
        if stage1_force is None:
            graph.add(
                gtsam.PriorFactorPose3(
                    X(0),
                    pose0,
                    gtsam.noiseModel.Diagonal.Sigmas(
                        np.array(
                            [cfg.initialisation.prior_rot_sigma_rad] * 3 + [cfg.initialisation.prior_pos_sigma_m] * 3
                        )
                    ),
                )
            )
            sa = (
                cfg.initialisation.prior_accel_bias_sigma_mps2
                if accel_bias_prior_sigma_mps2 is None
                else accel_bias_prior_sigma_mps2
            )
            graph.add(
                gtsam.PriorFactorConstantBias(
                    B(0), bias, gtsam.noiseModel.Diagonal.Sigmas(np.array([sa] * 3 + [sg] * 3))
                )
            )
        else:
            R_ref_body, f_ref, sigma_f = stage1_force.R_ref_body, stage1_force.f_ref_mps2, stage1_force.sigma_mps2
            up = np.asarray(R_w_body0, float).T @ np.array([0.0, 0.0, 1.0])  # up in the first body
            P_up = np.outer(up, up)
            sh = cfg.initialisation.static_accel_bias_prior_mps2
            s_yaw = cfg.initialisation.prior_rot_sigma_rad
            s_tilt = max(s_yaw, sh / self.gravity_mps2)
            cov = np.zeros((6, 6))
            cov[:3, :3] = s_yaw**2 * P_up + s_tilt**2 * (np.eye(3) - P_up)
            cov[3:, 3:] = cfg.initialisation.prior_pos_sigma_m**2 * np.eye(3)
            graph.add(gtsam.PriorFactorPose3(X(0), pose0, gtsam.noiseModel.Gaussian.Covariance(cov)))
            graph.add(
                gtsam.PriorFactorConstantBias(
                    B(0), bias, gtsam.noiseModel.Diagonal.Sigmas(np.array([sh] * 3 + [sg] * 3))
                )
            )
            graph.add(static_specific_force_factor(X(0), B(0), R_ref_body, f_ref, self.gravity_mps2, sigma_f))
        graph.add(
            gtsam.PriorFactorVector(
                V(0),
                np.asarray(v_w_mps0, float),
                gtsam.noiseModel.Isotropic.Sigma(3, cfg.initialisation.prior_vel_sigma_mps),
            )
        )

    def add_restart_priors(
        self,
        graph: gtsam.NonlinearFactorGraph,
        pose: gtsam.Pose3,
        state: KeyframeState,
        t_ns: int,
        cov_tangent: np.ndarray | None,
        bias_marginal: tuple[int, np.ndarray] | None,
    ) -> None:
        """Priors on the one keyframe of a restarted window (see ``SlidingWindow.restart``)."""
        cfg = self.config
        sig = np.array([cfg.window.restart_rot_sigma_rad] * 3 + [cfg.window.restart_pos_sigma_m] * 3)
        if cov_tangent is not None and np.all(np.isfinite(cov_tangent)):
            sig = np.maximum(sig, np.sqrt(np.clip(np.diag(cov_tangent), 0.0, None)))
        graph.add(gtsam.PriorFactorPose3(X(0), pose, gtsam.noiseModel.Diagonal.Sigmas(sig)))
        graph.add(
            gtsam.PriorFactorVector(
                V(0),
                np.asarray(state.v_w_mps, float),
                gtsam.noiseModel.Isotropic.Sigma(3, cfg.window.restart_vel_sigma_mps),
            )
        )
        bias_sig = np.array(
            [cfg.initialisation.prior_accel_bias_sigma_mps2] * 3 + [cfg.initialisation.prior_gyro_bias_sigma_radps] * 3
        )
        if bias_marginal is not None and np.all(np.isfinite(bias_marginal[1])):
            dt_s = max(int(t_ns) - int(bias_marginal[0]), 0) / NS_PER_S
            rw = np.array([self.accel_rw] * 3 + [self.gyro_rw] * 3)
            grown = np.sqrt(np.clip(np.diag(bias_marginal[1]), 0.0, None) + rw**2 * dt_s)
            bias_sig = np.minimum(bias_sig, np.maximum(grown, 1e-6))
        graph.add(gtsam.PriorFactorConstantBias(B(0), state.bias, gtsam.noiseModel.Diagonal.Sigmas(bias_sig)))

    def add_motion(
        self,
        graph: gtsam.NonlinearFactorGraph,
        k: int,
        preint: PreintegratedImu,
        stationary: bool,
        prev_stationary: bool,
    ) -> bool:
        """Keyframe k-1 -> k: the IMU factor, the non-holonomic constraint and, when ``stationary``,
        the zero-velocity update (and no motion when keyframe k-1 stood too). Returns whether
        keyframe k got the zero-velocity update."""
        cfg = self.config
        graph.add(preint.factor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k)))
        if cfg.window.nonholonomic_sigma_mps > 0:
            graph.add(nonholonomic_factor(X(k), V(k), cfg.window.nonholonomic_sigma_mps))
        if stationary and cfg.window.zupt_velocity_sigma_mps > 0:
            graph.add(
                gtsam.PriorFactorVector(
                    V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, cfg.window.zupt_velocity_sigma_mps)
                )
            )
            if prev_stationary:
                graph.add(
                    gtsam.BetweenFactorPose3(
                        X(k - 1),
                        X(k),
                        gtsam.Pose3(),
                        gtsam.noiseModel.Diagonal.Sigmas(
                            np.array(
                                [cfg.window.zupt_rotation_sigma_rad] * 3 + [cfg.window.zupt_translation_sigma_m] * 3
                            )
                        ),
                    )
                )
        return bool(stationary and cfg.window.zupt_velocity_sigma_mps > 0)
