"""The GNSS time-offset / lever-arm factor: numerical Jacobians and recovery on a loop."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gvio.estimator.global_fusion.calib import (
    antenna_position_enu,
    gnss_calib_factor,
    native_gnss_calib_factors,
    scaled_between_factor,
)

X = gtsam.symbol_shorthand.X
D = gtsam.symbol_shorthand.D
L = gtsam.symbol_shorthand.L
E = gtsam.symbol_shorthand.E


def _values(rng):
    v = gtsam.Values()
    pose = gtsam.Pose3(gtsam.Rot3.RzRyRx(*rng.normal(size=3)), gtsam.Point3(*rng.normal(size=3) * 5))
    v.insert(X(0), pose)
    v.insert(D(0), np.array([rng.normal() * 0.2]))
    v.insert(L(0), rng.normal(size=3))
    return v


def _numerical_jacobians(factor, values, eps=1e-6):
    keys = list(factor.keys())
    base = factor.unwhitenedError(values)
    Hs = []
    for k in keys:
        if gtsam.Symbol(k).chr() == ord("x"):
            dim = 6
        else:
            dim = values.atVector(k).size
        J = np.zeros((base.size, dim))
        for i in range(dim):
            d = np.zeros(dim)
            d[i] = eps
            vp = gtsam.Values(values)
            vm = gtsam.Values(values)
            if dim == 6 and gtsam.Symbol(k).chr() == ord("x"):
                vp.update(k, values.atPose3(k).retract(d))
                vm.update(k, values.atPose3(k).retract(-d))
            else:
                vp.update(k, values.atVector(k) + d)
                vm.update(k, values.atVector(k) - d)
            J[:, i] = (factor.unwhitenedError(vp) - factor.unwhitenedError(vm)) / (2 * eps)
        Hs.append(J)
    return Hs


@pytest.mark.parametrize("estimate_offset, estimate_lever", [(True, True), (True, False), (False, True)])
def test_jacobians_match_numerical(estimate_offset, estimate_lever):
    rng = np.random.default_rng(3)
    for _ in range(5):
        values = _values(rng)
        f = gnss_calib_factor(
            X(0),
            rng.normal(size=3),
            gtsam.noiseModel.Isotropic.Sigma(3, 1.0),
            rng.normal(size=3) * 10,
            rng.normal(size=3),
            offset_key=D(0) if estimate_offset else None,
            lever_key=L(0) if estimate_lever else None,
            fixed_offset_s=0.1,
            fixed_lever_m=np.array([0.3, 0.1, 1.0]),
        )
        lin = f.linearize(values)
        A, _b = lin.jacobian()
        whitened_numeric = np.hstack(_numerical_jacobians(f, values))  # unit sigma: whitened == unwhitened
        np.testing.assert_allclose(A, whitened_numeric, atol=1e-6)


def test_prediction_matches_exact_motion_for_small_offsets():
    """First-order model vs the exact antenna position on a constant-twist arc."""
    w = np.array([0.0, 0.0, 0.3])
    v = np.array([12.0, 0.0, 0.0])
    lever = np.array([0.5, 0.2, 1.2])
    T0 = gtsam.Pose3()
    for t_d in (0.02, 0.1, 0.15):
        xi = np.concatenate([w, v]) * (-t_d)
        T_past = T0.compose(gtsam.Pose3.Expmap(xi))
        exact = T_past.transformFrom(lever)
        approx = antenna_position_enu(T0, t_d, lever, v, w)
        assert np.linalg.norm(exact - approx) < 0.5 * (np.linalg.norm(v) * 0.3) * t_d**2 + 1e-9


def _loop_problem(t_d_true, lever_true, lever_prior, rng, straight=False, n=600, native=False):
    """Poses known well (as odometry would make them), fixes late by t_d, noisy at 0.3 m."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    dt = 0.1
    tight = gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)
    gnss_noise = gtsam.noiseModel.Isotropic.Sigma(3, 0.3)
    T = gtsam.Pose3()
    for k in range(n):
        # constant speed on a straight line; otherwise speed and yaw rate vary (as a car's do):
        # at constant speed, t_d * v and the along-track lever arm are inseparable even in turns
        speed = 10.0 if straight else 10.0 + 4.0 * np.sin(0.05 * k)
        w = np.array([0.0, 0.0, 0.0 if straight else 0.15 * np.sin(0.021 * k)])
        v_b = np.array([speed, 0.0, 0.0])
        values.insert(X(k), T)
        graph.add(gtsam.PriorFactorPose3(X(k), T, tight))
        T_true_time = T.compose(gtsam.Pose3.Expmap(np.concatenate([w, v_b]) * (-t_d_true)))
        z = T_true_time.transformFrom(lever_true) + rng.normal(size=3) * 0.3
        if native:  # what the estimator adds: C++ factors, a per-fix effective lever arm E(k)
            fs, e0 = native_gnss_calib_factors(
                X(k), E(k), z, gnss_noise, v_b, w, lever_prior, offset_key=D(0), lever_key=L(0)
            )
            values.insertPoint3(E(k), e0)
            for f in fs:
                graph.add(f)
        else:
            graph.add(gnss_calib_factor(X(k), z, gnss_noise, v_b, w, offset_key=D(0), lever_key=L(0)))
        T = T.compose(gtsam.Pose3.Expmap(np.concatenate([w, v_b]) * dt))
    values.insert(D(0), np.array([0.0]))
    values.insert(L(0), np.asarray(lever_prior, dtype=float))
    graph.add(gtsam.PriorFactorVector(D(0), np.array([0.0]), gtsam.noiseModel.Isotropic.Sigma(1, 0.5)))
    graph.add(
        gtsam.PriorFactorVector(L(0), np.asarray(lever_prior, dtype=float), gtsam.noiseModel.Isotropic.Sigma(3, 1.0))
    )
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    marg = gtsam.Marginals(graph, result)
    return result, marg


