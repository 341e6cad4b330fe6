"""GNSS gating (paper Eqs. 21-23), with the statistically consistent covariance.

Step 1 (Eq. 21): the fix's status must be valid (NavSatFix ``status >= min_status``; the paper's
"status > 0" is its receiver's numbering) and ``sigma_RMS = sqrt(trace(P)/3)`` must not exceed
the threshold.

Step 2 (Eq. 23): a chi-square test on the last ``p`` fixes (3p degrees of freedom) at the
configured confidence, threshold from ``scipy.stats.chi2.ppf``.

Covariance used (differs from the paper's Eq. 22 on purpose): Eq. 22 puts square roots of the
horizontal variances (metres) on the diagonal next to a vertical variance (m^2), so its
"information matrix" is not the inverse of any covariance and the statistic is not chi-square
distributed. We use the fix's full 3x3 ENU covariance ``R`` as reported (m^2) plus, by default,
the covariance of the predicted antenna position ``H P H^T`` from the smoother's marginal:
the innovation ``r = z - h(x_pred)`` of a correct fix is ``N(0, R + H P H^T)``, so
``r^T (R + H P H^T)^-1 r`` is chi-square with 3 DOF, and the sum over p independent innovations
is chi-square with 3p DOF. Using ``R`` alone (``use_prediction_covariance: false``) rejects
every good fix once the prediction has drifted after an outage.

The window holds the current fix and the innovation statistics of the previous ``p-1`` fixes
that reached the test (accepted or rejected by it), as in the paper: a persistent offset
(multipath) is then detected with far more power than fix by fix, at the price of rejecting up
to ``p-1`` clean fixes after an isolated outlier.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.stats import chi2

from gvio.estimator.config import GnssGatingConfig
from gvio.estimator.types import CovarianceType, GnssFix

_COV_TYPES = frozenset(int(c) for c in CovarianceType)


@lru_cache(maxsize=256)
def chi2_threshold(confidence: float, dof: int) -> float:
    """Upper ``confidence`` quantile of the chi-square distribution with ``dof`` degrees of freedom."""
    return float(chi2.ppf(confidence, dof))


@dataclass(frozen=True, slots=True)
class CheckedCovariance:
    """A fix's usable ENU covariance (m^2) and, when it had to be replaced, why."""

    cov_enu_m2: np.ndarray
    sigma_rms_m: float
    replaced_reason: str | None


def sanitize_covariance(fix: GnssFix, default_sigma_m: float) -> CheckedCovariance:
    """The fix's covariance as a usable SPD matrix, or the configured default with a reason.

    Unknown type (0) or a type outside 0..3, non-finite, zero or negative diagonal, or a matrix
    that is not positive definite -> ``default_sigma_m^2 I``. ``DIAGONAL_KNOWN`` uses the diagonal.
    """
    reason: str | None = None
    ctype = int(fix.covariance_type)
    try:
        cov = np.asarray(fix.cov_enu_m2, dtype=float).reshape(3, 3)
    except (ValueError, TypeError):
        cov = None
    if ctype not in _COV_TYPES:
        reason = f"unknown covariance type {ctype}"
    elif ctype == CovarianceType.UNKNOWN:
        reason = "covariance type UNKNOWN"
    elif cov is None or not math.isfinite(float(cov.sum())):
        reason = "non-finite covariance"
    elif min(cov[0, 0], cov[1, 1], cov[2, 2]) <= 0.0:
        reason = "zero or negative covariance"
    elif ctype == CovarianceType.DIAGONAL_KNOWN:
        cov = np.diag(np.diag(cov))  # positive diagonal: positive definite
    else:
        cov = 0.5 * (cov + cov.T)
        try:
            np.linalg.cholesky(cov)
        except np.linalg.LinAlgError:
            reason = "covariance not positive definite"
    if reason is not None or cov is None:  # (no matrix: a reason was given)
        cov = np.eye(3) * default_sigma_m**2
    return CheckedCovariance(cov, float(math.sqrt(np.trace(cov) / 3.0)), reason)


def mahalanobis_sq(r: np.ndarray, S: np.ndarray) -> float:
    """``r^T S^-1 r`` by Cholesky (``np.linalg.LinAlgError`` when S is not positive definite).

    3x3 (every GNSS innovation) in closed form: numpy's factorisation and solve cost ~20 us of
    call overhead each, per fix."""
    if S.shape != (3, 3):
        L = np.linalg.cholesky(S)
        y = np.linalg.solve(L, r)
        return float(y @ y)
    a, b, c = float(S[0, 0]), float(S[1, 0]), float(S[2, 0])
    d, e, f = float(S[1, 1]), float(S[2, 1]), float(S[2, 2])
    if not a > 0.0:
        raise np.linalg.LinAlgError("Matrix is not positive definite")
    l11 = math.sqrt(a)
    l21, l31 = b / l11, c / l11
    q = d - l21 * l21
    if not q > 0.0:
        raise np.linalg.LinAlgError("Matrix is not positive definite")
    l22 = math.sqrt(q)
    l32 = (e - l31 * l21) / l22
    q = f - l31 * l31 - l32 * l32
    if not q > 0.0:
        raise np.linalg.LinAlgError("Matrix is not positive definite")
    l33 = math.sqrt(q)
    y1 = float(r[0]) / l11
    y2 = (float(r[1]) - l21 * y1) / l22
    y3 = (float(r[2]) - l31 * y1 - l32 * y2) / l33
    return y1 * y1 + y2 * y2 + y3 * y3


class GnssGate:
    """Stateful gating: Eq. 21 checks and the windowed chi-square test (Eq. 23).

    Thresholds are read from ``config`` at every call, so ``config`` can be replaced between
    fixes (live sliders).
    """

    def __init__(self, config: GnssGatingConfig) -> None:
        self.config = config
        self._stats: deque[float] = deque(maxlen=64)
        self.counts: Counter[str] = Counter()

    def check_status_and_sigma(self, fix: GnssFix, cov: CheckedCovariance) -> str | None:
        """Eq. 21; returns the rejection reason or None."""
        if int(fix.status) < self.config.min_status:
            return f"invalid status {int(fix.status)}"
        if cov.sigma_rms_m > self.config.sigma_rms_threshold_m:
            return f"sigma_rms {cov.sigma_rms_m:.2f} m > {self.config.sigma_rms_threshold_m:.2f} m"
        return None

    def window_test(self, stat_current: float) -> tuple[float, float, bool]:
        """Eq. 23 over the current fix and the previous p-1 tested ones: (E, threshold, passed)."""
        p = self.config.chi2_window
        prev = list(self._stats)[-(p - 1) :] if p > 1 else []
        E = stat_current + float(sum(prev))
        dof = 3 * (len(prev) + 1)
        thr = chi2_threshold(self.config.chi2_confidence, dof)
        return E, thr, E <= thr

    def record(self, stat: float) -> None:
        """Remember a tested fix's own innovation statistic for the window."""
        if math.isfinite(stat):
            self._stats.append(stat)

    def reset_window(self) -> None:
        """Forget the window (e.g. after re-anchoring a new segment)."""
        self._stats.clear()
