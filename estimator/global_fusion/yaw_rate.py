"""How the odometry's heading drifts against ENU: a yaw-rate bias and a yaw random walk,
measured online from the fused fixes.

Wheel + gyro odometry and VIO turn their frame slowly against the world: a gyro bias makes the
heading offset between the odometry frame and ENU change at a nearly constant rate, and the
per-step heading noise makes it wander. Neither is in a source's covariance (VINS-Fusion
publishes none). Both show in the fused fixes against the odometry's own (raw) antenna track.

Chunks. Consecutive fused fixes on one odometry piece are grouped into chunks of ``chunk_s``
(a gap of more than ``MAX_FIX_GAP_S`` or a new piece closes one). A chunk whose fixes spread at
least ``MIN_SPREAD_M`` (rms distance from their centroid) gives the heading offset over it: the
angle of the weighted 2-D Procrustes fit of the raw odometry antenna positions onto the fixes
(centred; the odometry's scale error does not move the angle), with variance
``1 / sum(|a_i|^2 / sigma_i^2)`` (``a_i`` the centred odometry positions, ``sigma_i`` the
fix's horizontal per-axis sigma), stamped at the chunk's mean time and its mean distance
travelled on the piece.

Rate. The offset of the chunks of a piece is ``alpha + r t`` plus a random walk (the odometry's
heading noise, growing with the distance driven: ``q`` below) plus each chunk's angle noise: a
Kalman filter on (offset, rate), the offset's process noise between two chunks ``q ds`` (``ds``
the distance between their mean stamps), the rate's ``(0.1 max_rad_s)^2 / window_s`` per second (a
slowly varying bias), its prior 0 +- ``max_rad_s``. A new piece (a reset gives the odometry a
new frame, not a new gyro) restarts the offset and keeps the rate. The filter's rate variance, times the
mean normalised innovation squared of the chunks when above 1 (from a prior 1 worth ``PRIOR_NIS``
chunks, fading like the walk's sums: chunk angles noisier than their variance says), is the
honest one: where the random walk dwarfs the bias the rate stays uncertain (a plain
regression of the offsets on time would take the walk for a rate with an error bar several times
too small). The rate used (``applied_rad_s``) is the filter's bounded by ``max_rad_s``, and 0
unless it is ``min_sigmas`` standard errors from zero with at least ``MIN_CHUNKS`` chunks and
``MIN_FUSED_S`` of fused time between consecutive chunks (the time across a GNSS gap does not
count: a heading change across an outage, where turns and unmodelled jumps hide, must not decide
the rate alone) (once used, until it falls below ``min_sigmas - 1``).

Random walk. Over three consecutive chunks ``a, b, c`` of a piece the second difference of the
offsets is free of the rate: ``E[(theta_c - 2 theta_b + theta_a)^2] = q ds / 2 + v_a + 4 v_b +
v_c`` (``ds`` the distance from ``a`` to ``c``; a chunk's offset is the walk's mean over the
chunk, and the second difference of the means of adjacent windows of length ``L`` has variance
``q L``). ``q`` (rad^2 per metre) is the ratio of the sums of the excess and of ``ds`` (each
squared difference clipped at 4x what the model explains), from a prior worth ``PRIOR_M`` metres
at the configured per-keyframe rotation variance spread over a keyframe distance, fading over
``MEMORY_PAIRS`` triples, at least ``Q_FLOOR`` of the prior (a walk measured as zero would make
the rate's error bar too small); ``measured_q`` is None until ``MIN_PAIRS`` triples have spoken.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gvio.estimator.config import GlobalFusionConfig


@dataclass(frozen=True, slots=True)
class HeadingChunk:
    """The heading offset (odometry -> ENU, rad) of one chunk of fused fixes."""

    piece: int
    t_s: float  # mean fix time
    path_m: float  # mean distance travelled on the piece
    span_m: float  # distance travelled from its first fix to its last
    angle_rad: float  # unwrapped against the piece's previous chunk
    var_rad2: float


class HeadingDrift:
    """The odometry's yaw-rate bias and yaw random walk from the fused fixes."""

    MAX_FIX_GAP_S = 2.0  # a longer gap between fused fixes closes a chunk
    MIN_SPREAD_M = 10.0  # rms spread of a chunk's fixes below this: no heading from it
    MIN_CHUNKS = 6  # chunks in the window before a rate is used
    MIN_FUSED_S = 120.0  # and the fused time between consecutive chunks (gaps not counted)
    MIN_PAIRS = 3  # chunk pairs before the random walk is measured
    Q_FLOOR = 1e-3  # the walk at least this fraction of the prior (its sigma 30x below it)
    PRIOR_M = 10.0  # weight of the random walk's prior, as metres driven
    PRIOR_NIS = 5.0  # weight of the prior normalised innovation squared 1, as chunks
    MEMORY_PAIRS = 30.0  # chunk pairs over which the random walk's sums fade (1/e)

    def __init__(self, config: GlobalFusionConfig) -> None:
        self.enabled = config.odom_yaw_rate_estimate or config.odom_yaw_noise_measured
        self._chunk_s = config.odom_yaw_rate_chunk_s
        self._window_s = config.odom_yaw_rate_window_s
        self._max_rad_s = config.odom_yaw_rate_max_rad_s
        self._min_sigmas = config.odom_yaw_rate_min_sigmas
        self._use_rate = config.odom_yaw_rate_estimate
        # prior q: the configured rotation variance of a keyframe step spread over its distance
        q0 = (config.odom_sigma_rotation_rad**2) / config.keyframe_distance_m + config.odom_sigma_rotation_rad_per_m**2
        self._q0 = q0
        self._q_num = self.PRIOR_M * q0
        self._q_den = self.PRIOR_M
        self._fade = 1.0 - 1.0 / self.MEMORY_PAIRS
        self.pairs = 0
        self.chunks: list[HeadingChunk] = []
        self._open: list[tuple[int, float, float, float, float, float, float, float]] = []  # piece, t, path, a, b, var
        # Kalman filter on (offset of the current piece, rate), the rate's prior 0 +- max_rad_s
        self._x = np.zeros(2)
        self._P = np.diag([1e4, self._max_rad_s**2])
        self._q_rate = (0.1 * self._max_rad_s) ** 2 / self._window_s  # the rate's own drift, per s
        self._n = 0
        self._fused_s = 0.0  # time between consecutive chunks without a gap between them
        self._nis_num = self._nis_den = self.PRIOR_NIS  # faded sums of the normalised innovations
        self.rate_rad_s = 0.0  # the filter's rate
        self.rate_sigma_rad_s = math.inf  # its standard error
        self.applied_rad_s = 0.0  # the rate the odometry is corrected by
        self.applied_sigma_rad_s = 0.0

    @property
    def measured_q(self) -> float | None:
        """The odometry's heading random walk (rad^2 per metre), once measured."""
        return self._q() if self.pairs >= self.MIN_PAIRS else None

    def _q(self) -> float:
        """The walk's estimate, at least ``Q_FLOOR`` of the prior (the sums can go negative)."""
        return max(self._q_num / self._q_den, self.Q_FLOOR * self._q0)

    def add_fix(
        self, piece: int, t_s: float, path_m: float, p_odom_m: np.ndarray, p_enu_m: np.ndarray, var_h_m2: float
    ) -> None:
        """One fused fix: the raw odometry antenna position at its true time and the fix (m)."""
        if not self.enabled or not (math.isfinite(var_h_m2) and var_h_m2 > 0.0):
            return
        if self._open:
            last = self._open[-1]
            if last[0] != piece or t_s - last[1] > self.MAX_FIX_GAP_S or t_s - self._open[0][1] >= self._chunk_s:
                self._close()
        self._open.append(
            (piece, t_s, path_m, float(p_odom_m[0]), float(p_odom_m[1]), float(p_enu_m[0]), float(p_enu_m[1]), var_h_m2)
        )

    def _close(self) -> None:
        rows, self._open = self._open, []
        if len(rows) < 5:
            return
        M = np.array([r[1:] for r in rows])  # t, path, ax, ay, bx, by, var
        w = 1.0 / M[:, 6]
        wn = w / w.sum()
        A = M[:, 2:4] - wn @ M[:, 2:4]
        B = M[:, 4:6] - wn @ M[:, 4:6]
        a2 = np.sum(A * A, axis=1)
        if math.sqrt(float(wn @ a2)) < self.MIN_SPREAD_M:
            return
        num = float(np.sum(w * (A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0])))
        den = float(np.sum(w * (A[:, 0] * B[:, 0] + A[:, 1] * B[:, 1])))
        angle = math.atan2(num, den)
        var = 1.0 / float(np.sum(w * a2))
        piece = rows[0][0]
        prev = next((c for c in reversed(self.chunks) if c.piece == piece), None)
        if prev is not None:  # unwrap against the piece's previous chunk
            angle = prev.angle_rad + math.remainder(angle - prev.angle_rad, 2.0 * math.pi)
        span = float(M[-1, 1] - M[0, 1])
        chunk = HeadingChunk(piece, float(M[:, 0].mean()), float(M[:, 1].mean()), span, angle, var)
        self.chunks.append(chunk)
        self.chunks = [c for c in self.chunks if chunk.t_s - c.t_s <= self._window_s]
        before = next((c for c in reversed(self.chunks[:-1]) if c.piece == piece and c is not prev), None)
        if prev is not None and before is not None and chunk.t_s - before.t_s <= 5.0 * self._chunk_s:
            self._random_walk(before, prev, chunk)
        self._fit(chunk, prev)

    def _fit(self, chunk: HeadingChunk, prev: HeadingChunk | None) -> None:
        """One chunk into the Kalman filter on (offset, rate)."""
        q = self._q()
        x, P = self._x, self._P
        if prev is None:  # a new piece: a new frame, the same rate
            x = np.array([chunk.angle_rad, x[1]])
            P = np.array([[1e4, 0.0], [0.0, P[1, 1]]])
        else:
            dt = chunk.t_s - prev.t_s
            F = np.array([[1.0, dt], [0.0, 1.0]])
            # the walk between the two chunks' means, q ds: over n chunks it sums to the walk's
            # variance between the first and the last (adjacent differences of window means are
            # positively correlated; q (ds - L / 3) each, exact for one, would sum to too little)
            Q = np.diag([q * max(chunk.path_m - prev.path_m, 0.0), self._q_rate * dt])
            x = F @ x
            P = F @ P @ F.T + Q
            S = P[0, 0] + chunk.var_rad2
            K = P[:, 0] / S
            nu = chunk.angle_rad - x[0]
            self._nis_num = self._fade * self._nis_num + nu * nu / S
            self._nis_den = self._fade * self._nis_den + 1.0
            x = x + K * nu
            P = P - np.outer(K, P[0, :])
            self._n += 1
            if dt <= 2.5 * self._chunk_s:
                self._fused_s += dt
        self._x, self._P = x, 0.5 * (P + P.T)
        nis = max(1.0, self._nis_num / self._nis_den)  # the innovations larger than the model says
        self.rate_rad_s, self.rate_sigma_rad_s = float(x[1]), math.sqrt(max(float(P[1, 1]), 0.0) * nis)
        enough = self._n + 1 >= self.MIN_CHUNKS and self._fused_s >= self.MIN_FUSED_S
        r, se = self.rate_rad_s, self.rate_sigma_rad_s
        need = self._min_sigmas - (1.0 if self.applied_rad_s != 0.0 else 0.0)  # one sigma of hysteresis
        if self._use_rate and enough and abs(r) >= need * se:
            self.applied_rad_s = min(max(r, -self._max_rad_s), self._max_rad_s)
            self.applied_sigma_rad_s = se
        else:
            self.applied_rad_s, self.applied_sigma_rad_s = 0.0, 0.0

    def _random_walk(self, a: HeadingChunk, b: HeadingChunk, c: HeadingChunk) -> None:
        """Three consecutive chunks of a piece: their second difference is free of the rate."""
        ds = c.path_m - a.path_m
        if ds <= 1.0:
            return
        rate_left = self.rate_rad_s * ((c.t_s - b.t_s) - (b.t_s - a.t_s))  # unequal spacing
        d2 = c.angle_rad - 2.0 * b.angle_rad + a.angle_rad - rate_left
        v = a.var_rad2 + 4.0 * b.var_rad2 + c.var_rad2
        q = self._q()
        excess = 2.0 * (min(d2 * d2, 4.0 * (0.5 * q * ds + v)) - v)
        self._q_num = self._fade * self._q_num + excess
        self._q_den = self._fade * self._q_den + ds
        self.pairs += 1

    def summary(self) -> dict:
        """For ``metrics.json``: the rate (fit, used) and the random walk."""
        q = self.measured_q
        return {
            "chunks": len(self.chunks),
            "rate_rad_s": round(self.rate_rad_s, 7),
            "rate_sigma_rad_s": round(self.rate_sigma_rad_s, 7) if math.isfinite(self.rate_sigma_rad_s) else None,
            "applied_rad_s": round(self.applied_rad_s, 7),
            "yaw_noise_rad_per_sqrt_m": round(math.sqrt(q), 6) if q is not None else None,
            "random_walk_pairs": self.pairs,
        }
