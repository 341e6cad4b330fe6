"""Typed configuration of the estimator, with defaults (pydantic).

Each component owns one section; ``app.config.GvioConfig`` composes these with the app's own
sections (topics, viewer) into the single tree that YAML files and ``--set`` flags override.
Every field carries its unit in its name.
"""

from __future__ import annotations

import logging
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

log = logging.getLogger(__name__)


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
    chi2_window: int = Field(5, ge=1)  # p fixes -> 3p degrees of freedom
    default_sigma_m: float = Field(2.0, gt=0)  # for zero/negative/unknown covariance
    # chi-square on the innovation: S = R_fix + H P_pred H^T (True) or R_fix alone (paper, False)
    use_prediction_covariance: bool = True
    max_fix_to_odom_gap_s: float = Field(0.5, gt=0)  # a fix farther than this from odometry is dropped
    # chi2-refused fixes tested again against the re-converged estimate (alone and in runs of up to
    # chi2_window refused fixes) after this many accepted since the last refusal; fused if they
    # pass while their keyframe is in the window
    hindsight_regate: bool = True
    hindsight_after_fixes: int = Field(10, ge=1)


class FailureDetectionConfig(_Section):
    """VIO failure detection (paper 3.4.2); VINS-Mono's live thresholds as defaults."""

    max_translation_jump_m: float = Field(5.0, gt=0)
    max_vertical_jump_m: float = Field(1.0, gt=0)
    max_rotation_jump_deg: float = Field(50.0, gt=0)
    max_speed_mps: float = Field(70.0, gt=0)  # implied speed between consecutive samples
    recovery_s: float = Field(1.0, ge=0)  # healthy odometry needed before Phi returns to 1


class GnssCalibrationConfig(_Section):
    """Online GNSS time offset and lever arm (docs/global-estimator.md)."""

    # On by default; both off reproduce the estimator without calibration exactly
    estimate_time_offset: bool = True  # t_d: fix stamp = true time + t_d
    # ... except on our VIO's odometry unless this is set: the VIO's slowly drifting scale is not
    # in the model and both estimates take it up (measured: docs/global-estimator.md)
    with_vio: bool = False
    estimate_lever_arm: bool = True  # p_body_gnss refined from the configured/logged value
    # the odometry's scale error as a variable of the graph (per epoch of each odometry piece), estimated
    # jointly with t_d: while the speed changes an unmodelled scale looks like a time offset
    # (comma2k19: CAN speed 0.8 % low). Replaces the fit outside the graph (estimate_odom_scale).
    estimate_odom_scale: bool = True
    odom_scale_prior_sigma: float = Field(0.02, gt=0)  # relative scale error, e.g. 0.02 = 2 %
    odom_scale_random_walk_per_rts: float = Field(2.0e-4, ge=0)  # slow change of the scale, 1/sqrt(s)
    time_offset_prior_s: float = 0.0
    # an unknown receiver latency (tens to hundreds of ms); a well-known one: lower it
    time_offset_prior_sigma_s: float = Field(0.2, gt=0)
    # t_d is estimated from the first time the odometry's speed changes by this much (10th to 90th
    # percentile over excitation_window_s)
    # (before, at constant speed, a free t_d only trades with the along-track lever arm and the
    # odometry's errors); 0: from the first fix
    time_offset_min_speed_change_mps: float = Field(1.0, ge=0)
    time_offset_random_walk_s_per_rts: float = Field(5.0e-4, ge=0)  # slow drift of t_d, s/sqrt(s)
    lever_arm_prior_sigma_m: float = Field(0.2, gt=0)  # x, y around the configured one; rough: 0.5
    # z: unobservable on level roads, where a free z only trades with the height of the trajectory
    lever_arm_vertical_prior_sigma_m: float = Field(0.05, gt=0)
    lever_arm_random_walk_m_per_rts: float = Field(1.0e-4, ge=0)
    # per-fix equality between the effective lever arm and (t_d, L) (calibration.add_gnss): far
    # below the fix noise, far above the round-off of the fix covariance
    effective_lever_sigma_m: float = Field(1.0e-3, gt=0)
    epoch_s: float = Field(5.0, gt=0)  # a new offset / lever-arm key this often (random-walk steps)
    velocity_window_s: float = Field(0.1, gt=0)  # body velocity / rate from the odometry over +-this
    report_every_s: float = Field(1.0, gt=0)  # marginal covariance of the estimates this often
    trusted_time_offset_sigma_s: float = Field(0.01, gt=0)  # std below this: trustworthy
    trusted_lever_arm_sigma_m: float = Field(0.05, gt=0)
    separability_max_corr: float = Field(0.9, gt=0, lt=1)  # |corr(t_d, lever x)| above: not separable
    excitation_window_s: float = Field(20.0, gt=0)  # speed change / turning over this window
    min_speed_change_mps: float = Field(1.0, ge=0)
    min_heading_change_deg: float = Field(20.0, ge=0)