def test_offset_and_lever_recovered_on_a_loop():
    rng = np.random.default_rng(11)
    lever_true = np.array([0.4, -0.2, 1.3])
    result, marg = _loop_problem(0.15, lever_true, lever_true + [0.5, 0.3, -0.2], rng)
    assert abs(result.atVector(D(0))[0] - 0.15) < 0.01
    assert np.linalg.norm(result.atVector(L(0)) - lever_true) < 0.15
    assert np.sqrt(marg.marginalCovariance(D(0))[0, 0]) < 0.01


def test_straight_line_offset_and_along_track_lever_not_separable():
    """At constant speed on a straight road, t_d*v and the along-track lever arm trade off:
    the marginal std of each stays large (near its prior), and they are strongly correlated."""
    rng = np.random.default_rng(12)
    lever_true = np.array([0.4, -0.2, 1.3])
    result, marg = _loop_problem(0.15, lever_true, lever_true + [0.5, 0.0, 0.0], rng, straight=True)
    cov = marg.jointMarginalCovariance(gtsam.KeyVector([D(0), L(0)])).fullMatrix()
    std_d = np.sqrt(cov[0, 0])
    std_lx = np.sqrt(cov[1, 1])
    corr = cov[0, 1] / (std_d * std_lx)
    assert std_d > 0.05  # cannot be trusted to 10 ms
    assert abs(corr) > 0.95


def test_native_factors_match_the_custom_factor():
    """The C++ split (GPSFactorArmCalib + linear equality) solves the loop like the reference
    CustomFactor: same offset and lever arm (the dropped second-order term is sub-centimetre
    here although L_0 is 0.6 m off), same marginal std."""
    lever_true = np.array([0.4, -0.2, 1.3])
    prior = lever_true + [0.5, 0.3, -0.2]
    r_ref, m_ref = _loop_problem(0.15, lever_true, prior, np.random.default_rng(11))
    r_nat, m_nat = _loop_problem(0.15, lever_true, prior, np.random.default_rng(11), native=True)
    assert abs(r_nat.atVector(D(0))[0] - r_ref.atVector(D(0))[0]) < 2e-3
    assert np.linalg.norm(r_nat.atVector(L(0)) - r_ref.atVector(L(0))) < 0.02
    assert abs(r_nat.atVector(D(0))[0] - 0.15) < 0.01
    assert np.linalg.norm(r_nat.atVector(L(0)) - lever_true) < 0.15
    s_ref, s_nat = np.sqrt(m_ref.marginalCovariance(D(0))[0, 0]), np.sqrt(m_nat.marginalCovariance(D(0))[0, 0])
    assert abs(s_nat - s_ref) < 0.05 * s_ref


