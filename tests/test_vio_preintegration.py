"""IMU preintegration helpers against closed-form constant-twist motion."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gvio.estimator.config import VioConfig
from gvio.estimator.types import ImuNoise, ImuSample
from gvio.estimator.vio.preintegration import (
    ImuBuffer,
    gap_threshold_s,
    make_bias,
    make_preintegration_params,
    preintegrate,
)

G = 9.81
OMEGA_B = np.array([0.1, -0.2, 0.3])  # rad/s, body
VEL_B = np.array([2.0, 0.5, -0.3])  # m/s, body
POSE0 = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, 0.1, -0.2), gtsam.Point3(1.0, 2.0, 3.0))
BIAS = make_bias([0.1, -0.05, 0.2], [0.01, 0.02, -0.01])


def closed_form(t: float) -> tuple[gtsam.Pose3, np.ndarray]:
    """Constant body twist: T(t) = T0 * Exp(xi t); nav velocity R(t) v_b."""
    xi = np.concatenate([OMEGA_B, VEL_B])
    pose = POSE0.compose(gtsam.Pose3.Expmap(xi * t))
    return pose, pose.rotation().matrix() @ VEL_B


def imu_at(t: float, bias: gtsam.imuBias.ConstantBias | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ideal gyro / specific force of the constant-twist motion (navigation z up, g = -G z)."""
    pose, _ = closed_form(t)
    acc_b = np.cross(OMEGA_B, VEL_B)  # d/dt (R v_b) = R (w x v_b)
    f_b = acc_b - pose.rotation().matrix().T @ np.array([0.0, 0.0, -G])
    gyro = OMEGA_B.copy()
    if bias is not None:
        gyro = gyro + bias.gyroscope()
        f_b = f_b + bias.accelerometer()
    return gyro, f_b


def make_samples(rate_hz: float, t_end_s: float = 2.0, bias=None) -> list[ImuSample]:
    out = []
    for k in range(round(t_end_s * rate_hz) + 1):
        t = k / rate_hz
        gyro, acc = imu_at(t, bias)
        out.append(ImuSample(round(t * 1e9), gyro, acc))
    return out


def nav_state(t: float) -> gtsam.NavState:
    pose, vel = closed_form(t)
    return gtsam.NavState(pose, vel)


@pytest.fixture(scope="module")
def params():
    return make_preintegration_params(ImuNoise(), G)


def errors(pred: gtsam.NavState, truth: gtsam.NavState) -> tuple[float, float, float]:
    dp = float(np.linalg.norm(pred.position() - truth.position()))
    dv = float(np.linalg.norm(pred.velocity() - truth.velocity()))
    dr = float(np.linalg.norm(gtsam.Rot3.Logmap(pred.attitude().between(truth.attitude()))))
    return dp, dv, dr


def test_closed_form_matches_gtsam_scenario():
    # Our closed form and gtsam's ConstantTwistScenario describe the same motion.
    sc = gtsam.ConstantTwistScenario(OMEGA_B, VEL_B, POSE0)
    for t in (0.0, 0.7, 1.9):
        pose, vel = closed_form(t)
        assert np.allclose(sc.pose(t).matrix(), pose.matrix(), atol=1e-9)
        assert np.allclose(sc.velocity_n(t), vel, atol=1e-9)


def test_constant_twist_between_non_sample_times(params):
    t0, t1 = 0.1234, 1.8765  # keyframe times between IMU samples
    samples = make_samples(200.0)
    r = preintegrate(samples, int(t0 * 1e9), int(t1 * 1e9), params, None, 0.05)
    assert r.status == "ok" and r.ok and not r.gaps
    assert r.pim.deltaTij() == pytest.approx(t1 - t0, abs=1e-9)
    dp, dv, dr = errors(r.predict(nav_state(t0)), nav_state(t1))
    # First-order scheme (gtsam rotates the step with its start attitude):
    # |dv| ~ T dt/2 |w x (w x v)| = 1.75 * 0.0025 * 0.29 = 1.3e-3 m/s.
    assert dr < 1e-9
    assert dv < 2.5e-3
    assert dp < 2.5e-3


