"""Typed configuration of the estimator, with defaults (pydantic).

Each component owns one section; ``app.config.GvioConfig`` composes these with the app's own
sections (topics, viewer) into the single tree that YAML files and ``--set`` flags override.
Every field carries its unit in its name.
"""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class CalibrationDefaults(_Section):
    """Used only where the log is silent (e.g. IMU random walks, which sensor_msgs/Imu lacks)."""

    gyro_noise_density_radps_rthz: float = Field(1.0e-4, gt=0)
    accel_noise_density_mps2_rthz: float = Field(1.0e-3, gt=0)
    gyro_random_walk_radps2_rthz: float = Field(1.0e-5, gt=0)
    accel_random_walk_mps3_rthz: float = Field(1.0e-4, gt=0)
    p_body_gnss_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gravity_mps2: float = Field(9.80665, gt=0)


class GnssGatingConfig(_Section):
    """Paper Eqs. 21-23."""

    min_status: int = 0  # NavSatFix status >= this is a valid fix (paper's "status > 0")
    sigma_rms_threshold_m: float = Field(5.0, gt=0)
    chi2_confidence: float = Field(0.95, gt=0, lt=1)
    chi2_window: int = Field(1, ge=1)  # p fixes -> 3p degrees of freedom
    default_sigma_m: float = Field(2.0, gt=0)  # for zero/negative/unknown covariance


class FailureDetectionConfig(_Section):
    """VIO failure detection (paper 3.4.2); VINS-Mono's live thresholds as defaults."""

    max_translation_jump_m: float = Field(5.0, gt=0)
    max_vertical_jump_m: float = Field(1.0, gt=0)
    max_rotation_jump_deg: float = Field(50.0, gt=0)


class GlobalFusionConfig(_Section):
    fusion: Literal["adaptive", "always", "odom-only", "gnss-only", "batch"] = "adaptive"
    huber_k: float = Field(1.345, gt=0)
    odom_sigma_translation_m: float = Field(0.1, gt=0)
    odom_sigma_rotation_rad: float = Field(0.01, gt=0)
    gating: GnssGatingConfig = Field(default_factory=GnssGatingConfig)
    failure: FailureDetectionConfig = Field(default_factory=FailureDetectionConfig)


class VioConfig(_Section):
    max_features: int = Field(150, ge=10)
    min_feature_distance_px: float = Field(30.0, gt=0)
    ransac_threshold_px: float = Field(1.0, gt=0)
    keyframe_parallax_px: float = Field(10.0, gt=0)
    init_parallax_px: float = Field(20.0, gt=0)
    window_keyframes: int = Field(10, ge=4)
    # --- front-end (estimator/vio/frontend.py; docs/vio-frontend.md) ---
    feature_quality_level: float = Field(0.01, gt=0, lt=1)  # goodFeaturesToTrack qualityLevel
    klt_window_px: int = Field(21, ge=5)
    klt_pyramid_levels: int = Field(3, ge=0, le=6)
    klt_max_iterations: int = Field(30, ge=1)
    klt_epsilon: float = Field(0.01, gt=0)
    fb_max_error_px: float = Field(0.5, gt=0)  # forward-backward KLT round-trip error
    ransac_confidence: float = Field(0.99, gt=0, lt=1)
    virtual_focal_px: float = Field(460.0, gt=0)  # VINS-Mono virtual pinhole for RANSAC/parallax
    keyframe_min_tracked: int = Field(40, ge=0)  # fewer tracked features -> keyframe
    min_features_ok: int = Field(10, ge=0)  # fewer -> status "too_few_features"
    use_clahe: bool = True
    clahe_clip_limit: float = Field(3.0, gt=0)
    clahe_tile_grid: int = Field(8, ge=1)
    min_image_size_px: int = Field(32, ge=8)
    dark_level: int = Field(10, ge=0, le=255)  # pixels <= this are "black"
    bright_level: int = Field(250, ge=0, le=255)  # pixels >= this are "saturated"
    bad_image_fraction: float = Field(0.98, gt=0, le=1)
    # --- IMU preintegration (estimator/vio/preintegration.py) ---
    # Floors on the bias random walks given to gtsam: tiny sigmas make ISAM2's Cholesky fail.
    preint_accel_random_walk_floor_mps3_rthz: float = Field(1.0e-3, ge=0)
    preint_gyro_random_walk_floor_radps2_rthz: float = Field(1.0e-4, ge=0)
    preint_integration_variance: float = Field(1.0e-8, ge=0)
    imu_gap_factor: float = Field(2.5, gt=1)  # gap if dt > factor / imu_rate_hz
    imu_max_gap_s: float = Field(0.05, gt=0)  # gap threshold when the IMU rate is unknown
    # --- stage-1 static initialisation (estimator/vio/static_init.py) ---
    static_parallax_px: float = Field(1.0, gt=0)  # virtual-pinhole px vs the period's first frame
    static_imu_noise_factor: float = Field(3.0, gt=0)  # window std <= factor * per-sample sigma
    static_accel_std_floor_mps2: float = Field(0.05, ge=0)
    static_gyro_std_floor_radps: float = Field(0.005, ge=0)
    static_accel_mean_floor_mps2: float = Field(0.05, ge=0)  # window mean vs period mean
    static_gyro_mean_floor_radps: float = Field(0.005, ge=0)
    static_window_s: float = Field(0.5, gt=0)
    static_min_duration_s: float = Field(1.0, gt=0)
    static_accel_bias_prior_mps2: float = Field(0.1, gt=0)  # horizontal (unobservable) part
    static_gyro_bias_prior_radps: float = Field(1.0e-3, gt=0)  # turn-on bias, for gyrocompassing
    static_max_yaw_sigma_deg: float = Field(10.0, gt=0)


class EstimatorConfig(_Section):
    calibration: CalibrationDefaults = Field(default_factory=CalibrationDefaults)
    global_fusion: GlobalFusionConfig = Field(default_factory=GlobalFusionConfig)
    vio: VioConfig = Field(default_factory=VioConfig)