def test_native_equality_is_exact_at_its_linearisation_point():
    """At (t_0, L_0) the effective lever arm e0 makes the GPS factor's error the model's error."""
    rng = np.random.default_rng(5)
    for _ in range(5):
        T = gtsam.Pose3(gtsam.Rot3.RzRyRx(*rng.normal(size=3)), gtsam.Point3(*rng.normal(size=3) * 5))
        T_r = gtsam.Pose3(gtsam.Rot3.RzRyRx(*(rng.normal(size=3) * 0.05)), gtsam.Point3(*rng.normal(size=3))).matrix()
        z, v, w, L0 = rng.normal(size=3), rng.normal(size=3) * 10, rng.normal(size=3) * 0.3, rng.normal(size=3)
        noise = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
        fs, e0 = native_gnss_calib_factors(
            X(0), E(0), z, noise, v, w, L0, offset_key=D(0), lever_key=L(0), offset_origin_s=0.1, T_node_body=T_r
        )
        ref = gnss_calib_factor(
            X(0), z, noise, v, w, offset_key=D(0), lever_key=L(0), offset_origin_s=0.1, T_node_body=T_r
        )
        vals = gtsam.Values()
        vals.insert(X(0), T)
        vals.insert(D(0), np.array([0.1]))
        vals.insert(L(0), L0)
        vals.insertPoint3(E(0), e0)
        np.testing.assert_allclose(fs[0].unwhitenedError(vals), ref.unwhitenedError(vals), atol=1e-9)
        assert fs[1].error(vals) < 1e-18


def _random_pose(rng, t_scale=5.0):
    return gtsam.Pose3(gtsam.Rot3.RzRyRx(*rng.normal(size=3)), gtsam.Point3(*rng.normal(size=3) * t_scale))


def test_scaled_between_jacobians_match_numerical():
    rng = np.random.default_rng(8)
    S = gtsam.symbol_shorthand.S
    for _ in range(6):
        vals = gtsam.Values()
        Xi = _random_pose(rng)
        Z = _random_pose(rng, 3.0)
        # X_j near X_i Z(ds) (as in a solved graph) but not on it
        Xj = Xi.compose(Z).retract(rng.normal(size=6) * 0.3)
        vals.insert(X(0), Xi)
        vals.insert(X(1), Xj)
        vals.insert(S(0), np.array([rng.normal() * 0.05]))
        f = scaled_between_factor(X(0), X(1), S(0), Z.matrix(), gtsam.noiseModel.Unit.Create(6))
        A, _b = f.linearize(vals).jacobian()
        np.testing.assert_allclose(A, np.hstack(_numerical_jacobians(f, vals)), atol=1e-5)


def test_scaled_between_is_the_between_factor_at_zero_scale_error():
    """ds = 0: the residual of gtsam's BetweenFactorPose3; ds: the between factor of the relative
    pose with its translation scaled by 1 + ds."""
    rng = np.random.default_rng(9)
    S = gtsam.symbol_shorthand.S
    unit = gtsam.noiseModel.Unit.Create(6)
    for ds in (0.0, 0.03, -0.2):
        Xi, Z, Xj = _random_pose(rng), _random_pose(rng, 3.0), _random_pose(rng)
        vals = gtsam.Values()
        vals.insert(X(0), Xi)
        vals.insert(X(1), Xj)
        vals.insert(S(0), np.array([ds]))
        f = scaled_between_factor(X(0), X(1), S(0), Z.matrix(), unit)
        Zs = gtsam.Pose3(Z.rotation(), (1.0 + ds) * Z.translation())
        ref = gtsam.BetweenFactorPose3(X(0), X(1), Zs, unit)
        np.testing.assert_allclose(f.unwhitenedError(vals), ref.unwhitenedError(vals), atol=1e-9)


def test_scale_error_recovered_from_positions():
    """A chain of odometry 2 % short, with noisy absolute positions: ds = +2 % is found."""
    rng = np.random.default_rng(10)
    S = gtsam.symbol_shorthand.S
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    T = gtsam.Pose3()
    step = gtsam.Pose3(gtsam.Rot3.Yaw(0.05), gtsam.Point3(2.0, 0.0, 0.0))  # a 2 m step on a curve
    odo = gtsam.noiseModel.Diagonal.Sigmas(np.r_[[1e-3] * 3, [0.01] * 3])
    v.insert(S(0), np.zeros(1))
    g.add(gtsam.PriorFactorVector(S(0), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, 0.05)))
    for k in range(60):
        v.insert(X(k), T)
        g.add(
            gtsam.GPSFactor(X(k), T.translation() + rng.normal(size=3) * 0.5, gtsam.noiseModel.Isotropic.Sigma(3, 0.5))
        )
        if k:
            meas = gtsam.Pose3(step.rotation(), step.translation() / 1.02)  # odometry 2 % short
            g.add(scaled_between_factor(X(k - 1), X(k), S(0), meas.matrix(), odo))
        T = T.compose(step)
    g.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(np.r_[[1e-3] * 3, [1.0] * 3])))
    r = gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
    ds = r.atVector(S(0))[0]
    assert abs((1.0 + ds) - 1.02) < 0.004
