"""GNSS intake: the checks every fix goes through before it can be fused.

In order: finite, in-range coordinates; a stamp later than the previous fix's; a usable
covariance (``gating.sanitize_covariance``: replaced by the default with a counted reason);
the status and sigma_RMS gate (Eq. 21; with ``always`` only an invalid status is refused); the
ENU origin at the first fix that passes; then, with a prediction, the windowed chi-square test
(Eq. 23). A refusal is returned as its final ``GnssDecision``.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pymap3d

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.global_fusion.gating import GnssGate, mahalanobis_sq, sanitize_covariance
from gvio.estimator.global_fusion.prepared import PreparedInputs
from gvio.estimator.global_fusion.records import AntennaPrediction, CheckedFix
from gvio.estimator.global_fusion.strategy import FusionStrategy
from gvio.estimator.types import GnssDecision, GnssFix

_NAN = float("nan")


def refusal(
    t_ns: int,
    reason: str,
    p_enu_m: np.ndarray | None = None,
    sigma_rms_m: float = _NAN,
    chi2_stat: float = _NAN,
    chi2_threshold: float = _NAN,
) -> GnssDecision:
    """The decision that refuses a fix (position NaN when it was not converted to ENU)."""
    p = np.full(3, _NAN) if p_enu_m is None else p_enu_m
    return GnssDecision(t_ns, p, sigma_rms_m, chi2_stat, chi2_threshold, False, reason)


def enu_of(fix: GnssFix, origin_lla: tuple[float, float, float], origin_ecef: tuple[float, float, float]) -> np.ndarray:
    """The fix's ENU position (m) about ``origin_lla`` (ECEF ``origin_ecef``): pymap3d.geodetic2enu's
    own steps, with the origin's ECEF position computed once."""
    x, y, z = pymap3d.geodetic2ecef(fix.lat_deg, fix.lon_deg, fix.alt_m)
    x0, y0, z0 = origin_ecef
    e, n, u = pymap3d.uvw2enu(x - x0, y - y0, z - z0, *origin_lla[:2])
    return np.array([e, n, u], dtype=float)


class GnssIntake:
    """Stateful checks of each fix (stamp order, ENU origin, chi-square window)."""

    def __init__(
        self,
        config: GlobalFusionConfig,
        strategy: FusionStrategy,
        skipped: Counter[str],
        prepared: PreparedInputs | None = None,
    ) -> None:
        self.config = config
        self.prepared = prepared  # per-fix results kept across re-fusions (``prepared``)
        self._strategy = strategy
        self._skipped = skipped
        self.gate = GnssGate(config.gating)
        self.enu_origin_lla: tuple[float, float, float] | None = None
        self._last_fix_t: int | None = None
        self._origin_ecef: tuple[float, float, float] | None = None  # of ``enu_origin_lla``

    def set_config(self, config: GlobalFusionConfig) -> None:
        self.config = config
        self.gate.config = config.gating

    def check(self, fix: GnssFix) -> CheckedFix | GnssDecision:
        """The fix in ENU with a usable covariance, or its refusal (bad input counted in ``skipped``)."""
        t = fix.t_ns
        if not all(math.isfinite(v) for v in (fix.lat_deg, fix.lon_deg, fix.alt_m)) or abs(fix.lat_deg) > 90:
            return self.counted(refusal(t, "bad coordinates (NaN, infinite or out of range)"))
        if self._last_fix_t is not None and t <= self._last_fix_t:
            return self.counted(refusal(t, "duplicate stamp" if t == self._last_fix_t else "backwards stamp"))
        self._last_fix_t = t
        pp = self.prepared
        default_sigma_m = self.config.gating.default_sigma_m
        chk = sanitize_covariance(fix, default_sigma_m) if pp is None else pp.fix_covariance(fix, default_sigma_m)
        if chk.replaced_reason:
            self._skipped[f"gnss: {chk.replaced_reason}: default covariance used"] += 1
        if self._strategy.gates_status_and_sigma:
            gate_reason = self.gate.check_status_and_sigma(fix, chk)
        else:
            gate_reason = f"invalid status {int(fix.status)}" if int(fix.status) < 0 else None
        if self.enu_origin_lla is None:
            if gate_reason is not None:
                return refusal(t, gate_reason, sigma_rms_m=chk.sigma_rms_m)
            self.enu_origin_lla = (float(fix.lat_deg), float(fix.lon_deg), float(fix.alt_m))
        if self._origin_ecef is None:
            self._origin_ecef = pymap3d.geodetic2ecef(*self.enu_origin_lla)
        origin, origin_ecef = self.enu_origin_lla, self._origin_ecef
        if pp is None:
            p_enu = enu_of(fix, origin, origin_ecef)
        else:
            p_enu = pp.fix_enu(fix, origin, lambda f: enu_of(f, origin, origin_ecef))
        if gate_reason is not None:
            return refusal(t, gate_reason, p_enu, chk.sigma_rms_m)
        return CheckedFix(t, p_enu, chk.cov_enu_m2, chk.sigma_rms_m)

    def chi2_test(self, fix: CheckedFix, pred: AntennaPrediction) -> tuple[float, float, bool]:
        """Eq. 23 over this fix and the previous tested ones: (E, threshold, passed)."""
        S = fix.cov_enu_m2 + (pred.cov_enu_m2 if self.config.gating.use_prediction_covariance else 0.0)
        own = mahalanobis_sq(fix.p_enu_m - pred.p_enu_m, S)
        E, thr, ok = self.gate.window_test(own)
        self.gate.record(own)
        return E, thr, ok

    def counted(self, d: GnssDecision) -> GnssDecision:
        """Count a refusal for a reason outside the gate (bad input, no odometry) in ``skipped``."""
        self._skipped[f"gnss: {d.reason}"] += 1
        return d
