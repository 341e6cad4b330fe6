"""IMU preintegration between keyframes on the manifold (paper section 3.1.1, Eqs. 1-4).

A thin, typed layer over gtsam's combined preintegration (``PreintegratedCombinedMeasurements``,
Forster et al.), which is what the paper's Eq. 3 computes (alpha, beta, gamma = deltaPij,
deltaVij, deltaRij) plus the bias random walk of Eq. 2:

* :func:`make_preintegration_params` builds ``PreintegrationCombinedParams.MakeSharedU(g)``
  (navigation frame z up, gravity ``-g`` on z) from the calibration's continuous-time noise
  densities, with configurable floors on the bias random walks (tiny random-walk sigmas make
  ISAM2's Cholesky fail; see the field notes).
* :func:`preintegrate` integrates a list of :class:`~estimator.types.ImuSample` between two
  arbitrary times (keyframe times): the measurement at ``t_start``/``t_end`` is linearly
  interpolated from the samples around it; on each sub-interval the specific force is held
  from its start (gtsam rotates it with the start attitude, so this keeps the gravity term
  exact; a mid-point would cost ~|w| g dt / 2 of velocity error per second) and the rate is
  the mean of both ends; gaps longer than a threshold are reported.
* :class:`PreintegratedImu` keeps the piecewise measurements so that it can be re-integrated
  exactly with a new bias (:meth:`PreintegratedImu.reintegrated`), besides gtsam's first-order
  bias correction that the factor applies by itself.
* :class:`ImuBuffer` is the time-ordered store the back-end feeds sample by sample.
"""

from __future__ import annotations

import bisect
import itertools
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from gvio.estimator.config import VioConfig
from gvio.estimator.types import NS_PER_S, ImuNoise, ImuSample

log = logging.getLogger(__name__)

__all__ = [
    "ImuBuffer",
    "ImuGap",
    "PreintegratedImu",
    "gap_threshold_s",
    "interpolate_imu",
    "make_bias",
    "make_preintegration_params",
    "preintegrate",
]


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------
def bias_random_walks(imu_noise: ImuNoise, config: VioConfig | None = None) -> tuple[float, float]:
    """(accel m/s^3/rtHz, gyro rad/s^2/rtHz): the calibration's bias random walks, floored by
    ``imu.*_random_walk_floor_*`` (what the preintegration, the window's restart priors and
    stage 1's grown gyro-bias sigma all use)."""
    cfg = config or VioConfig()
    return (
        max(float(imu_noise.accel_random_walk_mps3_rthz), cfg.imu.accel_random_walk_floor_mps3_rthz),
        max(float(imu_noise.gyro_random_walk_radps2_rthz), cfg.imu.gyro_random_walk_floor_radps2_rthz),
    )


def make_preintegration_params(
    imu_noise: ImuNoise, gravity_mps2: float, config: VioConfig | None = None
) -> gtsam.PreintegrationCombinedParams:
    """gtsam combined-preintegration parameters from continuous-time noise densities.

    Navigation frame z up (``MakeSharedU``). Gyro/accel white noise covariances are the
    densities squared (gtsam multiplies by 1/dt itself); the bias random walks are
    ``max(density, floor)`` squared with the floors from ``config`` (defaults 1e-5 m/s^3/rtHz
    and 1e-6 rad/s^2/rtHz, against degenerate calibrations; ISAM2's occasional Cholesky
    exception with small random walks is handled by the VIO's warm restart).
    """
    cfg = config or VioConfig()
    if not np.isfinite(gravity_mps2) or gravity_mps2 <= 0:
        raise ValueError(f"gravity_mps2 must be positive and finite, got {gravity_mps2!r}")
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(float(gravity_mps2))
    i3 = np.eye(3)
    p.setGyroscopeCovariance(i3 * float(imu_noise.gyro_noise_density_radps_rthz) ** 2)
    p.setAccelerometerCovariance(i3 * float(imu_noise.accel_noise_density_mps2_rthz) ** 2)
    accel_rw, gyro_rw = bias_random_walks(imu_noise, cfg)
    p.setBiasOmegaCovariance(i3 * gyro_rw**2)
    p.setBiasAccCovariance(i3 * accel_rw**2)
    p.setIntegrationCovariance(i3 * cfg.imu.integration_variance)
    return p


