"""GNSS-only poses from the first valid fix: before the odometry is aligned, with a covariance
that says what is known (unknown heading: a large yaw sigma), a hand-over to FUSED within that
covariance, the mode timeline's reasons; and the bad inputs around it (odometry covariance
NaN, negative or not positive definite, zero receiver sigma, fixes before / after the odometry,
no odometry at all) give a counted skip or a working run."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from test_global_synth import make_drive, replace_fix, truth_in_estimator_enu

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.global_fusion.estimator import GNSS_ONLY_START
from gvio.estimator.run import refusion
from gvio.estimator.types import FusionMode

S = 10**9
CHI2_3_99 = 11.345


def position_cov_enu(pose) -> np.ndarray:
    R = pose.T_enu_body[:3, :3]
    return R @ np.asarray(pose.cov_tangent)[3:, 3:] @ R.T


def nees(poses, truth_enu) -> np.ndarray:
    """3-DOF NEES of each pose whose stamp has a truth pose (truth stamps: the odometry grid)."""
    keys = np.array(sorted(truth_enu))
    out = []
    for p in poses:
        k = keys[np.argmin(np.abs(keys - p.t_ns))]
        if abs(int(k) - p.t_ns) > 0.01 * S:
            continue
        e = p.T_enu_body[:3, 3] - truth_enu[int(k)]
        out.append(float(e @ np.linalg.solve(position_cov_enu(p), e)))
    return np.array(out)


@pytest.fixture(scope="module")
def late_odometry():
    """Fixes from t = 0, odometry only from t = 15 s (a VIO that initialises late)."""
    d = make_drive(duration_s=70.0, seed=3)
    odo = [o for o in d.odometry if o.t_ns >= 15 * S]
    res = refusion(GlobalFusionConfig(), odo, d.fixes, d.calibration)
    return d, res


def test_poses_from_the_first_fix(late_odometry):
    d, res = late_odometry
    t_fix0 = d.fixes[0].t_ns
    first = res.poses[0]
    assert first.t_ns == t_fix0 and first.mode == FusionMode.GNSS_ONLY and first.orientation_degraded
    # a pose at least every fix period from the first fix on
    t = np.array([p.t_ns for p in res.poses])
    assert np.max(np.diff(t)) <= 0.25 * S
    assert res.time_to_first_pose_ns == 0
    # the fixes before the odometry are used for the GNSS-only poses, not refused
    early = [x for x in res.fix_decisions if x.t_ns < 15 * S]
    assert early and all(x.accepted for x in early)
    assert all(x.reason == GNSS_ONLY_START for x in early if x.t_ns < 14.5 * S)
    assert not any("initialising" in k for k in res.skipped)


def test_unknown_heading_is_a_large_yaw_sigma(late_odometry):
    d, res = late_odometry
    first = res.poses[0]
    assert math.sqrt(first.cov_tangent[2, 2]) > 1.5  # no course yet: heading unknown
    # once moving, the course gives the heading and its sigma
    moving = [p for p in res.poses if 5 * S < p.t_ns < 11 * S]  # straight, 8 m/s
    assert moving
    for p in moving:
        sy = math.sqrt(p.cov_tangent[2, 2])
        assert 0.05 < sy < 0.5
        yaw = math.atan2(p.T_enu_body[1, 0], p.T_enu_body[0, 0])
        yaw_true = math.atan2(d.truth_at(p.t_ns)[1, 0], d.truth_at(p.t_ns)[0, 0])
        err = (yaw - yaw_true + math.pi) % (2 * math.pi) - math.pi
        assert abs(err) < 3 * sy + 0.02


def test_gnss_only_start_covariance_is_consistent(late_odometry):
    d, res = late_odometry
    truth = truth_in_estimator_enu(d, res.enu_origin_lla)
    start = [p for p in res.poses if p.mode == FusionMode.GNSS_ONLY]
    assert len(start) > 50
    e = nees(start, truth)
    assert len(e) > 50
    assert 1.5 < float(np.mean(e)) < 4.5
    assert float(np.mean(e <= 7.815)) >= 0.9


def test_mode_timeline_says_why_and_hand_over_is_within_the_covariance(late_odometry):
    d, res = late_odometry
    modes = [(c.mode, c.reason) for c in res.mode_changes]
    assert modes[0][0] == FusionMode.GNSS_ONLY and "until the odometry is aligned" in modes[0][1]
    assert modes[1][0] == FusionMode.FUSED and "align" in modes[1][1]
    i = next(k for k, p in enumerate(res.poses) if p.mode == FusionMode.FUSED)
    before, after = res.poses[i - 1], res.poses[i]
    assert before.mode == FusionMode.GNSS_ONLY
    truth = truth_in_estimator_enu(d, res.enu_origin_lla)
    # the jump beyond what the drive itself moved, against the GNSS-only pose's covariance alone
    jump = after.T_enu_body[:3, 3] - before.T_enu_body[:3, 3] - (truth[after.t_ns] - truth[before.t_ns])
    assert float(jump @ np.linalg.solve(position_cov_enu(before), jump)) < CHI2_3_99


def test_fixes_after_the_odometry_start():
    """Odometry from t = 0, fixes only from t = 10 s: no pose before the first fix, then at once."""
    d = make_drive(duration_s=50.0, seed=4)
    fixes = [f for f in d.fixes if f.t_ns >= 10 * S]
    res = refusion(GlobalFusionConfig(), d.odometry, fixes, d.calibration)
    assert res.poses and res.poses[0].t_ns >= fixes[0].t_ns
    assert res.poses[0].t_ns - fixes[0].t_ns <= 0.06 * S
    assert any(p.mode == FusionMode.FUSED for p in res.poses)
    assert all(np.all(np.isfinite(p.T_enu_body)) for p in res.poses)


def test_gnss_only_start_can_be_switched_off():
    d = make_drive(duration_s=40.0, seed=3)
    odo = [o for o in d.odometry if o.t_ns >= 10 * S]
    res = refusion(GlobalFusionConfig(gnss_only_start=False), odo, d.fixes, d.calibration)
    assert res.poses[0].mode == FusionMode.FUSED
    assert any("initialising" in k for k in res.skipped)


@pytest.mark.parametrize(
    "bad",
    [
        np.full((6, 6), np.nan),
        -np.eye(6) * 0.01,
        np.array([[1.0 if i == j else 2.0 for j in range(6)] for i in range(6)]) * 0.01,  # not PD
    ],
    ids=["nan", "negative", "not-pd"],
)
def test_bad_odometry_covariance_in_part_of_the_log(bad, request):
    d = make_drive(duration_s=60.0, seed=5)
    good = np.eye(6) * 1e-4
    odo = [
        dataclasses.replace(o, cov_pose=bad if 20 * S <= o.t_ns < 30 * S else good * (1 + o.t_ns / S))
        for o in d.odometry
    ]
    res = refusion(GlobalFusionConfig(), odo, d.fixes, d.calibration)
    assert res.poses and all(np.all(np.isfinite(p.T_enu_body)) for p in res.poses)
    truth = truth_in_estimator_enu(d, res.enu_origin_lla)
    late = [p for p in res.poses if p.t_ns > 40 * S]
    err = [np.linalg.norm(p.T_enu_body[:2, 3] - truth[p.t_ns][:2]) for p in late if p.t_ns in truth]
    assert err and float(np.sqrt(np.mean(np.square(err)))) < 1.5
    assert res.solver_failures == 0
    why = {"nan": "NaN or infinite", "negative": "with a negative variance", "not-pd": "not positive semi-definite"}
    name = f"odometry: covariance {why[request.node.callspec.id]}: configured sigmas for its step"
    n_bad = sum(1 for o in odo if 20 * S <= o.t_ns < 30 * S)
    assert res.skipped[name] == n_bad  # each sample counted by name


def test_receiver_reporting_zero_sigma_is_a_counted_skip():
    d = make_drive(duration_s=40.0, seed=6)
    fixes = [replace_fix(f, cov_enu_m2=np.zeros((3, 3))) if 10 * S <= f.t_ns < 20 * S else f for f in d.fixes]
    res = refusion(GlobalFusionConfig(), d.odometry, fixes, d.calibration)
    n = sum(1 for f in d.fixes if 10 * S <= f.t_ns < 20 * S)
    assert res.skipped["gnss: zero or negative covariance: default covariance used"] == n
    assert all(np.all(np.isfinite(p.T_enu_body)) for p in res.poses)
    assert all(p.cov_tangent is None or np.all(np.isfinite(p.cov_tangent)) for p in res.poses)


def test_gnss_only_for_the_whole_drive_has_an_honest_covariance():
    d = make_drive(duration_s=60.0, seed=7)
    res = refusion(GlobalFusionConfig(fusion="gnss-only"), [], d.fixes, d.calibration)
    assert len(res.poses) == len(d.fixes)
    assert all(p.mode == FusionMode.GNSS_ONLY for p in res.poses)
    truth = truth_in_estimator_enu(d, res.enu_origin_lla)
    e = nees(res.poses, truth)
    assert len(e) > 200
    assert 1.5 < float(np.mean(e)) < 4.5
    assert float(np.mean(e <= 7.815)) >= 0.9


def test_static_initialisation_heading_is_used_before_a_course():
    """A static initialisation's heading (set_initial_heading) gives the first GNSS-only poses their
    heading and a yaw sigma grown from its own, instead of an unknown heading."""
    from gvio.estimator.global_fusion.estimator import GlobalEstimator

    d = make_drive(duration_s=20.0, seed=3)
    t0 = d.fixes[0].t_ns
    yaw_true = math.atan2(d.truth_at(t0)[1, 0], d.truth_at(t0)[0, 0])
    ge = GlobalEstimator(GlobalFusionConfig(), d.calibration)
    ge.set_initial_heading(t0, yaw_true + 0.02, 0.03)
    ge.set_initial_heading(t0, float("nan"), 0.03)  # ignored
    poses = []
    for f in d.fixes[:5]:
        ge.feed_gnss(f)
        p = ge.coast(f.t_ns)
        if p is not None:
            poses.append(p)
    assert poses and poses[0].t_ns == t0
    for p in poses:
        sy = math.sqrt(p.cov_tangent[2, 2])
        dt = (p.t_ns - t0) / S
        assert sy == pytest.approx(0.03 + GlobalFusionConfig().gnss_only_yaw_growth_radps * dt)
        yaw = math.atan2(p.T_enu_body[1, 0], p.T_enu_body[0, 0])
        assert abs((yaw - yaw_true - 0.02 + math.pi) % (2 * math.pi) - math.pi) < 1e-6


def test_pipeline_passes_the_static_initialisation_heading_once():
    from types import SimpleNamespace

    from gvio.estimator.config import EstimatorConfig
    from gvio.estimator.geometry import rot_z
    from gvio.estimator.pipeline import Pipeline

    d = make_drive(duration_s=5.0, seed=3)
    pipe = Pipeline(EstimatorConfig(), d.calibration, odom_source="log")
    res = SimpleNamespace(R_enu_world=rot_z(0.5), R_body_world=rot_z(-0.2).T, t_end_ns=7 * S, yaw_sigma_rad=0.04)
    pipe.vio = SimpleNamespace(static=SimpleNamespace(last_completed=res))
    pipe._pass_static_heading()
    t, yaw, sigma = pipe.global_estimator._out.initial_heading
    assert t == 7 * S and yaw == pytest.approx(0.3) and sigma == 0.04
    pipe.global_estimator._out.initial_heading = None
    pipe._pass_static_heading()  # the same standstill: passed once
    assert pipe.global_estimator._out.initial_heading is None
    res_none = SimpleNamespace(R_enu_world=None, R_body_world=np.eye(3), t_end_ns=9 * S, yaw_sigma_rad=np.inf)
    pipe.vio = SimpleNamespace(static=SimpleNamespace(last_completed=res_none))
    pipe._pass_static_heading()  # yaw not observable: nothing passed
    assert pipe.global_estimator._out.initial_heading is None


def _straight(seed: int, static_s: float = 10.0, duration_s: float = 40.0):
    """A standstill, then a straight drive at 8 m/s; fixes 5 Hz with 1.5 m horizontal and 2.25 m
    vertical sigma."""
    return make_drive(duration_s=duration_s, seed=seed, gnss_sigma_m=1.5, static_s=static_s, yaw_rate=lambda t: 0.0)


def test_gnss_only_height_and_position_average_the_fixes():
    """The track filter's height error over a standstill and a straight drive is well under the
    fixes' own vertical noise (2.25 m), its horizontal error under theirs, and its covariance
    consistent (NEES)."""
    for seed in (11, 12):
        d = _straight(seed)
        res = refusion(GlobalFusionConfig(fusion="gnss-only"), [], d.fixes, d.calibration)
        truth = truth_in_estimator_enu(d, res.enu_origin_lla)
        keys = np.array(sorted(truth))
        late = [p for p in res.poses if p.t_ns > 3 * S]
        e = []
        for p in late:
            k = int(keys[np.argmin(np.abs(keys - p.t_ns))])
            e.append(p.T_enu_body[:3, 3] - truth[k])
        e = np.array(e)
        assert len(e) > 150
        assert float(np.sqrt(np.mean(e[:, 2] ** 2))) < 0.5 * 2.25
        assert float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1)))) < 1.5
        n = nees(late, truth)
        assert 1.5 < float(np.mean(n)) < 4.5
        assert float(np.mean(n <= 7.815)) >= 0.9


def test_heading_from_the_filtered_course_and_hand_over_on_a_straight_start():
    """A standstill then a straight drive, odometry from t = 15 s: no course while standing (an
    unknown heading), the course's heading once moving, then a hand-over within the covariance."""
    d = _straight(13, static_s=6.0, duration_s=45.0)
    odo = [o for o in d.odometry if o.t_ns >= 15 * S]
    res = refusion(GlobalFusionConfig(), odo, d.fixes, d.calibration)
    standing = [p for p in res.poses if p.t_ns < 5 * S]
    assert standing and all(math.sqrt(p.cov_tangent[2, 2]) > 1.5 for p in standing)
    moving = [p for p in res.poses if 9 * S < p.t_ns < 14 * S]
    assert moving
    for p in moving:
        sy = math.sqrt(p.cov_tangent[2, 2])
        yaw = math.atan2(p.T_enu_body[1, 0], p.T_enu_body[0, 0])
        err = (yaw - 0.3 + math.pi) % (2 * math.pi) - math.pi  # heading0 of the drive
        assert sy < 0.3 and abs(err) < 3 * sy
    i = next(k for k, p in enumerate(res.poses) if p.mode == FusionMode.FUSED)
    before, after = res.poses[i - 1], res.poses[i]
    truth = truth_in_estimator_enu(d, res.enu_origin_lla)
    jump = after.T_enu_body[:3, 3] - before.T_enu_body[:3, 3] - (truth[after.t_ns] - truth[before.t_ns])
    assert float(jump @ np.linalg.solve(position_cov_enu(before), jump)) < CHI2_3_99


