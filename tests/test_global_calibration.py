"""Online GNSS time offset and lever-arm calibration in the global estimator (issue 6).

Synthetic drives with closed-form motion (no simulator): odometry = true increments plus small
noise with a per-step covariance, fixes of the antenna at the TRUE lever arm at time
``stamp - t_d``, and a calibration whose written lever arm is wrong.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pymap3d
import pytest

from gvio.app.export import tum_lines
from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.global_fusion.calib import gnss_calib_factor
from gvio.estimator.run import refusion
from gvio.estimator.types import Calibration, FusionMode, GnssFix, OdometrySample

LAT0, LON0, ALT0 = 48.137, 11.575, 520.0
NS = 1_000_000_000
LEVER_TRUE = np.array([0.3, 0.0, 1.2])


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def drive(
    duration_s, speed, yaw_rate, t_d, lever_written, seed=0, gnss_hz=10.0, sigma_m=0.5, odom_hz=20.0, odom_scale=1.0
):
    """(odometry, fixes, calibration, truth dict t_ns -> position) of one drive.

    ``speed(t)``, ``yaw_rate(t)`` and ``t_d(t)`` are functions of the true time (s); the odometry's
    translation increments are ``odom_scale`` times the true ones.
    """
    rng = np.random.default_rng(seed)
    dt = 1.0 / 200.0  # integrate the truth finely
    n = int(duration_s / dt) + 1
    ts = np.arange(n) * dt
    yaw = np.zeros(n)
    p = np.zeros((n, 3))
    for i in range(1, n):
        yaw[i] = yaw[i - 1] + yaw_rate(ts[i - 1]) * dt
        v = speed(ts[i - 1])
        p[i] = p[i - 1] + v * dt * np.array([math.cos(yaw[i - 1]), math.sin(yaw[i - 1]), 0.0])

    def truth_T(t):
        i = min(int(round(t / dt)), n - 1)
        T = np.eye(4)
        T[:3, :3] = _rot_z(yaw[i])
        T[:3, 3] = p[i]
        return T

    odo, truth = [], {}
    step = int(round(200.0 / odom_hz))
    T_prev = None
    T_odom = np.eye(4)
    cov_step = np.diag([0.003**2, 0.003**2, 0.003**2, 1e-4**2, 1e-4**2, 3e-4**2])  # ROS order: x y z roll pitch yaw
    for i in range(0, n, step):
        T = truth_T(ts[i])
        if T_prev is not None:
            d = np.linalg.inv(T_prev) @ T
            if np.linalg.norm(d[:3, 3]) > 1e-9:
                d[:3, 3] = odom_scale * d[:3, 3] + rng.normal(0, 0.003, 3)
                d[:3, :3] = _rot_z(rng.normal(0, 3e-4)) @ d[:3, :3]
            T_odom = T_odom @ d
        T_prev = T
        t_ns = int(round(ts[i] * NS))
        truth[t_ns] = T[:3, 3].copy()
        odo.append(OdometrySample(t_ns, T_odom.copy(), 0, cov_step))
    fixes = []
    gstep = int(round(200.0 / gnss_hz))
    for i in range(0, n, gstep):
        t_true = ts[i]
        T = truth_T(t_true)
        ant = T[:3, :3] @ LEVER_TRUE + T[:3, 3] + rng.normal(0, sigma_m, 3)
        lat, lon, alt = pymap3d.enu2geodetic(*ant, LAT0, LON0, ALT0)
        stamp = int(round((t_true + t_d(t_true)) * NS))
        if stamp <= 0:
            continue
        fixes.append(GnssFix(stamp, float(lat), float(lon), float(alt), np.diag([sigma_m**2] * 3)))
    return odo, fixes, Calibration(p_body_gnss_m=np.asarray(lever_written, dtype=float)), truth


def rough_config(**cal) -> GlobalFusionConfig:
    """A calibration known only roughly: t_d within 0.2 s, the lever arm within 0.5 m."""
    c = GlobalFusionConfig()
    c.calibration.estimate_time_offset = True  # off by default; these tests are about it being on
    c.calibration.estimate_lever_arm = True
    c.calibration.time_offset_prior_sigma_s = 0.2
    c.calibration.lever_arm_prior_sigma_m = 0.5
    for k, v in cal.items():
        setattr(c.calibration, k, v)
    return c


def city_speed(t):  # accelerating and braking between 4 and 12 m/s
    return 8.0 + 4.0 * math.sin(2 * math.pi * t / 23.0)


def city_turns(t):  # 90 deg turns, alternately left and right
    ph = t % 30.0
    return (math.pi / 2 / 6.0) * (1 if int(t // 30.0) % 2 == 0 else -1) if ph >= 24.0 else 0.0


LEVER_WRITTEN = LEVER_TRUE + np.array([0.4, -0.3, 0.0])
ALL_OFF = {"estimate_time_offset": False, "estimate_lever_arm": False, "estimate_odom_scale": False}


@pytest.fixture(scope="module")
def city():
    odo, fixes, cal, truth = drive(90.0, city_speed, city_turns, lambda t: 0.15, LEVER_WRITTEN, seed=1)
    res = refusion(rough_config(), odo, fixes, cal)
    return res, truth


def _rmse(poses, truth):
    e = [np.linalg.norm(p.T_enu_body[:2, 3] - truth[p.t_ns][:2]) for p in poses if p.t_ns in truth]
    return float(np.sqrt(np.mean(np.square(e))))


def test_loop_with_turns_recovers_offset_and_lever_arm(city):
    res, truth = city
    est = res.calibration
    assert est is not None and est.estimating_time_offset and est.estimating_lever_arm
    assert abs(est.time_offset_s - 0.15) < 0.01
    assert np.linalg.norm(est.lever_arm_m[:2] - LEVER_TRUE[:2]) < 0.15
    assert est.time_offset_sigma_s < 0.015 and est.separable
    assert np.all(est.lever_arm_sigma_m[:2] < 0.2)
    # the std is honest: the error is within 3 sigma
    assert abs(est.time_offset_s - 0.15) < 3 * est.time_offset_sigma_s + 1e-3
    # the history converges: early estimates are uncertain, later ones are not
    h = res.calibration_history
    assert h[0].time_offset_sigma_s > 3 * h[-1].time_offset_sigma_s
    assert not h[0].time_offset_trusted


def test_calibration_beats_ignoring_the_latency(city):
    """The fused trajectory with the estimation is far better than with the wrong calibration."""
    res, truth = city
    odo, fixes, cal, _ = drive(90.0, city_speed, city_turns, lambda t: 0.15, LEVER_WRITTEN, seed=1)
    off = refusion(rough_config(**ALL_OFF), odo, fixes, cal)
    assert off.calibration is None
    assert _rmse(res.poses, truth) < 0.6 * _rmse(off.poses, truth)


def test_straight_line_constant_speed_reported_not_separable():
    odo, fixes, cal, _ = drive(40.0, lambda t: 12.0, lambda t: 0.0, lambda t: 0.15, LEVER_TRUE, seed=2)
    res = refusion(rough_config(), odo, fixes, cal)
    est = res.calibration
    assert not est.time_offset_trusted and not est.separable
    assert est.time_offset_sigma_s > est_cfg_trusted()
    assert "along-track lever arm" in est.note and "not separable" in est.note
    assert not est.lever_arm_trusted and "needs turns" in est.note


def est_cfg_trusted() -> float:
    return GlobalFusionConfig().calibration.trusted_time_offset_sigma_s


@pytest.mark.parametrize("rate, with_scale", [(0.0003, True), (0.0015, False)])
def test_drifting_offset_is_tracked(rate, with_scale):
    """A slow drift (0.3 ms/s) is tracked with the odometry scale estimated; a fast one (1.5 ms/s,
    50 -> 185 ms over the drive) with the scale not estimated. (A drift of t_d at rate r makes
    the fixes look like odometry with a scale error of -r: with the scale estimated, a fast drift
    is partly taken as scale; docs/global-estimator.md.)"""

    def t_d(t):
        return 0.05 + rate * t

    odo, fixes, cal, _ = drive(90.0, city_speed, city_turns, t_d, LEVER_TRUE, seed=3)
    res = refusion(
        rough_config(time_offset_random_walk_s_per_rts=3e-3, estimate_odom_scale=with_scale), odo, fixes, cal
    )
    h = res.calibration_history
    errs = [e.time_offset_s - t_d(e.t_ns * 1e-9) for e in h if e.t_ns * 1e-9 > 45.0]
    assert len(errs) > 20
    assert float(np.sqrt(np.mean(np.square(errs)))) < 0.015
    assert h[-1].time_offset_s > 0.05 + 0.6 * rate * 90.0  # followed the drift, not stuck at the start


def test_standing_still_keeps_the_prior():
    """A vehicle at rest says nothing about t_d or the lever arm: the estimates do not move, their
    std does not shrink (it grows with the random walk) and they are flagged as not trustworthy."""
    c = rough_config(time_offset_prior_s=0.04)
    # 6 s straight at constant speed to align (the braking at its end says a little about t_d), then at rest
    odo, fixes, cal, _ = drive(
        70.0, lambda t: 8.0 if t < 6.0 else 0.0, lambda t: 0.0, lambda t: 0.04, LEVER_WRITTEN, seed=4
    )
    res = refusion(c, odo, fixes, cal)
    # once the braking at 6 s has left the 20 s window, only standstill data arrive
    rest = [e for e in res.calibration_history if e.t_ns * 1e-9 > 6.0 + c.smoother_lag_s + 1.0]
    assert len(rest) > 30
    first = rest[0]
    # (6 s of driving tell little: t_d trades with the odometry scale then; within 1 sigma here)
    assert abs(first.time_offset_s - 0.04) < max(0.01, first.time_offset_sigma_s)
    for e in rest:
        assert abs(e.time_offset_s - first.time_offset_s) < 2e-3
        assert np.linalg.norm(e.lever_arm_m - LEVER_WRITTEN) < 0.05  # the (wrong) written value: nothing to correct it
        assert e.time_offset_sigma_s >= first.time_offset_sigma_s - 1e-4
        assert np.all(e.lever_arm_sigma_m[:2] > 0.8 * c.calibration.lever_arm_prior_sigma_m)
        assert not e.time_offset_trusted and not e.lever_arm_trusted
    assert rest[-1].time_offset_sigma_s > first.time_offset_sigma_s  # random walk: less certain with time


def test_all_flags_off_is_the_plain_estimator():
    """With the three estimates off the calibration settings have no effect and no variable is created."""
    odo, fixes, cal, _ = drive(40.0, city_speed, city_turns, lambda t: 0.0, LEVER_TRUE, seed=5)
    a = rough_config(**ALL_OFF)
    b = rough_config(
        **ALL_OFF,
        time_offset_prior_s=0.3,
        time_offset_prior_sigma_s=0.01,
        lever_arm_prior_sigma_m=0.01,
        epoch_s=1.0,
        odom_scale_prior_sigma=0.5,
    )
    ra, rb = refusion(a, odo, fixes, cal), refusion(b, odo, fixes, cal)
    assert ra.calibration is None and ra.calibration_history == []
    assert tum_lines([(p.t_ns, p.T_enu_body) for p in ra.poses]) == tum_lines(
        [(p.t_ns, p.T_enu_body) for p in rb.poses]
    )
    on = refusion(rough_config(), odo, fixes, cal)
    assert tum_lines([(p.t_ns, p.T_enu_body) for p in on.poses]) != tum_lines(
        [(p.t_ns, p.T_enu_body) for p in ra.poses]
    )


def test_node_frame_and_offset_origin_jacobians():
    """The generalised factor (fix pose relative to its keyframe, offset about a propagation origin)."""
    rng = np.random.default_rng(7)
    X, D, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.D, gtsam.symbol_shorthand.L
    for _ in range(5):
        v = gtsam.Values()
        v.insert(X(0), gtsam.Pose3(gtsam.Rot3.RzRyRx(*rng.normal(size=3)), gtsam.Point3(*rng.normal(size=3))))
        v.insert(D(0), np.array([rng.normal() * 0.2]))
        v.insert(L(0), rng.normal(size=3))
        T_r = gtsam.Pose3(gtsam.Rot3.RzRyRx(*(0.1 * rng.normal(size=3))), gtsam.Point3(*rng.normal(size=3))).matrix()
        f = gnss_calib_factor(
            X(0),
            rng.normal(size=3),
            gtsam.noiseModel.Isotropic.Sigma(3, 1.0),
            rng.normal(size=3) * 10,
            rng.normal(size=3),
            offset_key=D(0),
            lever_key=L(0),
            offset_origin_s=0.12,
            T_node_body=T_r,
        )
        A, _ = f.linearize(v).jacobian()
        num = []
        for k, dim in ((X(0), 6), (D(0), 1), (L(0), 3)):
            J = np.zeros((3, dim))
            for i in range(dim):
                d = np.zeros(dim)
                d[i] = 1e-6
                vp, vm = gtsam.Values(v), gtsam.Values(v)
                if dim == 6:
                    vp.update(k, v.atPose3(k).retract(d))
                    vm.update(k, v.atPose3(k).retract(-d))
                else:
                    vp.update(k, v.atVector(k) + d)
                    vm.update(k, v.atVector(k) - d)
                J[:, i] = (f.unwhitenedError(vp) - f.unwhitenedError(vm)) / 2e-6
            num.append(J)
        np.testing.assert_allclose(A, np.hstack(num), atol=1e-6)


def test_report_line_metrics_and_eval_table(city):
    """What `gvio run` prints / writes and what `gvio eval` shows, from a real estimate."""
    from types import SimpleNamespace

    from gvio.app.evaluate import calibration_table
    from gvio.app.run import _calibration_metrics, calibration_line

    res, _ = city
    ge = SimpleNamespace(calibration=res.calibration)
    md = {"gnss_time_offset_s": "0.15", "p_body_gnss_true_m": "[0.3,0.0,1.2]"}
    m = _calibration_metrics(ge, Calibration(p_body_gnss_m=LEVER_WRITTEN), md)
    assert m["truth"]["time_offset_s"] == 0.15 and abs(m["time_offset_error_s"]) < 0.01
    assert m["lever_arm_configured_m"] == pytest.approx(list(LEVER_WRITTEN))
    line = calibration_line(m)
    assert f"{res.calibration.time_offset_s * 1e3:.1f} +- {res.calibration.time_offset_sigma_s * 1e3:.1f} ms" in line
    assert "lever arm p_body_gnss [" in line
    assert f"odometry scale {res.calibration.odom_scale:.4f} +- {res.calibration.odom_scale_sigma:.4f}" in line
    rows = calibration_table([("run", {"gnss_calibration": m}), ("plain", {})])
    assert len(rows) == 2 and rows[1][0] == "run" and rows[1][5] == "150.0"
    assert rows[1][4].startswith(f"{res.calibration.odom_scale:.4f} +- ")
    assert _calibration_metrics(SimpleNamespace(calibration=None), Calibration(), {}) is None


def test_calibration_off_on_vio_odometry_unless_asked():
    """On our VIO's odometry the calibration is off by default (its scale drift is not in the
    model); ``with_vio`` turns it on; other sources keep the user's setting."""
    from gvio.estimator.config import GlobalFusionConfig
    from gvio.estimator.pipeline import fusion_config_for

    c = GlobalFusionConfig()
    assert c.calibration.estimate_time_offset and c.calibration.estimate_lever_arm
    vio = fusion_config_for(c, "vio").calibration
    assert not vio.estimate_time_offset and not vio.estimate_lever_arm and not vio.estimate_odom_scale
    assert c.calibration.estimate_time_offset  # the user's config is not changed
    log = fusion_config_for(c, "log").calibration
    assert log.estimate_time_offset and log.estimate_lever_arm
    asked = GlobalFusionConfig(calibration={"with_vio": True})
    on = fusion_config_for(asked, "vio").calibration
    assert on.estimate_time_offset and on.estimate_lever_arm
    assert fusion_config_for(asked, "vio").odom_covariance == "ignore"


