"""Typed measurements and results exchanged between the app shell and the estimator.

Conventions (see docs/log-format.md for the full statement):

* Times are integer nanoseconds of log time (``t_ns``).
* ``T_a_b`` is a 4x4 homogeneous transform taking coordinates in frame ``b`` to frame ``a``
  (so ``p_a = T_a_b @ p_b``); ``R_a_b`` its rotation, ``p_a_b`` the position of ``b``'s origin
  in ``a``.
* Frames: ``body`` = IMU = ROS ``base_link`` (x forward, y left, z up for a vehicle);
  ``camera`` = optical frame (x right, y down, z forward); ``gnss`` = antenna phase centre;
  ``enu`` = local East-North-Up tangent frame at a stated WGS84 origin; ``odom`` = the frame
  of one segment of a local odometry source.
* 6x6 pose covariances in ROS order (x, y, z, rot_x, rot_y, rot_z), m^2 and rad^2, unless the
  field name says ``_tangent`` (gtsam Pose3 order: rot then trans, body frame).

Everything here is a frozen dataclass holding numpy arrays; arrays are not copied, callers
must not mutate them after construction.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum, IntEnum
from typing import Any

import numpy as np

NS_PER_S = 1_000_000_000


def seconds(t_ns: int) -> float:
    """Nanoseconds to seconds (float)."""
    return t_ns / NS_PER_S


def nanoseconds(t_s: float) -> int:
    """Seconds to integer nanoseconds, rounded to nearest."""
    return int(round(t_s * NS_PER_S))


# --------------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class CameraIntrinsics:
    """Pinhole intrinsics with ROS ``plumb_bob`` distortion (k1, k2, p1, p2, k3)."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    distortion_model: str = "plumb_bob"
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        return np.asarray(self.distortion, dtype=float)


@dataclass(frozen=True, slots=True)
class ImuNoise:
    """Continuous-time IMU noise (Kalibr / gtsam convention).

    Per-sample standard deviation at rate f is ``density * sqrt(f)``.
    """

    gyro_noise_density_radps_rthz: float = 1.0e-4
    accel_noise_density_mps2_rthz: float = 1.0e-3
    gyro_random_walk_radps2_rthz: float = 1.0e-5
    accel_random_walk_mps3_rthz: float = 1.0e-4


@dataclass(frozen=True, slots=True)
class Calibration:
    """Sensor rig calibration, as read from the log (and the config where the log is silent)."""

    T_body_camera: np.ndarray = field(default_factory=lambda: np.eye(4))
    p_body_gnss_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    camera: CameraIntrinsics | None = None
    imu_noise: ImuNoise = field(default_factory=ImuNoise)
    imu_rate_hz: float | None = None
    gravity_mps2: float = 9.80665


# --------------------------------------------------------------------------------------------
# Measurements
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU sample in the body frame.

    ``accel_mps2`` is specific force (includes the reaction to gravity: about +9.81 on z at rest).
    """

    t_ns: int
    gyro_radps: np.ndarray
    accel_mps2: np.ndarray


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """One grey image (uint8, HxW). Intrinsics are those of ``Calibration.camera``."""

    t_ns: int
    image_gray: np.ndarray
    camera_id: str = "camera"


class GnssStatus(IntEnum):
    """sensor_msgs/NavSatStatus values."""

    NO_FIX = -1
    FIX = 0
    SBAS_FIX = 1
    GBAS_FIX = 2


class CovarianceType(IntEnum):
    """sensor_msgs/NavSatFix position_covariance_type values."""

    UNKNOWN = 0
    APPROXIMATED = 1
    DIAGONAL_KNOWN = 2
    KNOWN = 3


@dataclass(frozen=True, slots=True)
class GnssFix:
    """A WGS84 position fix of the antenna.

    ``cov_enu_m2`` is the 3x3 position covariance in ENU order (m^2), as NavSatFix stores it.
    """

    t_ns: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    cov_enu_m2: np.ndarray
    status: int = GnssStatus.FIX
    covariance_type: int = CovarianceType.DIAGONAL_KNOWN


@dataclass(frozen=True, slots=True)
class OdometrySample:
    """A pose of the body in the frame of one local-odometry segment.

    ``segment_id`` changes whenever the source resets (new local frame). ``cov_pose`` is the
    6x6 pose covariance in ROS order or None when the source gives none. ``failed`` is the
    source's own failure flag.
    """

    t_ns: int
    T_odom_body: np.ndarray
    segment_id: int = 0
    cov_pose: np.ndarray | None = None
    v_odom_mps: np.ndarray | None = None
    failed: bool = False


@dataclass(frozen=True, slots=True)
class GroundTruthPose:
    """True body pose in the log's ENU frame (origin in the ``gvio`` metadata record)."""

    t_ns: int
    T_enu_body: np.ndarray
    v_enu_mps: np.ndarray | None = None
    omega_body_radps: np.ndarray | None = None