class GlobalFusionConfig(_Section):
    fusion: Literal["adaptive", "always", "odom-only", "gnss-only", "batch"] = "adaptive"
    huber_k: float = Field(1.345, gt=0)
    odom_sigma_translation_m: float = Field(0.1, gt=0)
    odom_sigma_rotation_rad: float = Field(0.01, gt=0)
    # relative-factor sigmas grow with the distance between keyframes (drift per metre)
    odom_sigma_translation_per_m: float = Field(0.01, ge=0)
    odom_sigma_rotation_rad_per_m: float = Field(0.0005, ge=0)
    # floors added to a source covariance (keeps a standing vehicle's factors well conditioned)
    odom_min_sigma_translation_m: float = Field(0.005, ge=0)
    odom_min_sigma_rotation_rad: float = Field(0.0005, ge=0)
    # how to read the odometry's pose covariance: "absolute" (growing, dead-reckoning: the
    # increment's covariance is the difference), "per-step" (each pose relative to the previous:
    # they add up), "auto" (absolute when the difference is positive definite, else per-step),
    # "ignore" (the sigmas below)
    odom_covariance: Literal["auto", "absolute", "per-step", "ignore"] = "auto"
    odom_noise_adaptive: bool = True
    """Without a usable source covariance (all zero, as VINS-Fusion publishes, or ``ignore``):
    scale the configured ``odom_sigma_*`` online from the GNSS innovations
    (``global_fusion.odom_noise``; adaptive and batch fusion)."""
    odom_noise_scale_bounds: tuple[float, float] = (1.0, 4.0)
    """Bounds of that scale (a factor on the sigmas); it moves from 1 only as far as the first
    fixes after gaps (outages, refused bursts) show the odometry's real drift. By default the
    configured sigmas are a floor (below 1: docs/global-estimator.md, "Odometry covariance as it
    comes")."""
    odom_noise_memory_fixes: int = Field(500, ge=10)
    """Fixes over which the innovation sums fade (1/e)."""
    odom_yaw_rate_estimate: bool = True
    """Estimate the odometry's yaw-rate bias against ENU from the fused fixes and turn the
    odometry's heading by it (``global_fusion.yaw_rate``; adaptive and batch fusion): in a GNSS
    gap the heading then keeps turning at the measured rate."""
    odom_yaw_rate_window_s: float = Field(240.0, gt=0)
    """Window of fused time over which the rate is fitted (a slowly varying bias)."""
    odom_yaw_rate_chunk_s: float = Field(10.0, gt=0)
    """Duration of the chunks of fused fixes that each give one heading offset."""
    odom_yaw_rate_min_sigmas: float = Field(4.0, ge=0)
    """The rate is used only when it is this many standard errors from zero (and kept until it
    falls below one fewer)."""
    odom_yaw_rate_max_rad_s: float = Field(2.0e-3, gt=0)
    """Bound of the rate used (rad/s)."""
    odom_yaw_rate_horizon_s: float = Field(60.0, gt=0)
    """The rate's variance enters each odometry factor as ``sigma_r^2 dt horizon``: over a gap
    of this length the factors carry the rate's error ``sigma_r T``."""
    odom_yaw_noise_measured: bool = False
    """Without a source covariance, give the odometry factors the rotation sigma of the heading
    random walk measured from the fused fixes (``yaw_rate``) instead of the configured one
    (adaptive and batch fusion; bounded by ``odom_yaw_noise_bounds``); the reported covariance's
    growth between fixes then takes the drift scale weighted gap by gap
    (``consistency.DriftConsistency.k_reported``)."""
    odom_yaw_noise_bounds: tuple[float, float] = (0.25, 4.0)
    """Bounds of that sigma as factors on the configured rotation sigma of the same step."""
    keyframe_interval_s: float = Field(0.3, gt=0)
    keyframe_distance_m: float = Field(3.0, gt=0)
    keyframe_rotation_deg: float = Field(10.0, gt=0)
    smoother_lag_s: float = Field(20.0, gt=0)  # fixed-lag window; older keyframes are marginalised
    relinearize_threshold: float = Field(0.05, gt=0)
    relinearize_translation_m: float | None = Field(0.5, gt=0)
    """ISAM2 relinearisation threshold of the translations (keyframe positions, the GNSS factors'
    effective lever arms), m; None: ``relinearize_threshold`` for every variable. Not in ``always``."""
    wildfire_threshold: float = Field(0.01, gt=0)
    """ISAM2's partial back-substitution: a clique's solution is updated only when its parent's
    changed by more than this (gtsam's default: 0.001). The newest pose and the calibration keys,
    read after every update, sit at the root; the nodes about to leave the window and the smoothed
    trajectory are read with a full back-substitution. Not in ``always``."""
    relinearize_skip: int = Field(1, ge=1)  # ISAM2 relinearisation check every n updates
    marginalize_every_s: float = Field(2.0, ge=0)
    """Keyframes (and the calibration keys) older than ``smoother_lag_s`` leave the smoother in
    chunks, once this often (0: at every update). Each marginalisation re-eliminates the whole
    window; the updates in between only the top of the Bayes tree. The window then holds
    ``smoother_lag_s`` to ``smoother_lag_s + marginalize_every_s`` of keyframes. Not in ``always``
    (``writer.GraphWriter``: its graph chains odometry jumps)."""
    # ISAM2 linear solver: QR, as Cholesky throws IndeterminantLinearSystem at standstills
    factorization: Literal["CHOLESKY", "QR"] = "QR"
    align_min_distance_m: float = Field(20.0, gt=0)  # travel before the first yaw estimate
    align_min_fixes: int = Field(5, ge=3)
    # floor on the fix sigma in the initial (re-)alignment fit: the odometry track's drift over
    # align_min_distance_m and an unknown latency or lever arm, not a precise receiver's few cm, limit it
    align_min_sigma_m: float = Field(0.5, gt=0)
    gnss_timeout_s: float = Field(2.0, gt=0)  # Psi -> 0 without an accepted fix for this long
    psi_recover_fixes: int = Field(3, ge=1)  # consecutive accepted fixes before Psi -> 1
    max_extrapolation_s: float = Field(0.3, ge=0)  # a fix may lie this far past the last odometry
    min_course_speed_mps: float = Field(1.5, ge=0)  # GNSS course used for heading above this
    coast_after_s: float = Field(0.3, gt=0)  # GNSS_ONLY and no odometry-driven output this long: a pose per fix
    reanchor_after_s: float = Field(12.0, gt=0)  # consistent chi2 rejections this long: we are wrong, re-anchor
    # ... except after a step of the fixes against healthy odometry (a receiver's bias): then only
    # once the estimate's measured drift explains the offset, or after this long
    reanchor_max_s: float = Field(60.0, gt=0)
    reanchor_sigma_m: float = Field(3.0, gt=0)  # prior on the first keyframe of a new segment
    realign_after_gap_s: float = Field(
        5.0, gt=0
    )  # a segment starting this long after the last fused pose is aligned afresh
    reanchor_sigma_yaw_rad: float = Field(0.2, gt=0)
    reanchor_sigma_tilt_rad: float = Field(0.05, gt=0)
    estimate_odom_scale: bool = True  # correct the odometry's scale from the GNSS track (not in 'always')
    scale_window_s: float = Field(60.0, gt=0)
    scale_min_distance_m: float = Field(100.0, gt=0)
    use_imu_gravity: bool = True  # roll/pitch of the odometry frame from static accelerometer data
    odom_gravity_aligned: Literal["auto", "yes", "no"] = "auto"
    """Whether the odometry frame's z axis points up (VIO and IMU-aided wheel odometry are
    gravity-aligned, our VIO is, the simulator's /odom is). ``yes``: the odometry-to-ENU
    alignment is yaw + translation (4 DOF, the static accelerometer's tilt left out) and every
    keyframe's roll and pitch are held to the odometry's by a prior (``gravity_tilt_sigma_rad``),
    so the vertical GNSS cannot tilt the graph and the height in an outage follows the odometry.
    ``no``: roll and pitch of the first alignment from the static accelerometer mean
    (``use_imu_gravity``), then from the graph. ``auto``: a log's metadata
    ``odom_gravity_aligned`` (true / false) for the log's own /odom, else ``yes``."""
    gravity_tilt_sigma_rad: float = Field(0.003, gt=0)
    """1-sigma of the roll/pitch prior on each keyframe of gravity-aligned odometry (rad)."""

    @field_validator("odom_gravity_aligned", mode="before")
    @classmethod
    def _yes_no_from_bool(cls, v):
        # YAML (config files, --set) reads a bare yes / no as a boolean
        return ("yes" if v else "no") if isinstance(v, bool) else v

    covariance_every_n_keyframes: int = Field(2, ge=1)  # the newest keyframe's marginal (gate, output) this often
    solve_every_n_keyframes: int = Field(1, ge=1)
    """One smoother update (and readout of the alignment) per this many keyframes; the GNSS
    factors and keyframes in between wait for it. Anchoring a piece always solves at once."""
    # --- GNSS-only poses (before the odometry is aligned, and whenever it is lost) ---
    gnss_only_start: bool = True
    """Publish GNSS-only poses from the first accepted fix until the odometry is aligned (mode
    GNSS_ONLY instead of INITIALIZING); fixes with no odometry near them are then used for those
    poses instead of being refused. Not with odom-only."""
    gnss_only_accel_sigma_mps2: float = Field(1.5, gt=0)
    """Horizontal acceleration sigma of the GNSS-only poses' track filter (``gnss_track``) when it
    starts at a fix (acceleration zero); also the unmodelled acceleration while a pose is held
    after ``gnss_only_extrapolate_s``."""
    gnss_only_jerk_sigma_mps3: float = Field(0.7, gt=0)
    """Horizontal jerk of the track filter (constant acceleration model): white, of spectral
    density sigma^2 per axis (m^2/s^5, i.e. this sigma over 1 s)."""
    gnss_only_vertical_accel_sigma_mps2: float = Field(0.1, gt=0)
    """Vertical acceleration of the track filter (constant velocity model): white, of spectral
    density sigma^2 (m^2/s^3): a land vehicle hardly climbs fast, so the height averages many
    fixes."""
    gnss_only_extrapolate_s: float = Field(5.0, ge=0)
    """A GNSS-only pose is the track filter's prediction this long after the last fix, then held;
    after a longer gap the filter starts again at the next fix."""
    gnss_only_max_speed_mps: float = Field(10.0, gt=0)
    """Horizontal velocity sigma (per axis) of the track filter when it starts at a fix (velocity
    zero); also the speed bound of a held pose's growth while the velocity is not known."""
    gnss_only_max_climb_mps: float = Field(1.0, gt=0)
    """Vertical velocity sigma of the track filter when it starts at a fix."""
    gnss_only_reset_chi2: float = Field(30.0, gt=0)
    """The track filter starts again at an accepted fix whose innovation's chi-square (3 DOF)
    exceeds this (30: p = 1e-6 for a consistent fix): a jump the gate let through."""
    gnss_only_fix_correlation_s: float = Field(0.0, ge=0)
    """Time over which the receiver's errors are correlated (0: independent, as its reported
    covariance means them). Above 0 each fix counts ``1 + 2 tau / dt`` times its covariance in
    the track filter, so that averaging fixes does not claim more than they carry."""
    gnss_only_heading_floor_rad: float = Field(0.1, gt=0)
    """Least yaw sigma of a heading taken from the GNSS course (sideslip, the course's lag in turns)."""
    gnss_only_yaw_growth_radps: float = Field(0.05, ge=0)
    """Growth of the yaw sigma of a GNSS-only pose while no course is available (slow or stopped)."""
    gating: GnssGatingConfig = Field(default_factory=GnssGatingConfig)
    failure: FailureDetectionConfig = Field(default_factory=FailureDetectionConfig)
    calibration: GnssCalibrationConfig = Field(default_factory=GnssCalibrationConfig)


