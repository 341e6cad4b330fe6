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
        measured after gaps (``consistency.DriftConsistency``): ``(1 - k) C_ref + k C``, ``C_ref``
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
        return DeferredCovariance(_drift_scaled_cov, self._drift.k, T_enu_body, ref[1], ref[2], cov)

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
        """GNSS_ONLY: position from the GNSS track, heading from its course (orientation degraded).

        The covariance says what is known: the last fix's own covariance, moved on with the
        track's velocity (whose error comes from the same fixes) and an unmodelled acceleration;
        the heading's sigma from the velocity's, or grown since the last known heading, or, with
        none, that of a heading uniform on the circle (its lever-arm term too).
        """
        last = self._last_out
        if not self._track or not self._strategy.fuses_gnss_once_aligned:
            if last is None:
                return None, None
            return last.T_enu_body.copy(), last.cov
        c = self.config
        fix = self._track.last
        dt = max(seconds(t_ns - fix.t_ns), 0.0)
        dt_x = min(dt, c.gnss_only_extrapolate_s)  # extrapolated this long, then held
        P = np.asarray(fix.cov_enu_m2, dtype=float)
        pair = self._track.velocity_pair()
        if pair is not None:
            f0, f1 = pair
            span = seconds(f1.t_ns - f0.t_ns)
            v = (f1.p_enu_m - f0.p_enu_m) / span
            k = dt_x / span
            P = (1.0 + k) ** 2 * P + k * k * np.asarray(f0.cov_enu_m2, dtype=float)
            speed = float(np.linalg.norm(v[:2]))
            p_ant = fix.p_enu_m + v * dt_x
        else:
            v, speed, span = None, c.gnss_only_max_speed_mps, 0.0
            p_ant = fix.p_enu_m.copy()
            dt_x = 0.0
        s_acc = 0.5 * c.gnss_only_accel_sigma_mps2 * dt_x * dt_x + (speed + c.gnss_only_accel_sigma_mps2) * (dt - dt_x)
        P = P + np.eye(3) * s_acc * s_acc
        R, sigma_yaw = self._heading(t_ns, pair, v, span)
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

    def _heading(self, t_ns: int, pair: tuple | None, v: np.ndarray | None, span_s: float) -> tuple[np.ndarray, float]:
        """Orientation and yaw sigma of a GNSS-only pose."""
        c = self.config
        last = self._last_out
        R = last.T_enu_body[:3, :3] if last is not None else np.eye(3)
        course = self._track.course()
        if course is not None and pair is not None and v is not None:
            f0, f1 = pair
            Pv = (np.asarray(f0.cov_enu_m2)[:2, :2] + np.asarray(f1.cov_enu_m2)[:2, :2]) / span_s**2
            n = np.array([-math.sin(course), math.cos(course)])  # across the track
            var = float(n @ Pv @ n) / float(v[:2] @ v[:2])
            return level_with_yaw(R, course), math.sqrt(var + c.gnss_only_heading_floor_rad**2)
        known = []  # (sigma grown since, orientation): the last pose's heading, a static initialisation's
        if last is not None and last.cov_tangent is not None:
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
