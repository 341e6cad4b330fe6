"""Odometry-to-ENU alignment: the first alignment, and anchoring every later piece.

* The first piece is aligned by a robust 4-DOF fit of the GNSS track to the odometry
  (``alignment.fit_alignment``; with odometry that is not gravity-aligned, roll and pitch from
  the static accelerometer mean when the IMU is fed; with gravity-aligned odometry every
  keyframe then gets a roll/pitch prior, ``GraphWriter.add_node``) once ``align_min_fixes``
  fixes span ``align_min_distance_m``. Its keyframes of the last ``0.9 smoother_lag_s`` enter
  the graph under a prior from the fit; older ones keep the fit's pose
  (``Keyframe.fixed_T_enu``). Each fix of the fit gets a revision in the decision history:
  accepted by the alignment (and fused) or its outlier.
* A later piece is anchored by a loose prior from continuity: the last fused pose, moved on
  with its velocity over the gap, sigmas growing with the gap; the keyframes of the piece so
  far and the fixes accepted since its start are added at once, so the GNSS factors pull the
  piece into place. After a gap longer than ``realign_after_gap_s`` continuity says little
  (heading from a course at low speed, a failed segment's last velocity): the piece waits
  for a fit of its own to the GNSS track (``try_realign``; the odometry frame taken as level).
* ``reanchor_from_gnss``: the current piece restarted onto fixes that disagreed with the
  estimate consistently (``recovery.RefusedFixes.stuck``).
"""

from __future__ import annotations

import logging
import math

import numpy as np

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.geometry import inv_T, level_with_yaw
from gvio.estimator.global_fusion.alignment import AlignmentFit, fit_alignment, tilt_from_gravity
from gvio.estimator.global_fusion.decisions import DecisionLog
from gvio.estimator.global_fusion.intake import GnssIntake
from gvio.estimator.global_fusion.modes import ModeLogic
from gvio.estimator.global_fusion.odometry import Keyframe, OdometryTrack, OdomPiece
from gvio.estimator.global_fusion.prediction import GnssTrack
from gvio.estimator.global_fusion.records import AlignPair, CheckedFix, LastFused, RejectedFix
from gvio.estimator.global_fusion.strategy import FusionStrategy
from gvio.estimator.global_fusion.writer import GraphWriter
from gvio.estimator.types import ImuSample, OdometrySample, seconds

log = logging.getLogger(__name__)


