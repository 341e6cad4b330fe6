"""How noisy the odometry is when its source does not say: a bounded scale of the configured
sigmas, estimated online from the GNSS innovations.

Without a usable source covariance (VINS-Fusion publishes zeros; ``odom_covariance: ignore``)
the odometry factors carry the configured sigmas (``odom_sigma_*``), which may be far from the
source's real drift: too tight and the chi-square gate refuses good fixes once the estimate has
drifted; too loose and the heading of the newest keyframe rests on the last few seconds of
fixes only, so that every GNSS gap is driven on a heading a degree or more off. The innovation
of a correct fix against the odometry's prediction, ``r = z - h(x)``, has
``E[r^T r] = tr R + tr(H P H^T)``, ``R`` the fix's reported covariance, ``H P H^T`` the
prediction's.

What the odometry adds shows where it dwarfs the fix noise: across a gap. The first fix
accepted at least ``GAP_S`` after the previous accepted one, on the same odometry piece,
measures it (as ``consistency.DriftConsistency`` does for the reported covariance): its
prediction's covariance is ``P_ref + G``, ``P_ref`` the prediction's at the previous accepted
fix and ``G`` what the odometry factors added since, built with the scale ``s`` in use, so
``s^2 (r^T r - a tr R - tr P_ref) / tr G`` is that gap's estimate of the squared scale
``(true / configured)^2``. The squared scale is their mean weighted by ``(tr G / tr S)^2``, ``S``
the innovation's covariance (a gap whose growth is small against the fix noise says little; one
r^T r of three degrees of freedom is a noisy measure even so), from a prior ``s = 1`` worth
``PRIOR_GAPS`` gaps of full weight, fading over ``GAP_MEMORY`` gaps, each ``r^T r`` clipped at 4x
what the fix and the prediction explain (one multipath fix after an outage cannot blow it up),
and bounded by ``odom_noise_scale_bounds``. Only the first fix after a gap counts: the fixes
after it share its prediction's error.

``a`` is how far the receiver's reported variances are off (not applied; it keeps a pessimistic
receiver, the common case, from reading as precise odometry, and an optimistic one as noisy
odometry): from every accepted fix, ``E[r^T r] = a tr R + tr(H P H^T)``, a weighted fit (weights
``1 / (a tr R + tr(H P H^T))^2``, the inverse of the variance of ``r^T r`` up to a constant)
fading over ``odom_noise_memory_fixes`` fixes, from a prior ``a = 1`` worth ``PRIOR_FIXES_A``
fixes; a fix whose prediction is far more certain than the fix (a steady 5-10 Hz stream) gives
``a`` almost alone.
"""

from __future__ import annotations

import math

import numpy as np

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.types import seconds


def _psd_trace(M: np.ndarray) -> float:
    """Trace of the positive semi-definite part of a symmetric matrix."""
    w = np.linalg.eigvalsh(0.5 * (M + M.T))
    return float(np.sum(np.clip(w, 0.0, None)))


class OdometryNoiseScale:
    """The factor applied to the configured odometry sigmas (1 until gaps have measured it)."""

    GAP_S = 3.0  # the first fix accepted this long after the previous one measures the growth
    PRIOR_GAPS = 1.0  # weight of the prior scale 1, as gaps whose growth dwarfs the fix noise
    GAP_MEMORY = 20.0  # gaps over which the growth sums fade (1/e)
    PRIOR_FIXES_A = 20.0  # weight of the prior a = 1, as fixes whose prediction is certain

    def __init__(self, config: GlobalFusionConfig, enabled: bool) -> None:
        self.enabled = enabled
        lo, hi = config.odom_noise_scale_bounds
        self._lo2, self._hi2 = lo * lo, hi * hi
        self._fade_fix = 1.0 - 1.0 / config.odom_noise_memory_fixes
        self._fade_gap = 1.0 - 1.0 / self.GAP_MEMORY
        self._num = self.PRIOR_GAPS  # faded weighted sum of the gaps' squared scales
        self._den = self.PRIOR_GAPS  # faded sum of their weights
        self._a_num = self.PRIOR_FIXES_A  # faded sums of the fit of a
        self._a_den = self.PRIOR_FIXES_A
        self.k2 = 1.0  # the square of the scale in use
        self.receiver_variance_scale = 1.0  # a
        self.fixes = 0  # innovations seen
        self.gaps = 0  # fixes after a gap that measured the growth
        self._last: tuple[int, int | None, np.ndarray] | None = None  # (t_ns, piece, P) of the last fix

    @property
    def scale(self) -> float:
        """The factor on the configured sigmas (not on the variances)."""
        return math.sqrt(self.k2)

    def observe(
        self,
        innovation_m: np.ndarray,
        cov_fix_m2: np.ndarray,
        cov_pred_m2: np.ndarray,
        t_ns: int | None = None,
        piece_id: int | None = None,
    ) -> None:
        """One accepted fix's innovation against the odometry's prediction (ENU, m), stamped
        ``t_ns`` on odometry piece ``piece_id`` (without a stamp it only informs ``a``)."""
        if not self.enabled:
            return
        P = np.asarray(cov_pred_m2, dtype=float)
        tr_p = float(np.trace(P))
        tr_r = float(np.trace(cov_fix_m2))
        e2 = float(innovation_m @ innovation_m)
        if not (math.isfinite(tr_p) and math.isfinite(tr_r) and math.isfinite(e2)) or tr_p <= 0.0 or tr_r <= 0.0:
            return
        e2 = min(e2, 4.0 * (tr_r + tr_p))  # a robust clip
        self.fixes += 1
        # a, from every fix
        w = 1.0 / (self.receiver_variance_scale * tr_r + tr_p) ** 2
        self._a_num = self._fade_fix * self._a_num + w * tr_r * (e2 - tr_p)
        self._a_den = self._fade_fix * self._a_den + w * tr_r * tr_r
        self.receiver_variance_scale = max(self._a_num / self._a_den, 1e-3)
        # the scale, from the first fix after a gap
        last, self._last = self._last, (t_ns, piece_id, P) if t_ns is not None else None
        if last is None or t_ns is None or piece_id is None or last[1] != piece_id:
            return
        if seconds(t_ns - last[0]) < self.GAP_S:
            return
        P_ref = last[2]
        tr_g = _psd_trace(P - P_ref)
        if not (tr_g > 0.0 and math.isfinite(tr_g)):
            return
        excess = e2 - self.receiver_variance_scale * tr_r - float(np.trace(P_ref))
        # this gap's squared scale, weighted by the part of the innovation's variance the growth
        # makes (a gap short against the fix noise says little)
        w = (tr_g / (self.receiver_variance_scale * tr_r + tr_p)) ** 2
        self._num = self._fade_gap * self._num + w * self.k2 * excess / tr_g
        self._den = self._fade_gap * self._den + w
        self.gaps += 1
        self.k2 = min(max(self._num / self._den, self._lo2), self._hi2)
