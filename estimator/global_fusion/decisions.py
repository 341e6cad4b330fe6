"""The decision history: every fix's ``GnssDecision``, in the order the fixes came."""

from __future__ import annotations

import dataclasses

from gvio.estimator.types import GnssDecision


class DecisionLog:
    """Every decision so far; later revisions of a decision (the first alignment's outliers,
    fixes accepted in hindsight) go through ``outlier_of_alignment`` / ``accepted_in_hindsight``."""

    def __init__(self) -> None:
        self.decisions: list[GnssDecision] = []

    def __len__(self) -> int:
        return len(self.decisions)

    def append(self, d: GnssDecision) -> None:
        self.decisions.append(d)

    def outlier_of_alignment(self, index: int) -> None:
        """The fix at ``index``, provisionally accepted, is an outlier of the first alignment."""
        d = self.decisions[index]
        self.decisions[index] = GnssDecision(
            d.t_ns, d.p_enu_m, d.sigma_rms_m, d.chi2_stat, d.chi2_threshold, False, "outlier of the initial alignment"
        )

    def accepted_in_hindsight(self, index: int) -> None:
        """The fix at ``index``, refused by the chi-square test, passed it in hindsight and was fused."""
        d = self.decisions[index]
        self.decisions[index] = dataclasses.replace(d, accepted=True, reason=f"accepted in hindsight ({d.reason})")