class VioFrontendConfig(_Section):
    """Feature tracking and image checks (estimator/vio/frontend.py; docs/vio-frontend.md)."""

    opencv_threads: int = Field(1, ge=0)  # cv2.setNumThreads at start (0: leave OpenCV's choice)
    max_features: int = Field(150, ge=10)
    min_feature_distance_px: float = Field(30.0, gt=0)
    feature_quality_level: float = Field(0.01, gt=0, lt=1)  # goodFeaturesToTrack qualityLevel
    detect_max_width_px: int = Field(640, ge=64)  # corners detected on a pyrDown image this wide
    detect_min_missing: int = Field(8, ge=1)  # detect new corners when this many are missing
    klt_window_px: int = Field(21, ge=5)
    klt_pyramid_levels: int = Field(3, ge=0, le=6)
    klt_max_iterations: int = Field(30, ge=1)
    klt_epsilon: float = Field(0.01, gt=0)
    fb_max_error_px: float = Field(0.5, gt=0)  # forward-backward KLT round-trip error
    fb_pyramid_levels: int = Field(0, ge=0, le=6)  # backward pass starts at the true answer
    ransac_threshold_px: float = Field(1.0, gt=0)
    ransac_confidence: float = Field(0.99, gt=0, lt=1)
    virtual_focal_px: float = Field(460.0, gt=0)  # VINS-Mono virtual pinhole for RANSAC/parallax
    keyframe_parallax_px: float = Field(10.0, gt=0)  # virtual-pinhole px since the last keyframe
    keyframe_min_tracked: int = Field(40, ge=0)  # fewer tracked features -> keyframe
    min_features_ok: int = Field(10, ge=0)  # fewer -> status "too_few_features"
    use_clahe: bool = False  # CLAHE as VINS-Mono; off measured better tracks (docs/vio-frontend.md)
    clahe_clip_limit: float = Field(3.0, gt=0)
    clahe_tile_grid: int = Field(8, ge=1)
    min_image_size_px: int = Field(32, ge=8)
    dark_level: int = Field(10, ge=0, le=255)  # pixels <= this are "black"
    bright_level: int = Field(250, ge=0, le=255)  # pixels >= this are "saturated"
    bad_image_fraction: float = Field(0.98, gt=0, le=1)


