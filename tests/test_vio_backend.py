"""VIO back-end on synthetic data: SfM, visual-inertial alignment, sliding window, failures.

The data come from ``tests/vio_synthetic.py`` (closed-form vehicle drive, exact IMU plus
noise and biases, 3-D points projected through a forward camera with pixel noise).
"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
from vio_synthetic import Drive, simulate

from gvio.estimator.config import VioConfig
from gvio.estimator.types import CameraFrame, ImuSample
from gvio.estimator.vio.alignment import align_visual_inertial, refine_gyro_bias
from gvio.estimator.vio.preintegration import ImuBuffer, make_preintegration_params
from gvio.estimator.vio.sfm import SfmFrame, reconstruct
from gvio.estimator.vio.vio import VioEstimator, tangent_to_ros_covariance


def _rot_err_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(Ra.T @ Rb)))))


def _camera_truth(calib, truth, frames):
    """True camera rotations / centres in the first frame's camera frame c0."""
    R_bc = calib.T_body_camera[:3, :3]
    p_bc = calib.T_body_camera[:3, 3]
    T0 = truth[frames[0].t_ns][0]
    Rc0 = T0[:3, :3] @ R_bc
    pc0 = T0[:3, :3] @ p_bc + T0[:3, 3]
    R, p = [], []
    for f in frames:
        T = truth[f.t_ns][0]
        R.append(Rc0.T @ T[:3, :3] @ R_bc)
        p.append(Rc0.T @ (T[:3, :3] @ p_bc + T[:3, 3] - pc0))
    return R, p


def _window_truth(window_data):
    """(calib, keyframes, truth, true camera rotations / centres in c0, preintegrations)."""
    calib, imu, kfs, truth = window_data
    R_t, p_t = _camera_truth(calib, truth, kfs)
    buf = ImuBuffer()
    buf.extend(imu)
    params = make_preintegration_params(calib.imu_noise, calib.gravity_mps2)
    pre = [buf.preintegrate(a.t_ns, b.t_ns, params) for a, b in zip(kfs[:-1], kfs[1:])]
    return calib, kfs, truth, R_t, p_t, pre


def _run(vio: VioEstimator, imu, frames, edit=None):
    outs = []
    i = 0
    for f in frames:
        while i < len(imu) and imu[i].t_ns <= f.t_ns:
            vio.feed_imu(imu[i])
            i += 1
        outs.append(vio.feed_tracked(edit(f) if edit else f))
    return outs


@pytest.fixture(scope="module")
def drive_data():
    """14 s: 2 s standing still, then a drive with varying speed and turns (~85 m)."""
    return simulate(duration_s=14.0, drive=Drive(t_static_s=2.0), pixel_sigma=0.5, seed=3)


@pytest.fixture(scope="module")
def drive_run(drive_data):
    calib, imu, frames, truth, _ = drive_data
    vio = VioEstimator(calib, VioConfig())
    return vio, _run(vio, imu, frames)


@pytest.fixture(scope="module")
def window_data():
    """A window of 10 keyframes while driving (no standstill)."""
    calib, imu, frames, truth, drive = simulate(duration_s=5.0, pixel_sigma=0.5, seed=1)
    kfs = [f for f in frames if f.is_keyframe and f.t_ns > 2.0e9][:10]
    return calib, imu, kfs, truth


# ------------------------------------------------------------------------------------------
def test_sfm_recovers_rotations_and_translation_directions(window_data):
    calib, _, kfs, truth = window_data
    res = reconstruct([SfmFrame(f.ids, f.xy_norm) for f in kfs], focal_px=calib.camera.fx_px, min_parallax_px=20.0)
    assert res.success, res.reason
    R_t, p_t = _camera_truth(calib, truth, kfs)
    scale = np.linalg.norm(p_t[-1]) / np.linalg.norm(res.p_c0_cam[-1])
    for k in range(1, len(kfs)):
        assert _rot_err_deg(R_t[k], res.R_c0_cam[k]) < 0.2
        cos = p_t[k] @ res.p_c0_cam[k] / (np.linalg.norm(p_t[k]) * np.linalg.norm(res.p_c0_cam[k]))
        assert cos > 0.995
        # Up to one global scale, the camera centres agree to a few centimetres.
        assert np.linalg.norm(scale * res.p_c0_cam[k] - p_t[k]) < 0.05
    assert len(res.points_c0) > 100
    assert res.reprojection_rms_px < 1.5


