"""The local odometry as the global estimator keeps it: pieces, keyframes, scale correction.

A *piece* is a stretch of odometry with one frame {W} and no break inside (a source segment,
cut again at every detected jump). Its samples are kept for ``smoother_lag_s + 5`` s so that a
fix can be tied to the trajectory at its own stamp (interpolated between samples, or
extrapolated a little past the newest one). Keyframes, every ``keyframe_interval_s`` /
``keyframe_distance_m`` / ``keyframe_rotation_deg`` of the odometry, are the nodes of the pose
graph; ``between_cov`` is the covariance of the odometry factor between two of them.

Two corrections are applied to each increment of the source before it enters a piece: the
piece's scale correction (translation) and the yaw-rate bias measured by ``yaw_rate.HeadingDrift``
(the rotation turned about the odometry frame's up by the rate times the step's duration, so that
in a GNSS gap the heading keeps turning at the measured rate and the later translations with it).
"""

from __future__ import annotations

import bisect
import dataclasses
import functools
import math
from collections import Counter
from dataclasses import dataclass, field

import gtsam
import numpy as np

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.geometry import (
    interpolate_T,
    inv_T,
    is_pd,
    relative_T,
    ros_to_tangent_cov,
    rot_z,
    rotation_angle_between_rad,
    twist_T,
)
from gvio.estimator.global_fusion.prepared import PreparedInputs
from gvio.estimator.global_fusion.records import AlignPair, CheckedFix, ScalePair
from gvio.estimator.global_fusion.yaw_rate import HeadingDrift
from gvio.estimator.types import OdometrySample, seconds

_I3 = np.eye(3)
_SIGMAS = "configured sigmas for its step"


