"""``GraphWriter``: the one door to the pose graph, its calibration states included.

Everything that goes into the fixed-lag graph passes here: keyframe nodes and their anchoring
priors, odometry factors (with the piece's scale error when the scale is a state), GNSS factors
(queued by ``attach`` and added at the next ``solve``; with the online time offset and lever
arm when those are states; taken out again by ``unfuse``; a receiver-offset episode's through
its offset state, ``start_offset`` / ``attach_offset``), and the solve itself, after which the current piece's alignment
``T_enu_odom`` and the newest keyframe's marginal covariance are read back. The calibration
variables (``OnlineCalibration``) belong to the writer and are reached through it only.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.geometry import antenna_jacobian, cross3, yaw_of
from gvio.estimator.global_fusion.calib import GnssCalibrationEstimate
from gvio.estimator.global_fusion.calibration import OnlineCalibration
from gvio.estimator.global_fusion.graph import PoseGraph, key_of
from gvio.estimator.global_fusion.odom_noise import OdometryNoiseScale
from gvio.estimator.global_fusion.odometry import OdometryTrack, OdomPiece, between_cov
from gvio.estimator.global_fusion.records import AntennaPrediction, CalibratedTie, CheckedFix, FixTie, PendingGnss
from gvio.estimator.global_fusion.strategy import FusionStrategy
from gvio.estimator.types import seconds

_I3 = np.eye(3)


class GraphWriter:
    """The pose graph, the calibration states, the queue of GNSS factors and the readout."""

    def __init__(
        self,
        config: GlobalFusionConfig,
        strategy: FusionStrategy,
        lever_m: np.ndarray,
        odom: OdometryTrack,
        skipped: Counter[str],
    ) -> None:
        self.config = config
        self.lever_configured_m = lever_m
        self._odom = odom
        self._skipped = skipped
        # Chunked marginalisation, the looser translation threshold and the partial
        # back-substitution assume a consistent graph. Without failure handling ('always')
        # odometry resets and jumps are chained as if continuous, the relative translations sit
        # metres off their measurements, and the between factors' rotation Jacobians move with
        # them: there (urban_canyon seed 1) the first two took the causal RMSE from 12.6 to
        # 18.3 m, the third moved seed 2's from 14.1 to 13.2 m, so that baseline keeps gtsam's.
        consistent = strategy.detects_failures
        self.graph = PoseGraph(
            config.smoother_lag_s,
            config.relinearize_threshold,
            keep_all=strategy.batch,
            relinearize_skip=config.relinearize_skip,
            factorization=config.factorization,
            marginalize_every_s=config.marginalize_every_s if consistent else 0.0,
            relinearize_translation_m=config.relinearize_translation_m if consistent else None,
            wildfire_threshold=config.wildfire_threshold if consistent else None,
        )
        cc = config.calibration
        # online GNSS time offset / lever arm / odometry scale: in the adaptive and batch
        # estimators only; the 'always' baseline stays VINS-Fusion-like
        self._calib = (
            OnlineCalibration(cc, lever_m, self.graph)
            if (cc.estimate_time_offset or cc.estimate_lever_arm or cc.estimate_odom_scale)
            and strategy.calibrates_online
            else None
        )
        self.scale_in_graph = self._calib is not None and self._calib.est_scale
        self._holds_tilt = strategy.holds_odometry_tilt
        # up in the odometry frame when it is gravity-aligned (decided at the first alignment,
        # ``EnuAnchoring.try_align``): every keyframe then gets a roll/pitch prior from it
        self.up_odom: np.ndarray | None = None
        self.odom_noise = OdometryNoiseScale(config, config.odom_noise_adaptive and strategy.calibrates_online)
        self.covariance_forms: Counter[str] = Counter()  # odometry factors by the covariance they used
        self._pending: list[PendingGnss] = []
        self._fused: dict[int, int] = {}  # stamp (ns) -> keyframe of the fixes whose factor went into the graph
        self._offsets = 0  # receiver-offset states made
        self.offset_key: int | None = None  # the current one (an episode holds), else None
        self.offset_fused = 0  # fixes fused through a receiver-offset state
        self.last_cov: np.ndarray | None = None  # newest keyframe's marginal covariance (Pose3 tangent)
        self._kf_since_cov = 0
        self._kf_unsolved = 0  # keyframes added to the graph since the last solve
        self._antenna_cov_body: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # antenna_cov's M
        self._batch_cache: dict[int, np.ndarray] | None = None

    # ------------------------------------------------------------------ calibration states
    @property
    def calibrated(self) -> bool:
        """Whether the GNSS time offset / lever arm / odometry scale are states of the graph."""
        return self._calib is not None

    @property
    def lever_arm_sigma_m(self) -> np.ndarray | None:
        """Std of the lever-arm estimate (body frame, m); None when the lever arm is not a state."""
        return self._calib.lever_arm_sigma_m if self._calib is not None and self._calib.est_lever else None

    @property
    def time_offset_sigma_s(self) -> float | None:
        """Std of the time-offset estimate (s); None when the offset is not a state."""
        return self._calib.time_offset_sigma_s if self._calib is not None and self._calib.est_offset else None

    def time_offset_s(self) -> float:
        """Current time-offset estimate (0 when not estimated)."""
        return self._calib.time_offset_s if self._calib is not None and self._calib.est_offset else 0.0

    def lever_now(self) -> np.ndarray:
        """Current lever-arm estimate (the configured one when not estimated)."""
        return self._calib.lever_arm_m if self._calib is not None else self.lever_configured_m

    def true_time_ns(self, t_ns: int) -> int:
        """A fix's true time: its stamp minus the current time-offset estimate."""
        return t_ns - int(round(self.time_offset_s() * 1e9)) if self._calib is not None else t_ns

    @property
    def calibration_estimate(self) -> GnssCalibrationEstimate | None:
        return self._calib.latest if self._calib is not None else None

    @property
    def calibration_history(self) -> list[GnssCalibrationEstimate]:
        return list(self._calib.history) if self._calib is not None else []

    # ------------------------------------------------------------------ nodes and odometry
    def add_node(self, index: int, t_ns: int, T_enu_body: np.ndarray) -> None:
        """A keyframe node; with gravity-aligned odometry its roll and pitch held to the odometry's."""
        self.graph.add_node(index, seconds(t_ns), T_enu_body)
        if self.up_odom is not None and self._holds_tilt:
            R_odom_body = self._odom.kfs[index].T_odom_body[:3, :3]
            self.graph.add_attitude(index, R_odom_body.T @ self.up_odom, self.config.gravity_tilt_sigma_rad)

    def add_prior(self, index: int, T_enu_body: np.ndarray, cov_tangent: np.ndarray) -> None:
        self.graph.add_prior(index, T_enu_body, cov_tangent)

    def add_between(self, i: int, j: int) -> None:
        """The odometry factor between keyframes ``i`` and ``j`` (same piece)."""
        a, b = self._odom.kfs[i], self._odom.kfs[j]
        n = self.odom_noise
        cov = between_cov(a, b, self.config, self.scale_in_graph, n.scale if n.enabled else 1.0, self.covariance_forms)
        T_i_j = a.T_body_odom @ b.T_odom_body  # relative_T(a.T_odom_body, b.T_odom_body)
        if self.scale_in_graph:  # with the piece's odometry scale error (calibration.estimate_odom_scale)
            assert self._calib is not None  # the scale is a state of the calibration
            self._calib.add_between(i, j, a.piece, seconds(b.t_ns), T_i_j, cov)
        else:
            self.graph.add_between(i, j, T_i_j, cov)

    # ------------------------------------------------------------------ GNSS factors
    def fix_tie(self, t_ns: int) -> FixTie | None:
        """Where a fix stamped ``t_ns`` meets the current piece: the nearest keyframe at or before
        its true time (stamp - t_d)."""
        p = self._odom.piece
        if p is None or not p.kfs:
            return None
        t0 = self.time_offset_s()
        t_true = self.true_time_ns(t_ns)  # propagated with the current t_d
        T_fix = self._odom.local_pose_at(p, t_true)
        if T_fix is None:
            return None
        kfs = self._odom.kfs
        tail = p.kfs[-256:]
        j = len(tail) - 1
        while j > 0 and kfs[tail[j]].t_ns > t_true:
            j -= 1
        k = tail[j]
        return FixTie(k, kfs[k].T_body_odom @ T_fix, T_fix, t_true, t0)

    def attach(self, t_ns: int, p_enu: np.ndarray, cov: np.ndarray, note_motion: bool = True) -> bool:
        """Queue a GNSS factor on the nearest earlier keyframe with the lever arm moved to it."""
        tie = self.fix_tie(t_ns)
        if tie is None:
            return False
        T_rel = tie.T_kf_fix
        if self._calib is None:
            lever_k = T_rel[:3, :3] @ self.lever_configured_m + T_rel[:3, 3]
            self._pending.append(PendingGnss(tie.keyframe, p_enu, lever_k, cov, t_ns=t_ns))
            return True
        v_b, w_b = self._odom.body_rates(self._odom.current, tie.t_true_ns, tie.T_odom_fix)
        lever_k = T_rel[:3, :3] @ self.lever_now() + T_rel[:3, 3]
        if self._calib.offset_held:
            self._calib.note_speed_change(self._odom.speed_change_mps(self._odom.piece))
        if self._calib.offset_held:
            # t_d not in the graph yet (no change of speed): the fix is as uncertain along the motion
            # as the prior of t_d makes it, rather than tied to the prior's mean
            R = (self._odom.current.T_enu_odom @ tie.T_odom_fix)[:3, :3]
            j = R @ (v_b + cross3(w_b, self.lever_now()))
            cov = cov + np.outer(j, j) * self._calib.time_offset_sigma_s**2
        self._pending.append(
            PendingGnss(tie.keyframe, p_enu, lever_k, cov, CalibratedTie(T_rel, v_b, w_b, tie.t_offset_s), t_ns)
        )
        if note_motion:
            self._calib.note_motion(seconds(t_ns), float(np.linalg.norm(v_b)), yaw_of(tie.T_odom_fix[:3, :3]))
        return True

    def start_offset(self, t_ns: int, offset_m: np.ndarray, cov_m2: np.ndarray) -> None:
        """A receiver-offset state (ENU, m) for the episode starting now: a vector variable under
        a prior ``offset_m`` with covariance ``cov_m2``, constant while the episode holds; its
        fixes are fused through it (``attach_offset``)."""
        self._offsets += 1
        self.offset_key = self.graph.add_offset_state(self._offsets, seconds(t_ns), offset_m, cov_m2)

    def end_offset(self) -> None:
        """The episode ended: its offset state takes no more fixes (and leaves with the window)."""
        self.offset_key = None

    def offset_estimate(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The current offset state's estimate, its covariance and its cross-covariance with the
        newest keyframe's antenna (ENU, m / m^2: ``Cov(antenna, offset)``; strongly negative while
        the episode's fixes tie their sum); None without one."""
        key = self.offset_key
        p = self._odom.current
        if key is None or not self.graph.has_vector(key) or p is None or not p.kfs:
            return None
        newest = p.kfs[-1]
        o = self.graph.vector_estimate(key)
        M = self.graph.joint_marginal_covariance([key_of(newest), key]) if self.graph.in_window(newest) else None
        if M is None:
            return o, np.diag(self.graph.vec_sigmas[key] ** 2), np.zeros((3, 3))
        R = self.graph.estimates[newest][:3, :3]
        return o, M[6:, 6:], antenna_jacobian(R, self.lever_now()) @ M[:6, 6:]

    def attach_offset(self, t_ns: int, p_enu: np.ndarray, cov: np.ndarray) -> bool:
        """Queue a fix of the current receiver-offset episode: antenna + offset = fix, on the
        nearest earlier keyframe (the lever arm as currently estimated, moved to it)."""
        tie = self.fix_tie(t_ns)
        if tie is None or self.offset_key is None:
            return False
        T_rel = tie.T_kf_fix
        lever_k = T_rel[:3, :3] @ self.lever_now() + T_rel[:3, 3]
        self._pending.append(PendingGnss(tie.keyframe, p_enu, lever_k, cov, t_ns=t_ns, offset_key=self.offset_key))
        return True

    def observe_innovation(self, fix: CheckedFix, pred: AntennaPrediction) -> None:
        """An accepted fix against the odometry's prediction, for the odometry noise scale."""
        if pred.T_odom_body is not None and self.last_cov is not None:
            piece = self._odom.piece
            self.odom_noise.observe(
                fix.p_enu_m - pred.p_enu_m, fix.cov_enu_m2, pred.cov_enu_m2, fix.t_ns, piece.id if piece else None
            )

    def odometry_model(self) -> dict:
        """What the odometry factors used: their covariance forms, the noise scale, the tilt prior."""
        n = self.odom_noise
        return {
            "odom_covariance": self.config.odom_covariance,
            "factors_by_covariance": dict(sorted(self.covariance_forms.items())),
            "noise_scale": round(n.scale, 4) if n.enabled and self.covariance_forms["configured sigmas"] else None,
            "noise_scale_fixes": n.fixes if n.enabled else 0,
            "gravity_aligned": self.up_odom is not None and self._holds_tilt,
        }

    @property
    def has_pending(self) -> bool:
        return bool(self._pending)

    def drop_pending(self) -> None:
        """Forget the queued GNSS factors (a new piece starts)."""
        self._pending.clear()

    def _note_fused(self, g: PendingGnss) -> None:
        if g.t_ns is None:
            return
        self._fused[g.t_ns] = g.keyframe
        if len(self._fused) > 4096:  # forget those whose keyframe left the window
            self._fused = {t: k for t, k in self._fused.items() if self.graph.in_window(k)}

    def unfuse(self, stamps: list[int]) -> tuple[list[int], int]:
        """Take the GNSS factors of the fixes stamped ``stamps`` out of the graph (the smoother at
        its next update, and the batch's factor set), queued ones included. Returns the stamps of
        those taken out and the number that could not be (their keyframe already marginalised);
        a stamp with no factor (a fix not fused) is neither."""
        want = set(stamps)
        out = [g.t_ns for g in self._pending if g.t_ns in want]
        self._pending = [g for g in self._pending if g.t_ns not in want]
        lost = 0
        for t in sorted(want.intersection(self._fused)):
            self._fused.pop(t)
            if self.graph.remove_tagged(t):
                out.append(t)
            else:
                lost += 1
        return sorted(out), lost

    # ------------------------------------------------------------------ solving and readout
    def keyframe_added(self, t_ns: int) -> None:
        """A keyframe joined the graph with its odometry factor: solve once every
        ``solve_every_n_keyframes`` of them (the others wait in the graph's next update)."""
        self._kf_unsolved += 1
        if self._kf_unsolved >= self.config.solve_every_n_keyframes:
            self.solve(t_ns)

    def solve(self, t_ns: int) -> None:
        """Add the queued GNSS factors, update the smoother, and read back the current piece's
        alignment and (every ``covariance_every_n_keyframes``) its newest keyframe's covariance."""
        kfs = self._odom.kfs
        if self._calib is not None:
            if self._calib.offset_held:
                self._calib.note_speed_change(self._odom.speed_change_mps(self._odom.piece))
            self._calib.ensure_keys(seconds(t_ns))
        for g in self._pending:
            if not self.graph.in_window(g.keyframe):
                self._skipped["gnss: keyframe already marginalised"] += 1
            elif g.offset_key is not None:
                if self.graph.has_vector(g.offset_key):
                    t_kf_s = seconds(kfs[g.keyframe].t_ns)
                    self.graph.add_offset_gnss(
                        g.keyframe, g.p_enu_m, g.lever_kf_m, g.cov_enu_m2, self.config.huber_k, g.offset_key
                    )
                    self.graph.touch_vector(g.offset_key, t_kf_s)
                    self.offset_fused += 1
                else:
                    self._skipped["gnss: receiver-offset state already marginalised"] += 1
            elif g.calibrated is not None:
                assert self._calib is not None  # a calibrated tie is made with the calibration states only
                c = g.calibrated
                self._calib.add_gnss(
                    g.keyframe,
                    kfs[g.keyframe].t_ns * 1e-9,
                    g.p_enu_m,
                    g.cov_enu_m2,
                    self.config.huber_k,
                    c.T_kf_fix,
                    c.v_body_mps,
                    c.omega_body_radps,
                    c.t_offset_s,
                    g.t_ns,
                )
                self._note_fused(g)
            else:
                self.graph.add_gnss(g.keyframe, g.p_enu_m, g.lever_kf_m, g.cov_enu_m2, self.config.huber_k, g.t_ns)
                self._note_fused(g)
        self._pending.clear()
        self._kf_unsolved = 0
        self.graph.update(seconds(t_ns))
        if self._calib is not None:
            self._calib.after_update(t_ns)
        self._batch_cache = None
        p = self._odom.current
        newest = p.kfs[-1]
        T = self.graph.refresh(newest)
        p.T_enu_odom = T @ kfs[newest].T_body_odom
        self._kf_since_cov += 1
        if self.last_cov is None or self._kf_since_cov >= self.config.covariance_every_n_keyframes:
            cov = self.graph.marginal_covariance(newest)
            if cov is not None:
                self.last_cov = cov
            self._kf_since_cov = 0

    def solve_if_pending(self, p: OdomPiece | None, t_ns: int) -> None:
        """Solve when GNSS factors or keyframes wait and the current piece is in the graph (end of a log)."""
        if (self._pending or self._kf_unsolved) and p is not None and p.in_graph:
            self.solve(t_ns)

    def antenna_cov(self, R_enu_body: np.ndarray, lever_body_m: np.ndarray) -> np.ndarray | None:
        """The newest keyframe's marginal covariance moved to the antenna (ENU, m^2); None before the first.

        ``J P J^T`` with ``J = R [-[l]x, I]`` (``antenna_jacobian``) is ``R M R^T``, where the body-frame
        ``M`` depends on the covariance and the lever arm only: it is kept until either changes
        (every fix between two solves asks with the same ones)."""
        P = self.last_cov
        if P is None:
            return None
        c = self._antenna_cov_body
        if c is None or c[0] is not P or not np.array_equal(c[1], lever_body_m):
            A = antenna_jacobian(_I3, lever_body_m)
            c = self._antenna_cov_body = (P, np.array(lever_body_m, dtype=float), A @ P @ A.T)
        return R_enu_body @ c[2] @ R_enu_body.T

    def estimate_in_window(self, k: int) -> np.ndarray | None:
        """The current estimate of keyframe ``k`` while it can still take factors (else None)."""
        if not self.graph.in_window(k) or k not in self.graph.estimates:
            return None
        return self.graph.estimates[k]

    def final_estimates(self, batch: bool) -> dict[int, np.ndarray]:
        """Every keyframe's latest estimate (window read afresh); with ``batch`` the offline solve."""
        self.graph.refresh_window()
        est = self.graph.estimates
        if batch:
            if self._batch_cache is None:
                self._batch_cache = self.graph.batch_estimate()
            est = {**est, **self._batch_cache}
        return est