def test_sfm_fails_cleanly_without_parallax(window_data):
    calib, _, kfs, _ = window_data
    same = [SfmFrame(kfs[0].ids, kfs[0].xy_norm)] * 5
    res = reconstruct(same, focal_px=calib.camera.fx_px, min_parallax_px=20.0)
    assert not res.success and "parallax" in res.reason


def test_alignment_recovers_scale_gravity_velocities(window_data):
    calib, kfs, truth, R_t, p_t, pre = _window_truth(window_data)
    true_scale = 3.7
    al = align_visual_inertial(
        R_t,
        [p / true_scale for p in p_t],
        pre,
        calib.T_body_camera,
        calib.gravity_mps2,
        bias_accel0_mps2=np.array([0.05, -0.04, 0.03]),
    )
    assert al.success, al.reason
    assert abs(al.scale / true_scale - 1.0) < 0.02
    assert abs(al.g_norm_linear_mps2 - calib.gravity_mps2) < 0.2
    # Gyro bias (truth 0.003, -0.002, 0.004) from rotations vs preintegration; the white gyro
    # noise (1e-3 rad/s/rtHz) averaged over the ~1 s window allows ~1e-3 rad/s per axis.
    assert np.linalg.norm(al.bias_gyro_radps - np.array([0.003, -0.002, 0.004])) < 4e-3
    v_true = np.array([truth[f.t_ns][1] for f in kfs])
    assert np.max(np.abs(np.linalg.norm(al.v_w_mps, axis=1) - np.linalg.norm(v_true, axis=1))) < 0.15
    # {W}: z against gravity -> the first body's tilt matches the truth.
    up_true = truth[kfs[0].t_ns][0][:3, :3].T @ np.array([0, 0, 1.0])
    up_est = al.R_w_body[0].T @ np.array([0, 0, 1.0])
    assert np.degrees(np.arccos(np.clip(up_true @ up_est, -1, 1))) < 0.5


def test_alignment_rejects_a_mirrored_reconstruction(window_data):
    calib, _, _, R_t, p_t, pre = _window_truth(window_data)
    al = align_visual_inertial(R_t, [-p for p in p_t], pre, calib.T_body_camera, calib.gravity_mps2)
    assert not al.success
    assert "scale" in al.reason or "gravity" in al.reason


def test_alignment_with_gravity_prior_handles_constant_acceleration():
    """Straight line, constant acceleration: degenerate without the stage-1 gravity prior."""
    calib, imu, frames, truth, _ = simulate(
        duration_s=4.0, drive=Drive(t_static_s=0.0, turn_radps=0.0), pixel_sigma=0.0, imu_noise=False, seed=5
    )
    kfs = [f for f in frames if f.is_keyframe and 0.3e9 < f.t_ns][:10]
    R_t, p_t = _camera_truth(calib, truth, kfs)
    buf = ImuBuffer()
    buf.extend(imu)
    params = make_preintegration_params(calib.imu_noise, calib.gravity_mps2)
    bias = gtsam.imuBias.ConstantBias(np.array([0.05, -0.04, 0.03]), np.array([0.003, -0.002, 0.004]))
    pre = [buf.preintegrate(a.t_ns, b.t_ns, params, bias) for a, b in zip(kfs[:-1], kfs[1:])]
    R_bc = calib.T_body_camera[:3, :3]
    g_c0 = R_bc.T @ truth[kfs[0].t_ns][0][:3, :3].T @ np.array([0, 0, -calib.gravity_mps2])
    al = align_visual_inertial(
        R_t,
        [p / 2.0 for p in p_t],
        pre,
        calib.T_body_camera,
        calib.gravity_mps2,
        bias_gyro0_radps=np.array([0.003, -0.002, 0.004]),
        bias_accel0_mps2=np.array([0.05, -0.04, 0.03]),
        gravity_prior_c0_mps2=g_c0,
        gravity_prior_sigma_mps2=0.05,
    )
    assert al.success, al.reason
    assert abs(al.scale / 2.0 - 1.0) < 0.01