def make_bias(
    accel_bias_mps2: Sequence[float] | np.ndarray | None = None,
    gyro_bias_radps: Sequence[float] | np.ndarray | None = None,
) -> gtsam.imuBias.ConstantBias:
    """A gtsam ``imuBias.ConstantBias`` from (accel, gyro) arrays (zeros when None)."""
    a = np.zeros(3) if accel_bias_mps2 is None else np.asarray(accel_bias_mps2, dtype=float).reshape(3)
    g = np.zeros(3) if gyro_bias_radps is None else np.asarray(gyro_bias_radps, dtype=float).reshape(3)
    return gtsam.imuBias.ConstantBias(a, g)


def gap_threshold_s(config: VioConfig | None = None, imu_rate_hz: float | None = None) -> float:
    """Longest spacing between consecutive IMU samples that is not a gap.

    ``config.imu.gap_factor / imu_rate_hz`` when the rate is known (from the log), else
    ``config.imu.max_gap_s``.
    """
    cfg = config or VioConfig()
    if imu_rate_hz is not None and np.isfinite(imu_rate_hz) and imu_rate_hz > 0:
        return cfg.imu.gap_factor / float(imu_rate_hz)
    return cfg.imu.max_gap_s


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class ImuGap:
    """Two consecutive IMU samples further apart than the gap threshold (integrated across)."""

    t_start_ns: int
    t_end_ns: int

    @property
    def duration_s(self) -> float:
        return (self.t_end_ns - self.t_start_ns) / NS_PER_S


@dataclass(frozen=True)
class PreintegratedImu:
    """IMU preintegrated from ``t_start_ns`` to ``t_end_ns`` with bias ``bias``.

    ``status``: ``"ok"``; ``"imu_gap"`` (integrated across gaps listed in ``gaps``; usable but
    less accurate); ``"no_imu"`` (no sample at all), ``"imu_starts_late"`` / ``"imu_ends_early"``
    (the samples do not cover the interval by more than the gap threshold: the missing part
    was bridged by holding the nearest measurement), ``"empty_interval"`` (t_end <= t_start).
    Use :attr:`ok` before building a factor from it.

    ``seg_dt_s``, ``seg_accel_mps2``, ``seg_gyro_radps`` are the piecewise-constant
    measurements that were integrated (see :func:`preintegrate`); they
    make exact re-integration with a new bias possible.
    """

    pim: gtsam.PreintegratedCombinedMeasurements
    params: gtsam.PreintegrationCombinedParams
    bias: gtsam.imuBias.ConstantBias
    t_start_ns: int
    t_end_ns: int
    n_samples: int  # raw samples used (including the ones bracketing the interval)
    gaps: tuple[ImuGap, ...]
    status: str
    seg_dt_s: np.ndarray
    seg_accel_mps2: np.ndarray
    seg_gyro_radps: np.ndarray

    @property
    def ok(self) -> bool:
        """True when the samples covered the whole interval (gaps inside are allowed)."""
        return self.status in ("ok", "imu_gap")

    @property
    def dt_s(self) -> float:
        return (self.t_end_ns - self.t_start_ns) / NS_PER_S

    @property
    def max_gap_s(self) -> float:
        return max((g.duration_s for g in self.gaps), default=0.0)

    def predict(
        self, nav_state_start: gtsam.NavState, bias: gtsam.imuBias.ConstantBias | None = None
    ) -> gtsam.NavState:
        """NavState at ``t_end_ns`` from the one at ``t_start_ns`` (first-order bias update)."""
        return self.pim.predict(nav_state_start, self.bias if bias is None else bias)

    def reintegrated(self, bias: gtsam.imuBias.ConstantBias) -> PreintegratedImu:
        """The same measurements integrated again from scratch with a new bias."""
        pim = _integrate_segments(self.params, bias, self.seg_dt_s, self.seg_accel_mps2, self.seg_gyro_radps)
        return PreintegratedImu(
            pim=pim,
            params=self.params,
            bias=bias,
            t_start_ns=self.t_start_ns,
            t_end_ns=self.t_end_ns,
            n_samples=self.n_samples,
            gaps=self.gaps,
            status=self.status,
            seg_dt_s=self.seg_dt_s,
            seg_accel_mps2=self.seg_accel_mps2,
            seg_gyro_radps=self.seg_gyro_radps,
        )

    def factor(
        self, pose_i: int, vel_i: int, pose_j: int, vel_j: int, bias_i: int, bias_j: int
    ) -> gtsam.CombinedImuFactor:
        """A ``CombinedImuFactor`` between the given keys."""
        return gtsam.CombinedImuFactor(pose_i, vel_i, pose_j, vel_j, bias_i, bias_j, self.pim)


