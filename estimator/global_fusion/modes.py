"""Adaptive fusion modes (paper Eq. 20) with hysteresis.

``Phi`` (odometry usable) drops to 0 at once on a failure or break and returns to 1 only after
``recovery_s`` of healthy odometry. ``Psi`` (GNSS usable) drops to 0 when no fix has been
accepted for ``gnss_timeout_s`` (a single rejected fix does not flip it) and returns to 1 after
``psi_recover_fixes`` consecutive accepted fixes. The mode is a function of (aligned, Phi, Psi):

============  =====  =====  ===================================================
mode          Phi    Psi    output
============  =====  =====  ===================================================
INITIALIZING  any    any    none: no fix accepted yet, the odometry not aligned
GNSS_ONLY     (0)    any    before the alignment: GNSS position, heading from the
                            course or unknown (a large yaw covariance)
FUSED         1      1      latest alignment x local pose
VIO_ONLY      1      0      latest alignment x local pose (no GNSS factors)
GNSS_ONLY     0      1      GNSS position, heading from GNSS course (degraded)
GNSS_ONLY     0      0      coasting on the last GNSS velocity (degraded)
============  =====  =====  ===================================================

INITIALIZING is left once (at the first accepted fix with ``gnss_only_start``, else at the
alignment) and never re-entered. ``ModeLogic`` ties the three together with the
odometry failure detector (``failure``) and the fusion strategy: gnss-only holds Phi at 0,
odom-only holds Psi at 0 once aligned, always detects no failures.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.global_fusion.failure import FailureDetector, OdomCheck, OdomEvent
from gvio.estimator.global_fusion.strategy import FusionStrategy
from gvio.estimator.types import FusionMode, ModeChange, OdometrySample, seconds

log = logging.getLogger(__name__)


def mode_for(aligned: bool, phi: int, psi: int, gnss_started: bool = False) -> FusionMode:
    """The mode implied by the alignment state and the two adaptive coefficients.

    Not aligned yet: GNSS_ONLY once a fix has been accepted for GNSS-only poses
    (``gnss_started``), else INITIALIZING.
    """
    if not aligned:
        return FusionMode.GNSS_ONLY if gnss_started else FusionMode.INITIALIZING
    if phi:
        return FusionMode.FUSED if psi else FusionMode.VIO_ONLY
    return FusionMode.GNSS_ONLY


class PhiTracker:
    """Odometry coefficient with recovery hysteresis."""

    def __init__(self, recovery_s: float) -> None:
        self.recovery_s = recovery_s
        self.phi = 1
        self._t_fail_ns: int | None = None
        self.reason = "odometry healthy"

    def failure(self, t_ns: int, reason: str) -> None:
        self.phi = 0
        self._t_fail_ns = t_ns
        self.reason = reason

    def healthy(self, t_ns: int) -> None:
        if self.phi == 0 and self._t_fail_ns is not None and seconds(t_ns - self._t_fail_ns) >= self.recovery_s:
            self.phi = 1
            self.reason = f"odometry healthy for {self.recovery_s:.1f} s"


class PsiTracker:
    """GNSS coefficient: timeout to drop, consecutive acceptances to restore."""

    def __init__(self, timeout_s: float, recover_fixes: int) -> None:
        self.timeout_s = timeout_s
        self.recover_fixes = recover_fixes
        self.psi = 0
        self._t_last_ok_ns: int | None = None
        self._consecutive_ok = 0
        self._last_reject_reason = "no GNSS yet"
        self.reason = "no GNSS yet"

    def fix(self, t_ns: int, accepted: bool, reason: str) -> None:
        if accepted:
            self._consecutive_ok += 1
            self._t_last_ok_ns = t_ns
            if self.psi == 0 and self._consecutive_ok >= self.recover_fixes:
                self.psi = 1
                self.reason = f"{self._consecutive_ok} consecutive fixes accepted"
        else:
            self._consecutive_ok = 0
            self._last_reject_reason = reason

    def tick(self, t_ns: int) -> None:
        if self.psi == 1 and (self._t_last_ok_ns is None or seconds(t_ns - self._t_last_ok_ns) > self.timeout_s):
            self.psi = 0
            self.reason = f"no accepted fix for {self.timeout_s:.1f} s (last rejection: {self._last_reject_reason})"


class ModeManager:
    """Derives the mode from (aligned, Phi, Psi) and records every change with its reason."""

    def __init__(self) -> None:
        self.mode = FusionMode.INITIALIZING
        self.phi = 1
        self.psi = 0
        self._pending: list[ModeChange] = []
        self.history: list[ModeChange] = []

    def update(
        self, t_ns: int, aligned: bool, phi: int, psi: int, reason: str, gnss_started: bool = False
    ) -> ModeChange | None:
        """Apply the current coefficients; returns the change when the mode changed.

        Before the alignment the odometry gives no global pose, so a GNSS_ONLY start is
        recorded with Phi = 0.
        """
        new = mode_for(aligned, phi, psi, gnss_started)
        if not aligned:
            phi = 0
        self.phi, self.psi = phi, psi
        if new == self.mode:
            return None
        if new == FusionMode.GNSS_ONLY and not aligned:
            reason = "fix accepted: GNSS-only poses until the odometry is aligned"
        elif new == FusionMode.GNSS_ONLY and not psi:
            reason = f"{reason}; GNSS unavailable too: coasting"
        ch = ModeChange(t_ns, new, phi, psi, reason)
        self.mode = new
        self._pending.append(ch)
        self.history.append(ch)
        return ch

    def drain(self) -> list[ModeChange]:
        out, self._pending = self._pending, []
        return out


@dataclass(frozen=True, slots=True)
class OdomVerdict:
    """What to do with an odometry sample, and the reason to give a mode change it causes."""

    event: OdomEvent
    reason: str


class ModeLogic:
    """Failure detection, Phi, Psi and the mode, under one fusion strategy."""

    def __init__(self, config: GlobalFusionConfig, strategy: FusionStrategy) -> None:
        self._strategy = strategy
        self.failures = FailureDetector(config.failure)
        self.phi = PhiTracker(config.failure.recovery_s)
        self.psi = PsiTracker(config.gnss_timeout_s, config.psi_recover_fixes)
        self.modes = ModeManager()
        self.next_reason = ""  # reason for the next mode change, set by the alignment parts
        self.gnss_only_start = config.gnss_only_start and strategy.fuses_gnss_once_aligned
        self.gnss_started = False  # a fix was accepted: GNSS-only poses before the alignment

    def set_config(self, config: GlobalFusionConfig) -> None:
        self.failures.config = config.failure
        self.phi.recovery_s = config.failure.recovery_s
        self.psi.timeout_s = config.gnss_timeout_s
        self.psi.recover_fixes = config.psi_recover_fixes

    @property
    def mode(self) -> FusionMode:
        return self.modes.mode

    def judge_odometry(self, o: OdometrySample, in_piece: bool) -> OdomVerdict:
        """Classify a valid sample (failure, break, first, healthy) and update Phi accordingly."""
        self.psi.tick(o.t_ns)
        reason = self.psi.reason
        if self._strategy.detects_failures:
            chk = self.failures.check(o)
        else:
            chk = OdomCheck(OdomEvent.HEALTHY if in_piece else OdomEvent.FIRST, "")
        if not self._strategy.uses_odometry:
            self.phi.failure(o.t_ns, "odometry not used (gnss-only)")
            chk = OdomCheck(OdomEvent.FAILED, chk.reason)
        if chk.event == OdomEvent.FAILED:
            if self.phi.phi:
                reason = chk.reason
            self.phi.failure(o.t_ns, chk.reason)
        elif chk.event == OdomEvent.BREAK:
            self.phi.failure(o.t_ns, chk.reason)
            reason = chk.reason
            log.info("odometry break at %.3f s: %s", seconds(o.t_ns), chk.reason)
        return OdomVerdict(chk.event, reason)

    def odometry_healthy(self, t_ns: int, reason: str) -> str:
        """A healthy sample of an aligned piece (Phi may recover); returns the mode-change reason."""
        was = self.phi.phi
        self.phi.healthy(t_ns)
        return self.phi.reason if not was and self.phi.phi else reason

    def update(self, t_ns: int, aligned: bool, reason: str) -> None:
        """Apply Phi and Psi (as the strategy allows them) to the mode.

        ``next_reason`` (an alignment or a re-anchoring) is the reason of the next change into a
        mode with odometry: a re-anchoring happens while GNSS is unavailable (VIO_ONLY), and the
        change to FUSED it leads to comes a few accepted fixes later."""
        phi = self.phi.phi if self._strategy.uses_odometry else 0
        psi = self.psi.psi if self._strategy.fuses_gnss_once_aligned or not aligned else 0
        new = mode_for(aligned, phi, psi, self.gnss_started)
        if self.next_reason and new != self.modes.mode and new in (FusionMode.FUSED, FusionMode.VIO_ONLY):
            reason, self.next_reason = self.next_reason, ""
        self.modes.update(t_ns, aligned, phi, psi, reason, self.gnss_started)

    def fix(self, t_ns: int, accepted: bool, reason: str, aligned: bool) -> None:
        """A fix was accepted or refused: Psi, then the mode."""
        self.psi.fix(t_ns, accepted, reason)
        if accepted and self.gnss_only_start:
            self.gnss_started = True
        self.update(t_ns, aligned, self.psi.reason)
