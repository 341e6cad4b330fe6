"""Failure detection of the VIO: IMU gaps, and the checks of every solved keyframe.

A failure ends the segment (``VioEstimator`` re-initialises). Checked before each frame while
tracking: an IMU gap longer than ``failure.max_imu_gap_s`` since the last frame, or no IMU up to
the image time. Checked on each keyframe, against the IMU prediction: bias norms, pose and
vertical jumps, rotation jump, speed, non-finite state, and too few tracked landmarks for
``failure.too_few_keyframes`` keyframes in a row.
"""

from __future__ import annotations

import logging

import gtsam
import numpy as np

from gvio.estimator.config import VioConfig
from gvio.estimator.geometry import rotation_angle_deg
from gvio.estimator.types import NS_PER_S
from gvio.estimator.vio.window import KeyframeState

log = logging.getLogger(__name__)

__all__ = ["FailureChecks", "ImuGapWatch"]


class ImuGapWatch:
    """Gaps between accepted IMU samples longer than ``gap_s`` (counted, the longest kept)."""

    def __init__(self, gap_s: float) -> None:
        self.gap_s = gap_s
        self.n_gaps = 0
        self.pending_s = 0.0  # the longest gap since the last frame took it
        self.last_t_ns: int | None = None  # stamp of the newest accepted sample

    def add(self, t_ns: int) -> None:
        """One accepted IMU sample at ``t_ns``."""
        if self.last_t_ns is not None:
            dt = (t_ns - self.last_t_ns) / NS_PER_S
            if dt > self.gap_s:
                self.n_gaps += 1
                self.pending_s = max(self.pending_s, dt)
                log.warning("IMU gap of %.3f s before t=%d ns", dt, t_ns)
        self.last_t_ns = int(t_ns)

    def take_pending_s(self) -> float:
        """The longest gap since the last call (0 if none); clears it."""
        gap = self.pending_s
        self.pending_s = 0.0
        return gap


class FailureChecks:
    """The failure tests of ``config.failure`` (see module docstring)."""

    def __init__(self, config: VioConfig) -> None:
        self.config = config
        self.too_few = 0  # keyframes in a row with too few tracked landmarks

    def reset(self) -> None:
        self.too_few = 0

    def check_imu(self, t_ns: int, gaps: ImuGapWatch) -> str | None:
        """Before a tracked frame at ``t_ns``: the IMU gap since the last frame, IMU coverage."""
        cfg = self.config
        gap = gaps.take_pending_s()
        if gap > cfg.failure.max_imu_gap_s:
            return f"IMU gap of {gap:.2f} s"
        if gaps.last_t_ns is None or gaps.last_t_ns < t_ns - int(cfg.failure.max_imu_gap_s * NS_PER_S):
            return "no IMU up to the image time"
        return None

    def check_keyframe(
        self, st: KeyframeState, pred: gtsam.NavState, prev_shift_m: float, n_tracked_landmarks: int
    ) -> str | None:
        """A solved keyframe ``st`` against its IMU prediction ``pred``; ``prev_shift_m`` is how
        far the solve moved the previous keyframe. Counts the keyframes with too few landmarks."""
        cfg = self.config
        reason = None
        dp = st.T_w_body[:3, 3] - np.asarray(pred.pose().translation(), float)
        dR = np.asarray(pred.pose().rotation().matrix(), float).T @ st.T_w_body[:3, :3]
        if np.linalg.norm(st.bias_accel_mps2) > cfg.failure.max_accel_bias_mps2:
            reason = f"bias: accel bias norm {np.linalg.norm(st.bias_accel_mps2):.2f} m/s^2"
        elif np.linalg.norm(st.bias_gyro_radps) > cfg.failure.max_gyro_bias_radps:
            reason = f"bias: gyro bias norm {np.linalg.norm(st.bias_gyro_radps):.2f} rad/s"
        elif np.linalg.norm(dp) > cfg.failure.translation_jump_m or prev_shift_m > cfg.failure.translation_jump_m:
            reason = f"pose jump {max(np.linalg.norm(dp), prev_shift_m):.2f} m"
        elif abs(dp[2]) > cfg.failure.vertical_jump_m:
            reason = f"vertical jump {dp[2]:.2f} m"
        elif rotation_angle_deg(dR) > cfg.failure.rotation_jump_deg:
            reason = f"rotation jump {rotation_angle_deg(dR):.1f} deg"
        elif np.linalg.norm(st.v_w_mps) > cfg.failure.max_speed_mps:
            reason = f"speed {np.linalg.norm(st.v_w_mps):.1f} m/s"
        elif not np.all(np.isfinite(st.T_w_body)):
            reason = "non-finite state"
        if n_tracked_landmarks < cfg.failure.min_tracked_landmarks:
            self.too_few += 1
            if reason is None and self.too_few >= cfg.failure.too_few_keyframes:
                reason = f"too few tracked landmarks ({n_tracked_landmarks}) for {self.too_few} keyframes"
        else:
            self.too_few = 0
        return reason
