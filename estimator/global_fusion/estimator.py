"""``GlobalEstimator``: GNSS / local-odometry fusion with gating and adaptive modes.

Fed measurement by measurement (``feed_imu``, ``feed_odometry``, ``feed_gnss``), it returns a
global pose at odometry rate (latest alignment of the odometry frame applied to the local pose,
so the output never waits for the solver), a decision with a reason for every fix, and the mode
changes. Internally (see docs/global-estimator.md):

* frames: ENU {G} at the first valid fix (pymap3d); each odometry *piece* (a source segment,
  cut again at every detected jump) has its own frame {W};
* keyframes every ``keyframe_interval_s`` / ``keyframe_distance_m`` of the odometry become
  Pose3 nodes of a fixed-lag pose graph (``graph.PoseGraph``); a fix is tied to the trajectory
  at its own stamp through the odometry (interpolated between samples, or extrapolated a little
  past the newest one) by moving the lever arm into the frame of the nearest earlier keyframe;
* the first piece is aligned by a robust 4-DOF fit of the GNSS track to the odometry
  (``alignment``); later pieces are re-anchored by a loose prior at the last output pose and
  pulled into place by the GNSS factors;
* gating (``gating``), failure detection (``failure``) and modes (``modes``).
"""

from __future__ import annotations

import bisect
import dataclasses
import logging
import math
from collections import Counter, deque
from dataclasses import dataclass, field

import gtsam
import numpy as np
import pymap3d

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.geometry import (
    antenna_jacobian,
    cross3,
    interpolate_T,
    inv_T,
    is_pd,
    level_with_yaw,
    relative_T,
    ros_to_tangent_cov,
    rotation_angle_rad,
    yaw_of,
)
from gvio.estimator.global_fusion.alignment import fit_alignment, tilt_from_gravity
from gvio.estimator.global_fusion.calib import GnssCalibrationEstimate
from gvio.estimator.global_fusion.calibration import OnlineCalibration
from gvio.estimator.global_fusion.failure import FailureDetector, OdomEvent
from gvio.estimator.global_fusion.gating import GnssGate, chi2_threshold, mahalanobis_sq, sanitize_covariance
from gvio.estimator.global_fusion.graph import PoseGraph
from gvio.estimator.global_fusion.modes import ModeManager, PhiTracker, PsiTracker
from gvio.estimator.types import (
    Calibration,
    FusionMode,
    GlobalPose,
    GnssDecision,
    GnssFix,
    ImuSample,
    ModeChange,
    OdometrySample,
    seconds,
)

log = logging.getLogger(__name__)

_NAN = float("nan")
_I3 = np.eye(3)
_MISSING = object()


@dataclass
class _Piece:
    """A stretch of odometry with one frame {W} and no break inside."""

    id: int
    source_segment: int
    t_start_ns: int
    samples_t: list[int] = field(default_factory=list)
    samples_T: list[np.ndarray] = field(default_factory=list)
    samples_raw: list[np.ndarray] = field(default_factory=list)  # the source's own (unscaled) poses
    kfs: list[int] = field(default_factory=list)  # keyframe indices, oldest first
    in_graph: bool = False  # nodes of this piece are in the pose graph
    T_enu_odom: np.ndarray | None = None  # latest alignment
    path_m: float = 0.0
    cov_acc: np.ndarray | None = None  # sum of per-sample covariances since the last keyframe (ROS order)
    cov_ok: bool = True
    scale: float = 1.0  # odometry scale correction (estimated from GNSS), applied to increments
    raw_last: np.ndarray | None = None  # newest raw (unscaled) source pose
    scale_pairs: list = field(default_factory=list)  # (t_ns, p_odom_antenna (raw), p_enu, sigma)
    scale_count: int = 0
    awaiting_alignment: bool = False  # started after a long gap: aligned to GNSS afresh (see _try_realign)
    align_pairs: list = field(default_factory=list)  # (p_odom_antenna, p_enu, sigma) while awaiting

    def add_cov(self, cov: np.ndarray | None) -> None:
        if cov is None or not np.all(np.isfinite(cov)):
            self.cov_ok = False
            return
        self.cov_acc = np.array(cov, dtype=float) if self.cov_acc is None else self.cov_acc + cov

    def take_cov(self) -> np.ndarray | None:
        out = self.cov_acc if self.cov_ok else None
        self.cov_acc, self.cov_ok = None, True
        return out

    def add_sample(self, t_ns: int, T: np.ndarray, keep_s: float, T_raw: np.ndarray | None = None) -> None:
        if self.samples_T:
            self.path_m += float(np.linalg.norm(T[:3, 3] - self.samples_T[-1][:3, 3]))
        self.samples_t.append(t_ns)
        self.samples_T.append(T)
        self.samples_raw.append(T if T_raw is None else T_raw)
        if len(self.samples_t) > 64 and seconds(t_ns - self.samples_t[0]) > keep_s:
            cut = bisect.bisect_left(self.samples_t, t_ns - int(keep_s * 1e9))
            cut = min(cut, len(self.samples_t) - 2)
            if cut > 0:
                del self.samples_t[:cut]
                del self.samples_T[:cut]
                del self.samples_raw[:cut]

    def local_pose_at(self, t_ns: int, max_gap_s: float, max_extrap_s: float, raw: bool = False) -> np.ndarray | None:
        """Odometry pose at ``t_ns``: interpolated, or extrapolated past the newest sample."""
        ts = self.samples_t
        if not ts:
            return None
        Ts = self.samples_raw if raw else self.samples_T
        if len(Ts) != len(ts):
            return None
        i = bisect.bisect_left(ts, t_ns)
        if i < len(ts) and ts[i] == t_ns:
            return Ts[i]
        if i == 0:
            return None
        if i == len(ts):
            dt_s = seconds(t_ns - ts[-1])
            if dt_s > max_extrap_s:
                return None
            if len(ts) < 2:
                return Ts[-1] if dt_s <= 0.05 else None
            span = ts[-1] - ts[-2]
            if seconds(span) > max_gap_s:
                return None
            return interpolate_T(Ts[-2], Ts[-1], (t_ns - ts[-2]) / span)
        span = ts[i] - ts[i - 1]
        if seconds(span) > max_gap_s:
            return None
        return interpolate_T(Ts[i - 1], Ts[i], (t_ns - ts[i - 1]) / span)


@dataclass
class _Keyframe:
    t_ns: int
    piece: int
    T_odom_body: np.ndarray
    cov_ros: np.ndarray | None  # the source's covariance of this sample
    cov_sum_ros: np.ndarray | None = None  # sum of the per-sample covariances since the previous keyframe
    fixed_T_enu: np.ndarray | None = None  # for keyframes that never entered the graph