@dataclass
class OdomPiece:
    """A stretch of odometry with one frame {W} and no break inside."""

    id: int
    source_segment: int
    t_start_ns: int
    samples_t: list[int] = field(default_factory=list)
    samples_T: list[np.ndarray] = field(default_factory=list)
    samples_raw: list[np.ndarray] = field(default_factory=list)  # the source's own (unscaled) poses
    kfs: list[int] = field(default_factory=list)  # keyframe indices, oldest first
    in_graph: bool = False  # nodes of this piece are in the pose graph
    T_enu_odom: np.ndarray | None = None  # latest alignment
    path_m: float = 0.0
    cov_acc: np.ndarray | None = None  # sum of per-sample covariances since the last keyframe (ROS order)
    cov_ok: bool = True
    scale: float = 1.0  # odometry scale correction (estimated from GNSS), applied to increments
    raw_last: np.ndarray | None = None  # newest raw (unscaled) source pose
    scale_pairs: list[ScalePair] = field(default_factory=list)
    scale_count: int = 0
    awaiting_alignment: bool = False  # started after a long gap: aligned to GNSS afresh
    align_pairs: list[AlignPair] = field(default_factory=list)  # while awaiting that alignment
    # twists between neighbouring samples, by (stamp of the older, raw): a fix's gate, attachment
    # and body rates interpolate within the same few pairs
    _twists: dict[tuple[int, bool], np.ndarray] = field(default_factory=dict, repr=False)
    prepared: PreparedInputs | None = field(default=None, repr=False)  # twists kept across re-fusions

    def add_cov(self, cov: np.ndarray | None) -> None:
        if cov is None or not np.isfinite(cov).all():
            self.cov_ok = False
            return
        self.cov_acc = np.array(cov, dtype=float) if self.cov_acc is None else self.cov_acc + cov

    def take_cov(self) -> np.ndarray | None:
        out = self.cov_acc if self.cov_ok else None
        self.cov_acc, self.cov_ok = None, True
        return out

    def add_sample(self, t_ns: int, T: np.ndarray, keep_s: float, T_raw: np.ndarray | None = None) -> None:
        if self.samples_T:
            d = T[:3, 3] - self.samples_T[-1][:3, 3]
            self.path_m += math.sqrt(float(d @ d))  # np.linalg.norm(d), without its overhead
        self.samples_t.append(t_ns)
        self.samples_T.append(T)
        self.samples_raw.append(T if T_raw is None else T_raw)
        if len(self.samples_t) > 64 and seconds(t_ns - self.samples_t[0]) > keep_s:
            cut = bisect.bisect_left(self.samples_t, t_ns - int(keep_s * 1e9))
            cut = min(cut, len(self.samples_t) - 2)
            if cut > 0:
                del self.samples_t[:cut]
                del self.samples_T[:cut]
                del self.samples_raw[:cut]

    def local_pose_at(self, t_ns: int, max_gap_s: float, max_extrap_s: float, raw: bool = False) -> np.ndarray | None:
        """Odometry pose at ``t_ns``: interpolated, or extrapolated past the newest sample."""
        ts = self.samples_t
        if not ts:
            return None
        Ts = self.samples_raw if raw else self.samples_T
        if len(Ts) != len(ts):
            return None
        i = bisect.bisect_left(ts, t_ns)
        if i < len(ts) and ts[i] == t_ns:
            return Ts[i]
        if i == 0:
            return None
        if i == len(ts):
            dt_s = seconds(t_ns - ts[-1])
            if dt_s > max_extrap_s:
                return None
            if len(ts) < 2:
                return Ts[-1] if dt_s <= 0.05 else None
            span = ts[-1] - ts[-2]
            if seconds(span) > max_gap_s:
                return None
            return interpolate_T(Ts[-2], Ts[-1], (t_ns - ts[-2]) / span, self._twist(len(ts) - 1, raw))
        span = ts[i] - ts[i - 1]
        if seconds(span) > max_gap_s:
            return None
        return interpolate_T(Ts[i - 1], Ts[i], (t_ns - ts[i - 1]) / span, self._twist(i, raw))

    def _twist(self, i: int, raw: bool) -> np.ndarray:
        """``twist_T`` from sample ``i - 1`` to sample ``i`` (kept for the pairs asked recently)."""
        key = (self.samples_t[i - 1], raw)
        xi = self._twists.get(key)
        if xi is None:
            if len(self._twists) >= 64:
                self._twists.clear()
            Ts = self.samples_raw if raw else self.samples_T
            Ta, Tb, pp = Ts[i - 1], Ts[i], self.prepared
            # kept across re-fusions for the poses as fed only (scaled ones are new every run)
            if pp is not None and (raw or (Ta is self.samples_raw[i - 1] and Tb is self.samples_raw[i])):
                xi = self._twists[key] = pp.twist(Ta, Tb)
            else:
                xi = self._twists[key] = twist_T(Ta, Tb)
        return xi


def _gershgorin_psd(C: np.ndarray, A: np.ndarray) -> bool:
    """Whether the symmetric part of ``C`` (non-negative diagonal, ``A = |C|``) is positive
    semi-definite by Gershgorin's discs: every diagonal entry at least the sum of its row's
    off-diagonal magnitudes, bounded by the mean of ``A``'s row and column sums. Sufficient, not
    necessary (False says nothing): the per-sample check's cheap path before the eigenvalues."""
    d = C.diagonal()
    return bool((2.0 * d - 0.5 * (A.sum(axis=0) + A.sum(axis=1))).min() >= 0.0)


_COV_NONE, _COV_ZERO, _COV_OK = "none", "all zero", "usable"  # covariance_problem's verdicts besides a reason


def pose_problem(o: OdometrySample) -> str | None:
    """What is wrong with a sample's pose (None: a finite 4x4 with an orthonormal rotation)."""
    T = np.asarray(o.T_odom_body)
    if T.shape != (4, 4) or not math.isfinite(float(T.sum())):
        return "non-finite or malformed pose"
    R = T[:3, :3]
    if float(np.abs(R.T @ R - _I3).max()) > 1e-3:
        return "rotation not orthonormal"
    return None


