"""Local odometry sources built in the app (for data that has no VIO or wheel odometry of its own).

``SpeedGyroOdometry``: planar dead reckoning from a vehicle speed (CAN bus, wheel speed) and an
IMU's gyroscope, for comma2k19 and any log with speed and IMU. It is causal (each output uses only
data up to its time stamp) and reports an honest covariance from an error-state model with the
residual gyro bias and the speed scale error as states.

Model (body = IMU frame, FLU):
* The up direction in the body frame is the low-passed accelerometer (specific force) minus the
  vehicle's own acceleration (dv/dt of the speed along x, centripetal ``w x v``), so a phone
  mounted at an angle still yields the yaw rate about the vertical: ``yaw_rate = gyro . up``.
* The vehicle moves along the body x axis projected on the level plane with the measured speed
  (no side slip; a yaw misalignment of the mount is a constant rotation of the whole track,
  which a global estimator's alignment absorbs; it is not estimated here).
* The pose is planar: ``z = 0``; roll and pitch come from the gravity direction; the variance of
  z grows with the distance travelled (unknown road grade), that of roll and pitch with time.
* The covariance written with each pose is, by default, **per-step** (the simulator's convention,
  metadata ``odom_covariance``): the covariance of the motion since the previous output, in the
  previous body frame, from the same error state restarted at every output (the bias and scale
  keep their marginal uncertainty). ``covariance: absolute`` gives ROS's meaning instead: the
  covariance of the pose in the odometry frame, which grows with the distance. (For a source whose
  errors are driven by a constant bias, the difference of two absolute covariances is never a
  valid covariance of the motion between them, so consumers need the per-step form.)
* When the speed stays below ``stationary_speed_mps`` for ``stationary_min_s``, the gyro bias is
  re-estimated from the samples at rest (zero-velocity update of the bias).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Sequence
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from gvio.estimator.types import ImuSample, OdometrySample


class SpeedGyroOdometryConfig(BaseModel):
    """Noise model and rates of ``SpeedGyroOdometry`` (units in the names)."""

    model_config = ConfigDict(extra="forbid")

    rate_hz: float = Field(20.0, gt=0, description="output rate")
    gyro_noise_density_radps_rthz: float = Field(
        2.0e-3, gt=0, description="white noise of the yaw rate, incl. vibration"
    )
    gyro_bias_sigma_radps: float = Field(
        1.0e-3, ge=0, description="residual yaw-rate bias after the source's calibration"
    )
    gyro_bias_walk_radps2_rthz: float = Field(1.0e-5, ge=0)
    speed_noise_density_mps_rthz: float = Field(0.02, gt=0)
    speed_scale_sigma: float = Field(0.01, ge=0, description="relative scale error of the speed signal")
    mount_yaw_sigma_rad: float = Field(
        0.02,
        ge=0,
        description="yaw misalignment of the IMU mount against the "
        "direction of travel (not estimated): a sideways error of each step",
    )
    tilt_sigma_rad: float = Field(0.02, gt=0, description="initial roll/pitch uncertainty of the gravity direction")
    tilt_walk_rad_rts: float = Field(
        0.005, gt=0, description="random walk of the tilt error (grade changes, accelerations)"
    )
    grade_sigma: float = Field(0.03, ge=0, description="unknown road grade: z sigma per metre travelled")
    z_walk_m_rts: float = Field(0.001, gt=0, description="random walk of z at standstill")
    gravity_tau_s: float = Field(10.0, gt=0, description="time constant of the up-direction low-pass")
    covariance: Literal["per-step", "absolute"] = Field(
        "per-step",
        description="per-step: covariance of each pose relative to the previous output, in the previous "
        "body frame (the simulator's convention); absolute: of the pose in the odometry frame (ROS)",
    )
    stationary_speed_mps: float = Field(0.05, ge=0)
    stationary_min_s: float = Field(1.0, gt=0)


def resolve_odom_source(
    requested: str, *, has_odom: bool, has_images: bool, has_imu: bool, vio_ready: bool = True
) -> str:
    """The local odometry to fuse: ``log`` (the log's /odom) or ``vio`` (our VIO on IMU + images).

    ``auto`` (the default of ``gvio run`` / ``gvio serve``) takes the VIO whenever the log has
    camera images and IMU and the VIO has its calibration (``vio_ready``: camera intrinsics and
    extrinsics), otherwise the log's /odom (or none: GNSS only); ``log`` / ``vio`` are returned as
    asked (the caller checks that the log has what they need).
    """
    if requested != "auto":
        return requested
    return "vio" if has_images and has_imu and vio_ready else "log"


def _R_level_body(up_body: np.ndarray) -> np.ndarray:
    """Smallest rotation taking the body's measured up vector to +z (no yaw)."""
    u = up_body / np.linalg.norm(up_body)
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(u, z))
    axis = np.cross(u, z)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    ang = math.atan2(s, c)
    return np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * (K @ K)


