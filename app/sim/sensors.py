"""Sensor models: IMU, GNSS receiver, synthetic VIO-like local odometry, camera geometry.

Each model takes the true ``Trajectory``, its config section, the resolved faults and its own
random stream (so switching one sensor's options never changes another sensor's noise), and
returns plain arrays or typed measurements. ``noise=False`` turns every random error and bias off;
scripted faults stay (they are the scenario, not noise).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d

from gvio.app.sim.config import CameraSimConfig, GnssSimConfig, ImuSimConfig, OdomSimConfig
from gvio.app.sim.faults import Fault
from gvio.app.sim.trajectory import Trajectory, euler_zyx_to_R
from gvio.estimator.types import CameraIntrinsics, CovarianceType, GnssFix, GnssStatus, OdometrySample

NS = 1_000_000_000


def sample_times_ns(rate_hz: float, duration_s: float) -> np.ndarray:
    """Sample times (ns since the log start) of a sensor at ``rate_hz``: ``k * round(1e9 / rate)``."""
    step = int(round(NS / rate_hz))
    n = int(np.floor(duration_s * NS / step + 1e-9)) + 1
    return np.arange(n, dtype=np.int64) * step


# ------------------------------------------------------------------------------------------ IMU
@dataclass
class ImuData:
    t_ns: np.ndarray  # relative to the log start
    gyro_radps: np.ndarray
    accel_mps2: np.ndarray
    gyro_bias_radps: np.ndarray  # true bias at each sample
    accel_bias_mps2: np.ndarray


def simulate_imu(
    traj: Trajectory, cfg: ImuSimConfig, duration_s: float, rng: np.random.Generator, noise: bool
) -> ImuData:
    """Gyro = true body rate + bias + white noise; accel = true specific force + bias + white noise.

    Biases start at a random value (sigma ``*_bias_init_sigma``) and follow a random walk with the
    configured continuous-time density (per-sample step ``rw * sqrt(dt)``).
    """
    t_ns = sample_times_ns(cfg.rate_hz, duration_s)
    st = traj.state(t_ns / NS)
    n = len(t_ns)
    dt = 1.0 / cfg.rate_hz
    # draw everything unconditionally so the stream does not depend on options
    bg0 = rng.normal(0.0, 1.0, 3)
    ba0 = rng.normal(0.0, 1.0, 3)
    wg = rng.normal(0.0, 1.0, (n, 3))
    wa = rng.normal(0.0, 1.0, (n, 3))
    ng = rng.normal(0.0, 1.0, (n, 3))
    na = rng.normal(0.0, 1.0, (n, 3))
    if not noise:
        zero = np.zeros((n, 3))
        return ImuData(t_ns, st.omega_body_radps, st.f_body_mps2, zero, zero.copy())
    bg = cfg.gyro_bias_init_sigma_radps * bg0 + np.cumsum(
        np.vstack([np.zeros(3), wg[1:] * cfg.gyro_random_walk_radps2_rthz * np.sqrt(dt)]), axis=0
    )
    ba = cfg.accel_bias_init_sigma_mps2 * ba0 + np.cumsum(
        np.vstack([np.zeros(3), wa[1:] * cfg.accel_random_walk_mps3_rthz * np.sqrt(dt)]), axis=0
    )
    gyro = st.omega_body_radps + bg + cfg.gyro_noise_sigma_radps * ng
    accel = st.f_body_mps2 + ba + cfg.accel_noise_sigma_mps2 * na
    return ImuData(t_ns, gyro, accel, bg, ba)


# ----------------------------------------------------------------------------------------- GNSS
def gnss_time_offset_s(cfg: GnssSimConfig, t_true_s: np.ndarray) -> np.ndarray:
    """t_d(t): constant + linear drift + slow sinusoid, evaluated at the true measurement time."""
    t = np.asarray(t_true_s, dtype=float)
    return (
        cfg.latency_s
        + cfg.latency_drift_s_per_s * t
        + cfg.latency_sin_amplitude_s * np.sin(2 * np.pi * t / cfg.latency_sin_period_s)
    )


@dataclass
class GnssData:
    fixes: list[GnssFix]  # t_ns relative to the log start (shifted by the caller)
    t_true_s: np.ndarray  # per written fix: time at which the antenna was where the fix says
    p_enu_antenna_true_m: np.ndarray  # per written fix: true antenna position (ENU)
    p_enu_reported_m: np.ndarray  # per written fix: reported position (ENU)
    corrupted: np.ndarray  # per written fix: error not described by the reported covariance
    n_epochs: int  # receiver epochs in the drive, including those lost in outages


def simulate_gnss(
    traj: Trajectory,
    cfg: GnssSimConfig,
    faults: list[Fault],
    duration_s: float,
    origin_lla: tuple[float, float, float],
    rng: np.random.Generator,
    noise: bool,
) -> GnssData:
    """Fixes of the antenna at ``p + R p_body_gnss`` (the TRUE lever arm), per-axis Gaussian noise
    with the nominal sigma (raised honestly in ``gnss_degraded``), multipath offsets with an
    optimistic (nominal) covariance, outages and NO_FIX messages (frozen or NaN). ENU -> WGS84
    with pymap3d.
    """
    t_true_ns = sample_times_ns(cfg.rate_hz, duration_s)
    t_true = t_true_ns / NS
    t_d = gnss_time_offset_s(cfg, t_true)
    stamp_ns = t_true_ns + np.round(t_d * NS).astype(np.int64)
    stamp_s = stamp_ns / NS
    st = traj.state(np.clip(t_true, traj.t_start_s, traj.t_end_s))
    lever = np.asarray(cfg.p_body_gnss_m, dtype=float)
    p_ant = st.p_world_m + np.einsum("nij,j->ni", st.R_world_body, lever)
    sigma_nom = np.asarray(cfg.sigma_enu_m, dtype=float)
    w = rng.normal(0.0, 1.0, (len(t_true), 3))  # unconditional draw
    if cfg.noise_correlation_s > 0 and len(w) > 1:  # unit-variance Gauss-Markov: marginal sigma stays honest
        a = float(np.exp(-1.0 / (cfg.rate_hz * cfg.noise_correlation_s)))
        b = float(np.sqrt(1.0 - a * a))
        for k in range(1, len(w)):
            w[k] = a * w[k - 1] + b * w[k]
    sigma = np.tile(sigma_nom, (len(t_true), 1))
    offset = np.zeros((len(t_true), 3))
    status = np.full(len(t_true), int(GnssStatus.FIX))
    keep = (stamp_s >= 0.0) & (stamp_s <= duration_s)
    corrupted = np.zeros(len(t_true), dtype=bool)
    nan_fix = np.zeros(len(t_true), dtype=bool)
    for f in faults:
        m = f.active(stamp_s)
        if f.kind == "gnss_degraded":
            sigma[m] = np.maximum(sigma[m], f.magnitude)
        elif f.kind == "gnss_multipath":
            offset[m] += np.asarray(f.params["offset_enu_m"], dtype=float)
            corrupted |= m
        elif f.kind == "gnss_outage":
            keep &= ~m
        elif f.kind in ("gnss_no_fix", "gnss_no_fix_nan"):
            status[m] = int(GnssStatus.NO_FIX)
            nan_fix[m] = f.kind == "gnss_no_fix_nan"
    err = (sigma * w if noise else np.zeros_like(w)) + offset
    p_rep = p_ant + err
    lat0, lon0, alt0 = origin_lla
    lat, lon, alt = pymap3d.enu2geodetic(p_rep[:, 0], p_rep[:, 1], p_rep[:, 2], lat0, lon0, alt0)
    lat, lon, alt = np.atleast_1d(lat), np.atleast_1d(lon), np.atleast_1d(alt)
    fixes: list[GnssFix] = []
    idx = np.flatnonzero(keep)
    last = None
    for i in idx:
        if nan_fix[i]:
            fixes.append(
                GnssFix(
                    int(stamp_ns[i]),
                    float("nan"),
                    float("nan"),
                    float("nan"),
                    cov_enu_m2=np.diag([np.nan, np.nan, np.nan]),
                    status=int(GnssStatus.NO_FIX),
                    covariance_type=int(CovarianceType.UNKNOWN),
                )
            )
            continue
        if status[i] == GnssStatus.NO_FIX:
            pos = last if last is not None else (float(lat[i]), float(lon[i]), float(alt[i]))
            fixes.append(
                GnssFix(
                    int(stamp_ns[i]),
                    *pos,
                    cov_enu_m2=np.zeros((3, 3)),
                    status=int(GnssStatus.NO_FIX),
                    covariance_type=int(CovarianceType.UNKNOWN),
                )
            )
            continue
        # reported covariance: honest for noise (incl. degraded), nominal (optimistic) for multipath
        cov = np.diag(sigma[i] ** 2)
        last = (float(lat[i]), float(lon[i]), float(alt[i]))
        fixes.append(
            GnssFix(
                int(stamp_ns[i]),
                *last,
                cov_enu_m2=cov,
                status=int(GnssStatus.FIX),
                covariance_type=int(CovarianceType.DIAGONAL_KNOWN),
            )
        )
    valid = status[idx] != GnssStatus.NO_FIX
    return GnssData(
        fixes=fixes,
        t_true_s=t_true[idx],
        p_enu_antenna_true_m=p_ant[idx],
        p_enu_reported_m=np.where(valid[:, None], p_rep[idx], np.nan),
        corrupted=corrupted[idx] & valid,
        n_epochs=len(t_true),
    )


# ------------------------------------------------------------------------------------- odometry
def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class OdomData:
    samples: list[OdometrySample]  # t_ns relative to the log start
    segments: list[dict]  # id, t_start_s, t_end_s, anchor pose in ENU (position, yaw)
    distance_m: float


def simulate_odometry(
    traj: Trajectory,
    cfg: OdomSimConfig,
    faults: list[Fault],
    duration_s: float,
    rng: np.random.Generator,
    noise: bool,
) -> OdomData:
    """Local odometry like a VIO: each segment's frame is gravity-aligned at the body pose where it
    (re)starts, with yaw zero along the body heading. Per step, the true increment (in the heading
    frame) is scaled by ``1 + scale_error`` and perturbed (translation noise ~ sqrt(step length),
    yaw noise ~ sqrt(step length) and ~ angle turned, plus the configured constant yaw drift);
    roll and pitch get white noise (they stay bounded, as gravity keeps them so in a VIO). The
    covariance written with each pose (``cfg.covariance``, ROS order, m^2 / rad^2) is the honest
    covariance of the noise: of its error relative to the previous pose (``per-step``), of its
    error in the segment's frame, propagated from the segment start (``absolute``), or none
    (``zero``). The scale error and the yaw drift are systematic: no covariance describes them.
    """
    t_ns = sample_times_ns(cfg.rate_hz, duration_s)
    t = t_ns / NS
    st = traj.state(t)
    n = len(t)
    p = st.p_world_m
    yaw, pitch, roll = st.euler_zyx_rad.T
    draws = rng.normal(0.0, 1.0, (n, 6))  # unconditional: 3 translation, yaw, roll, pitch
    g = 1.0 if noise else 0.0
    resets = sorted((f for f in faults if f.kind == "odom_reset"), key=lambda f: f.t_start_s)
    origin_resets = sorted(f.t_start_s for f in faults if f.kind == "odom_origin_reset")
    jumps = sorted((f for f in faults if f.kind == "odom_jump"), key=lambda f: f.t_start_s)
    seg_id = 0
    samples: list[OdometrySample] = []
    segments: list[dict] = []

    def new_segment(k: int) -> tuple[np.ndarray, float, float]:
        scale = 1.0 + cfg.scale_error + g * cfg.scale_error_sigma * float(rng.normal())
        segments.append(
            {
                "id": seg_id,
                "t_start_s": float(t[k]),
                "t_end_s": float(t[-1]),
                "anchor_p_enu_m": [float(x) for x in p[k]],
                "anchor_yaw_rad": float(yaw[k]),
                "scale": scale,
            }
        )
        return np.zeros(3), 0.0, scale

    p_hat, yaw_hat, scale = new_segment(0)
    P_abs = _abs_cov_start(cfg)  # covariance of (x, y, z, yaw) in the segment frame ("absolute")
    origin_i = 0
    dt = 1.0 / float(cfg.rate_hz)
    failed_since: Fault | None = None
    jump_i = 0
    last_T = None
    dist = 0.0
    for k in range(n):
        tk = float(t[k])
        active_reset = next((f for f in resets if f.t_start_s <= tk < f.t_end_s), None)
        if active_reset is not None:
            failed_since = active_reset
            if last_T is None:
                last_T = np.eye(4)
            samples.append(
                OdometrySample(
                    int(t_ns[k]), last_T.copy(), seg_id, _written_cov(cfg, 0.0, 0.0, noise, P_abs), np.zeros(3), True
                )
            )
            continue
        origin_reset = False
        while origin_i < len(origin_resets) and origin_resets[origin_i] <= tk:
            origin_reset = True
            origin_i += 1
        if failed_since is not None or origin_reset:  # restart in a new frame
            segments[-1]["t_end_s"] = float(failed_since.t_start_s if failed_since is not None else tk)
            seg_id += 1
            p_hat, yaw_hat, scale = new_segment(k)
            P_abs = _abs_cov_start(cfg)
            failed_since = None
        elif k > 0:
            dp_world = p[k] - p[k - 1]
            step = float(np.linalg.norm(dp_world))
            dist += step
            dyaw = float(yaw[k] - yaw[k - 1])
            dp_head = _rz(-yaw[k - 1]) @ dp_world
            var_p, var_yaw = _step_var(cfg, step, dyaw)
            n_p = g * np.sqrt(var_p) * draws[k, :3]
            n_yaw = g * np.sqrt(var_yaw) * draws[k, 3]
            dp_odom = _rz(yaw_hat) @ (scale * dp_head + n_p)
            p_hat = p_hat + dp_odom
            yaw_hat = yaw_hat + dyaw + n_yaw + cfg.yaw_drift_rad_per_s * dt
            if cfg.covariance == "absolute":
                F = np.eye(4)
                F[0, 3], F[1, 3] = -dp_odom[1], dp_odom[0]  # a yaw error swings the step sideways
                P_abs = F @ P_abs @ F.T + np.diag([var_p, var_p, var_p, var_yaw])
        while jump_i < len(jumps) and jumps[jump_i].t_start_s <= tk:
            jf = jumps[jump_i]
            p_hat = p_hat + np.asarray(jf.params["translation_odom_m"], dtype=float)
            yaw_hat = yaw_hat + np.deg2rad(jf.params["yaw_jump_deg"])
            jump_i += 1
        r_hat = roll[k] + g * cfg.roll_pitch_sigma_rad * draws[k, 4]
        pt_hat = pitch[k] + g * cfg.roll_pitch_sigma_rad * draws[k, 5]
        T = np.eye(4)
        T[:3, :3] = euler_zyx_to_R(np.array(yaw_hat), np.array(pt_hat), np.array(r_hat))
        T[:3, 3] = p_hat
        last_T = T
        seg = segments[-1]
        v_odom = _rz(yaw_hat - yaw[k]) @ st.v_world_mps[k] * seg["scale"]
        if k == 0 or samples and samples[-1].segment_id != seg_id:
            step_k, dyaw_k = 0.0, 0.0
        else:
            step_k = float(np.linalg.norm(p[k] - p[k - 1]))
            dyaw_k = float(yaw[k] - yaw[k - 1])
        cov = _written_cov(cfg, step_k, dyaw_k, noise, P_abs)
        samples.append(OdometrySample(int(t_ns[k]), T, seg_id, cov, v_odom, False))
    return OdomData(samples=samples, segments=segments, distance_m=dist)


def _step_var(cfg: OdomSimConfig, step_m: float, dyaw_rad: float) -> tuple[float, float]:
    var_p = cfg.position_noise_m_per_rtm**2 * step_m + cfg.floor_position_sigma_m**2
    var_yaw = (
        cfg.yaw_noise_rad_per_rtm**2 * step_m + (cfg.yaw_noise_rad_per_rad * dyaw_rad) ** 2 + cfg.floor_yaw_sigma_rad**2
    )
    return var_p, var_yaw


def _cov(cfg: OdomSimConfig, step_m: float, dyaw_rad: float, noise: bool) -> np.ndarray:
    """6x6 ROS-order covariance of this pose's error relative to the previous pose."""
    var_p, var_yaw = _step_var(cfg, step_m, dyaw_rad)
    var_rp = 2.0 * cfg.roll_pitch_sigma_rad**2 if noise else 0.0
    var_rp = max(var_rp, cfg.floor_yaw_sigma_rad**2)
    return np.diag([var_p, var_p, var_p, var_rp, var_rp, var_yaw])


