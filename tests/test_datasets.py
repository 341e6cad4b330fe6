"""Dataset converters against the real data in ../shared/data (skipped when it is absent).

The figures asserted here are the ones in ../shared/data/README.md, recomputed from the written
log through our reader (pymap3d for the geodesy, numpy/evo for the errors).
"""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pymap3d as pm
import pytest

from gvio.app import REPO_ROOT, cli
from gvio.app.logio.reader import open_log

DATA = REPO_ROOT.parent / "shared" / "data"
CHECKER = REPO_ROOT.parent / "shared" / "tools" / "check_log.py"
COMMA = DATA / "comma2k19_example1"
KITTI = DATA / "kitti_seq06_clip"


def _check_log(path: Path) -> None:
    if not CHECKER.exists():
        return
    res = subprocess.run([sys.executable, str(CHECKER), str(path)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "conforms" in res.stdout, res.stdout + res.stderr


def _yaw_rate_enu(Ts: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    yaw = np.unwrap(np.arctan2(Ts[:, 1, 0], Ts[:, 0, 0]))
    return np.gradient(yaw, t_s)


# ------------------------------------------------------------------------------------ comma2k19
@pytest.fixture(scope="module")
def comma_log(tmp_path_factory) -> Path:
    if not COMMA.exists():
        pytest.skip(f"comma2k19 example not present at {COMMA}")
    out = tmp_path_factory.mktemp("comma") / "comma2k19.mcap"
    assert cli.main(["import", "--no-progress", "--format", "comma2k19", str(COMMA), str(out)]) == 0
    return out


def test_comma2k19_fixes_against_truth(comma_log, capsys):
    capsys.readouterr()
    r = open_log(comma_log)
    assert not r.problems
    lat0, lon0, alt0 = r.enu_origin
    fixes = list(r.measurements(kinds=("gnss",)))
    gt = list(r.measurements(kinds=("ground_truth",)))
    assert len(fixes) == 579 and len(gt) == 1200
    assert all(f.covariance_type == 0 for f in fixes)  # no accuracy in the processed log: said, not invented
    e, n, u = pm.geodetic2enu(
        [f.lat_deg for f in fixes], [f.lon_deg for f in fixes], [f.alt_m for f in fixes], lat0, lon0, alt0
    )
    tg = np.array([g.t_ns for g in gt], dtype=float)
    P = np.array([g.T_enu_body[:3, 3] for g in gt])
    np.testing.assert_allclose(P[0], 0.0, atol=1e-6)  # ENU origin = first ground-truth position
    tf = np.array([f.t_ns for f in fixes], dtype=float)
    ref = np.stack([np.interp(tf, tg, P[:, i]) for i in range(3)], axis=1)
    h = np.hypot(e - ref[:, 0], n - ref[:, 1])
    hrmse = float(np.sqrt(np.mean(h**2)))
    vrmse = float(np.sqrt(np.mean((u - ref[:, 2]) ** 2)))
    assert hrmse == pytest.approx(1.47, abs=0.01)  # README: 1.47 m
    assert vrmse == pytest.approx(1.14, abs=0.01)  # README: 1.14 m
    length = float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1)))
    assert length == pytest.approx(1011, abs=2)  # README: 1011 m


def test_comma2k19_frames_are_consistent(comma_log):
    """FRD -> FLU and the quaternion convention, checked against each other with the data itself."""
    r = open_log(comma_log)
    gt = list(r.measurements(kinds=("ground_truth",)))
    imu = list(r.measurements(kinds=("imu",)))
    assert len(imu) == 6256
    # velocity in the body frame points forward (x), not sideways or down: orientation convention right
    v_body = np.array([g.T_enu_body[:3, :3].T @ g.v_enu_mps for g in gt])
    speed = np.linalg.norm(v_body, axis=1)
    assert np.all(v_body[:, 0] > 0.99 * speed)
    # gravity reaction on +z of the body in FLU
    f = np.mean([s.accel_mps2 for s in imu], axis=0)
    assert f[2] > 9.5 and abs(f[1]) < 0.5
    # yaw rate about the body z axis matches the truth's heading rate (sign of the y/z flip)
    tg = np.array([g.t_ns for g in gt]) * 1e-9
    yr = _yaw_rate_enu(np.array([g.T_enu_body for g in gt]), tg)
    ti = np.array([s.t_ns for s in imu]) * 1e-9
    wz = np.interp(tg, ti, np.array([s.gyro_radps[2] for s in imu]))
    k = np.ones(20) / 20  # 1 s smoothing
    a, b = np.convolve(yr, k, "valid"), np.convolve(wz, k, "valid")
    assert np.corrcoef(a, b)[0, 1] > 0.9
    assert np.sqrt(np.mean((a - b) ** 2)) < 0.01  # rad/s


