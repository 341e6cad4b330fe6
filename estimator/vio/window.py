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

:class:`SlidingWindow` orchestrates three parts: the factors (:mod:`.window_factors`,
:class:`~estimator.vio.window_factors.FactorBuilder`), the landmark bookkeeping
(:mod:`.landmarks`, :class:`~estimator.vio.landmarks.LandmarkMap`) and the smoother with its
state and marginal readout (:mod:`.smoother`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import gtsam
import numpy as np

from gvio.estimator.config import VioConfig
from gvio.estimator.types import Calibration
from gvio.estimator.vio.frontend import TrackedFrame
from gvio.estimator.vio.landmarks import LandmarkMap
from gvio.estimator.vio.preintegration import PreintegratedImu
from gvio.estimator.vio.records import KeyframeState, LandmarkPrior, Stage1Force, WindowInit
from gvio.estimator.vio.smoother import make_smoother, read_marginals, read_states
from gvio.estimator.vio.window_factors import (
    B,
    FactorBuilder,
    L,
    V,
    X,
    nonholonomic_factor,
    static_specific_force_factor,
)

__all__ = [
    "KeyframeState",
    "LandmarkPrior",
    "SlidingWindow",
    "Stage1Force",
    "WindowInit",
    "nonholonomic_factor",
    "static_specific_force_factor",
]


class SlidingWindow:
    """Fixed-lag visual-inertial smoother (see module docstring)."""

    def __init__(
        self,
        calibration: Calibration,
        config: VioConfig,
        landmark_prior: LandmarkPrior | None = None,
        max_keyframe_landmarks: int | None = None,
        extra_iterations: int | None = None,
        keyframe_min_interval_s: float | None = None,
    ) -> None:
        """``landmark_prior`` = (sigma floor m, fraction of the depth) of the prior on a new
        landmark, default ``(landmark_prior_sigma_m, landmark_prior_depth_fraction)``; new
        landmarks are added while a keyframe sees fewer than ``window.max_keyframe_landmarks``
        (default: the config's); ``extra_iterations`` ISAM2 iterations follow each keyframe's
        update (default ``window.smoother_extra_iterations``); keyframes come at most every
        ``keyframe_min_interval_s`` (default ``window.keyframe_min_interval_s``; the caller decides)."""
        cam = calibration.camera
        if cam is None:
            raise ValueError("calibration has no camera intrinsics")
        self.config = config
        self.landmark_prior = landmark_prior or LandmarkPrior(
            config.window.landmark_prior_sigma_m,
            config.window.landmark_prior_depth_fraction,
        )
        self.max_keyframe_landmarks = int(max_keyframe_landmarks or config.window.max_keyframe_landmarks)
        self.extra_iterations = int(
            config.window.smoother_extra_iterations if extra_iterations is None else extra_iterations
        )
        self.keyframe_min_interval_s = float(
            config.window.keyframe_min_interval_s if keyframe_min_interval_s is None else keyframe_min_interval_s
        )
        self.factors = FactorBuilder(calibration, config, self.landmark_prior)
        self.T_body_camera = self.factors.T_body_camera
        fxy = (float(cam.fx_px), float(cam.fy_px), float(cam.cx_px), float(cam.cy_px))
        self.lms = LandmarkMap(config, self.factors, fxy, float(0.5 * (cam.fx_px + cam.fy_px)))
        self.lag, self.smoother = make_smoother(config)
        self.index = -1  # newest keyframe index
        self.kf_t_ns: dict[int, int] = {}
        self.states: dict[int, KeyframeState] = {}
        self.n_updates = 0
        self.last_update_ms = float("nan")
        self.last_marginal_cov: np.ndarray | None = None
        self._prev_stationary = False  # the last keyframe got a zero-velocity update
        # (t_ns, 6x6 marginal of the newest bias: accel, gyro), refreshed with the pose's.
        self.last_bias_marginal: tuple[int, np.ndarray] | None = None
        self.n_landmarks_added = 0
        self.n_obs_last = 0
        self.n_outliers_last = 0

    @property
    def landmark_points(self) -> dict[int, np.ndarray]:
        """Track id -> landmark point in {W}."""
        return self.lms.points

    @property
    def latest(self) -> KeyframeState:
        return self.states[self.index]

    def window_indices(self) -> list[int]:
        """Keyframe indices currently in the window (oldest first)."""
        return [k for k in sorted(self.states) if k > self.index - self.config.window.keyframes]

    def n_tracked_landmarks(self, frame: TrackedFrame) -> int:
        """How many of the frame's tracks are landmarks in the window."""
        return self.lms.n_tracked(frame)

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
        ``initialisation.prior_gyro_bias_sigma_radps``). ``stage1_force``
        adds stage 1's specific force (``static_specific_force_factor``) on the first keyframe
        and then leaves its tilt and the accelerometer bias to weak priors
        (``initialisation.static_accel_bias_prior_mps2``, and that over G for the tilt; the yaw keeps
        ``initialisation.prior_rot_sigma_rad``). The result's
        ``scale_correction`` is the ratio of the path length after the visual-inertial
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
        self.factors.add_initial_priors(
            graph,
            values.atPose3(X(0)),
            R_w_body[0],
            v_w_mps[0],
            bias,
            accel_bias_prior_sigma_mps2,
            gyro_bias_prior_sigma_radps,
            stage1_force,
        )
        for k, p in enumerate(preints):
            graph.add(p.factor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1)))
        n_obs = self.lms.add_initial(graph, values, stamps, frames, p_w_body_m, landmarks_w)
        t1 = time.perf_counter()
        if cfg.initialisation.ba_iterations > 0:
            params = gtsam.LevenbergMarquardtParams()
            params.setMaxIterations(cfg.initialisation.ba_iterations)
            optimized = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        else:
            optimized = values
        t2 = time.perf_counter()
        self.index = n - 1
        read_states(optimized, range(n), self.kf_t_ns, self.states)
        path_before = float(np.sum(np.linalg.norm(np.diff(p_w_body_m, axis=0), axis=1)))
        p_after = np.array([self.states[k].T_w_body[:3, 3] for k in range(n)])
        path_after = float(np.sum(np.linalg.norm(np.diff(p_after, axis=0), axis=1)))
        for track in self.lms.landmarks:
            self.lms.points[track] = np.asarray(optimized.atPoint3(L(track)), float)
        self.smoother.update(graph, optimized, stamps)  # type: ignore[arg-type]  # the stub rejects dict[int, float]
        if cfg.initialisation.ba_iterations == 0:
            for _ in range(cfg.initialisation.smoother_iterations):
                self.smoother.update()
            optimized = self.smoother.calculateEstimate()
            read_states(optimized, range(n), self.kf_t_ns, self.states)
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
            n_landmarks=len(self.lms.landmarks),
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
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        self.kf_t_ns[0] = int(frame.t_ns)
        self.states[0] = state
        self.index = 0
        pose = gtsam.Pose3(state.T_w_body)
        values.insert(X(0), pose)
        values.insert(V(0), np.asarray(state.v_w_mps, float))
        values.insert(B(0), state.bias)
        self.factors.add_restart_priors(graph, pose, state, int(frame.t_ns), cov_tangent, bias_marginal)
        stamps = {X(0): 0.0, V(0): 0.0, B(0): 0.0}
        self.lms.add_restart(graph, values, stamps, frame, landmarks_w)
        self.smoother.update(graph, values, stamps)  # type: ignore[arg-type]  # the stub rejects dict[int, float]
        read_states(self.smoother.calculateEstimate(), [0], self.kf_t_ns, self.states)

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
            T_w_body=np.asarray(pred.pose().matrix(), dtype=float),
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
        self._prev_stationary = self.factors.add_motion(graph, k, preint, stationary, self._prev_stationary)
        pix = self.factors.pixels(frame)
        n_obs, n_new, n_gated = self.lms.add_keyframe(
            graph, values, stamps, frame, pix, k, oldest, self.states, self.max_keyframe_landmarks
        )
        t0 = time.perf_counter()
        self.smoother.update(graph, values, stamps)  # type: ignore[arg-type]  # the stub rejects dict[int, float]
        est = self.smoother.calculateEstimate()
        self.index = k
        # Forget what the smoother marginalised.
        self.lms.forget_before(oldest)
        for kk in [kk for kk in self.states if kk < oldest - 1]:
            del self.states[kk]
            self.kf_t_ns.pop(kk, None)
            self.lms.forget_keyframe(kk)
        read_states(est, [kk for kk in self.states if kk >= oldest], self.kf_t_ns, self.states)
        # Landmarks seen now: refresh their estimate, reject those reprojecting badly.
        n_out = self.lms.check_outliers(frame, pix, est, self.latest)
        if cfg.window.smoother_type != "batch":
            for _ in range(self.extra_iterations):
                self.smoother.update()
            if self.extra_iterations:
                est = self.smoother.calculateEstimate()
                read_states(est, [kk for kk in self.states if kk >= oldest], self.kf_t_ns, self.states)
        self.last_update_ms = (time.perf_counter() - t0) * 1e3
        self.n_updates += 1
        self.n_obs_last = n_obs
        self.n_landmarks_added += n_new
        self.n_outliers_last = n_out + n_gated
        return self.latest

    def marginal_covariance(self) -> np.ndarray | None:
        """6x6 marginal covariance of the newest pose (gtsam tangent: rot, trans; body).

        ISAM2's first marginal query after an update costs tens of milliseconds (Bayes-tree
        shortcuts); the caller decides how often to ask (``window.covariance_every_n_keyframes``).
        """
        cov, bias_marginal = read_marginals(self.smoother, self.index, self.kf_t_ns[self.index])
        if cov is None:
            return None
        self.last_marginal_cov = cov
        if bias_marginal is not None:
            self.last_bias_marginal = bias_marginal
        return cov
