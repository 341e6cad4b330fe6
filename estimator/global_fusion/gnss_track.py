"""A Kalman filter over the accepted fixes: the GNSS-only poses' antenna track.

State: the antenna's ENU position, velocity and acceleration. Horizontally the acceleration is
driven by a white jerk (constant acceleration model; spectral density ``sigma^2``,
``gnss_only_jerk_sigma_mps3``), so that a vehicle speeding up or turning is followed without a
velocity lag and a prediction across a gap in the fixes goes on accelerating; vertically the
model is constant velocity with a white acceleration (``gnss_only_vertical_accel_sigma_mps2``:
a land vehicle hardly climbs fast), the acceleration state held at zero. Each fix is a
measurement of the position with its own reported 3x3 covariance (times
``1 + 2 gnss_only_fix_correlation_s / dt`` when the receiver's errors are said to be correlated
over time). The filter starts at a fix with that fix's covariance, a velocity of zero (sigma
``gnss_only_max_speed_mps`` horizontally, ``gnss_only_max_climb_mps`` vertically) and an
acceleration of zero (sigma ``gnss_only_accel_sigma_mps2`` horizontally); it starts
again at a fix after a gap longer than ``gnss_only_extrapolate_s`` and at a fix whose innovation
fails its chi-square test by more than ``gnss_only_reset_chi2`` (a jump the gate let through).
It reads the fixes from the accepted-fix track (``prediction.GnssTrack``) when asked, so it is
deterministic in the fixes alone.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.global_fusion.records import TrackedFix
from gvio.estimator.types import seconds

_H = np.hstack([np.eye(3), np.zeros((3, 6))])  # the fix measures the position
_P, _V, _A = np.arange(3), np.arange(3, 6), np.arange(6, 9)  # state: position, velocity, acceleration


class GnssTrackFilter:
    """Kalman filter (ENU antenna position, velocity, acceleration) over accepted fixes."""

    def __init__(self, config: GlobalFusionConfig) -> None:
        self.config = config
        c = config
        self._q_jerk = np.array([c.gnss_only_jerk_sigma_mps3**2] * 2 + [0.0])  # per axis (m^2/s^5)
        self._q_acc = np.array([0.0, 0.0, c.gnss_only_vertical_accel_sigma_mps2**2])  # per axis (m^2/s^3)
        self._v0_var = np.array([c.gnss_only_max_speed_mps**2] * 2 + [c.gnss_only_max_climb_mps**2])
        self._a0_var = np.array([c.gnss_only_accel_sigma_mps2**2] * 2 + [0.0])
        self.t_ns: int | None = None  # stamp of the last fix taken in
        self.x = np.zeros(9)
        self.P = np.zeros((9, 9))
        self.starts = 0  # how often the filter (re)started at a fix
        self.jump_restarts = 0  # of which at a fix that failed its innovation test

    def __bool__(self) -> bool:
        return self.t_ns is not None

    def sync(self, fixes: Iterable[TrackedFix]) -> None:
        """Take in the fixes newer than the last one taken in, in order."""
        for f in fixes:
            if self.t_ns is None or f.t_ns > self.t_ns:
                self.update(f)

    def update(self, fix: TrackedFix) -> None:
        """One accepted fix: a Kalman update, or a new start (first fix, long gap, jump)."""
        R = _sym(np.asarray(fix.cov_enu_m2, dtype=float))
        z = np.asarray(fix.p_enu_m, dtype=float)
        if self.t_ns is None or seconds(fix.t_ns - self.t_ns) > self.config.gnss_only_extrapolate_s:
            self._start(fix.t_ns, z, R)
            return
        dt = seconds(fix.t_ns - self.t_ns)
        x, P = self._predicted(dt)
        tau = self.config.gnss_only_fix_correlation_s
        if tau > 0.0 and dt > 0.0:
            R = R * (1.0 + 2.0 * tau / dt)
        S = _H @ P @ _H.T + R
        r = z - x[:3]
        try:
            d2 = float(r @ np.linalg.solve(S, r))
        except np.linalg.LinAlgError:
            d2 = float("inf")
        if not d2 <= self.config.gnss_only_reset_chi2:
            self.jump_restarts += 1
            self._start(fix.t_ns, z, np.asarray(fix.cov_enu_m2, dtype=float))
            return
        K = np.linalg.solve(S, _H @ P).T  # P H^T S^-1 (S, P symmetric)
        IKH = np.eye(9) - K @ _H
        self.x = x + K @ r
        self.P = _sym(IKH @ P @ IKH.T + K @ R @ K.T)  # Joseph form
        self.t_ns = fix.t_ns

    def predict(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """State and covariance ``dt_s`` (>= 0) after the last fix (the filter is not changed)."""
        return self._predicted(max(dt_s, 0.0))

    def _start(self, t_ns: int, z: np.ndarray, R: np.ndarray) -> None:
        self.starts += 1
        self.t_ns = t_ns
        self.x = np.concatenate([z, np.zeros(6)])
        self.P = np.zeros((9, 9))
        self.P[:3, :3] = _sym(R)
        self.P[_V, _V] = self._v0_var
        self.P[_A, _A] = self._a0_var

    def _predicted(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        F = np.eye(9)
        F[_P, _V] = F[_V, _A] = dt
        F[_P, _A] = 0.5 * dt * dt
        Q = np.zeros((9, 9))
        qj, qa = self._q_jerk, self._q_acc
        Q[_P, _P] = qj * dt**5 / 20.0 + qa * dt**3 / 3.0
        Q[_P, _V] = Q[_V, _P] = qj * dt**4 / 8.0 + qa * dt**2 / 2.0
        Q[_V, _V] = qj * dt**3 / 3.0 + qa * dt
        Q[_P, _A] = Q[_A, _P] = qj * dt**3 / 6.0
        Q[_V, _A] = Q[_A, _V] = qj * dt**2 / 2.0
        Q[_A, _A] = qj * dt
        return F @ self.x, _sym(F @ self.P @ F.T + Q)


def _sym(A: np.ndarray) -> np.ndarray:
    return 0.5 * (A + A.T)
