"""Adaptive fusion modes (paper Eq. 20) with hysteresis.

``Phi`` (odometry usable) drops to 0 at once on a failure or break and returns to 1 only after
``recovery_s`` of healthy odometry. ``Psi`` (GNSS usable) drops to 0 when no fix has been
accepted for ``gnss_timeout_s`` (a single rejected fix does not flip it) and returns to 1 after
``psi_recover_fixes`` consecutive accepted fixes. The mode is a function of (aligned, Phi, Psi):

============  =====  =====  ===================================================
mode          Phi    Psi    output
============  =====  =====  ===================================================
INITIALIZING  any    any    none: the odometry-to-ENU alignment is not known yet
FUSED         1      1      latest alignment x local pose
VIO_ONLY      1      0      latest alignment x local pose (no GNSS factors)
GNSS_ONLY     0      1      GNSS position, heading from GNSS course (degraded)
GNSS_ONLY     0      0      coasting on the last GNSS velocity (degraded)
============  =====  =====  ===================================================

INITIALIZING is left once and never re-entered.
"""

from __future__ import annotations

from gvio.estimator.types import FusionMode, ModeChange, seconds


def mode_for(aligned: bool, phi: int, psi: int) -> FusionMode:
    """The mode implied by the alignment state and the two adaptive coefficients."""
    if not aligned:
        return FusionMode.INITIALIZING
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

    def update(self, t_ns: int, aligned: bool, phi: int, psi: int, reason: str) -> ModeChange | None:
        """Apply the current coefficients; returns the change when the mode changed."""
        self.phi, self.psi = phi, psi
        new = mode_for(aligned, phi, psi)
        if new == self.mode:
            return None
        if new == FusionMode.GNSS_ONLY and not psi:
            reason = f"{reason}; GNSS unavailable too: coasting"
        ch = ModeChange(t_ns, new, phi, psi, reason)
        self.mode = new
        self._pending.append(ch)
        self.history.append(ch)
        return ch

    def drain(self) -> list[ModeChange]:
        out, self._pending = self._pending, []
        return out
