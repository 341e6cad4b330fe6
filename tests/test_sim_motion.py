"""Simulator motion: IMU consistent with the trajectory, car-like kinematics."""

from __future__ import annotations

import numpy as np
import pytest
from sim_support import integrate_imu_rk4, read_log

from gvio.app.sim.config import make_sim_config
from gvio.app.sim.scenarios import SCENARIOS
from gvio.app.sim.simulate import build_drive, simulate
from gvio.app.sim.trajectory import euler_zyx_to_R


@pytest.fixture(scope="module")
def clean_tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "tiny_clean.mcap"
    simulate("tiny", 4, out, noise=False, images=False, progress=False)
    return read_log(out)


@pytest.fixture(scope="module")
def loop_drive():
    s = SCENARIOS["urban_loop"]
    return build_drive(s, make_sim_config(s.config), 0)


def test_imu_integration_reproduces_ground_truth(clean_tiny):
    L = clean_tiny
    assert (L.imu_t[-1] - L.imu_t[0]) / 1e9 >= 30.0
    v0 = L.gt_R[0] @ L.gt_v_body[0]
    P, idx = integrate_imu_rk4(L.imu_t, L.gyro, L.accel, L.gt_p[0], v0, L.gt_R[0], float(L.meta["gravity_mps2"]))
    err = np.linalg.norm(P - L.gt_p[idx], axis=1)
    path = np.sum(np.linalg.norm(np.diff(L.gt_p, axis=0), axis=1))
    assert path > 100.0  # the vehicle really drove (with turns: tiny is a loop)
    assert err.max() < 0.05


def test_imu_integration_on_urban_loop_first_30s(loop_drive):
    """In-memory (no log): 30 s of the Carla-like loop including the first corner."""
    tr = loop_drive.trajectory
    t = np.arange(0, 3001) * 0.01
    st = tr.state(t)
    t_ns = np.round(t * 1e9).astype(np.int64)
    P, idx = integrate_imu_rk4(
        t_ns,
        st.omega_body_radps,
        st.f_body_mps2,
        st.p_world_m[0],
        st.v_world_mps[0],
        st.R_world_body[0],
        tr.gravity_mps2,
    )
    assert np.abs(np.diff(st.euler_zyx_rad[:, 0])).sum() > 1.0  # turned more than 1 rad
    assert np.linalg.norm(P - st.p_world_m[idx], axis=1).max() < 0.05


def test_angular_velocity_matches_attitude_derivative(loop_drive):
    tr = loop_drive.trajectory
    t = np.linspace(5.0, 290.0, 400)
    h = 1e-4
    st = tr.state(t)
    Rp = tr.state(t + h).R_world_body
    Rm = tr.state(t - h).R_world_body
    dR = (Rp - Rm) / (2 * h)
    W = np.einsum("nji,njk->nik", st.R_world_body, dR)  # R^T dR = [w]x
    w = np.column_stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]])
    np.testing.assert_allclose(w, st.omega_body_radps, atol=1e-6)
    # specific force: at rest +g on body z, in general R^T (a + g e_z)
    s1 = tr.state([1.0])
    np.testing.assert_allclose(s1.f_body_mps2[0], s1.R_world_body[0].T @ [0, 0, tr.gravity_mps2], atol=1e-6)
    np.testing.assert_allclose(
        st.f_body_mps2, np.einsum("nji,nj->ni", st.R_world_body, st.a_world_mps2 + [0, 0, tr.gravity_mps2]), atol=1e-9
    )


def test_car_like_kinematics(clean_tiny, loop_drive):
    L = clean_tiny
    # no side slip: the body-frame velocity is along x
    assert np.abs(L.gt_v_body[:, 1]).max() < 1e-3
    assert np.abs(L.gt_v_body[:, 2]).max() < 1e-3
    st = loop_drive.trajectory.state(np.arange(0, loop_drive.duration_s, 0.05))
    speed = np.linalg.norm(st.v_world_mps, axis=1)
    assert speed.max() <= 15.0 and speed.max() > 10.0
    vb = np.einsum("nji,nj->ni", st.R_world_body, st.v_world_mps)
    assert np.abs(vb[:, 1]).max() < 1e-3 and vb[:, 0].min() > -1e-3  # forward only
    # stops: besides start and end, the vehicle stands still somewhere mid-drive
    t = st.t_s
    mid = (t > 10) & (t < loop_drive.duration_s - 10)
    assert np.any(speed[mid] < 1e-3)
    # accelerations and brakings within car limits, smooth yaw rate
    a_long = np.einsum("ni,ni->n", st.a_world_mps2, st.v_world_mps / np.maximum(speed, 1e-6)[:, None])
    assert a_long.max() > 0.8 and a_long.min() < -1.5 and np.abs(a_long).max() < 4.0
    yaw_acc = np.diff(st.omega_body_radps[:, 2]) / 0.05
    assert np.abs(yaw_acc).max() < 1.0
    # small but non-zero pitch and roll
    _yaw, pitch, roll = st.euler_zyx_rad.T
    assert 0.002 < np.abs(pitch).max() < np.deg2rad(5)
    assert 0.005 < np.abs(roll).max() < np.deg2rad(5)
    # the loop is driven twice: the vehicle passes its start point again mid-drive
    p0 = st.p_world_m[0, :2]
    d = np.linalg.norm(st.p_world_m[:, :2] - p0, axis=1)
    assert np.any((d < 1.0) & mid)