def test_odometry_scale_estimated_with_the_offset():
    """Odometry 2 % short while the speed changes: without the scale in the graph the offset takes
    part of it; with it both are recovered and the scale is reported."""
    odo, fixes, cal, truth = drive(90.0, city_speed, city_turns, lambda t: 0.1, LEVER_TRUE, seed=6, odom_scale=0.98)
    res = refusion(rough_config(), odo, fixes, cal)
    est = res.calibration
    assert est.estimating_odom_scale
    assert abs(est.odom_scale - 1.0 / 0.98) < 0.003
    assert 0.0 < est.odom_scale_sigma < 0.003
    assert abs(est.time_offset_s - 0.1) < 0.01
    assert est.as_dict()["odom_scale"] == pytest.approx(est.odom_scale)
    without = refusion(rough_config(estimate_odom_scale=False), odo, fixes, cal)
    assert without.calibration.odom_scale == 1.0 and not without.calibration.estimating_odom_scale
    assert _rmse(res.poses, truth) < _rmse(without.poses, truth)


def test_odometry_scale_restarts_with_a_new_odometry_segment():
    """Each odometry piece has its own scale: after a reset (new segment, new frame) the scale
    starts again from its prior and converges to the new piece's scale."""
    import dataclasses

    odo_a, fixes, cal, _ = drive(120.0, city_speed, city_turns, lambda t: 0.1, LEVER_TRUE, seed=7, odom_scale=0.98)
    odo_b, _, _, _ = drive(120.0, city_speed, city_turns, lambda t: 0.1, LEVER_TRUE, seed=7, odom_scale=1.02)
    shift = np.eye(4)
    shift[:3, :3] = _rot_z(0.7)
    shift[:3, 3] = [40.0, -15.0, 0.0]
    t_reset = 60 * NS
    odo = [o for o in odo_a if o.t_ns < t_reset] + [
        dataclasses.replace(o, T_odom_body=shift @ o.T_odom_body, segment_id=1) for o in odo_b if o.t_ns >= t_reset
    ]
    res = refusion(rough_config(), odo, fixes, cal)
    h = res.calibration_history
    before = [e for e in h if 50 * NS < e.t_ns < t_reset]
    assert before and abs(before[-1].odom_scale - 1.0 / 0.98) < 0.005
    after = res.calibration
    assert abs(after.odom_scale - 1.0 / 1.02) < 0.005  # the second piece's own scale
    assert abs(after.time_offset_s - 0.1) < 0.015


