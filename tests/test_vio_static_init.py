"""Stage-1 static initialisation on simulated stationary data (paper Eqs. 10-14)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gvio.estimator.config import VioConfig
from gvio.estimator.types import ImuNoise, ImuSample
from gvio.estimator.vio.frontend import TrackedFrame
from gvio.estimator.vio.static_init import (
    EARTH_RATE_RADPS,
    StaticInitializer,
    coherent_parallax_px,
    estimate_static,
    rotation_body_world,
)

G = 9.80665
LAT_DEG = 48.1
MEMS = ImuNoise()  # 1e-4 rad/s/rtHz, 1e-3 m/s^2/rtHz: automotive MEMS
NAV = ImuNoise(  # navigation grade (ring-laser class): 0.0017 deg/rt(h)
    gyro_noise_density_radps_rthz=5.0e-7,
    accel_noise_density_mps2_rthz=2.0e-4,
    gyro_random_walk_radps2_rthz=1.0e-10,
    accel_random_walk_mps3_rthz=1.0e-5,
)
NAV_CFG = VioConfig(initialisation={"static_gyro_bias_prior_radps": 1.0e-7})  # calibrated turn-on bias (0.02 deg/h)


BG_DEFAULT = np.array([1e-3, -2e-3, 5e-4])  # rad/s
BA_DEFAULT = np.array([0.05, -0.03, 0.08])  # m/s^2


def earth_rate_enu(lat_deg: float) -> np.ndarray:
    lat = math.radians(lat_deg)
    return EARTH_RATE_RADPS * np.array([0.0, math.cos(lat), math.sin(lat)])


def simulate(
    rng: np.random.Generator,
    noise: ImuNoise,
    duration_s: float,
    rate_hz: float = 100.0,
    rpy: tuple[float, float, float] = (0.03, -0.02, 0.7),
    bg: np.ndarray = BG_DEFAULT,
    ba: np.ndarray = BA_DEFAULT,
    bg_drift_radps2: np.ndarray | None = None,
    t0_ns: int = 0,
) -> tuple[list[ImuSample], np.ndarray]:
    """Samples of an IMU at rest with attitude R_enu_body (from roll, pitch, yaw)."""
    R_enu_body = Rotation.from_euler("xyz", rpy).as_matrix()
    f_b = R_enu_body.T @ np.array([0.0, 0.0, G])
    w_b = R_enu_body.T @ earth_rate_enu(LAT_DEG)
    n = round(duration_s * rate_hz)
    sa = noise.accel_noise_density_mps2_rthz * math.sqrt(rate_hz)
    sg = noise.gyro_noise_density_radps_rthz * math.sqrt(rate_hz)
    t = np.arange(n) / rate_hz
    gyro = w_b + bg + rng.normal(0.0, sg, (n, 3))
    if bg_drift_radps2 is not None:
        gyro = gyro + t[:, None] * bg_drift_radps2
    acc = f_b + ba + rng.normal(0.0, sa, (n, 3))
    samples = [ImuSample(t0_ns + round(ti * 1e9), gyro[k], acc[k]) for k, ti in enumerate(t)]
    return samples, R_enu_body


def test_rotation_body_world_is_eq_11_to_13():
    z0 = np.array([0.1, -0.2, 1.0])
    z0 /= np.linalg.norm(z0)
    R = rotation_body_world(z0)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R[:, 2], z0)
    e = np.array([1.0, 0.0, 0.0])
    x0 = e - (e @ z0) * z0
    assert np.allclose(R[:, 0], x0 / np.linalg.norm(x0))
    # The body's yaw in {W} is zero: body x, seen in W, has no y component.
    assert abs((R.T @ e)[1]) < 1e-12
    # Degenerate reference (along gravity) falls back to another axis.
    R2 = rotation_body_world(np.array([1.0, 0.0, 0.0]))
    assert np.allclose(R2.T @ R2, np.eye(3), atol=1e-12)


def test_mems_biases_and_gravity_within_noise():
    rng = np.random.default_rng(7)
    bg = np.array([1e-3, -2e-3, 5e-4])
    ba = np.array([0.05, -0.03, 0.08])
    samples, R_enu_body = simulate(rng, MEMS, 10.0, bg=bg, ba=ba)
    r = estimate_static(samples, MEMS, G, VioConfig(), latitude_deg=LAT_DEG)
    assert r is not None
    assert r.n_imu_samples == 1000 and r.duration_s == pytest.approx(9.99)
    assert r.imu_rate_hz == pytest.approx(100.0)
    # Gyro bias (Eq. 14) within 3 sigma; the vertical earth rate is removed, the horizontal
    # part (unknown direction) is in the covariance.
    sig = np.sqrt(np.diag(r.gyro_bias_cov))
    assert np.all(np.abs(r.gyro_bias_radps - bg) <= 3.0 * sig)
    assert np.all(sig < 1e-4)
    # Gravity direction (Eq. 10): the accelerometer sees R^T g + b_a; the horizontal bias is
    # indistinguishable from tilt, so compare with that direction within the noise ...
    seen = R_enu_body.T @ np.array([0.0, 0.0, G]) + ba
    noise_tilt = MEMS.accel_noise_density_mps2_rthz / math.sqrt(10.0) / G
    ang = math.acos(min(1.0, float(r.gravity_dir_body @ (seen / np.linalg.norm(seen)))))
    assert ang <= 3.0 * math.sqrt(2.0) * noise_tilt
    # ... and with the true up within the stated tilt sigma.
    up_true = R_enu_body.T @ np.array([0.0, 0.0, 1.0])
    assert math.acos(min(1.0, float(r.gravity_dir_body @ up_true))) <= 3.0 * r.tilt_sigma_rad
    # Accel bias (Eq. 14): only its component along gravity is observable.
    assert "accel_bias_horizontal_unobservable" in r.flags
    along_true = float(ba @ up_true)
    assert abs(r.accel_bias_along_gravity_mps2 - along_true) <= 3.0 * r.accel_bias_along_gravity_sigma_mps2 + 1e-3
    assert np.allclose(np.cross(r.accel_bias_mps2, r.gravity_dir_body), 0.0, atol=1e-12)
    assert r.R_body_world @ np.array([0.0, 0.0, G]) + r.accel_bias_mps2 == pytest.approx(
        np.mean([s.accel_mps2 for s in samples], axis=0), abs=1e-9
    )
    # An automotive gyro cannot sense the earth's rotation: yaw left to the global estimator.
    assert not r.yaw_observable and r.R_enu_world is None and r.R_enu_body is None
    assert "yaw_unobservable_gyro_cannot_sense_earth_rate" in r.flags
    assert math.isinf(r.yaw_sigma_rad)


def test_gyro_bias_estimator_is_consistent_over_seeds():
    # Normalised errors over 40 runs: their RMS must be ~1 (not over- or under-confident).
    rng = np.random.default_rng(11)
    z = []
    for _ in range(40):
        bg = rng.normal(0.0, 2e-3, 3)
        samples, _ = simulate(rng, MEMS, 2.0, bg=bg)
        r = estimate_static(samples, MEMS, G, VioConfig(), latitude_deg=LAT_DEG)
        # compare against bias + horizontal earth rate (what the estimator cannot separate)
        z.extend((r.gyro_bias_radps - bg) / np.sqrt(np.diag(r.gyro_bias_cov)))
    rms = float(np.sqrt(np.mean(np.square(z))))
    assert 0.6 < rms < 1.3


def test_double_vector_yaw_with_navigation_grade_gyro():
    rng = np.random.default_rng(3)
    yaw = 0.7
    samples, R_enu_body = simulate(
        rng,
        NAV,
        30.0,
        rpy=(0.03, -0.02, yaw),
        bg=np.array([1e-8, -2e-8, 5e-9]),
        ba=np.array([2e-3, -1e-3, 4e-3]),
    )
    r = estimate_static(samples, NAV, G, NAV_CFG, latitude_deg=LAT_DEG)
    assert r.yaw_observable, r.flags
    assert "yaw_from_earth_rate" in r.flags
    assert r.R_enu_world is not None
    # Yaw of the body in ENU recovered within 3 sigma (and sigma is a few tenths of a degree).
    R_est = r.R_enu_body
    yaw_est = math.atan2(R_est[1, 0], R_est[0, 0])
    yaw_true = math.atan2(R_enu_body[1, 0], R_enu_body[0, 0])
    err = abs((yaw_est - yaw_true + math.pi) % (2 * math.pi) - math.pi)
    assert r.yaw_sigma_rad < math.radians(1.0)
    assert err <= 3.0 * r.yaw_sigma_rad
    # R_W^G is a pure rotation about up.
    assert np.allclose(r.R_enu_world[2], [0.0, 0.0, 1.0])
    # Earth rate removed from the gyro bias.
    assert np.all(np.abs(r.gyro_bias_radps - np.array([1e-8, -2e-8, 5e-9])) < 1e-6)


def test_double_vector_refused_with_mems_gyro_even_long():
    rng = np.random.default_rng(5)
    samples, _ = simulate(rng, MEMS, 60.0)
    r = estimate_static(samples, MEMS, G, VioConfig(), latitude_deg=LAT_DEG)
    assert not r.yaw_observable and r.R_enu_world is None
    # Even with a perfect bias prior the white noise alone is too high for 60 s.
    r2 = estimate_static(samples, MEMS, G, NAV_CFG, latitude_deg=LAT_DEG)
    assert not r2.yaw_observable


def test_double_vector_refused_when_gyro_bias_drifts():
    rng = np.random.default_rng(9)
    samples, _ = simulate(rng, NAV, 30.0, bg=np.zeros(3), ba=np.zeros(3), bg_drift_radps2=np.array([2e-7, 0.0, 0.0]))
    r = estimate_static(samples, NAV, G, NAV_CFG, latitude_deg=LAT_DEG)
    assert "gyro_bias_drifting" in r.flags
    assert not r.yaw_observable


def test_gravity_magnitude_mismatch_flagged():
    rng = np.random.default_rng(2)
    samples, _ = simulate(rng, MEMS, 2.0)
    r = estimate_static(samples, MEMS, 9.0, VioConfig())
    assert "gravity_magnitude_mismatch" in r.flags
    assert "latitude_unknown" in r.flags
    assert estimate_static(samples[:1], MEMS, G) is None


# ---------------------------------------------------------------------------------------------
# Detection
# ---------------------------------------------------------------------------------------------
def frame(t_ns: int, shift_px: float, n: int = 50) -> TrackedFrame:
    grid = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 10), np.linspace(-0.3, 0.3, n // 10)), -1).reshape(-1, 2)
    xy = grid + np.array([shift_px / VioConfig().frontend.virtual_focal_px, 0.0])
    return TrackedFrame(
        t_ns=t_ns,
        ids=np.arange(n, dtype=np.int64),
        uv_px=xy * 400 + 400,
        xy_norm=xy,
        ages=np.ones(n, np.int64),
        n_tracked=n,
        n_new=0,
        ransac_inlier_ratio=1.0,
        mean_parallax_px=0.0,
        is_keyframe=False,
        status="ok",
    )


def drive(
    init: StaticInitializer,
    samples,
    accel_onset_s=None,
    accel_mps2=0.0,
    parallax_rate_pxps=0.0,
    frame_hz=20.0,
):
    """Feed samples (and frames at frame_hz); from accel_onset_s add forward acceleration."""
    next_frame = 0
    for s in samples:
        t = s.t_ns / 1e9
        acc = np.array(s.accel_mps2, float)
        if accel_onset_s is not None and t >= accel_onset_s:
            acc = acc + np.array([accel_mps2, 0.0, 0.0])
        init.add_imu(ImuSample(s.t_ns, s.gyro_radps, acc))
        while next_frame / frame_hz <= t:
            tf = next_frame / frame_hz
            shift = 0.0 if accel_onset_s is None or tf < accel_onset_s else parallax_rate_pxps * (tf - accel_onset_s)
            init.add_frame(frame(round(tf * 1e9), shift))
            next_frame += 1


def test_detects_standstill_then_motion_start_imu():
    rng = np.random.default_rng(1)
    samples, _ = simulate(rng, MEMS, 5.0)
    init = StaticInitializer(VioConfig(), MEMS, G, imu_rate_hz=100.0, latitude_deg=LAT_DEG)
    drive(init, samples[:250])
    assert init.is_stationary and init.stationary_duration_s == pytest.approx(2.49, abs=0.02)
    r = init.estimate()
    assert r is not None and r.n_imu_samples == 250 and r.n_frames >= 40
    assert not init.motion_started
    # Smooth start: 0.5 m/s^2 forward; the images show the motion too.
    drive(init, samples[250:], accel_onset_s=3.0, accel_mps2=0.5, parallax_rate_pxps=20.0)
    assert init.motion_started
    done = init.last_completed
    assert done is not None
    # The period ends before the onset, at most one detection window early.
    assert 3.0 - VioConfig().initialisation.static_window_s - 0.05 <= done.t_end_ns / 1e9 < 3.0
    assert done.t_start_ns == 0
    assert not init.is_stationary


def test_detects_motion_from_parallax_alone():
    # Constant velocity looks like rest to the IMU; the images show the motion.
    rng = np.random.default_rng(4)
    samples, _ = simulate(rng, MEMS, 4.0)
    init = StaticInitializer(VioConfig(), MEMS, G, imu_rate_hz=100.0)
    drive(init, samples, accel_onset_s=2.0, accel_mps2=0.0, parallax_rate_pxps=20.0)
    assert init.motion_started
    done = init.last_completed
    assert 1.9 <= done.t_end_ns / 1e9 <= 2.1
    assert init.stationary_duration_s < 0.2  # every few frames a new event


def test_vibrating_imu_is_never_stationary():
    rng = np.random.default_rng(6)
    loud = ImuNoise(accel_noise_density_mps2_rthz=0.05, gyro_noise_density_radps_rthz=5e-3)
    samples, _ = simulate(rng, loud, 3.0)
    init = StaticInitializer(VioConfig(), MEMS, G)
    for s in samples:
        init.add_imu(s)
    assert not init.is_stationary
    assert init.estimate() is None
    assert init.n_motion_events > 100


def _black(t_ns: int) -> TrackedFrame:
    return TrackedFrame(
        t_ns,
        np.zeros(0, np.int64),
        np.zeros((0, 2)),
        np.zeros((0, 2)),
        np.zeros(0, np.int64),
        0,
        0,
        float("nan"),
        0.0,
        False,
        "black_image",
    )


def _feed(init: StaticInitializer, samples, frame_at) -> TrackedFrame | None:
    """Every IMU sample, and after sample k the frame ``frame_at(k, sample)`` unless None;
    returns the last frame fed."""
    last = None
    for k, s in enumerate(samples):
        init.add_imu(s)
        f = frame_at(k, s)
        if f is not None:
            init.add_frame(f)
            last = f
    return last


def test_bad_frames_and_samples_ignored():
    rng = np.random.default_rng(8)
    samples, _ = simulate(rng, MEMS, 2.0)
    init = StaticInitializer(VioConfig(), MEMS, G)
    _feed(init, samples, lambda k, s: _black(s.t_ns) if k % 10 == 0 else frame(s.t_ns, 0.0) if k % 10 == 5 else None)
    init.add_imu(ImuSample(samples[-1].t_ns + 1, np.array([np.nan] * 3), np.zeros(3)))
    init.add_imu(samples[3])  # out of order
    assert init.n_frames_ignored == 20
    assert init.is_stationary
    r = init.estimate()
    assert r is not None and r.n_imu_samples == 200 and r.n_frames == 20
    init.reset()
    assert init.estimate() is None and not init.is_stationary


def test_blackout_at_constant_velocity_gives_no_stage1_estimate():
    """The IMU alone cannot tell rest from constant velocity: a period seen mostly through
    black images (a camera blackout while driving) is quiet for the IMU but yields no
    estimate, neither while it lasts nor once the images show motion again."""
    rng = np.random.default_rng(9)
    samples, _ = simulate(rng, MEMS, 2.0)
    init = StaticInitializer(VioConfig(), MEMS, G, imu_rate_hz=100.0)
    _feed(init, samples, lambda k, s: None if k % 5 else _black(s.t_ns) if k >= 10 else frame(s.t_ns, 0.0))
    assert init.is_stationary and init.stationary_duration_s > 1.5
    assert init.estimate() is None
    t = samples[-1].t_ns
    init.add_frame(frame(t + 1, 0.0))
    init.add_frame(frame(t + 2, 5.0))  # parallax: motion, the period ends
    assert init.n_motion_events == 1 and init.last_completed is None and init.estimate() is None


def test_tracker_restart_during_standstill_does_not_end_the_period():
    rng = np.random.default_rng(12)
    samples, _ = simulate(rng, MEMS, 3.0)
    init = StaticInitializer(VioConfig(), MEMS, G, imu_rate_hz=100.0)

    def frame_at(k, s):
        if k % 5:
            return None
        f = frame(s.t_ns, 0.0)
        if k < 150:
            return f
        # after a bad image the tracker hands out new ids
        return TrackedFrame(
            f.t_ns, f.ids + 1000, f.uv_px, f.xy_norm, f.ages, 0, f.n_new, f.ransac_inlier_ratio, 0.0, True, "ok"
        )

    f = _feed(init, samples, frame_at)
    assert init.n_motion_events == 0 and not init.motion_started
    assert init.stationary_duration_s == pytest.approx(2.99)
    # ... and motion seen against the new reference still ends it.
    init.add_frame(
        TrackedFrame(samples[-1].t_ns + 1, f.ids, f.uv_px, f.xy_norm + 0.01, f.ages, 50, 0, 1.0, 4.6, True, "ok")
    )
    assert init.motion_started and init.last_completed.duration_s > 2.5


def test_coherent_parallax_ignores_pixel_noise_but_not_motion():
    rng = np.random.default_rng(21)
    f = 460.0
    xy = rng.uniform([-0.8, -0.6], [0.8, 0.6], (150, 2))
    noise = rng.normal(0.0, 0.5 / f, xy.shape)  # 0.5 px per axis
    plain = float(np.mean(np.linalg.norm(noise, axis=1))) * f
    assert plain > 0.55  # ~0.63: a plain mean of norms would see "motion"
    assert coherent_parallax_px(xy, xy + noise, f) < 0.3
    # Translation, zoom (forward motion) and rotation show in full or nearly.
    assert coherent_parallax_px(xy, xy + np.array([2.0 / f, 0.0]) + noise, f) == pytest.approx(2.0, abs=0.25)
    zoom = xy * 0.004
    full = float(np.mean(np.linalg.norm(zoom, axis=1))) * f
    assert coherent_parallax_px(xy, xy + zoom + noise, f) > 0.7 * full
    c, s_ = np.cos(0.004), np.sin(0.004)
    rot = xy @ np.array([[c, -s_], [s_, c]]).T - xy
    assert coherent_parallax_px(xy, xy + rot + noise, f) > 0.7 * float(np.mean(np.linalg.norm(rot, axis=1))) * f
    assert coherent_parallax_px(xy[:0], xy[:0], f) == 0.0


def test_noisy_tracks_at_rest_stay_stationary():
    rng = np.random.default_rng(22)
    samples, _ = simulate(rng, MEMS, 3.0)
    init = StaticInitializer(VioConfig(), MEMS, G, imu_rate_hz=100.0)
    base = rng.uniform([-0.8, -0.6], [0.8, 0.6], (120, 2))

    def frame_at(k, s):
        if k % 5:
            return None
        xy = base + rng.normal(0.0, 0.5 / VioConfig().frontend.virtual_focal_px, base.shape)
        return TrackedFrame(
            s.t_ns,
            np.arange(120, dtype=np.int64),
            xy * 400 + 400,
            xy,
            np.ones(120, np.int64),
            120,
            0,
            1.0,
            0.0,
            False,
            "ok",
        )

    _feed(init, samples, frame_at)
    assert init.n_motion_events == 0
    assert init.stationary_duration_s == pytest.approx(2.99)
    assert init.last_parallax_px < 0.5