# --------------------------------------------------------------------------------------------
# Integration
# --------------------------------------------------------------------------------------------
def interpolate_imu(a: ImuSample, b: ImuSample, t_ns: int) -> ImuSample:
    """Linear interpolation of two samples at ``t_ns`` (clamped to [a.t_ns, b.t_ns])."""
    if b.t_ns <= a.t_ns:
        return ImuSample(int(t_ns), np.asarray(a.gyro_radps, float), np.asarray(a.accel_mps2, float))
    w = min(max((t_ns - a.t_ns) / (b.t_ns - a.t_ns), 0.0), 1.0)
    gyro = (1.0 - w) * np.asarray(a.gyro_radps, float) + w * np.asarray(b.gyro_radps, float)
    accel = (1.0 - w) * np.asarray(a.accel_mps2, float) + w * np.asarray(b.accel_mps2, float)
    return ImuSample(int(t_ns), gyro, accel)


def _integrate_segments(
    params: gtsam.PreintegrationCombinedParams,
    bias: gtsam.imuBias.ConstantBias,
    dt_s: np.ndarray,
    accel: np.ndarray,
    gyro: np.ndarray,
) -> gtsam.PreintegratedCombinedMeasurements:
    pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
    for k in range(dt_s.shape[0]):
        pim.integrateMeasurement(accel[k], gyro[k], float(dt_s[k]))
    return pim


def _valid(s: ImuSample) -> bool:
    g = np.asarray(s.gyro_radps, dtype=float)
    a = np.asarray(s.accel_mps2, dtype=float)
    return g.shape == (3,) and a.shape == (3,) and bool(np.all(np.isfinite(g)) and np.all(np.isfinite(a)))


def preintegrate(
    samples: Sequence[ImuSample],
    t_start_ns: int,
    t_end_ns: int,
    params: gtsam.PreintegrationCombinedParams,
    bias: gtsam.imuBias.ConstantBias | None = None,
    max_gap_s: float = 0.05,
    checked: bool = False,
) -> PreintegratedImu:
    """Preintegrate ``samples`` over ``[t_start_ns, t_end_ns]``.

    ``samples`` should include the last sample at or before ``t_start_ns`` and the first at or
    after ``t_end_ns`` (what :meth:`ImuBuffer.samples_between` returns); they are sorted by time
    here, and invalid samples (non-finite, wrong shape) and duplicate stamps are dropped. The
    measurement at each interval end is interpolated linearly; every sub-interval holds the
    specific force of its start and the mean rate of its ends. Never raises on bad data: problems
    are reported in ``status`` and ``gaps``. ``checked``: the samples are already valid, sorted
    and without duplicate stamps (an :class:`ImuBuffer`'s), so these steps are skipped.
    """
    bias = gtsam.imuBias.ConstantBias() if bias is None else bias
    t0, t1 = int(t_start_ns), int(t_end_ns)
    dedup: list[ImuSample] = []
    if checked:
        dedup = list(samples)
    else:
        for s in sorted((s for s in samples if _valid(s)), key=lambda s: s.t_ns):
            if dedup and s.t_ns == dedup[-1].t_ns:
                continue
            dedup.append(s)
    empty = np.zeros((0,)), np.zeros((0, 3)), np.zeros((0, 3))

    def result(status: str, n: int, gaps: tuple[ImuGap, ...], dt, acc, gyr) -> PreintegratedImu:
        pim = _integrate_segments(params, bias, dt, acc, gyr)
        return PreintegratedImu(pim, params, bias, t0, t1, n, gaps, status, dt, acc, gyr)

    if t1 <= t0:
        return result("empty_interval", 0, (), *empty)
    if not dedup:
        return result("no_imu", 0, (), *empty)

    times = [s.t_ns for s in dedup]
    i0 = max(bisect.bisect_right(times, t0) - 1, 0)  # last sample <= t0 (or first)
    i1 = min(bisect.bisect_left(times, t1), len(dedup) - 1)  # first sample >= t1 (or last)
    used = dedup[i0 : i1 + 1]
    max_gap_ns = round(max_gap_s * NS_PER_S)
    status = "ok"
    # Knots: t0, sample times strictly inside (t0, t1), t1; measurements interpolated/held.
    if used[0].t_ns > t0:
        if used[0].t_ns - t0 > max_gap_ns:
            status = "imu_starts_late"
        first = ImuSample(t0, used[0].gyro_radps, used[0].accel_mps2)
    elif len(used) > 1:
        first = interpolate_imu(used[0], used[1], t0)
    else:
        first = ImuSample(t0, used[0].gyro_radps, used[0].accel_mps2)
    if used[-1].t_ns < t1:
        if t1 - used[-1].t_ns > max_gap_ns and status == "ok":
            status = "imu_ends_early"
        last = ImuSample(t1, used[-1].gyro_radps, used[-1].accel_mps2)
    elif len(used) > 1:
        last = interpolate_imu(used[-2], used[-1], t1)
    else:
        last = ImuSample(t1, used[-1].gyro_radps, used[-1].accel_mps2)
    knots = [first] + [s for s in used if t0 < s.t_ns < t1] + [last]
    kt = np.array([k.t_ns for k in knots], dtype=np.int64)
    kg = np.array([np.asarray(k.gyro_radps, float) for k in knots])
    ka = np.array([np.asarray(k.accel_mps2, float) for k in knots])
    dt = np.diff(kt).astype(float) / NS_PER_S
    keep = dt > 0
    # gtsam propagates position/velocity with the rotation at the START of each step, so the
    # specific force is taken at the start (left hold: the gravity term then cancels exactly);
    # the angular rate is the mean of the two ends (second-order rotation increment).
    acc = ka[:-1][keep]
    gyr = (0.5 * (kg[:-1] + kg[1:]))[keep]
    dt = dt[keep]
    # Gaps between raw samples (the bridged ends are covered by the status).
    gaps: list[ImuGap] = []
    for a, b in itertools.pairwise(used):
        if b.t_ns - a.t_ns > max_gap_ns and b.t_ns > t0 and a.t_ns < t1:
            gaps.append(ImuGap(a.t_ns, b.t_ns))
    if gaps and status == "ok":
        status = "imu_gap"
    if status != "ok":
        log.debug("preintegration %d..%d: %s (%d gaps)", t0, t1, status, len(gaps))
    return result(status, len(used), tuple(gaps), dt, acc, gyr)


