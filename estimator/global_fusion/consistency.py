"""How fast the estimate really drifts between fixes: the scale of the prediction's growth.

Between two fused fixes the covariance of the predicted antenna grows with the odometry
factors: ``P(t) = P_ref + G(t)``, ``P_ref`` the prediction's covariance at the last accepted
fix, ``G`` what the odometry's sigmas add since. Without a source covariance (VINS-Fusion
publishes none) those sigmas are configured, not measured, and may be far from the source's
real drift; the graph keeps them (the odometry noise scale, ``odom_noise``, only raises them),
but two decisions need the real growth: whether a stretch of fixes that disagrees with the
prediction is explained by the estimate's own drift (re-anchoring, ``recovery``), and the
covariance a pose reports between fixes (``output``).

The first fix accepted after a gap of at least ``GAP_S`` without one, on the same odometry
piece, measures it: its innovation ``r`` has ``E[r^T r] = tr R + tr P_ref + k tr G`` with ``R``
the fix's covariance and ``k`` the scale of the growth; each fix's excess
``r^T r - tr R - tr P_ref`` is clipped at 4x what its prediction explains (one multipath fix
after an outage cannot blow it up). Two estimates of ``k`` come from the same gaps, because the
two decisions err on opposite sides:

* ``k`` (re-anchoring): the ratio of the sums of the excess and of ``tr G``, from a prior
  ``k = 1`` worth ``PRIOR_TRACE_M2`` of growth. One outage whose growth dwarfs the fix noise
  decides it: a stretch of fixes is taken for the estimate's drift only if the drift measured
  so far explains it, and a receiver offset must not be re-anchored onto.
* ``k_reported`` (the reported covariance) when the odometry factors' rotation sigma is measured
  (``odom_yaw_noise_measured``; else ``k``): the mean of each gap's ``excess / tr G`` weighted by
  ``(tr G / tr S)^2``, ``tr S = tr R + tr P_ref + tr G`` (the share of the innovation's variance
  the growth makes), from a prior ``k = 1`` worth ``PRIOR_GAPS`` gaps of full weight. A gap of a
  few seconds, whose innovation is noise of the fix's size, says almost nothing (in the ratio of
  the sums three of them can cancel an outage and pin ``k`` at its floor), and a handful of
  outages are a few degrees of freedom: one or two cannot say that the odometry drifts 10x less
  than its sigmas, which a covariance reported through the next outage would then claim. The
  prior ``k = 1`` assumes factors whose sigmas are near the source's: with the configured ones
  (several times too loose on a source without a covariance) it would make the covariance in
  the outages too large instead.

Both are bounded to ``[K_MIN, K_MAX]``.
"""

from __future__ import annotations

import math

import numpy as np

from gvio.estimator.types import seconds


def _psd_part(M: np.ndarray) -> np.ndarray:
    """The positive semi-definite part of a symmetric matrix (negative eigenvalues set to 0)."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    return (V * np.clip(w, 0.0, None)) @ V.T


def drift_scaled(k: float, P_ref: np.ndarray, P_now: np.ndarray) -> np.ndarray:
    """``P_now`` with its growth since ``P_ref`` scaled by ``k``: for ``k <= 1`` the convex mix
    ``(1 - k) P_ref + k P_now`` (positive definite whenever both are), above it ``P_now`` plus
    ``k - 1`` times the positive part of the growth."""
    P_ref, P_now = np.asarray(P_ref, dtype=float), np.asarray(P_now, dtype=float)
    if k <= 1.0:
        return (1.0 - k) * P_ref + k * P_now
    return P_now + (k - 1.0) * _psd_part(P_now - P_ref)


class DriftConsistency:
    """The measured scale ``k`` of the prediction's covariance growth between fixes."""

    GAP_S = 3.0  # a fix this long after the previous accepted one measures the growth
    PRIOR_TRACE_M2 = 10.0  # weight of the prior k = 1 of ``k``, as growth (m^2)
    PRIOR_GAPS = 0.5  # weight of the prior k = 1 of ``k_reported``, as gaps of full weight
    K_MIN = 0.01  # the odometry's sigmas at most 10x too loose
    K_MAX = 4.0  # or 2x too tight

    def __init__(self, weighted_report: bool = False) -> None:
        self._weighted_report = weighted_report  # ``k_reported`` weighted gap by gap, else ``k``
        self._num = self.PRIOR_TRACE_M2
        self._den = self.PRIOR_TRACE_M2
        self._num_reported = self.PRIOR_GAPS
        self._den_reported = self.PRIOR_GAPS
        self.events = 0  # fixes after a gap that measured the growth
        self._last_t_ns: int | None = None
        self._last_piece: int | None = None
        self._last_P: np.ndarray | None = None

    @property
    def k(self) -> float:
        """The scale of the growth of the prediction's covariance (on variances), for deciding
        whether the estimate's drift explains a stretch of fixes."""
        return min(max(self._num / self._den, self.K_MIN), self.K_MAX)

    @property
    def k_reported(self) -> float:
        """The scale for the covariance a pose reports: weighted gap by gap, or ``k``."""
        if not self._weighted_report:
            return self.k
        return min(max(self._num_reported / self._den_reported, self.K_MIN), self.K_MAX)

    def growth(self, P_ref: np.ndarray, P_now: np.ndarray) -> np.ndarray:
        """``P_now - P_ref``, its positive part (both the same kind of covariance)."""
        return _psd_part(np.asarray(P_now, dtype=float) - np.asarray(P_ref, dtype=float))

    def honest(self, P_ref: np.ndarray, P_now: np.ndarray) -> np.ndarray:
        """``P_now`` with its growth since ``P_ref`` scaled by ``k`` (``drift_scaled``): what the
        re-anchoring test takes for the estimate's own drift."""
        return drift_scaled(self.k, P_ref, P_now)

    def accepted(
        self, t_ns: int, piece_id: int | None, innovation_m: np.ndarray, cov_fix_m2: np.ndarray, cov_pred_m2: np.ndarray
    ) -> None:
        """A fix passed the gate against the odometry's prediction (ENU, m, m^2)."""
        P = np.asarray(cov_pred_m2, dtype=float)
        if (
            piece_id is not None
            and self._last_piece == piece_id
            and self._last_t_ns is not None
            and self._last_P is not None
            and seconds(t_ns - self._last_t_ns) >= self.GAP_S
        ):
            tr_g = float(np.trace(self.growth(self._last_P, P)))
            tr_r = float(np.trace(cov_fix_m2))
            tr_ref = float(np.trace(self._last_P))
            e2 = float(innovation_m @ innovation_m)
            if tr_g > 0.0 and all(math.isfinite(x) for x in (tr_g, tr_r, tr_ref, e2)):
                tr_s = tr_r + tr_ref + tr_g
                excess = min(e2, 4.0 * tr_s) - tr_r - tr_ref
                self._num += excess
                self._den += tr_g
                w = (tr_g / tr_s) ** 2
                self._num_reported += w * excess / tr_g
                self._den_reported += w
                self.events += 1
        self._last_t_ns, self._last_piece, self._last_P = t_ns, piece_id, P