def from_standstill(t):  # 2 s standing, then 2 m/s^2 up to the city speed
    return 0.0 if t < 2.0 else min(2.0 * (t - 2.0), city_speed(t))


@pytest.mark.parametrize("align_min_sigma_m", [0.5, 1e-3])
def test_precise_receiver_with_rough_calibration_aligns_and_calibrates(align_min_sigma_m):
    """RTK-like fixes (3 cm) on a rough calibration, starting from standstill: the initial alignment
    must not weigh the fixes by their own few cm (the latency times a changing speed and the
    lever-arm error are decimetres), or it finds too few inliers and nothing is ever fused.
    1e-3 m is the old behaviour, kept as the control."""
    odo, fixes, cal, truth = drive(
        60.0, from_standstill, city_turns, lambda t: 0.15, LEVER_WRITTEN, seed=2, sigma_m=0.03
    )
    c = rough_config()
    c.align_min_sigma_m = align_min_sigma_m
    res = refusion(c, odo, fixes, cal)
    if align_min_sigma_m < 0.01:
        # the failure this floor fixes: never aligned, nothing fused (GNSS-only poses only)
        assert res.poses and all(p.mode == FusionMode.GNSS_ONLY for p in res.poses)
        assert res.calibration is None
        return
    assert sum(d.accepted for d in res.decisions) > 0.95 * len(fixes)
    est = res.calibration
    assert abs(est.time_offset_s - 0.15) < 0.01
    assert np.linalg.norm(est.lever_arm_m[:2] - LEVER_TRUE[:2]) < 0.1
    o = np.array(pymap3d.geodetic2enu(*res.enu_origin_lla, LAT0, LON0, ALT0))  # the estimator's ENU origin
    late = [
        np.linalg.norm(p.T_enu_body[:2, 3] + o[:2] - truth[p.t_ns][:2])
        for p in res.poses
        if p.t_ns in truth and p.t_ns > 40 * NS
    ]
    assert np.sqrt(np.mean(np.square(late))) < 0.1