def _gt_interp(gt):
    """Linear interpolation of the truth's position and heading at any time (ns)."""
    tg = np.array([g.t_ns for g in gt], dtype=float)
    P = np.array([g.T_enu_body[:3, 3] for g in gt])
    Y = np.unwrap([np.arctan2(g.T_enu_body[1, 0], g.T_enu_body[0, 0]) for g in gt])

    def at(t_ns):
        return np.array([np.interp(t_ns, tg, P[:, i]) for i in range(3)]), float(np.interp(t_ns, tg, Y))

    return at


def test_comma2k19_odometry_and_its_covariance(comma_log):
    """Dead reckoning from CAN speed + gyro: accuracy, and both covariance forms against the truth."""
    from evo.core import sync
    from evo.core.metrics import PoseRelation
    from evo.core.trajectory import PoseTrajectory3D
    from evo.main_ape import ape

    from gvio.app.datasets.comma2k19 import R_FLU_FRD, load_segment
    from gvio.estimator.odometry import SpeedGyroOdometry, SpeedGyroOdometryConfig
    from gvio.estimator.types import ImuSample

    r = open_log(comma_log)
    odom = list(r.measurements(kinds=("odom",)))
    gt = list(r.measurements(kinds=("ground_truth",)))
    assert len(odom) == 1200 and all(o.segment_id == 0 and not o.failed for o in odom)
    assert r.metadata["odom_synthetic"] == "false" and r.metadata["odom_covariance"].startswith("per-step")
    to = PoseTrajectory3D(poses_se3=[o.T_odom_body for o in odom], timestamps=np.array([o.t_ns for o in odom]) * 1e-9)
    tg = PoseTrajectory3D(poses_se3=[g.T_enu_body for g in gt], timestamps=np.array([g.t_ns for g in gt]) * 1e-9)
    ref, est = sync.associate_trajectories(tg, to, max_diff=0.02)
    res = ape(copy.deepcopy(ref), copy.deepcopy(est), PoseRelation.translation_part, align=True, correct_scale=False)
    assert res.stats["rmse"] < 6.0  # 1 km of dead reckoning (measured 3.7 m)

    # per-step covariance: each step's motion error (body frame of the previous pose) against its sigma
    at = _gt_interp(gt)
    nees = []
    for a, b in zip(odom, odom[1:]):
        ya = np.arctan2(a.T_odom_body[1, 0], a.T_odom_body[0, 0])
        yb = np.arctan2(b.T_odom_body[1, 0], b.T_odom_body[0, 0])
        Rt = np.array([[np.cos(ya), np.sin(ya)], [-np.sin(ya), np.cos(ya)]])
        (pa, ga), (pb, gb) = at(a.t_ns), at(b.t_ns)
        Gt = np.array([[np.cos(ga), np.sin(ga)], [-np.sin(ga), np.cos(ga)]])
        e = np.r_[
            Rt @ (b.T_odom_body[:2, 3] - a.T_odom_body[:2, 3]) - Gt @ (pb - pa)[:2],
            np.angle(np.exp(1j * ((yb - ya) - (gb - ga)))),
        ]
        C = b.cov_pose[np.ix_([0, 1, 5], [0, 1, 5])]
        nees.append(float(e @ np.linalg.solve(C, e)))
    assert 0.5 < np.median(nees) < 10.0  # 3 dof: 2.37 for a consistent estimate (measured 1.1)

    # absolute covariance (ROS form) of the same dead reckoning: the end error is inside it
    seg = load_segment(COMMA)
    t_imu = np.round(seg.imu_t_s * 1e9).astype(np.int64)
    acc, gyr = seg.accel_frd_mps2 @ R_FLU_FRD.T, seg.gyro_frd_radps @ R_FLU_FRD.T
    odo = SpeedGyroOdometry(SpeedGyroOdometryConfig(covariance="absolute"))
    absolute = list(
        odo.run(
            [ImuSample(int(t), gyr[i], acc[i]) for i, t in enumerate(t_imu)],
            np.round(seg.speed_t_s * 1e9).astype(np.int64),
            seg.speed_mps,
        )
    )
    np.testing.assert_allclose(absolute[-1].T_odom_body, odom[-1].T_odom_body, atol=1e-9)  # same poses
    A = np.array([p[:2, 3] for p in est.poses_se3])
    B = np.array([p[:2, 3] for p in ref.poses_se3])
    n = 200  # align on the first 10 s only, then compare the end with the reported sigma
    ac, bc = A[:n].mean(0), B[:n].mean(0)
    U, _S, Vt = np.linalg.svd((A[:n] - ac).T @ (B[:n] - bc))
    R = Vt.T @ U.T
    end_err = float(np.linalg.norm(R @ (A[-1] - ac) + bc - B[-1]))
    cov = absolute[-1].cov_pose
    sigma = float(np.sqrt(cov[0, 0] + cov[1, 1]))
    assert end_err < 2.0 * sigma  # honest: the error is inside the reported uncertainty (17.5 m vs 33 m)
    assert sigma < 5.0 * end_err  # ... which is not uselessly large
    yo = np.unwrap([np.arctan2(p[1, 0], p[0, 0]) for p in est.poses_se3])
    yg = np.unwrap([np.arctan2(p[1, 0], p[0, 0]) for p in ref.poses_se3])
    assert abs((yo[-1] - yo[0]) - (yg[-1] - yg[0])) < 2.0 * np.sqrt(cov[5, 5])  # heading drift within sigma