def covariance_problem(cov: np.ndarray | None) -> str:
    """The verdict on a sample's covariance: ``_COV_NONE`` (none given), ``_COV_ZERO`` (all zero:
    none either), ``_COV_OK``, or why it is unusable (malformed, NaN or infinite, a negative
    variance, not positive semi-definite)."""
    if cov is None:
        return _COV_NONE
    C = np.asarray(cov, dtype=float)
    A = np.abs(C) if C.shape == (6, 6) else None
    c_max = float(A.max()) if A is not None else 0.0  # NaN or inf where any entry is
    if A is None:
        return "malformed"
    if not math.isfinite(c_max):
        return "NaN or infinite"
    if c_max == 0.0:
        return _COV_ZERO
    if float(C.diagonal().min()) < 0.0:
        return "with a negative variance"
    if not _gershgorin_psd(C, A) and np.linalg.eigvalsh(0.5 * (C + C.T))[0] < -1e-9 * max(1.0, c_max):
        return "not positive semi-definite"
    return _COV_OK


@dataclass
class Keyframe:
    t_ns: int
    piece: int
    T_odom_body: np.ndarray
    cov_ros: np.ndarray | None  # the source's covariance of this sample
    cov_sum_ros: np.ndarray | None = None  # sum of the per-sample covariances since the previous keyframe
    fixed_T_enu: np.ndarray | None = None  # for keyframes that never entered the graph
    # variance (rad^2) about the odometry's up that the yaw-rate correction's uncertainty adds to
    # the step from the piece's previous keyframe (``OdometryTrack.add_keyframe``)
    yaw_rate_var_rad2: float = 0.0
    # the rotation sigma of that step from the measured heading random walk (rad), used in
    # place of the configured one when the source gives no covariance; None: not measured
    rotation_sigma_rad: float | None = None

    @functools.cached_property
    def T_body_odom(self) -> np.ndarray:
        """``inv_T(T_odom_body)`` (every fix tied to the keyframe and every solve ask for it)."""
        return inv_T(self.T_odom_body)


