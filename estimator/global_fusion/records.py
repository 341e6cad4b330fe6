"""Small typed records passed between the parts of the global estimator.

Positions are ENU metres unless the name says ``odom``; covariances are 3x3 ENU (m^2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class CheckedFix:
    """A fix that passed the intake checks: ENU position, usable covariance and its sigma_RMS."""

    t_ns: int
    p_enu_m: np.ndarray
    cov_enu_m2: np.ndarray
    sigma_rms_m: float


@dataclass(frozen=True, slots=True)
class AntennaPrediction:
    """Predicted antenna position at a fix's stamp, its covariance, and the odometry pose used
    (None when predicted from the GNSS track alone)."""

    p_enu_m: np.ndarray
    cov_enu_m2: np.ndarray
    T_odom_body: np.ndarray | None


@dataclass(frozen=True, slots=True)
class TrackedFix:
    """An accepted fix in the GNSS track (velocity, course, re-anchoring)."""

    t_ns: int
    p_enu_m: np.ndarray
    sigma_rms_m: float
    cov_enu_m2: np.ndarray


@dataclass(frozen=True, slots=True)
class AlignPair:
    """A fix and the antenna position the odometry gives at its stamp, for a 4-DOF alignment.

    ``decision`` is the fix's index in the decision history (-1 when not needed).
    """

    p_odom_antenna_m: np.ndarray
    p_enu_m: np.ndarray
    sigma_rms_m: float
    cov_enu_m2: np.ndarray | None = None
    t_ns: int = 0
    decision: int = -1


@dataclass(frozen=True, slots=True)
class ScalePair:
    """A fix and the raw (unscaled) odometry antenna position at its stamp, for the scale fit."""

    t_ns: int
    p_odom_antenna_m: np.ndarray
    p_enu_m: np.ndarray
    sigma_rms_m: float


@dataclass(frozen=True, slots=True)
class FixTie:
    """Where a fix meets the trajectory: the nearest keyframe at or before its true time."""

    keyframe: int
    T_kf_fix: np.ndarray  # pose at the fix's true time in the keyframe's body frame
    T_odom_fix: np.ndarray  # pose at the fix's true time in the odometry frame
    t_true_ns: int  # stamp minus the time offset in use
    t_offset_s: float  # the time offset used (0 when not estimated)


@dataclass(frozen=True, slots=True)
class CalibratedTie:
    """What a GNSS factor with online calibration needs besides the fix (``OnlineCalibration.add_gnss``)."""

    T_kf_fix: np.ndarray
    v_body_mps: np.ndarray
    omega_body_radps: np.ndarray
    t_offset_s: float


@dataclass(frozen=True, slots=True)
class PendingGnss:
    """A GNSS factor waiting for the next solve."""

    keyframe: int
    p_enu_m: np.ndarray
    lever_kf_m: np.ndarray  # lever arm moved into the keyframe's body frame
    cov_enu_m2: np.ndarray
    calibrated: CalibratedTie | None = None
    t_ns: int | None = None  # the fix's stamp: its factor can be removed later (``GraphWriter.unfuse``)
    offset_key: int | None = None  # fused through a receiver-offset state (``GraphWriter.attach_offset``)


@dataclass(frozen=True, slots=True)
class RejectedFix:
    """A chi-square refusal in the current run of refusals (for the re-anchoring test)."""

    t_ns: int
    innovation_m: np.ndarray
    p_enu_m: np.ndarray
    cov_enu_m2: np.ndarray
    cov_pred_m2: np.ndarray | None = None  # the prediction's covariance (ENU, m^2)


@dataclass(frozen=True, slots=True)
class PassedFix:
    """A fix that passed the chi-square test: its innovation against the odometry's prediction."""

    t_ns: int
    piece_id: int
    innovation_m: np.ndarray
    cov_enu_m2: np.ndarray
    cov_pred_m2: np.ndarray


@dataclass(frozen=True, slots=True)
class RefusedFix:
    """A chi-square refusal kept to be tested again in hindsight."""

    decision: int  # index in the decision history
    t_ns: int
    p_enu_m: np.ndarray
    cov_enu_m2: np.ndarray
    piece_id: int


@dataclass(frozen=True, slots=True)
class LastFused:
    """The last pose output from the fused odometry, with its velocity (continuity prior)."""

    t_ns: int
    T_enu_body: np.ndarray
    v_enu_mps: np.ndarray


@dataclass(frozen=True, slots=True)
class HindsightPass:
    """A kept refusal that passed the chi-square tests in hindsight, with its own statistic and
    the threshold it passed (3 dof)."""

    fix: RefusedFix
    chi2_stat: float
    chi2_threshold: float