class VioImuConfig(_Section):
    """IMU preintegration (estimator/vio/preintegration.py)."""

    # Floors on the bias random walks given to gtsam, against degenerate calibrations; 10x
    # higher floors let the biases wander and take tilt, scale and yaw with them
    # (docs/vio-frontend.md).
    accel_random_walk_floor_mps3_rthz: float = Field(1.0e-5, ge=0)
    gyro_random_walk_floor_radps2_rthz: float = Field(1.0e-6, ge=0)
    integration_variance: float = Field(1.0e-8, ge=0)
    gap_factor: float = Field(2.5, gt=1)  # gap if dt > factor / imu_rate_hz
    max_gap_s: float = Field(0.05, gt=0)  # gap threshold when the IMU rate is unknown


class VioInitialisationConfig(_Section):
    """Stage-1 static initialisation (static_init.py), then SfM, visual-inertial alignment and
    the first window's solve (sfm.py, alignment.py, window.py; docs/vio-backend.md)."""

    # --- stage 1: standstill ---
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
    static_max_gravity_mismatch_mps2: float = Field(0.5, gt=0)  # | |mean accel| - g | above: flagged
    static_max_duration_s: float = Field(60.0, gt=0)  # keep at most the newest this long
    # --- stage 2: SfM + alignment window ---
    parallax_px: float = Field(20.0, gt=0)  # SfM: least parallax between the window's frames
    window_keyframes: int = Field(10, ge=4)  # keyframes in the SfM + alignment window
    min_correspondences: int = Field(20, ge=8)
    min_span_s: float = Field(1.5, ge=0)  # the init window must span at least this long
    estimate_accel_bias: bool = False  # solve delta b_a in Eq. 16 (prior toward the seed)
    accel_bias_prior_weight: float = Field(1.0, gt=0)
    gyro_rotation_sigma_rad: float = Field(2.0e-3, gt=0)  # gyro rotation priors in the SfM BA
    sfm_ba_iterations: int = Field(5, ge=1)  # more measured no better (docs/vio-backend.md)
    position_sigma_m: float = Field(0.005, gt=0)  # weights of the alignment rows (Eq. 16)
    velocity_sigma_mps: float = Field(0.005, gt=0)
    max_scale_sigma_rel: float = Field(0.08, gt=0)  # reject an alignment whose scale is this uncertain
    max_scale_sigma_rel_static: float = Field(0.015, gt=0)  # ... when gravity comes from stage 1 (tight)
    stage1_force_factor: bool = True  # first window: stage 1's specific force, tilt / horizontal bias free
    static_gate_max_age_s: float = Field(10.0, ge=0)  # ... for init windows starting this soon after the standstill
    gravity_prior_min_sigma_rad: float = Field(0.001, gt=0)  # floor on the stage-1 tilt sigma
    gravity_prior_vio_sigma_rad: float = Field(0.02, gt=0)  # tilt from the previous segment
    gravity_prior_max_age_s: float = Field(30.0, gt=0)  # older gravity references are not used
    align_gyro_bias_prior_sigma_radps: float = Field(0.05, gt=0)  # alignment's, without stage 1
    # --- the first window's solve ---
    ba_iterations: int = Field(5, ge=0)  # LM visual-inertial BA of the first window (0: ISAM2 only)
    smoother_iterations: int = Field(3, ge=0)  # ISAM2 iterations instead, when the LM is off
    prior_rot_sigma_rad: float = Field(1.0e-3, gt=0)
    prior_pos_sigma_m: float = Field(1.0e-3, gt=0)
    prior_vel_sigma_mps: float = Field(1.0, gt=0)
    prior_accel_bias_sigma_mps2: float = Field(0.1, gt=0)
    prior_gyro_bias_sigma_radps: float = Field(0.01, gt=0)  # without a stage-1 estimate
    # With stage 1: its bias sigma (+ random walk since), floored here.
    gyro_bias_sigma_floor_radps: float = Field(1.0e-5, gt=0)
    # Priors on the SfM landmarks of the first window: they keep the initial scale
    # (docs/vio-backend.md).
    landmark_prior_sigma_m: float = Field(1.0, gt=0)
    landmark_prior_depth_fraction: float = Field(0.5, gt=0)


