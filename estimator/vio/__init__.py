"""Monocular visual-inertial odometry (paper sections 3.1-3.3).

Front-end (:mod:`.frontend`), IMU preintegration helpers (:mod:`.preintegration`) and stage-1
static initialisation (:mod:`.static_init`); the back-end (structure from motion, alignment,
sliding window, :class:`VioEstimator`) builds on them in :mod:`.sfm`, :mod:`.alignment`,
:mod:`.window` and :mod:`.vio`.
"""

from gvio.estimator.vio.frontend import FeatureTracker, TrackedFrame, undistort_points
from gvio.estimator.vio.preintegration import (
    ImuBuffer,
    ImuGap,
    PreintegratedImu,
    gap_threshold_s,
    make_bias,
    make_preintegration_params,
    preintegrate,
)
from gvio.estimator.vio.static_init import EARTH_RATE_RADPS, StaticInitializer, StaticInitResult, estimate_static

_BACKEND = {"VioEstimator", "VioOutput", "InitReport"}


def __getattr__(name: str):
    """The back-end (``estimator.vio.vio``) is imported lazily, on first use, so that the
    front-end modules import on their own."""
    if name in _BACKEND:
        from gvio.estimator.vio import vio as _vio

        return getattr(_vio, name)
    raise AttributeError(f"module 'gvio.estimator.vio' has no attribute {name!r}")


__all__ = [
    "EARTH_RATE_RADPS",
    "FeatureTracker",
    "ImuBuffer",
    "ImuGap",
    "InitReport",
    "PreintegratedImu",
    "StaticInitResult",
    "StaticInitializer",
    "TrackedFrame",
    "VioEstimator",
    "VioOutput",
    "estimate_static",
    "gap_threshold_s",
    "make_bias",
    "make_preintegration_params",
    "preintegrate",
    "undistort_points",
]
