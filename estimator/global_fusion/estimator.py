"""``GlobalEstimator``: GNSS / local-odometry fusion with gating and adaptive modes.

Fed measurement by measurement (``feed_imu``, ``feed_odometry``, ``feed_gnss``), it returns a
global pose at odometry rate (latest alignment of the odometry frame applied to the local pose,
so the output never waits for the solver), a decision with a reason for every fix, and the mode
changes. Frames: ENU {G} at the first valid fix (pymap3d); each odometry piece has its own frame
{W}. The estimator is a short orchestrator over its parts (docs/global-estimator.md, "Code
structure"):

* ``strategy.FusionStrategy``: which parts a ``fusion`` setting switches on, chosen once;
* ``odometry.OdometryTrack``: pieces, keyframes, scale correction;
* ``intake.GnssIntake``: the checks and gates of a fix (Eqs. 21, 23) and the ENU origin;
* ``prediction``: the GNSS track and the antenna prediction for the chi-square test;
* ``writer.GraphWriter``: the one door to the fixed-lag pose graph (``graph.PoseGraph``) and
  its calibration states (``calibration.OnlineCalibration``);
* ``anchoring.EnuAnchoring``: the first odometry-to-ENU alignment and every later anchoring;
* ``recovery.RefusedFixes``: re-anchoring onto consistent GNSS, fixes accepted in hindsight;
* ``modes.ModeLogic``: failure detection, Phi, Psi and the mode (Eq. 20);
* ``output.OutputTrajectory``: causal, coasting and smoothed poses;
* ``decisions.DecisionLog``: every fix's decision.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import replace

import numpy as np

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.global_fusion.anchoring import EnuAnchoring
from gvio.estimator.global_fusion.calib import GnssCalibrationEstimate
from gvio.estimator.global_fusion.consistency import DriftConsistency
from gvio.estimator.global_fusion.decisions import PROVISIONAL, DecisionLog
from gvio.estimator.global_fusion.failure import OdomEvent
from gvio.estimator.global_fusion.gating import chi2_threshold, mahalanobis_sq
from gvio.estimator.global_fusion.intake import GnssIntake, refusal
from gvio.estimator.global_fusion.modes import ModeLogic
from gvio.estimator.global_fusion.odometry import Keyframe, OdometryTrack
from gvio.estimator.global_fusion.output import OutputTrajectory
from gvio.estimator.global_fusion.prediction import AntennaPredictor, GnssTrack
from gvio.estimator.global_fusion.prepared import PreparedInputs
from gvio.estimator.global_fusion.records import (
    AntennaPrediction,
    CheckedFix,
    PassedFix,
    RefusedFix,
    RejectedFix,
    TrackedFix,
)
from gvio.estimator.global_fusion.recovery import EpisodeOnset, OdomFix, RefusedFixes
from gvio.estimator.global_fusion.strategy import FusionStrategy
from gvio.estimator.global_fusion.writer import GraphWriter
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

GNSS_ONLY_START = "accepted for GNSS-only poses (no odometry near the fix time yet)"
# a fix of a receiver-offset episode: not used as a position fix, but fused through the episode's
# offset state (antenna + offset = fix), so it still carries the heading and distance travelled
THROUGH_OFFSET = "fused through the receiver-offset state"
# a fix goes in through the offset state only when twice its log-likelihood ratio, with the
# offset against without (the prediction alone), is above this (odds of e^2 for the offset)
OFFSET_LR_MARGIN = 4.0
OFFSET_PRIOR_SIGMA_M = 10.0  # the receiver-offset state's prior about the step measured at the onset (m, per axis)


class GlobalEstimator:
    """Global (ENU) pose estimator over a local odometry source and GNSS fixes.

    Public state: ``mode``, ``enu_origin_lla``, ``decisions`` (the decision history: every fix's
    decision, final once returned, and every later revision of one, in order;
    ``drain_gnss_revisions`` gives the revisions per step), ``mode_history``, ``skipped``
    (counted bad inputs by reason), ``collapses`` (odometry failures detected), ``update_times_s``
    (wall time of every graph update).
    """

    def __init__(
        self, config: GlobalFusionConfig, calibration: Calibration, prepared: PreparedInputs | None = None
    ) -> None:
        """``prepared``: per-measurement results kept across re-fusions of one log (``prepared``)."""
        self.config = config
        self.calibration = calibration
        self.strategy = FusionStrategy(config.fusion)
        s = self.strategy
        self.skipped: Counter[str] = Counter()
        lever_m = np.asarray(calibration.p_body_gnss_m, dtype=float).reshape(3)
        self._odom = OdometryTrack(config, self.skipped, prepared)
        self._writer = GraphWriter(config, s, lever_m, self._odom, self.skipped)
        self._graph = self._writer.graph  # for benchmarks that read the update stamps
        self._intake = GnssIntake(config, s, self.skipped, prepared)
        self._track = GnssTrack(config)
        self._predictor = AntennaPredictor(s, self._odom, self._writer, self._track)
        self._modes = ModeLogic(config, s)
        self._modes.failures.prepared = prepared
        self._decisions = DecisionLog()
        self._anchor = EnuAnchoring(
            config,
            s,
            calibration.gravity_mps2,
            self._odom,
            self._writer,
            self._intake,
            self._track,
            self._modes,
            self._decisions,
        )
        self._drift = DriftConsistency(weighted_report=config.odom_yaw_noise_measured)
        self._refusals = RefusedFixes(config, self._writer, self._drift)
        self._out = OutputTrajectory(config, s, self._odom, self._writer, self._track, self._anchor, self._drift)

    # ================================================================== public state
    @property
    def mode(self) -> FusionMode:
        """Current fusion mode."""
        return self._modes.mode

    @property
    def mode_history(self) -> list[ModeChange]:
        return list(self._modes.modes.history)

    @property
    def decisions(self) -> list[GnssDecision]:
        """The decision history: each fix's decision as returned by ``feed_gnss`` and each later
        revision (``revises_t_ns`` set), in the order they were made. ``sum(d.accepted)`` over it
        is the number of fixes finally fused."""
        return self._decisions.history

    def latest_decisions(self) -> list[GnssDecision]:
        """One per fix, in fix order: its latest revision when it had one, else its decision."""
        return self._decisions.latest()

    def drain_gnss_revisions(self) -> list[GnssDecision]:
        """Revisions of earlier decisions made since the last call (by any ``feed_*`` call)."""
        return self._decisions.drain_revisions()

    @property
    def enu_origin_lla(self) -> tuple[float, float, float] | None:
        """WGS84 origin of the ENU frame (the first fix that passed the gate; None before)."""
        return self._intake.enu_origin_lla

    @property
    def time_to_first_pose_ns(self) -> int | None:
        """Log time from the first valid input (odometry sample, or fix that passed the intake)
        to the first global pose."""
        return self._out.time_to_first_pose_ns

    @property
    def collapses(self) -> int:
        """Odometry collapses detected so far (failure flags, resets, jumps)."""
        return self._modes.failures.collapses

    @property
    def update_times_s(self) -> list[float]:
        return self._writer.graph.update_times_s

    @property
    def solver_failures(self) -> int:
        """Graph updates that threw (the smoother was rebuilt each time)."""
        return self._writer.graph.failures

    @property
    def calibration_estimate(self) -> GnssCalibrationEstimate | None:
        """Latest online estimate of the GNSS time offset and lever arm (None: not estimated / not yet)."""
        return self._writer.calibration_estimate

    @property
    def calibration_history(self) -> list[GnssCalibrationEstimate]:
        """Estimates with their marginal std, one every ``calibration.report_every_s`` of log time."""
        return self._writer.calibration_history

    def odometry_model(self) -> dict:
        """What the odometry factors used (``GraphWriter.odometry_model``), the measured scale of
        the prediction's growth between fixes and the receiver-offset episodes, for ``metrics.json``."""
        return {
            **self._writer.odometry_model(),
            "drift_scale": round(self._drift.k, 4),
            "drift_scale_reported": round(self._drift.k_reported, 4),
            "drift_scale_gaps": self._drift.events,
            "receiver_offset_episodes": self._refusals.held,
            "receiver_offset_refused": self._refusals.episode_refused,
            "receiver_offset_steps_seen": self._refusals.steps_seen,
            "heading_drift": self._odom.heading.summary(),
        }

    @property
    def reanchors(self) -> int:
        """Times the current piece was re-anchored onto consistently disagreeing GNSS."""
        return self._anchor.reanchors

    @property
    def hindsight_accepted(self) -> int:
        """Fixes refused by the chi-square test and fused in hindsight."""
        return self._refusals.hindsight_accepted

    def drain_mode_changes(self) -> list[ModeChange]:
        """Mode changes since the last call."""
        return self._modes.modes.drain()

    def set_config(self, config: GlobalFusionConfig) -> None:
        """Replace thresholds live; they apply from the next measurement.

        ``fusion`` and ``smoother_lag_s`` are structural and only apply to a new estimator
        (re-fusion); a change of them here is ignored with a warning.
        """
        if config.fusion != self.strategy.value or config.smoother_lag_s != self.config.smoother_lag_s:
            log.warning("set_config: fusion/smoother_lag_s changes apply on re-fusion only")
        if config.calibration != self.config.calibration:
            log.warning("set_config: global_fusion.calibration changes apply on re-fusion only")
        self.config = config
        self._intake.set_config(config)
        self._modes.set_config(config)

    # ================================================================== measurements
    def feed_imu(self, s: ImuSample) -> None:
        """Static accelerometer mean at the start (roll/pitch of the odometry frame)."""
        self._anchor.feed_imu(s, self.skipped)

    def feed_odometry(self, o: OdometrySample) -> GlobalPose | None:
        """One local pose; returns the causal global pose (None while INITIALIZING or on bad input)."""
        if not self._odom.valid(o):
            return None
        o = self._odom.checked_covariance(o)
        self._out.note_first(o.t_ns)
        self._odom.last = o
        verdict = self._modes.judge_odometry(o, self._odom.piece is not None)
        reason = verdict.reason
        if verdict.event == OdomEvent.FAILED:
            self._odom.piece = None
        elif verdict.event in (OdomEvent.FIRST, OdomEvent.BREAK):
            self._start_piece(o)
        else:
            o = self._odom.continue_piece(o)
            piece = self._odom.current
            if piece.awaiting_alignment:
                self._anchor.try_realign(piece, o)
            if not piece.awaiting_alignment:
                reason = self._modes.odometry_healthy(o.t_ns, reason)
        if self._odom.piece is not None and self._modes.phi.phi:
            self._advance_piece(o)
        self._modes.update(o.t_ns, self._anchor.aligned, reason)
        return self._out.pose(o, self._modes.mode)

    def feed_gnss(self, fix: GnssFix) -> GnssDecision:
        """Gate one fix (every fix gets a decision with its reason) and fuse it when accepted."""
        d = self._decide(fix)
        self._decisions.append(d)
        if self._anchor.holds_for_alignment(fix.t_ns):
            self._anchor.try_align(fix.t_ns)  # its verdict on this fix is a revision (drain_gnss_revisions)
        onset = self._refusals.take_onset()
        if onset is not None and self.strategy.refuses_on_chi2:  # (not the 'always' baseline: it refuses none)
            self._unfuse_onset(onset, fix.t_ns)
        elif self._writer.offset_key is not None and self._refusals.episode is None:
            self._writer.end_offset()  # the episode ended: its offset state takes no more fixes
        return d

    def set_initial_heading(self, t_ns: int, yaw_enu_rad: float, sigma_rad: float) -> None:
        """The body's heading in ENU at ``t_ns`` from a static initialisation (the VIO's
        gyrocompassing): the GNSS-only poses take it, its sigma grown by
        ``gnss_only_yaw_growth_radps`` since, until the GNSS course or the alignment gives a better
        one. A non-finite heading or sigma is ignored."""
        if math.isfinite(yaw_enu_rad) and math.isfinite(sigma_rad) and sigma_rad > 0.0:
            self._out.initial_heading = (t_ns, float(yaw_enu_rad), float(sigma_rad))

    def coast(self, t_ns: int) -> GlobalPose | None:
        """A GNSS-only pose at ``t_ns`` while the odometry is down and nothing else produces output.

        Poses come with odometry samples; when the source has failed and is re-initialising (a
        VIO sends nothing meanwhile) or has stopped, call this after each fix: in GNSS_ONLY mode,
        with no output for ``coast_after_s``, it returns the GNSS-track pose (position from the
        fixes, heading from their course; orientation flagged degraded), so the trajectory has no
        hole. None otherwise (streaming odometry, or no mode that allows it).
        """
        return self._out.coast(t_ns, self._modes.mode)

    def finish(self) -> None:
        """Flush pending factors (call at the end of a log)."""
        last = self._odom.last
        self._writer.solve_if_pending(self._odom.piece, last.t_ns if last else 0)

    def smoothed_trajectory(self) -> list[tuple[int, np.ndarray]]:
        """``(t_ns, T_enu_body)`` at every output sample, from the optimised keyframes so far.

        For ``fusion: batch`` this is the offline Levenberg-Marquardt solution over the whole log.
        """
        return self._out.smoothed(self._writer.final_estimates(self.strategy.batch))

    # ================================================================== odometry steps
    def _start_piece(self, o: OdometrySample) -> None:
        self._odom.start_piece(o)
        self._writer.drop_pending()
        self._anchor.piece_started(o.t_ns)

    def _advance_piece(self, o: OdometrySample) -> None:
        """Keyframe selection, graph growth and solving for the current (usable) piece."""
        p = self._odom.current
        if self._anchor.aligned and not p.in_graph:
            self._anchor.anchor_piece(p, o)
        elif not p.kfs or self._odom.keyframe_due(o):
            self._add_keyframe(o)
        elif not self._anchor.aligned:
            self._anchor.try_align(o.t_ns)

    def _add_keyframe(self, o: OdometrySample) -> None:
        p = self._odom.current
        prev = p.kfs[-1] if p.kfs else None
        idx = self._odom.add_keyframe(p, Keyframe(o.t_ns, p.id, o.T_odom_body, o.cov_pose, p.take_cov()))
        if not p.in_graph:
            if not self._anchor.aligned:
                self._anchor.try_align(o.t_ns)
            return
        self._writer.add_node(idx, o.t_ns, p.T_enu_odom @ o.T_odom_body)
        if prev is not None:
            self._writer.add_between(prev, idx)
        self._writer.keyframe_added(o.t_ns)

    # ================================================================== the path of a fix
    def _decide(self, fix: GnssFix) -> GnssDecision:
        """Intake checks, chi-square test against the prediction, then the fusion of an accepted fix."""
        checked = self._intake.check(fix)
        if isinstance(checked, GnssDecision):
            return self._refused(checked)
        self._out.note_first(checked.t_ns)
        stat, thr = float("nan"), float("nan")
        pred = self._predictor.predict(checked.t_ns, self._anchor.aligned, self._modes.phi.phi)
        if pred is not None:
            E, thr, ok = self._intake.chi2_test(checked, pred)
            self._observe(checked, pred)
            if not ok and self.strategy.refuses_on_chi2:
                self._chi2_refused(checked, pred)
                d = refusal(checked.t_ns, f"chi2 {E:.1f} > {thr:.1f}", checked.p_enu_m, checked.sigma_rms_m, E, thr)
                return self._refused(self._through_offset(checked, pred, d))
            stat = E
            why = self._episode_refusal(checked, pred)
            if why is not None:
                d = refusal(checked.t_ns, why, checked.p_enu_m, checked.sigma_rms_m, E, thr)
                return self._refused(self._through_offset(checked, pred, d))
            self._writer.observe_innovation(checked, pred)
            self._passed_test(checked, pred)
        self._refusals.passed()
        if not self.strategy.fuses_gnss_once_aligned and self._anchor.aligned:
            return self._refused(
                refusal(
                    checked.t_ns, "GNSS fusion disabled (odom-only)", checked.p_enu_m, checked.sigma_rms_m, stat, thr
                )
            )
        return self._accept(checked, stat, thr)

    def _observe(self, fix: CheckedFix, pred: AntennaPrediction) -> None:
        """Every fix tested against the odometry: the step detector of ``recovery`` sees it."""
        piece = self._odom.piece
        if pred.T_odom_body is None or piece is None or not piece.in_graph or piece.T_enu_odom is None:
            return
        R, t = piece.T_enu_odom[:3, :3], piece.T_enu_odom[:3, 3]
        a_odom = R.T @ (pred.p_enu_m - t)
        r = fix.p_enu_m - pred.p_enu_m
        self._refusals.observe(OdomFix(fix.t_ns, piece.id, fix.p_enu_m, a_odom, r, fix.cov_enu_m2, pred.cov_enu_m2), R)

    def _episode_refusal(self, fix: CheckedFix, pred: AntennaPrediction) -> str | None:
        """A fix that passed the test but belongs to a receiver's offset episode (``recovery``):
        refused, and the run of refusals goes on (re-anchoring stays possible)."""
        if pred.T_odom_body is None or not self.strategy.refuses_on_chi2:
            return None
        piece = self._odom.piece
        r = fix.p_enu_m - pred.p_enu_m
        why = self._refusals.episode_refusal(fix.t_ns, r, fix.cov_enu_m2 + pred.cov_enu_m2, piece)
        if why is not None:
            rejected = RejectedFix(fix.t_ns, r, fix.p_enu_m, fix.cov_enu_m2, pred.cov_enu_m2)
            self._refusals.refused(rejected, None)
            if self._refusals.stuck(self._modes.phi.phi, piece):
                self._anchor.reanchor_from_gnss(fix.t_ns, self._refusals.recent())
                self._refusals.passed()
        return why

    def _passed_test(self, fix: CheckedFix, pred: AntennaPrediction) -> None:
        """A fix passed the chi-square test: the measured drift and the re-anchoring test see it."""
        piece = self._odom.piece
        if pred.T_odom_body is None or piece is None or not piece.in_graph:
            return
        r = fix.p_enu_m - pred.p_enu_m
        self._drift.accepted(fix.t_ns, piece.id, r, fix.cov_enu_m2, pred.cov_enu_m2)
        self._refusals.passed_test(PassedFix(fix.t_ns, piece.id, r, fix.cov_enu_m2, pred.cov_enu_m2))

    def _chi2_refused(self, fix: CheckedFix, pred: AntennaPrediction) -> None:
        """Remember a chi-square refusal; re-anchor when GNSS has been consistently right."""
        piece, phi = self._odom.piece, self._modes.phi.phi
        keep = None
        if self.config.gating.hindsight_regate and phi and piece is not None and piece.in_graph:
            keep = RefusedFix(len(self._decisions), fix.t_ns, fix.p_enu_m, fix.cov_enu_m2, piece.id)
        cov_pred = pred.cov_enu_m2 if pred.T_odom_body is not None else None
        rejected = RejectedFix(fix.t_ns, fix.p_enu_m - pred.p_enu_m, fix.p_enu_m, fix.cov_enu_m2, cov_pred)
        self._refusals.refused(rejected, keep)
        if self._refusals.stuck(phi, piece):
            self._anchor.reanchor_from_gnss(fix.t_ns, self._refusals.recent())
            self._refusals.passed()

    def _accept(self, fix: CheckedFix, stat: float, thr: float) -> GnssDecision:
        """Tie an accepted fix to the trajectory at its own stamp (or keep it for an alignment)."""
        t, reason = fix.t_ns, "accepted"
        piece = self._odom.piece
        if not self._anchor.aligned and self.strategy.uses_odometry:
            if not self._anchor.add_initial_pair(fix, len(self._decisions)):
                if self._modes.gnss_only_start:
                    return self._gnss_only_start(fix, stat, thr)
                return self._refused(
                    self._intake.counted(
                        refusal(t, "no odometry near the fix time (initialising)", fix.p_enu_m, fix.sigma_rms_m)
                    )
                )
            return self._held_for_alignment(fix, stat, thr)
        elif piece is not None and piece.awaiting_alignment:
            self._anchor.add_realign_pair(piece, fix)
        elif self._modes.phi.phi and piece is not None and piece.in_graph:
            if not self._writer.attach(t, fix.p_enu_m, fix.cov_enu_m2):
                return self._refused(
                    self._intake.counted(
                        refusal(t, "no odometry keyframe near the fix time", fix.p_enu_m, fix.sigma_rms_m, stat, thr)
                    )
                )
            self._out.fix_fused(t, piece.id)
            if self._refusals.fused():
                for r in self._refusals.regate(piece):
                    self._decisions.accepted_in_hindsight(r.fix.decision, t, r.chi2_stat, r.chi2_threshold)
            if self.config.estimate_odom_scale and self.strategy.corrects_scale and not self._writer.scale_in_graph:
                self._odom.add_scale_fix(piece, fix, self._writer.true_time_ns(t), self._writer.lever_now())
            if self.strategy.calibrates_online:
                self._odom.add_heading_fix(piece, fix, self._writer.true_time_ns(t), self._writer.lever_now())
        self._track.append(TrackedFix(t, fix.p_enu_m, fix.sigma_rms_m, fix.cov_enu_m2))
        if not self.strategy.uses_odometry and not self._anchor.aligned:
            self._anchor.aligned = True
        self._modes.fix(t, True, reason, self._anchor.aligned)
        return GnssDecision(t, fix.p_enu_m, fix.sigma_rms_m, stat, thr, True, reason)

    def _held_for_alignment(self, fix: CheckedFix, stat: float, thr: float) -> GnssDecision:
        """A fix kept for the first alignment: GNSS counts as available (Psi); the fix is not
        fused yet, and the alignment's verdict on it will be a revision."""
        self._track.append(TrackedFix(fix.t_ns, fix.p_enu_m, fix.sigma_rms_m, fix.cov_enu_m2))
        self._modes.fix(fix.t_ns, True, PROVISIONAL, self._anchor.aligned)
        return GnssDecision(fix.t_ns, fix.p_enu_m, fix.sigma_rms_m, stat, thr, False, PROVISIONAL)

    def _gnss_only_start(self, fix: CheckedFix, stat: float, thr: float) -> GnssDecision:
        """A fix before the first alignment with no odometry near it: used for GNSS-only poses."""
        self._track.append(TrackedFix(fix.t_ns, fix.p_enu_m, fix.sigma_rms_m, fix.cov_enu_m2))
        self._modes.fix(fix.t_ns, True, GNSS_ONLY_START, self._anchor.aligned)
        return GnssDecision(fix.t_ns, fix.p_enu_m, fix.sigma_rms_m, stat, thr, True, GNSS_ONLY_START)

    def _unfuse_onset(self, onset: EpisodeOnset, t_ns: int) -> None:
        """A receiver-offset episode started: the fixes of its step fused before the step was seen
        leave the graph (and the batch's factor set); each one's decision is revised."""
        removed, lost = self._writer.unfuse(list(onset.fix_t_ns))
        if lost:
            self.skipped["gnss: fix of a receiver-offset step not taken out (keyframe marginalised)"] += lost
        why = (
            f"refused in hindsight: after the receiver-offset step at {seconds(onset.t_step_ns):.1f} s "
            f"({float(np.linalg.norm(onset.step_m)):.1f} m)"
        )
        self._writer.end_offset()
        piece = self._odom.piece
        through = self._refusals.episode is not None and piece is not None and piece.in_graph
        if through:
            # the episode's fixes are fused through an offset state, from the step as measured
            # under a weak prior: the graph measures it from the fixes before the step and the
            # odometry since, the same fixes the step was measured from (a prior as tight as
            # that measurement would count them twice)
            cov = OFFSET_PRIOR_SIGMA_M**2 * np.eye(3)
            self._writer.start_offset(onset.t_step_ns, onset.step_m, cov)
        at = {f.t_ns: f for f in onset.fixes}
        for t in removed:
            f = at[t]
            again = through and self._writer.attach_offset(t, f.p_enu_m, f.cov_enu_m2)
            self._decisions.refused_in_hindsight(t, t_ns, f"{why}; {THROUGH_OFFSET}" if again else why)

    def _through_offset(self, fix: CheckedFix, pred: AntennaPrediction, d: GnssDecision) -> GnssDecision:
        """A fix refused while a receiver-offset episode holds: fused through the episode's offset
        state when it agrees with the prediction moved by the offset (the gate's test, 3 dof,
        with the covariance of antenna + offset) clearly better than with the prediction alone
        (``OFFSET_LR_MARGIN``); not as a plain fix, so still refused."""
        piece = self._odom.piece
        if self._writer.offset_key is None or self._refusals.episode is None or pred.T_odom_body is None:
            return d
        if self._refusals.stepping_back:
            return d  # perhaps the offset's end: not the receiver's until the vote says so
        if not (self._modes.phi.phi and piece is not None and piece.in_graph):
            return d
        est = self._writer.offset_estimate()
        if est is None:
            return d
        o, P_o, C_ao = est
        # the covariance of antenna + offset: the two are correlated (the fixes tie their sum)
        w, V = np.linalg.eigh(pred.cov_enu_m2 + P_o + C_ao + C_ao.T)
        S = fix.cov_enu_m2 + (V * np.maximum(w, 0.0)) @ V.T  # clipped at PSD (the blocks come apart)
        stat = mahalanobis_sq(fix.p_enu_m - pred.p_enu_m - o, S)
        thr = chi2_threshold(self.config.gating.chi2_confidence, 3)
        if stat > thr:
            return d
        S_plain = fix.cov_enu_m2 + pred.cov_enu_m2
        lr = mahalanobis_sq(fix.p_enu_m - pred.p_enu_m, S_plain) - stat
        lr += float(np.linalg.slogdet(S_plain)[1] - np.linalg.slogdet(S)[1])
        if lr <= OFFSET_LR_MARGIN:
            # not clearly nearer the offset than the prediction alone (perhaps a clean fix at the
            # offset's end): fused through the offset it would pull the estimate by the offset,
            # and the fixes after it would look like the receiver's
            return d
        if not self._writer.attach_offset(fix.t_ns, fix.p_enu_m, fix.cov_enu_m2):
            return d
        self._out.fix_fused(fix.t_ns, piece.id)
        self._refusals.offset_fits(fix.t_ns)
        o_m = float(np.linalg.norm(o))
        return replace(d, reason=f"{d.reason}; {THROUGH_OFFSET} ({o_m:.1f} m; chi2 {stat:.1f})")

    def _refused(self, d: GnssDecision) -> GnssDecision:
        """Psi and the mode after a refusal."""
        self._modes.fix(d.t_ns, False, d.reason, self._anchor.aligned)
        return d