class VioWindowConfig(_Section):
    """The sliding-window smoother: keyframes, landmarks, factors (vio.py, window.py)."""

    keyframes: int = Field(10, ge=4)  # keyframes kept in the window
    max_keyframe_interval_s: float = Field(0.5, gt=0)  # force a keyframe after this long
    keyframe_min_common_tracks: int = Field(20, ge=0)  # fewer tracks shared with the last keyframe
    keyframe_min_interval_s: float = Field(0.25, ge=0)  # back-end keyframes at most this often
    reinit_keyframe_min_interval_s: float = Field(0.15, ge=0)  # the same, segments re-initialised in motion
    pixel_sigma_px: float = Field(1.0, gt=0)  # reprojection noise of the projection factors
    huber_k: float = Field(1.345, gt=0)  # Huber threshold on whitened reprojection residuals
    smoother_type: Literal["incremental", "batch"] = "incremental"  # gtsam fixed-lag smoother
    batch_smoother_iterations: int = Field(5, ge=1)
    smoother_relinearize_threshold: float = Field(0.01, gt=0)
    smoother_factorization: Literal["CHOLESKY", "QR"] = "CHOLESKY"
    smoother_extra_iterations: int = Field(0, ge=0)  # extra ISAM2 iterations per keyframe
    reinit_smoother_extra_iterations: int = Field(1, ge=0)  # the same, segments re-initialised in motion
    covariance_every_n_keyframes: int = Field(10, ge=1)  # marginal covariance refresh (cost)
    # Weak prior on a landmark added while tracking, sigma max(floor, fraction x depth), in a
    # segment initialised with stage-1 gravity. Marginalised, these priors leave absolute
    # position information on the keyframes and hold a scale error in place, so they are weak
    # (docs/vio-backend.md).
    landmark_prior_sigma_m: float = Field(20.0, gt=0)
    landmark_prior_depth_fraction: float = Field(5.0, gt=0)
    # Landmarks of a segment re-initialised in motion (no stage 1; scale known to ~5 % only)
    reinit_landmark_prior_sigma_m: float = Field(1.0, gt=0)
    reinit_landmark_prior_depth_fraction: float = Field(0.5, gt=0)
    min_landmark_observations: int = Field(3, ge=2)
    # New landmarks only while a keyframe sees fewer (cost): in a segment initialised with
    # stage-1 gravity, and in one re-initialised in motion (docs/vio-backend.md)
    max_keyframe_landmarks: int = Field(60, ge=10)
    reinit_max_keyframe_landmarks: int = Field(70, ge=10)
    min_triangulation_angle_deg: float = Field(1.0, gt=0)
    min_landmark_depth_m: float = Field(0.5, gt=0)
    max_landmark_depth_m: float = Field(150.0, gt=0)
    max_triangulation_error_px: float = Field(3.0, gt=0)
    outlier_gate_px: float = Field(8.0, gt=0)  # observation vs IMU-predicted reprojection: not used
    outlier_reprojection_px: float = Field(3.0, gt=0)  # after the update: landmark rejected
    # warm restart of the smoother after a solver exception (same segment)
    restart_rot_sigma_rad: float = Field(0.005, gt=0)
    restart_pos_sigma_m: float = Field(0.05, gt=0)
    restart_vel_sigma_mps: float = Field(0.1, gt=0)
    restart_landmark_sigma_m: float = Field(0.3, gt=0)
    nonholonomic_sigma_mps: float = Field(0.0, ge=0)  # 0: off
    # Zero-velocity update at keyframes while stage 1 sees a standstill (0: off)
    zupt_velocity_sigma_mps: float = Field(0.01, ge=0)
    zupt_rotation_sigma_rad: float = Field(1.0e-4, gt=0)
    zupt_translation_sigma_m: float = Field(1.0e-3, gt=0)