def test_error_converges_first_order(params):
    t0, t1 = 0.05, 1.95
    errs = []
    for rate in (100.0, 200.0, 400.0):
        r = preintegrate(make_samples(rate), int(t0 * 1e9), int(t1 * 1e9), params, None, 0.05)
        errs.append(errors(r.predict(nav_state(t0)), nav_state(t1))[1])
    assert 1.7 < errs[0] / errs[1] < 2.3
    assert 1.7 < errs[1] / errs[2] < 2.3


def test_bias_handling_and_reintegration(params):
    t0, t1 = 0.2, 1.7
    samples = make_samples(200.0, bias=BIAS)
    right = preintegrate(samples, int(t0 * 1e9), int(t1 * 1e9), params, BIAS, 0.05)
    wrong = preintegrate(samples, int(t0 * 1e9), int(t1 * 1e9), params, None, 0.05)
    truth = nav_state(t1)
    assert errors(right.predict(nav_state(t0)), truth)[0] < 2.5e-3
    assert errors(wrong.predict(nav_state(t0)), truth)[0] > 0.1  # 0.2 m/s^2 over 1.5 s
    # Exact re-integration with the new bias equals a fresh integration.
    again = wrong.reintegrated(BIAS)
    assert np.allclose(again.pim.deltaPij(), right.pim.deltaPij(), atol=1e-12)
    assert np.allclose(again.pim.deltaVij(), right.pim.deltaVij(), atol=1e-12)
    assert np.allclose(again.pim.deltaRij().matrix(), right.pim.deltaRij().matrix(), atol=1e-12)
    assert again.bias.equals(BIAS, 1e-15)
    # gtsam's first-order bias correction gets close without re-integration.
    assert errors(wrong.predict(nav_state(t0), BIAS), truth)[0] < 0.02


def test_split_interval_composes(params):
    samples = make_samples(100.0)
    t0, tm, t1 = 0.111, 1.0037, 1.903
    full = preintegrate(samples, int(t0 * 1e9), int(t1 * 1e9), params)
    a = preintegrate(samples, int(t0 * 1e9), int(tm * 1e9), params)
    b = preintegrate(samples, int(tm * 1e9), int(t1 * 1e9), params)
    chained = b.predict(a.predict(nav_state(t0)))
    dp, dv, dr = errors(chained, full.predict(nav_state(t0)))
    assert dp < 1e-4 and dv < 1e-4 and dr < 1e-9
    assert a.pim.deltaTij() + b.pim.deltaTij() == pytest.approx(full.pim.deltaTij(), abs=1e-12)


def test_factor_error_small_at_truth(params):
    t0, t1 = 0.3, 0.8
    r = preintegrate(make_samples(200.0, bias=BIAS), int(t0 * 1e9), int(t1 * 1e9), params, BIAS)
    f = r.factor(0, 1, 2, 3, 4, 5)
    v = gtsam.Values()
    s0, s1 = nav_state(t0), nav_state(t1)
    v.insert(0, s0.pose())
    v.insert(1, s0.velocity())
    v.insert(2, s1.pose())
    v.insert(3, s1.velocity())
    v.insert(4, BIAS)
    v.insert(5, BIAS)
    assert f.error(v) < 1.0  # 0.5 * chi2 of 15 dof; a 1 cm position error alone is >> 1
    v.update(2, gtsam.Pose3(s1.pose().rotation(), s1.pose().translation() + np.array([0.05, 0.0, 0.0])))
    assert f.error(v) > 10.0


def test_gap_reported(params):
    samples = [s for s in make_samples(200.0) if not (0.5e9 < s.t_ns < 0.7e9)]
    thr = gap_threshold_s(VioConfig(), 200.0)
    assert thr == pytest.approx(2.5 / 200.0)
    r = preintegrate(samples, int(0.2e9), int(1.2e9), params, None, thr)
    assert r.status == "imu_gap" and r.ok
    assert len(r.gaps) == 1
    assert r.gaps[0].duration_s == pytest.approx(0.2, abs=1e-9)
    assert r.max_gap_s == pytest.approx(0.2, abs=1e-9)
    # Integrated across the gap: still the whole interval.
    assert r.pim.deltaTij() == pytest.approx(1.0, abs=1e-9)


