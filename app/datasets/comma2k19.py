"""comma2k19 segment -> gvio log.

Input (see the dataset README): ``processed_log/<group>/<signal>/{t,value}`` numpy arrays with
times in seconds of the device's boot clock, and ``global_pose/frame_*`` (camera pose at 20 Hz,
ECEF, quaternion w,x,y,z rotating camera-frame vectors into ECEF, camera frame forward-right-down).

Output:
* ``/imu``: ``IMU/accelerometer`` and ``IMU/gyro`` (Android bias-corrected) converted from the
  phone's forward-right-down frame to the body convention FLU: (x, y, z) -> (x, -y, -z).
* ``/gnss/fix``: ``GNSS/live_gnss_ublox`` (lat, lon, speed, utc ms, alt, bearing): the processed
  log has no accuracy fields, so the covariance is written as unknown (type 0, zeros) and the
  consumer's configured default applies.
* ``/ground_truth/odom``: global_pose converted to ENU with pymap3d at the first ground-truth
  position (the ENU origin in the metadata); the device frame is the body frame (camera and IMU
  are in the same phone), so the orientation is R_enu_ecef R_ecef_frd R_frd_flu.
* ``/odom``: ``SpeedGyroOdometry`` from CAN speed + gyro (``estimator.odometry``), with its
  per-step covariance (default), the absolute one (ROS meaning), or zeros (``odom_covariance=
  "none"``: like a conversion without per-step covariance, or VINS-Fusion's /odom).
* ``/tf_static``: lever arm 0 (the antenna-to-phone offset is unknown: said in the metadata);
  no camera (the segment's video is not converted).
Times are boot-clock nanoseconds.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pymap3d as pm
from scipy.spatial.transform import Rotation

from gvio.app.datasets.report import ImportReport, file_digest
from gvio.app.errors import UserError
from gvio.app.logio.writer import LogWriter
from gvio.estimator.odometry import SpeedGyroOdometry, SpeedGyroOdometryConfig
from gvio.estimator.types import CovarianceType, GnssFix, GnssStatus, GroundTruthPose, ImuSample

log = logging.getLogger(__name__)

#: forward-right-down -> forward-left-up (a vector's coordinates)
R_FLU_FRD = np.diag([1.0, -1.0, -1.0])


@dataclass
class Comma2k19Segment:
    """The arrays of one segment that the converter uses (times in s of the boot clock)."""

    imu_t_s: np.ndarray
    accel_frd_mps2: np.ndarray
    gyro_frd_radps: np.ndarray
    speed_t_s: np.ndarray
    speed_mps: np.ndarray
    fix_t_s: np.ndarray
    fix_value: np.ndarray  # (n, 6): lat, lon, speed, utc ms, alt, bearing
    pose_t_s: np.ndarray
    pose_ecef_m: np.ndarray
    pose_quat_wxyz: np.ndarray
    pose_vel_ecef_mps: np.ndarray


def _load(d: Path, rel: str) -> np.ndarray:
    p = d / rel
    if not p.exists():
        raise UserError(f"{d}: not a comma2k19 segment: {rel} is missing")
    try:
        return np.load(p, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise UserError(f"{p}: cannot be read as a numpy array ({e})") from None


def load_segment(d: str | Path) -> Comma2k19Segment:
    """Reads and checks the arrays (shapes, matching lengths, monotonic times)."""
    d = Path(d)
    seg = Comma2k19Segment(
        imu_t_s=_load(d, "processed_log/IMU/accelerometer/t"),
        accel_frd_mps2=_load(d, "processed_log/IMU/accelerometer/value"),
        gyro_frd_radps=_load(d, "processed_log/IMU/gyro/value"),
        speed_t_s=_load(d, "processed_log/CAN/speed/t"),
        speed_mps=_load(d, "processed_log/CAN/speed/value").reshape(-1),
        fix_t_s=_load(d, "processed_log/GNSS/live_gnss_ublox/t"),
        fix_value=_load(d, "processed_log/GNSS/live_gnss_ublox/value"),
        pose_t_s=_load(d, "global_pose/frame_times"),
        pose_ecef_m=_load(d, "global_pose/frame_positions"),
        pose_quat_wxyz=_load(d, "global_pose/frame_orientations"),
        pose_vel_ecef_mps=_load(d, "global_pose/frame_velocities"),
    )
    gyro_t = _load(d, "processed_log/IMU/gyro/t")
    if gyro_t.shape != seg.imu_t_s.shape or not np.array_equal(gyro_t, seg.imu_t_s):
        # different clocks for the two sensors: bring the gyro onto the accelerometer's stamps
        seg.gyro_frd_radps = np.stack([np.interp(seg.imu_t_s, gyro_t, seg.gyro_frd_radps[:, i]) for i in range(3)], 1)
    checks = [
        ("IMU accelerometer", seg.imu_t_s, seg.accel_frd_mps2, 3),
        ("IMU gyro", seg.imu_t_s, seg.gyro_frd_radps, 3),
        ("CAN speed", seg.speed_t_s, seg.speed_mps, 0),
        ("live_gnss_ublox", seg.fix_t_s, seg.fix_value, 6),
        ("global_pose positions", seg.pose_t_s, seg.pose_ecef_m, 3),
        ("global_pose orientations", seg.pose_t_s, seg.pose_quat_wxyz, 4),
        ("global_pose velocities", seg.pose_t_s, seg.pose_vel_ecef_mps, 3),
    ]
    for name, t, v, cols in checks:
        if len(t) != len(v) or (cols and (v.ndim != 2 or v.shape[1] != cols)):
            raise UserError(f"{d}: {name}: {len(t)} times but values of shape {v.shape} (expected (n, {cols or 1}))")
        if len(t) < 2:
            raise UserError(f"{d}: {name}: fewer than two samples")
    return seg


def _ns(t_s: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(t_s, dtype=float) * 1e9).astype(np.int64)


def ground_truth_enu(seg: Comma2k19Segment) -> tuple[tuple[float, float, float], np.ndarray, np.ndarray, np.ndarray]:
    """ENU origin (first position), positions (n,3), R_enu_body (n,3,3), velocities (n,3) in ENU."""
    P = seg.pose_ecef_m
    lat0, lon0, alt0 = (float(x) for x in pm.ecef2geodetic(P[0, 0], P[0, 1], P[0, 2]))
    e, n, u = pm.ecef2enu(P[:, 0], P[:, 1], P[:, 2], lat0, lon0, alt0)
    p_enu = np.stack([e, n, u], axis=1)
    ve, vn, vu = pm.ecef2enuv(
        seg.pose_vel_ecef_mps[:, 0], seg.pose_vel_ecef_mps[:, 1], seg.pose_vel_ecef_mps[:, 2], lat0, lon0
    )
    v_enu = np.stack([ve, vn, vu], axis=1)
    # R_enu_ecef from pymap3d: the images of the ECEF unit vectors (enu of a direction = enuv)
    R_enu_ecef = np.stack([np.array(pm.ecef2enuv(*ax, lat0, lon0)) for ax in np.eye(3)], axis=1)
    q = seg.pose_quat_wxyz
    R_ecef_frd = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    R_enu_body = R_enu_ecef @ R_ecef_frd @ R_FLU_FRD.T
    return (lat0, lon0, alt0), p_enu, R_enu_body, v_enu


def fixes_enu(seg: Comma2k19Segment, origin: tuple[float, float, float]) -> np.ndarray:
    v = seg.fix_value
    e, n, u = pm.geodetic2enu(v[:, 0], v[:, 1], v[:, 4], *origin)
    return np.stack([e, n, u], axis=1)


def raw_fix_errors(seg: Comma2k19Segment) -> dict[str, float]:
    """RMSE of the raw u-blox fixes against the ground-truth track (linear interpolation at the fix time)."""
    origin, p, _R, _v = ground_truth_enu(seg)
    f = fixes_enu(seg, origin)
    inside = (seg.fix_t_s >= seg.pose_t_s[0]) & (seg.fix_t_s <= seg.pose_t_s[-1])
    gt = np.stack([np.interp(seg.fix_t_s, seg.pose_t_s, p[:, i]) for i in range(3)], axis=1)
    d = (f - gt)[inside]
    return {
        "fixes": float(len(seg.fix_t_s)),
        "fixes_within_truth": float(inside.sum()),
        "fix_horizontal_rmse_m": float(np.sqrt(np.mean(np.sum(d[:, :2] ** 2, axis=1)))),
        "fix_vertical_rmse_m": float(np.sqrt(np.mean(d[:, 2] ** 2))),
        "truth_path_length_m": float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))),
    }


def convert(
    src: str | Path,
    out: str | Path,
    *,
    command: str = "",
    progress: bool = True,
    odom_config: SpeedGyroOdometryConfig | None = None,
    odom_covariance: str | None = None,
) -> ImportReport:
    """Writes the segment at ``src`` as a gvio log at ``out``.

    ``odom_covariance``: ``per-step`` / ``absolute`` (the odometry's ``covariance`` setting) or
    ``none`` (zeros written: the odometry's noise is left to the consumer); None: ``odom_config``'s.
    """
    if odom_covariance not in (None, "per-step", "absolute", "none"):
        raise UserError(f"odometry covariance {odom_covariance!r}: use per-step, absolute or none")
    src, out = Path(src), Path(out)
    if odom_covariance in ("per-step", "absolute"):
        odom_config = (odom_config or SpeedGyroOdometryConfig()).model_copy(update={"covariance": odom_covariance})
    seg = load_segment(src)
    report = ImportReport(src, out)
    origin, p_enu, R_enu_body, v_enu = ground_truth_enu(seg)
    imu_ns = _ns(seg.imu_t_s)
    accel = seg.accel_frd_mps2 @ R_FLU_FRD.T
    gyro = seg.gyro_frd_radps @ R_FLU_FRD.T
    imu = [ImuSample(int(t), gyro[i], accel[i]) for i, t in enumerate(imu_ns)]
    bad_imu = [
        i for i, s in enumerate(imu) if not (np.all(np.isfinite(s.accel_mps2)) and np.all(np.isfinite(s.gyro_radps)))
    ]
    if bad_imu:
        report.skipped["IMU samples with NaN"] += len(bad_imu)
    speed_ns = _ns(seg.speed_t_s)
    odo = SpeedGyroOdometry(odom_config)
    odom = list(odo.run(imu, speed_ns, seg.speed_mps))
    if odom_covariance == "none":
        odom = [dataclasses.replace(o, cov_pose=np.zeros((6, 6))) for o in odom]
    # ground truth: body angular rate from consecutive orientations
    pose_ns = _ns(seg.pose_t_s)
    rots = Rotation.from_matrix(R_enu_body)
    dt = np.diff(seg.pose_t_s)
    w_body = (rots[:-1].inv() * rots[1:]).as_rotvec() / dt[:, None]
    w_body = np.vstack([w_body, w_body[-1:]])
    gt = []
    for i, t in enumerate(pose_ns):
        T = np.eye(4)
        T[:3, :3] = R_enu_body[i]
        T[:3, 3] = p_enu[i]
        gt.append(GroundTruthPose(int(t), T, v_enu[i], w_body[i]))
    fix_ns = _ns(seg.fix_t_s)
    fixes = []
    for i, t in enumerate(fix_ns):
        lat, lon, _spd, _utc, alt, _brg = (float(x) for x in seg.fix_value[i])
        if not (np.isfinite(lat) and np.isfinite(lon) and np.isfinite(alt)):
            report.skipped["u-blox fixes with NaN"] += 1
            continue
        fixes.append(GnssFix(int(t), lat, lon, alt, np.zeros((3, 3)), int(GnssStatus.FIX), int(CovarianceType.UNKNOWN)))
    figures = raw_fix_errors(seg)
    md = {
        "source": f"comma2k19 segment {src.name}",
        "source_sha256": file_digest(src / "processed_log") + ":" + file_digest(src / "global_pose"),
        "import_command": command,
        "importer": "gvio import --format comma2k19 (app/datasets/comma2k19.py)",
        "enu_origin_lat_deg": origin[0],
        "enu_origin_lon_deg": origin[1],
        "enu_origin_alt_m": origin[2],
        "enu_origin_note": "first ground-truth (global_pose) position, WGS84 ellipsoidal height",
        "time_base": "device boot clock (processed_log t), nanoseconds",
        "imu_note": "phone IMU, IMU/accelerometer and IMU/gyro (Android bias-corrected), "
        "forward-right-down converted to FLU; "
        "noise densities unknown (reader/config defaults apply)",
        "body_frame": "the phone (device) frame in FLU; the camera is in the same device",
        "gnss_note": "u-blox live fixes (live_gnss_ublox); no accuracy in the processed log: "
        "covariance type UNKNOWN, zeros",
        "lever_arm_note": "unknown (antenna-to-phone offset not published): written as 0",
        "ground_truth_note": "global_pose (comma's INS/GNSS/vision optimizer) camera pose, ECEF -> ENU with pymap3d",
        "odom_source": "estimator/odometry.py SpeedGyroOdometry: CAN speed + gyro, planar dead reckoning, causal",
        "odom_synthetic": "false",
        # planar dead reckoning: level by construction, so roll, pitch and height are not measured
        # (a grade is not followed): the global poses must not take their tilt from it
        "odom_gravity_aligned": "false",
        "odom_covariance": (
            "none: zeros written (no covariance; the consumer estimates the odometry's noise)"
            if odom_covariance == "none"
            else "per-step: covariance of each pose's error relative to the previous /odom pose, "
            "in the previous body frame"
            if odo.cfg.covariance == "per-step"
            else "absolute: covariance of the pose in the odometry frame (ROS semantics), grows with distance"
        ),
        "odom_config": odo.cfg.model_dump_json(),
        "raw_fix_horizontal_rmse_m": round(figures["fix_horizontal_rmse_m"], 4),
        "raw_fix_vertical_rmse_m": round(figures["fix_vertical_rmse_m"], 4),
        "truth_path_length_m": round(figures["truth_path_length_m"], 3),
    }
    streams = (
        [("imu", s.t_ns, s) for s in imu if s.t_ns is not None]
        + [("gnss", f.t_ns, f) for f in fixes]
        + [("odom", o.t_ns, o) for o in odom]
        + [("gt", g.t_ns, g) for g in gt]
    )
    order = {"imu": 0, "gnss": 1, "odom": 2, "gt": 3}
    streams.sort(key=lambda x: (x[1], order[x[0]]))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(streams), unit="msg", desc=f"comma2k19 {src.name}", file=sys.stderr, leave=False)
    t0 = streams[0][1]
    with LogWriter(out) as w:
        w.add_metadata(md)
        w.write_tf_static(t0, None, np.zeros(3))
        report.written["/tf_static"] += 1
        for kind, _t, m in streams:
            if kind == "imu":
                if not (np.all(np.isfinite(m.accel_mps2)) and np.all(np.isfinite(m.gyro_radps))):
                    continue
                w.write_imu(m)
                report.written["/imu"] += 1
            elif kind == "gnss":
                w.write_gnss(m)
                report.written["/gnss/fix"] += 1
            elif kind == "odom":
                w.write_odom(m)
                report.written["/odom"] += 1
            else:
                w.write_ground_truth(m)
                report.written["/ground_truth/odom"] += 1
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    report.figures.update(figures)
    report.figures["odom_distance_m"] = odo.distance_m
    report.warnings.append("lever arm unknown: 0; GNSS covariance unknown (type 0)")
    return report
