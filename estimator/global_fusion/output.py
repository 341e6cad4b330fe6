"""The estimator's outputs: the causal pose at odometry rate, coasting, and the smoothed trajectory.

The causal pose is the latest alignment of the odometry frame applied to the local pose (it
never waits for the solver), or in GNSS_ONLY mode a pose from the GNSS track (position from
the fixes, heading from their course; orientation flagged degraded). Every output sample is
recorded with the keyframe it hangs from, so the smoothed trajectory is the same samples
re-expressed with the optimised keyframes.
"""

from __future__ import annotations

import math

import numpy as np

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.geometry import inv_T, level_with_yaw
from gvio.estimator.global_fusion.anchoring import EnuAnchoring
from gvio.estimator.global_fusion.consistency import DriftConsistency, drift_scaled
from gvio.estimator.global_fusion.gnss_track import GnssTrackFilter
from gvio.estimator.global_fusion.odometry import OdometryTrack
from gvio.estimator.global_fusion.prediction import GnssTrack
from gvio.estimator.global_fusion.records import LastFused
from gvio.estimator.global_fusion.strategy import FusionStrategy
from gvio.estimator.global_fusion.writer import GraphWriter
from gvio.estimator.types import DeferredCovariance, FusionMode, GlobalPose, OdometrySample, seconds

_MISSING = object()
_TILT_SIGMA_RAD = 0.05  # roll and pitch of a land vehicle taken as level
_YAW_UNKNOWN_SIGMA_RAD = math.pi / math.sqrt(3.0)  # a heading uniform on the circle
_YAW_LINEAR_RAD = 0.5  # above this yaw sigma the lever-arm term is not linearised
_COURSE_MAX_SIGMA_RAD = 0.3  # a course less certain than this gives no heading


def _drift_scaled_cov(
    k: float, T_enu_body: np.ndarray, T_enu_ref: np.ndarray, cov_ref: np.ndarray, cov: np.ndarray
) -> np.ndarray:
    """``drift_scaled(k, C_ref, C)`` with ``C_ref`` (the covariance at ``T_enu_ref``) moved into
    the body frame of ``T_enu_body``."""
    R_rel = T_enu_body[:3, :3].T @ T_enu_ref[:3, :3]  # reference body -> current body
    A = np.zeros((6, 6))
    A[:3, :3] = A[3:, 3:] = R_rel
    return drift_scaled(k, A @ cov_ref @ A.T, cov)


