"""After chi-square refusals: re-anchoring when GNSS is consistently right, and fixes accepted in hindsight.

Two ways out of a run of refused fixes:

* *Re-anchoring* (``stuck``): GNSS has disagreed with the estimate for ``reanchor_after_s``,
  consistently (the recent innovations agree with each other within twice their sigma): the
  estimate is wrong, not the fixes. The current piece is restarted under a loose prior shifted
  onto them (``EnuAnchoring.reanchor_from_gnss``).
* *Hindsight* (``regate``): after an outlier burst (multipath) the prediction can be off by
  more than the gate allows, so clean fixes after it are refused too until the window
  statistic recovers. Once ``hindsight_after_fixes`` fixes have been accepted since the last
  chi-square refusal, each refused fix whose keyframe is still in the smoother's window gets
  its statistic again, against the current estimate of its keyframe moved to its time, and is
  fused when it passes the gate's own two tests in hindsight: alone (3 dof) and over at least
  one run of up to ``chi2_window`` consecutive refused fixes that contains it (3 dof each, as
  Eq. 23). The window keeps a burst out whose fixes report a covariance large enough for each
  to pass alone; a clean fix right after a burst has a run of clean ones after it. The others
  are kept for the next test until their keyframe leaves the window. The causal output already
  given is not changed; the smoothed trajectory and everything after are.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.global_fusion.gating import chi2_threshold, mahalanobis_sq
from gvio.estimator.global_fusion.odometry import OdomPiece
from gvio.estimator.global_fusion.records import HindsightPass, RefusedFix, RejectedFix
from gvio.estimator.global_fusion.writer import GraphWriter
from gvio.estimator.types import seconds


class RefusedFixes:
    """The current run of chi-square refusals and the refusals kept for the hindsight test."""

    def __init__(self, config: GlobalFusionConfig, writer: GraphWriter) -> None:
        self.config = config
        self._writer = writer
        self.run: list[RejectedFix] = []  # chi-square refusals in a row
        self._hindsight: deque[RefusedFix] = deque()
        self._accepted_run = 0  # fixes accepted since the last chi-square refusal
        self.hindsight_accepted = 0

    def refused(self, fix: RejectedFix, keep: RefusedFix | None) -> None:
        """A chi-square refusal; ``keep``: also keep it for the hindsight test."""
        self.run.append(fix)
        self._accepted_run = 0
        if keep is not None:
            self._hindsight.append(keep)
            lag_ns = int(self.config.smoother_lag_s * 1e9)  # older ones cannot be fused any more
            while self._hindsight and fix.t_ns - self._hindsight[0].t_ns > lag_ns:
                self._hindsight.popleft()

    def passed(self) -> None:
        """A fix passed the chi-square test (or had none): the run of refusals is over."""
        self.run.clear()

    def fused(self) -> bool:
        """A fix was fused; returns whether the hindsight test is due."""
        self._accepted_run += 1
        return bool(self._hindsight) and self._accepted_run % self.config.gating.hindsight_after_fixes == 0

    def stuck(self, phi: int, piece: OdomPiece | None) -> bool:
        """GNSS has disagreed with the estimate for ``reanchor_after_s``, consistently: we are wrong."""
        run = self.run
        c = self.config
        if not run or seconds(run[-1].t_ns - run[0].t_ns) < c.reanchor_after_s or len(run) < 10:
            return False
        if not (phi and piece is not None and piece.in_graph):
            return False
        recent = np.array([r.innovation_m for r in run if seconds(run[-1].t_ns - r.t_ns) <= 3.0])
        spread = float(np.sqrt(np.mean(np.sum((recent - recent.mean(axis=0)) ** 2, axis=1))))
        sigma = float(np.sqrt(np.mean([np.trace(r.cov_enu_m2) for r in run[-len(recent) :]])))
        return spread <= 2.0 * sigma

    def recent(self) -> list[RejectedFix]:
        """The refusals of the last 3 s of the run (what re-anchoring moves onto)."""
        return [r for r in self.run if seconds(self.run[-1].t_ns - r.t_ns) <= 3.0]

    def regate(self, piece: OdomPiece | None) -> list[HindsightPass]:
        """Test the kept refusals again against the estimate as it is now (module docstring);
        fuses those that pass and returns them with the statistic they passed with."""
        gate = self.config.gating
        w = self._writer
        L = w.lever_now()
        items, stats = [], []
        for item in self._hindsight:
            if piece is None or item.piece_id != piece.id:
                continue
            tie = w.fix_tie(item.t_ns)
            T_kf = None if tie is None else w.estimate_in_window(tie.keyframe)
            if tie is None or T_kf is None:
                continue
            T = T_kf @ tie.T_kf_fix
            P = w.antenna_cov(T[:3, :3], L)
            items.append(item)
            stats.append(
                mahalanobis_sq(
                    item.p_enu_m - (T[:3, :3] @ L + T[:3, 3]), item.cov_enu_m2 if P is None else item.cov_enu_m2 + P
                )
            )
        keep: deque[RefusedFix] = deque()
        accepted: list[HindsightPass] = []
        p = gate.chi2_window
        thr = [chi2_threshold(gate.chi2_confidence, 3 * n) for n in range(1, p + 1)]  # by run length
        for j, item in enumerate(items):
            # every run of up to p consecutive refused fixes that contains j (shorter at the ends)
            wins = [stats[a : a + p] for a in range(max(0, j - p + 1), j + 1)]
            if stats[j] > thr[0] or not any(sum(win) <= thr[len(win) - 1] for win in wins):
                keep.append(item)
                continue
            if not w.attach(item.t_ns, item.p_enu_m, item.cov_enu_m2, note_motion=False):
                continue
            accepted.append(HindsightPass(item, stats[j], thr[0]))
            self.hindsight_accepted += 1
        self._hindsight = keep
        return accepted
