"""The re-fusion's shortcuts give the same numbers as the work they skip or batch.

``types.DeferredCovariance`` (a pose's drift-scaled covariance computed when read) and
``recovery._FixWindow`` (the step test's window kept as arrays beside its fixes).
"""

from __future__ import annotations

import pickle

import numpy as np

from gvio.estimator.geometry import roll_pitch_yaw_T
from gvio.estimator.global_fusion.consistency import DriftConsistency, drift_scaled
from gvio.estimator.global_fusion.output import _drift_scaled_cov
from gvio.estimator.global_fusion.recovery import OdomFix, _FixWindow, _levels, _odom_levels, _rigid_within_noise
from gvio.estimator.types import DeferredCovariance, FusionMode, GlobalPose


def _spd(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return A @ A.T + 0.1 * np.eye(n)


def test_deferred_covariance_is_the_eager_one_and_pickles():
    rng = np.random.default_rng(3)
    T_ref = roll_pitch_yaw_T(0.01, -0.02, 0.7, np.zeros(3))
    T_now = roll_pitch_yaw_T(0.02, 0.01, 1.1, np.array([5.0, 2.0, 0.1]))
    C_ref, C_now = _spd(rng, 6), _spd(rng, 6)
    for k in (0.3, 1.0, 2.5):  # the convex mix and the positive part of the growth
        A = np.zeros((6, 6))
        A[:3, :3] = A[3:, 3:] = T_now[:3, :3].T @ T_ref[:3, :3]
        eager = drift_scaled(k, A @ C_ref @ A.T, C_now)
        pose = GlobalPose(
            1, T_now, FusionMode.FUSED, 0, DeferredCovariance(_drift_scaled_cov, k, T_now, T_ref, C_ref, C_now)
        )
        copy = pickle.loads(pickle.dumps(pose))  # before it is read: the function and its arguments travel
        assert np.array_equal(pose.cov_tangent, eager)
        assert pose.cov_tangent is pose.cov_tangent  # computed once
        assert np.array_equal(copy.cov_tangent, eager)
    plain = GlobalPose(1, T_now, FusionMode.FUSED, 0, C_now)
    assert plain.cov_tangent is C_now


def test_drift_consistency_honest_uses_its_k():
    rng = np.random.default_rng(4)
    d = DriftConsistency()
    P_ref, P_now = _spd(rng, 3), _spd(rng, 3)
    assert np.array_equal(d.honest(P_ref, P_now), drift_scaled(d.k, P_ref, P_now))


def test_fix_window_arrays_follow_the_fixes_through_wraps_and_growth():
    rng = np.random.default_rng(5)
    R = roll_pitch_yaw_T(0.0, 0.0, 0.4, np.zeros(3))[:3, :3]
    w = _FixWindow(capacity=8)
    kept: list[OdomFix] = []
    for i in range(200):
        f = OdomFix(i * 100, 0, rng.normal(size=3), rng.normal(size=3), rng.normal(size=3), _spd(rng, 3), _spd(rng, 3))
        w.append(f)
        kept.append(f)
        while len(kept) > (3 + i % 13):  # the window shrinks and grows (and outgrows 8 rows)
            w.popleft()
            kept.pop(0)
        if i == 120:
            w.clear()
            kept.clear()
            continue
        t, p, a, C = w.arrays()
        assert len(w) == len(kept)
        assert list(w.fixes) == kept
        assert list(t) == [f.t_ns for f in kept]
        assert np.array_equal(p, np.array([f.p_enu_m for f in kept]))
        assert np.array_equal(a, np.array([f.a_odom_m for f in kept]))
        assert np.array_equal(C, np.array([f.cov_enu_m2 for f in kept]))
        assert np.array_equal(_levels(p, a, R), _odom_levels(kept, R))


def test_rigid_within_noise_on_stacked_covariances_is_the_per_fix_one():
    rng = np.random.default_rng(8)
    seen = set()
    for n in (5, 12, 50):
        covs = [_spd(rng, 3) for _ in range(n)]
        sigma = float(np.sqrt(np.mean([np.trace(c) for c in covs])))
        for scale in (0.5 * sigma, 4.0 * sigma):  # within twice the fixes' sigma, and beyond it
            v = rng.normal(size=(n, 3)) * scale / np.sqrt(3.0)
            spread = float(np.sqrt(np.mean(np.sum((v - v.mean(axis=0)) ** 2, axis=1))))
            rigid = _rigid_within_noise(v, np.array(covs))
            assert rigid == (not spread > 2.0 * sigma)
            seen.add(rigid)
    assert seen == {True, False}