# --------------------------------------------------------------------------------------------
# Buffer
# --------------------------------------------------------------------------------------------
class ImuBuffer:
    """Time-ordered IMU samples, fed one by one, queried by keyframe interval.

    Samples that are out of order (``t_ns`` not after the newest), duplicated, or invalid
    (non-finite, wrong shape) are skipped and counted in :attr:`rejected` by reason.
    """

    def __init__(self) -> None:
        self._samples: list[ImuSample] = []
        self._times: list[int] = []
        self.rejected: dict[str, int] = {}

    def __len__(self) -> int:
        return len(self._samples)

    def _reject(self, reason: str) -> bool:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        return False

    def add(self, sample: ImuSample) -> bool:
        """Append a sample; returns False (and counts the reason) when it is skipped."""
        if not _valid(sample):
            return self._reject("invalid")
        if self._times and sample.t_ns <= self._times[-1]:
            return self._reject("duplicate" if sample.t_ns == self._times[-1] else "out_of_order")
        self._samples.append(sample)
        self._times.append(int(sample.t_ns))
        return True

    def extend(self, samples: Iterable[ImuSample]) -> None:
        for s in samples:
            self.add(s)

    @property
    def first_t_ns(self) -> int | None:
        return self._times[0] if self._times else None

    @property
    def last_t_ns(self) -> int | None:
        return self._times[-1] if self._times else None

    def covers(self, t_start_ns: int, t_end_ns: int) -> bool:
        """True when there are samples at or before ``t_start_ns`` and at or after ``t_end_ns``."""
        return bool(self._times) and self._times[0] <= t_start_ns and self._times[-1] >= t_end_ns

    def samples_between(self, t_start_ns: int, t_end_ns: int) -> list[ImuSample]:
        """Samples in [t_start, t_end] plus the one before t_start and the one after t_end."""
        if not self._times:
            return []
        i0 = max(bisect.bisect_right(self._times, t_start_ns) - 1, 0)
        i1 = min(bisect.bisect_left(self._times, t_end_ns), len(self._times) - 1)
        return self._samples[i0 : i1 + 1]

    def prune_before(self, t_ns: int) -> None:
        """Drop samples no longer needed for intervals starting at or after ``t_ns``."""
        i = bisect.bisect_right(self._times, t_ns) - 1
        if i > 0:
            del self._samples[:i]
            del self._times[:i]

    def preintegrate(
        self,
        t_start_ns: int,
        t_end_ns: int,
        params: gtsam.PreintegrationCombinedParams,
        bias: gtsam.imuBias.ConstantBias | None = None,
        max_gap_s: float = 0.05,
    ) -> PreintegratedImu:
        """:func:`preintegrate` over the buffered samples."""
        samples = self.samples_between(t_start_ns, t_end_ns)
        return preintegrate(samples, t_start_ns, t_end_ns, params, bias, max_gap_s, checked=True)