def test_stationary_start(clean_tiny):
    L = clean_tiny
    first = L.gt_t - L.gt_t[0] < 3.0e9
    assert np.linalg.norm(L.gt_v_body[first], axis=1).max() < 1e-6
    assert np.abs(L.gyro[first]).max() < 1e-6
    g = float(L.meta["gravity_mps2"])
    np.testing.assert_allclose(np.linalg.norm(L.accel[first], axis=1), g, atol=1e-6)
    assert np.linalg.norm(L.gt_p[first] - L.gt_p[0], axis=1).max() < 1e-6


def test_route_follows_street_centre_lines(loop_drive):
    lay = loop_drive.scenario.layout
    xy = loop_drive.route.position_xy(np.linspace(0, loop_drive.route.length_m, 5000))
    gx = np.array([lay.street_x(i) for i in range(lay.n_blocks_x + 1)])
    gy = np.array([lay.street_y(j) for j in range(lay.n_blocks_y + 1)])
    dx = np.abs(xy[:, :1] - gx[None]).min(axis=1)
    dy = np.abs(xy[:, 1:] - gy[None]).min(axis=1)
    off = np.minimum(dx, dy)
    assert np.median(off) < 1e-6  # straights are on the centre lines
    assert off.max() < 0.5 * lay.street_width_m  # corners stay on the road
    R = euler_zyx_to_R(np.array([0.3]), np.array([0.1]), np.array([-0.2]))[0]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_imu_integration_with_gtsam_preintegration(clean_tiny):
    """Second implementation: gtsam's preintegration (midpoint samples, the accelerometer sample
    rotated by half a step, which makes gtsam's scheme second order) over the whole 30 s."""
    import gtsam

    L = clean_tiny
    p = gtsam.PreintegrationParams.MakeSharedU(float(L.meta["gravity_mps2"]))
    for setter in (p.setAccelerometerCovariance, p.setGyroscopeCovariance, p.setIntegrationCovariance):
        setter(np.eye(3) * 1e-8)
    pim = gtsam.PreintegratedImuMeasurements(p, gtsam.imuBias.ConstantBias())
    for k in range(len(L.imu_t) - 1):
        dt = (L.imu_t[k + 1] - L.imu_t[k]) / 1e9
        w = 0.5 * (L.gyro[k] + L.gyro[k + 1])
        f = gtsam.Rot3.Expmap(w * dt / 2).matrix() @ (0.5 * (L.accel[k] + L.accel[k + 1]))
        pim.integrateMeasurement(f, w, dt)
    s0 = gtsam.NavState(gtsam.Rot3(L.gt_R[0]), L.gt_p[0], L.gt_R[0] @ L.gt_v_body[0])
    s1 = pim.predict(s0, gtsam.imuBias.ConstantBias())
    assert np.linalg.norm(s1.position() - L.gt_p[-1]) < 0.05
    R_err = s1.attitude().matrix().T @ L.gt_R[-1]
    assert np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1)) < 1e-4


@pytest.mark.parametrize(
    "nodes,closed",
    [
        (((0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)), True),  # left and right turns
        (((0, 0), (0, 3), (4, 3), (4, 0)), True),  # clockwise
        (((0, 0), (1, 0), (3, 0), (3, 2)), False),  # straight through a node, open
    ],
)
def test_route_geometry(nodes, closed):
    from gvio.app.sim.route import build_route
    from gvio.app.sim.town import TownLayout

    lay = TownLayout()
    r = build_route(lay, list(nodes), closed=closed, laps=2 if closed else 1)
    s = np.linspace(0, r.length_m, 20001)
    xy = r.position_xy(s)
    psi = r.heading(s)
    # the tangent of the integrated positions is the analytic heading
    d = np.gradient(xy, s, axis=0)
    diff = np.angle(np.exp(1j * (np.arctan2(d[1:-1, 1], d[1:-1, 0]) - psi[1:-1])))
    assert np.abs(diff).max() < 1e-3
    np.testing.assert_allclose(np.gradient(psi, s)[1:-1], r.curvature(s)[1:-1], atol=2e-3)
    if closed:  # two laps: back at the start, heading turned by +-4 pi
        np.testing.assert_allclose(xy[-1], xy[0], atol=1e-6)
        assert abs(abs(psi[-1] - psi[0]) - 4 * np.pi) < 1e-9
    # every leg's straight part lies on a street centre line
    for a, b in r.legs:
        if b - a < 1.0:
            continue
        p = r.position_xy(np.linspace(a, b, 50))
        on_x = np.min(np.abs(p[:, :1] - np.array([lay.street_x(i) for i in range(5)])[None]), axis=1)
        on_y = np.min(np.abs(p[:, 1:] - np.array([lay.street_y(j) for j in range(4)])[None]), axis=1)
        assert np.minimum(on_x, on_y).max() < 1e-6


def test_route_rejects_impossible_geometry():
    from gvio.app.sim.route import build_route
    from gvio.app.sim.town import TownLayout

    with pytest.raises(ValueError, match="U-turn"):
        build_route(TownLayout(), [(0, 0), (1, 0), (0, 0)], closed=False)
    with pytest.raises(ValueError, match="too short"):
        build_route(
            TownLayout(block_size_m=10.0, street_width_m=6.0), [(0, 0), (1, 0), (1, 1), (0, 1)], turn_length_m=40.0
        )
