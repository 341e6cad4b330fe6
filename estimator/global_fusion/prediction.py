"""Where the next fix should be: the GNSS track and the antenna prediction for the gate.

With the odometry aligned and usable, the antenna is predicted from the current piece's
alignment and local pose at the fix's stamp (true time and estimated lever arm with online
calibration, their uncertainty added to the covariance). Without usable odometry (or with
``gnss-only``), it is predicted from the GNSS track: the last accepted fix moved on with the
track's velocity, its uncertainty growing with the time since.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.geometry import cross3
from gvio.estimator.global_fusion.odometry import OdometryTrack, OdomPiece
from gvio.estimator.global_fusion.records import AntennaPrediction, TrackedFix
from gvio.estimator.global_fusion.strategy import FusionStrategy
from gvio.estimator.global_fusion.writer import GraphWriter
from gvio.estimator.types import seconds


class GnssTrack:
    """The last accepted fixes (64), their velocity and course."""

    def __init__(self, config: GlobalFusionConfig) -> None:
        self.config = config
        self.fixes: deque[TrackedFix] = deque(maxlen=64)

    def __bool__(self) -> bool:
        return bool(self.fixes)

    def append(self, fix: TrackedFix) -> None:
        self.fixes.append(fix)

    @property
    def last(self) -> TrackedFix:
        return self.fixes[-1]

    def velocity_pair(self) -> tuple[TrackedFix, TrackedFix] | None:
        """(older, newest): the newest fix and the newest one 1.5-4 s older (None: no such pair)."""
        tr = self.fixes
        if len(tr) < 2:
            return None
        t1 = tr[-1].t_ns
        for f in reversed(list(tr)[:-1]):
            dt = seconds(t1 - f.t_ns)
            if dt >= 1.5:
                return (f, tr[-1]) if dt <= 4.0 else None
        return None

    def velocity(self) -> np.ndarray | None:
        """ENU velocity from the newest fix and one 1.5-4 s older (None: no such pair)."""
        pair = self.velocity_pair()
        if pair is None:
            return None
        f0, f1 = pair
        return (f1.p_enu_m - f0.p_enu_m) / seconds(f1.t_ns - f0.t_ns)

    def course(self) -> float | None:
        """Heading of the GNSS track (rad) when the vehicle moves fast enough for it to be reliable."""
        v = self.velocity()
        if v is None or np.linalg.norm(v[:2]) < max(self.config.min_course_speed_mps, 3.0):
            return None
        return math.atan2(v[1], v[0])


class AntennaPredictor:
    """Predicted antenna position and covariance at a fix's stamp, for the chi-square test."""

    def __init__(self, strategy: FusionStrategy, odom: OdometryTrack, writer: GraphWriter, track: GnssTrack) -> None:
        self._strategy = strategy
        self._odom = odom
        self._writer = writer
        self._track = track

    def predict(self, t_ns: int, aligned: bool, phi: int) -> AntennaPrediction | None:
        """None: no prediction (not aligned and no GNSS track to extrapolate)."""
        p = self._odom.piece
        w = self._writer
        if aligned and phi and p is not None and p.T_enu_odom is not None and w.calibrated:
            return self._from_odometry_calibrated(p, t_ns)
        if aligned and phi and p is not None and p.T_enu_odom is not None:
            T_local = self._odom.local_pose_at(p, t_ns)
            if T_local is not None:
                T = p.T_enu_odom @ T_local
                L = w.lever_configured_m
                p_ant = T[:3, :3] @ L + T[:3, 3]
                P = w.antenna_cov(T[:3, :3], L)
                return AntennaPrediction(p_ant, np.eye(3) * 25.0 if P is None else P, T_local)
        if self._track and (not phi or not self._strategy.uses_odometry):
            last = self._track.last
            dt = seconds(t_ns - last.t_ns)
            v = self._track.velocity()
            p_ant = last.p_enu_m + (v if v is not None else 0.0) * dt
            # velocity from two fixes >= 1.5 s apart: its noise ~ 1.4 sigma / 1.5 s; plus 3 m/s^2
            s0 = last.sigma_rms_m
            s = s0 + (s0 + 3.0 * dt) * dt + (0.0 if v is not None else 15.0 * dt)
            return AntennaPrediction(p_ant, np.eye(3) * s * s, None)
        return None

    def _from_odometry_calibrated(self, p: OdomPiece, t_ns: int) -> AntennaPrediction | None:
        """Antenna at the fix's true time (stamp - t_d) with the estimated lever arm; the covariance
        includes the uncertainty of both (so an unconverged offset does not reject fixes at speed)."""
        w = self._writer
        t_true = w.true_time_ns(t_ns)
        T_local = self._odom.local_pose_at(p, t_true)
        if T_local is None:
            return None
        T = p.T_enu_odom @ T_local
        R = T[:3, :3]
        L = w.lever_now()
        p_ant = R @ L + T[:3, 3]
        P = w.antenna_cov(R, L)
        P = np.eye(3) * 25.0 if P is None else P
        sigma_lever_m = w.lever_arm_sigma_m
        if sigma_lever_m is not None:
            P = P + (R * sigma_lever_m**2) @ R.T  # R diag(sigma^2) R^T
        sigma_offset_s = w.time_offset_sigma_s
        if sigma_offset_s is not None:
            v_b, w_b = self._odom.body_rates(p, t_true, T_local)
            j = R @ (v_b + cross3(w_b, L))
            P = P + j[:, None] * j * sigma_offset_s**2  # np.outer(j, j), without its overhead
        return AntennaPrediction(p_ant, P, T_local)
