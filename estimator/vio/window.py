"""Sliding-window visual-inertial estimator (paper section 3.3, Eqs. 17-18).

A gtsam fixed-lag smoother over the last ``window.keyframes`` keyframes:

* state per keyframe k (Eq. 17): pose ``X(k)`` (body in {W}), velocity ``V(k)`` and IMU bias
  ``B(k)``; consecutive keyframes are tied by a ``CombinedImuFactor`` (preintegrated IMU plus
  the bias random walk, Eq. 18's inertial term);
* landmarks are explicit ``Point3`` keys ``L(track id)`` with a weak prior on insertion and a
  ``GenericProjectionFactorCal3_S2`` per observation (``body_P_sensor = T_body_camera``,
  measurement = undistorted pixel) under a Huber kernel (Eq. 18's robust visual term). The
  paper (after VINS-Mono) parameterises features by inverse depth; explicit points are the
  parameterisation the field notes found stable in gtsam's ISAM2 (smart factors were not);
* smoother timestamps are keyframe *indices*, so the lag is exactly the window length; a
  landmark's timestamp is the last keyframe that saw it. What leaves the window is
  marginalised by the smoother (ISAM2 ``marginalizeLeaves``), which keeps its information as
  a prior on the remaining states (Eq. 18's prior term ``r_P, H_P``).

The first window comes from the initialisation: :meth:`SlidingWindow.initialize` solves the
whole initial graph (IMU factors + every SfM landmark) by batch Levenberg-Marquardt (a
visual-inertial bundle adjustment that refines the scale found by the linear alignment), then
hands it to the smoother. Exceptions from gtsam propagate to the caller, which must discard
this object (after an exception inside ``update()`` the smoother is inconsistent).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import gtsam
import numpy as np

from gvio.estimator.config import VioConfig
from gvio.estimator.types import NS_PER_S, Calibration
from gvio.estimator.vio.frontend import TrackedFrame
from gvio.estimator.vio.preintegration import PreintegratedImu, bias_random_walks

log = logging.getLogger(__name__)

__all__ = ["KeyframeState", "LandmarkPrior", "SlidingWindow", "Stage1Force", "WindowInit"]

X = gtsam.symbol_shorthand.X
V = gtsam.symbol_shorthand.V
B = gtsam.symbol_shorthand.B
L = gtsam.symbol_shorthand.L


class LandmarkPrior(NamedTuple):
    """Prior on a new landmark: isotropic sigma max(``sigma_floor_m``, ``depth_fraction`` x depth)."""

    sigma_floor_m: float
    depth_fraction: float


@dataclass(frozen=True)
class Stage1Force:
    """Stage 1's specific force for the first window (:func:`static_specific_force_factor`)."""

    R_ref_body: np.ndarray  # gyro rotation from the standstill body to the first keyframe's body
    f_ref_mps2: np.ndarray  # the specific force measured at the standstill (standstill body)
    sigma_mps2: float


@dataclass(frozen=True)
class WindowInit:
    """What :meth:`SlidingWindow.initialize` reports."""

    graph_ms: float
    ba_ms: float
    smoother_ms: float
    scale_correction: float  # path length after the visual-inertial BA / that of the alignment
    n_landmarks: int
    n_observations: int


@dataclass(frozen=True)
class KeyframeState:
    """Estimated state of one keyframe in {W} (the VIO odometry frame)."""

    index: int
    t_ns: int
    T_w_body: np.ndarray
    v_w_mps: np.ndarray
    bias_accel_mps2: np.ndarray
    bias_gyro_radps: np.ndarray

    @property
    def nav_state(self) -> gtsam.NavState:
        return gtsam.NavState(gtsam.Rot3(self.T_w_body[:3, :3]), self.T_w_body[:3, 3], self.v_w_mps)

    @property
    def bias(self) -> gtsam.imuBias.ConstantBias:
        return gtsam.imuBias.ConstantBias(self.bias_accel_mps2, self.bias_gyro_radps)