class VioFailureConfig(_Section):
    """Failure detection (vio.py); VINS-Mono's live thresholds as defaults."""

    max_accel_bias_mps2: float = Field(2.5, gt=0)
    max_gyro_bias_radps: float = Field(1.0, gt=0)
    translation_jump_m: float = Field(5.0, gt=0)  # solved pose vs IMU prediction
    vertical_jump_m: float = Field(1.0, gt=0)
    rotation_jump_deg: float = Field(50.0, gt=0)
    max_speed_mps: float = Field(70.0, gt=0)
    min_tracked_landmarks: int = Field(8, ge=0)  # fewer in a keyframe counts as "too few"
    too_few_keyframes: int = Field(2, ge=1)  # consecutive keyframes with too few -> failure
    max_imu_gap_s: float = Field(0.5, gt=0)  # a longer IMU gap while tracking -> failure
    max_propagation_s: float = Field(1.0, gt=0)  # IMU-only output longer than this -> failure


# The flat keys of the VIO section before it was split: old key -> (section, key there).
# Still accepted (YAML files, ``--set vio.old_key=value``) with a warning naming the new path.
_VIO_FLAT_KEYS: dict[str, tuple[str, str]] = {
    "max_features": ("frontend", "max_features"),
    "min_feature_distance_px": ("frontend", "min_feature_distance_px"),
    "ransac_threshold_px": ("frontend", "ransac_threshold_px"),
    "keyframe_parallax_px": ("frontend", "keyframe_parallax_px"),
    "init_parallax_px": ("initialisation", "parallax_px"),
    "window_keyframes": ("window", "keyframes"),
    "feature_quality_level": ("frontend", "feature_quality_level"),
    "klt_window_px": ("frontend", "klt_window_px"),
    "klt_pyramid_levels": ("frontend", "klt_pyramid_levels"),
    "klt_max_iterations": ("frontend", "klt_max_iterations"),
    "klt_epsilon": ("frontend", "klt_epsilon"),
    "fb_max_error_px": ("frontend", "fb_max_error_px"),
    "fb_pyramid_levels": ("frontend", "fb_pyramid_levels"),
    "detect_max_width_px": ("frontend", "detect_max_width_px"),
    "ransac_confidence": ("frontend", "ransac_confidence"),
    "virtual_focal_px": ("frontend", "virtual_focal_px"),
    "keyframe_min_tracked": ("frontend", "keyframe_min_tracked"),
    "min_features_ok": ("frontend", "min_features_ok"),
    "use_clahe": ("frontend", "use_clahe"),
    "clahe_clip_limit": ("frontend", "clahe_clip_limit"),
    "clahe_tile_grid": ("frontend", "clahe_tile_grid"),
    "min_image_size_px": ("frontend", "min_image_size_px"),
    "dark_level": ("frontend", "dark_level"),
    "bright_level": ("frontend", "bright_level"),
    "bad_image_fraction": ("frontend", "bad_image_fraction"),
    "preint_accel_random_walk_floor_mps3_rthz": ("imu", "accel_random_walk_floor_mps3_rthz"),
    "preint_gyro_random_walk_floor_radps2_rthz": ("imu", "gyro_random_walk_floor_radps2_rthz"),
    "preint_integration_variance": ("imu", "integration_variance"),
    "imu_gap_factor": ("imu", "gap_factor"),
    "imu_max_gap_s": ("imu", "max_gap_s"),
    "static_parallax_px": ("initialisation", "static_parallax_px"),
    "static_imu_noise_factor": ("initialisation", "static_imu_noise_factor"),
    "static_accel_std_floor_mps2": ("initialisation", "static_accel_std_floor_mps2"),
    "static_gyro_std_floor_radps": ("initialisation", "static_gyro_std_floor_radps"),
    "static_accel_mean_floor_mps2": ("initialisation", "static_accel_mean_floor_mps2"),
    "static_gyro_mean_floor_radps": ("initialisation", "static_gyro_mean_floor_radps"),
    "static_window_s": ("initialisation", "static_window_s"),
    "static_min_duration_s": ("initialisation", "static_min_duration_s"),
    "static_accel_bias_prior_mps2": ("initialisation", "static_accel_bias_prior_mps2"),
    "static_gyro_bias_prior_radps": ("initialisation", "static_gyro_bias_prior_radps"),
    "static_max_yaw_sigma_deg": ("initialisation", "static_max_yaw_sigma_deg"),
    "static_max_gravity_mismatch_mps2": ("initialisation", "static_max_gravity_mismatch_mps2"),
    "static_max_duration_s": ("initialisation", "static_max_duration_s"),
    "pixel_sigma_px": ("window", "pixel_sigma_px"),
    "huber_k": ("window", "huber_k"),
    "init_window_keyframes": ("initialisation", "window_keyframes"),
    "init_min_correspondences": ("initialisation", "min_correspondences"),
    "init_min_span_s": ("initialisation", "min_span_s"),
    "init_estimate_accel_bias": ("initialisation", "estimate_accel_bias"),
    "init_accel_bias_prior_weight": ("initialisation", "accel_bias_prior_weight"),
    "init_gyro_rotation_sigma_rad": ("initialisation", "gyro_rotation_sigma_rad"),
    "sfm_ba_iterations": ("initialisation", "sfm_ba_iterations"),
    "init_position_sigma_m": ("initialisation", "position_sigma_m"),
    "init_velocity_sigma_mps": ("initialisation", "velocity_sigma_mps"),
    "init_max_scale_sigma_rel": ("initialisation", "max_scale_sigma_rel"),
    "init_max_scale_sigma_rel_static": ("initialisation", "max_scale_sigma_rel_static"),
    "init_stage1_force_factor": ("initialisation", "stage1_force_factor"),
    "init_static_gate_max_age_s": ("initialisation", "static_gate_max_age_s"),
    "gravity_prior_min_sigma_rad": ("initialisation", "gravity_prior_min_sigma_rad"),
    "gravity_prior_vio_sigma_rad": ("initialisation", "gravity_prior_vio_sigma_rad"),
    "gravity_prior_max_age_s": ("initialisation", "gravity_prior_max_age_s"),
    "init_ba_iterations": ("initialisation", "ba_iterations"),
    "init_smoother_iterations": ("initialisation", "smoother_iterations"),
    "init_prior_rot_sigma_rad": ("initialisation", "prior_rot_sigma_rad"),
    "init_prior_pos_sigma_m": ("initialisation", "prior_pos_sigma_m"),
    "init_prior_vel_sigma_mps": ("initialisation", "prior_vel_sigma_mps"),
    "init_prior_accel_bias_sigma_mps2": ("initialisation", "prior_accel_bias_sigma_mps2"),
    "init_prior_gyro_bias_sigma_radps": ("initialisation", "prior_gyro_bias_sigma_radps"),
    "init_align_gyro_bias_prior_sigma_radps": ("initialisation", "align_gyro_bias_prior_sigma_radps"),
    "init_gyro_bias_sigma_floor_radps": ("initialisation", "gyro_bias_sigma_floor_radps"),
    "smoother_type": ("window", "smoother_type"),
    "batch_smoother_iterations": ("window", "batch_smoother_iterations"),
    "smoother_relinearize_threshold": ("window", "smoother_relinearize_threshold"),
    "smoother_factorization": ("window", "smoother_factorization"),
    "smoother_extra_iterations": ("window", "smoother_extra_iterations"),
    "landmark_prior_sigma_m": ("window", "landmark_prior_sigma_m"),
    "landmark_prior_depth_fraction": ("window", "landmark_prior_depth_fraction"),
    "init_landmark_prior_sigma_m": ("initialisation", "landmark_prior_sigma_m"),
    "init_landmark_prior_depth_fraction": ("initialisation", "landmark_prior_depth_fraction"),
    "reinit_landmark_prior_sigma_m": ("window", "reinit_landmark_prior_sigma_m"),
    "reinit_landmark_prior_depth_fraction": ("window", "reinit_landmark_prior_depth_fraction"),
    "min_landmark_observations": ("window", "min_landmark_observations"),
    "max_keyframe_landmarks": ("window", "max_keyframe_landmarks"),
    "reinit_max_keyframe_landmarks": ("window", "reinit_max_keyframe_landmarks"),
    "min_triangulation_angle_deg": ("window", "min_triangulation_angle_deg"),
    "min_landmark_depth_m": ("window", "min_landmark_depth_m"),
    "max_landmark_depth_m": ("window", "max_landmark_depth_m"),
    "max_triangulation_error_px": ("window", "max_triangulation_error_px"),
    "outlier_gate_px": ("window", "outlier_gate_px"),
    "outlier_reprojection_px": ("window", "outlier_reprojection_px"),
    "max_keyframe_interval_s": ("window", "max_keyframe_interval_s"),
    "keyframe_min_common_tracks": ("window", "keyframe_min_common_tracks"),
    "keyframe_min_interval_s": ("window", "keyframe_min_interval_s"),
    "covariance_every_n_keyframes": ("window", "covariance_every_n_keyframes"),
    "restart_rot_sigma_rad": ("window", "restart_rot_sigma_rad"),
    "restart_pos_sigma_m": ("window", "restart_pos_sigma_m"),
    "restart_vel_sigma_mps": ("window", "restart_vel_sigma_mps"),
    "restart_landmark_sigma_m": ("window", "restart_landmark_sigma_m"),
    "nonholonomic_sigma_mps": ("window", "nonholonomic_sigma_mps"),
    "zupt_velocity_sigma_mps": ("window", "zupt_velocity_sigma_mps"),
    "zupt_rotation_sigma_rad": ("window", "zupt_rotation_sigma_rad"),
    "zupt_translation_sigma_m": ("window", "zupt_translation_sigma_m"),
    "fail_max_accel_bias_mps2": ("failure", "max_accel_bias_mps2"),
    "fail_max_gyro_bias_radps": ("failure", "max_gyro_bias_radps"),
    "fail_translation_jump_m": ("failure", "translation_jump_m"),
    "fail_vertical_jump_m": ("failure", "vertical_jump_m"),
    "fail_rotation_jump_deg": ("failure", "rotation_jump_deg"),
    "fail_max_speed_mps": ("failure", "max_speed_mps"),
    "fail_min_tracked_landmarks": ("failure", "min_tracked_landmarks"),
    "fail_too_few_keyframes": ("failure", "too_few_keyframes"),
    "fail_max_imu_gap_s": ("failure", "max_imu_gap_s"),
    "fail_max_propagation_s": ("failure", "max_propagation_s"),
}


