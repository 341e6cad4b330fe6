"""KITTI odometry clip (with its raw OXTS data) -> gvio log.

Input directory: ``image_0/NNNNNN.png`` (left grey camera, rectified), ``times.txt`` (camera
times in s from the first frame), ``poses_gt_cam0.txt`` (3x4 row-major T_world_cam0 per frame,
world = cam0 at frame 0), ``calib_odometry_P0_P1.txt`` (or ``calib.txt``: rectified projection
matrices, P0 first), ``oxts/data/*.txt`` (30 fields, ``oxts/dataformat.txt``) and
``oxts/timestamps.txt``. The velodyne->cam0 and imu->velodyne calibrations are not in the clip;
the values quoted in ``../shared/data/README.md`` (KITTI devkit, sequences 04-10) are the defaults
and can be replaced with ``--set``-style arguments of ``convert``.

Output (body = the OXTS IMU, x forward, y left, z up):
* ``/imu`` at the OXTS rate (10 Hz): angular rate (wx, wy, wz) and acceleration (ax, ay, az), the
  OXTS *body-frame* fields. The (wf, wl, wu) / (af, al, au) fields are in the heading-aligned
  level frame, not the body frame: on this clip ``ay - al`` equals ``g sin(roll)`` to 0.007 m/s^2
  RMS and ``ax - af`` equals ``-g sin(pitch)`` to 0.007 m/s^2 RMS, which is the gravity projection
  that only the body frame sees. Both include the reaction to gravity (+9.8 on z).
* ``/gnss/fix``: the OXTS lat/lon/alt (an INS solution, far better than a GNSS receiver) plus
  seeded Gaussian noise of ``gnss_sigma_m`` (horizontal, per axis) and twice that vertically, with
  that covariance (DIAGONAL_KNOWN). The metadata says so. Lever arm 0: OXTS reports its own position.
* ``/camera/image/compressed`` (JPEG) or ``/camera/image_raw`` (mono8, lossless) and
  ``/camera/camera_info`` from P0 (rectified: no distortion).
* ``/tf_static``: base_link -> camera = inv(T_cam0_velo T_velo_imu); base_link -> gnss = 0.
* ``/ground_truth/odom``: T_enu_imu(i) = T_enu_imu(0) T_imu_cam0 T_world_cam0(i) T_cam0_imu, where
  T_enu_imu(0) is the OXTS pose of frame 0 (ENU origin = OXTS position of frame 0; rotation
  Rz(yaw) Ry(pitch) Rx(roll) as in the KITTI devkit, yaw 0 = east).
Times: OXTS stamps from ``oxts/timestamps.txt`` (UTC); camera stamps = first OXTS stamp + times.txt.
"""

from __future__ import annotations

import datetime as dt
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pymap3d as pm
from scipy.spatial.transform import Rotation

from gvio.app.datasets.report import ImportReport, file_digest
from gvio.app.errors import UserError
from gvio.app.logio.writer import LogWriter
from gvio.estimator.types import CameraIntrinsics, CovarianceType, GnssFix, GnssStatus, GroundTruthPose, ImuSample

#: KITTI devkit calibration for sequences 04-10 (quoted in ../shared/data/README.md)
VELO_TO_CAM0_04_10 = np.array(
    [
        -1.857739385241e-03,
        -9.999659513510e-01,
        -8.039975204516e-03,
        -4.784029760483e-03,
        -6.481465826011e-03,
        8.051860151134e-03,
        -9.999466081774e-01,
        -7.337429464231e-02,
        9.999773098287e-01,
        -1.805528627661e-03,
        -6.496203536139e-03,
        -3.339968064433e-01,
    ]
).reshape(3, 4)
IMU_TO_VELO_R = np.array(
    [
        [9.999976e-01, 7.553071e-04, -2.035826e-03],
        [-7.854027e-04, 9.998898e-01, -1.482298e-02],
        [2.024406e-03, 1.482454e-02, 9.998881e-01],
    ]
)
IMU_TO_VELO_T = np.array([-8.086759e-01, 3.195559e-01, -7.997231e-01])

# OXTS field indices (oxts/dataformat.txt)
LAT, LON, ALT, ROLL, PITCH, YAW = 0, 1, 2, 3, 4, 5
AX, AY, AZ = 11, 12, 13
WX, WY, WZ = 17, 18, 19
N_FIELDS = 30