def _pose_matrix(p: gtsam.Pose3) -> np.ndarray:
    return np.asarray(p.matrix(), dtype=float)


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


class SlidingWindow:
    """Fixed-lag visual-inertial smoother (see module docstring)."""

    def __init__(
        self,
        calibration: Calibration,
        config: VioConfig,
        landmark_prior: LandmarkPrior | None = None,
        max_keyframe_landmarks: int | None = None,
    ) -> None:
        """``landmark_prior`` = (sigma floor m, fraction of the depth) of the prior on a new
        landmark, default ``(landmark_prior_sigma_m, landmark_prior_depth_fraction)``; new
        landmarks are added while a keyframe sees fewer than ``window.max_keyframe_landmarks``
        (default: the config's)."""
        if calibration.camera is None:
            raise ValueError("calibration has no camera intrinsics")
        self.config = config
        self.landmark_prior = landmark_prior or LandmarkPrior(
            config.window.landmark_prior_sigma_m,
            config.window.landmark_prior_depth_fraction,
        )
        self.max_keyframe_landmarks = int(max_keyframe_landmarks or config.window.max_keyframe_landmarks)
        cam = calibration.camera
        self.K = gtsam.Cal3_S2(cam.fx_px, cam.fy_px, 0.0, cam.cx_px, cam.cy_px)
        self._K_mat = np.array([[cam.fx_px, 0, cam.cx_px], [0, cam.fy_px, cam.cy_px], [0, 0, 1.0]])
        self.T_body_camera = np.asarray(calibration.T_body_camera, dtype=float)
        self.body_P_cam = gtsam.Pose3(self.T_body_camera)
        self.focal_px = float(0.5 * (cam.fx_px + cam.fy_px))
        self.gravity_mps2 = float(calibration.gravity_mps2)
        self.accel_rw, self.gyro_rw = bias_random_walks(calibration.imu_noise, config)
        self._fxy = (float(cam.fx_px), float(cam.fy_px), float(cam.cx_px), float(cam.cy_px))
        self._cam_cache: dict[int, tuple[KeyframeState, np.ndarray, np.ndarray]] = {}
        base = gtsam.noiseModel.Isotropic.Sigma(2, config.window.pixel_sigma_px)
        self.pixel_noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(config.window.huber_k), base
        )
        isam = gtsam.ISAM2Params()
        isam.setRelinearizeThreshold(config.window.smoother_relinearize_threshold)
        isam.relinearizeSkip = 1
        isam.findUnusedFactorSlots = True  # reuse the slots of marginalised factors
        if config.window.smoother_factorization.upper() == "QR":
            isam.setFactorization("QR")
        self.lag = float(config.window.keyframes) - 0.5
        self.smoother: gtsam.FixedLagSmoother
        if config.window.smoother_type == "batch":
            lm = gtsam.LevenbergMarquardtParams()
            lm.setMaxIterations(config.window.batch_smoother_iterations)
            self.smoother = gtsam.BatchFixedLagSmoother(self.lag, lm)
        else:
            self.smoother = gtsam.IncrementalFixedLagSmoother(self.lag, isam)
        self.index = -1  # newest keyframe index
        self.kf_t_ns: dict[int, int] = {}
        self.states: dict[int, KeyframeState] = {}
        self.landmarks: dict[int, int] = {}  # track id -> last keyframe index that saw it
        self.landmark_points: dict[int, np.ndarray] = {}
        # Observations of tracks that are not (yet) landmarks: id -> [(kf index, pixel)]
        self.pending: dict[int, list[tuple[int, np.ndarray]]] = {}
        self.n_updates = 0
        self.last_update_ms = float("nan")
        self.last_marginal_cov: np.ndarray | None = None
        self._prev_stationary = False  # the last keyframe got a zero-velocity update
        # (t_ns, 6x6 marginal of the newest bias: accel, gyro), refreshed with the pose's.
        self.last_bias_marginal: tuple[int, np.ndarray] | None = None
        self.n_landmarks_added = 0
        self.n_obs_last = 0
        self.n_outliers_last = 0
        self.n_rejected = 0
        self.rejected: set[int] = set()  # track ids no longer used (outliers)

    # ----------------------------------------------------------------------------------------
    def _pixels(self, frame: TrackedFrame) -> np.ndarray:
        xy = np.asarray(frame.xy_norm, dtype=float)
        return np.stack([self.K.fx() * xy[:, 0] + self.K.px(), self.K.fy() * xy[:, 1] + self.K.py()], axis=1)

    def _proj_factor(self, uv: np.ndarray, k: int, track: int) -> gtsam.GenericProjectionFactorCal3_S2:
        return gtsam.GenericProjectionFactorCal3_S2(
            np.asarray(uv, float), self.pixel_noise, X(k), L(track), self.K, False, False, self.body_P_cam
        )

    def _landmark_prior(
        self, track: int, p_w: np.ndarray, depth_m: float, prior: LandmarkPrior | None = None
    ) -> gtsam.PriorFactorPoint3:
        """Weak prior on a new landmark at ``p_w`` in {W}: isotropic sigma max(floor, fraction x
        depth), ``prior`` = (floor m, fraction), default the segment's ``landmark_prior``."""
        floor_m, fraction = prior or self.landmark_prior
        sigma = max(floor_m, fraction * depth_m)
        return gtsam.PriorFactorPoint3(L(track), p_w, gtsam.noiseModel.Isotropic.Sigma(3, sigma))

    def _camera_T_c_w(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(T_camera_world 3x4, camera centre in {W}) of keyframe k, cached per state."""
        st = self.states[k]
        hit = self._cam_cache.get(k)
        if hit is not None and hit[0] is st:
            return hit[1], hit[2]
        T_w_c = st.T_w_body @ self.T_body_camera
        R = T_w_c[:3, :3]
        P = np.hstack([R.T, (-R.T @ T_w_c[:3, 3]).reshape(3, 1)])
        self._cam_cache[k] = (st, P, T_w_c[:3, 3].copy())
        return P, T_w_c[:3, 3]

    def _triangulate(self, obs: Sequence[tuple[int, np.ndarray]]) -> tuple[np.ndarray, float] | None:
        """DLT over the observations in the window; None if ill-posed or inconsistent."""
        cfg = self.config
        Ps = []
        xs = []
        centres = []
        fx, fy, px, py = self._fxy
        for k, uv in obs:
            P, c = self._camera_T_c_w(k)
            Ps.append(P)
            xs.append(((uv[0] - px) / fx, (uv[1] - py) / fy))
            centres.append(c)
        A = np.zeros((2 * len(Ps), 4))
        for i, (P, m) in enumerate(zip(Ps, xs)):
            A[2 * i] = m[0] * P[2] - P[0]
            A[2 * i + 1] = m[1] * P[2] - P[1]
        _, _, vt = np.linalg.svd(A)
        h = vt[-1]
        if abs(h[3]) < 1e-12:
            return None
        p = h[:3] / h[3]
        # Parallax angle between the extreme rays.
        r0 = p - centres[0]
        r1 = p - centres[-1]
        cosang = float(r0 @ r1 / (np.linalg.norm(r0) * np.linalg.norm(r1) + 1e-12))
        if cosang > np.cos(np.radians(cfg.window.min_triangulation_angle_deg)):
            return None
        depth = 0.0
        for P, m in zip(Ps, xs):
            pc = P[:, :3] @ p + P[:, 3]
            if pc[2] < cfg.window.min_landmark_depth_m or pc[2] > cfg.window.max_landmark_depth_m:
                return None
            e = (pc[:2] / pc[2] - m) * self.focal_px
            if float(e @ e) > cfg.window.max_triangulation_error_px**2:
                return None
            depth = pc[2]
        return p, float(depth)

    def _read_states(self, result: gtsam.Values, indices: Sequence[int]) -> None:
        for k in indices:
            if not result.exists(X(k)):
                continue
            bias = result.atConstantBias(B(k))
            self.states[k] = KeyframeState(
                index=k,
                t_ns=self.kf_t_ns[k],
                T_w_body=_pose_matrix(result.atPose3(X(k))),
                v_w_mps=np.asarray(result.atVector(V(k)), float),
                bias_accel_mps2=np.asarray(bias.accelerometer(), float),
                bias_gyro_radps=np.asarray(bias.gyroscope(), float),
            )

    def window_indices(self) -> list[int]:
        """Keyframe indices currently in the window (oldest first)."""
        return [k for k in sorted(self.states) if k > self.index - self.config.window.keyframes]

    @property
    def latest(self) -> KeyframeState:
        return self.states[self.index]

    # ----------------------------------------------------------------------------------------
    def initialize(
        self,
        frames: Sequence[TrackedFrame],
        R_w_body: np.ndarray,
        p_w_body_m: np.ndarray,
        v_w_mps: np.ndarray,
        bias: gtsam.imuBias.ConstantBias,
        preints: Sequence[PreintegratedImu],
        landmarks_w: Mapping[int, np.ndarray],
        accel_bias_prior_sigma_mps2: float | None = None,
        gyro_bias_prior_sigma_radps: float | None = None,
        stage1_force: Stage1Force | None = None,
    ) -> WindowInit:
        """First window from the initialisation; returns timings and the refined scale factor.

        ``frames`` are the init keyframes (oldest first) with their states in {W};
        ``preints[k]`` integrates frames[k] -> frames[k+1]; ``landmarks_w`` are the SfM points
        scaled into {W}. ``accel_bias_prior_sigma_mps2`` / ``gyro_bias_prior_sigma_radps`` override
        the configured prior sigmas of the biases (``initialisation.prior_accel_bias_sigma_mps2``,
        ``initialisation.prior_gyro_bias_sigma_radps``). ``stage1_force`` = (R_ref_body, f_ref, sigma)
        adds stage 1's specific force (``static_specific_force_factor``) on the first keyframe
        and then leaves its tilt and the accelerometer bias to weak priors
        (``initialisation.static_accel_bias_prior_mps2``, and that over G for the tilt; the yaw keeps
        ``initialisation.prior_rot_sigma_rad``). The result's
        ``"scale_correction"`` is the ratio of the path length after the visual-inertial
        bundle adjustment to that of the alignment.
        """
        t0 = time.perf_counter()
        cfg = self.config
        n = len(frames)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps: dict[int, float] = {}
        for k in range(n):
            self.kf_t_ns[k] = int(frames[k].t_ns)
            pose = gtsam.Pose3(gtsam.Rot3(R_w_body[k]), p_w_body_m[k])
            values.insert(X(k), pose)
            values.insert(V(k), np.asarray(v_w_mps[k], float))
            values.insert(B(k), bias)
            for key in (X(k), V(k), B(k)):
                stamps[key] = float(k)
        sg = (
            cfg.initialisation.prior_gyro_bias_sigma_radps
            if gyro_bias_prior_sigma_radps is None
            else gyro_bias_prior_sigma_radps
        )
        if stage1_force is None:
            graph.add(
                gtsam.PriorFactorPose3(
                    X(0),
                    values.atPose3(X(0)),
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
            up = np.asarray(R_w_body[0], float).T @ np.array([0.0, 0.0, 1.0])  # up in the first body
            P_up = np.outer(up, up)
            sh = cfg.initialisation.static_accel_bias_prior_mps2
            s_yaw = cfg.initialisation.prior_rot_sigma_rad
            s_tilt = max(s_yaw, sh / self.gravity_mps2)
            cov = np.zeros((6, 6))
            cov[:3, :3] = s_yaw**2 * P_up + s_tilt**2 * (np.eye(3) - P_up)
            cov[3:, 3:] = cfg.initialisation.prior_pos_sigma_m**2 * np.eye(3)
            graph.add(gtsam.PriorFactorPose3(X(0), values.atPose3(X(0)), gtsam.noiseModel.Gaussian.Covariance(cov)))
            graph.add(
                gtsam.PriorFactorConstantBias(
                    B(0), bias, gtsam.noiseModel.Diagonal.Sigmas(np.array([sh] * 3 + [sg] * 3))
                )
            )
            graph.add(static_specific_force_factor(X(0), B(0), R_ref_body, f_ref, self.gravity_mps2, sigma_f))
        graph.add(
            gtsam.PriorFactorVector(
                V(0),
                np.asarray(v_w_mps[0], float),
                gtsam.noiseModel.Isotropic.Sigma(3, cfg.initialisation.prior_vel_sigma_mps),
            )
        )
        for k, p in enumerate(preints):
            graph.add(p.factor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1)))
        pix = [self._pixels(f) for f in frames]
        n_obs = 0
        init_prior = LandmarkPrior(
            cfg.initialisation.landmark_prior_sigma_m, cfg.initialisation.landmark_prior_depth_fraction
        )
        index = [{int(t): j for j, t in enumerate(f.ids)} for f in frames]
        for track, p_w in landmarks_w.items():
            seen = [(k, pix[k][j]) for k, ix in enumerate(index) if (j := ix.get(int(track))) is not None]
            if len(seen) < 2:
                continue
            values.insert(L(track), np.asarray(p_w, float))
            depth = float(np.linalg.norm(np.asarray(p_w) - p_w_body_m[seen[-1][0]]))
            graph.add(self._landmark_prior(track, np.asarray(p_w, float), depth, init_prior))
            for k, uv in seen:
                graph.add(self._proj_factor(uv, k, track))
                n_obs += 1
            stamps[L(track)] = float(seen[-1][0])
            self.landmarks[track] = seen[-1][0]
        # Tracks seen by the init frames that are not SfM points: pending, for triangulation.
        for k, f in enumerate(frames):
            for j, track in enumerate(f.ids):
                t = int(track)
                if t not in self.landmarks:
                    self.pending.setdefault(t, []).append((k, pix[k][j]))
        t1 = time.perf_counter()
        if cfg.initialisation.ba_iterations > 0:
            params = gtsam.LevenbergMarquardtParams()
            params.setMaxIterations(cfg.initialisation.ba_iterations)
            optimized = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        else:
            optimized = values
        t2 = time.perf_counter()
        self.index = n - 1
        self._read_states(optimized, range(n))
        path_before = float(np.sum(np.linalg.norm(np.diff(p_w_body_m, axis=0), axis=1)))
        p_after = np.array([self.states[k].T_w_body[:3, 3] for k in range(n)])
        path_after = float(np.sum(np.linalg.norm(np.diff(p_after, axis=0), axis=1)))
        for track in self.landmarks:
            self.landmark_points[track] = np.asarray(optimized.atPoint3(L(track)), float)
        self.smoother.update(graph, optimized, stamps)  # type: ignore[arg-type]  # the stub rejects dict[int, float]
        if cfg.initialisation.ba_iterations == 0:
            for _ in range(cfg.initialisation.smoother_iterations):
                self.smoother.update()
            optimized = self.smoother.calculateEstimate()
            self._read_states(optimized, range(n))
            p_after = np.array([self.states[k].T_w_body[:3, 3] for k in range(n)])
            path_after = float(np.sum(np.linalg.norm(np.diff(p_after, axis=0), axis=1)))
        t3 = time.perf_counter()
        self.n_updates += 1
        self.last_update_ms = (t3 - t2) * 1e3
        self.n_obs_last = n_obs
        return WindowInit(
            graph_ms=(t1 - t0) * 1e3,
            ba_ms=(t2 - t1) * 1e3,
            smoother_ms=(t3 - t2) * 1e3,
            scale_correction=path_after / path_before if path_before > 0 else float("nan"),
            n_landmarks=len(self.landmarks),
            n_observations=n_obs,
        )

    def restart(
        self,
        frame: TrackedFrame,
        state: KeyframeState,
        landmarks_w: Mapping[int, np.ndarray],
        cov_tangent: np.ndarray | None = None,
        bias_marginal: tuple[int, np.ndarray] | None = None,
    ) -> None:
        """Warm start after a solver exception in another window (same segment, same frame).

        One keyframe at ``state`` (the IMU prediction for ``frame``) with priors on pose
        (``cov_tangent``, the last marginal, floored by ``restart_*_sigma``), velocity and bias
        (``bias_marginal`` = (t_ns, 6x6), the old window's last bias marginal grown by the
        random walks since; without it the initialisation's bias priors),
        and the old window's landmarks that ``frame`` observes, each with a prior of
        ``window.restart_landmark_sigma_m``. New landmarks are triangulated as usual afterwards.
        """
        cfg = self.config
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        self.kf_t_ns[0] = int(frame.t_ns)
        self.states[0] = state
        self.index = 0
        pose = gtsam.Pose3(state.T_w_body)
        sig = np.array([cfg.window.restart_rot_sigma_rad] * 3 + [cfg.window.restart_pos_sigma_m] * 3)
        if cov_tangent is not None and np.all(np.isfinite(cov_tangent)):
            sig = np.maximum(sig, np.sqrt(np.clip(np.diag(cov_tangent), 0.0, None)))
        values.insert(X(0), pose)
        values.insert(V(0), np.asarray(state.v_w_mps, float))
        values.insert(B(0), state.bias)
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
            dt_s = max(int(frame.t_ns) - int(bias_marginal[0]), 0) / NS_PER_S
            rw = np.array([self.accel_rw] * 3 + [self.gyro_rw] * 3)
            grown = np.sqrt(np.clip(np.diag(bias_marginal[1]), 0.0, None) + rw**2 * dt_s)
            bias_sig = np.minimum(bias_sig, np.maximum(grown, 1e-6))
        graph.add(gtsam.PriorFactorConstantBias(B(0), state.bias, gtsam.noiseModel.Diagonal.Sigmas(bias_sig)))
        stamps = {X(0): 0.0, V(0): 0.0, B(0): 0.0}
        pix = self._pixels(frame)
        lm_noise = gtsam.noiseModel.Isotropic.Sigma(3, cfg.window.restart_landmark_sigma_m)
        for j, track in enumerate(frame.ids):
            t = int(track)
            p_w = landmarks_w.get(t)
            if p_w is None:
                self.pending.setdefault(t, []).append((0, pix[j]))
                continue
            values.insert(L(t), np.asarray(p_w, float))
            graph.add(gtsam.PriorFactorPoint3(L(t), np.asarray(p_w, float), lm_noise))
            graph.add(self._proj_factor(pix[j], 0, t))
            stamps[L(t)] = 0.0
            self.landmarks[t] = 0
            self.landmark_points[t] = np.asarray(p_w, float)
        self.smoother.update(graph, values, stamps)  # type: ignore[arg-type]  # the stub rejects dict[int, float]
        self._read_states(self.smoother.calculateEstimate(), [0])

    # ----------------------------------------------------------------------------------------
    def add_keyframe(self, frame: TrackedFrame, preint: PreintegratedImu, stationary: bool = False) -> KeyframeState:
        """Add a keyframe (IMU factor from the previous one, its observations) and solve.

        ``stationary`` (stage 1 sees the vehicle standing): a zero-velocity update, a prior of
        ``window.zupt_velocity_sigma_mps`` on the velocity and, when the previous keyframe stood too,
        no motion between the two (``window.zupt_rotation_sigma_rad``, ``window.zupt_translation_sigma_m``):
        the gyro bias is then measured as in stage 1 instead of drifting through the stop.
        """
        cfg = self.config
        prev = self.latest
        k = self.index + 1
        oldest = k - cfg.window.keyframes + 1  # oldest keyframe still in the window after this
        self.kf_t_ns[k] = int(frame.t_ns)
        pred = preint.predict(prev.nav_state, prev.bias)
        self.states[k] = KeyframeState(
            index=k,
            t_ns=int(frame.t_ns),
            T_w_body=_pose_matrix(pred.pose()),
            v_w_mps=np.asarray(pred.velocity(), float),
            bias_accel_mps2=prev.bias_accel_mps2,
            bias_gyro_radps=prev.bias_gyro_radps,
        )
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        values.insert(X(k), pred.pose())
        values.insert(V(k), np.asarray(pred.velocity(), float))
        values.insert(B(k), prev.bias)
        stamps: dict[int, float] = {X(k): float(k), V(k): float(k), B(k): float(k)}
        graph.add(preint.factor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k)))
        if cfg.window.nonholonomic_sigma_mps > 0:
            graph.add(nonholonomic_factor(X(k), V(k), cfg.window.nonholonomic_sigma_mps))
        if stationary and cfg.window.zupt_velocity_sigma_mps > 0:
            graph.add(
                gtsam.PriorFactorVector(
                    V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, cfg.window.zupt_velocity_sigma_mps)
                )
            )
            if self._prev_stationary:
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
        self._prev_stationary = bool(stationary and cfg.window.zupt_velocity_sigma_mps > 0)
        pix = self._pixels(frame)
        T_c_w_pred = np.linalg.inv(self.states[k].T_w_body @ self.T_body_camera)
        n_obs = 0
        n_new = 0
        n_gated = 0
        # Existing landmarks first, then new ones while this keyframe sees fewer than the cap.
        order = sorted(range(len(frame.ids)), key=lambda j: (int(frame.ids[j]) not in self.landmarks, j))
        n_seen = 0
        for j in order:
            track = frame.ids[j]
            t = int(track)
            if t in self.rejected:
                continue
            uv = pix[j]
            if t in self.landmarks:
                # Gate against the IMU-predicted pose (KLT slips, occlusion boundaries).
                pc = T_c_w_pred[:3, :3] @ self.landmark_points[t] + T_c_w_pred[:3, 3]
                if pc[2] <= cfg.window.min_landmark_depth_m:
                    e2 = np.inf
                else:
                    du = self.K.fx() * pc[0] / pc[2] + self.K.px() - uv[0]
                    dv = self.K.fy() * pc[1] / pc[2] + self.K.py() - uv[1]
                    e2 = du * du + dv * dv
                if e2 > cfg.window.outlier_gate_px**2:
                    self._reject_landmark(t, oldest)
                    n_gated += 1
                    continue
                graph.add(self._proj_factor(uv, k, t))
                self.landmarks[t] = k
                stamps[L(t)] = float(k)
                n_obs += 1
                n_seen += 1
                continue
            obs = [o for o in self.pending.get(t, []) if o[0] >= oldest]
            obs.append((k, uv))
            self.pending[t] = obs
            if len(obs) < cfg.window.min_landmark_observations or n_seen >= self.max_keyframe_landmarks:
                continue
            tri = self._triangulate(obs)
            if tri is None:
                continue
            p_w, depth = tri
            values.insert(L(t), p_w)
            graph.add(self._landmark_prior(t, p_w, depth))
            for kk, uvk in obs:
                graph.add(self._proj_factor(uvk, kk, t))
                n_obs += 1
            stamps[L(t)] = float(k)
            self.landmarks[t] = k
            self.landmark_points[t] = p_w
            del self.pending[t]
            n_new += 1
            n_seen += 1
        t0 = time.perf_counter()
        self.smoother.update(graph, values, stamps)  # type: ignore[arg-type]  # the stub rejects dict[int, float]
        est = self.smoother.calculateEstimate()
        self.index = k
        # Forget what the smoother marginalised.
        for t in [t for t, last in self.landmarks.items() if last < oldest]:
            del self.landmarks[t]
            self.landmark_points.pop(t, None)
        for t in [t for t, o in self.pending.items() if not o or o[-1][0] < oldest]:
            del self.pending[t]
        for kk in [kk for kk in self.states if kk < oldest - 1]:
            del self.states[kk]
            self.kf_t_ns.pop(kk, None)
            self._cam_cache.pop(kk, None)
        self._read_states(est, [kk for kk in self.states if kk >= oldest])
        # Landmarks seen now: refresh their estimate, reject those reprojecting badly.
        n_out = self._check_outliers(frame, pix, est, oldest)
        if cfg.window.smoother_type != "batch":
            for _ in range(cfg.window.smoother_extra_iterations):
                self.smoother.update()
            if cfg.window.smoother_extra_iterations:
                est = self.smoother.calculateEstimate()
                self._read_states(est, [kk for kk in self.states if kk >= oldest])
        self.last_update_ms = (time.perf_counter() - t0) * 1e3
        self.n_updates += 1
        self.n_obs_last = n_obs
        self.n_landmarks_added += n_new
        self.n_outliers_last = n_out + n_gated
        return self.latest

    def _reject_landmark(self, t: int, oldest: int) -> None:
        """Stop using a landmark: no further observations are added; its variable and factors
        stay until the smoother marginalises them. (Removing its factors from ISAM2 was tried:
        mixed with the fixed-lag marginalisation it made Cholesky fail, so it is not done.)"""
        self.rejected.add(t)
        self.landmarks.pop(t, None)
        self.landmark_points.pop(t, None)
        self.n_rejected += 1

    def _check_outliers(self, frame: TrackedFrame, pix: np.ndarray, est: gtsam.Values, oldest: int) -> int:
        cfg = self.config
        T_c_w = np.linalg.inv(self.latest.T_w_body @ self.T_body_camera)
        n_out = 0
        for j, track in enumerate(frame.ids):
            t = int(track)
            if t not in self.landmarks or not est.exists(L(t)):
                continue
            p = np.asarray(est.atPoint3(L(t)), float)
            self.landmark_points[t] = p
            pc = T_c_w[:3, :3] @ p + T_c_w[:3, 3]
            if pc[2] <= cfg.window.min_landmark_depth_m:
                bad = True
            else:
                du = self.K.fx() * pc[0] / pc[2] + self.K.px() - pix[j][0]
                dv = self.K.fy() * pc[1] / pc[2] + self.K.py() - pix[j][1]
                bad = du * du + dv * dv > cfg.window.outlier_reprojection_px**2
            if bad:
                self._reject_landmark(t, oldest)
                n_out += 1
        return n_out

    def n_tracked_landmarks(self, frame: TrackedFrame) -> int:
        """How many of the frame's tracks are landmarks in the window."""
        return int(sum(1 for t in frame.ids if int(t) in self.landmarks))

    def marginal_covariance(self) -> np.ndarray | None:
        """6x6 marginal covariance of the newest pose (gtsam tangent: rot, trans; body).

        ISAM2's first marginal query after an update costs tens of milliseconds (Bayes-tree
        shortcuts); the caller decides how often to ask (``window.covariance_every_n_keyframes``).
        """
        if not hasattr(self.smoother, "marginalCovariance"):
            return None
        try:
            cov = np.asarray(self.smoother.marginalCovariance(X(self.index)), float)
        except RuntimeError as exc:
            log.debug("marginal covariance failed: %s", exc)
            return None
        self.last_marginal_cov = cov
        try:
            self.last_bias_marginal = (
                self.kf_t_ns[self.index],
                np.asarray(self.smoother.marginalCovariance(B(self.index)), float),
            )
        except RuntimeError as exc:
            log.debug("bias marginal failed: %s", exc)
        return cov
