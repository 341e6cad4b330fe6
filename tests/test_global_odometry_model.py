"""How the global estimator models the odometry: gravity-aligned frames (roll/pitch held to the
odometry's) and, without a source covariance, the noise scale learnt from the GNSS innovations."""

from __future__ import annotations

import numpy as np
from test_global_synth import make_drive, replace_fix, truth_in_estimator_enu

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.global_fusion.odom_noise import OdometryNoiseScale
from gvio.estimator.run import refusion


def _feed(n: OdometryNoiseScale, rng, sigma_fix: float, sigma_pred_reported: float, sigma_pred_true: float, k: int):
    R = np.eye(3) * sigma_fix**2
    for _ in range(k):
        # the prediction's reported covariance grows with the scale in use (its factors carry it)
        P = np.eye(3) * (sigma_pred_reported * n.scale) ** 2
        r = rng.normal(0.0, 1.0, 3) * np.hypot(sigma_fix, sigma_pred_true)
        n.observe(r, R, P)


def test_noise_scale_finds_how_much_the_configured_sigmas_are_too_tight():
    cfg = GlobalFusionConfig()
    n = OdometryNoiseScale(cfg, enabled=True)
    # the odometry is 2.5x worse than configured: the prediction says 0.4 m, it errs by 1 m
    _feed(n, np.random.default_rng(1), 0.5, 0.4, 1.0, 3000)
    assert 2.1 < n.scale < 2.9


def test_noise_scale_is_bounded():
    cfg = GlobalFusionConfig()
    lo, hi = cfg.odom_noise_scale_bounds
    worse = OdometryNoiseScale(cfg, enabled=True)
    _feed(worse, np.random.default_rng(2), 0.5, 0.1, 3.0, 3000)  # 30x worse than configured
    assert worse.scale == hi
    better = OdometryNoiseScale(cfg, enabled=True)
    _feed(better, np.random.default_rng(3), 0.5, 1.0, 0.1, 3000)  # 10x better: the configured sigmas are a floor
    assert better.scale == lo == 1.0
    off = OdometryNoiseScale(cfg, enabled=False)
    _feed(off, np.random.default_rng(4), 0.5, 0.1, 3.0, 300)
    assert off.scale == 1.0 and off.fixes == 0


def test_noise_scale_ignores_bad_input():
    n = OdometryNoiseScale(GlobalFusionConfig(), enabled=True)
    n.observe(np.array([np.nan, 0.0, 0.0]), np.eye(3), np.eye(3))
    n.observe(np.zeros(3), np.eye(3), np.zeros((3, 3)))  # no predicted variance: nothing to learn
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
