"""Simulated GNSS: noise statistics, lever arm, scripted faults, latency and calibration errors."""

from __future__ import annotations

import json

import numpy as np
import pymap3d
import pytest
from scipy import stats
from sim_support import read_log

from gvio.app.sim.simulate import simulate

TOPICS = ["/gnss/fix", "/ground_truth/odom", "/tf_static"]


def _enu(L):
    m = L.meta
    e, n, u = pymap3d.geodetic2enu(
        L.gnss_lla[:, 0],
        L.gnss_lla[:, 1],
        L.gnss_lla[:, 2],
        float(m["enu_origin_lat_deg"]),
        float(m["enu_origin_lon_deg"]),
        float(m["enu_origin_alt_m"]),
    )
    return np.column_stack([e, n, u])


def _truth_antenna(L, t_ns, lever):
    """True antenna position at times t_ns (on the IMU grid or interpolated linearly between samples)."""
    i = np.clip(np.searchsorted(L.gt_t, t_ns), 1, len(L.gt_t) - 1)
    w = ((t_ns - L.gt_t[i - 1]) / (L.gt_t[i] - L.gt_t[i - 1]))[:, None]
    p = (1 - w) * L.gt_p[i - 1] + w * L.gt_p[i]
    R = np.where(w[:, :, None] < 0.5, L.gt_R[i - 1], L.gt_R[i])
    return p + np.einsum("nij,j->ni", R, lever)


def _in(L, faults, kinds):
    m = np.zeros(len(L.gnss_t), bool)
    for f in faults:
        if f["kind"] in kinds:
            m |= (L.gnss_t >= f["t_start_ns"]) & (L.gnss_t < f["t_end_ns"])
    return m


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "loop.mcap"
    simulate("urban_loop", 11, out, duration_s=150.0, images=False, progress=False)
    return read_log(out, topics=TOPICS)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "tiny.mcap"
    simulate("tiny", 2, out, images=False, progress=False)
    return read_log(out, topics=TOPICS)


def test_noise_statistics_and_lever_arm(loop):
    L = loop
    lever = np.array(json.loads(L.meta["p_body_gnss_true_m"]))
    assert np.linalg.norm(lever) > 0.9  # about a metre
    err = _enu(L) - _truth_antenna(L, L.gnss_t, lever)
    clean = ~_in(L, L.fault_list(), ("gnss_multipath", "gnss_degraded", "gnss_no_fix")) & (L.gnss_status == 0)
    sig = np.sqrt(np.diagonal(L.gnss_cov[clean], axis1=1, axis2=2))
    np.testing.assert_allclose(sig, 1.0)  # the configured 1 m, reported honestly
    assert np.all(L.gnss_covtype[clean] == 2)  # DIAGONAL_KNOWN
    z = err[clean] / sig
    n = clean.sum()
    assert n > 1200
    assert np.all(np.abs(z.std(axis=0) - 1.0) < 0.07)
    assert np.all(np.abs(z.mean(axis=0)) < 4.0 / np.sqrt(n))  # no bias: the lever arm is applied
    chi2 = float(np.sum(z**2))
    assert stats.chi2.sf(chi2, z.size) > 1e-3 and stats.chi2.cdf(chi2, z.size) > 1e-3
    # without the lever arm the fixes would be biased by it (1.2 m up): clearly detectable
    err_nolever = _enu(L)[clean] - _truth_antenna(L, L.gnss_t[clean], np.zeros(3))
    assert abs(err_nolever[:, 2].mean() - lever[2]) < 0.1


def test_rate_and_outage(loop):
    L = loop
    out = [f for f in L.fault_list() if f["kind"] == "gnss_outage"]
    assert out
    for f in out:
        assert not np.any((L.gnss_t >= f["t_start_ns"]) & (L.gnss_t < f["t_end_ns"]))
    dt = np.diff(L.gnss_t) / 1e9
    assert np.median(dt) == pytest.approx(0.1)
    assert dt.max() >= out[0]["t_end_s"] - out[0]["t_start_s"]


