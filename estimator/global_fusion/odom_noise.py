"""How noisy the odometry is when its source does not say: a bounded scale of the configured
sigmas, estimated online from the GNSS innovations.

Without a usable source covariance (VINS-Fusion publishes zeros; ``odom_covariance: ignore``)
the odometry factors carry the configured sigmas (``odom_sigma_*``), which may be far from the
source's real drift: too tight and the chi-square gate refuses good fixes once the estimate has
drifted (after an outage above all), too loose and it passes outliers. The innovation of a
correct fix against the odometry's prediction, ``r = z - h(x)``, has
``E[r^T r] = tr(R) + tr(H P H^T)``, where ``R`` is the fix's reported covariance and
``H P H^T`` the prediction's, which grows with the odometry factors' covariance. The part of
``r^T r`` that ``R`` does not explain, over the part ``H P H^T`` predicts, estimates the square
of the factor by which the configured odometry sigmas are off. Each fix's ratio is referred to
the scale in use when its prediction was made (the prediction's covariance was built with it),
sums fade over ``odom_noise_memory_fixes`` fixes, each fix's unexplained part is clipped (one
multipath fix cannot blow it up), the estimate replaces 1 from the ``MIN_FIXES``-th fix on (a
count, not a summed variance: with a confident prediction the faded sum of ``tr(H P H^T)``
stays small, and those are the predictions that most need a larger scale) and the scale stays
within ``odom_noise_scale_bounds``.
"""

from __future__ import annotations

import math

import numpy as np

from gvio.estimator.config import GlobalFusionConfig


class OdometryNoiseScale:
    """The factor applied to the configured odometry sigmas (1 until enough fixes were seen)."""

    MIN_FIXES = 50  # innovations seen before the estimate replaces 1

    def __init__(self, config: GlobalFusionConfig, enabled: bool) -> None:
        self.enabled = enabled
        lo, hi = config.odom_noise_scale_bounds
        self._lo2, self._hi2 = lo * lo, hi * hi
        self._fade = 1.0 - 1.0 / config.odom_noise_memory_fixes
        self._num = 0.0  # faded sum of k^2 * (r^T r - tr R)
        self._den = 0.0  # faded sum of tr(H P H^T)
        self.k2 = 1.0
        self.fixes = 0  # innovations seen
        self.used = False  # whether a factor was built with the scale (no source covariance)

    @property
    def scale(self) -> float:
        """The factor on the configured sigmas (not on the variances)."""
        return math.sqrt(self.k2)

    def observe(self, innovation_m: np.ndarray, cov_fix_m2: np.ndarray, cov_pred_m2: np.ndarray) -> None:
        """One accepted fix's innovation against the odometry's prediction (ENU, m)."""
        if not self.enabled:
            return
        tr_p = float(np.trace(cov_pred_m2))
        tr_r = float(np.trace(cov_fix_m2))
        e2 = float(innovation_m @ innovation_m)
        if not (math.isfinite(tr_p) and math.isfinite(tr_r) and math.isfinite(e2)) or tr_p <= 0.0:
            return
        # at most 4x what the prediction and the fix together explain: a robust clip
        excess = min(e2, 4.0 * (tr_r + tr_p)) - tr_r
        self._num = self._fade * self._num + self.k2 * excess
        self._den = self._fade * self._den + tr_p
        self.fixes += 1
        if self.fixes >= self.MIN_FIXES:
            self.k2 = min(max(self._num / self._den, self._lo2), self._hi2)
