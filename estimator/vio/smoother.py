"""The sliding window's fixed-lag smoother: its construction, the readout of keyframe states
and of the newest keyframe's marginals (what marginalisation leaves on the remaining states)."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping

import gtsam
import numpy as np

from gvio.estimator.config import VioConfig
from gvio.estimator.vio.records import KeyframeState
from gvio.estimator.vio.window_factors import B, V, X

log = logging.getLogger(__name__)

__all__ = ["make_smoother", "read_marginals", "read_states"]


def make_smoother(config: VioConfig) -> tuple[float, gtsam.FixedLagSmoother]:
    """(lag, smoother): timestamps are keyframe indices, so the lag keeps ``window.keyframes``."""
    isam = gtsam.ISAM2Params()
    isam.setRelinearizeThreshold(config.window.smoother_relinearize_threshold)
    isam.relinearizeSkip = 1
    isam.findUnusedFactorSlots = True  # reuse the slots of marginalised factors
    if config.window.smoother_factorization.upper() == "QR":
        isam.setFactorization("QR")
    lag = float(config.window.keyframes) - 0.5
    smoother: gtsam.FixedLagSmoother
    if config.window.smoother_type == "batch":
        lm = gtsam.LevenbergMarquardtParams()
        lm.setMaxIterations(config.window.batch_smoother_iterations)
        smoother = gtsam.BatchFixedLagSmoother(lag, lm)
    else:
        smoother = gtsam.IncrementalFixedLagSmoother(lag, isam)
    return lag, smoother


def read_states(
    result: gtsam.Values, indices: Iterable[int], kf_t_ns: Mapping[int, int], states: dict[int, KeyframeState]
) -> None:
    """Write the keyframes ``indices`` found in ``result`` into ``states``."""
    for k in indices:
        if not result.exists(X(k)):
            continue
        bias = result.atConstantBias(B(k))
        states[k] = KeyframeState(
            index=k,
            t_ns=kf_t_ns[k],
            T_w_body=np.asarray(result.atPose3(X(k)).matrix(), dtype=float),
            v_w_mps=np.asarray(result.atVector(V(k)), float),
            bias_accel_mps2=np.asarray(bias.accelerometer(), float),
            bias_gyro_radps=np.asarray(bias.gyroscope(), float),
        )


def read_marginals(
    smoother: gtsam.FixedLagSmoother, index: int, t_ns: int
) -> tuple[np.ndarray | None, tuple[int, np.ndarray] | None]:
    """(6x6 pose marginal of keyframe ``index``: gtsam tangent rot, trans; body, and
    (t_ns, 6x6 bias marginal: accel, gyro)); None where the smoother cannot give it."""
    if not hasattr(smoother, "marginalCovariance"):
        return None, None
    try:
        cov = np.asarray(smoother.marginalCovariance(X(index)), float)
    except RuntimeError as exc:
        log.debug("marginal covariance failed: %s", exc)
        return None, None
    try:
        bias = (t_ns, np.asarray(smoother.marginalCovariance(B(index)), float))
    except RuntimeError as exc:
        log.debug("bias marginal failed: %s", exc)
        return cov, None
    return cov, bias
