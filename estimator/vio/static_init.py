"""Stage-1 static initialisation (paper section 3.2.1, Eqs. 10-14, and double-vector R_W^G).

While the vehicle stands still (image parallax below ``initialisation.static_parallax_px`` AND a quiet IMU:
accel/gyro standard deviation over ``initialisation.static_window_s`` within ``initialisation.static_imu_noise_factor``
times the per-sample noise, or a floor, and the window mean not drifting from the period
mean) the stationary IMU samples give:

* Eq. 10, gravity direction in the body: ``Z0 = sum(a_k) / |sum(a_k)|`` (specific force at
  rest points up);
* Eqs. 11-13, ``R_W^B = [X0 Y0 Z0]`` (``R_body_world`` here: its columns are the world axes in
  body coordinates) with ``X0`` the reference vector ``e`` (body x by default, so the body's
  initial yaw in {W} is zero as in VINS-Mono) made orthogonal to ``Z0``, and
  ``Y0 = Z0 x X0``. The paper prints ``Y0 = X0 x Z0``, which would give a left-handed frame;
* Eq. 14, ``b_g = mean(w_k)`` (minus the earth rate where it is known) and
  ``b_a = mean(a_k) - R_W^B g^W`` with the CONFIGURED gravity magnitude. Observability: with
  the body at rest, the accelerometer sees ``R g + b_a``; only the component of ``b_a`` along
  gravity is observable (given |g|); the horizontal components are indistinguishable from a
  tilt and are absorbed into ``Z0`` (tilt error ~ |b_a,h| / g). The estimate therefore has
  ``b_a`` along ``Z0`` only, with the horizontal part's uncertainty from the prior
  ``initialisation.static_accel_bias_prior_mps2`` in the covariance and in ``tilt_sigma_rad``;
* a rough ``R_W^G`` (``R_enu_world``) by double-vector attitude determination (TRIAD:
  gravity up + earth rotation 7.292115e-5 rad/s, whose horizontal part points north) only
  where the gyroscope can sense the earth's rotation: the predicted yaw sigma (white noise
  of the mean over the period, bias random walk and the turn-on bias prior
  ``initialisation.static_gyro_bias_prior_radps``, against ``Omega cos(lat)``) must be below
  ``initialisation.static_max_yaw_sigma_deg`` and the gyro bias must be stable over the period (chunk means
  consistent with the within-chunk noise, chi-square test). Otherwise ``yaw_observable`` is
  False, ``R_enu_world`` is None and the yaw is left to the global estimator.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from gvio.estimator.config import VioConfig
from gvio.estimator.types import NS_PER_S, ImuNoise, ImuSample
from gvio.estimator.vio.frontend import BAD_IMAGE_STATUSES, TrackedFrame

log = logging.getLogger(__name__)

__all__ = [
    "EARTH_RATE_RADPS",
    "StaticInitResult",
    "StaticInitializer",
    "coherent_parallax_px",
    "estimate_static",
    "estimate_static_arrays",
    "rotation_body_world",
]

#: WGS84 earth rotation rate (rad/s)
EARTH_RATE_RADPS = 7.292115e-5
_STABILITY_CHUNKS = 4
_STABILITY_P_MIN = 1.0e-3


@dataclass(frozen=True)
class StaticInitResult:
    """Estimates from one stationary period.

    Frames: ``world`` = {W} (z up along gravity, x = the reference vector's horizontal
    direction, origin at the start); ``body`` = IMU; ``enu`` = {G}.
    Covariances are 3x3 in the body frame.
    """

    t_start_ns: int
    t_end_ns: int
    n_imu_samples: int
    n_frames: int
    duration_s: float
    imu_rate_hz: float
    gravity_dir_body: np.ndarray  # Eq. 10, unit vector "up" in body
    R_body_world: np.ndarray  # Eq. 13, the paper's R_W^B
    gyro_bias_radps: np.ndarray  # Eq. 14 (earth rate removed where known)
    accel_bias_mps2: np.ndarray  # Eq. 14: along gravity only
    gyro_bias_cov: np.ndarray
    accel_bias_cov: np.ndarray
    accel_bias_along_gravity_mps2: float  # |mean accel| - configured g
    accel_bias_along_gravity_sigma_mps2: float
    accel_magnitude_mps2: float
    tilt_sigma_rad: float  # roll/pitch uncertainty (noise + unobservable horizontal accel bias)
    accel_std_mps2: np.ndarray  # per-axis sample std over the period
    gyro_std_radps: np.ndarray
    yaw_observable: bool
    R_enu_world: np.ndarray | None  # rough R_W^G by double-vector attitude determination
    yaw_sigma_rad: float  # predicted yaw sigma of the double-vector solution (inf if none)
    earth_rate_horizontal_radps: float  # measured horizontal rate |w_h| over the period
    latitude_deg: float | None
    gyro_bias_stability_p: float  # chi-square p-value of the chunk-mean test (nan if too few)
    flags: tuple[str, ...]

    @property
    def R_world_body(self) -> np.ndarray:
        return self.R_body_world.T

    @property
    def R_enu_body(self) -> np.ndarray | None:
        return None if self.R_enu_world is None else self.R_enu_world @ self.R_body_world.T

    @property
    def yaw_enu_world_rad(self) -> float | None:
        """Rotation angle about z from {W} to ENU (None when unobservable)."""
        if self.R_enu_world is None:
            return None
        return float(math.atan2(self.R_enu_world[1, 0], self.R_enu_world[0, 0]))


def rotation_body_world(gravity_dir_body: np.ndarray, reference_body: Sequence[float] = (1.0, 0.0, 0.0)) -> np.ndarray:
    """Eqs. 11-13: ``R_W^B = [X0 Y0 Z0]`` from the up direction in body and a reference vector.

    Falls back to body y, then z, as the reference when ``reference_body`` is within ~25 deg of
    the vertical.
    """
    z0 = np.asarray(gravity_dir_body, float)
    z0 = z0 / np.linalg.norm(z0)
    candidates = [np.asarray(reference_body, float), np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])]
    for e in candidates:
        n = np.linalg.norm(e)
        if n == 0:
            continue
        e = e / n
        x0 = e - float(e @ z0) * z0  # Eq. 11
        if np.linalg.norm(x0) > 0.4:
            break
    x0 = x0 / np.linalg.norm(x0)
    y0 = np.cross(z0, x0)  # Eq. 12, right-handed
    return np.column_stack([x0, y0, z0])


def coherent_parallax_px(xy_ref: np.ndarray, xy_cur: np.ndarray, focal_px: float, grid: int = 4) -> float:
    """Image motion between two sets of matched normalised points, robust to pixel noise.

    The points are binned on a ``grid`` x ``grid`` grid (by the reference's quantiles); the
    result is the mean, over cells with at least 3 points, of the norm of the cell's MEAN
    displacement, times ``focal_px``. Any real motion (translation, rotation, zoom) moves a
    neighbourhood coherently and shows in full, while independent noise of sigma per axis
    shrinks to ~1.25 sqrt(2) sigma / sqrt(n_cell) instead of ~1.25 sqrt(2) sigma for a plain
    mean of norms. Falls back to the plain mean when no cell has 3 points.
    """
    d = (np.asarray(xy_cur, float) - np.asarray(xy_ref, float)) * focal_px
    n = d.shape[0]
    if n == 0:
        return 0.0
    ref = np.asarray(xy_ref, float)
    qx = np.quantile(ref[:, 0], np.linspace(0, 1, grid + 1)[1:-1])
    qy = np.quantile(ref[:, 1], np.linspace(0, 1, grid + 1)[1:-1])
    cell = np.searchsorted(qx, ref[:, 0]) * grid + np.searchsorted(qy, ref[:, 1])
    counts = np.bincount(cell, minlength=grid * grid)
    sx = np.bincount(cell, weights=d[:, 0], minlength=grid * grid)
    sy = np.bincount(cell, weights=d[:, 1], minlength=grid * grid)
    ok = counts >= 3
    if not np.any(ok):
        return float(np.mean(np.linalg.norm(d, axis=1)))
    return float(np.mean(np.hypot(sx[ok] / counts[ok], sy[ok] / counts[ok])))


def _median_rate_hz(t_ns: np.ndarray) -> float:
    if t_ns.size < 2:
        return float("nan")
    dt = np.median(np.diff(t_ns)) / NS_PER_S
    return float(1.0 / dt) if dt > 0 else float("nan")


def estimate_static(
    samples: Sequence[ImuSample],
    imu_noise: ImuNoise,
    gravity_mps2: float,
    config: VioConfig | None = None,
    imu_rate_hz: float | None = None,
    latitude_deg: float | None = None,
    reference_body: Sequence[float] = (1.0, 0.0, 0.0),
    n_frames: int = 0,
) -> StaticInitResult | None:
    """Eqs. 10-14 and the double-vector R_W^G from samples taken at rest.

    Returns None for fewer than 2 valid samples. The caller vouches that the samples are
    stationary (:class:`StaticInitializer` does the detection).
    """
    good = [s for s in samples if np.all(np.isfinite(s.gyro_radps)) and np.all(np.isfinite(s.accel_mps2))]
    if len(good) < 2:
        return None
    t = np.array([s.t_ns for s in good], dtype=np.int64)
    acc = np.array([np.asarray(s.accel_mps2, float) for s in good])
    gyr = np.array([np.asarray(s.gyro_radps, float) for s in good])
    return estimate_static_arrays(
        t, acc, gyr, imu_noise, gravity_mps2, config, imu_rate_hz, latitude_deg, reference_body, n_frames
    )


def estimate_static_arrays(
    t: np.ndarray,
    acc: np.ndarray,
    gyr: np.ndarray,
    imu_noise: ImuNoise,
    gravity_mps2: float,
    config: VioConfig | None = None,
    imu_rate_hz: float | None = None,
    latitude_deg: float | None = None,
    reference_body: Sequence[float] = (1.0, 0.0, 0.0),
    n_frames: int = 0,
) -> StaticInitResult | None:
    """:func:`estimate_static` on arrays: times (m,) ns, specific force (m, 3), rate (m, 3)."""
    cfg = config or VioConfig()
    m = acc.shape[0]
    if m < 2:
        return None
    duration_s = float(t[-1] - t[0]) / NS_PER_S
    rate = float(imu_rate_hz) if imu_rate_hz and imu_rate_hz > 0 else _median_rate_hz(t)
    t_eff = max(duration_s, m / rate if np.isfinite(rate) else duration_s, 1e-9)
    flags: list[str] = ["accel_bias_horizontal_unobservable"]

    # Eq. 10: gravity (up) direction in the body.
    a_sum = acc.sum(axis=0)
    a_mean = a_sum / m
    a_norm = float(np.linalg.norm(a_mean))
    if a_norm < 1e-6:
        return None
    z0 = a_sum / np.linalg.norm(a_sum)
    # Eqs. 11-13.
    R_body_world = rotation_body_world(z0, reference_body)
    # Eq. 14 (accel): b_a = mean(a) - R_W^B g^W, g^W = (0, 0, g): lies along z0.
    g = float(gravity_mps2)
    b_along = a_norm - g
    ba = a_mean - g * R_body_world[:, 2]
    if abs(b_along) > cfg.initialisation.static_max_gravity_mismatch_mps2:
        flags.append("gravity_magnitude_mismatch")

    a_std = acc.std(axis=0, ddof=1) if m > 1 else np.zeros(3)
    g_std = gyr.std(axis=0, ddof=1) if m > 1 else np.zeros(3)
    # Sigma of the mean: the configured white noise, or the observed scatter if larger.
    sa_mean = max(imu_noise.accel_noise_density_mps2_rthz / math.sqrt(t_eff), float(np.max(a_std)) / math.sqrt(m))
    sg_mean = max(imu_noise.gyro_noise_density_radps_rthz / math.sqrt(t_eff), float(np.max(g_std)) / math.sqrt(m))
    sa_rw = imu_noise.accel_random_walk_mps3_rthz * math.sqrt(t_eff / 3.0)
    sg_rw = imu_noise.gyro_random_walk_radps2_rthz * math.sqrt(t_eff / 3.0)
    s_along = math.hypot(sa_mean, sa_rw)
    zz = np.outer(z0, z0)
    prior_h = cfg.initialisation.static_accel_bias_prior_mps2
    accel_bias_cov = s_along**2 * zz + prior_h**2 * (np.eye(3) - zz)
    tilt_sigma = math.hypot(s_along, prior_h) / g

    # Gyro-bias stability: chunk means against the within-chunk scatter (chi-square).
    stab_p = float("nan")
    if m >= _STABILITY_CHUNKS * 10:
        chunks = np.array_split(gyr, _STABILITY_CHUNKS)
        means = np.array([c.mean(axis=0) for c in chunks])
        sig2 = np.maximum(
            np.mean([c.var(axis=0, ddof=1) for c in chunks], axis=0),
            (imu_noise.gyro_noise_density_radps_rthz**2) * rate if np.isfinite(rate) else 0.0,
        )
        n_k = np.array([c.shape[0] for c in chunks], float)
        grand = (means * n_k[:, None]).sum(axis=0) / n_k.sum()
        chi2 = float(np.sum((means - grand) ** 2 * n_k[:, None] / np.maximum(sig2, 1e-30)))
        stab_p = float(stats.chi2.sf(chi2, 3 * (_STABILITY_CHUNKS - 1)))

    # Double-vector attitude determination (gravity + earth rate).
    w_mean = gyr.mean(axis=0)
    w_h = w_mean - float(w_mean @ z0) * z0
    w_h_norm = float(np.linalg.norm(w_h))
    sigma_h = math.sqrt(sg_mean**2 + sg_rw**2 + cfg.initialisation.static_gyro_bias_prior_radps**2)
    if latitude_deg is not None:
        lat = math.radians(latitude_deg)
        omega_h = EARTH_RATE_RADPS * math.cos(lat)
        omega_u = EARTH_RATE_RADPS * math.sin(lat)
    else:
        flags.append("latitude_unknown")
        omega_h = min(w_h_norm, EARTH_RATE_RADPS)
        omega_u = math.sqrt(max(EARTH_RATE_RADPS**2 - omega_h**2, 0.0))
    if omega_h > 0:
        yaw_sigma = math.sqrt((sigma_h / omega_h) ** 2 + (tilt_sigma * omega_u / omega_h) ** 2)
    else:
        yaw_sigma = float("inf")
    yaw_observable = yaw_sigma <= math.radians(cfg.initialisation.static_max_yaw_sigma_deg)
    if not yaw_observable:
        flags.append("yaw_unobservable_gyro_cannot_sense_earth_rate")
    if np.isfinite(stab_p) and stab_p < _STABILITY_P_MIN:
        flags.append("gyro_bias_drifting")
        if yaw_observable:
            yaw_observable = False
            flags.append("yaw_unobservable_gyro_bias_unstable")
    elif not np.isfinite(stab_p):
        flags.append("gyro_bias_stability_untested")
        if yaw_observable:
            yaw_observable = False
            flags.append("yaw_unobservable_too_few_samples")
    if yaw_observable and latitude_deg is None and w_h_norm > EARTH_RATE_RADPS + 3.0 * sigma_h:
        yaw_observable = False
        flags.append("yaw_unobservable_horizontal_rate_exceeds_earth_rate")

    R_enu_world = None
    gyro_bias_cov = np.eye(3) * (sg_mean**2 + sg_rw**2)
    if yaw_observable:
        up_b = z0
        north_b = w_h / w_h_norm
        east_b = np.cross(north_b, up_b)
        R_body_enu = np.column_stack([east_b, north_b, up_b])
        R_enu_body = R_body_enu.T
        R_enu_world = R_enu_body @ R_body_world
        # R_enu_world is a rotation about z only (both z up): clean it up exactly.
        yaw = math.atan2(R_enu_world[1, 0], R_enu_world[0, 0])
        c, s = math.cos(yaw), math.sin(yaw)
        R_enu_world = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        omega_enu = np.array([0.0, omega_h, omega_u])
        bg = w_mean - R_body_enu @ omega_enu
        flags.append("yaw_from_earth_rate")
    else:
        # The vertical earth rate is known where the latitude is; the horizontal part (of
        # unknown direction) stays in the bias and in its covariance.
        bg = w_mean - (omega_u * z0 if latitude_deg is not None else 0.0)
        gyro_bias_cov = gyro_bias_cov + (omega_h**2 / 2.0) * (np.eye(3) - zz)
        if latitude_deg is None:
            gyro_bias_cov = gyro_bias_cov + (EARTH_RATE_RADPS**2 / 3.0) * np.eye(3)
            flags.append("gyro_bias_includes_earth_rate")
        yaw_sigma = float("inf") if not yaw_observable else yaw_sigma
    return StaticInitResult(
        t_start_ns=int(t[0]),
        t_end_ns=int(t[-1]),
        n_imu_samples=int(m),
        n_frames=int(n_frames),
        duration_s=duration_s,
        imu_rate_hz=rate,
        gravity_dir_body=z0,
        R_body_world=R_body_world,
        gyro_bias_radps=np.asarray(bg, float),
        accel_bias_mps2=ba,
        gyro_bias_cov=gyro_bias_cov,
        accel_bias_cov=accel_bias_cov,
        accel_bias_along_gravity_mps2=float(b_along),
        accel_bias_along_gravity_sigma_mps2=float(s_along),
        accel_magnitude_mps2=a_norm,
        tilt_sigma_rad=float(tilt_sigma),
        accel_std_mps2=a_std,
        gyro_std_radps=g_std,
        yaw_observable=bool(yaw_observable),
        R_enu_world=R_enu_world,
        yaw_sigma_rad=float(yaw_sigma) if yaw_observable else float("inf"),
        earth_rate_horizontal_radps=w_h_norm,
        latitude_deg=latitude_deg,
        gyro_bias_stability_p=stab_p,
        flags=tuple(flags),
    )


class StaticInitializer:
    """Detects standstill from IMU samples and tracked frames, and estimates stage-1 values.

    Feed every IMU sample (:meth:`add_imu`) and every :class:`TrackedFrame` (:meth:`add_frame`)
    in time order. A motion event is either an IMU window of ``initialisation.static_window_s`` that is not
    quiet (a per-axis std above ``max(static_imu_noise_factor * sigma, floor)``, or its mean
    drifting from the period mean by more than the same test on a mean) or a frame whose
    parallax against the reference frame (:func:`coherent_parallax_px`, robust to pixel noise)
    exceeds ``initialisation.static_parallax_px``. The current
    stationary period holds the samples since the last event (the newest
    ``initialisation.static_max_duration_s`` at most). :meth:`estimate` returns the estimate of the current
    period when it is long enough (``initialisation.static_min_duration_s``), else that of the last
    completed period, else None. :attr:`motion_started` tells that a period of at least the
    minimum duration has ended in motion (what starts stage 2).

    Samples are kept in preallocated arrays (a few microseconds per sample).
    """

    def __init__(
        self,
        config: VioConfig | None,
        imu_noise: ImuNoise,
        gravity_mps2: float,
        imu_rate_hz: float | None = None,
        latitude_deg: float | None = None,
        reference_body: Sequence[float] = (1.0, 0.0, 0.0),
    ) -> None:
        self.config = config or VioConfig()
        self.imu_noise = imu_noise
        self.gravity_mps2 = float(gravity_mps2)
        self.imu_rate_hz = imu_rate_hz
        self.latitude_deg = latitude_deg
        self.reference_body = tuple(float(v) for v in reference_body)
        self.reset()

    def reset(self) -> None:
        """Forget everything (e.g. after a VIO reset)."""
        cap = 1024
        self._t = np.zeros(cap, np.int64)
        self._v = np.zeros((cap, 6))  # accel (3), gyro (3)
        self._n = 0  # rows in use
        self._p0 = 0  # first row of the current stationary period
        self._psum = np.zeros(6)  # sum of the period's rows (running)
        self._period_frames = 0
        self._period_bad_frames = 0  # unusable images during the current period
        self._ref: TrackedFrame | None = None
        self._prev_frame_t_ns: int | None = None
        self._completed: StaticInitResult | None = None
        self._cache: StaticInitResult | None = None
        self._cache_key: tuple | None = None
        self.motion_started = False
        self.last_parallax_px = 0.0
        self.n_motion_events = 0
        self.n_frames_ignored = 0

    # ----------------------------------------------------------------------------------------
    def _rate(self) -> float | None:
        if self.imu_rate_hz:
            return float(self.imu_rate_hz)
        if self._n >= 3:
            r = _median_rate_hz(self._t[max(0, self._n - 64) : self._n])
            return r if np.isfinite(r) else None
        return None

    def _make_room(self) -> None:
        """Drop rows needed neither by the period nor by the detection window; grow if full."""
        n = self._n
        win_ns = int(self.config.initialisation.static_window_s * NS_PER_S)
        w0 = int(np.searchsorted(self._t[:n], self._t[n - 1] - win_ns, side="left")) if n else 0
        keep = min(self._p0, w0)
        if keep > 0:
            self._t[: n - keep] = self._t[keep:n]
            self._v[: n - keep] = self._v[keep:n]
            self._n -= keep
            self._p0 -= keep
            self._psum = self._v[self._p0 : self._n].sum(axis=0)  # exact again
        if self._n >= self._t.shape[0] - 1:
            self._t = np.concatenate([self._t, np.zeros_like(self._t)])
            self._v = np.concatenate([self._v, np.zeros_like(self._v)])

    def _set_p0(self, p0: int) -> None:
        """Move the start of the period forward, keeping the running sum."""
        p0 = min(max(p0, self._p0), self._n)
        if p0 - self._p0 > (self._n - p0):
            self._psum = self._v[p0 : self._n].sum(axis=0)
        else:
            self._psum -= self._v[self._p0 : p0].sum(axis=0)
        self._p0 = p0

    def _estimate_rows(self, i0: int, i1: int) -> StaticInitResult | None:
        return estimate_static_arrays(
            self._t[i0:i1].copy(),
            self._v[i0:i1, :3].copy(),
            self._v[i0:i1, 3:].copy(),
            self.imu_noise,
            self.gravity_mps2,
            self.config,
            self._rate(),
            self.latitude_deg,
            self.reference_body,
            self._period_frames,
        )

    def _motion_event(self, t_trim_ns: int, t_restart_ns: int, reason: str) -> None:
        """Motion seen: the period ends at ``t_trim_ns``, a new one starts after ``t_restart_ns``."""
        self.n_motion_events += 1
        n = self._n
        i_trim = int(np.searchsorted(self._t[self._p0 : n], t_trim_ns, side="right")) + self._p0
        if i_trim - self._p0 >= 2:
            dur = (self._t[i_trim - 1] - self._t[self._p0]) / NS_PER_S
            if dur >= self.config.initialisation.static_min_duration_s and self._images_confirm_rest():
                res = self._estimate_rows(self._p0, i_trim)
                if res is not None:
                    self._completed = res
                    self.motion_started = True
                    log.info("stationary period of %.2f s ended (%s)", dur, reason)
        self._set_p0(int(np.searchsorted(self._t[:n], t_restart_ns, side="right")))
        self._period_frames = 0
        self._period_bad_frames = 0
        self._cache = None

    def _images_confirm_rest(self) -> bool:
        """Not more unusable than usable images in the period: at constant velocity the IMU
        looks at rest, so a period seen mostly through black or featureless images (a camera
        blackout while driving) gives no stage-1 estimate."""
        return self._period_bad_frames <= self._period_frames

    def add_imu(self, sample: ImuSample) -> None:
        """Feed one IMU sample (invalid or out-of-order samples are ignored)."""
        a = np.asarray(sample.accel_mps2, dtype=float)
        g = np.asarray(sample.gyro_radps, dtype=float)
        if a.shape != (3,) or g.shape != (3,) or not (np.all(np.isfinite(a)) and np.all(np.isfinite(g))):
            return
        if self._n and sample.t_ns <= self._t[self._n - 1]:
            return
        if self._n >= self._t.shape[0] - 1:
            self._make_room()
        c = self.config.initialisation
        n = self._n
        self._t[n] = int(sample.t_ns)
        self._v[n, :3] = a
        self._v[n, 3:] = g
        self._n = n = n + 1
        self._psum += self._v[n - 1]
        t_now = int(sample.t_ns)
        max_ns = int(c.static_max_duration_s * NS_PER_S)
        if self._t[self._p0] < t_now - max_ns:
            self._set_p0(int(np.searchsorted(self._t[:n], t_now - max_ns, side="left")))
        win_ns = int(c.static_window_s * NS_PER_S)
        w0 = int(np.searchsorted(self._t[:n], t_now - win_ns, side="left"))
        if n - w0 < 3 or t_now - self._t[w0] < 0.9 * win_ns:
            return
        rate = self._rate()
        if rate is None:
            return
        win = self._v[w0:n]
        k = c.static_imu_noise_factor
        sig_a = self.imu_noise.accel_noise_density_mps2_rthz * math.sqrt(rate)
        sig_g = self.imu_noise.gyro_noise_density_radps_rthz * math.sqrt(rate)
        std = win.std(axis=0)
        a_std, g_std = float(std[:3].max()), float(std[3:].max())
        reason = None
        if a_std > max(k * sig_a, c.static_accel_std_floor_mps2):
            reason = f"accel std {a_std:.3g} m/s^2"
        elif g_std > max(k * sig_g, c.static_gyro_std_floor_radps):
            reason = f"gyro std {g_std:.3g} rad/s"
        else:
            n_w = n - w0
            n_p = n - self._p0
            if n_p > 2 * n_w:
                d = np.abs(win.mean(axis=0) - self._psum / n_p)
                f = math.sqrt(1.0 / n_w + 1.0 / n_p)
                da, dg = float(d[:3].max()), float(d[3:].max())
                if da > max(k * sig_a * f, c.static_accel_mean_floor_mps2):
                    reason = f"accel mean drift {da:.3g} m/s^2"
                elif dg > max(k * sig_g * f, c.static_gyro_mean_floor_radps):
                    reason = f"gyro mean drift {dg:.3g} rad/s"
        if reason is not None:
            # The motion may have begun anywhere in the window.
            self._motion_event(int(self._t[w0]) - 1, t_now, reason)

    def add_frame(self, frame: TrackedFrame) -> None:
        """Feed one tracked frame (bad images carry no information and are only counted)."""
        c = self.config
        if frame.status in BAD_IMAGE_STATUSES or frame.n_features < max(c.frontend.min_features_ok, 1):
            self.n_frames_ignored += 1
            self._period_bad_frames += 1
            return
        prev_t = self._prev_frame_t_ns
        self._prev_frame_t_ns = int(frame.t_ns)
        ref = self._ref
        if ref is None:
            self._ref = frame
            self._period_frames += 1
            return
        _, ia, ib = np.intersect1d(frame.ids, ref.ids, assume_unique=True, return_indices=True)
        if ia.size < max(c.frontend.min_features_ok, 1):
            # Too few tracks shared with the reference (e.g. the tracker restarted after a bad
            # image): the images cannot tell; re-reference and leave the decision to the IMU.
            self._ref = frame
            self._period_frames += 1
            return
        parallax = coherent_parallax_px(ref.xy_norm[ib], frame.xy_norm[ia], c.frontend.virtual_focal_px)
        self.last_parallax_px = parallax
        if parallax > c.initialisation.static_parallax_px:
            self._ref = frame
            self._motion_event(
                prev_t if prev_t is not None else int(frame.t_ns),
                int(frame.t_ns),
                f"parallax {parallax:.2f} px",
            )
            return
        self._period_frames += 1

    # ----------------------------------------------------------------------------------------
    @property
    def stationary_duration_s(self) -> float:
        """Duration of the current stationary period (0 when moving)."""
        if self._n - self._p0 < 2:
            return 0.0
        return float(self._t[self._n - 1] - self._t[self._p0]) / NS_PER_S

    @property
    def is_stationary(self) -> bool:
        """True when the current period is at least one detection window long."""
        return self.stationary_duration_s >= self.config.initialisation.static_window_s

    @property
    def last_completed(self) -> StaticInitResult | None:
        """Estimate of the last stationary period that ended in motion."""
        return self._completed

    def estimate(self) -> StaticInitResult | None:
        """Estimate of the current period if long enough, else of the last completed one."""
        if (
            self.stationary_duration_s >= self.config.initialisation.static_min_duration_s
            and self._images_confirm_rest()
        ):
            key = (int(self._t[self._p0]), int(self._t[self._n - 1]), self._period_frames)
            if self._cache is None or self._cache_key != key:
                self._cache = self._estimate_rows(self._p0, self._n)
                self._cache_key = key
            if self._cache is not None:
                return self._cache
        return self._completed
