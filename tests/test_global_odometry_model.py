"""How the global estimator models the odometry: gravity-aligned frames (roll/pitch held to the
odometry's) and, without a source covariance, the noise scale learnt from the GNSS innovations."""

from __future__ import annotations

import numpy as np
from test_global_synth import make_drive, replace_fix, truth_in_estimator_enu

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.global_fusion.odom_noise import OdometryNoiseScale
from gvio.estimator.run import refusion


def _feed(
    n: OdometryNoiseScale,
    rng,
    k_true: float,
    gaps: int,
    sigma_fix_reported: float = 1.5,
    sigma_fix_true: float = 1.5,
    growth_m2: float = 30.0,
):
    """A 5 Hz stream with ``gaps`` 10 s gaps: steady fixes whose prediction is certain (0.3 m),
    and after each gap one whose prediction grew by ``growth_m2`` per axis at scale 1 (its
    factors carry the scale in use: the growth reported is ``growth_m2 * scale^2``) while the
    odometry really grew ``growth_m2 * k_true^2``."""
    R = np.eye(3) * sigma_fix_reported**2
    P0 = np.eye(3) * 0.3**2
    t_ns = 0
    for _ in range(gaps):
        for _ in range(50):
            t_ns += 200_000_000
            r = rng.normal(0.0, 1.0, 3) * np.sqrt(sigma_fix_true**2 + 0.3**2)
            n.observe(r, R, P0, t_ns, 0)
        t_ns += 10_000_000_000
        P = P0 + np.eye(3) * growth_m2 * n.scale**2
        r = rng.normal(0.0, 1.0, 3) * np.sqrt(sigma_fix_true**2 + 0.3**2 + growth_m2 * k_true**2)
        n.observe(r, R, P, t_ns, 0)


def test_noise_scale_finds_how_far_the_configured_sigmas_are_off():
    cfg = GlobalFusionConfig(odom_noise_scale_bounds=(0.25, 4.0))
    for k_true in (2.5, 0.5):
        n = OdometryNoiseScale(cfg, enabled=True)
        _feed(n, np.random.default_rng(1), k_true, 200)
        assert 0.8 * k_true < n.scale < 1.25 * k_true, (k_true, n.scale)
        assert n.gaps == 200


def test_noise_scale_stays_at_one_without_gaps():
    """A steady stream says nothing about the odometry's drift (the prediction is far more
    certain than the fix), whatever its innovations: the scale stays 1."""
    n = OdometryNoiseScale(GlobalFusionConfig(), enabled=True)
    rng = np.random.default_rng(5)
    for i in range(3000):
        n.observe(rng.normal(0.0, 3.0, 3), np.eye(3), np.eye(3) * 0.1, (i + 1) * 200_000_000, 0)
    assert n.scale == 1.0 and n.gaps == 0


def test_a_pessimistic_receiver_does_not_read_as_precise_odometry():
    """The receiver reports twice its real variance: the steady fixes say so (``a`` near 0.5)
    and the gaps' scale stays that of the odometry."""
    n = OdometryNoiseScale(GlobalFusionConfig(), enabled=True)
    _feed(n, np.random.default_rng(6), 1.0, 200, sigma_fix_reported=3.0, sigma_fix_true=3.0 / np.sqrt(2.0))
    assert 0.4 < n.receiver_variance_scale < 0.6
    assert 0.8 < n.scale < 1.25


def test_noise_scale_is_bounded():
    cfg = GlobalFusionConfig()
    lo, hi = cfg.odom_noise_scale_bounds
    worse = OdometryNoiseScale(cfg, enabled=True)
    _feed(worse, np.random.default_rng(2), 30.0, 100)  # 30x worse than configured
    assert worse.scale == hi
    better = OdometryNoiseScale(cfg, enabled=True)
    _feed(better, np.random.default_rng(3), 0.1, 100)  # 10x better: the configured sigmas are a floor
    assert better.scale == lo == 1.0
    lower = GlobalFusionConfig(odom_noise_scale_bounds=(0.25, 4.0))
    better = OdometryNoiseScale(lower, enabled=True)
    _feed(better, np.random.default_rng(3), 0.02, 100)  # 50x better
    assert better.scale == 0.25
    off = OdometryNoiseScale(cfg, enabled=False)
    _feed(off, np.random.default_rng(4), 3.0, 20)
    assert off.scale == 1.0 and off.fixes == 0


def test_noise_scale_ignores_bad_input():
    n = OdometryNoiseScale(GlobalFusionConfig(), enabled=True)
    n.observe(np.array([np.nan, 0.0, 0.0]), np.eye(3), np.eye(3))
    n.observe(np.zeros(3), np.eye(3), np.zeros((3, 3)))  # no predicted variance: nothing to learn
    n.observe(np.zeros(3), np.zeros((3, 3)), np.eye(3))  # a receiver that reports zero sigma
    assert n.fixes == 0 and n.scale == 1.0