# ------------------------------------------------------------------------------------------
def test_vio_initialises_and_tracks_synthetic_drive(drive_data, drive_run):
    calib, imu, frames, truth, _ = drive_data
    vio, outs = drive_run
    statuses = [o.status for o in outs]
    assert "initializing_static" in statuses
    assert statuses[-1] == "tracking"
    assert vio.n_failures == 0, vio.failure_reasons
    rep = [o.init_report for o in outs if o.init_report is not None]
    assert len(rep) == 1 and rep[0].static_seeded and rep[0].gravity_prior == "static"
    # A segment initialised with stage-1 gravity gets the (weak) landmark priors of a well-posed scale.
    cfg = VioConfig()
    assert vio.window.landmark_prior == (cfg.window.landmark_prior_sigma_m, cfg.window.landmark_prior_depth_fraction)
    tr = [o for o in outs if o.status == "tracking"]
    # Align the first VIO pose with the truth (the VIO frame is gravity-aligned: yaw + offset).
    A = truth[tr[0].t_ns][0] @ np.linalg.inv(tr[0].T_odom_body)
    pe = np.array([(A @ o.T_odom_body)[:3, 3] for o in tr])
    pt = np.array([truth[o.t_ns][0][:3, 3] for o in tr])
    dist = float(np.sum(np.linalg.norm(np.diff(pt, axis=0), axis=1)))
    err = np.linalg.norm(pe - pt, axis=1)
    assert dist > 60
    assert err.max() < 0.01 * dist  # stated tolerance: 1 % of the distance driven
    # Velocities and biases.
    v_err = [np.linalg.norm(A[:3, :3] @ o.v_odom_mps - truth[o.t_ns][1]) for o in tr[-20:]]
    assert max(v_err) < 0.2
    assert np.linalg.norm(tr[-1].bias_gyro_radps - np.array([0.003, -0.002, 0.004])) < 2e-3
    # Outputs carry a covariance (ROS order, symmetric, positive) and track statistics.
    cov = tr[-1].cov_pose
    assert cov is not None and cov.shape == (6, 6) and np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
    assert tr[-1].track_ids.shape[0] == tr[-1].track_uv_px.shape[0] > 50
    od = tr[-1].to_odometry_sample()
    assert od is not None and od.segment_id == 0 and not od.failed
    assert [o.to_odometry_sample() for o in outs if o.status.startswith("initializing")][0] is None


def test_scale_right_after_a_static_start_is_within_one_percent(drive_data, drive_run):
    """Stage-1 gravity (with the horizontal accel bias absorbed) as a tight prior fixes the scale.

    The speed of the first 20 tracked frames (1 s) against the truth: with the gravity prior at
    the looser stage-1 tilt sigma (0.01 rad) this drive started 1-2 % slow.
    """
    _, _, _, truth, _ = drive_data
    vio, outs = drive_run
    tr = [o for o in outs if o.status == "tracking"][:20]
    ratio = np.array([np.linalg.norm(o.v_odom_mps) / np.linalg.norm(truth[o.t_ns][1]) for o in tr])
    assert np.all(np.abs(ratio - 1.0) < 0.01), ratio


def test_covariance_conversion_is_a_rotation_of_blocks():
    cov_t = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    c = tangent_to_ros_covariance(cov_t, np.eye(3))
    assert np.allclose(np.diag(c), [4, 5, 6, 1, 2, 3])
    Rz = np.array([[0, -1.0, 0], [1.0, 0, 0], [0, 0, 1.0]])
    c = tangent_to_ros_covariance(cov_t, Rz)
    assert np.allclose(np.diag(c), [5, 4, 6, 2, 1, 3])


def test_deterministic(drive_data, drive_run):
    calib, imu, frames, _, _ = drive_data
    _, first = drive_run
    vio = VioEstimator(calib, VioConfig())
    second = _run(vio, imu, frames)
    assert [o.status for o in first] == [o.status for o in second]
    for a, b in zip(first, second):
        assert np.array_equal(a.T_odom_body, b.T_odom_body)
        assert np.array_equal(a.v_odom_mps, b.v_odom_mps)


