"""Scenario registry: lengths, durations and fault scripts as the issues ask."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.random import PCG64, Generator

from gvio.app.errors import UserError
from gvio.app.sim.config import make_sim_config
from gvio.app.sim.scenarios import SCENARIOS, get_scenario
from gvio.app.sim.sensors import simulate_gnss
from gvio.app.sim.simulate import build_drive


def _drive(name, **kw):
    s = SCENARIOS[name]
    return build_drive(s, make_sim_config(s.config), 0, **kw)


def _length(d):
    st = d.trajectory.state(np.arange(0, d.duration_s, 0.1))
    return float(np.sum(np.linalg.norm(np.diff(st.p_world_m, axis=0), axis=1)))


@pytest.mark.parametrize(
    "name,dur,length",
    [
        ("urban_loop", (280, 320), (2000, 2600)),
        ("urban_canyon", (250, 310), (1000, 1400)),
        ("tiny", (20, 30), (80, 400)),
        ("sample", (30, 60), (150, 700)),
    ],
)
def test_durations_and_lengths(name, dur, length):
    d = _drive(name)
    assert dur[0] <= d.duration_s <= dur[1]
    assert length[0] <= _length(d) <= length[1]


def test_long_drive_is_an_hour_of_laps():
    d = _drive("long_drive")
    assert d.duration_s == pytest.approx(3600.0)
    assert d.laps >= 10
    kinds = [f.kind for f in d.faults]
    assert kinds.count("odom_reset") >= 3 and kinds.count("gnss_multipath") >= 8


def test_urban_canyon_faults():
    d = _drive("urban_canyon")
    kinds = [f.kind for f in d.faults]
    # two VIO collapses, each tied to a vision-killing event
    assert kinds.count("odom_reset") + kinds.count("odom_jump") == 2
    assert {"camera_blackout", "aggressive_manoeuvre", "textureless"} <= set(kinds)
    man = next(f for f in d.faults if f.kind == "aggressive_manoeuvre")
    jump = next(f for f in d.faults if f.kind == "odom_jump")
    assert man.t_end_s <= jump.t_start_s <= man.t_end_s + 1.0
    assert man.magnitude > 4.0  # m/s^2 lateral
    mp = [f.magnitude for f in d.faults if f.kind == "gnss_multipath"]
    assert len(mp) >= 3 and min(mp) >= 5 and max(mp) <= 30
    # about 20 % of the receiver epochs degraded, corrupted or missing
    cfg = d.config
    g = simulate_gnss(d.trajectory, cfg.gnss, d.faults, d.duration_s, (0.0, 0.0, 0.0), Generator(PCG64(0)), True)
    sig = np.array([np.sqrt(f.cov_enu_m2[0, 0]) for f in g.fixes])
    nominal = cfg.gnss.sigma_enu_m[0]
    bad = np.sum(sig > nominal + 1e-9) + np.sum(g.corrupted) + np.sum([f.status < 0 for f in g.fixes])
    missing = g.n_epochs - len(g.fixes)
    frac = (bad + missing) / g.n_epochs
    assert 0.15 <= frac <= 0.30, frac


def test_tiny_has_what_unit_tests_need():
    d = _drive("tiny")
    kinds = {f.kind for f in d.faults}
    assert {"gnss_outage", "gnss_multipath", "odom_reset"} <= kinds
    assert SCENARIOS["tiny"].config["camera"]["width_px"] == 320


def test_unknown_scenario_lists_valid_ones():
    with pytest.raises(
        UserError,
        match="valid scenarios: calibration_figure8, calibration_loop, foreign_loop, long_drive, sample, tiny, "
        "urban_canyon, urban_loop",
    ):
        get_scenario("carla")


def test_duration_override_adds_laps_or_truncates():
    short = _drive("urban_loop")
    s = SCENARIOS["urban_loop"]
    longer = build_drive(s, make_sim_config(s.config), 0, duration_s=500.0)
    assert longer.duration_s == pytest.approx(500.0) and longer.laps > short.laps
    cut = build_drive(s, make_sim_config(s.config), 0, duration_s=100.0)
    assert cut.duration_s == pytest.approx(100.0)
    assert all(f.t_end_s <= 100.0 for f in cut.faults)
    none = build_drive(s, make_sim_config(s.config), 0, with_faults=False)
    assert none.faults == []


def test_calibration_loop_turns_and_changes_speed_in_every_minute():
    """What the online time-offset (speed changes) and lever-arm (turns) estimates need."""
    d = _drive("calibration_loop")
    assert not d.faults
    t = np.arange(0.0, d.duration_s, 0.1)
    st = d.trajectory.state(t)
    v = np.linalg.norm(np.diff(st.p_world_m, axis=0), axis=1) / 0.1
    heading = np.unwrap(np.arctan2(np.diff(st.p_world_m[:, 1]), np.diff(st.p_world_m[:, 0])))
    moving = v > 1.0
    for t0 in (5.0, 65.0):  # each minute after the initial standstill
        w = (t[1:] >= t0) & (t[1:] < t0 + 60.0)
        assert v[w].max() > 7.0 and v[w].min() < 0.5  # a stop and cruising
        h = heading[w & moving]
        assert abs(h[-1] - h[0]) > np.radians(4 * 90 - 20)  # at least four 90 deg turns


def test_calibration_figure8_turns_both_ways_and_stops_in_every_minute():
    """Left and right turns (a lateral lever arm then no longer looks like an odometry scale error,
    nor an along-track one like a rotation of the track) and 0-13 m/s (the time offset)."""
    d = _drive("calibration_figure8")
    assert not d.faults
    t = np.arange(0.0, d.duration_s, 0.1)
    st = d.trajectory.state(t)
    v = np.linalg.norm(st.v_world_mps[:, :2], axis=1)
    dyaw = np.diff(np.unwrap(st.euler_zyx_rad[:, 0]))
    for t0 in (5.0, 65.0):  # each minute after the initial standstill
        w = (t[1:] >= t0) & (t[1:] < t0 + 60.0)
        assert v[1:][w].max() > 12.0 and v[1:][w].min() < 0.1  # a stop and fast driving
        assert np.sum(np.abs(dyaw[w])) > np.radians(3 * 90 - 10)  # at least three 90 deg turns
        assert np.sum(dyaw[w][dyaw[w] > 0]) > np.radians(80) and -np.sum(dyaw[w][dyaw[w] < 0]) > np.radians(45)
    first = t[1:] < 100.0  # the first figure eight: three quarter turns each way
    assert np.sum(dyaw[first][dyaw[first] > 0]) == pytest.approx(np.radians(270), abs=np.radians(10))
    assert -np.sum(dyaw[first][dyaw[first] < 0]) == pytest.approx(np.radians(270), abs=np.radians(10))
