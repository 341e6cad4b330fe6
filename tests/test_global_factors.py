"""Lever arm and Jacobians: GPSFactorArm on a turn in place, the antenna Jacobian of the gating."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from gvio.estimator.geometry import antenna_jacobian, interpolate_T, pose3
from gvio.estimator.global_fusion.graph import PoseGraph


def rz(a):
    return gtsam.Rot3.Yaw(a).matrix()


def T_of(R, p):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def test_turn_in_place_moves_antenna_on_a_circle_and_graph_recovers_the_centre():
    lever = np.array([1.5, 0.5, 1.2])
    centre = np.array([10.0, -4.0, 0.0])
    g = PoseGraph(lag_s=100.0, relinearize_threshold=0.01)
    yaws = np.linspace(0, 2 * math.pi, 37)[:-1]
    ants = []
    for i, a in enumerate(yaws):
        T_true = T_of(rz(a), centre)
        ant = T_true[:3, :3] @ lever + centre
        ants.append(ant)
        g.add_node(i, float(i), T_of(rz(a + 0.05), centre + [1.0, 1.0, 0.0]))  # perturbed start
        if i == 0:
            g.add_prior(i, T_of(rz(a + 0.05), centre + [1.0, 1.0, 0.0]), np.diag([1e-2, 1e-2, 1.0, 100, 100, 100]))
        else:
            rel = np.linalg.inv(T_of(rz(yaws[i - 1]), centre)) @ T_true
            g.add_between(i - 1, i, rel, np.diag([1e-6] * 3 + [1e-4] * 3))
        g.add_gnss(i, ant, lever, np.eye(3) * 0.01, 1.345)
        g.update(float(i))
    ants = np.array(ants)
    radius = np.linalg.norm(ants[:, :2] - centre[:2], axis=1)
    assert np.allclose(radius, np.hypot(1.5, 0.5))  # the antenna moves on a circle ...
    assert np.ptp(ants[:, 2]) == pytest.approx(0.0)
    g.refresh_window()
    for i, a in enumerate(yaws):  # ... and the body stays at its centre, with the right heading
        T = g.estimates[i]
        assert np.linalg.norm(T[:3, 3] - centre) < 0.02
        assert (
            abs(math.atan2(T[1, 0], T[0, 0]) - math.atan2(math.sin(a), math.cos(a))) < 0.01
            or abs(abs(math.atan2(T[1, 0], T[0, 0]) - math.atan2(math.sin(a), math.cos(a))) - 2 * math.pi) < 0.01
        )


def test_without_lever_arm_the_body_would_circle():
    # sanity of the test above: ignoring the lever arm puts the body on the antenna circle
    lever = np.array([1.5, 0.5, 1.2])
    T = T_of(rz(1.0), [0.0, 0.0, 0.0])
    f = gtsam.GPSFactorArm(
        gtsam.symbol("x", 0), T[:3, :3] @ lever, np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
    )
    v = gtsam.Values()
    v.insert(gtsam.symbol("x", 0), pose3(T))
    assert f.error(v) > 1.0


def numerical_jacobian(fun, T, eps=1e-6):
    X = pose3(T)
    base = fun(X)
    J = np.zeros((base.size, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        J[:, k] = (fun(X.retract(d)) - fun(X.retract(-d))) / (2 * eps)
    return J


def test_antenna_jacobian_numerically():
    rng = np.random.default_rng(4)
    lever = np.array([0.4, -0.3, 1.1])
    for _ in range(5):
        R = gtsam.Rot3.Expmap(rng.normal(size=3)).matrix()
        T = T_of(R, rng.normal(size=3) * 10)
        J_num = numerical_jacobian(lambda X: X.rotation().matrix() @ lever + X.translation(), T)
        assert np.allclose(antenna_jacobian(R, lever), J_num, atol=1e-6)


def test_gps_factor_arm_jacobian_numerically():
    rng = np.random.default_rng(5)
    lever = np.array([0.3, 0.1, 1.2])
    key = gtsam.symbol("x", 0)
    f = gtsam.GPSFactorArm(key, np.array([1.0, 2.0, 3.0]), lever, gtsam.noiseModel.Unit.Create(3))
    T = T_of(gtsam.Rot3.Expmap(rng.normal(size=3)).matrix(), rng.normal(size=3))
    v = gtsam.Values()
    v.insert(key, pose3(T))
    A = f.linearize(v).jacobian()[0]  # whitened (unit noise): d error / d tangent
    J_num = numerical_jacobian(lambda X: f.evaluateError(X), T)
    assert np.allclose(A, J_num, atol=1e-6)


def test_interpolation_is_constant_twist():
    Ta = T_of(np.eye(3), [0.0, 0.0, 0.0])
    Tb = T_of(rz(math.pi / 2), [10.0, 10.0, 0.0])
    Tm = interpolate_T(Ta, Tb, 0.5)
    assert math.atan2(Tm[1, 0], Tm[0, 0]) == pytest.approx(math.pi / 4)
    assert np.allclose(interpolate_T(Ta, Tb, 1.0), Tb)
    assert np.allclose(interpolate_T(Ta, Tb, 0.0), Ta)


@pytest.mark.parametrize("every_s", [0.0, 1.0])
def test_keyframes_leave_the_window_in_chunks_as_the_smoother_marginalises_them(every_s):
    # a straight drive at 1 m/s, a node every 0.25 s, GNSS on every node, a 2 s window
    g = PoseGraph(lag_s=2.0, relinearize_threshold=0.05, marginalize_every_s=every_s, relinearize_translation_m=0.5)
    cov_odom = np.diag([1e-6] * 3 + [1e-4] * 3)
    n_left = []
    for i in range(40):
        t = 0.25 * i
        T = T_of(np.eye(3), [t, 0.0, 0.0])
        g.add_node(i, t, T)
        if i == 0:
            g.add_prior(i, T, np.diag([1e-4] * 3 + [1.0] * 3))
        else:
            g.add_between(i - 1, i, T_of(np.eye(3), [0.25, 0.0, 0.0]), cov_odom)
        g.add_gnss(i, T[:3, 3] + [0.0, 0.0, 1.0], np.array([0.0, 0.0, 1.0]), np.eye(3) * 0.01, 1.345)
        g.update(t)
        window = [k for k in range(i + 1) if g.in_window(k)]
        n_left.append(i + 1 - len(window))
        # what the graph says is in the window is what the smoother holds
        assert all(g.marginal_covariance(k) is not None for k in window)
        assert all(g.marginal_covariance(k) is None for k in range(i + 1) if not g.in_window(k))
        span_s = 0.25 * (window[-1] - window[0])
        assert 2.0 - 0.25 <= span_s <= 2.0 + every_s or t < 2.0
    steps = sum(1 for a, b in zip(n_left, n_left[1:]) if b > a)  # updates at which nodes left
    if every_s > 0:
        assert steps == pytest.approx((40 * 0.25 - 2.0) / every_s, abs=1)  # once per chunk
    else:
        assert steps >= 30  # one node at every update
    g.refresh_window()
    assert np.linalg.norm(g.estimates[39][:3, 3] - [9.75, 0.0, 0.0]) < 0.05
