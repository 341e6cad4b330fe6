"""Synthetic drives for the global-estimator tests: closed-form motion, drifting odometry, noisy fixes.

Helpers (imported by the other ``test_global_*`` files) plus tests of the generator itself.
Nothing here depends on the simulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pymap3d

from gvio.estimator.types import Calibration, GnssFix, GroundTruthPose, OdometrySample

LAT0, LON0, ALT0 = 48.137, 11.575, 520.0
NS = 1_000_000_000


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def T_of(R: np.ndarray, p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


@dataclass
class Drive:
    """Truth (ENU at LAT0/LON0/ALT0), odometry and fixes of one synthetic drive."""

    truth: list[GroundTruthPose]
    odometry: list[OdometrySample]
    fixes: list[GnssFix]
    calibration: Calibration
    corrupted: set[int] = field(default_factory=set)  # indices into fixes

    def truth_at(self, t_ns: int) -> np.ndarray:
        i = min(range(len(self.truth)), key=lambda j: abs(self.truth[j].t_ns - t_ns))
        return self.truth[i].T_enu_body


def yaw_rate_profile(t: float) -> float:
    """A rounded-rectangle loop: 12 s straight, 90 deg left in 6 s, repeat (period 18 s)."""
    ph = t % 18.0
    return (math.pi / 2) / 6.0 if ph >= 12.0 else 0.0


def make_drive(
    duration_s: float = 120.0,
    speed_mps: float = 8.0,
    seed: int = 0,
    odom_hz: float = 20.0,
    gnss_hz: float = 5.0,
    gnss_sigma_m: float = 1.0,
    lever=(0.5, 0.2, 1.2),
    odom_scale: float = 1.01,
    odom_yaw_drift_radps: float = 0.002,
    static_s: float = 0.0,
    yaw_rate=yaw_rate_profile,
    heading0_rad: float = 0.3,
) -> Drive:
    """Deterministic drive from the seed. Odometry: true increments x scale, plus yaw drift and noise,
    expressed in an odometry frame rotated by an arbitrary yaw from ENU."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / odom_hz
    n = int(duration_s * odom_hz) + 1
    p = np.zeros(3)
    yaw = heading0_rad
    truth, odo = [], []
    T_w_enu = T_of(rot_z(-1.1), [5.0, -3.0, 0.0])  # odometry frame {W} vs ENU at the first pose
    T_odom = None
    T_prev_true = None
    odo_yaw_err = 0.0
    for i in range(n):
        t = i * dt
        if i > 0:
            v = 0.0 if t < static_s else speed_mps
            w = 0.0 if t < static_s else yaw_rate(t - static_s)
            yaw += w * dt
            p = p + v * dt * np.array([math.cos(yaw), math.sin(yaw), 0.0])
        T_true = T_of(rot_z(yaw), p)
        t_ns = int(round(t * NS))
        truth.append(GroundTruthPose(t_ns, T_true))
        if T_odom is None:
            T_odom = T_w_enu @ T_true
        else:
            d = np.linalg.inv(T_prev_true) @ T_true
            moving = np.linalg.norm(d[:3, 3]) > 1e-6
            odo_yaw_err = odom_yaw_drift_radps * dt + (rng.normal(0, 2e-4) if moving else 0.0)
            d_noisy = T_of(
                rot_z(odo_yaw_err) @ d[:3, :3],
                d[:3, 3] * odom_scale + (rng.normal(0, 0.005, 3) * np.array([1, 1, 0.2]) if moving else 0.0),
            )
            T_odom = T_odom @ d_noisy
        T_prev_true = T_true
        odo.append(OdometrySample(t_ns, T_odom.copy(), 0))
    lever = np.asarray(lever, dtype=float)
    fixes = []
    k = 0
    step = int(round(odom_hz / gnss_hz))
    for i in range(0, n, step):
        T = truth[i].T_enu_body
        ant = T[:3, :3] @ lever + T[:3, 3]
        noise = rng.normal(0, 1, 3) * np.array([gnss_sigma_m, gnss_sigma_m, 1.5 * gnss_sigma_m])
        e, nn, u = ant + noise
        lat, lon, alt = pymap3d.enu2geodetic(e, nn, u, LAT0, LON0, ALT0)
        cov = np.diag([gnss_sigma_m**2, gnss_sigma_m**2, (1.5 * gnss_sigma_m) ** 2])
        fixes.append(GnssFix(truth[i].t_ns + int(3e6), float(lat), float(lon), float(alt), cov))  # 3 ms off-grid
        k += 1
    return Drive(truth, odo, fixes, Calibration(p_body_gnss_m=lever))


