"""The decision history: every fix's ``GnssDecision``, and every later revision of one.

A decision is final once returned. When the estimator changes its mind about a fix later (the
first alignment judges the fixes it was fitted to; a refused fix passes the chi-square test in
hindsight; a fused fix turns out to be the first of a receiver's offset step and its factor is
taken out of the graph), it appends a *revision*: a new ``GnssDecision`` with ``revises_t_ns`` naming the fix
and its own reason. The history holds both, in the order they were made; the latest word on
each fix (``latest``) says whether it was finally fused (a fix kept for the first alignment is
not accepted until the alignment's revision says so; a fused fix refused in hindsight is not).
"""

from __future__ import annotations

from gvio.estimator.types import GnssDecision

_NAN = float("nan")

PROVISIONAL = "provisional: kept for the initial alignment"


class DecisionLog:
    """Decisions and revisions in order; the latest word on each fix; revisions not yet drained."""

    def __init__(self) -> None:
        self.history: list[GnssDecision] = []
        self._latest: list[GnssDecision] = []  # per fix, in fix order
        self._fix_t: list[int] = []  # stamp of each fix
        self._undrained: list[GnssDecision] = []

    def __len__(self) -> int:
        """Number of fixes decided (the index the next fix will have)."""
        return len(self._latest)

    def append(self, d: GnssDecision) -> None:
        """A fix's own decision."""
        self.history.append(d)
        self._latest.append(d)
        self._fix_t.append(d.t_ns)

    def latest(self) -> list[GnssDecision]:
        """One per fix, in fix order: its revision when it had one, else its decision."""
        return list(self._latest)

    def drain_revisions(self) -> list[GnssDecision]:
        """Revisions made since the last call."""
        out, self._undrained = self._undrained, []
        return out

    def judged_by_alignment(self, index: int, t_ns: int, inlier: bool) -> None:
        """The first alignment's verdict on fix ``index`` (kept provisionally for it), at ``t_ns``."""
        reason = "accepted by the initial alignment" if inlier else "outlier of the initial alignment"
        self._revise(index, t_ns, inlier, reason, _NAN, _NAN)

    def dropped_before_alignment(self, index: int, t_ns: int) -> None:
        """Fix ``index``, kept for the first alignment, is dropped: the odometry restarted before it."""
        self._revise(index, t_ns, False, "not used: the odometry restarted before the initial alignment", _NAN, _NAN)

    def accepted_in_hindsight(self, index: int, t_ns: int, chi2_stat: float, chi2_threshold: float) -> None:
        """Fix ``index``, refused by the chi-square test, passed it in hindsight at ``t_ns`` and is fused."""
        was = self._latest[index].reason
        reason = f"accepted in hindsight: chi2 {chi2_stat:.1f} <= {chi2_threshold:.1f} (was {was})"
        self._revise(index, t_ns, True, reason, chi2_stat, chi2_threshold)

    def refused_in_hindsight(self, t_fix_ns: int, t_ns: int, reason: str) -> bool:
        """The fix stamped ``t_fix_ns``, fused, is taken out of the graph at ``t_ns`` for ``reason``
        (the most recent fix of that stamp); False when there is no such fused fix."""
        for index in range(len(self._fix_t) - 1, -1, -1):
            if self._fix_t[index] == t_fix_ns:
                if not self._latest[index].accepted:
                    return False
                was = self._latest[index].reason
                self._revise(index, t_ns, False, f"{reason} (was {was})", _NAN, _NAN)
                return True
        return False

    def _revise(self, index: int, t_ns: int, accepted: bool, reason: str, stat: float, thr: float) -> None:
        d = self._latest[index]
        r = GnssDecision(t_ns, d.p_enu_m, d.sigma_rms_m, stat, thr, accepted, reason, revises_t_ns=self._fix_t[index])
        self.history.append(r)
        self._latest[index] = r
        self._undrained.append(r)