def test_coverage_problems_reported(params):
    samples = make_samples(100.0, t_end_s=1.0)
    assert preintegrate([], 0, int(1e8), params).status == "no_imu"
    assert not preintegrate([], 0, int(1e8), params).ok
    assert preintegrate(samples, int(5e8), int(5e8), params).status == "empty_interval"
    late = [s for s in samples if s.t_ns >= int(0.3e9)]
    r = preintegrate(late, int(0.1e9), int(0.6e9), params, None, 0.05)
    assert r.status == "imu_starts_late" and not r.ok
    r = preintegrate(samples, int(0.5e9), int(1.5e9), params, None, 0.05)
    assert r.status == "imu_ends_early" and not r.ok
    # Within the gap threshold the ends are bridged and fine.
    r = preintegrate(samples, int(0.5e9), int(1.0e9 + 0.02e9), params, None, 0.05)
    assert r.status == "ok"


def test_bad_samples_dropped_and_order_fixed(params):
    samples = make_samples(100.0, t_end_s=1.0)
    ref = preintegrate(samples, int(0.1e9), int(0.9e9), params)
    noisy = list(reversed(samples))
    noisy.insert(10, ImuSample(int(0.5e9) + 1, np.array([np.nan, 0, 0]), np.zeros(3)))
    noisy.insert(20, ImuSample(int(0.5e9) + 2, np.zeros(2), np.zeros(3)))
    noisy.append(samples[40])  # duplicate stamp
    r = preintegrate(noisy, int(0.1e9), int(0.9e9), params)
    assert r.status == "ok"
    assert np.allclose(r.pim.deltaPij(), ref.pim.deltaPij(), atol=1e-12)


def test_params_from_noise_with_floors():
    noise = ImuNoise(
        gyro_noise_density_radps_rthz=2e-4,
        accel_noise_density_mps2_rthz=3e-3,
        gyro_random_walk_radps2_rthz=1e-7,  # below the default floor 1e-6
        accel_random_walk_mps3_rthz=5e-3,  # above the default floor 1e-5
    )
    p = make_preintegration_params(noise, 9.80665)
    assert np.allclose(p.getGyroscopeCovariance(), np.eye(3) * 4e-8)
    assert np.allclose(p.getAccelerometerCovariance(), np.eye(3) * 9e-6)
    assert np.allclose(p.getBiasOmegaCovariance(), np.eye(3) * 1e-12, rtol=1e-9, atol=0.0)
    assert np.allclose(p.getBiasAccCovariance(), np.eye(3) * 25e-6)
    assert np.allclose(p.n_gravity, [0.0, 0.0, -9.80665])
    no_floor = VioConfig(imu={"gyro_random_walk_floor_radps2_rthz": 0.0})
    assert np.allclose(
        make_preintegration_params(noise, 9.8, no_floor).getBiasOmegaCovariance(),
        np.eye(3) * 1e-14,
        rtol=1e-9,
        atol=0.0,
    )
    with pytest.raises(ValueError):
        make_preintegration_params(noise, -1.0)


def test_imu_buffer(params):
    buf = ImuBuffer()
    samples = make_samples(100.0, t_end_s=1.0)
    for s in samples:
        assert buf.add(s)
    assert not buf.add(samples[5])  # out of order
    assert not buf.add(ImuSample(samples[-1].t_ns, samples[-1].gyro_radps, samples[-1].accel_mps2))
    assert not buf.add(ImuSample(samples[-1].t_ns + 1, np.full(3, np.inf), np.zeros(3)))
    assert buf.rejected == {"out_of_order": 1, "duplicate": 1, "invalid": 1}
    assert buf.covers(0, int(1e9)) and not buf.covers(0, int(1.01e9))
    sel = buf.samples_between(int(0.105e9), int(0.205e9))
    assert sel[0].t_ns == int(0.10e9) and sel[-1].t_ns == int(0.21e9)
    r = buf.preintegrate(int(0.105e9), int(0.205e9), params)
    assert r.ok and r.pim.deltaTij() == pytest.approx(0.1, abs=1e-9)
    buf.prune_before(int(0.5e9))
    assert buf.first_t_ns == int(0.5e9) and buf.last_t_ns == int(1e9)
    assert buf.preintegrate(int(0.5e9), int(0.9e9), params).ok
