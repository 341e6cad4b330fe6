"""GNSS gating: chi-square thresholds against scipy, Eq. 21 checks, covariance sanitising, window."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from gvio.estimator.config import GnssGatingConfig
from gvio.estimator.global_fusion.gating import GnssGate, chi2_threshold, mahalanobis_sq, sanitize_covariance
from gvio.estimator.types import CovarianceType, GnssFix, GnssStatus


def fix(cov=None, status=GnssStatus.FIX, ctype=CovarianceType.DIAGONAL_KNOWN):
    return GnssFix(0, 48.0, 11.0, 500.0, np.diag([1.0, 1.0, 2.25]) if cov is None else cov, int(status), int(ctype))


@pytest.mark.parametrize("conf", [0.9, 0.95, 0.99, 0.999])
@pytest.mark.parametrize("p", [1, 2, 5, 10])
def test_chi2_threshold_matches_scipy(conf, p):
    assert chi2_threshold(conf, 3 * p) == pytest.approx(chi2.ppf(conf, 3 * p), rel=1e-12)


def test_chi2_threshold_table_values():
    # the values every GNSS paper quotes (IC-GVINS uses 7.815 for 3 DOF at 95 %)
    assert chi2_threshold(0.95, 3) == pytest.approx(7.815, abs=1e-3)
    assert chi2_threshold(0.99, 3) == pytest.approx(11.345, abs=1e-3)
    assert chi2_threshold(0.95, 15) == pytest.approx(24.996, abs=1e-3)


def test_mahalanobis_uses_full_covariance():
    S = np.array([[4.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 9.0]])
    r = np.array([1.0, -2.0, 3.0])
    assert mahalanobis_sq(r, S) == pytest.approx(float(r @ np.linalg.solve(S, r)))


def test_false_alarm_rate_is_the_confidence():
    rng = np.random.default_rng(0)
    S = np.diag([1.0, 1.0, 4.0])
    L = np.linalg.cholesky(S)
    stats = np.array([mahalanobis_sq(L @ rng.normal(size=3), S) for _ in range(20000)])
    assert np.mean(stats > chi2_threshold(0.95, 3)) == pytest.approx(0.05, abs=0.006)


def test_sigma_rms_is_eq21():
    c = sanitize_covariance(fix(np.diag([1.0, 4.0, 9.0])), 2.0)
    assert c.sigma_rms_m == pytest.approx(math.sqrt((1 + 4 + 9) / 3))
    assert c.replaced_reason is None


@pytest.mark.parametrize(
    "cov,ctype,reason",
    [
        (np.zeros((3, 3)), CovarianceType.DIAGONAL_KNOWN, "zero or negative covariance"),
        (np.diag([-1.0, 1.0, 1.0]), CovarianceType.DIAGONAL_KNOWN, "zero or negative covariance"),
        (np.diag([1.0, 1.0, 1.0]), CovarianceType.UNKNOWN, "covariance type UNKNOWN"),
        (np.diag([1.0, 1.0, 1.0]), 7, "unknown covariance type 7"),
        (np.full((3, 3), np.nan), CovarianceType.KNOWN, "non-finite covariance"),
        (
            np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
            CovarianceType.KNOWN,
            "covariance not positive definite",
        ),
    ],
)
def test_bad_covariances_get_the_default(cov, ctype, reason):
    c = sanitize_covariance(fix(cov, ctype=ctype), 2.0)
    assert c.replaced_reason == reason
    assert np.allclose(c.cov_enu_m2, np.eye(3) * 4.0)


def test_diagonal_known_ignores_off_diagonals_known_keeps_them():
    cov = np.array([[1.0, 0.5, 0.0], [0.5, 1.0, 0.0], [0.0, 0.0, 1.0]])
    assert sanitize_covariance(fix(cov, ctype=CovarianceType.DIAGONAL_KNOWN), 2.0).cov_enu_m2[0, 1] == 0.0
    assert sanitize_covariance(fix(cov, ctype=CovarianceType.KNOWN), 2.0).cov_enu_m2[0, 1] == 0.5


def test_status_and_sigma_checks():
    g = GnssGate(GnssGatingConfig(sigma_rms_threshold_m=3.0))
    ok = fix()
    assert g.check_status_and_sigma(ok, sanitize_covariance(ok, 2.0)) is None
    bad = fix(status=GnssStatus.NO_FIX)
    assert g.check_status_and_sigma(bad, sanitize_covariance(bad, 2.0)) == "invalid status -1"
    wide = fix(np.diag([16.0, 16.0, 16.0]))
    assert g.check_status_and_sigma(wide, sanitize_covariance(wide, 2.0)).startswith("sigma_rms 4.00 m > 3.00 m")


def test_window_sums_the_last_p_innovations_with_3p_dof():
    g = GnssGate(GnssGatingConfig(chi2_window=3))
    E, thr, ok = g.window_test(2.0)
    assert (E, thr, ok) == (2.0, pytest.approx(chi2.ppf(0.95, 3)), True)
    for s in (2.0, 3.0, 4.0):
        g.record(s)
    E, thr, ok = g.window_test(1.0)  # current + previous p-1 = 2 tested
    assert E == pytest.approx(8.0) and thr == pytest.approx(chi2.ppf(0.95, 9))
    # a single 30 m outlier with a 1 m sigma fails the window even among good fixes
    assert not g.window_test(900.0)[2]
    # a persistent 5 m offset with 1.5 m sigma (11 per fix) is not caught fix by fix at 95 % ...
    assert GnssGate(GnssGatingConfig(chi2_window=1)).window_test(11.0 - 3.5)[2]
    # ... but is over a window of five such fixes (sum 37.5 > 25.0)
    g5 = GnssGate(GnssGatingConfig(chi2_window=5))
    for _ in range(4):
        g5.record(7.5)
    assert not g5.window_test(7.5)[2]
    g.reset_window()
    assert g.window_test(1.0)[1] == pytest.approx(chi2.ppf(0.95, 3))