def test_corrupted_fixes_are_where_the_metadata_says(tiny):
    L = tiny
    lever = np.array(json.loads(L.meta["p_body_gnss_true_m"]))
    faults = L.fault_list()
    kinds = {f["kind"] for f in faults}
    assert {"gnss_outage", "gnss_multipath", "gnss_no_fix", "gnss_degraded", "odom_reset"} <= kinds
    err = _enu(L) - _truth_antenna(L, L.gnss_t, lever)
    bad = np.zeros(len(L.gnss_t), bool)
    for a, b in json.loads(L.meta["gnss_corrupted_intervals"]):
        bad |= (L.gnss_t >= a) & (L.gnss_t < b)
    assert bad.sum() == int(L.meta["gnss_corrupted_fixes"]) > 10
    mp = next(f for f in faults if f["kind"] == "gnss_multipath")
    off = np.array(mp["params"]["offset_enu_m"])
    assert np.linalg.norm(off[:2]) == pytest.approx(mp["magnitude"])
    # multipath: the offset is there, the reported covariance stays nominal (optimistic)
    assert np.all(np.linalg.norm(err[bad][:, :2], axis=1) > mp["magnitude"] - 4.0)
    assert np.abs(err[bad].mean(axis=0) - off).max() < 1.0
    np.testing.assert_allclose(np.sqrt(np.diagonal(L.gnss_cov[bad], axis1=1, axis2=2)), 1.0)
    # clean fixes are within a few sigma
    nofix = L.gnss_status == -1
    deg = _in(L, faults, ("gnss_degraded",))
    clean = ~bad & ~nofix & ~deg
    assert np.abs(err[clean]).max() < 5.0
    from gvio.app.sim.faults import label_fixes

    lab = label_fixes(L.meta, L.gnss_t)
    assert np.array_equal(lab == "multipath", bad)
    assert np.array_equal(lab == "no_fix", L.gnss_status == -1)
    # NO_FIX messages: status -1, covariance unknown, only inside their interval
    assert nofix.sum() >= 9
    assert np.array_equal(nofix, _in(L, faults, ("gnss_no_fix",)))
    assert np.all(L.gnss_covtype[nofix] == 0)
    # degraded: larger noise, reported honestly
    sd = np.sqrt(np.diagonal(L.gnss_cov[deg], axis1=1, axis2=2))
    np.testing.assert_allclose(sd, next(f for f in faults if f["kind"] == "gnss_degraded")["magnitude"])
    assert np.sqrt(np.mean(err[deg] ** 2)) > 1.5


def test_latency_and_lever_arm_error(tmp_path):
    out = tmp_path / "lat.mcap"
    simulate(
        "urban_loop",
        5,
        out,
        duration_s=60.0,
        images=False,
        progress=False,
        sets=["gnss.latency_s=0.15", "gnss.latency_drift_s_per_s=0.0002", "gnss.lever_arm_error_m=[0.5, 0.0, 0.0]"],
    )
    L = read_log(out, topics=TOPICS)
    m = L.meta
    assert float(m["gnss_time_offset_s"]) == 0.15
    assert float(m["gnss_time_offset_drift_s_per_s"]) == 0.0002
    true_lever = np.array(json.loads(m["p_body_gnss_true_m"]))
    written = np.array(json.loads(m["p_body_gnss_written_m"]))
    np.testing.assert_allclose(written - true_lever, [0.5, 0.0, 0.0])
    tf = L.tf[("base_link", "gnss")].translation
    np.testing.assert_allclose([tf.x, tf.y, tf.z], written)  # the WRONG lever arm is what the log says
    t_rel = (L.gnss_t - int(m["start_time_ns"])) / 1e9
    # stamp = t_true + t_d(t_true); t_true is on the 10 Hz grid
    t_true = np.round((t_rel - 0.15) * 10) / 10
    t_d = 0.15 + 0.0002 * t_true
    np.testing.assert_allclose(t_rel, t_true + t_d, atol=1e-9)
    clean = ~_in(L, L.fault_list(), ("gnss_multipath", "gnss_degraded", "gnss_no_fix"))
    p = _enu(L)[clean]
    t_true_ns = int(m["start_time_ns"]) + np.round(t_true[clean] * 1e9).astype(np.int64)
    e_true = p - _truth_antenna(L, t_true_ns, true_lever)
    e_stamp = p - _truth_antenna(L, L.gnss_t[clean], true_lever)
    assert np.sqrt(np.mean(e_true**2)) < 1.1
    # at the stamp the fixes lag the vehicle: an along-track error of speed * t_d
    assert np.sqrt(np.mean(e_stamp[:, :2] ** 2)) > np.sqrt(np.mean(e_true[:, :2] ** 2)) + 0.05


def test_time_correlated_noise_option():
    """``gnss.noise_correlation_s``: Gauss-Markov errors with the same (honest) marginal sigma."""
    from numpy.random import PCG64, Generator

    from gvio.app.sim.config import make_sim_config
    from gvio.app.sim.scenarios import SCENARIOS
    from gvio.app.sim.sensors import simulate_gnss
    from gvio.app.sim.simulate import build_drive

    s = SCENARIOS["urban_loop"]
    cfg = make_sim_config(s.config, sets=["gnss.noise_correlation_s=1.0"])
    d = build_drive(s, cfg, 0, with_faults=False)
    g = simulate_gnss(d.trajectory, cfg.gnss, [], d.duration_s, (49.0, 8.4, 100.0), Generator(PCG64(1)), True)
    e = g.p_enu_reported_m - g.p_enu_antenna_true_m
    assert np.all(np.abs(e.std(axis=0) - 1.0) < 0.1)
    rho = np.corrcoef(e[1:, 0], e[:-1, 0])[0, 1]
    assert rho == pytest.approx(np.exp(-0.1 / 1.0), abs=0.03)
    np.testing.assert_allclose([np.sqrt(f.cov_enu_m2[0, 0]) for f in g.fixes], 1.0)