Measurement = ImuSample | CameraFrame | GnssFix | OdometrySample | GroundTruthPose


# --------------------------------------------------------------------------------------------
# Results of the global estimator
# --------------------------------------------------------------------------------------------
class FusionMode(str, Enum):
    """Operating mode of the global estimator (paper Eq. 20: Phi, Psi)."""

    INITIALIZING = "INITIALIZING"
    FUSED = "FUSED"  # Phi = 1, Psi = 1
    VIO_ONLY = "VIO_ONLY"  # Phi = 1, Psi = 0
    GNSS_ONLY = "GNSS_ONLY"  # Phi = 0, Psi = 1


class DeferredCovariance:
    """A covariance computed when it is first read (``value()``): ``fn(*args)``, then kept.

    For a result produced at a high rate that most callers never read (the covariance of every
    global pose, in a re-fusion). ``fn`` is a pure module-level function, so that the object
    pickles and gives the same bytes whenever it is read. Two threads reading it at once may
    both compute it (the same value); the function and its arguments are one attribute, so
    neither sees one without the other."""

    __slots__ = ("_job", "_value")

    def __init__(self, fn: Callable[..., np.ndarray], *args: Any) -> None:
        self._job: tuple[Callable[..., np.ndarray], tuple] | None = (fn, args)
        self._value: np.ndarray | None = None

    def value(self) -> np.ndarray:
        job = self._job
        if job is not None:
            self._value = job[0](*job[1])
            self._job = None  # after the value: whoever sees no job sees the value
        assert self._value is not None
        return self._value


@dataclass(frozen=True, slots=True)
class GlobalPose:
    """Causal global pose of the body in ENU, published at odometry rate.

    ``cov_tangent`` is the 6x6 marginal covariance in gtsam Pose3 order (rot, trans; body frame)
    or None before the solver has one; it is held in ``cov``, as a matrix or as a
    ``DeferredCovariance`` computed when ``cov_tangent`` is first read.
    """

    t_ns: int
    T_enu_body: np.ndarray
    mode: FusionMode
    segment_id: int = 0
    cov: np.ndarray | DeferredCovariance | None = None
    orientation_degraded: bool = False

    @property
    def cov_tangent(self) -> np.ndarray | None:
        c = self.cov
        return c.value() if isinstance(c, DeferredCovariance) else c


@dataclass(frozen=True, slots=True)
class GnssDecision:
    """What the global estimator did with one fix; final once returned.

    ``accepted``: the fix is fused (or, for the first alignment, used by its fit). A fix kept
    for the first alignment is not accepted yet ("provisional: kept for the initial alignment").

    A later change of mind is a new decision, a *revision*, with ``revises_t_ns`` = the stamp of
    the fix it revises: ``t_ns`` is then the log time at which it was made, position and sigma
    are the fix's, ``accepted`` says whether the fix is fused from then on, and the chi-square
    fields hold the test that made the revision (NaN when none). Revisions: the first alignment's
    verdict on each fix it was fitted to ("accepted by the initial alignment", "outlier of the
    initial alignment") and a chi-square refusal fused in hindsight ("accepted in hindsight ...").
    """

    t_ns: int
    p_enu_m: np.ndarray
    sigma_rms_m: float
    chi2_stat: float
    chi2_threshold: float
    accepted: bool
    reason: str
    revises_t_ns: int | None = None  # set on a revision: the stamp of the fix it revises

    @property
    def is_revision(self) -> bool:
        return self.revises_t_ns is not None


@dataclass(frozen=True, slots=True)
class ModeChange:
    """A transition of the fusion mode, with Phi (odometry usable) and Psi (GNSS usable)."""

    t_ns: int
    mode: FusionMode
    phi: int
    psi: int
    reason: str