def test_coasting_follows_the_filter_then_holds():
    """Without fixes the GNSS-only pose is the filter's prediction (moving on with its velocity)
    for gnss_only_extrapolate_s, then held with a growing covariance."""
    from gvio.estimator.global_fusion.estimator import GlobalEstimator

    d = _straight(14, static_s=0.0, duration_s=30.0)
    cfg = GlobalFusionConfig(fusion="gnss-only")
    ge = GlobalEstimator(cfg, d.calibration)
    fixes = [f for f in d.fixes if f.t_ns < 20 * S]
    for f in fixes:
        ge.feed_gnss(f)
        p_last = ge.coast(f.t_ns)
    t_last = fixes[-1].t_ns
    truth = truth_in_estimator_enu(d, ge.enu_origin_lla)
    keys = np.array(sorted(truth))
    p2 = ge.coast(t_last + 2 * S)
    k = int(keys[np.argmin(np.abs(keys - p2.t_ns))])
    e = p2.T_enu_body[:3, 3] - truth[k]
    assert float(e @ np.linalg.solve(position_cov_enu(p2), e)) < CHI2_3_99  # truly ~16 m on, within its sigma
    assert 10.0 < np.linalg.norm(p2.T_enu_body[:2, 3] - p_last.T_enu_body[:2, 3]) < 24.0  # moved on
    p5 = ge.coast(t_last + int(cfg.gnss_only_extrapolate_s * S))
    p9 = ge.coast(t_last + 9 * S)
    assert np.allclose(p9.T_enu_body[:3, 3], p5.T_enu_body[:3, 3])  # held
    s5, s9 = (np.trace(position_cov_enu(p)) for p in (p5, p9))
    assert s9 > s5 + 3 * (8.0 * 4.0) ** 2  # grows with the speed (8 m/s) over the 4 s held


