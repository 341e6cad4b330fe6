"""Typed configuration of the simulator (pydantic), saved as JSON into every log's metadata.

Defaults follow the paper's Carla set-up (camera 800x600, 90 deg hfov, 20 Hz; IMU 100 Hz with
0.01 m/s^2 / 0.001 rad/s white noise per sample; GNSS 10 Hz with 1 m error). A scenario overrides
some fields; a YAML file (``gvio simulate --config``) and ``--set key.sub=value`` override those.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from gvio.app.config import apply_overrides, read_yaml_mapping
from gvio.app.errors import UserError


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class VehicleConfig(_Section):
    v_cruise_mps: float = Field(13.0, gt=0, le=15.0)
    speed_variation: float = Field(0.2, ge=0, lt=1)
    a_accel_mps2: float = Field(1.5, gt=0)
    a_brake_mps2: float = Field(2.5, gt=0)
    a_lat_max_mps2: float = Field(2.5, gt=0)
    v_max_mps: float = Field(14.5, gt=0, le=15.0)
    stationary_start_s: float = Field(4.0, ge=3.0)
    stationary_end_s: float = Field(3.0, ge=0)
    speed_smoothing_s: float = Field(1.0, gt=0)
    turn_length_m: float = Field(30.0, gt=0)
    imu_height_m: float = Field(0.5, ge=0)  # body (IMU) origin above the road
    roll_per_lat_accel_rad: float = 0.008
    road_undulation_m: float = Field(0.25, ge=0)  # peak-to-peak-ish amplitude of the road height


class CameraSimConfig(_Section):
    width_px: int = Field(800, ge=16)
    height_px: int = Field(600, ge=16)
    hfov_deg: float = Field(90.0, gt=0, lt=179)
    rate_hz: float = Field(20.0, gt=0)
    p_body_camera_m: tuple[float, float, float] = (0.4, 0.0, 1.0)  # ~1.5 m above the road
    pitch_down_deg: float = 0.0
    jpeg_quality: int = Field(80, ge=1, le=100)
    colour: bool = False
    blackout_level: int = Field(3, ge=0, le=255)  # mean grey level of a blacked-out frame
    blackout_noise: float = Field(1.5, ge=0)
    image_noise_sigma: float = Field(0.0, ge=0)  # additive pixel noise on rendered frames


class ImuSimConfig(_Section):
    rate_hz: float = Field(100.0, gt=0)
    gyro_noise_sigma_radps: float = Field(1.0e-3, ge=0)  # white noise per sample
    accel_noise_sigma_mps2: float = Field(1.0e-2, ge=0)
    gyro_random_walk_radps2_rthz: float = Field(1.0e-5, ge=0)
    accel_random_walk_mps3_rthz: float = Field(1.0e-4, ge=0)
    gyro_bias_init_sigma_radps: float = Field(2.0e-3, ge=0)
    accel_bias_init_sigma_mps2: float = Field(3.0e-2, ge=0)


class EpisodesConfig(_Section):
    """``count`` episodes of ``duration_s``, the first starting at ``first_s`` (s since the log
    start), then one every ``spacing_s`` (start to start); ``spacing_s = 0`` spreads them evenly
    over the rest of the drive. An episode that would overlap one placed before it (outages are
    placed first, then multipath jumps, then optimistic stretches) is moved to just after it."""

    count: int = Field(0, ge=0)
    duration_s: float = Field(10.0, gt=0)
    first_s: float = Field(30.0, ge=0)
    spacing_s: float = Field(0.0, ge=0)


class GnssSimConfig(_Section):
    rate_hz: float = Field(10.0, gt=0)
    sigma_enu_m: tuple[float, float, float] = (1.0, 1.0, 1.0)  # per-axis error sigma, nominal
    noise_correlation_s: float = Field(0.0, ge=0)  # 0: white; > 0: first-order Gauss-Markov time constant
    p_body_gnss_m: tuple[float, float, float] = (0.3, 0.0, 1.2)  # true lever arm
    lever_arm_error_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # added to the WRITTEN lever arm
    latency_s: float = 0.0  # t_d: fix stamp = true time + t_d
    latency_drift_s_per_s: float = 0.0  # linear drift of t_d
    latency_sin_amplitude_s: float = Field(0.0, ge=0)  # slow sinusoidal drift of t_d
    latency_sin_period_s: float = Field(600.0, gt=0)
    # receiver outages; "no_fix_nan": NO_FIX messages with NaN position and covariance (what an NMEA
    # driver publishes from empty GGA fields), "no_fix_frozen": NO_FIX at the last position with a
    # zero covariance, "absent": no messages at all
    outages: EpisodesConfig = Field(default_factory=lambda: EpisodesConfig(duration_s=45.0))
    outage_messages: Literal["no_fix_nan", "no_fix_frozen", "absent"] = "no_fix_nan"
    # multipath jumps: a constant offset of a magnitude drawn in [min, max] m per episode, in a
    # random horizontal direction (vertical part up to up_fraction of it), reported with the nominal sigma
    multipath: EpisodesConfig = Field(default_factory=lambda: EpisodesConfig(duration_s=4.0))
    multipath_min_m: float = Field(15.0, ge=0)
    multipath_max_m: float = Field(40.0, ge=0)
    multipath_up_fraction: float = Field(0.3, ge=0)
    # optimistic stretches: the receiver reports its nominal sigma while it errs by error_m
    # (a horizontal offset in a random direction on top of the nominal noise)
    optimistic: EpisodesConfig = Field(default_factory=lambda: EpisodesConfig(duration_s=30.0))
    optimistic_error_m: float = Field(5.0, ge=0)


class OdomSimConfig(_Section):
    """Synthetic VIO-like local odometry at camera rate (see docs/simulator.md)."""

    rate_hz: float | None = Field(None, gt=0)  # None: the camera rate (a VIO outputs at frame rate)
    position_noise_m_per_rtm: float = Field(0.02, ge=0)  # per-step translation noise ~ sqrt(step length)
    yaw_noise_rad_per_rtm: float = Field(1.8e-3, ge=0)  # yaw random walk ~ sqrt(distance)
    yaw_noise_rad_per_rad: float = Field(4.0e-3, ge=0)  # yaw error per radian turned
    scale_error_sigma: float = Field(1.0e-2, ge=0)  # per-segment constant scale error
    roll_pitch_sigma_rad: float = Field(2.0e-3, ge=0)  # white (gravity keeps them bounded)
    floor_position_sigma_m: float = Field(1.0e-3, ge=0)  # per step, also when standing
    floor_yaw_sigma_rad: float = Field(1.0e-4, ge=0)
    scale_error: float = Field(0.0, gt=-0.5, lt=0.5)  # fixed scale error added to the random one
    yaw_drift_rad_per_s: float = 0.0  # constant yaw rate error (a gyro-bias-like heading drift)
    # the covariance written with each pose: "per-step" (relative to the previous pose), "absolute"
    # (ROS: of the pose in the odometry frame, growing with the distance since the segment start)
    # or "zero" (all zeros, as VINS-Fusion publishes)
    covariance: Literal["per-step", "absolute", "zero"] = "per-step"
    covariance_in_metadata: bool = True  # False: the log's metadata says nothing about it
    # silent restarts back to the origin (s since the log start): the pose jumps to identity and
    # the source goes on in a new frame, with no failure flag (VINS-Fusion after a failure)
    origin_resets_s: tuple[float, ...] = ()
    # header.frame_id of every pose; None: odom_<segment id> (a source that names its restarts)
    frame_id: str | None = None


class SimConfig(_Section):
    enu_origin_lat_deg: float = Field(49.0069, ge=-90, le=90)
    enu_origin_lon_deg: float = Field(8.4037, ge=-180, le=180)
    enu_origin_alt_m: float = 115.0
    start_time_ns: int = Field(1_700_000_000_000_000_000, ge=0)  # log time of t = 0 (fixed, not wall-clock)
    gravity_mps2: float = Field(9.80665, gt=0)
    vehicle: VehicleConfig = Field(default_factory=VehicleConfig)
    camera: CameraSimConfig = Field(default_factory=CameraSimConfig)
    imu: ImuSimConfig = Field(default_factory=ImuSimConfig)
    gnss: GnssSimConfig = Field(default_factory=GnssSimConfig)
    odom: OdomSimConfig = Field(default_factory=OdomSimConfig)


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


#: Named presets of config overrides (``gvio simulate --variant NAME``), applied over the
#: scenario's. ``foreign`` stands for drives recorded by other means: 5 Hz fixes with 1.5 m
#: horizontal and 3 m vertical sigma, a VINS-like /odom (zero covariance, not described in the
#: metadata, 1.2 % scale error, slow yaw drift, one silent reset to its origin, one frame name),
#: two 45 s outages written as NaN NO_FIX messages, four 15-40 m multipath jumps and a 30 s
#: stretch whose receiver reports 1.5 m while it errs by 5 m.
VARIANTS: dict[str, dict[str, Any]] = {
    "foreign": {
        "vehicle": {"v_cruise_mps": 10.0, "v_max_mps": 12.0},
        "gnss": {
            "rate_hz": 5.0,
            "sigma_enu_m": [1.5, 1.5, 3.0],
            "outages": {"count": 2, "duration_s": 45.0, "first_s": 70.0},
            "outage_messages": "no_fix_nan",
            "multipath": {"count": 4, "duration_s": 4.0, "first_s": 40.0},
            "optimistic": {"count": 1, "duration_s": 30.0, "first_s": 290.0},
            "optimistic_error_m": 5.0,
        },
        "odom": {
            "covariance": "zero",
            "covariance_in_metadata": False,
            "scale_error": 0.012,
            "scale_error_sigma": 0.0,
            "yaw_drift_rad_per_s": 2.0e-4,
            "origin_resets_s": [160.0],
            "frame_id": "world",
        },
    },
}


def make_sim_config(
    scenario_overrides: dict[str, Any] | None = None,
    yaml_path: str | None = None,
    sets: list[str] | None = None,
    variant: str | None = None,
) -> SimConfig:
    """Defaults, then the scenario's overrides, then a named variant, then a YAML file, then
    ``key.sub=value`` sets."""
    tree: dict = _merge({}, scenario_overrides or {})
    if variant is not None:
        if variant not in VARIANTS:
            raise UserError(f"--variant {variant!r}: unknown; valid: {', '.join(sorted(VARIANTS))}")
        tree = _merge(tree, VARIANTS[variant])
    if yaml_path:
        tree = _merge(tree, read_yaml_mapping(yaml_path, "simulator config file"))
    apply_overrides(tree, sets)
    try:
        cfg = SimConfig.model_validate(tree)
    except ValidationError as e:
        what = "; ".join(
            f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']} (got {err.get('input')!r})" for err in e.errors()
        )
        raise UserError(f"invalid simulator configuration: {what}") from None
    g = cfg.gnss
    if g.multipath_max_m < g.multipath_min_m:
        raise UserError(
            f"invalid simulator configuration: gnss.multipath_max_m {g.multipath_max_m} "
            f"< gnss.multipath_min_m {g.multipath_min_m}"
        )
    if cfg.odom.rate_hz is None:
        cfg = cfg.model_copy(update={"odom": cfg.odom.model_copy(update={"rate_hz": cfg.camera.rate_hz})})
    return cfg