class VioConfig(_Section):
    frontend: VioFrontendConfig = Field(default_factory=VioFrontendConfig)
    imu: VioImuConfig = Field(default_factory=VioImuConfig)
    initialisation: VioInitialisationConfig = Field(default_factory=VioInitialisationConfig)
    window: VioWindowConfig = Field(default_factory=VioWindowConfig)
    failure: VioFailureConfig = Field(default_factory=VioFailureConfig)

    @model_validator(mode="before")
    @classmethod
    def _move_flat_keys(cls, data: Any) -> Any:
        """Moves the old flat keys into their section, with a deprecation warning each."""
        if not isinstance(data, dict) or not any(k in _VIO_FLAT_KEYS for k in data):
            return data
        data = dict(data)
        for old in [k for k in data if k in _VIO_FLAT_KEYS]:
            section, key = _VIO_FLAT_KEYS[old]
            value = data.pop(old)
            target = data.get(section, {})
            if isinstance(target, BaseModel):
                target = target.model_dump(exclude_unset=True)
            if not isinstance(target, dict):
                raise ValueError(f"vio.{section}: expected a mapping, got {type(target).__name__}")
            if key in target:
                raise ValueError(
                    f"vio.{old} and vio.{section}.{key} are the same setting; give only vio.{section}.{key}"
                )
            log.warning("config: vio.%s is deprecated; use vio.%s.%s", old, section, key)
            data[section] = {**target, key: value}
        return data


class EstimatorConfig(_Section):
    calibration: CalibrationDefaults = Field(default_factory=CalibrationDefaults)
    global_fusion: GlobalFusionConfig = Field(default_factory=GlobalFusionConfig)
    vio: VioConfig = Field(default_factory=VioConfig)