def test_failure_detection_and_new_segment():
    """One second with no features (a blackout) -> failure, then re-initialisation, segment 1.

    The drive accelerates and brakes (speed +-35 % at 1 rad/s): at constant speed the scale
    is unobservable and the re-initialisation would rightly wait.
    """
    calib, imu, frames, truth, _ = simulate(
        duration_s=12.0, drive=Drive(t_static_s=2.0, wobble=0.35, wobble_radps=1.0), pixel_sigma=0.5, seed=4
    )

    def blackout(f):
        if 7.0e9 <= f.t_ns < 8.0e9:
            return dataclasses.replace(
                f,
                ids=f.ids[:0],
                uv_px=f.uv_px[:0],
                xy_norm=f.xy_norm[:0],
                ages=f.ages[:0],
                n_tracked=0,
                n_new=0,
                status="black_image",
                is_keyframe=True,
            )
        return f

    vio = VioEstimator(calib, VioConfig())
    outs = _run(vio, imu, frames, blackout)
    failed = [o for o in outs if o.status == "failed"]
    assert len(failed) == 1 and 7.0e9 <= failed[0].t_ns < 8.0e9
    od = failed[0].to_odometry_sample()
    assert od is not None and od.failed and od.segment_id == 0
    after = [o for o in outs if o.status == "tracking" and o.t_ns > failed[0].t_ns]
    assert after and all(o.segment_id == 1 for o in after)
    assert len(vio.init_reports) == 2 and vio.init_reports[1].gravity_prior == "previous_segment"
    # Re-initialised in motion (scale known to ~5 % only): the re-initialisation landmark priors.
    cfg = VioConfig()
    assert vio.window.landmark_prior == (
        cfg.window.reinit_landmark_prior_sigma_m,
        cfg.window.reinit_landmark_prior_depth_fraction,
    )
    # The new segment is metrically right on its own (scale from the re-initialisation, which
    # in motion accepts a scale sigma up to initialisation.max_scale_sigma_rel = 8 %): within 5 % of its
    # 15 m (4.2 % measured since the first segment keeps stage 1's specific force whole; under
    # 3 % before, with its tilt and accelerometer bias frozen by separate tight priors).
    A = truth[after[0].t_ns][0] @ np.linalg.inv(after[0].T_odom_body)
    err = [np.linalg.norm((A @ o.T_odom_body)[:3, 3] - truth[o.t_ns][0][:3, 3]) for o in after]
    dist = np.sum(np.linalg.norm(np.diff([truth[o.t_ns][0][:3, 3] for o in after], axis=0), axis=1))
    assert max(err) < 0.05 * dist + 0.1


# ------------------------------------------------------------------------------------------
def test_bad_input_is_reported_not_raised(drive_data):
    calib, imu, frames, _, _ = drive_data
    vio = VioEstimator(calib, VioConfig())
    h, w = calib.camera.height_px, calib.camera.width_px
    # Images before any IMU.
    out = vio.feed_camera(CameraFrame(t_ns=1, image_gray=np.full((h, w), 128, np.uint8)))
    assert out.status == "waiting_for_imu" and out.to_odometry_sample() is None
    # A black image and a tiny image through the real front-end.
    vio.feed_imu(imu[0])
    out = vio.feed_camera(CameraFrame(t_ns=imu[0].t_ns + 1, image_gray=np.zeros((h, w), np.uint8)))
    assert out.status.startswith("initializing") and "black" in out.detail
    out = vio.feed_camera(CameraFrame(t_ns=imu[0].t_ns + 2, image_gray=np.zeros((4, 4), np.uint8)))
    assert out.status.startswith("initializing") and out.frontend_status != "ok"
    # Non-finite and out-of-order IMU samples are counted, not used.
    vio.feed_imu(ImuSample(imu[1].t_ns, np.full(3, np.nan), np.zeros(3)))
    vio.feed_imu(ImuSample(imu[0].t_ns - 5, np.zeros(3), np.zeros(3)))
    assert sum(vio.imu.rejected.values()) == 2


def test_imu_gap_while_tracking_is_a_failure(drive_data):
    calib, imu, frames, _, _ = drive_data
    gap = [s for s in imu if not (9.0e9 <= s.t_ns < 10.0e9)]
    vio = VioEstimator(calib, VioConfig())
    outs = _run(vio, gap, frames)
    failed = [o for o in outs if o.status == "failed"]
    assert failed and "IMU" in failed[0].detail and 9.0e9 <= failed[0].t_ns <= 10.1e9
    assert outs[-1].status in ("tracking", "initializing_dynamic")
    assert vio.n_imu_gaps >= 1