def _h(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


@dataclass
class KittiClip:
    """The parsed clip."""

    images: list[Path]
    cam_t_s: np.ndarray  # times.txt
    poses_world_cam0: np.ndarray  # (n, 4, 4)
    P0: np.ndarray  # 3x4
    image_size: tuple[int, int]  # width, height
    oxts: np.ndarray  # (m, 30)
    oxts_t_ns: np.ndarray  # (m,) UTC ns


def _read_matrix_rows(path: Path, cols: int) -> np.ndarray:
    try:
        rows = [r.split() for r in path.read_text().splitlines() if r.strip()]
        a = np.array([[float(x) for x in r[-cols:]] for r in rows])
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: cannot be read as rows of {cols} numbers ({e})") from None
    if a.ndim != 2 or a.shape[1] != cols:
        raise UserError(f"{path}: expected {cols} numbers per row")
    return a


def _parse_stamp(line: str, path: Path, i: int) -> int:
    s = line.strip()
    try:
        date, frac = (s.split(".") + ["0"])[:2]
        base = dt.datetime.strptime(date, "%Y-%m-%d %H:%M:%S").replace(tzinfo=dt.UTC)
    except ValueError:
        raise UserError(f"{path} line {i + 1}: bad time stamp {s!r}") from None
    ns = int((frac + "000000000")[:9])
    return int(base.timestamp()) * 1_000_000_000 + ns


def load_clip(d: str | Path) -> KittiClip:
    d = Path(d)
    images = sorted((d / "image_0").glob("*.png"))
    if not images:
        raise UserError(f"{d}: no image_0/*.png: not a KITTI odometry clip")
    for name in ("times.txt", "poses_gt_cam0.txt", "oxts/timestamps.txt"):
        if not (d / name).exists():
            raise UserError(f"{d}: {name} is missing")
    cam_t = _read_matrix_rows(d / "times.txt", 1)[:, 0]
    poses = _read_matrix_rows(d / "poses_gt_cam0.txt", 12)
    calib = d / "calib_odometry_P0_P1.txt"
    if not calib.exists():
        calib = d / "calib.txt"
    if not calib.exists():
        raise UserError(f"{d}: no calib_odometry_P0_P1.txt or calib.txt (camera projection matrices)")
    P0 = _read_matrix_rows(calib, 12)[0].reshape(3, 4)
    files = sorted((d / "oxts" / "data").glob("*.txt"))
    oxts = np.array([_read_matrix_rows(f, N_FIELDS)[0] for f in files]) if files else np.zeros((0, N_FIELDS))
    lines = [ln for ln in (d / "oxts" / "timestamps.txt").read_text().splitlines() if ln.strip()]
    oxts_t = np.array([_parse_stamp(ln, d / "oxts/timestamps.txt", i) for i, ln in enumerate(lines)], dtype=np.int64)
    n = len(images)
    if not (len(cam_t) == n == len(poses)):
        raise UserError(f"{d}: {n} images, {len(cam_t)} times, {len(poses)} poses: they must match")
    if len(oxts) != len(oxts_t) or len(oxts) < 2:
        raise UserError(f"{d}: {len(oxts)} OXTS records and {len(oxts_t)} OXTS stamps")
    img = cv2.imread(str(images[0]), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise UserError(f"{images[0]}: cannot be read as an image")
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :] = poses.reshape(n, 3, 4)
    return KittiClip(images, cam_t, T, P0, (img.shape[1], img.shape[0]), oxts, oxts_t)


def T_cam0_imu(
    velo_to_cam0: np.ndarray = VELO_TO_CAM0_04_10,
    R_velo_imu: np.ndarray = IMU_TO_VELO_R,
    t_velo_imu: np.ndarray = IMU_TO_VELO_T,
) -> np.ndarray:
    """imu -> velodyne -> cam0."""
    T_cv = np.eye(4)
    T_cv[:3, :] = velo_to_cam0
    return T_cv @ _h(R_velo_imu, t_velo_imu)


def oxts_R_enu_imu(rec: np.ndarray) -> np.ndarray:
    """KITTI devkit convertOxtsToPose rotation: Rz(yaw) Ry(pitch) Rx(roll); yaw 0 = east."""
    return Rotation.from_euler("ZYX", [rec[YAW], rec[PITCH], rec[ROLL]]).as_matrix()


def ground_truth_enu(clip: KittiClip, T_ci: np.ndarray) -> tuple[tuple[float, float, float], np.ndarray]:
    """ENU origin (OXTS frame 0) and T_enu_imu for every camera frame."""
    o = clip.oxts[0]
    origin = (float(o[LAT]), float(o[LON]), float(o[ALT]))
    T_enu_imu0 = _h(oxts_R_enu_imu(o), np.zeros(3))
    T_ic = np.linalg.inv(T_ci)
    T_w0 = clip.poses_world_cam0[0]
    out = np.array([T_enu_imu0 @ T_ic @ np.linalg.inv(T_w0) @ Tw @ T_ci for Tw in clip.poses_world_cam0])
    return origin, out


def path_lengths(clip: KittiClip, T_ci: np.ndarray | None = None) -> dict[str, float]:
    """Horizontal path length of the OXTS track (pymap3d ENU) and of the ground truth."""
    T_ci = T_cam0_imu() if T_ci is None else T_ci
    origin, T = ground_truth_enu(clip, T_ci)
    e, n, _u = pm.geodetic2enu(clip.oxts[:, LAT], clip.oxts[:, LON], clip.oxts[:, ALT], *origin)
    ox = np.hypot(np.diff(e), np.diff(n)).sum()
    gt = np.linalg.norm(np.diff(T[:, :2, 3], axis=0), axis=1).sum()
    # the ground truth in its own cam0 frame: horizontal = the x-z plane
    cam = np.hypot(np.diff(clip.poses_world_cam0[:, 0, 3]), np.diff(clip.poses_world_cam0[:, 2, 3])).sum()
    return {"oxts_horizontal_path_m": float(ox), "gt_horizontal_path_m": float(gt), "gt_cam0_xz_path_m": float(cam)}


def convert(
    src: str | Path,
    out: str | Path,
    *,
    seed: int = 0,
    gnss_sigma_m: float | None = None,
    gnss_outages_s: list[tuple[float, float]] | None = None,
    jpeg_quality: int = 90,
    raw_images: bool = False,
    command: str = "",
    progress: bool = True,
) -> ImportReport:
    """Writes the clip at ``src`` as a gvio log at ``out``.

    ``gnss_outages_s``: intervals (s after the first OXTS stamp) in which no fix is written.
    """
    src, out = Path(src), Path(out)
    clip = load_clip(src)
    report = ImportReport(src, out)
    sigma_h = 1.0 if gnss_sigma_m is None else float(gnss_sigma_m)
    if not (np.isfinite(sigma_h) and sigma_h >= 0):
        raise UserError(f"--gnss-sigma-m {gnss_sigma_m}: must be a finite number >= 0")
    sigma_v = 2.0 * sigma_h
    T_ci = T_cam0_imu()
    T_body_cam = np.linalg.inv(T_ci)
    origin, T_enu_imu = ground_truth_enu(clip, T_ci)
    t0 = int(clip.oxts_t_ns[0])
    cam_ns = t0 + np.round(clip.cam_t_s * 1e9).astype(np.int64)
    fx, fy, cx, cy = clip.P0[0, 0], clip.P0[1, 1], clip.P0[0, 2], clip.P0[1, 2]
    intr = CameraIntrinsics(clip.image_size[0], clip.image_size[1], float(fx), float(fy), float(cx), float(cy))
    rng = np.random.default_rng(seed)
    # noise in ENU metres, applied through pymap3d
    noise = rng.normal(0.0, 1.0, size=(len(clip.oxts), 3)) * np.array([sigma_h, sigma_h, sigma_v])
    e, n, u = pm.geodetic2enu(clip.oxts[:, LAT], clip.oxts[:, LON], clip.oxts[:, ALT], *origin)
    lat, lon, alt = pm.enu2geodetic(e + noise[:, 0], n + noise[:, 1], u + noise[:, 2], *origin)
    cov = np.diag([sigma_h**2, sigma_h**2, sigma_v**2])
    # ground-truth velocity by central differences of the positions
    p = T_enu_imu[:, :3, 3]
    tc = cam_ns * 1e-9
    v = np.gradient(p, tc, axis=0) if len(tc) > 1 else np.zeros_like(p)
    outages = [(t0 + int(round(a * 1e9)), t0 + int(round(b * 1e9))) for a, b in (gnss_outages_s or [])]
    for a, b in outages:
        if not b > a:
            raise UserError(
                f"--gnss-outage: an interval must end after it starts ({(a - t0) * 1e-9}:{(b - t0) * 1e-9})"
            )
    items: list[tuple[int, int, str, object]] = []
    for i, rec in enumerate(clip.oxts):
        t = int(clip.oxts_t_ns[i])
        items.append((t, 0, "imu", ImuSample(t, rec[[WX, WY, WZ]].astype(float), rec[[AX, AY, AZ]].astype(float))))
        if any(a <= t < b for a, b in outages):
            report.skipped["fixes left out (scripted GNSS outage)"] += 1
            continue
        items.append(
            (
                t,
                1,
                "gnss",
                GnssFix(
                    t,
                    float(lat[i]),
                    float(lon[i]),
                    float(alt[i]),
                    cov,
                    int(GnssStatus.FIX),
                    int(CovarianceType.DIAGONAL_KNOWN),
                ),
            )
        )
    for i, path in enumerate(clip.images):
        t = int(cam_ns[i])
        items.append((t, 2, "image", path))
        items.append((t, 3, "gt", GroundTruthPose(t, T_enu_imu[i], v[i], None)))
    items.sort(key=lambda x: (x[0], x[1]))
    figures = path_lengths(clip, T_ci)
    md = {
        "source": f"KITTI clip {src.name}",
        "source_sha256": file_digest(src),
        "import_command": command,
        "importer": "gvio import --format kitti (app/datasets/kitti.py)",
        "enu_origin_lat_deg": origin[0],
        "enu_origin_lon_deg": origin[1],
        "enu_origin_alt_m": origin[2],
        "enu_origin_note": "OXTS position of the first frame",
        "imu_note": "OXTS RT3003 body-frame fields wx,wy,wz and ax,ay,az (FLU) at 10 Hz; "
        "noise unknown (defaults apply)",
        "gnss_note": (
            f"OXTS INS position plus seeded Gaussian noise (numpy default_rng({seed})): sigma {sigma_h} m east/north, "
            f"{sigma_v} m up, covariance written as such; not a real GNSS receiver"
        ),
        "gnss_noise_seed": seed,
        "gnss_noise_sigma_h_m": sigma_h,
        "gnss_noise_sigma_v_m": sigma_v,
        "gnss_outage_intervals": json.dumps([[a, b] for a, b in outages], separators=(",", ":")),
        "lever_arm_note": "0: the OXTS unit reports its own (IMU) position",
        "camera_note": "image_0 (left grey, rectified), intrinsics from calib_odometry_P0_P1.txt P0, no distortion",
        "extrinsics_note": "T_body_camera = inv(T_cam0_velo T_velo_imu), KITTI devkit values for sequences 04-10",
        "ground_truth_note": "poses_gt_cam0.txt mapped to ENU through the OXTS pose of frame 0 and T_cam0_imu",
        "time_note": "OXTS stamps from oxts/timestamps.txt (UTC); camera = first OXTS stamp + times.txt",
        "oxts_horizontal_path_m": round(figures["oxts_horizontal_path_m"], 3),
        "gt_horizontal_path_m": round(figures["gt_horizontal_path_m"], 3),
    }
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(items), unit="msg", desc=f"kitti {src.name}", file=sys.stderr, leave=False)
    with LogWriter(out) as w:
        w.add_metadata(md)
        first = items[0][0]
        w.write_tf_static(first, T_body_cam, np.zeros(3))
        w.write_camera_info(first, intr)
        report.written["/tf_static"] += 1
        report.written["/camera/camera_info"] += 1
        for t, _o, kind, m in items:
            if kind == "imu":
                w.write_imu(m)  # type: ignore[arg-type]
                report.written["/imu"] += 1
            elif kind == "gnss":
                w.write_gnss(m)  # type: ignore[arg-type]
                report.written["/gnss/fix"] += 1
            elif kind == "gt":
                w.write_ground_truth(m)  # type: ignore[arg-type]
                report.written["/ground_truth/odom"] += 1
            else:
                img = cv2.imread(str(m), cv2.IMREAD_GRAYSCALE)
                if img is None:
                    report.skipped[f"{m}: unreadable image"] += 1
                    continue
                if raw_images:
                    w.write_image_raw(t, img)
                    report.written["/camera/image_raw"] += 1
                else:
                    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
                    if not ok:
                        report.skipped[f"{m}: JPEG encoding failed"] += 1
                        continue
                    w.write_image_jpeg(t, buf.tobytes())
                    report.written["/camera/image/compressed"] += 1
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    report.figures.update(figures)
    report.figures["camera_fx_px"] = float(fx)
    return report