class GlobalEstimator:
    """Global (ENU) pose estimator over a local odometry source and GNSS fixes.

    Public state: ``mode``, ``enu_origin_lla``, ``decisions`` (every fix, in order; decisions
    made while INITIALIZING are provisional and revised by the first alignment), ``mode_history``,
    ``skipped`` (counted bad inputs by reason), ``collapses`` (odometry failures detected),
    ``update_times_s`` (wall time of every graph update).
    """

    def __init__(self, config: GlobalFusionConfig, calibration: Calibration) -> None:
        self.config = config
        self.calibration = calibration
        self._fusion = config.fusion
        self._lever = np.asarray(calibration.p_body_gnss_m, dtype=float).reshape(3)
        self._gate = GnssGate(config.gating)
        self._fail = FailureDetector(config.failure)
        self._phi = PhiTracker(config.failure.recovery_s)
        self._psi = PsiTracker(config.gnss_timeout_s, config.psi_recover_fixes)
        self._modes = ModeManager()
        self._graph = PoseGraph(
            config.smoother_lag_s,
            config.relinearize_threshold,
            keep_all=self._fusion == "batch",
            relinearize_skip=config.relinearize_skip,
            factorization=config.factorization,
        )
        cc = config.calibration
        # online GNSS time offset / lever arm (issue 6): in the adaptive and batch estimators; the
        # 'always' baseline stays VINS-Fusion-like. Both flags off: the code path of issue 3.
        self._rates_cache: tuple | None = None
        self._calib = (
            OnlineCalibration(cc, self._lever, self._graph)
            if (cc.estimate_time_offset or cc.estimate_lever_arm or cc.estimate_odom_scale)
            and self._fusion in ("adaptive", "batch")
            else None
        )
        self._scale_in_graph = self._calib is not None and self._calib.est_scale
        self.enu_origin_lla: tuple[float, float, float] | None = None
        self.skipped: Counter[str] = Counter()
        self.decisions: list[GnssDecision] = []
        self._aligned = False
        self._pieces: list[_Piece] = []
        self._piece: _Piece | None = None
        self._kfs: list[_Keyframe] = []
        self._pending_gnss: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []
        self._init_pairs: list[tuple[int, np.ndarray, np.ndarray, float, np.ndarray]] = []
        # samples for the smoothed trajectory: (t_ns, keyframe index or -1, T_odom_body or T_enu_body)
        self._out_t: list[int] = []
        self._out_kf: list[int] = []
        self._out_T: list[np.ndarray] = []
        self._last_odom: OdometrySample | None = None
        self._last_fix_t: int | None = None
        self._last_out: GlobalPose | None = None
        self._last_odom_out_ns: int | None = None  # stamp of the last output made with an odometry sample
        self._last_cov: np.ndarray | None = None
        self._kf_since_cov = 0
        self._gnss_track: deque[tuple[int, np.ndarray, float, np.ndarray]] = deque(
            maxlen=64
        )  # accepted (t, p_ant, sigma, cov)
        self._last_good: tuple[int, np.ndarray, np.ndarray] | None = None  # last fused (t, T_enu_body, v_enu)
        self._imu_f_sum = np.zeros(3)
        self._imu_n = 0
        self._imu_moving = False
        self._R_level_odom: np.ndarray | None = None
        self._batch_cache: dict[int, np.ndarray] | None = None
        self.time_to_first_pose_ns: int | None = None
        self._t_first_ns: int | None = None
        self._mode_reason = ""
        self._reject_run: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []  # chi2 rejections in a row
        self.reanchors = 0
        # chi2-refused fixes to test again once the estimate has re-converged (_regate_in_hindsight):
        # (index in decisions, t_ns, p_enu, cov, piece id)
        self._hindsight: deque[tuple[int, int, np.ndarray, np.ndarray, int]] = deque()
        self._accepted_run = 0  # fixes accepted since the last chi2 refusal
        self.hindsight_accepted = 0

    # ================================================================== public API
    @property
    def mode(self) -> FusionMode:
        """Current fusion mode."""
        return self._modes.mode

    @property
    def mode_history(self) -> list[ModeChange]:
        return list(self._modes.history)

    @property
    def collapses(self) -> int:
        """Odometry collapses detected so far (failure flags, resets, jumps)."""
        return self._fail.collapses

    @property
    def update_times_s(self) -> list[float]:
        return self._graph.update_times_s

    @property
    def solver_failures(self) -> int:
        """Graph updates that threw (the smoother was rebuilt each time)."""
        return self._graph.failures

    @property
    def calibration_estimate(self) -> GnssCalibrationEstimate | None:
        """Latest online estimate of the GNSS time offset and lever arm (None: not estimated / not yet)."""
        return self._calib.latest if self._calib is not None else None

    @property
    def calibration_history(self) -> list[GnssCalibrationEstimate]:
        """Estimates with their marginal std, one every ``calibration.report_every_s`` of log time."""
        return list(self._calib.history) if self._calib is not None else []

    def drain_mode_changes(self) -> list[ModeChange]:
        """Mode changes since the last call."""
        return self._modes.drain()

    def set_config(self, config: GlobalFusionConfig) -> None:
        """Replace thresholds live; they apply from the next measurement.

        ``fusion`` and ``smoother_lag_s`` are structural and only apply to a new estimator
        (re-fusion); a change of them here is ignored with a warning.
        """
        if config.fusion != self._fusion or config.smoother_lag_s != self.config.smoother_lag_s:
            log.warning("set_config: fusion/smoother_lag_s changes apply on re-fusion only")
        if config.calibration != self.config.calibration:
            log.warning("set_config: global_fusion.calibration changes apply on re-fusion only")
        self.config = config
        self._gate.config = config.gating
        self._fail.config = config.failure
        self._phi.recovery_s = config.failure.recovery_s
        self._psi.timeout_s = config.gnss_timeout_s
        self._psi.recover_fixes = config.psi_recover_fixes

    def feed_imu(self, s: ImuSample) -> None:
        """Static accelerometer mean at the start (roll/pitch of the odometry frame)."""
        if self._aligned or self._imu_moving or not self.config.use_imu_gravity:
            return
        g = np.asarray(s.gyro_radps, dtype=float)
        a = np.asarray(s.accel_mps2, dtype=float)
        if g.shape != (3,) or a.shape != (3,) or not (np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
            self.skipped["imu: non-finite or malformed sample"] += 1
            return
        if np.linalg.norm(g) > 0.05 or abs(np.linalg.norm(a) - self.calibration.gravity_mps2) > 0.5:
            if self._imu_n >= 50:
                self._imu_moving = True  # static period over: keep what we have
            else:
                self._imu_f_sum[:] = 0.0
                self._imu_n = 0
            return
        self._imu_f_sum += a
        self._imu_n += 1

    def feed_odometry(self, o: OdometrySample) -> GlobalPose | None:
        """One local pose; returns the causal global pose (None while INITIALIZING or on bad input)."""
        if not self._valid_odometry(o):
            return None
        if self._t_first_ns is None:
            self._t_first_ns = o.t_ns
        self._last_odom = o
        self._psi.tick(o.t_ns)
        reason = self._psi.reason
        if self._fusion == "always":
            check_event, check_reason = (OdomEvent.HEALTHY if self._piece else OdomEvent.FIRST), ""
        else:
            chk = self._fail.check(o)
            check_event, check_reason = chk.event, chk.reason
        if self._fusion == "gnss-only":
            self._phi.failure(o.t_ns, "odometry not used (gnss-only)")
            check_event = OdomEvent.FAILED
        if check_event == OdomEvent.FAILED:
            if self._phi.phi:
                reason = check_reason
            self._phi.failure(o.t_ns, check_reason)
            self._piece = None
        elif check_event in (OdomEvent.FIRST, OdomEvent.BREAK):
            if check_event == OdomEvent.BREAK:
                self._phi.failure(o.t_ns, check_reason)
                reason = check_reason
                log.info("odometry break at %.3f s: %s", seconds(o.t_ns), check_reason)
            self._start_piece(o)
        else:
            T_raw = o.T_odom_body
            o = self._scaled(self._piece, o)
            self._last_odom = o
            self._piece.add_sample(o.t_ns, o.T_odom_body, self.config.smoother_lag_s + 5.0, T_raw)
            self._piece.add_cov(o.cov_pose)
            if self._piece.awaiting_alignment:
                self._try_realign(self._piece, o)
            if not self._piece.awaiting_alignment:
                was = self._phi.phi
                self._phi.healthy(o.t_ns)
                if not was and self._phi.phi:
                    reason = self._phi.reason

        if self._piece is not None and self._phi.phi:
            self._advance_piece(o)
        self._update_mode(o.t_ns, reason)
        return self._output(o)

    def feed_gnss(self, fix: GnssFix) -> GnssDecision:
        """Gate one fix (every fix gets a decision with its reason) and fuse it when accepted."""
        d = self._decide(fix)
        self.decisions.append(d)
        if not self._aligned and self._piece is not None and d.accepted:
            self._try_align(fix.t_ns)
            d = self.decisions[-1]
        return d

    def smoothed_trajectory(self) -> list[tuple[int, np.ndarray]]:
        """``(t_ns, T_enu_body)`` at every output sample, from the optimised keyframes so far.

        For ``fusion: batch`` this is the offline Levenberg-Marquardt solution over the whole log.
        """
        self._graph.refresh_window()
        est = self._graph.estimates
        if self._fusion == "batch":
            if self._batch_cache is None:
                self._batch_cache = self._graph.batch_estimate()
            est = {**est, **self._batch_cache}
        out = []
        align: dict[int, np.ndarray | None] = {}  # keyframe -> T_enu_odom implied by its estimate
        for t, k, T in zip(self._out_t, self._out_kf, self._out_T):
            if k < 0:
                out.append((t, T))
                continue
            A = align.get(k, _MISSING)
            if A is _MISSING:
                kf = self._kfs[k]
                T_kf = est.get(k, kf.fixed_T_enu)
                A = None if T_kf is None else T_kf @ inv_T(kf.T_odom_body)
                align[k] = A
            if A is None:
                continue
            out.append((t, A @ T))
        return out

    def coast(self, t_ns: int) -> GlobalPose | None:
        """A GNSS-only pose at ``t_ns`` while the odometry is down and nothing else produces output.

        Poses come with odometry samples; when the source has failed and is re-initialising (a
        VIO sends nothing meanwhile) or has stopped, call this after each fix: in GNSS_ONLY mode,
        with no output for ``coast_after_s``, it returns the GNSS-track pose (position from the
        fixes, heading from their course; orientation flagged degraded), so the trajectory has no
        hole. None otherwise (streaming odometry, or no mode that allows it).
        """
        if self._modes.mode != FusionMode.GNSS_ONLY or self._fusion == "odom-only":
            return None
        if self._last_odom_out_ns is not None and seconds(t_ns - self._last_odom_out_ns) < self.config.coast_after_s:
            return None
        if self._out_t and t_ns <= self._out_t[-1]:
            return None
        T, cov = self._gnss_only_pose(t_ns)
        if T is None:
            return None
        self._record(t_ns, -1, T)
        p = self._piece
        out = GlobalPose(t_ns, T, FusionMode.GNSS_ONLY, p.id if p else -1, cov, True)
        self._last_out = out
        return out

    def finish(self) -> None:
        """Flush pending factors (call at the end of a log)."""
        if self._pending_gnss and self._piece is not None and self._piece.in_graph:
            self._flush_and_solve(self._last_odom.t_ns if self._last_odom else 0)

    # ================================================================== calibration internals
    def _td_s(self) -> float:
        """Current time-offset estimate (0 when not estimated)."""
        return self._calib.time_offset_s if self._calib is not None and self._calib.est_offset else 0.0

    def _lever_now(self) -> np.ndarray:
        """Current lever-arm estimate (the configured one when not estimated)."""
        return self._calib.lever_arm_m if self._calib is not None else self._lever

    def _body_rates(self, p: _Piece, t_ns: int, T_at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Body-frame velocity and angular rate at ``t_ns`` from finite differences of the odometry."""
        key = (p.id, t_ns, p.samples_t[-1] if p.samples_t else 0)  # the gating and the attachment of a fix ask twice
        if self._rates_cache is not None and self._rates_cache[0] == key:
            return self._rates_cache[1]
        out = self._body_rates_uncached(p, t_ns, T_at)
        self._rates_cache = (key, out)
        return out

    def _body_rates_uncached(self, p: _Piece, t_ns: int, T_at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        h = int(c.calibration.velocity_window_s * 1e9)
        gap, ex = c.gating.max_fix_to_odom_gap_s, c.max_extrapolation_s
        Ta, Tb = p.local_pose_at(t_ns - h, gap, ex), p.local_pose_at(t_ns + h, gap, ex)
        if Tb is None:
            Ta, Tb = p.local_pose_at(t_ns - 2 * h, gap, ex), T_at
        if Ta is None:
            return np.zeros(3), np.zeros(3)
        dt = 2 * h * 1e-9
        v_b = T_at[:3, :3].T @ (Tb[:3, 3] - Ta[:3, 3]) / dt
        w_b = np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(Ta[:3, :3].T @ Tb[:3, :3])), dtype=float) / dt
        return v_b, w_b

    # ================================================================== odometry internals
    def _valid_odometry(self, o: OdometrySample) -> bool:
        T = np.asarray(o.T_odom_body)
        if T.shape != (4, 4) or not math.isfinite(float(T.sum())):
            self.skipped["odometry: non-finite or malformed pose"] += 1
            return False
        R = T[:3, :3]
        if float(np.abs(R.T @ R - _I3).max()) > 1e-3:
            self.skipped["odometry: rotation not orthonormal"] += 1
            return False
        if self._last_odom is not None and o.t_ns <= self._last_odom.t_ns:
            what = "duplicate" if o.t_ns == self._last_odom.t_ns else "backwards"
            self.skipped[f"odometry: {what} stamp"] += 1
            return False
        return True

    def _scaled(self, p: _Piece, o: OdometrySample) -> OdometrySample:
        """The sample with the piece's scale correction applied to its increment."""
        raw_prev, p.raw_last = p.raw_last, o.T_odom_body
        if p.scale == 1.0 or raw_prev is None:
            if p.scale == 1.0 and raw_prev is not None and p.samples_T and p.samples_T[-1] is raw_prev:
                return o
        inc = relative_T(raw_prev, o.T_odom_body) if raw_prev is not None else np.eye(4)
        inc[:3, 3] *= p.scale
        return dataclasses.replace(o, T_odom_body=p.samples_T[-1] @ inc)

    def _update_scale(self, p: _Piece) -> None:
        """Residual odometry scale from the GNSS track (weighted 2-D similarity fit over a window)."""
        c = self.config
        t_end = p.scale_pairs[-1][0]
        pairs = [q for q in p.scale_pairs if seconds(t_end - q[0]) <= c.scale_window_s]
        p.scale_pairs = pairs
        if len(pairs) < 20:
            return
        a = np.array([q[1][:2] for q in pairs])
        b = np.array([q[2][:2] for q in pairs])
        w = 1.0 / np.maximum(np.array([q[3] for q in pairs]), 0.1) ** 2
        wn = w / w.sum()
        A = a - wn @ a
        B = b - wn @ b
        var_a = float(np.sum(wn * np.sum(A * A, axis=1)))
        if math.sqrt(var_a) < c.scale_min_distance_m / 3.0:
            return
        num = float(np.sum(wn * (B[:, 1] * A[:, 0] - B[:, 0] * A[:, 1])))
        den = float(np.sum(wn * (B[:, 0] * A[:, 0] + B[:, 1] * A[:, 1])))
        s_abs = math.hypot(num, den) / var_a  # raw odometry -> ENU scale over the window
        s_abs = min(max(s_abs, 0.8), 1.25)
        p.scale += 0.5 * (s_abs - p.scale)  # low-pass: fits on overlapping windows

    def _start_piece(self, o: OdometrySample) -> None:
        p = _Piece(len(self._pieces), o.segment_id, o.t_ns)
        p.raw_last = o.T_odom_body
        p.add_sample(o.t_ns, o.T_odom_body, self.config.smoother_lag_s + 5.0)
        self._pieces.append(p)
        self._piece = p
        self._pending_gnss.clear()
        if not self._aligned:
            self._init_pairs.clear()

    def _advance_piece(self, o: OdometrySample) -> None:
        """Keyframe selection, graph growth and solving for the current (usable) piece."""
        p = self._piece
        if self._aligned and not p.in_graph:
            self._anchor_piece(p, o)
            return
        if not p.kfs:
            self._add_keyframe(p, o)
            return
        last = self._kfs[p.kfs[-1]]
        rel = relative_T(last.T_odom_body, o.T_odom_body)
        c = self.config
        if (
            seconds(o.t_ns - last.t_ns) >= c.keyframe_interval_s
            or np.linalg.norm(rel[:3, 3]) >= c.keyframe_distance_m
            or math.degrees(rotation_angle_rad(rel[:3, :3])) >= c.keyframe_rotation_deg
        ):
            self._add_keyframe(p, o)
        elif not self._aligned:
            self._try_align(o.t_ns)

    def _add_keyframe(self, p: _Piece, o: OdometrySample) -> None:
        idx = len(self._kfs)
        kf = _Keyframe(o.t_ns, p.id, o.T_odom_body, o.cov_pose, p.take_cov())
        prev = p.kfs[-1] if p.kfs else None
        self._kfs.append(kf)
        p.kfs.append(idx)
        if not p.in_graph:
            if not self._aligned:
                self._try_align(o.t_ns)
            return
        T_init = p.T_enu_odom @ o.T_odom_body
        self._graph.add_node(idx, seconds(o.t_ns), T_init)
        if prev is not None:
            self._add_between(prev, idx)
        self._flush_and_solve(o.t_ns)

    def _between_cov(self, i: int, j: int) -> np.ndarray:
        """Relative-pose covariance (Pose3 tangent order) of keyframes i -> j.

        From the source's covariance when it has one (``odom_covariance``), plus the per-metre
        terms ``odom_sigma_*_per_m`` for what sources do not report (scale error); otherwise the
        configured floors plus the per-metre terms. While the odometry scale is a state of the
        graph (``calibration.estimate_odom_scale``) the translation per-metre term is left out of
        the source's covariance: it stood for that scale error, and counted twice it let the track
        bend to the fixes (with 3 cm fixes it doubled the time-offset and lever-arm stds).
        """
        a, b = self._kfs[i], self._kfs[j]
        rel = relative_T(a.T_odom_body, b.T_odom_body)
        c = self.config
        dist = float(np.linalg.norm(rel[:3, 3]))
        st_m = c.odom_sigma_translation_per_m * dist
        sr_m = c.odom_sigma_rotation_rad_per_m * dist
        ft, fr = c.odom_min_sigma_translation_m, c.odom_min_sigma_rotation_rad
        st_src = 0.0 if self._scale_in_graph else st_m  # on a source covariance
        extra = np.diag([sr_m * sr_m + fr * fr] * 3 + [st_src * st_src + ft * ft] * 3)
        mode = c.odom_covariance
        if mode in ("auto", "absolute") and a.cov_ros is not None and b.cov_ros is not None:
            # a growing (dead-reckoning) covariance: the increment's covariance is the difference,
            # expressed in the odometry frame; the factor's tangent is in body i
            d = ros_to_tangent_cov(np.asarray(b.cov_ros) - np.asarray(a.cov_ros))
            Ra = a.T_odom_body[:3, :3]
            G = np.zeros((6, 6))
            G[:3, :3] = Ra.T
            G[3:, 3:] = Ra.T
            d = G @ d @ G.T
            d = 0.5 * (d + d.T)
            if is_pd(d):
                return d + extra
        if mode in ("auto", "per-step") and b.cov_sum_ros is not None:
            # per-sample covariances of each pose relative to the previous one: they add up
            d = ros_to_tangent_cov(b.cov_sum_ros)
            d = 0.5 * (d + d.T)
            if is_pd(d):
                return d + extra
        st = math.hypot(c.odom_sigma_translation_m, st_m)
        sr = math.hypot(c.odom_sigma_rotation_rad, sr_m)
        return np.diag([sr * sr] * 3 + [st * st] * 3)

    def _add_between(self, i: int, j: int) -> None:
        a, b = self._kfs[i], self._kfs[j]
        T_i_j, cov = relative_T(a.T_odom_body, b.T_odom_body), self._between_cov(i, j)
        if self._scale_in_graph:  # with the piece's odometry scale error (calibration.estimate_odom_scale)
            self._calib.add_between(i, j, a.piece, seconds(b.t_ns), T_i_j, cov)
        else:
            self._graph.add_between(i, j, T_i_j, cov)

    def _flush_and_solve(self, t_ns: int) -> None:
        if self._calib is not None:
            self._calib.ensure_keys(seconds(t_ns))
        for k, p_enu, lever_k, cov, *calib in self._pending_gnss:
            if not self._graph.in_window(k):
                self.skipped["gnss: keyframe already marginalised"] += 1
            elif calib:
                T_rel, v_b, w_b, t0 = calib[0]
                self._calib.add_gnss(k, self._kfs[k].t_ns * 1e-9, p_enu, cov, self.config.huber_k, T_rel, v_b, w_b, t0)
            else:
                self._graph.add_gnss(k, p_enu, lever_k, cov, self.config.huber_k)
        self._pending_gnss.clear()
        self._graph.update(seconds(t_ns))
        if self._calib is not None:
            self._calib.after_update(t_ns)
        self._batch_cache = None
        p = self._piece
        newest = p.kfs[-1]
        T = self._graph.refresh(newest)
        p.T_enu_odom = T @ inv_T(self._kfs[newest].T_odom_body)
        self._kf_since_cov += 1
        if self._last_cov is None or self._kf_since_cov >= self.config.covariance_every_n_keyframes:
            cov = self._graph.marginal_covariance(newest)
            if cov is not None:
                self._last_cov = cov
            self._kf_since_cov = 0

    def _anchor_piece(self, p: _Piece, o: OdometrySample, given: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Put a new piece into the graph from its first sample, re-anchored by GNSS.

        The first keyframe gets a loose prior from continuity: the last fused pose before the
        break, moved on with its velocity over the gap; sigmas grow with the gap. The keyframes
        of the piece so far and the fixes accepted since its start are added at once, so the GNSS
        factors pull the piece into place. ``given`` = (T_enu_body of the first sample, 6x6 prior
        covariance) from a fresh alignment instead of continuity. After a gap longer than
        ``realign_after_gap_s`` the piece waits for that alignment (``_try_realign``).
        """
        if self._last_good is None:
            return
        c = self.config
        t_s0, T_s0 = p.samples_t[0], p.samples_T[0]
        t_g, T_g, v_g = self._last_good
        gap = max(seconds(t_s0 - t_g), 0.0)
        if given is not None:
            T0, cov = given
            gap = 0.0
            sp, sy = float(np.sqrt(cov[3, 3])), float(np.sqrt(cov[2, 2]))
        else:
            if gap > c.realign_after_gap_s and self._fusion != "always":
                # continuity says little after this long (heading from a course at low speed, a
                # failed segment's last velocity): align the new piece to the GNSS track afresh
                p.awaiting_alignment = True
                p.align_pairs = []
                self._phi.failure(o.t_ns, f"new odometry segment after a {gap:.0f} s gap: aligning it to GNSS")
                log.info("piece %d: %.1f s after the last fused pose, aligning to GNSS afresh", p.id, gap)
                return
            T0 = T_g.copy()
            T0[:3, 3] = T_g[:3, 3] + v_g * min(gap, 5.0)
            course = self._gnss_course()
            if gap > 3.0 and course is not None:
                T0[:3, :3] = level_with_yaw(T_g[:3, :3], course)
            sp = c.reanchor_sigma_m + 1.5 * gap
            sy = min(c.reanchor_sigma_yaw_rad + 0.15 * gap, 1.0)
            st = c.reanchor_sigma_tilt_rad
            cov = np.diag([st * st, st * st, sy * sy, sp * sp, sp * sp, sp * sp])
        p.T_enu_odom = T0 @ inv_T(T_s0)
        p.in_graph = True
        p.kfs = []
        p.take_cov()
        idx = len(self._kfs)
        self._kfs.append(_Keyframe(t_s0, p.id, T_s0, None))
        p.kfs.append(idx)
        self._graph.add_node(idx, seconds(t_s0), T0)
        self._graph.add_prior(idx, T0, cov)
        # keyframes over the samples since the piece started (at most every keyframe_interval_s)
        for t_k, T_k in zip(p.samples_t[1:], p.samples_T[1:]):
            if seconds(t_k - self._kfs[p.kfs[-1]].t_ns) >= c.keyframe_interval_s or t_k == o.t_ns:
                j = len(self._kfs)
                self._kfs.append(_Keyframe(t_k, p.id, T_k, None))
                self._graph.add_node(j, seconds(t_k), p.T_enu_odom @ T_k)
                self._add_between(p.kfs[-1], j)
                p.kfs.append(j)
        for t_f, p_enu, _sig, cov_f in self._gnss_track:
            if t_f >= t_s0:
                self._attach(t_f, p_enu, cov_f)
        self._gate.reset_window()
        self._flush_and_solve(o.t_ns)
        log.info("piece %d anchored at %.3f s (gap %.2f s, sigma %.1f m, %.2f rad)", p.id, seconds(t_s0), gap, sp, sy)

    # ================================================================== alignment
    def _try_align(self, t_ns: int) -> None:
        c = self.config
        p = self._piece
        pairs = self._init_pairs
        if p is None or len(pairs) < c.align_min_fixes or self.enu_origin_lla is None:
            return
        if self._fusion == "gnss-only":
            return
        p_odom = np.array([q[1] for q in pairs])
        extent = self._extent_m(p_odom)
        if extent < c.align_min_distance_m:
            return
        R_lv = None
        if c.use_imu_gravity and self._imu_n >= 50 and p.samples_T:
            R_lv = tilt_from_gravity(self._imu_f_sum / self._imu_n, p.samples_T[0][:3, :3])
        fit = self._fit_track(p_odom, [q[2] for q in pairs], [q[3] for q in pairs], R_lv)
        if fit is None:
            return
        self._aligned = True
        self._mode_reason = (
            f"aligned to ENU from {int(fit.inliers.sum())}/{len(pairs)} fixes over "
            f"{extent:.0f} m (yaw sigma {math.degrees(fit.yaw_sigma_rad):.2f} deg)"
        )
        self._R_level_odom = R_lv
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
        t_min = t_ns - int(0.9 * c.smoother_lag_s * 1e9)
        first_graph = prev = None
        for k in p.kfs:
            kf = self._kfs[k]
            if kf.t_ns < t_min:
                kf.fixed_T_enu = A @ kf.T_odom_body
                continue
            self._graph.add_node(k, seconds(kf.t_ns), A @ kf.T_odom_body)
            if first_graph is None:
                first_graph = k
                sy = max(fit.yaw_sigma_rad * 3.0, 0.05)
                cov = np.diag([0.05**2, 0.05**2, sy * sy, 10.0**2, 10.0**2, 10.0**2])
                self._graph.add_prior(k, A @ kf.T_odom_body, cov)
            else:
                self._add_between(prev, k)
            prev = k
        p.kfs = [k for k in p.kfs if self._kfs[k].fixed_T_enu is None]
        for (di, _p_odom_ant, p_enu, _sig, cov_fix), ok in zip(pairs, fit.inliers):
            d = self.decisions[di]
            if not ok:
                self.decisions[di] = GnssDecision(
                    d.t_ns,
                    d.p_enu_m,
                    d.sigma_rms_m,
                    d.chi2_stat,
                    d.chi2_threshold,
                    False,
                    "outlier of the initial alignment",
                )
                continue
            if self._fusion != "odom-only":
                self._attach(d.t_ns, p_enu, cov_fix)
        self._init_pairs = []
        if p.kfs:
            self._flush_and_solve(t_ns)

    @staticmethod
    def _extent_m(p_odom: np.ndarray) -> float:
        """Horizontal reach of an odometry track from its first point (m)."""
        return float(np.max(np.linalg.norm(p_odom[:, :2] - p_odom[0, :2], axis=1)))

    def _fit_track(self, p_odom: np.ndarray, p_enu: list, sigma_m: list, R_level_odom: np.ndarray | None):
        """Robust odometry -> ENU fit of a GNSS track (``fit_alignment``); None when too few inliers.
        Each fix counts with at least ``align_min_sigma_m``: with a precise receiver (RTK, a few cm)
        the odometry's drift and the calibration's error are the larger part of the residual, and
        fixes weighted by their own sigma alone were nearly all outliers (no alignment, ever)."""
        sig = np.maximum(np.array(sigma_m, dtype=float), self.config.align_min_sigma_m)
        fit = fit_alignment(p_odom, np.array(p_enu), sig, R_level_odom)
        if fit.inliers.sum() < self.config.align_min_fixes or fit.inliers.mean() < 0.6:
            return None
        return fit

    def _try_realign(self, p: _Piece, o: OdometrySample) -> None:
        """Align a piece that started after a long gap to the GNSS track, like the first alignment
        (robust yaw + translation fit over ``align_min_distance_m``; the odometry frame taken as
        level, as our VIO's and the simulator's are), then anchor it with that prior."""
        c = self.config
        pairs = p.align_pairs
        if len(pairs) < c.align_min_fixes:
            return
        p_odom = np.array([q[0] for q in pairs])
        extent = self._extent_m(p_odom)
        if extent < c.align_min_distance_m:
            return
        fit = self._fit_track(p_odom, [q[1] for q in pairs], [q[2] for q in pairs], None)
        if fit is None:
            return
        p.awaiting_alignment = False
        p.align_pairs = []
        T0 = fit.T_enu_odom @ p.samples_T[0]
        sy = max(fit.yaw_sigma_rad * 3.0, 0.05)
        st = c.reanchor_sigma_tilt_rad
        cov = np.diag([st * st, st * st, sy * sy, 3.0**2, 3.0**2, 3.0**2])
        self._mode_reason = (
            f"new segment aligned to ENU from {int(fit.inliers.sum())}/{len(pairs)} fixes over "
            f"{extent:.0f} m (yaw sigma {math.degrees(fit.yaw_sigma_rad):.2f} deg)"
        )
        self._anchor_piece(p, o, given=(T0, cov))

    # ================================================================== GNSS internals
    def _decide(self, fix: GnssFix) -> GnssDecision:
        t = fix.t_ns
        nan3 = np.full(3, _NAN)

        def reject(reason: str, p=nan3, sig=_NAN, stat=_NAN, thr=_NAN, count=True) -> GnssDecision:
            if count:
                self.skipped[f"gnss: {reason}"] += 1
            self._psi.fix(t, False, reason)
            self._update_mode(t, self._psi.reason)
            return GnssDecision(t, p, sig, stat, thr, False, reason)

        if not all(math.isfinite(v) for v in (fix.lat_deg, fix.lon_deg, fix.alt_m)) or abs(fix.lat_deg) > 90:
            return reject("bad coordinates (NaN, infinite or out of range)")
        if self._last_fix_t is not None and t <= self._last_fix_t:
            return reject("duplicate stamp" if t == self._last_fix_t else "backwards stamp")
        self._last_fix_t = t
        chk = sanitize_covariance(fix, self.config.gating.default_sigma_m)
        if chk.replaced_reason:
            self.skipped[f"gnss: {chk.replaced_reason}: default covariance used"] += 1
        cov = chk.cov_enu_m2
        gate_reason = None if self._fusion == "always" else self._gate.check_status_and_sigma(fix, chk)
        if self._fusion == "always" and int(fix.status) < 0:
            gate_reason = f"invalid status {int(fix.status)}"
        if self.enu_origin_lla is None:
            if gate_reason is not None:
                return reject(gate_reason, sig=chk.sigma_rms_m, count=False)
            self.enu_origin_lla = (float(fix.lat_deg), float(fix.lon_deg), float(fix.alt_m))
        e, n, u = pymap3d.geodetic2enu(fix.lat_deg, fix.lon_deg, fix.alt_m, *self.enu_origin_lla)
        p_enu = np.array([e, n, u], dtype=float)
        if gate_reason is not None:
            return reject(gate_reason, p_enu, chk.sigma_rms_m, count=False)

        # ---- prediction and chi-square (Eq. 23) ----
        stat, thr = _NAN, _NAN
        pred = self._predict_antenna(t)
        if pred is not None:
            p_pred, P_pred, T_local = pred
            S = cov + (P_pred if self.config.gating.use_prediction_covariance else 0.0)
            own = mahalanobis_sq(p_enu - p_pred, S)
            E, thr, ok = self._gate.window_test(own)
            self._gate.record(own)
            if not ok and self._fusion not in ("always", "gnss-only"):
                self._reject_run.append((t, p_enu - p_pred, p_enu, cov))
                self._accepted_run = 0
                if (
                    self.config.gating.hindsight_regate
                    and self._phi.phi
                    and self._piece is not None
                    and self._piece.in_graph
                ):
                    self._hindsight.append((len(self.decisions), t, p_enu, cov, self._piece.id))
                    lag_ns = int(self.config.smoother_lag_s * 1e9)  # older ones cannot be fused any more
                    while self._hindsight and t - self._hindsight[0][1] > lag_ns:
                        self._hindsight.popleft()
                if self._stuck():
                    self._reanchor_from_gnss(t)
                return reject(f"chi2 {E:.1f} > {thr:.1f}", p_enu, chk.sigma_rms_m, E, thr, count=False)
            stat = E
        self._reject_run.clear()
        if self._fusion == "odom-only" and self._aligned:
            self._psi.fix(t, False, "GNSS fusion disabled (odom-only)")
            self._update_mode(t, self._psi.reason)
            return GnssDecision(t, p_enu, chk.sigma_rms_m, stat, thr, False, "GNSS fusion disabled (odom-only)")

        # ---- accepted: tie to the trajectory at its own stamp ----
        reason = "accepted"
        piece = self._piece
        if not self._aligned and self._fusion != "gnss-only":
            T_local = (
                piece.local_pose_at(t, self.config.gating.max_fix_to_odom_gap_s, self.config.max_extrapolation_s)
                if piece
                else None
            )
            if T_local is None:
                return reject("no odometry near the fix time (initialising)", p_enu, chk.sigma_rms_m)
            p_odom_ant = T_local[:3, :3] @ self._lever + T_local[:3, 3]
            self._init_pairs.append((len(self.decisions), p_odom_ant, p_enu, chk.sigma_rms_m, cov))
            reason = "accepted (provisional: initialising)"
        elif piece is not None and piece.awaiting_alignment:
            T_local = piece.local_pose_at(t, self.config.gating.max_fix_to_odom_gap_s, self.config.max_extrapolation_s)
            if T_local is not None:
                piece.align_pairs.append((T_local[:3, :3] @ self._lever + T_local[:3, 3], p_enu, chk.sigma_rms_m))
        elif self._phi.phi and piece is not None and piece.in_graph:
            if not self._attach(t, p_enu, cov):
                return reject("no odometry keyframe near the fix time", p_enu, chk.sigma_rms_m, stat, thr)
            self._accepted_run += 1
            if self._hindsight and self._accepted_run % self.config.gating.hindsight_after_fixes == 0:
                self._regate_in_hindsight()
            if self.config.estimate_odom_scale and self._fusion != "always" and not self._scale_in_graph:
                t_true = t - int(round(self._td_s() * 1e9)) if self._calib is not None else t
                T_loc = piece.local_pose_at(
                    t_true, self.config.gating.max_fix_to_odom_gap_s, self.config.max_extrapolation_s, raw=True
                )
                if T_loc is not None:
                    L = self._lever_now()
                    piece.scale_pairs.append((t, T_loc[:3, :3] @ L + T_loc[:3, 3], p_enu, chk.sigma_rms_m))
                    piece.scale_count += 1
                    if piece.scale_count % 50 == 0:  # every 50 accepted fixes (the fit costs ~1 ms)
                        self._update_scale(piece)
        self._gnss_track.append((t, p_enu, chk.sigma_rms_m, cov))
        if self._fusion == "gnss-only" and not self._aligned:
            self._aligned = True
        self._psi.fix(t, True, reason)
        self._update_mode(t, self._psi.reason)
        return GnssDecision(t, p_enu, chk.sigma_rms_m, stat, thr, True, reason)

    def _stuck(self) -> bool:
        """GNSS has disagreed with the estimate for ``reanchor_after_s``, consistently: we are wrong."""
        run = self._reject_run
        c = self.config
        if not run or seconds(run[-1][0] - run[0][0]) < c.reanchor_after_s or len(run) < 10:
            return False
        if not (self._phi.phi and self._piece is not None and self._piece.in_graph):
            return False
        recent = np.array([r[1] for r in run if seconds(run[-1][0] - r[0]) <= 3.0])
        spread = float(np.sqrt(np.mean(np.sum((recent - recent.mean(axis=0)) ** 2, axis=1))))
        sigma = float(np.sqrt(np.mean([np.trace(r[3]) for r in run[-len(recent) :]])))
        return spread <= 2.0 * sigma

    def _reanchor_from_gnss(self, t_ns: int) -> None:
        """Restart the current piece under a loose prior shifted onto the rejected-but-consistent fixes."""
        old = self._piece
        recent = [r for r in self._reject_run if seconds(self._reject_run[-1][0] - r[0]) <= 3.0]
        offset = np.mean([r[1] for r in recent], axis=0)
        t_from = recent[0][0] - int(0.2e9)
        i0 = max(bisect.bisect_left(old.samples_t, t_from) - 1, 0)
        p = _Piece(len(self._pieces), old.source_segment, old.samples_t[i0])
        p.samples_t = old.samples_t[i0:]
        p.samples_T = old.samples_T[i0:]
        p.samples_raw = old.samples_raw[i0:]
        p.scale, p.raw_last = old.scale, old.raw_last
        self._pieces.append(p)
        self._piece = p
        T_g = old.T_enu_odom @ p.samples_T[0]
        T_g = T_g.copy()
        T_g[:3, 3] += offset
        self._last_good = (p.samples_t[0], T_g, np.zeros(3))
        self._anchor_piece(p, self._last_odom)
        for t_f, _r, p_enu, cov_f in recent:
            self._attach(t_f, p_enu, cov_f)
        self._flush_and_solve(self._last_odom.t_ns)
        self._reject_run.clear()
        self.reanchors += 1
        self._mode_reason = (
            f"GNSS disagreed consistently for {self.config.reanchor_after_s:.0f} s: re-anchored "
            f"by {np.linalg.norm(offset):.1f} m"
        )
        log.info("re-anchored piece %d to GNSS at %.3f s (offset %.1f m)", p.id, seconds(t_ns), np.linalg.norm(offset))

    def _fix_keyframe(self, t_ns: int) -> tuple[int, np.ndarray, np.ndarray, int, float] | None:
        """(keyframe k, T_k_fix, T_odom_fix, true time, t_d used) for a fix stamped ``t_ns``: the
        nearest keyframe of the current piece at or before the fix's true time (stamp - t_d)."""
        p = self._piece
        if p is None or not p.kfs:
            return None
        t0 = self._td_s()
        t_true = t_ns - int(round(t0 * 1e9)) if self._calib is not None else t_ns  # propagated with the current t_d
        T_fix = p.local_pose_at(t_true, self.config.gating.max_fix_to_odom_gap_s, self.config.max_extrapolation_s)
        if T_fix is None:
            return None
        tail = p.kfs[-256:]
        j = len(tail) - 1
        while j > 0 and self._kfs[tail[j]].t_ns > t_true:
            j -= 1
        k = tail[j]
        return k, relative_T(self._kfs[k].T_odom_body, T_fix), T_fix, t_true, t0

    def _regate_in_hindsight(self) -> None:
        """Test the chi2-refused fixes again against the estimate as it is now.

        After an outlier burst (multipath) the prediction can be off by more than the gate allows,
        so clean fixes after it are refused too until the window statistic recovers. Once
        ``hindsight_after_fixes`` fixes have been accepted since the last chi-square refusal, each refused fix whose
        keyframe is still in the smoother's window gets its statistic again, against the current
        estimate of its keyframe moved to its time, and is fused (its decision becomes "accepted in
        hindsight") when it passes the gate's own two tests in hindsight: alone (3 dof) and over at
        least one run of up to ``chi2_window`` consecutive refused fixes that contains it (3 dof
        each, as Eq. 23). The window keeps a burst out whose fixes report a covariance large
        enough for each to pass alone (urban_canyon: 8-11 m off with a 4.5 m sigma); a clean fix
        right after a burst has a run of clean ones after it. The others are kept for the next
        test until their keyframe leaves the window. The causal output already given is not
        changed; the smoothed trajectory and everything after are.
        """
        gate = self.config.gating
        piece = self._piece
        L = self._lever_now() if self._calib is not None else self._lever
        items, stats = [], []
        for item in self._hindsight:
            i_dec, t_f, p_enu, cov, piece_id = item
            if piece is None or piece_id != piece.id:
                continue
            fk = self._fix_keyframe(t_f)
            if fk is None or not self._graph.in_window(fk[0]) or fk[0] not in self._graph.estimates:
                continue
            T = self._graph.estimates[fk[0]] @ fk[1]
            P = self._antenna_cov(T[:3, :3], L)
            items.append(item)
            stats.append(mahalanobis_sq(p_enu - (T[:3, :3] @ L + T[:3, 3]), cov if P is None else cov + P))
        keep: deque = deque()
        p = gate.chi2_window
        thr = [chi2_threshold(gate.chi2_confidence, 3 * n) for n in range(1, p + 1)]  # by run length
        for j, item in enumerate(items):
            # every run of up to p consecutive refused fixes that contains j (shorter at the ends)
            wins = [stats[a : a + p] for a in range(max(0, j - p + 1), j + 1)]
            if stats[j] > thr[0] or not any(sum(w) <= thr[len(w) - 1] for w in wins):
                keep.append(item)
                continue
            if not self._attach(item[1], item[2], item[3], note_motion=False):
                continue
            d = self.decisions[item[0]]
            self.decisions[item[0]] = dataclasses.replace(
                d, accepted=True, reason=f"accepted in hindsight ({d.reason})"
            )
            self.hindsight_accepted += 1
        self._hindsight = keep

    def _attach(self, t_ns: int, p_enu: np.ndarray, cov: np.ndarray, note_motion: bool = True) -> bool:
        """Queue a GNSS factor on the nearest earlier keyframe with the lever arm moved to it."""
        fk = self._fix_keyframe(t_ns)
        if fk is None:
            return False
        k, T_rel, T_fix, t_true, t0 = fk
        p = self._piece
        if self._calib is None:
            lever_k = T_rel[:3, :3] @ self._lever + T_rel[:3, 3]
            self._pending_gnss.append((k, p_enu, lever_k, cov))
            return True
        v_b, w_b = self._body_rates(p, t_true, T_fix)
        lever_k = T_rel[:3, :3] @ self._lever_now() + T_rel[:3, 3]
        self._pending_gnss.append((k, p_enu, lever_k, cov, (T_rel, v_b, w_b, t0)))
        if note_motion:
            self._calib.note_motion(seconds(t_ns), float(np.linalg.norm(v_b)), yaw_of(T_fix[:3, :3]))
        return True

    def _antenna_cov(self, R_enu_body: np.ndarray, lever_body_m: np.ndarray) -> np.ndarray | None:
        """The newest keyframe's marginal covariance moved to the antenna (ENU, m^2); None before the first."""
        if self._last_cov is None:
            return None
        J = antenna_jacobian(R_enu_body, lever_body_m)
        return J @ self._last_cov @ J.T

    def _predict_antenna(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
        """Predicted antenna ENU position at ``t_ns`` and its covariance (None: no prediction)."""
        p = self._piece
        c = self.config
        if self._aligned and self._phi.phi and p is not None and p.T_enu_odom is not None and self._calib is not None:
            return self._predict_antenna_calibrated(p, t_ns)
        if self._aligned and self._phi.phi and p is not None and p.T_enu_odom is not None:
            T_local = p.local_pose_at(t_ns, c.gating.max_fix_to_odom_gap_s, c.max_extrapolation_s)
            if T_local is not None:
                T = p.T_enu_odom @ T_local
                p_ant = T[:3, :3] @ self._lever + T[:3, 3]
                P = self._antenna_cov(T[:3, :3], self._lever)
                return p_ant, np.eye(3) * 25.0 if P is None else P, T_local
        if self._gnss_track and (not self._phi.phi or self._fusion == "gnss-only"):
            t0, p0, s0, _ = self._gnss_track[-1]
            dt = seconds(t_ns - t0)
            v = self._gnss_velocity()
            p_ant = p0 + (v if v is not None else 0.0) * dt
            # velocity from two fixes >= 1.5 s apart: its noise ~ 1.4 sigma / 1.5 s; plus 3 m/s^2
            s = s0 + (s0 + 3.0 * dt) * dt + (0.0 if v is not None else 15.0 * dt)
            return p_ant, np.eye(3) * s * s, None
        return None

    def _predict_antenna_calibrated(
        self, p: _Piece, t_ns: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
        """Antenna at the fix's true time (stamp - t_d) with the estimated lever arm; the covariance
        includes the uncertainty of both (so an unconverged offset does not reject fixes at speed)."""
        c = self.config
        cal = self._calib
        t_true = t_ns - int(round(self._td_s() * 1e9))
        T_local = p.local_pose_at(t_true, c.gating.max_fix_to_odom_gap_s, c.max_extrapolation_s)
        if T_local is None:
            return None
        T = p.T_enu_odom @ T_local
        L = self._lever_now()
        p_ant = T[:3, :3] @ L + T[:3, 3]
        P = self._antenna_cov(T[:3, :3], L)
        P = np.eye(3) * 25.0 if P is None else P
        R = T[:3, :3]
        if cal.est_lever:
            P = P + R @ np.diag(cal.lever_arm_sigma_m**2) @ R.T
        if cal.est_offset:
            v_b, w_b = self._body_rates(p, t_true, T_local)
            j = R @ (v_b + cross3(w_b, L))
            P = P + np.outer(j, j) * cal.time_offset_sigma_s**2
        return p_ant, P, T_local

    def _gnss_velocity(self) -> np.ndarray | None:
        tr = self._gnss_track
        if len(tr) < 2:
            return None
        t1, p1 = tr[-1][0], tr[-1][1]
        for t0, p0, *_ in reversed(list(tr)[:-1]):
            dt = seconds(t1 - t0)
            if dt >= 1.5:
                return (p1 - p0) / dt if dt <= 4.0 else None
        return None

    def _gnss_course(self) -> float | None:
        """Heading of the GNSS track (rad) when the vehicle moves fast enough for it to be reliable."""
        v = self._gnss_velocity()
        if v is None or np.linalg.norm(v[:2]) < max(self.config.min_course_speed_mps, 3.0):
            return None
        return math.atan2(v[1], v[0])

    # ================================================================== output
    def _update_mode(self, t_ns: int, reason: str) -> None:
        if self._mode_reason:
            reason, self._mode_reason = self._mode_reason, ""
        phi = self._phi.phi if self._fusion != "gnss-only" else 0
        psi = self._psi.psi if self._fusion != "odom-only" or not self._aligned else 0
        self._modes.update(t_ns, self._aligned, phi, psi, reason)

    def _output(self, o: OdometrySample) -> GlobalPose | None:
        mode = self._modes.mode
        p = self._piece
        out: GlobalPose | None = None
        if mode == FusionMode.INITIALIZING:
            if p is not None and p.kfs:
                k = p.kfs[-1]
                self._record(o.t_ns, k, o.T_odom_body)
            return None
        if mode in (FusionMode.FUSED, FusionMode.VIO_ONLY) and p is not None and p.T_enu_odom is not None and p.kfs:
            T = p.T_enu_odom @ o.T_odom_body
            k = p.kfs[-1]
            self._record(o.t_ns, k, o.T_odom_body)
            out = GlobalPose(o.t_ns, T, mode, p.id, self._last_cov, False)
            if self._last_good is not None and o.t_ns > self._last_good[0]:
                v = (T[:3, 3] - self._last_good[1][:3, 3]) / seconds(o.t_ns - self._last_good[0])
            else:
                v = np.zeros(3)
            self._last_good = (o.t_ns, T, v)
        else:
            T, cov = self._gnss_only_pose(o.t_ns)
            if T is None:
                return None
            self._record(o.t_ns, -1, T)
            out = GlobalPose(o.t_ns, T, mode, p.id if p else -1, cov, True)
        self._last_out = out
        self._last_odom_out_ns = o.t_ns
        if self.time_to_first_pose_ns is None and self._t_first_ns is not None:
            self.time_to_first_pose_ns = o.t_ns - self._t_first_ns
        return out

    def _record(self, t_ns: int, k: int, T: np.ndarray) -> None:
        self._out_t.append(t_ns)
        self._out_kf.append(k)
        self._out_T.append(T)

    def _gnss_only_pose(self, t_ns: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """GNSS_ONLY: position from the GNSS track, heading from its course (orientation degraded)."""
        last = self._last_out
        R = last.T_enu_body[:3, :3] if last is not None else np.eye(3)
        if not self._gnss_track or self._fusion == "odom-only":
            if last is None:
                return None, None
            return last.T_enu_body.copy(), last.cov_tangent
        t0, p0, s0, _ = self._gnss_track[-1]
        v = self._gnss_velocity()
        dt = max(seconds(t_ns - t0), 0.0)
        p_ant = p0 + (v * min(dt, 2.0) if v is not None else 0.0)
        course = self._gnss_course()
        if course is not None:
            R = level_with_yaw(R, course)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = p_ant - R @ self._lever_now()
        s = s0 + 2.0 * dt
        cov = np.diag([0.05**2, 0.05**2, 0.3**2, s * s, s * s, s * s])
        return T, cov
