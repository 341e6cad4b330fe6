"""Tracking between initialisations: IMU propagation between keyframes, the keyframe solve
(with a warm smoother restart after a solver exception) and the last published state."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import gtsam
import numpy as np

from gvio.estimator.config import VioConfig
from gvio.estimator.types import Calibration
from gvio.estimator.vio.frontend import TrackedFrame
from gvio.estimator.vio.preintegration import PreintegratedImu
from gvio.estimator.vio.window import KeyframeState, SlidingWindow

log = logging.getLogger(__name__)

__all__ = ["KeyframeSolve", "KeyframeTracker", "LastEstimate", "tangent_to_ros_covariance"]


def tangent_to_ros_covariance(cov_tangent: np.ndarray, R_odom_body: np.ndarray) -> np.ndarray:
    """gtsam Pose3 tangent covariance (rot, trans; body) -> ROS order (trans, rot; odom frame)."""
    J = np.zeros((6, 6))
    J[:3, 3:] = R_odom_body  # world translation from body translation
    J[3:, :3] = R_odom_body  # world rotation from body rotation
    cov = J @ cov_tangent @ J.T
    return 0.5 * (cov + cov.T)


def _first_sentence(text: str, limit: int = 160) -> str:
    """The first sentence of an exception text (gtsam's go on with general advice)."""
    flat = " ".join(text.split())
    end = flat.find(". ")
    return flat[: end + 1] if 0 <= end < limit else flat[:limit]


@dataclass
class LastEstimate:
    """The last published state: reused between keyframes, while initialising and at a failure."""

    T_odom_body: np.ndarray = field(default_factory=lambda: np.eye(4))
    v_odom_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    cov_pose: np.ndarray | None = None  # ROS order, odometry frame
    cov_tangent: np.ndarray | None = None  # the last marginal (gtsam tangent: rot, trans; body)
    keyframe: TrackedFrame | None = None  # the frame of the newest keyframe
    good_bias: gtsam.imuBias.ConstantBias | None = None  # seed of the next initialisation

    def set(self, st: KeyframeState, cov_tangent: np.ndarray | None) -> None:
        """A solved keyframe ``st`` and, when refreshed, its pose marginal."""
        self.T_odom_body = st.T_w_body
        self.v_odom_mps = st.v_w_mps
        if cov_tangent is not None:
            self.cov_tangent = cov_tangent
        if self.cov_tangent is not None:
            # Body-frame marginal of the last refresh, expressed at the current attitude.
            self.cov_pose = tangent_to_ros_covariance(self.cov_tangent, st.T_w_body[:3, :3])
        self.good_bias = st.bias


@dataclass(frozen=True)
class KeyframeSolve:
    """A keyframe added to the window (possibly a restarted one) and what the checks need."""

    window: SlidingWindow  # the window now in use (a new one after a restart)
    state: KeyframeState
    pred: gtsam.NavState  # the IMU prediction of the keyframe
    prev_shift_m: float  # how far the solve moved the previous keyframe (0 after a restart)
    restarted: bool
    n_tracked_landmarks: int
    cov_tangent: np.ndarray | None  # the pose marginal, every window.covariance_every_n_keyframes


class KeyframeTracker:
    """Propagation between keyframes and the keyframe solve (see module docstring)."""

    def __init__(self, calibration: Calibration, config: VioConfig) -> None:
        self.calibration = calibration
        self.config = config
        self.last = LastEstimate()

    def propagate(self, latest: KeyframeState, pre: PreintegratedImu) -> tuple[np.ndarray, np.ndarray]:
        """The newest keyframe's state carried to the frame by the IMU: (T_odom_body, v_odom_mps),
        kept as the last published state."""
        nav = pre.predict(latest.nav_state, latest.bias)
        T = np.asarray(nav.pose().matrix(), float)
        self.last.T_odom_body, self.last.v_odom_mps = T, np.asarray(nav.velocity(), float)
        return T, self.last.v_odom_mps

    def solve(
        self, win: SlidingWindow, tracked: TrackedFrame, pre: PreintegratedImu, stationary: bool
    ) -> KeyframeSolve | str:
        """Add ``tracked`` as a keyframe and solve; after a solver exception rebuild the window,
        warm, from the prediction and the landmarks it had (same segment). Returns the message
        when that fails too."""
        cfg = self.config
        latest = win.latest
        pred = pre.predict(latest.nav_state, latest.bias)
        prev_pos_before = latest.T_w_body[:3, 3].copy()
        prev_index = latest.index
        restarted = False
        try:
            st = win.add_keyframe(tracked, pre, stationary=stationary)
        except RuntimeError as exc:
            # The smoother is inconsistent after an exception: rebuild it.
            msg = f"solver error: {type(exc).__name__}: {_first_sentence(str(exc))}"
            log.warning("%s; restarting the smoother", msg)
            try:
                win = self._restart_window(tracked, latest, pred, win)
            except RuntimeError:
                return msg
            st = win.latest
            restarted = True
        n_lm = win.n_tracked_landmarks(tracked)
        cov = win.marginal_covariance() if st.index % cfg.window.covariance_every_n_keyframes == 0 else None
        prev_shift = (
            np.linalg.norm(win.states[prev_index].T_w_body[:3, 3] - prev_pos_before)
            if prev_index in win.states and not restarted
            else 0.0
        )
        return KeyframeSolve(win, st, pred, float(prev_shift), restarted, n_lm, cov)

    def _restart_window(
        self, tracked: TrackedFrame, latest: KeyframeState, pred: gtsam.NavState, old: SlidingWindow
    ) -> SlidingWindow:
        state = KeyframeState(
            index=0,
            t_ns=int(tracked.t_ns),
            T_w_body=np.asarray(pred.pose().matrix(), float),
            v_w_mps=np.asarray(pred.velocity(), float),
            bias_accel_mps2=latest.bias_accel_mps2,
            bias_gyro_radps=latest.bias_gyro_radps,
        )
        win = SlidingWindow(
            self.calibration,
            self.config,
            old.landmark_prior,
            old.max_keyframe_landmarks,
            old.extra_iterations,
            old.keyframe_min_interval_s,
        )
        win.restart(tracked, state, dict(old.landmark_points), self.last.cov_tangent, old.last_bias_marginal)
        return win
