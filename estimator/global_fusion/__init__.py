"""Global GNSS / local-odometry fusion (paper sections 3.1.3 and 3.4)."""

from gvio.estimator.global_fusion.calib import GnssCalibrationEstimate
from gvio.estimator.global_fusion.estimator import GlobalEstimator
from gvio.estimator.global_fusion.gating import GnssGate, chi2_threshold, sanitize_covariance

__all__ = ["GlobalEstimator", "GnssCalibrationEstimate", "GnssGate", "chi2_threshold", "sanitize_covariance"]