def test_frame_without_features_while_tracking(drive_data, drive_run):
    calib, imu, frames, _, _ = drive_data
    vio = VioEstimator(calib, VioConfig())

    def one_empty(f):
        if abs(f.t_ns - 9.0e9) < 1e6:
            return dataclasses.replace(
                f,
                ids=f.ids[:0],
                uv_px=f.uv_px[:0],
                xy_norm=f.xy_norm[:0],
                ages=f.ages[:0],
                n_tracked=0,
                n_new=0,
                status="no_features",
            )
        return f

    outs = _run(vio, imu, frames, one_empty)
    o = [o for o in outs if abs(o.t_ns - 9.0e9) < 1e6][0]
    assert o.status in ("tracking", "failed")
    assert outs[-1].status == "tracking"


def test_solver_exception_restarts_the_smoother_in_the_same_segment(drive_data, monkeypatch):
    """An exception inside the smoother update: warm restart, no new segment, still accurate."""
    import gvio.estimator.vio.window as window_mod

    calib, imu, frames, truth, _ = drive_data
    orig = window_mod.SlidingWindow.add_keyframe
    calls = {"n": 0}

    def flaky(self, frame, preint, **kw):
        calls["n"] += 1
        if calls["n"] == 15:
            orig(self, frame, preint, **kw)  # leaves the smoother half-updated, like a real failure
            raise RuntimeError("Indeterminate linear system detected while working near variable x15")
        return orig(self, frame, preint, **kw)

    monkeypatch.setattr(window_mod.SlidingWindow, "add_keyframe", flaky)
    vio = VioEstimator(calib, VioConfig())
    outs = _run(vio, imu, frames)
    assert vio.n_solver_restarts == 1 and vio.n_failures == 0
    assert any("restarted" in o.detail for o in outs)
    tr = [o for o in outs if o.status == "tracking"]
    assert {o.segment_id for o in tr} == {0}
    A = truth[tr[0].t_ns][0] @ np.linalg.inv(tr[0].T_odom_body)
    err = [np.linalg.norm((A @ o.T_odom_body)[:3, 3] - truth[o.t_ns][0][:3, 3]) for o in tr]
    dist = np.sum(np.linalg.norm(np.diff([truth[o.t_ns][0][:3, 3] for o in tr], axis=0), axis=1))
    assert max(err) < 0.015 * dist


def test_gyro_bias_refinement_keeps_a_tight_stage1_seed(window_data):
    """With stage 1's sigma (a few 1e-5 rad/s) as the prior the seed stays; with a loose
    prior the visual rotations move the bias to where they say (the truth, here)."""
    calib, _, _, R_t, _, pre = _window_truth(window_data)
    R_bc = calib.T_body_camera[:3, :3]
    R_c0_body = [R @ R_bc.T for R in R_t]
    truth_bg = np.array([0.003, -0.002, 0.004])
    seed = truth_bg + np.array([0.008, -0.006, 0.0])  # 1e-2 rad/s off
    tight, _ = refine_gyro_bias(R_c0_body, pre, seed, np.zeros(3), prior_sigma_radps=3e-5)
    loose, _ = refine_gyro_bias(R_c0_body, pre, seed, np.zeros(3), prior_sigma_radps=0.05)
    assert np.linalg.norm(tight - seed) < 2e-4
    # The window's white gyro noise allows ~1e-3 rad/s per axis (see the alignment test).
    assert np.linalg.norm(loose - truth_bg) < 4e-3