class EnuAnchoring:
    """Whether the odometry is aligned to ENU yet, and every (re-)anchoring of a piece."""

    def __init__(
        self,
        config: GlobalFusionConfig,
        strategy: FusionStrategy,
        gravity_mps2: float,
        odom: OdometryTrack,
        writer: GraphWriter,
        intake: GnssIntake,
        track: GnssTrack,
        modes: ModeLogic,
        decisions: DecisionLog,
    ) -> None:
        self.config = config
        self._strategy = strategy
        self._gravity_mps2 = gravity_mps2
        self._odom = odom
        self._writer = writer
        self._intake = intake
        self._track = track
        self._modes = modes
        self._decisions = decisions
        self.aligned = False
        self.last_fused: LastFused | None = None  # continuity for the next piece
        self.reanchors = 0
        self.gravity_aligned: bool | None = None  # decided at the first alignment
        self._init_pairs: list[AlignPair] = []
        self._imu_f_sum = np.zeros(3)
        self._imu_n = 0
        self._imu_moving = False

    # ------------------------------------------------------------------ gravity
    def feed_imu(self, s: ImuSample, skipped) -> None:
        """Static accelerometer mean at the start (roll/pitch of the odometry frame)."""
        if self.aligned or self._imu_moving or not self.config.use_imu_gravity:
            return
        g = np.asarray(s.gyro_radps, dtype=float)
        a = np.asarray(s.accel_mps2, dtype=float)
        if g.shape != (3,) or a.shape != (3,) or not (np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
            skipped["imu: non-finite or malformed sample"] += 1
            return
        if np.linalg.norm(g) > 0.05 or abs(np.linalg.norm(a) - self._gravity_mps2) > 0.5:
            if self._imu_n >= 50:
                self._imu_moving = True  # static period over: keep what we have
            else:
                self._imu_f_sum[:] = 0.0
                self._imu_n = 0
            return
        self._imu_f_sum += a
        self._imu_n += 1

    # ------------------------------------------------------------------ fixes for the fits
    def piece_started(self, t_ns: int) -> None:
        """A new piece at ``t_ns``: before the first alignment its fixes start afresh (those kept
        so far get a revision: not used)."""
        if not self.aligned:
            for q in self._init_pairs:
                self._decisions.dropped_before_alignment(q.decision, t_ns)
            self._init_pairs.clear()

    def add_initial_pair(self, fix: CheckedFix, decision: int) -> bool:
        """Keep an accepted fix for the first alignment; False when no odometry is near its stamp."""
        piece = self._odom.piece
        T_local = self._odom.local_pose_at(piece, fix.t_ns) if piece else None
        if T_local is None:
            return False
        p_odom_ant = T_local[:3, :3] @ self._writer.lever_configured_m + T_local[:3, 3]
        self._init_pairs.append(AlignPair(p_odom_ant, fix.p_enu_m, fix.sigma_rms_m, fix.cov_enu_m2, fix.t_ns, decision))
        return True

    def holds_for_alignment(self, t_ns: int) -> bool:
        """Whether the fix stamped ``t_ns`` was just kept for the first alignment."""
        return not self.aligned and bool(self._init_pairs) and self._init_pairs[-1].t_ns == t_ns

    def add_realign_pair(self, piece: OdomPiece, fix: CheckedFix) -> None:
        """Keep an accepted fix for the fit of a piece awaiting its own alignment."""
        T_local = self._odom.local_pose_at(piece, fix.t_ns)
        if T_local is not None:
            p_odom_ant = T_local[:3, :3] @ self._writer.lever_configured_m + T_local[:3, 3]
            piece.align_pairs.append(AlignPair(p_odom_ant, fix.p_enu_m, fix.sigma_rms_m))

    # ------------------------------------------------------------------ alignment
    def try_align(self, t_ns: int) -> None:
        """The first alignment, when enough fixes span enough distance; the piece enters the graph."""
        c = self.config
        p = self._odom.piece
        pairs = self._init_pairs
        if p is None or len(pairs) < c.align_min_fixes or self._intake.enu_origin_lla is None:
            return
        if not self._strategy.uses_odometry:
            return
        p_odom = np.array([q.p_odom_antenna_m for q in pairs])
        extent = _extent_m(p_odom)
        if extent < c.align_min_distance_m:
            return
        R_lv = None
        if c.use_imu_gravity and self._imu_n >= 50 and p.samples_T:
            R_lv = tilt_from_gravity(self._imu_f_sum / self._imu_n, p.samples_T[0][:3, :3])
        self.gravity_aligned = self._decide_gravity_aligned()
        if self.gravity_aligned:
            R_lv = None  # declared level: yaw + translation only, the accelerometer's bias left out
        fit = self._fit_track(p_odom, [q.p_enu_m for q in pairs], [q.sigma_rms_m for q in pairs], R_lv)
        if fit is None:
            return
        self.aligned = True
        self._writer.up_odom = np.array([0.0, 0.0, 1.0]) if self.gravity_aligned else None
        self._modes.next_reason = (
            f"aligned to ENU from {int(fit.inliers.sum())}/{len(pairs)} fixes over "
            f"{extent:.0f} m (yaw sigma {math.degrees(fit.yaw_sigma_rad):.2f} deg)"
        )
        A = fit.T_enu_odom
        p.T_enu_odom = A
        p.in_graph = True
        log.info(
            "aligned at %.3f s: %d/%d inliers, yaw sigma %.3f rad",
            seconds(t_ns),
            int(fit.inliers.sum()),
            len(pairs),
            fit.yaw_sigma_rad,
        )
        kfs, w = self._odom.kfs, self._writer
        t_min = t_ns - int(0.9 * c.smoother_lag_s * 1e9)
        first_graph = prev = None
        for k in p.kfs:
            kf = kfs[k]
            if kf.t_ns < t_min:
                kf.fixed_T_enu = A @ kf.T_odom_body
                continue
            w.add_node(k, kf.t_ns, A @ kf.T_odom_body)
            if first_graph is None:
                first_graph = k
                sy = max(fit.yaw_sigma_rad * 3.0, 0.05)
                cov = np.diag([0.05**2, 0.05**2, sy * sy, 10.0**2, 10.0**2, 10.0**2])
                w.add_prior(k, A @ kf.T_odom_body, cov)
            else:
                assert prev is not None  # set with first_graph
                w.add_between(prev, k)
            prev = k
        p.kfs = [k for k in p.kfs if kfs[k].fixed_T_enu is None]
        for q, ok in zip(pairs, fit.inliers):
            self._decisions.judged_by_alignment(q.decision, t_ns, bool(ok))
            if not ok:
                continue
            if self._strategy.fuses_gnss_once_aligned:
                assert q.cov_enu_m2 is not None  # the pairs of the first alignment carry their fix's covariance
                w.attach(q.t_ns, q.p_enu_m, q.cov_enu_m2)
        self._init_pairs = []
        if p.kfs:
            w.solve(t_ns)

    def _decide_gravity_aligned(self) -> bool:
        """``odom_gravity_aligned`` resolved: ``auto`` is yes (VIO, IMU-aided wheel odometry and the
        simulator's /odom are gravity-aligned; the app turns a log's metadata into yes / no)."""
        return self.config.odom_gravity_aligned != "no"

    def try_realign(self, p: OdomPiece, o: OdometrySample) -> None:
        """Align a piece that started after a long gap to the GNSS track, like the first alignment
        (robust yaw + translation fit over ``align_min_distance_m``; the odometry frame taken as
        level, as our VIO's and the simulator's are), then anchor it with that prior."""
        c = self.config
        pairs = p.align_pairs
        if len(pairs) < c.align_min_fixes:
            return
        p_odom = np.array([q.p_odom_antenna_m for q in pairs])
        extent = _extent_m(p_odom)
        if extent < c.align_min_distance_m:
            return
        fit = self._fit_track(p_odom, [q.p_enu_m for q in pairs], [q.sigma_rms_m for q in pairs], None)
        if fit is None:
            return
        p.awaiting_alignment = False
        p.align_pairs = []
        T0 = fit.T_enu_odom @ p.samples_T[0]
        sy = max(fit.yaw_sigma_rad * 3.0, 0.05)
        st = c.reanchor_sigma_tilt_rad
        cov = np.diag([st * st, st * st, sy * sy, 3.0**2, 3.0**2, 3.0**2])
        self._modes.next_reason = (
            f"new segment aligned to ENU from {int(fit.inliers.sum())}/{len(pairs)} fixes over "
            f"{extent:.0f} m (yaw sigma {math.degrees(fit.yaw_sigma_rad):.2f} deg)"
        )
        self.anchor_piece(p, o, given=(T0, cov))

    def _fit_track(
        self, p_odom: np.ndarray, p_enu: list, sigma_m: list, R_level_odom: np.ndarray | None
    ) -> AlignmentFit | None:
        """Robust odometry -> ENU fit of a GNSS track (``fit_alignment``); None when too few inliers.
        Each fix counts with at least ``align_min_sigma_m``: with a precise receiver (RTK, a few cm)
        the odometry's drift and the calibration's error are the larger part of the residual, and
        fixes weighted by their own sigma alone were nearly all outliers (no alignment, ever)."""
        sig = np.maximum(np.array(sigma_m, dtype=float), self.config.align_min_sigma_m)
        fit = fit_alignment(p_odom, np.array(p_enu), sig, R_level_odom)
        if fit.inliers.sum() < self.config.align_min_fixes or fit.inliers.mean() < 0.6:
            return None
        return fit

    # ------------------------------------------------------------------ anchoring
    def anchor_piece(self, p: OdomPiece, o: OdometrySample, given: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Put a new piece into the graph from its first sample (module docstring).

        ``given`` = (T_enu_body of the first sample, 6x6 prior covariance) from a fresh alignment
        instead of continuity.
        """
        if self.last_fused is None:
            return
        c = self.config
        t_s0, T_s0 = p.samples_t[0], p.samples_T[0]
        t_g, T_g, v_g = self.last_fused.t_ns, self.last_fused.T_enu_body, self.last_fused.v_enu_mps
        gap = max(seconds(t_s0 - t_g), 0.0)
        if given is not None:
            T0, cov = given
            gap = 0.0
            sp, sy = float(np.sqrt(cov[3, 3])), float(np.sqrt(cov[2, 2]))
        else:
            if gap > c.realign_after_gap_s and self._strategy.realigns_after_gap:
                p.awaiting_alignment = True
                p.align_pairs = []
                self._modes.phi.failure(o.t_ns, f"new odometry segment after a {gap:.0f} s gap: aligning it to GNSS")
                log.info("piece %d: %.1f s after the last fused pose, aligning to GNSS afresh", p.id, gap)
                return
            T0 = T_g.copy()
            T0[:3, 3] = T_g[:3, 3] + v_g * min(gap, 5.0)
            course = self._track.course()
            if gap > 3.0 and course is not None:
                T0[:3, :3] = level_with_yaw(T_g[:3, :3], course)
            sp = c.reanchor_sigma_m + 1.5 * gap
            sy = min(c.reanchor_sigma_yaw_rad + 0.15 * gap, 1.0)
            st = c.reanchor_sigma_tilt_rad
            cov = np.diag([st * st, st * st, sy * sy, sp * sp, sp * sp, sp * sp])
        w, odom = self._writer, self._odom
        p.T_enu_odom = T0 @ inv_T(T_s0)
        p.in_graph = True
        p.kfs = []
        p.take_cov()
        idx = odom.add_keyframe(p, Keyframe(t_s0, p.id, T_s0, None))
        w.add_node(idx, t_s0, T0)
        w.add_prior(idx, T0, cov)
        # keyframes over the samples since the piece started (at most every keyframe_interval_s)
        for t_k, T_k in zip(p.samples_t[1:], p.samples_T[1:]):
            if seconds(t_k - odom.kfs[p.kfs[-1]].t_ns) >= c.keyframe_interval_s or t_k == o.t_ns:
                prev = p.kfs[-1]
                j = odom.add_keyframe(p, Keyframe(t_k, p.id, T_k, None))
                w.add_node(j, t_k, p.T_enu_odom @ T_k)
                w.add_between(prev, j)
        for f in self._track.fixes:
            if f.t_ns >= t_s0:
                w.attach(f.t_ns, f.p_enu_m, f.cov_enu_m2)
        self._intake.gate.reset_window()
        w.solve(o.t_ns)
        log.info("piece %d anchored at %.3f s (gap %.2f s, sigma %.1f m, %.2f rad)", p.id, seconds(t_s0), gap, sp, sy)

    def reanchor_from_gnss(self, t_ns: int, recent: list[RejectedFix]) -> None:
        """Restart the current piece under a loose prior shifted onto the rejected-but-consistent fixes."""
        old = self._odom.current
        offset = np.mean([r.innovation_m for r in recent], axis=0)
        p = self._odom.split_piece(recent[0].t_ns - int(0.2e9))
        T_g = old.T_enu_odom @ p.samples_T[0]
        T_g = T_g.copy()
        T_g[:3, 3] += offset
        self.last_fused = LastFused(p.samples_t[0], T_g, np.zeros(3))
        last = self._odom.newest
        self.anchor_piece(p, last)
        for r in recent:
            self._writer.attach(r.t_ns, r.p_enu_m, r.cov_enu_m2)
        self._writer.solve(last.t_ns)
        self.reanchors += 1
        self._modes.next_reason = (
            f"GNSS disagreed consistently for {self.config.reanchor_after_s:.0f} s: re-anchored "
            f"by {np.linalg.norm(offset):.1f} m"
        )
        log.info("re-anchored piece %d to GNSS at %.3f s (offset %.1f m)", p.id, seconds(t_ns), np.linalg.norm(offset))


def _extent_m(p_odom: np.ndarray) -> float:
    """Horizontal reach of an odometry track from its first point (m)."""
    return float(np.max(np.linalg.norm(p_odom[:, :2] - p_odom[0, :2], axis=1)))
