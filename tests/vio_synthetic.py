"""Synthetic visual-inertial data for the VIO back-end tests (closed-form vehicle motion).

A body follows a smooth closed-form drive (speed varying, gentle turns, small pitch/roll);
IMU samples are its exact angular velocity and specific force (plus optional white noise and
constant biases); 3-D points on both sides of the road are projected through a pinhole camera
mounted looking forward to give ``TrackedFrame``-like observations with pixel noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from gvio.estimator.types import NS_PER_S, Calibration, CameraIntrinsics, ImuNoise, ImuSample
from gvio.estimator.vio.frontend import TrackedFrame

#: camera optical axes in the body (x fwd, y left, z up): z_cam = x_body, x_cam = -y_body
R_BODY_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
G = 9.80665
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(64)


def rotz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def roty(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rotx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


@dataclass
class Drive:
    """Closed-form trajectory: stationary for ``t_static_s``, then a drive with varying speed."""

    t_static_s: float = 0.0
    speed_mps: float = 8.0
    turn_radps: float = 0.12
    wobble: float = 0.2  # relative speed oscillation amplitude
    wobble_radps: float = 0.5  # and its angular frequency

    def _s(self, t: float) -> float:
        """Arc length: smooth start (cosine ramp over 3 s), then speed with a +-20% wobble."""
        tau = max(t - self.t_static_s, 0.0)
        ramp = 3.0
        if tau < ramp:
            # integral of v * (1 - cos(pi tau / ramp)) / 2
            return self.speed_mps * 0.5 * (tau - ramp / np.pi * np.sin(np.pi * tau / ramp))
        base = self.speed_mps * 0.5 * ramp
        u = tau - ramp
        w = self.wobble_radps
        return base + self.speed_mps * (u + self.wobble / w * (1 - np.cos(w * u)))

    def position(self, t: float) -> np.ndarray:
        s = self._s(t)
        # Heading as a function of arc length: gentle S-curves.
        return self._integrate_xy(s)

    def _integrate_xy(self, s: float) -> np.ndarray:
        # x, y from heading(s) by Gauss-Legendre quadrature (smooth, exact enough).
        if s <= 0:
            return np.array([0.0, 0.0, 0.0])
        nodes, weights = _GL_NODES, _GL_WEIGHTS
        n_seg = max(1, int(np.ceil(s / 20.0)))
        x = y = 0.0
        edges = np.linspace(0.0, s, n_seg + 1)
        for a, b in zip(edges[:-1], edges[1:]):
            ss = 0.5 * (b - a) * nodes + 0.5 * (a + b)
            h = self._heading_vec(ss)
            x += 0.5 * (b - a) * float(np.sum(weights * np.cos(h)))
            y += 0.5 * (b - a) * float(np.sum(weights * np.sin(h)))
        z = 0.5 * np.sin(0.02 * s)
        return np.array([x, y, z])

    def _heading_vec(self, s: np.ndarray) -> np.ndarray:
        return 0.6 * np.sin(self.turn_radps * s / 8.0)

    def rotation(self, t: float) -> np.ndarray:
        s = self._s(t)
        yaw = float(self._heading_vec(np.array([s]))[0])
        tau = max(t - self.t_static_s, 0.0)
        wob = 1.0 - np.exp(-tau * tau)  # no body wobble while standing still
        pitch = -np.arctan(0.5 * 0.02 * np.cos(0.02 * s)) + 0.01 * wob * np.sin(0.9 * tau)
        roll = 0.01 * wob * np.sin(1.3 * tau)
        return rotz(yaw) @ roty(pitch) @ rotx(roll)

    def pose(self, t: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.rotation(t)
        T[:3, 3] = self.position(t)
        return T

    def velocity(self, t: float, h: float = 1e-4) -> np.ndarray:
        return (self.position(t + h) - self.position(t - h)) / (2 * h)

    def imu(self, t: float, h: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
        """(gyro_radps, accel_mps2) exact at time t (body frame)."""
        R = self.rotation(t)
        w = np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(self.rotation(t - h).T @ self.rotation(t + h)))) / (2 * h)
        a = (self.position(t + h) - 2 * self.position(t) + self.position(t - h)) / (h * h)
        f = R.T @ (a - np.array([0.0, 0.0, -G]))
        return w, f


def make_calibration(rate_hz: float = 100.0) -> Calibration:
    cam = CameraIntrinsics(width_px=800, height_px=600, fx_px=400.0, fy_px=400.0, cx_px=400.0, cy_px=300.0)
    T = np.eye(4)
    T[:3, :3] = R_BODY_CAM
    T[:3, 3] = [1.5, 0.0, 1.2]
    return Calibration(
        T_body_camera=T,
        camera=cam,
        imu_noise=ImuNoise(1e-3, 1e-2, 1e-4, 1e-3),
        imu_rate_hz=rate_hz,
        gravity_mps2=G,
    )


def make_landmarks(drive: Drive, t_end_s: float, seed: int = 0, spacing_m: float = 1.2) -> np.ndarray:
    """Points on 'facades' 6-16 m left and right of the path, heights -1..8 m."""
    rng = np.random.default_rng(seed)
    pts = []
    ts = np.arange(0.0, t_end_s + 6.0, 0.05)
    last = None
    for t in ts:
        p = drive.position(t)
        if last is not None and np.linalg.norm(p - last) < spacing_m:
            continue
        last = p
        R = drive.rotation(t)
        for side in (-1.0, 1.0):
            for _ in range(3):
                off = np.array([rng.uniform(-2, 2), side * rng.uniform(6.0, 16.0), rng.uniform(-1.0, 8.0)])
                pts.append(p + R @ off)
    # Some points far ahead so that a standing vehicle still sees features.
    for _ in range(200):
        pts.append(np.array([rng.uniform(20, 60), rng.uniform(-25, 25), rng.uniform(-1, 10)]))
    return np.array(pts)


def simulate(
    duration_s: float = 12.0,
    camera_hz: float = 20.0,
    imu_hz: float = 100.0,
    pixel_sigma: float = 0.5,
    gyro_bias=(0.003, -0.002, 0.004),
    accel_bias=(0.05, -0.04, 0.03),
    imu_noise: bool = True,
    seed: int = 0,
    drive: Drive | None = None,
    max_features: int = 150,
    keyframe_parallax_px: float = 10.0,
):
    """Returns (calibration, imu_samples, tracked_frames, truth) with truth[t_ns] = (T_w_b, v_w)."""
    drive = drive or Drive()
    calib = make_calibration(imu_hz)
    rng = np.random.default_rng(seed + 1)
    cam = calib.camera
    R_bc = calib.T_body_camera[:3, :3]
    p_bc = calib.T_body_camera[:3, 3]
    pts = make_landmarks(drive, duration_s, seed)
    track_offset = np.random.default_rng(seed + 2).standard_normal((pts.shape[0], 2))
    n_imu = int(duration_s * imu_hz) + 1
    imu = []
    sg = calib.imu_noise.gyro_noise_density_radps_rthz * np.sqrt(imu_hz) if imu_noise else 0.0
    sa = calib.imu_noise.accel_noise_density_mps2_rthz * np.sqrt(imu_hz) if imu_noise else 0.0
    bg = np.asarray(gyro_bias, float)
    ba = np.asarray(accel_bias, float)
    for k in range(n_imu):
        t = k / imu_hz
        w, f = drive.imu(t)
        imu.append(
            ImuSample(
                int(round(t * NS_PER_S)),
                w + bg + sg * rng.standard_normal(3),
                f + ba + sa * rng.standard_normal(3),
            )
        )
    frames = []
    truth = {}
    ages: dict[int, int] = {}
    last_kf: dict[int, np.ndarray] | None = None
    n_cam = int(duration_s * camera_hz)
    for k in range(1, n_cam):
        t = k / camera_hz
        t_ns = int(round(t * NS_PER_S))
        T = drive.pose(t)
        truth[t_ns] = (T, drive.velocity(t))
        R_wc = T[:3, :3] @ R_bc
        p_wc = T[:3, :3] @ p_bc + T[:3, 3]
        Xc = (pts - p_wc) @ R_wc  # rows: R_wc^T (X - p)
        z = Xc[:, 2]
        vis = (z > 1.0) & (z < 80.0)
        u = cam.fx_px * Xc[:, 0] / np.where(vis, z, 1) + cam.cx_px
        v = cam.fy_px * Xc[:, 1] / np.where(vis, z, 1) + cam.cy_px
        vis &= (u > 5) & (u < cam.width_px - 5) & (v > 5) & (v < cam.height_px - 5)
        idx = np.nonzero(vis)[0]
        # Keep the tracked ones first (as a tracker would), then the nearest new ones.
        old = [i for i in idx if i in ages]
        new = sorted((i for i in idx if i not in ages), key=lambda i: z[i])
        keep = sorted((old + new)[:max_features])
        ages = {i: ages.get(i, 0) + 1 for i in keep}
        # Tracking error: a per-track offset (KLT errors are correlated in time) + jitter.
        uvn = (
            np.stack([u[keep], v[keep]], axis=1)
            + 0.8 * pixel_sigma * track_offset[keep]
            + 0.6 * pixel_sigma * rng.standard_normal((len(keep), 2))
        )
        xy = np.stack([(uvn[:, 0] - cam.cx_px) / cam.fx_px, (uvn[:, 1] - cam.cy_px) / cam.fy_px], axis=1)
        cur = {int(i): xy[j] for j, i in enumerate(keep)}
        common = [i for i in cur if last_kf is not None and i in last_kf]
        parallax = float(np.mean([np.linalg.norm(cur[i] - last_kf[i]) for i in common])) * 460.0 if common else 0.0
        is_kf = last_kf is None or parallax >= keyframe_parallax_px or len(old) < 40
        if is_kf:
            last_kf = cur
        frames.append(
            TrackedFrame(
                t_ns=t_ns,
                ids=np.asarray(keep, dtype=np.int64),
                uv_px=uvn,
                xy_norm=xy,
                ages=np.array([ages[i] for i in keep]),
                n_tracked=len(old),
                n_new=len(keep) - len(old),
                ransac_inlier_ratio=1.0,
                mean_parallax_px=parallax,
                is_keyframe=is_kf,
                status="ok",
                frame_index=k,
            )
        )
    return calib, imu, frames, truth, drive


@dataclass
class StopDrive(Drive):
    """``Drive`` with a stop: from ``t_stop_s`` the clock of the drive slows to a halt over
    ``ramp_s`` (cosine), stands for ``hold_s``, and speeds up again over ``ramp_s``."""

    t_stop_s: float = 9.0
    ramp_s: float = 2.0
    hold_s: float = 3.0

    def _warp(self, t: float) -> float:
        a, r, h = self.t_stop_s, self.ramp_s, self.hold_s
        if t <= a:
            return t
        u = min(t - a, r)
        w = a + 0.5 * (u + r / np.pi * np.sin(np.pi * u / r))  # d/dt: (1 + cos) / 2, 1 -> 0
        if t <= a + r + h:
            return w
        u = min(t - a - r - h, r)
        w += 0.5 * (u - r / np.pi * np.sin(np.pi * u / r))  # (1 - cos) / 2, 0 -> 1
        return w + max(t - a - 2 * r - h, 0.0)

    def position(self, t: float) -> np.ndarray:
        return super().position(self._warp(t))

    def rotation(self, t: float) -> np.ndarray:
        return super().rotation(self._warp(t))