def test_nonholonomic_factor_jacobians_match_numerical_differences():
    from gvio.estimator.vio.window import nonholonomic_factor

    xk, vk = gtsam.symbol("x", 0), gtsam.symbol("v", 0)
    f = nonholonomic_factor(xk, vk, 1.0)
    values = gtsam.Values()
    values.insert(xk, gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, -0.2, 0.7), np.array([1.0, 2.0, 3.0])))
    # Body velocity (8, 0.3, -0.2) m/s: a residual within the Huber threshold.
    values.insert(vk, values.atPose3(xk).rotation().matrix() @ np.array([8.0, 0.3, -0.2]))
    A, _ = f.linearize(values).jacobian()
    e0 = f.unwhitenedError(values)
    # Body-frame lateral / vertical velocity.
    u = values.atPose3(xk).rotation().matrix().T @ values.atVector(vk)
    assert np.allclose(e0, u[1:])
    eps = 1e-6
    J = np.zeros((2, 9))
    for i in range(9):
        v2 = gtsam.Values()
        d = np.zeros(9)
        d[i] = eps
        v2.insert(xk, values.atPose3(xk).retract(d[:6]))
        v2.insert(vk, values.atVector(vk) + d[6:])
        J[:, i] = (f.unwhitenedError(v2) - e0) / eps
    # Within the Huber threshold the whitened Jacobian is the plain one (sigma 1).
    assert np.allclose(A, J, atol=1e-5)


def test_static_specific_force_factor_jacobians_and_residual():
    from gvio.estimator.vio.window import static_specific_force_factor

    xk, bk = gtsam.symbol("x", 0), gtsam.symbol("b", 0)
    R_ref_body = gtsam.Rot3.RzRyRx(0.01, 0.02, 0.5).matrix()
    pose = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.02, -0.03, 1.1), np.array([1.0, 2.0, 3.0]))
    bias = gtsam.imuBias.ConstantBias(np.array([0.03, -0.04, -0.05]), np.array([1e-3, 2e-3, -1e-3]))
    # The accelerometer at rest in the reference body: R_s^T g_up + b_a with R_s = R R_ref_body^T.
    R_s = pose.rotation().matrix() @ R_ref_body.T
    f_ref = R_s.T @ np.array([0.0, 0.0, 9.81]) + bias.accelerometer()
    f = static_specific_force_factor(xk, bk, R_ref_body, f_ref, 9.81, 0.01)
    values = gtsam.Values()
    values.insert(xk, pose)
    values.insert(bk, bias)
    assert np.allclose(f.unwhitenedError(values), 0.0, atol=1e-12)
    # Tilt and horizontal bias trade against each other at rest: the factor only sees the sum.
    values.update(bk, gtsam.imuBias.ConstantBias(np.array([0.05, -0.04, -0.05]), np.array([1e-3, 2e-3, -1e-3])))
    assert np.allclose(f.unwhitenedError(values), R_ref_body @ np.zeros(3) + np.array([0.02, 0, 0]), atol=1e-12)
    A, _ = f.linearize(values).jacobian()
    e0 = f.unwhitenedError(values)
    eps = 1e-6
    J = np.zeros((3, 12))
    for i in range(12):
        d = np.zeros(12)
        d[i] = eps
        v2 = gtsam.Values()
        v2.insert(xk, values.atPose3(xk).retract(d[:6]))
        v2.insert(bk, values.atConstantBias(bk).retract(d[6:]))
        J[:, i] = (f.unwhitenedError(v2) - e0) / eps
    assert np.allclose(A * 0.01, J, atol=1e-5)


def test_zero_velocity_update_at_a_stop():
    """A stop mid-drive (StopDrive: 2 s braking, 3 s standing, 2 s pulling away): with the
    zero-velocity update the keyframes while standing keep |v| below 2 cm/s (measured 0.4-0.9
    cm/s; without it 1.9-3.5 cm/s), and the drive goes on in the same segment."""
    from vio_synthetic import StopDrive

    calib, imu, frames, truth, _ = simulate(duration_s=18.0, drive=StopDrive(t_static_s=2.0), pixel_sigma=0.5, seed=3)
    speeds = {}
    for z in (VioConfig().window.zupt_velocity_sigma_mps, 0.0):
        vio = VioEstimator(calib, VioConfig(window={"zupt_velocity_sigma_mps": z}))
        outs = _run(vio, imu, frames)
        assert vio.n_failures == 0
        standing = [o for o in outs if o.status == "tracking" and o.is_keyframe and 12.0e9 <= o.t_ns <= 14.0e9]
        assert len(standing) >= 3
        speeds[z] = max(float(np.linalg.norm(o.v_odom_mps)) for o in standing)
    z_on = VioConfig().window.zupt_velocity_sigma_mps
    assert z_on > 0 and speeds[z_on] < 0.02
    assert speeds[z_on] < speeds[0.0]