def test_track_filter_restarts_at_a_jump_and_after_a_gap():
    from gvio.estimator.global_fusion.gnss_track import GnssTrackFilter
    from gvio.estimator.global_fusion.records import TrackedFix

    rng = np.random.default_rng(5)
    cov = np.diag([1.5**2, 1.5**2, 3.0**2])
    f = GnssTrackFilter(GlobalFusionConfig())
    fixes = []
    for i in range(50):
        t = i * S // 5
        fixes.append(TrackedFix(t, np.array([8.0 * t / S, 0.0, 0.0]) + rng.normal(0, 1, 3) * [1.5, 1.5, 3.0], 2.1, cov))
    f.sync(fixes)
    f.sync(fixes)  # the same fixes again: taken in once
    assert f.starts == 1 and f.t_ns == fixes[-1].t_ns
    assert abs(f.x[3] - 8.0) < 1.0 and f.P[0, 0] < 1.5**2
    t = fixes[-1].t_ns + S // 5
    jump = TrackedFix(t, np.array([8.0 * t / S + 40.0, 0.0, 0.0]), 2.1, cov)
    f.update(jump)
    assert f.starts == 2 and f.jump_restarts == 1
    assert np.allclose(f.x[:3], jump.p_enu_m) and np.allclose(f.x[3:], 0.0)
    later = TrackedFix(t + 6 * S, jump.p_enu_m + [48.0, 0.0, 0.0], 2.1, cov)  # after a gap > 5 s
    f.update(later)
    assert f.starts == 3 and f.jump_restarts == 1 and np.allclose(f.P[:3, :3], cov)


def test_correlated_fix_errors_average_less():
    from gvio.estimator.global_fusion.gnss_track import GnssTrackFilter
    from gvio.estimator.global_fusion.records import TrackedFix

    cov = np.diag([1.5**2, 1.5**2, 3.0**2])
    fixes = [TrackedFix(i * S // 5, np.zeros(3), 2.1, cov) for i in range(100)]
    white, corr = (
        GnssTrackFilter(GlobalFusionConfig()),
        GnssTrackFilter(GlobalFusionConfig(gnss_only_fix_correlation_s=2.0)),
    )
    white.sync(fixes)
    corr.sync(fixes)
    assert corr.P[2, 2] > 2.0 * white.P[2, 2]
