"""What the VIO returns and what its parts pass each other: statuses, :class:`VioOutput`,
:class:`InitReport`, and the sliding window's :class:`KeyframeState`, :class:`LandmarkPrior`,
:class:`Stage1Force`, :class:`WindowInit`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import gtsam
import numpy as np

from gvio.estimator.types import OdometrySample

__all__ = [
    "FAILED",
    "INIT_DYNAMIC",
    "INIT_STATIC",
    "TRACKING",
    "WAITING_FOR_IMU",
    "InitReport",
    "KeyframeState",
    "LandmarkPrior",
    "Stage1Force",
    "VioOutput",
    "WindowInit",
]

TRACKING = "tracking"
FAILED = "failed"
WAITING_FOR_IMU = "waiting_for_imu"
INIT_STATIC = "initializing_static"
INIT_DYNAMIC = "initializing_dynamic"


@dataclass(frozen=True)
class InitReport:
    """What the dynamic initialisation found (reported once, when it completes)."""

    t_ns: int
    segment_id: int
    scale: float  # metres per SfM unit from the linear alignment
    scale_sigma_rel: float  # its relative standard deviation (from the linear system)
    scale_correction: float  # path-length ratio after / before the visual-inertial BA
    gravity_norm_linear_mps2: float  # |g| from the unconstrained linear solve
    bias_gyro_radps: np.ndarray
    bias_accel_mps2: np.ndarray
    n_keyframes: int
    n_landmarks: int
    sfm_reprojection_rms_px: float
    sfm_ms: float
    alignment_ms: float
    window_ms: float
    total_ms: float  # wall clock
    total_cpu_ms: float  # CPU time of this process (the machine may be shared)
    attempts: int  # attempts in this segment, this one included
    static_seeded: bool  # stage-1 (static) biases were available as seeds
    gravity_prior: str | None = None  # "static" / "previous_segment" / None: source of the gravity prior


@dataclass(frozen=True)
class VioOutput:
    """The VIO's result for one camera frame.

    ``T_odom_body`` / ``v_odom_mps`` are in the segment's odometry frame {W} (z up, origin and
    yaw of the first keyframe of the segment); identity / zeros while initialising.
    ``cov_pose`` is the 6x6 pose covariance in ROS order (x, y, z, rot_x, rot_y, rot_z) in
    the odometry frame (from the newest keyframe's marginal; reused between keyframes).
    ``track_*`` are the front-end's features of this frame (for the viewer).
    """

    t_ns: int
    status: str
    segment_id: int
    T_odom_body: np.ndarray
    v_odom_mps: np.ndarray
    bias_gyro_radps: np.ndarray
    bias_accel_mps2: np.ndarray
    cov_pose: np.ndarray | None
    failed: bool
    is_keyframe: bool
    detail: str
    frontend_status: str
    track_ids: np.ndarray
    track_uv_px: np.ndarray
    track_ages: np.ndarray
    n_tracked_landmarks: int = 0
    init_report: InitReport | None = None
    frontend_ms: float = 0.0
    backend_ms: float = 0.0
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def valid(self) -> bool:
        """True when the pose is a VIO estimate (tracking, or the last pose at a failure)."""
        return self.status in (TRACKING, FAILED)

    def to_odometry_sample(self) -> OdometrySample | None:
        """The pose as local odometry for the global estimator (None while initialising)."""
        if not self.valid:
            return None
        return OdometrySample(
            t_ns=self.t_ns,
            T_odom_body=self.T_odom_body,
            segment_id=self.segment_id,
            cov_pose=self.cov_pose,
            v_odom_mps=self.v_odom_mps,
            failed=self.failed,
        )


class LandmarkPrior(NamedTuple):
    """Prior on a new landmark: isotropic sigma max(``sigma_floor_m``, ``depth_fraction`` x depth)."""

    sigma_floor_m: float
    depth_fraction: float


@dataclass(frozen=True)
class Stage1Force:
    """Stage 1's specific force for the first window (:func:`static_specific_force_factor`)."""

    R_ref_body: np.ndarray  # gyro rotation from the standstill body to the first keyframe's body
    f_ref_mps2: np.ndarray  # the specific force measured at the standstill (standstill body)
    sigma_mps2: float


@dataclass(frozen=True)
class WindowInit:
    """What :meth:`SlidingWindow.initialize` reports."""

    graph_ms: float
    ba_ms: float
    smoother_ms: float
    scale_correction: float  # path length after the visual-inertial BA / that of the alignment
    n_landmarks: int
    n_observations: int


@dataclass(frozen=True)
class KeyframeState:
    """Estimated state of one keyframe in {W} (the VIO odometry frame)."""

    index: int
    t_ns: int
    T_w_body: np.ndarray
    v_w_mps: np.ndarray
    bias_accel_mps2: np.ndarray
    bias_gyro_radps: np.ndarray

    @property
    def nav_state(self) -> gtsam.NavState:
        return gtsam.NavState(gtsam.Rot3(self.T_w_body[:3, :3]), self.T_w_body[:3, 3], self.v_w_mps)

    @property
    def bias(self) -> gtsam.imuBias.ConstantBias:
        return gtsam.imuBias.ConstantBias(self.bias_accel_mps2, self.bias_gyro_radps)