def test_gravity_aligned_odometry_keeps_the_height_in_an_outage():
    """Fixes with a vertical error that drifts (+4 m over the 40 s before the outage) and a 40 s
    outage: with the frame taken as gravity-aligned the keyframes' pitch stays the odometry's, so
    the height in the outage follows the odometry; with it free the fixes tilt the graph."""
    d = make_drive(duration_s=130.0, seed=3)
    t_a, t0, t1 = 20 * 10**9, 60 * 10**9, 100 * 10**9
    fixes = []
    for f in d.fixes:
        if t0 <= f.t_ns < t1:
            continue
        if t_a <= f.t_ns < t0:
            f = replace_fix(f, alt_m=f.alt_m + 4.0 * (f.t_ns - t_a) / (t0 - t_a))
        fixes.append(f)
    growth = {}
    for setting in ("yes", "no"):
        r = refusion(GlobalFusionConfig(odom_gravity_aligned=setting), d.odometry, fixes, d.calibration)
        assert r.odometry_model["gravity_aligned"] is (setting == "yes")
        tru = truth_in_estimator_enu(d, r.enu_origin_lla)
        e_up = [p.T_enu_body[2, 3] - tru[p.t_ns][2] for p in r.poses if t0 <= p.t_ns < t1 and p.t_ns in tru]
        growth[setting] = float(np.max(np.abs(np.asarray(e_up) - e_up[0])))
    dist_m = 8.0 * 40.0
    assert growth["yes"] < 0.005 * dist_m
    assert growth["yes"] < growth["no"]


def test_metadata_says_whether_the_odometry_is_gravity_aligned():
    from gvio.app.config import GvioConfig
    from gvio.app.odometry_sources import effective_config

    cfg = GvioConfig()
    assert cfg.global_fusion.odom_gravity_aligned == "auto"
    no = effective_config(cfg, "log", {"odom_gravity_aligned": "false"})
    assert no.global_fusion.odom_gravity_aligned == "no"
    assert effective_config(cfg, "log", {"odom_gravity_aligned": "true"}).global_fusion.odom_gravity_aligned == "yes"
    assert effective_config(cfg, "vio", {"odom_gravity_aligned": "false"}).global_fusion.odom_gravity_aligned == "auto"
    assert effective_config(cfg, "log", {"odom_gravity_aligned": "maybe"}) is cfg


def test_a_constant_yaw_rate_bias_is_measured_and_carried_through_a_gnss_gap():
    """Odometry whose heading drifts at a constant 0.5 mrad/s against ENU (a gyro bias) with
    little random walk, and a 40 s gap in the fixes: the rate is measured from the fused fixes
    before the gap, and with it the heading error stays what it was at the gap's start instead
    of growing by the bias times 40 s (1.1 deg)."""
    from gvio.estimator.geometry import yaw_of

    d = make_drive(duration_s=300.0, seed=4, odom_yaw_drift_radps=5e-4)
    t0, t1 = 230 * 10**9, 270 * 10**9
    fixes = [f for f in d.fixes if not (t0 <= f.t_ns < t1)]
    truth_R = {g.t_ns: g.T_enu_body[:3, :3] for g in d.truth}
    out = {}
    for on in (True, False):
        r = refusion(GlobalFusionConfig(odom_yaw_rate_estimate=on), d.odometry, fixes, d.calibration)
        gap = [p for p in r.poses if t0 <= p.t_ns < t1 and p.t_ns in truth_R]
        e = [yaw_of(p.T_enu_body[:3, :3]) - yaw_of(truth_R[p.t_ns]) for p in (gap[0], gap[-1])]
        out[on] = (abs(float(np.remainder(e[1] - e[0] + np.pi, 2 * np.pi) - np.pi)), r.odometry_model["heading_drift"])
    hd = out[True][1]
    assert -6.5e-4 < hd["applied_rad_s"] < -3.5e-4, hd  # the odometry turns faster than the vehicle
    assert out[False][1]["applied_rad_s"] == 0.0
    assert out[False][0] > 0.015, out  # without: the bias over the gap
    assert out[True][0] < 0.3 * out[False][0], out


def test_heading_drift_does_not_take_a_random_walk_for_a_rate():
    """Chunk offsets that only wander (a random walk of 2 mrad per sqrt(m), no bias): the rate
    stays unused, and the random walk is measured."""
    from gvio.estimator.global_fusion.yaw_rate import HeadingDrift

    cfg = GlobalFusionConfig()
    used = 0
    walks = []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        h = HeadingDrift(cfg)
        offset, p_odom, p_enu = 0.3, np.array([200.0, 0.0, 0.0]), np.zeros(3)
        for k in range(1, 300 * 5):  # 300 s of 5 Hz fixes at 10 m/s on a circle of 200 m radius
            t_s = k * 0.2
            offset += rng.normal(0.0, 2e-3 * np.sqrt(2.0))  # 2 m per fix
            ang = t_s * 10.0 / 200.0
            step = 200.0 * np.array([np.cos(ang), np.sin(ang), 0.0]) - p_odom
            p_odom = p_odom + step
            c, s = np.cos(offset), np.sin(offset)
            p_enu = p_enu + np.array([c * step[0] - s * step[1], s * step[0] + c * step[1], 0.0])
            h.add_fix(0, t_s, 10.0 * t_s, p_odom, p_enu + rng.normal(0.0, 1.0, 3), 1.0)
        used += h.applied_rad_s != 0.0
        q = h.measured_q
        assert q is not None and 5e-4 < np.sqrt(q) < 5e-3, q
        walks.append(np.sqrt(q))
    assert used <= 2, used
    assert 1.2e-3 < np.median(walks) < 3.5e-3, walks