def truth_in_estimator_enu(drive: Drive, origin_lla) -> dict[int, np.ndarray]:
    """Truth positions re-expressed in the estimator's ENU (origin at its first fix), via pymap3d."""
    out = {}
    for g in drive.truth:
        e, n, u = g.T_enu_body[:3, 3]
        lat, lon, alt = pymap3d.enu2geodetic(e, n, u, LAT0, LON0, ALT0)
        out[g.t_ns] = np.array(pymap3d.geodetic2enu(lat, lon, alt, *origin_lla))
    return out


def position_errors(poses, truth_enu: dict[int, np.ndarray], horizontal: bool = True) -> np.ndarray:
    """Errors of (t_ns, T) or GlobalPose lists at the truth stamps they share."""
    errs = []
    for item in poses:
        t, T = (item.t_ns, item.T_enu_body) if hasattr(item, "t_ns") else item
        g = truth_enu.get(t)
        if g is None:
            continue
        d = T[:3, 3] - g
        errs.append(np.linalg.norm(d[:2]) if horizontal else np.linalg.norm(d))
    return np.asarray(errs)


def replace_fix(fix: GnssFix, **kw) -> GnssFix:
    d = {s: getattr(fix, s) for s in GnssFix.__slots__}
    d.update(kw)
    return GnssFix(**d)


def shift_fix(fix: GnssFix, d_enu) -> GnssFix:
    e, n, u = pymap3d.geodetic2enu(fix.lat_deg, fix.lon_deg, fix.alt_m, LAT0, LON0, ALT0)
    lat, lon, alt = pymap3d.enu2geodetic(e + d_enu[0], n + d_enu[1], u + d_enu[2], LAT0, LON0, ALT0)
    return replace_fix(fix, lat_deg=float(lat), lon_deg=float(lon), alt_m=float(alt))


# ------------------------------------------------------------------ tests of the generator
def per_fix(decisions) -> list:
    """One decision per fix from a decision history: a revision (``revises_t_ns``) replaces the
    decision of the fix it names."""
    out, at = [], {}
    for d in decisions:
        if d.revises_t_ns is None:
            at[d.t_ns] = len(out)
            out.append(d)
        else:
            out[at[d.revises_t_ns]] = d
    return out


def test_drive_is_a_closed_loop_with_drifting_odometry():
    d = make_drive(duration_s=72.0, seed=1)
    p_end = d.truth[-1].T_enu_body[:3, 3]
    # four sides of 12 s at 8 m/s plus four quarter turns: back near the start
    assert np.linalg.norm(p_end[:2]) < 25.0
    path = sum(
        np.linalg.norm(d.truth[i].T_enu_body[:3, 3] - d.truth[i - 1].T_enu_body[:3, 3]) for i in range(1, len(d.truth))
    )
    assert abs(path - 72.0 * 8.0) < 1.0
    o_path = sum(
        np.linalg.norm(d.odometry[i].T_odom_body[:3, 3] - d.odometry[i - 1].T_odom_body[:3, 3])
        for i in range(1, len(d.odometry))
    )
    assert 1.005 < o_path / path < 1.02  # the 1 % scale error
    assert len(d.fixes) == 72 * 5 + 1


def test_drive_is_deterministic():
    a, b = make_drive(duration_s=10, seed=3), make_drive(duration_s=10, seed=3)
    assert all(x.lat_deg == y.lat_deg for x, y in zip(a.fixes, b.fixes))
    assert np.array_equal(a.odometry[-1].T_odom_body, b.odometry[-1].T_odom_body)
