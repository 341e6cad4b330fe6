"""Vehicle motion: a speed profile along a ``Route`` and the resulting smooth 6-DoF trajectory.

Speed planning: a speed limit along the path (per-leg cruise speed, lateral-acceleration limit in
curves, zero at stops), forward/backward passes with acceleration and braking limits (constant
acceleration per 0.25 m cell, so times follow exactly), dwell times at stops, then a Hann-window
smoothing of the speed in time (C2 speed; a stop stays an exact stop in its interior).

Trajectory: positions and ZYX Euler angles (yaw along the path tangent, pitch from the road grade,
roll from the road's cross slope plus body roll proportional to the lateral acceleration) are
sampled at 50 Hz and interpolated with quintic splines in time (C4). Everything the sensors see
comes from these splines and their analytic derivatives: angular velocity from the Euler rates,
specific force ``f_body = R_world_body^T (a_world - g_world)`` with ``g_world = (0, 0, -g)``.
Velocity is along body x by construction (no side slip): yaw is the path heading and pitch its
grade.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import make_interp_spline

from gvio.app.sim.route import Route


@dataclass(frozen=True, slots=True)
class Stop:
    """A stop (traffic light) on leg ``leg`` at ``fraction`` of its straight part."""

    leg: int
    fraction: float = 0.85
    dwell_s: float = 8.0


@dataclass(frozen=True, slots=True)
class DrivingStyle:
    v_cruise_mps: float = 13.0
    speed_variation: float = 0.2  # each leg's cruise speed is v_cruise * U(1 - variation, 1)
    a_accel_mps2: float = 1.5
    a_brake_mps2: float = 2.5
    a_lat_max_mps2: float = 2.5
    v_max_mps: float = 14.5
    stationary_start_s: float = 4.0
    stationary_end_s: float = 3.0
    smoothing_s: float = 1.0
    imu_height_m: float = 0.5
    roll_per_lat_accel_rad: float = 0.008  # body roll per m/s^2 of lateral acceleration


@dataclass
class SpeedProfile:
    """Arc length and speed on a uniform time grid (``dt_s``), plus event times."""

    dt_s: float
    s_m: np.ndarray
    v_mps: np.ndarray
    stop_times_s: list[tuple[float, float]] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return (len(self.s_m) - 1) * self.dt_s

    def time_at_s(self, s: float) -> float:
        """First time the vehicle reaches arc length ``s``."""
        i = int(np.searchsorted(self.s_m, s, side="left"))
        i = min(max(i, 1), len(self.s_m) - 1)
        s0, s1 = self.s_m[i - 1], self.s_m[i]
        f = 0.0 if s1 <= s0 else (s - s0) / (s1 - s0)
        return (i - 1 + min(max(f, 0.0), 1.0)) * self.dt_s


def plan_speed(
    route: Route,
    style: DrivingStyle,
    stops: tuple[Stop, ...],
    rng: np.random.Generator,
    dt_s: float = 0.01,
    ds_m: float = 0.25,
) -> SpeedProfile:
    """Speed profile over the whole route (see module docstring)."""
    n = int(np.ceil(route.length_m / ds_m)) + 1
    s = np.linspace(0.0, route.length_m, n)
    ds = s[1] - s[0]
    # cruise speed per leg (turns take the lower speed of their two legs)
    leg_v = style.v_cruise_mps * rng.uniform(1.0 - style.speed_variation, 1.0, size=len(route.legs))
    vcap = np.full(n, style.v_cruise_mps)
    for k, (a, b) in enumerate(route.legs):
        nxt = leg_v[k + 1] if k + 1 < len(leg_v) else leg_v[k]
        vcap[s >= a] = leg_v[k]  # the leg itself
        vcap[s > b] = min(leg_v[k], nxt)  # the turn after it (overwritten by the next leg)
    vcap = np.minimum(vcap, style.v_max_mps)
    # curvature limit (max |kappa| over each cell and its neighbours)
    kap = np.abs(route.curvature(s))
    kap = np.maximum.reduce([kap, np.roll(kap, 1), np.roll(kap, -1)])
    alat = np.full(n, style.a_lat_max_mps2)
    brake = np.full(n, style.a_brake_mps2)
    stop_idx: dict[int, float] = {}
    for s0, s1, m in route.manoeuvres:
        alat[(s >= s0 - 1.0) & (s <= s1 + 1.0)] = m.a_lat_max_mps2
        s_stop = min(s1 + 25.0, route.length_m)
        brake[(s >= s1) & (s <= s_stop)] = m.brake_mps2
        stop_idx[int(round(s_stop / ds))] = m.stop_s
    with np.errstate(divide="ignore"):
        vcurve = np.sqrt(alat / np.where(kap > 1e-9, kap, 1e-9))
    vlim = np.minimum(vcap, vcurve)
    for st in stops:
        a, b = route.legs[st.leg]
        stop_idx[int(round((a + st.fraction * (b - a)) / ds))] = st.dwell_s
    for i in stop_idx:
        vlim[i] = 0.0
    vlim[0] = vlim[-1] = 0.0
    v = vlim.copy()
    for i in range(n - 1):  # forward: acceleration limit
        v[i + 1] = min(v[i + 1], np.sqrt(v[i] ** 2 + 2 * style.a_accel_mps2 * ds))
    for i in range(n - 2, -1, -1):  # backward: braking limit
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * brake[i] * ds))
    # times of the grid nodes (constant acceleration per cell), with dwell at stops
    half = 0.5 * style.smoothing_s
    t_knots = [0.0, style.stationary_start_s + half]
    v_knots = [0.0, 0.0]
    t = t_knots[-1]
    stop_times: list[tuple[float, float]] = []
    for i in range(n - 1):
        vm = v[i] + v[i + 1]
        t += 2 * ds / vm if vm > 0 else 0.0
        t_knots.append(t)
        v_knots.append(v[i + 1])
        if (i + 1) in stop_idx:
            stop_times.append((t, t + stop_idx[i + 1]))
            t += stop_idx[i + 1]
            t_knots.append(t)
            v_knots.append(0.0)
    t += style.stationary_end_s + half
    t_knots.append(t)
    v_knots.append(0.0)
    n_t = int(np.floor(t / dt_s)) + 1
    tg = np.arange(n_t) * dt_s
    vg = np.interp(tg, np.asarray(t_knots), np.asarray(v_knots))
    m = max(int(round(style.smoothing_s / dt_s)), 1)
    if m > 1:
        win = np.hanning(m + 2)[1:-1]
        vg = np.convolve(vg, win / win.sum(), mode="same")
    vg = np.maximum(vg, 0.0)
    sg = np.concatenate([[0.0], np.cumsum(0.5 * (vg[1:] + vg[:-1]) * dt_s)])
    sg = np.minimum(sg, route.length_m)
    return SpeedProfile(dt_s=dt_s, s_m=sg, v_mps=vg, stop_times_s=stop_times)


def euler_zyx_to_R(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` (body -> world)."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    R = np.empty(np.shape(yaw) + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


@dataclass
class TrajectoryState:
    """Vehicle state at times ``t_s`` (arrays with a leading time axis)."""

    t_s: np.ndarray
    p_world_m: np.ndarray  # body (IMU) origin in the world/ENU frame
    v_world_mps: np.ndarray
    a_world_mps2: np.ndarray
    euler_zyx_rad: np.ndarray  # (yaw, pitch, roll)
    R_world_body: np.ndarray
    omega_body_radps: np.ndarray
    f_body_mps2: np.ndarray  # specific force

    def T_world_body(self) -> np.ndarray:
        """(n, 4, 4) body poses in the world (ENU) frame."""
        T = np.zeros(self.R_world_body.shape[:-2] + (4, 4))
        T[..., :3, :3] = self.R_world_body
        T[..., :3, 3] = self.p_world_m
        T[..., 3, 3] = 1.0
        return T


class Trajectory:
    """Smooth 6-DoF trajectory (quintic splines in time of position and ZYX Euler angles)."""

    def __init__(self, t_knots_s: np.ndarray, values: np.ndarray, gravity_mps2: float) -> None:
        self._spl = make_interp_spline(t_knots_s, values, k=5)
        self.t_start_s = float(t_knots_s[0])
        self.t_end_s = float(t_knots_s[-1])
        self.gravity_mps2 = float(gravity_mps2)

    @property
    def duration_s(self) -> float:
        return self.t_end_s - self.t_start_s

    @classmethod
    def from_profile(
        cls, route: Route, profile: SpeedProfile, style: DrivingStyle, gravity_mps2: float, knot_dt_s: float = 0.02
    ) -> Trajectory:
        step = max(int(round(knot_dt_s / profile.dt_s)), 1)
        idx = np.arange(0, len(profile.s_m), step)
        if idx[-1] != len(profile.s_m) - 1:
            idx = np.append(idx, len(profile.s_m) - 1)
        t = idx * profile.dt_s
        s = profile.s_m[idx]
        v = profile.v_mps[idx]
        xy = route.position_xy(s)
        psi = route.heading(s)
        kap = route.curvature(s)
        surf = route.surface
        z = surf.height(xy[:, 0], xy[:, 1]) + style.imu_height_m
        gx, gy = surf.gradient(xy[:, 0], xy[:, 1])
        grade = gx * np.cos(psi) + gy * np.sin(psi)
        cross = -gx * np.sin(psi) + gy * np.cos(psi)
        pitch = -np.arctan(grade)
        roll = np.arctan(cross) + style.roll_per_lat_accel_rad * v**2 * kap
        vals = np.column_stack([xy[:, 0], xy[:, 1], z, psi, pitch, roll])
        return cls(t, vals, gravity_mps2)

    def state(self, t_s) -> TrajectoryState:
        """Position, velocity, acceleration, attitude, body rate and specific force at ``t_s`` (s)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        y0 = self._spl(t)
        y1 = self._spl(t, 1)
        y2 = self._spl(t, 2)
        yaw, pitch, roll = y0[:, 3], y0[:, 4], y0[:, 5]
        dyaw, dpitch, droll = y1[:, 3], y1[:, 4], y1[:, 5]
        R = euler_zyx_to_R(yaw, pitch, roll)
        sp, cp = np.sin(pitch), np.cos(pitch)
        sr, cr = np.sin(roll), np.cos(roll)
        omega = np.column_stack([droll - dyaw * sp, dpitch * cr + dyaw * cp * sr, -dpitch * sr + dyaw * cp * cr])
        a = y2[:, :3]
        a_plus_g = a + np.array([0.0, 0.0, self.gravity_mps2])
        f = np.einsum("nji,nj->ni", R, a_plus_g)
        return TrajectoryState(
            t_s=t,
            p_world_m=y0[:, :3],
            v_world_mps=y1[:, :3],
            a_world_mps2=a,
            euler_zyx_rad=y0[:, 3:6],
            R_world_body=R,
            omega_body_radps=omega,
            f_body_mps2=f,
        )