class SpeedGyroOdometry:
    """Causal planar dead reckoning from speed + gyro with an honest covariance.

    Feed IMU samples and speed samples in time order (``feed_imu``, ``feed_speed``); each
    ``feed_imu`` may return an ``OdometrySample`` (at ``rate_hz``). ``run`` does it for whole arrays.
    """

    def __init__(self, config: SpeedGyroOdometryConfig | None = None, segment_id: int = 0) -> None:
        self.cfg = config or SpeedGyroOdometryConfig()
        self.segment_id = segment_id
        self._t_ns: int | None = None
        self._speed_mps: float | None = None
        self._speed_t_ns: int | None = None
        self._up: np.ndarray | None = None
        self._accel_long = 0.0  # dv/dt of the speed signal (m/s^2)
        self._x = np.zeros(3)  # x, y (m), yaw (rad) in the odometry frame
        # error state: x, y, yaw, residual yaw-rate bias, speed scale
        self._P = np.diag([0.0, 0.0, 0.0, self.cfg.gyro_bias_sigma_radps**2, self.cfg.speed_scale_sigma**2])
        self._P_step = self._P.copy()  # the same error state, reset at every output (per-step covariance)
        self._step_dist_m = 0.0
        self._step_s = 0.0
        self._yaw_out = 0.0  # heading at the previous output
        self._bias = 0.0
        self._dist_m = 0.0
        self._elapsed_s = 0.0
        self._still_since: int | None = None
        self._still_rates: list[float] = []
        self._next_out_ns: int | None = None
        self.bias_updates = 0

    # -------------------------------------------------------------------------- inputs
    def feed_speed(self, t_ns: int, speed_mps: float) -> None:
        """A vehicle speed sample (held until the next one)."""
        if not math.isfinite(speed_mps):
            return
        if self._speed_mps is not None and self._speed_t_ns is not None and t_ns > self._speed_t_ns:
            dt = (t_ns - self._speed_t_ns) * 1e-9
            beta = min(1.0, dt / 0.2)  # 0.2 s low-pass of the finite-difference acceleration
            self._accel_long = (1 - beta) * self._accel_long + beta * (float(speed_mps) - self._speed_mps) / dt
        self._speed_mps = float(speed_mps)
        self._speed_t_ns = int(t_ns)

    def feed_imu(self, s: ImuSample) -> OdometrySample | None:
        """Integrates up to this sample; returns a pose when one is due."""
        a = np.asarray(s.accel_mps2, dtype=float)
        w = np.asarray(s.gyro_radps, dtype=float)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(w))):
            return None
        cfg = self.cfg
        if self._up is None:
            self._up = a.copy()
        if self._t_ns is None or self._speed_mps is None:
            self._t_ns = s.t_ns
            return None
        dt = (s.t_ns - self._t_ns) * 1e-9
        if dt <= 0:
            return None
        self._t_ns = s.t_ns
        v = self._speed_mps
        # gravity reaction = specific force minus the vehicle's own acceleration (dv/dt along x and
        # the centripetal w x v), so that sustained turns and braking do not tilt the up vector
        a_kin = np.array([self._accel_long, 0.0, 0.0]) + np.cross(w, np.array([v, 0.0, 0.0]))
        alpha = min(1.0, dt / cfg.gravity_tau_s)
        self._up = (1 - alpha) * self._up + alpha * (a - a_kin)
        up = self._up / np.linalg.norm(self._up)
        rate = float(np.dot(w, up))
        self._stationary(s.t_ns, v, rate)
        yaw = self._x[2]
        c, sn = math.cos(yaw), math.sin(yaw)
        # error-state propagation (Jacobians at the current estimate)
        F = np.eye(5)
        F[0, 2] = -v * sn * dt
        F[1, 2] = v * c * dt
        F[0, 4] = v * c * dt
        F[1, 4] = v * sn * dt
        F[2, 3] = -dt
        Q = np.zeros((5, 5))
        qv = cfg.speed_noise_density_mps_rthz**2 * dt
        Q[0, 0] = qv * c * c
        Q[1, 1] = qv * sn * sn
        Q[0, 1] = Q[1, 0] = qv * c * sn
        Q[2, 2] = cfg.gyro_noise_density_radps_rthz**2 * dt
        Q[3, 3] = cfg.gyro_bias_walk_radps2_rthz**2 * dt
        self._P = F @ self._P @ F.T + Q
        self._P_step = F @ self._P_step @ F.T + Q
        # nominal state (midpoint heading)
        yaw_mid = yaw + 0.5 * (rate - self._bias) * dt
        self._x[0] += v * math.cos(yaw_mid) * dt
        self._x[1] += v * math.sin(yaw_mid) * dt
        self._x[2] = yaw + (rate - self._bias) * dt
        self._dist_m += abs(v) * dt
        self._elapsed_s += dt
        self._step_dist_m += abs(v) * dt
        self._step_s += dt
        if self._next_out_ns is None:
            self._next_out_ns = s.t_ns
        if s.t_ns >= self._next_out_ns:
            self._next_out_ns += int(round(1e9 / cfg.rate_hz))
            if self._next_out_ns <= s.t_ns:
                self._next_out_ns = s.t_ns + int(round(1e9 / cfg.rate_hz))
            return self._sample(s.t_ns, up, v, rate)
        return None

    def _stationary(self, t_ns: int, v: float, rate: float) -> None:
        cfg = self.cfg
        if abs(v) < cfg.stationary_speed_mps:
            if self._still_since is None:
                self._still_since = t_ns
                self._still_rates = []
            self._still_rates.append(rate)
            return
        if (
            self._still_since is not None
            and (t_ns - self._still_since) * 1e-9 >= cfg.stationary_min_s
            and len(self._still_rates) >= 10
        ):
            self._bias = float(np.mean(self._still_rates))
            # variance of the mean of white noise over the time at rest
            var = cfg.gyro_noise_density_radps_rthz**2 / max((t_ns - self._still_since) * 1e-9, 1e-3)
            for P in (self._P, self._P_step):
                P[3, :] = 0.0
                P[:, 3] = 0.0
                P[3, 3] = var
            self.bias_updates += 1
        self._still_since = None
        self._still_rates = []

    def absolute_cov(self) -> np.ndarray:
        """6x6 covariance (ROS order) of the current pose in the odometry frame."""
        cfg = self.cfg
        return self._cov6(
            self._P[:3, :3],
            (cfg.grade_sigma * self._dist_m) ** 2 + cfg.z_walk_m_rts**2 * self._elapsed_s + 1e-4,
            cfg.tilt_sigma_rad**2 + cfg.tilt_walk_rad_rts**2 * self._elapsed_s,
        )

    @staticmethod
    def _cov6(P3: np.ndarray, var_z: float, var_tilt: float) -> np.ndarray:
        cov = np.zeros((6, 6))
        idx = [0, 1, 5]  # ROS order x, y, z, rot_x, rot_y, rot_z
        for i, a in enumerate(idx):
            for j, b in enumerate(idx):
                cov[a, b] = P3[i, j]
        cov[2, 2] = var_z
        cov[3, 3] = cov[4, 4] = var_tilt
        return cov

    def _sample(self, t_ns: int, up: np.ndarray, v: float, rate: float) -> OdometrySample:
        cfg = self.cfg
        yaw = self._x[2]
        Rz = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = Rz @ _R_level_body(up)
        T[0, 3], T[1, 3] = self._x[0], self._x[1]
        if cfg.covariance == "absolute":
            # z and tilt are not integrated by the model, but their errors drift: growing variances
            cov = self.absolute_cov()
        else:
            # the motion since the previous output, in the previous body frame (planar rotation)
            c, sn = math.cos(self._yaw_out), math.sin(self._yaw_out)
            G = np.array([[c, sn, 0.0], [-sn, c, 0.0], [0.0, 0.0, 1.0]])
            P3 = G @ self._P_step[:3, :3] @ G.T
            # the unknown mount yaw moves the step sideways by (distance x delta); a constant, it only
            # rotates the absolute track, which is why it enters the per-step form alone
            P3[1, 1] += (cfg.mount_yaw_sigma_rad * self._step_dist_m) ** 2
            cov = self._cov6(
                P3,
                (cfg.grade_sigma * self._step_dist_m) ** 2 + cfg.z_walk_m_rts**2 * self._step_s,
                cfg.tilt_walk_rad_rts**2 * self._step_s,
            )
        # restart the step: pose errors relative to this output; bias and scale keep their marginals
        self._P_step = np.zeros((5, 5))
        self._P_step[3:, 3:] = self._P[3:, 3:]
        self._step_dist_m = 0.0
        self._step_s = 0.0
        self._yaw_out = yaw
        v_odom = np.array([v * math.cos(yaw), v * math.sin(yaw), 0.0])
        return OdometrySample(t_ns, T, self.segment_id, 0.5 * (cov + cov.T), v_odom, False)

    # -------------------------------------------------------------------------- batch
    def run(
        self, imu: Iterable[ImuSample], speed_t_ns: Sequence[int], speed_mps: Sequence[float]
    ) -> Iterator[OdometrySample]:
        """Merges IMU and speed streams in time order (speed first on ties) and yields poses."""
        st = np.asarray(speed_t_ns, dtype=np.int64)
        sv = np.asarray(speed_mps, dtype=float)
        k = 0
        for s in imu:
            while k < st.size and st[k] <= s.t_ns:
                self.feed_speed(int(st[k]), float(sv[k]))
                k += 1
            out = self.feed_imu(s)
            if out is not None:
                yield out

    @property
    def distance_m(self) -> float:
        return self._dist_m
