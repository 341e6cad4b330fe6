"""Synthetic local odometry: VIO-like drift, honest per-step covariance, scripted collapses."""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.random import PCG64, Generator
from sim_support import read_log

from gvio.app.sim.config import make_sim_config
from gvio.app.sim.scenarios import SCENARIOS
from gvio.app.sim.sensors import simulate_odometry
from gvio.app.sim.simulate import build_drive, simulate


def _rel_drift_pct(E: np.ndarray, T: np.ndarray, dist: np.ndarray, lengths=(100.0, 200.0, 300.0, 400.0)) -> float:
    """KITTI-style relative translation error (percent of distance) over stretches of ``lengths``."""
    errs = []
    for length in lengths:
        for i in range(0, len(dist), 20):
            j = int(np.searchsorted(dist, dist[i] + length))
            if j >= len(dist):
                break
            dE = np.linalg.inv(E[i]) @ E[j]
            dT = np.linalg.inv(T[i]) @ T[j]
            errs.append(np.linalg.norm(dE[:3, 3] - dT[:3, 3]) / length)
    return 100.0 * float(np.mean(errs))


@pytest.fixture(scope="module")
def loop():
    s = SCENARIOS["urban_loop"]
    cfg = make_sim_config(s.config)
    return build_drive(s, cfg, 0, with_faults=False), cfg


def test_drift_is_about_one_to_two_percent(loop):
    drive, cfg = loop
    drifts, yaw_z = [], []
    for seed in range(3):
        o = simulate_odometry(drive.trajectory, cfg.odom, [], drive.duration_s, Generator(PCG64(seed)), True)
        E = np.array([s.T_odom_body for s in o.samples])
        st = drive.trajectory.state(np.array([s.t_ns for s in o.samples]) / 1e9)
        T = st.T_world_body()
        dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(st.p_world_m, axis=0), axis=1))])
        drifts.append(_rel_drift_pct(E, T, dist))
        # yaw increments: error / reported sigma ~ N(0, 1) (the covariance is honest)
        yaw_hat = np.unwrap(np.arctan2(E[:, 1, 0], E[:, 0, 0]))
        dyaw_err = np.diff(yaw_hat) - np.diff(st.euler_zyx_rad[:, 0])
        sig = np.sqrt(np.array([s.cov_pose[5, 5] for s in o.samples[1:]]))
        yaw_z.append(dyaw_err / sig)
        # roll and pitch stay bounded (no drift)
        roll_hat = np.arctan2(E[:, 2, 1], E[:, 2, 2])
        assert np.abs(roll_hat - st.euler_zyx_rad[:, 2]).max() < 0.02
    assert 0.7 < np.mean(drifts) < 2.5, drifts
    z = np.concatenate(yaw_z)
    assert abs(z.std() - 1.0) < 0.1
    # no noise: the odometry is the true motion in its own frame
    o = simulate_odometry(drive.trajectory, cfg.odom, [], drive.duration_s, Generator(PCG64(0)), False)
    E = np.array([s.T_odom_body for s in o.samples])
    T = drive.trajectory.state(np.array([s.t_ns for s in o.samples]) / 1e9).T_world_body()
    for i, j in ((0, len(E) - 1), (100, 2000), (3000, 3001)):
        np.testing.assert_allclose(np.linalg.inv(E[i]) @ E[j], np.linalg.inv(T[i]) @ T[j], atol=1e-6)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "tiny.mcap"
    simulate("tiny", 3, out, images=False, progress=False)
    return read_log(out, topics=["/odom", "/ground_truth/odom"])


def test_reset_and_jump(tiny):
    L = tiny
    assert L.meta["odom_source"] == "synthetic"
    faults = L.fault_list()
    reset = next(f for f in faults if f["kind"] == "odom_reset")
    jump = next(f for f in faults if f["kind"] == "odom_jump")
    seg = np.array([int(f.split("_")[1]) for f in L.odom_frame])
    failed = np.array([c.endswith("_failed") for c in L.odom_child])
    in_reset = (L.odom_t >= reset["t_start_ns"]) & (L.odom_t < reset["t_end_ns"])
    assert np.array_equal(failed, in_reset)  # the failure flag exactly during the collapse
    assert np.all(seg[L.odom_t < reset["t_start_ns"]] == 0)
    assert np.all(seg[L.odom_t >= reset["t_end_ns"]] == 1)
    # after the reset the new frame starts at the origin
    k = int(np.flatnonzero(L.odom_t >= reset["t_end_ns"])[0])
    assert np.linalg.norm(L.odom_p[k]) < 1e-9
    segs = L.jmeta("odom_segments")
    assert [s["id"] for s in segs] == [0, 1]
    # the jump: one step of about its magnitude, same segment, no failure flag
    j = int(np.flatnonzero(L.odom_t >= jump["t_start_ns"])[0])
    step = np.linalg.norm(L.odom_p[j] - L.odom_p[j - 1])
    assert step > jump["magnitude"] - 1.0
    assert seg[j] == seg[j - 1] and not failed[j]
    others = np.linalg.norm(np.diff(L.odom_p, axis=0), axis=1)
    others[j - 1] = 0.0
    others[k - 1] = 0.0
    assert others.max() < 1.0  # 20 Hz at <= 15 m/s
    assert json.loads(L.meta["vio_collapse_times_ns"]) == sorted([reset["t_start_ns"], jump["t_start_ns"]])
    # covariance: 6x6 ROS order, positive diagonal
    d = np.diagonal(L.odom_cov, axis1=1, axis2=2)
    assert np.all(d > 0)