class OdometryTrack:
    """Every piece and keyframe so far, the current piece, and the newest valid sample."""

    def __init__(
        self, config: GlobalFusionConfig, skipped: Counter[str], prepared: PreparedInputs | None = None
    ) -> None:
        self.config = config
        self._skipped = skipped
        self.prepared = prepared  # per-sample results kept across re-fusions (``prepared``)
        self.pieces: list[OdomPiece] = []
        self.piece: OdomPiece | None = None  # the current piece (None while the odometry is down)
        self.kfs: list[Keyframe] = []
        self.last: OdometrySample | None = None  # newest valid sample (scaled when in a piece)
        self._rates_cache: tuple | None = None
        self._had_cov = False  # a sample with a usable covariance was seen
        self._pose_cache: tuple | None = None
        self.heading = HeadingDrift(config)

    @property
    def current(self) -> OdomPiece:
        """The current piece, where the caller knows there is one (AssertionError otherwise)."""
        assert self.piece is not None, "no current odometry piece"
        return self.piece

    @property
    def newest(self) -> OdometrySample:
        """The newest valid sample, where the caller knows there is one."""
        assert self.last is not None, "no odometry sample yet"
        return self.last

    # ------------------------------------------------------------------ samples
    def valid(self, o: OdometrySample) -> bool:
        """Whether ``o`` is usable (else counted in ``skipped`` by reason)."""
        pp = self.prepared
        why = pose_problem(o) if pp is None else pp.pose_problem(o, pose_problem)
        if why is not None:
            self._skipped[f"odometry: {why}"] += 1
            return False
        if self.last is not None and o.t_ns <= self.last.t_ns:
            what = "duplicate" if o.t_ns == self.last.t_ns else "backwards"
            self._skipped[f"odometry: {what} stamp"] += 1
            return False
        return True

    def checked_covariance(self, o: OdometrySample) -> OdometrySample:
        """``o`` with an unusable covariance taken out (its keyframe step then carries the configured
        sigmas), counted in ``skipped`` by reason: NaN or infinite, a negative variance, not positive
        semi-definite, or missing where the stream had one. An all-zero covariance means none."""
        pp = self.prepared
        why = covariance_problem(o.cov_pose) if pp is None else pp.covariance_problem(o, covariance_problem)
        if why is _COV_NONE:
            if self._had_cov and not o.failed:
                self._skipped[f"odometry: covariance missing in part of the stream: {_SIGMAS}"] += 1
            return o
        if why is not _COV_ZERO:
            self._had_cov = True
            if why is _COV_OK:
                return o
            self._skipped[f"odometry: covariance {why}: {_SIGMAS}"] += 1
        return dataclasses.replace(o, cov_pose=None) if pp is None else pp.without_covariance(o)

    def start_piece(self, o: OdometrySample) -> OdomPiece:
        """A new current piece from its first sample."""
        p = OdomPiece(len(self.pieces), o.segment_id, o.t_ns, prepared=self.prepared)
        p.raw_last = o.T_odom_body
        p.add_sample(o.t_ns, o.T_odom_body, self.config.smoother_lag_s + 5.0)
        self.pieces.append(p)
        self.piece = p
        return p

    def split_piece(self, t_from_ns: int) -> OdomPiece:
        """A new current piece holding the current one's samples from just before ``t_from_ns``."""
        old = self.piece
        assert old is not None, "split_piece needs a current piece"
        i0 = max(bisect.bisect_left(old.samples_t, t_from_ns) - 1, 0)
        p = OdomPiece(len(self.pieces), old.source_segment, old.samples_t[i0], prepared=self.prepared)
        p.samples_t = old.samples_t[i0:]
        p.samples_T = old.samples_T[i0:]
        p.samples_raw = old.samples_raw[i0:]
        p.scale, p.raw_last = old.scale, old.raw_last
        self.pieces.append(p)
        self.piece = p
        return p

    def continue_piece(self, o: OdometrySample) -> OdometrySample:
        """Add a healthy sample to the current piece; returns it with the scale correction applied."""
        p = self.piece
        assert p is not None, "continue_piece needs a current piece"
        T_raw = o.T_odom_body
        o = self._scaled(p, o)
        self.last = o
        p.add_sample(o.t_ns, o.T_odom_body, self.config.smoother_lag_s + 5.0, T_raw)
        p.add_cov(o.cov_pose)
        return o

    def _scaled(self, p: OdomPiece, o: OdometrySample) -> OdometrySample:
        """The sample with the piece's scale correction applied to its increment."""
        raw_prev, p.raw_last = p.raw_last, o.T_odom_body
        rate = self.heading.applied_rad_s
        if p.scale == 1.0 and rate == 0.0 and raw_prev is not None and p.samples_T and p.samples_T[-1] is raw_prev:
            return o
        inc = relative_T(raw_prev, o.T_odom_body) if raw_prev is not None else np.eye(4)
        inc[:3, 3] *= p.scale
        T = p.samples_T[-1] @ inc
        if rate != 0.0 and p.samples_t:
            # the heading turned by the bias since the previous sample, about the frame's up
            T[:3, :3] = rot_z(rate * seconds(o.t_ns - p.samples_t[-1])) @ T[:3, :3]
        return dataclasses.replace(o, T_odom_body=T)

    def local_pose_at(self, p: OdomPiece, t_ns: int, raw: bool = False) -> np.ndarray | None:
        """Pose of piece ``p`` at ``t_ns`` within the configured gap and extrapolation limits
        (the gate and the attachment of a fix ask for the same one: the last answer is kept
        while the piece has no new sample)."""
        key = (p.id, t_ns, raw, p.samples_t[-1] if p.samples_t else 0)
        if self._pose_cache is not None and self._pose_cache[0] == key:
            return self._pose_cache[1]
        c = self.config
        T = p.local_pose_at(t_ns, c.gating.max_fix_to_odom_gap_s, c.max_extrapolation_s, raw=raw)
        self._pose_cache = (key, T)
        return T

    # ------------------------------------------------------------------ keyframes
    def keyframe_due(self, o: OdometrySample) -> bool:
        """Whether ``o`` is far enough (time, distance, rotation) from the piece's newest keyframe."""
        assert self.piece is not None, "keyframe_due needs a current piece"
        last = self.kfs[self.piece.kfs[-1]]
        c = self.config
        if seconds(o.t_ns - last.t_ns) >= c.keyframe_interval_s:
            return True
        Ta, Tb = last.T_odom_body, o.T_odom_body
        d = Tb[:3, 3] - Ta[:3, 3]  # the distance is the same in either frame
        if math.sqrt(float(d @ d)) >= c.keyframe_distance_m:
            return True
        return math.degrees(rotation_angle_between_rad(Ta[:3, :3], Tb[:3, :3])) >= c.keyframe_rotation_deg

    def add_keyframe(self, p: OdomPiece, kf: Keyframe) -> int:
        """Append ``kf`` to piece ``p``; returns its index. The step from the piece's previous
        keyframe gets the yaw variance of the rate correction's uncertainty (its variance times
        the step's duration times ``odom_yaw_rate_horizon_s``: per step independent, it adds up to
        the rate's error over a gap of that horizon) and the rotation sigma of the measured heading
        random walk."""
        h = self.heading
        if p.kfs:
            prev = self.kfs[p.kfs[-1]]
            dt_s = seconds(kf.t_ns - prev.t_ns)
            kf.yaw_rate_var_rad2 = h.applied_sigma_rad_s**2 * dt_s * self.config.odom_yaw_rate_horizon_s
            q = h.measured_q if self.config.odom_yaw_noise_measured else None
            if q is not None:
                d = kf.T_odom_body[:3, 3] - prev.T_odom_body[:3, 3]
                kf.rotation_sigma_rad = math.sqrt(q * math.sqrt(float(d @ d)))
        idx = len(self.kfs)
        self.kfs.append(kf)
        p.kfs.append(idx)
        return idx

    # ------------------------------------------------------------------ rates and scale
    def add_heading_fix(self, p: OdomPiece, fix: CheckedFix, t_true_ns: int, lever_m: np.ndarray) -> None:
        """A fused fix for the heading drift (``yaw_rate.HeadingDrift``) with the raw odometry
                antenna position at its true time (positions interpolated linearly, or extrapolated as far as
        ``local_pose_at`` would, the lever arm turned
                by the nearer sample's rotation: centimetres against the fix's metres, at a fraction of
                ``local_pose_at``'s cost)."""
        if not self.heading.enabled:
            return
        ts, Ts = p.samples_t, p.samples_raw
        i = bisect.bisect_left(ts, t_true_ns)
        if i == len(ts):  # past the newest sample: extrapolated from the last two, a little
            if seconds(t_true_ns - ts[-1]) > self.config.max_extrapolation_s:
                return
            i -= 1
        if i == 0 or len(Ts) != len(ts):
            return
        t0, t1 = ts[i - 1], ts[i]
        if seconds(t1 - t0) > self.config.gating.max_fix_to_odom_gap_s:
            return
        u = (t_true_ns - t0) / (t1 - t0)
        A, B = Ts[i - 1], Ts[i]
        R = A[:3, :3] if u < 0.5 else B[:3, :3]
        p_odom = (1.0 - u) * A[:3, 3] + u * B[:3, 3] + R @ lever_m
        C = fix.cov_enu_m2
        self.heading.add_fix(p.id, seconds(fix.t_ns), p.path_m, p_odom, fix.p_enu_m, 0.5 * float(C[0, 0] + C[1, 1]))

    def speed_change_mps(self, p: OdomPiece | None) -> float:
        """Change of speed over the piece's kept samples (up to ``calibration.excitation_window_s``):
        the range between the 10th and 90th percentiles of the speeds over 0.2 s steps (m/s)."""
        if p is None or len(p.samples_t) < 2:
            return 0.0
        t_s = np.asarray(p.samples_t, dtype=float) * 1e-9
        grid = np.arange(max(t_s[0], t_s[-1] - self.config.calibration.excitation_window_s), t_s[-1], 0.2)
        if grid.size < 3:
            return 0.0
        idx = np.unique(np.searchsorted(t_s, grid))
        idx = idx[idx < t_s.size]
        if idx.size < 3:
            return 0.0
        P = np.array([p.samples_T[i][:3, 3] for i in idx])
        speeds = np.linalg.norm(np.diff(P, axis=0), axis=1) / np.maximum(np.diff(t_s[idx]), 1e-3)
        lo, hi = np.percentile(speeds, [10.0, 90.0])
        return float(hi - lo)

    def body_rates(self, p: OdomPiece, t_ns: int, T_at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Body-frame velocity and angular rate at ``t_ns`` from finite differences of the odometry."""
        key = (p.id, t_ns, p.samples_t[-1] if p.samples_t else 0)  # the gating and the attachment of a fix ask twice
        if self._rates_cache is not None and self._rates_cache[0] == key:
            return self._rates_cache[1]
        out = self._body_rates_uncached(p, t_ns, T_at)
        self._rates_cache = (key, out)
        return out

    def _body_rates_uncached(self, p: OdomPiece, t_ns: int, T_at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        h = int(c.calibration.velocity_window_s * 1e9)
        gap, ex = c.gating.max_fix_to_odom_gap_s, c.max_extrapolation_s
        Ta, Tb = p.local_pose_at(t_ns - h, gap, ex), p.local_pose_at(t_ns + h, gap, ex)
        if Tb is None:
            Ta, Tb = p.local_pose_at(t_ns - 2 * h, gap, ex), T_at
        if Ta is None:
            return np.zeros(3), np.zeros(3)
        dt = 2 * h * 1e-9
        v_b = T_at[:3, :3].T @ (Tb[:3, 3] - Ta[:3, 3]) / dt
        w_b = np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(Ta[:3, :3].T @ Tb[:3, :3])), dtype=float) / dt
        return v_b, w_b

    def add_scale_fix(self, p: OdomPiece, fix: CheckedFix, t_true_ns: int, lever_m: np.ndarray) -> None:
        """A fused fix for the residual-scale fit of piece ``p`` with the raw odometry antenna
        position at its true time; the fit runs every 50 pairs (it costs ~1 ms)."""
        T_loc = self.local_pose_at(p, t_true_ns, raw=True)
        if T_loc is None:
            return
        p.scale_pairs.append(ScalePair(fix.t_ns, T_loc[:3, :3] @ lever_m + T_loc[:3, 3], fix.p_enu_m, fix.sigma_rms_m))
        p.scale_count += 1
        if p.scale_count % 50 == 0:
            self._update_scale(p)

    def _update_scale(self, p: OdomPiece) -> None:
        """Residual odometry scale from the GNSS track (weighted 2-D similarity fit over a window)."""
        c = self.config
        t_end = p.scale_pairs[-1].t_ns
        pairs = [q for q in p.scale_pairs if seconds(t_end - q.t_ns) <= c.scale_window_s]
        p.scale_pairs = pairs
        if len(pairs) < 20:
            return
        a = np.array([q.p_odom_antenna_m[:2] for q in pairs])
        b = np.array([q.p_enu_m[:2] for q in pairs])
        w = 1.0 / np.maximum(np.array([q.sigma_rms_m for q in pairs]), 0.1) ** 2
        wn = w / w.sum()
        A = a - wn @ a
        B = b - wn @ b
        var_a = float(np.sum(wn * np.sum(A * A, axis=1)))
        if math.sqrt(var_a) < c.scale_min_distance_m / 3.0:
            return
        num = float(np.sum(wn * (B[:, 1] * A[:, 0] - B[:, 0] * A[:, 1])))
        den = float(np.sum(wn * (B[:, 0] * A[:, 0] + B[:, 1] * A[:, 1])))
        s_abs = math.hypot(num, den) / var_a  # raw odometry -> ENU scale over the window
        s_abs = min(max(s_abs, 0.8), 1.25)
        p.scale += 0.5 * (s_abs - p.scale)  # low-pass: fits on overlapping windows


def between_cov(
    a: Keyframe,
    b: Keyframe,
    config: GlobalFusionConfig,
    scale_in_graph: bool,
    noise_scale: float = 1.0,
    forms: Counter[str] | None = None,
) -> np.ndarray:
    """Relative-pose covariance (Pose3 tangent order) of keyframes a -> b.

    From the source's covariance when it has one (``odom_covariance``), plus the per-metre
    terms ``odom_sigma_*_per_m`` for what sources do not report (scale error); otherwise the
    configured sigmas plus the per-metre terms, times ``noise_scale`` (``odom_noise``); there the
    rotation sigma is the measured heading random walk's when ``b`` carries one
    (``Keyframe.rotation_sigma_rad``), within ``odom_yaw_noise_bounds`` of the configured one. In
    every form the yaw-rate correction's variance (``Keyframe.yaw_rate_var_rad2``) is added about
    the odometry's up. The form used is counted in ``forms`` ("absolute", "per-step", "configured sigmas"). While the
    odometry scale is a state of the graph (``calibration.estimate_odom_scale``) the translation
    per-metre term is left out of the source's covariance: it stood for that scale error, and
    counted twice it lets the track bend to the fixes.
    """
    rel = a.T_body_odom @ b.T_odom_body  # relative_T(a.T_odom_body, b.T_odom_body)
    c = config
    dist = float(np.linalg.norm(rel[:3, 3]))
    st_m = c.odom_sigma_translation_per_m * dist
    sr_m = c.odom_sigma_rotation_rad_per_m * dist
    ft, fr = c.odom_min_sigma_translation_m, c.odom_min_sigma_rotation_rad
    st_src = 0.0 if scale_in_graph else st_m  # on a source covariance
    extra = np.diag([sr_m * sr_m + fr * fr] * 3 + [st_src * st_src + ft * ft] * 3)
    if b.yaw_rate_var_rad2 > 0.0:
        up_a = a.T_odom_body[2, :3]  # the odometry frame's up in body a
        yaw_rate = b.yaw_rate_var_rad2 * np.outer(up_a, up_a)
        extra[:3, :3] += yaw_rate
    mode = c.odom_covariance
    if mode in ("auto", "absolute") and a.cov_ros is not None and b.cov_ros is not None:
        # a growing (dead-reckoning) covariance: the increment's covariance is the difference,
        # expressed in the odometry frame; the factor's tangent is in body a
        d = ros_to_tangent_cov(np.asarray(b.cov_ros) - np.asarray(a.cov_ros))
        Ra = a.T_odom_body[:3, :3]
        G = np.zeros((6, 6))
        G[:3, :3] = Ra.T
        G[3:, 3:] = Ra.T
        d = G @ d @ G.T
        d = 0.5 * (d + d.T)
        if is_pd(d):
            _count(forms, "absolute")
            return d + extra
    if mode in ("auto", "per-step") and b.cov_sum_ros is not None:
        # per-sample covariances of each pose relative to the previous one: they add up
        d = ros_to_tangent_cov(b.cov_sum_ros)
        d = 0.5 * (d + d.T)
        if is_pd(d):
            _count(forms, "per-step")
            return d + extra
    _count(forms, "configured sigmas")
    st = noise_scale * math.hypot(c.odom_sigma_translation_m, st_m)
    sr_conf = math.hypot(c.odom_sigma_rotation_rad, sr_m)
    if b.rotation_sigma_rad is not None:
        lo, hi = c.odom_yaw_noise_bounds
        sr_conf = min(max(math.hypot(b.rotation_sigma_rad, fr), lo * sr_conf), hi * sr_conf)
    sr = noise_scale * sr_conf
    out = np.diag([sr * sr] * 3 + [st * st] * 3)
    if b.yaw_rate_var_rad2 > 0.0:
        out[:3, :3] += yaw_rate
    return out


def _count(forms: Counter[str] | None, form: str) -> None:
    if forms is not None:
        forms[form] += 1