def test_comma2k19_passes_the_checker(comma_log):
    _check_log(comma_log)


def test_comma2k19_without_odometry_covariance(comma_log, tmp_path, capsys):
    """``--odom-covariance none``: the same poses with zero covariance (as a conversion without
    per-step covariance writes them); the run uses the configured sigmas, scaled online, and the
    smoothed horizontal RMSE stays within issue 16's 0.6 m."""
    import json

    out = tmp_path / "comma_zero.mcap"
    args = ["import", "--no-progress", "--format", "comma2k19", "--odom-covariance", "none", str(COMMA), str(out)]
    assert cli.main(args) == 0
    a = list(open_log(comma_log).measurements(("odom",)))
    r = open_log(out)
    b = list(r.measurements(("odom",)))
    assert len(a) == len(b) and all(x.cov_pose is None for x in b)
    assert all(np.array_equal(x.T_odom_body, y.T_odom_body) for x, y in zip(a, b))
    assert r.metadata["odom_covariance"].startswith("none")
    assert cli.main(["run", str(out), "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    capsys.readouterr()
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert list(m["odometry_model"]["factors_by_covariance"]) == ["configured sigmas"]
    assert m["odometry_model"]["noise_scale"] is not None
    assert m["ape_global_smoothed"]["horizontal_rmse_m"] <= 0.6


# ------------------------------------------------------------------------------------ KITTI
@pytest.fixture(scope="module")
def kitti_log(tmp_path_factory) -> Path:
    if not KITTI.exists():
        pytest.skip(f"KITTI clip not present at {KITTI}")
    out = tmp_path_factory.mktemp("kitti") / "kitti.mcap"
    assert cli.main(["import", "--no-progress", "--format", "kitti", "--seed", "7", str(KITTI), str(out)]) == 0
    return out


def test_kitti_contents_and_path_lengths(kitti_log, capsys):
    capsys.readouterr()
    from gvio.app.datasets.kitti import ALT, LAT, LON, load_clip, path_lengths

    r = open_log(kitti_log)
    assert not r.problems
    frames = list(r.measurements(kinds=("image",)))
    assert len(frames) == 51 and frames[0].image_gray.shape == (370, 1226)
    cal = r.calibration
    c = cal.camera
    # the clip's own P0 (sequence 06 = 2011_09_30): 707.0912, not sequence 00's 718.856
    assert (c.width_px, c.height_px) == (1226, 370)
    assert (
        c.fx_px == pytest.approx(707.0912) and c.cx_px == pytest.approx(601.8873) and c.cy_px == pytest.approx(183.1104)
    )
    # camera looks forward: its optical z axis is the body x axis
    np.testing.assert_allclose(cal.T_body_camera[:3, 2], [1, 0, 0], atol=0.02)
    gt = list(r.measurements(kinds=("ground_truth",)))
    P = np.array([g.T_enu_body[:3, 3] for g in gt])
    gt_len = float(np.sum(np.hypot(*np.diff(P[:, :2], axis=0).T)))
    assert gt_len == pytest.approx(59.9, abs=0.1)  # README: 59.9 m
    clip = load_clip(KITTI)
    lengths = path_lengths(clip)
    assert lengths["gt_horizontal_path_m"] == pytest.approx(gt_len, abs=1e-6)
    # README quotes 58.5 m for OXTS; pymap3d ENU of the 51 OXTS positions gives 58.64 m
    assert lengths["oxts_horizontal_path_m"] == pytest.approx(58.5, abs=0.2)
    # time bases: the truth at the OXTS stamps agrees with the OXTS track (index matching would be 1.4 m off)
    lat0, lon0, alt0 = r.enu_origin
    o = clip.oxts
    e, n, _u = pm.geodetic2enu(o[:, LAT], o[:, LON], o[:, ALT], lat0, lon0, alt0)
    tg = np.array([g.t_ns for g in gt], dtype=float)
    imu = list(r.measurements(kinds=("imu",)))
    ti = np.array([s.t_ns for s in imu], dtype=float)
    d = np.hypot(e - np.interp(ti, tg, P[:, 0]), n - np.interp(ti, tg, P[:, 1]))
    assert d.max() < 0.3


def test_kitti_imu_and_gnss(kitti_log):
    r = open_log(kitti_log)
    imu = list(r.measurements(kinds=("imu",)))
    assert len(imu) == 51
    f = np.mean([s.accel_mps2 for s in imu], axis=0)
    assert f[2] == pytest.approx(9.8, abs=0.3)
    gt = list(r.measurements(kinds=("ground_truth",)))
    tg = np.array([g.t_ns for g in gt]) * 1e-9
    ti = np.array([s.t_ns for s in imu]) * 1e-9
    yr = np.interp(ti, tg, _yaw_rate_enu(np.array([g.T_enu_body for g in gt]), tg))
    wz = np.array([s.gyro_radps[2] for s in imu])
    assert np.sqrt(np.mean((yr - wz)[2:-2] ** 2)) < 0.02  # rad/s: body-frame gyro agrees with the truth
    # GNSS: seeded noise with the covariance it says
    from gvio.app.datasets.kitti import ALT, LAT, LON, load_clip

    clip = load_clip(KITTI)
    lat0, lon0, alt0 = r.enu_origin
    fixes = list(r.measurements(kinds=("gnss",)))
    assert len(fixes) == 51
    e, n, u = pm.geodetic2enu(
        [x.lat_deg for x in fixes], [x.lon_deg for x in fixes], [x.alt_m for x in fixes], lat0, lon0, alt0
    )
    e0, n0, u0 = pm.geodetic2enu(clip.oxts[:, LAT], clip.oxts[:, LON], clip.oxts[:, ALT], lat0, lon0, alt0)
    de = np.concatenate([e - e0, n - n0])
    assert 0.7 < np.std(de) < 1.3  # 1 m sigma, 102 samples
    assert fixes[0].cov_enu_m2[0, 0] == 1.0 and fixes[0].cov_enu_m2[2, 2] == 4.0
    assert r.metadata["gnss_noise_seed"] == "7"
    _check_log(kitti_log)


def test_kitti_seed_changes_only_the_noise(kitti_log, tmp_path, capsys):
    out = tmp_path / "k8.mcap"
    assert (
        cli.main(
            [
                "import",
                "--no-progress",
                "--format",
                "kitti",
                "--seed",
                "8",
                "--gnss-sigma-m",
                "2",
                "--gnss-outage",
                "1:2",
                str(KITTI),
                str(out),
            ]
        )
        == 0
    )
    capsys.readouterr()
    a, b = open_log(kitti_log), open_log(out)
    fa = [x.lat_deg for x in a.measurements(kinds=("gnss",))]
    fb = [x.lat_deg for x in b.measurements(kinds=("gnss",))]
    import json

    ((a0, b0),) = json.loads(b.metadata["gnss_outage_intervals"])
    t_imu = [x.t_ns for x in a.measurements(kinds=("imu",))]
    assert (a0 - t_imu[0], b0 - t_imu[0]) == (1_000_000_000, 2_000_000_000)
    n_out = sum(a0 <= t < b0 for t in t_imu)  # one fix per OXTS record
    assert len(fa) == 51 and len(fb) == 51 - n_out and n_out >= 9
    assert fa[:5] != fb[:5]
    assert not any(a0 <= x.t_ns < b0 for x in b.measurements(kinds=("gnss",)))
    ga = [g.T_enu_body for g in a.measurements(kinds=("ground_truth",))]
    gb = [g.T_enu_body for g in b.measurements(kinds=("ground_truth",))]
    np.testing.assert_array_equal(np.array(ga), np.array(gb))
    assert next(iter(b.measurements(kinds=("gnss",)))).cov_enu_m2[0, 0] == 4.0


def test_dataset_errors_are_one_line(tmp_path, capsys):
    d = tmp_path / "not_a_segment"
    (d / "processed_log").mkdir(parents=True)
    (d / "global_pose").mkdir()
    assert cli.main(["import", "--format", "comma2k19", str(d), str(tmp_path / "o.mcap")]) == 2
    err = capsys.readouterr().err
    assert "not a comma2k19 segment" in err and "Traceback" not in err
    k = tmp_path / "not_kitti"
    (k / "image_0").mkdir(parents=True)
    assert cli.main(["import", "--format", "kitti", str(k), str(tmp_path / "o.mcap")]) == 2
    err = capsys.readouterr().err
    assert "no image_0/*.png" in err and "Traceback" not in err
    assert cli.main(["import", str(tmp_path), str(tmp_path / "o.mcap")]) == 2
    assert "cannot tell the format" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ odometry source
def _circle_imu(duration_s=20.0, rate_hz=100.0, v=10.0, yaw_rate=0.1, tilt_rad=0.0, bias=0.0, still_s=0.0):
    """IMU + speed for driving a circle (after ``still_s`` at rest), optionally with a tilted mount."""
    from scipy.spatial.transform import Rotation

    from gvio.estimator.types import ImuSample

    R_body_level = Rotation.from_euler("y", tilt_rad).as_matrix().T  # body pitched by tilt
    n = int(duration_s * rate_hz)
    imu, st, sv = [], [], []
    for i in range(n):
        t = i / rate_hz
        moving = t >= still_s
        w_level = np.array([0.0, 0.0, yaw_rate if moving else 0.0])
        f_level = np.array([0.0, v * yaw_rate if moving else 0.0, 9.81])
        t_ns = 1_000_000_000 + int(round(t * 1e9))
        imu.append(ImuSample(t_ns, R_body_level @ w_level + np.array([0, 0, bias]), R_body_level @ f_level))
        st.append(t_ns)
        sv.append(v if moving else 0.0)
    return imu, st, sv


def test_speed_gyro_odometry_drives_a_circle():
    from gvio.estimator.odometry import SpeedGyroOdometry, SpeedGyroOdometryConfig

    v, w = 10.0, 0.1
    imu, st, sv = _circle_imu(v=v, yaw_rate=w, tilt_rad=np.radians(5))  # a pitched phone mount
    odo = SpeedGyroOdometry(SpeedGyroOdometryConfig(covariance="absolute", gravity_tau_s=0.5))
    out = list(odo.run(imu, st, sv))
    assert 390 <= len(out) <= 401  # 20 Hz
    last = out[-1]
    t = (last.t_ns - 1_000_000_000) * 1e-9
    # yaw rate about the vertical recovered through the tilt; position on the circle of radius v/w
    yaw = np.arctan2(last.T_odom_body[1, 0], last.T_odom_body[0, 0])
    assert np.angle(np.exp(1j * (yaw - w * t))) == pytest.approx(0.0, abs=2e-3)
    r = v / w
    expected = np.array([r * np.sin(w * t), r * (1 - np.cos(w * t))])
    np.testing.assert_allclose(last.T_odom_body[:2, 3], expected, atol=0.05 * v * t * 0.01 + 0.2)
    # absolute covariance grows; roll/pitch from gravity
    assert out[-1].cov_pose[0, 0] + out[-1].cov_pose[1, 1] > out[10].cov_pose[0, 0] + out[10].cov_pose[1, 1]
    z_body = last.T_odom_body[:3, 2]
    assert z_body[2] == pytest.approx(np.cos(np.radians(5)), abs=2e-3)


def test_speed_gyro_odometry_per_step_and_bias_at_rest():
    from gvio.estimator.odometry import SpeedGyroOdometry, SpeedGyroOdometryConfig

    bias = 0.01
    imu, st, sv = _circle_imu(duration_s=13.0, v=5.0, yaw_rate=0.0, bias=bias, still_s=3.0)
    odo = SpeedGyroOdometry(SpeedGyroOdometryConfig())  # per-step covariance
    out = list(odo.run(imu, st, sv))
    assert odo.bias_updates == 1  # the 3 s at rest re-estimated the gyro bias
    yaw = np.arctan2(out[-1].T_odom_body[1, 0], out[-1].T_odom_body[0, 0])
    assert abs(yaw) < bias * 3.0 + 1e-3  # heading drifted only while at rest, not for the 10 s of driving
    # per-step covariances: small, positive definite, and the lateral part is the mount-yaw term
    C = out[-1].cov_pose
    assert np.all(np.linalg.eigvalsh(C) > 0)
    step = 5.0 * 0.05
    assert np.sqrt(C[1, 1]) == pytest.approx(step * 0.02, rel=0.2)