class OutputTrajectory:
    """Causal poses as they are given, and the record behind the smoothed trajectory."""

    def __init__(
        self,
        config: GlobalFusionConfig,
        strategy: FusionStrategy,
        odom: OdometryTrack,
        writer: GraphWriter,
        track: GnssTrack,
        anchoring: EnuAnchoring,
        drift: DriftConsistency,
    ) -> None:
        self.config = config
        self._drift = drift
        self._strategy = strategy
        self._odom = odom
        self._writer = writer
        self._track = track
        self._anchoring = anchoring
        self._filter = GnssTrackFilter(config)  # the GNSS-only poses' antenna track
        # samples for the smoothed trajectory: (t_ns, keyframe index or -1, T_odom_body or T_enu_body)
        self._out_t: list[int] = []
        self._out_kf: list[int] = []
        self._out_T: list[np.ndarray] = []
        self._last_out: GlobalPose | None = None
        self._last_odom_out_ns: int | None = None  # stamp of the last output made with an odometry sample
        self._t_first_ns: int | None = None
        self.time_to_first_pose_ns: int | None = None
        # (t_ns, yaw of the body in ENU, sigma) from a static initialisation, for the GNSS-only poses
        self.initial_heading: tuple[int, float, float] | None = None
        # the pose's covariance when the last fix was fused: (piece id, T_enu_body, 6x6), the
        # reference of the growth the reported covariance scales (``_honest_cov``)
        self._fused_ref: tuple[int, np.ndarray, np.ndarray] | None = None
        self._fix_fused_piece: int | None = None

    def fix_fused(self, t_ns: int, piece_id: int) -> None:
        """A fix was fused on ``piece_id``: the next pose's covariance is the new reference."""
        self._fix_fused_piece = piece_id

    def _honest_cov(
        self, piece_id: int, T_enu_body: np.ndarray, cov: np.ndarray | None
    ) -> np.ndarray | DeferredCovariance | None:
        """The graph's marginal with its growth since the last fused fix scaled by the drift
        measured after gaps (``consistency.DriftConsistency.k_reported``): ``(1 - k) C_ref + k C``, ``C_ref``
        the covariance when the last fix was fused, moved into the current body frame. Computed
        when read (``_drift_scaled_cov``; most re-fusions read none), with the ``k`` of now."""
        if cov is None:
            return None
        if self._fix_fused_piece is not None:
            self._fused_ref = (self._fix_fused_piece, T_enu_body, cov)
            self._fix_fused_piece = None
            return cov
        ref = self._fused_ref
        if ref is None or ref[0] != piece_id:
            return cov
        return DeferredCovariance(_drift_scaled_cov, self._drift.k_reported, T_enu_body, ref[1], ref[2], cov)

    def note_first(self, t_ns: int) -> None:
        """Stamp of the first valid input (for ``time_to_first_pose_ns``)."""
        if self._t_first_ns is None:
            self._t_first_ns = t_ns

    def pose(self, o: OdometrySample, mode: FusionMode) -> GlobalPose | None:
        """The causal pose for odometry sample ``o`` in ``mode`` (None while INITIALIZING).

        GNSS_ONLY before the first alignment gives the GNSS-only pose; the smoothed trajectory
        keeps the odometry sample (re-expressed once its keyframe is aligned)."""
        p = self._odom.piece
        if mode == FusionMode.INITIALIZING:
            if p is not None and p.kfs:
                self._record(o.t_ns, p.kfs[-1], o.T_odom_body)
            return None
        if self._last_out is not None and o.t_ns <= self._last_out.t_ns:
            return None  # a fix at this stamp, fed first, already gave its GNSS-only pose
        if mode in (FusionMode.FUSED, FusionMode.VIO_ONLY) and p is not None and p.T_enu_odom is not None and p.kfs:
            T = p.T_enu_odom @ o.T_odom_body
            self._record(o.t_ns, p.kfs[-1], o.T_odom_body)
            out = GlobalPose(o.t_ns, T, mode, p.id, self._honest_cov(p.id, T, self._writer.last_cov), False)
            last = self._anchoring.last_fused
            if last is not None and o.t_ns > last.t_ns:
                v = (T[:3, 3] - last.T_enu_body[:3, 3]) / seconds(o.t_ns - last.t_ns)
            else:
                v = np.zeros(3)
            self._anchoring.last_fused = LastFused(o.t_ns, T, v)
        else:
            T, cov = self._gnss_only_pose(o.t_ns)
            if T is None:
                return None
            if self._anchoring.aligned:
                self._record(o.t_ns, -1, T)
            elif p is not None and p.kfs:
                # before the first alignment the smoothed trajectory is the odometry's, as aligned later
                self._record(o.t_ns, p.kfs[-1], o.T_odom_body)
            out = GlobalPose(o.t_ns, T, mode, p.id if p else -1, cov, True)
        self._last_out = out
        self._last_odom_out_ns = o.t_ns
        self._first_pose(o.t_ns)
        return out

    def coast(self, t_ns: int, mode: FusionMode) -> GlobalPose | None:
        """A GNSS-only pose at ``t_ns`` when nothing else has produced output for ``coast_after_s``."""
        if mode != FusionMode.GNSS_ONLY or not self._strategy.fuses_gnss_once_aligned:
            return None
        if self._last_odom_out_ns is not None and seconds(t_ns - self._last_odom_out_ns) < self.config.coast_after_s:
            return None
        if self._out_t and t_ns <= self._out_t[-1]:
            return None
        T, cov = self._gnss_only_pose(t_ns)
        if T is None:
            return None
        self._record(t_ns, -1, T)
        p = self._odom.piece
        out = GlobalPose(t_ns, T, FusionMode.GNSS_ONLY, p.id if p else -1, cov, True)
        self._last_out = out
        self._first_pose(t_ns)
        return out

    def _first_pose(self, t_ns: int) -> None:
        if self.time_to_first_pose_ns is None and self._t_first_ns is not None:
            self.time_to_first_pose_ns = t_ns - self._t_first_ns

    def smoothed(self, estimates: dict[int, np.ndarray]) -> list[tuple[int, np.ndarray]]:
        """``(t_ns, T_enu_body)`` at every output sample, re-expressed with ``estimates`` (keyframe -> T_enu_body)."""
        out = []
        align: dict[int, np.ndarray | None] = {}  # keyframe -> T_enu_odom implied by its estimate
        for t, k, T in zip(self._out_t, self._out_kf, self._out_T):
            if k < 0:
                out.append((t, T))
                continue
            A = align.get(k, _MISSING)
            if A is _MISSING:
                kf = self._odom.kfs[k]
                T_kf = estimates.get(k, kf.fixed_T_enu)
                A = None if T_kf is None else T_kf @ inv_T(kf.T_odom_body)
                align[k] = A
            if A is None:
                continue
            out.append((t, A @ T))
        return out

    def _record(self, t_ns: int, k: int, T: np.ndarray) -> None:
        self._out_t.append(t_ns)
        self._out_kf.append(k)
        self._out_T.append(T)

    def _gnss_only_pose(self, t_ns: int) -> tuple[np.ndarray | None, np.ndarray | DeferredCovariance | None]:
        """GNSS_ONLY: position from the track filter over the accepted fixes (``gnss_track``),
        heading from its velocity's course (orientation degraded).

        The covariance says what is known: the filter's position covariance, predicted to ``t_ns``
        for at most ``gnss_only_extrapolate_s`` after the last fix, then held with a growth of
        the speed (plus its sigma) and ``gnss_only_accel_sigma_mps2`` per second; the heading's
        sigma from the velocity's, or grown since the last known heading, or, with none, that of
        a heading uniform on the circle (its lever-arm term too).
        """
        last = self._last_out
        if not self._track or not self._strategy.fuses_gnss_once_aligned:
            if last is None:
                return None, None
            return last.T_enu_body.copy(), last.cov
        c = self.config
        f = self._filter
        f.sync(self._track.fixes)
        assert f.t_ns is not None
        dt = max(seconds(t_ns - f.t_ns), 0.0)
        dt_x = min(dt, c.gnss_only_extrapolate_s)  # predicted this long, then held
        x, P_x = f.predict(dt_x)
        p_ant, v = x[:3], x[3:6]
        P = P_x[:3, :3].copy()
        Pv = P_x[3:5, 3:5]
        if dt > dt_x:
            speed = float(np.linalg.norm(v[:2])) + math.sqrt(max(float(np.trace(Pv)), 0.0))
            s_hold = (speed + c.gnss_only_accel_sigma_mps2) * (dt - dt_x)
            P = P + np.eye(3) * s_hold * s_hold
        R, sigma_yaw = self._heading(t_ns, v if dt <= dt_x else None, Pv)
        lever = self._writer.lever_now()
        Rl = R @ lever
        if sigma_yaw < _YAW_LINEAR_RAD:
            J = np.array([-Rl[1], Rl[0], 0.0])  # d(R l)/d yaw
            P = P + sigma_yaw**2 * np.outer(J, J)
        else:
            P[:2, :2] += np.eye(2) * 0.5 * float(Rl[:2] @ Rl[:2])  # lever on a circle of unknown bearing
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = p_ant - Rl
        cov = np.zeros((6, 6))
        cov[:3, :3] = np.diag([_TILT_SIGMA_RAD**2, _TILT_SIGMA_RAD**2, sigma_yaw**2])
        cov[3:, 3:] = R.T @ P @ R  # tangent translation is in the body frame
        return T, cov

    def _heading(self, t_ns: int, v: np.ndarray | None, Pv: np.ndarray) -> tuple[np.ndarray, float]:
        """Orientation and yaw sigma of a GNSS-only pose: the best of the course of the track
        filter's velocity ``v`` (horizontal covariance ``Pv``; when fast and certain enough), a
        static initialisation's heading and the last pose's, each of these grown since. The last
        pose's heading competes with a course only when it did not come from one (a GNSS-only
        pose's heading is an older course: it would hold the heading still)."""
        c = self.config
        last = self._last_out
        R = last.T_enu_body[:3, :3] if last is not None else np.eye(3)
        known = []  # (sigma, orientation)
        if v is not None:
            speed2 = float(v[:2] @ v[:2])
            if speed2 >= c.min_course_speed_mps**2 and speed2 > 0.0:
                course = math.atan2(float(v[1]), float(v[0]))
                n = np.array([-math.sin(course), math.cos(course)])  # across the track
                var = float(n @ Pv @ n) / speed2
                if var <= _COURSE_MAX_SIGMA_RAD**2:
                    known.append((math.sqrt(var + c.gnss_only_heading_floor_rad**2), level_with_yaw(R, course)))
        if last is not None and last.cov_tangent is not None and not (known and last.orientation_degraded):
            sigma0 = math.sqrt(max(float(np.asarray(last.cov_tangent)[2, 2]), 0.0))
            known.append((sigma0 + c.gnss_only_yaw_growth_radps * max(seconds(t_ns - last.t_ns), 0.0), R))
        if self.initial_heading is not None:
            t0, yaw0, sigma0 = self.initial_heading
            grown = sigma0 + c.gnss_only_yaw_growth_radps * max(seconds(t_ns - t0), 0.0)
            known.append((grown, level_with_yaw(R, yaw0)))
        if not known:
            return R, _YAW_UNKNOWN_SIGMA_RAD
        sigma, R = min(known, key=lambda k: k[0])
        return R, min(sigma, _YAW_UNKNOWN_SIGMA_RAD)