def _abs_cov_start(cfg: OdomSimConfig) -> np.ndarray:
    return np.diag([cfg.floor_position_sigma_m**2] * 3 + [cfg.floor_yaw_sigma_rad**2])


def _written_cov(
    cfg: OdomSimConfig, step_m: float, dyaw_rad: float, noise: bool, P_abs: np.ndarray
) -> np.ndarray | None:
    """The 6x6 covariance written with a pose, in the form ``cfg.covariance`` asks for."""
    if cfg.covariance == "zero":
        return None
    if cfg.covariance == "per-step":
        return _cov(cfg, step_m, dyaw_rad, noise)
    var_rp = max(2.0 * cfg.roll_pitch_sigma_rad**2 if noise else 0.0, cfg.floor_yaw_sigma_rad**2)
    C = np.zeros((6, 6))
    idx = [0, 1, 2, 5]
    C[np.ix_(idx, idx)] = P_abs
    C[3, 3] = C[4, 4] = var_rp
    return C


# --------------------------------------------------------------------------------------- camera
def camera_intrinsics(cfg: CameraSimConfig) -> CameraIntrinsics:
    """Pinhole, square pixels, principal point at the image centre, no distortion."""
    fx = round(0.5 * cfg.width_px / np.tan(np.deg2rad(cfg.hfov_deg) / 2), 6)  # 400.0, not 400.00000000000006
    return CameraIntrinsics(cfg.width_px, cfg.height_px, float(fx), float(fx), cfg.width_px / 2.0, cfg.height_px / 2.0)


def T_body_camera(cfg: CameraSimConfig) -> np.ndarray:
    """Camera optical frame (x right, y down, z forward) in the body frame (x fwd, y left, z up)."""
    R0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    a = np.deg2rad(cfg.pitch_down_deg)
    Ry = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    T = np.eye(4)
    T[:3, :3] = Ry @ R0
    T[:3, 3] = cfg.p_body_camera_m
    return T
