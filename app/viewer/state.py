"""Shared state of one viewer session: the replay's results, playback, parameters and outages.

Everything here is touched by several threads (the replay worker, the scene updater, viser's
callback pool, FastAPI's worker threads), so every mutable piece lives behind ``ViewerState.lock``
(one re-entrant lock: short critical sections, no I/O or solver work while holding it, so
concurrent slider changes cannot deadlock). Readers take copies (``snapshot``/``since``).

Times are integer nanoseconds of log time (``t_ns``); the API shows seconds since the start
of the log (``t_s``).
"""

from __future__ import annotations

import bisect
import logging
import math
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.geometry import R_from_quat_xyzw, quat_xyzw_from_R
from gvio.estimator.types import NS_PER_S, FusionMode, ModeChange

log = logging.getLogger(__name__)

#: Display name and colour (hex) of each fusion mode; the badge, the timeline and the
#: trajectory colours all use this table.
MODE_STYLE: dict[FusionMode, tuple[str, str]] = {
    FusionMode.INITIALIZING: ("Initialising", "#8c8c8c"),
    FusionMode.FUSED: ("Fused", "#1e9e4a"),
    FusionMode.VIO_ONLY: ("VIO-only", "#e8740c"),
    FusionMode.GNSS_ONLY: ("GNSS-only", "#2b6fd6"),
}
MODE_CODES: list[FusionMode] = list(MODE_STYLE)  # int code <-> mode, for compact arrays


def mode_code(mode: FusionMode) -> int:
    return MODE_CODES.index(FusionMode(mode))


def mode_rgb(mode: FusionMode) -> tuple[int, int, int]:
    h = MODE_STYLE[FusionMode(mode)][1]
    return int(h[1:3], 16), int(h[3:5], 16), int(h[5:7], 16)


# ----------------------------------------------------------------------------------------------
# Parameters the user can change live
# ----------------------------------------------------------------------------------------------
class GatingParams(BaseModel):
    """The gating thresholds exposed as sliders and at ``/api/params`` (bounds = slider range).

    No defaults here: the values always come from the configuration (``from_config``).
    """

    model_config = ConfigDict(extra="forbid")

    sigma_rms_threshold_m: float = Field(..., ge=0.1, le=50.0, description="sigma_RMS gate (m), Eq. 21")
    chi2_confidence: float = Field(..., ge=0.5, le=0.9999, description="chi-square test confidence, Eq. 23")
    chi2_window: int = Field(..., ge=1, le=20, description="fixes in the chi-square window (3p DOF)")
    max_translation_jump_m: float = Field(..., ge=0.1, le=50.0, description="VIO translation jump (m)")
    max_vertical_jump_m: float = Field(..., ge=0.05, le=20.0, description="VIO vertical jump (m)")
    max_rotation_jump_deg: float = Field(..., ge=1.0, le=180.0, description="VIO rotation jump (deg)")
    huber_k: float = Field(..., ge=0.1, le=10.0, description="Huber kernel parameter")

    @classmethod
    def bounds(cls) -> dict[str, tuple[float, float]]:
        """name -> (min, max): the slider ranges and the API's validation."""
        out = {}
        for name, f in cls.model_fields.items():
            lo = next(m.ge for m in f.metadata if hasattr(m, "ge"))
            hi = next(m.le for m in f.metadata if hasattr(m, "le"))
            out[name] = (float(lo), float(hi))
        return out

    @classmethod
    def from_config(cls, cfg: GlobalFusionConfig) -> GatingParams:
        """The thresholds of a configuration (clamped into the slider ranges, with a warning)."""
        values = {
            "sigma_rms_threshold_m": cfg.gating.sigma_rms_threshold_m,
            "chi2_confidence": cfg.gating.chi2_confidence,
            "chi2_window": cfg.gating.chi2_window,
            "max_translation_jump_m": cfg.failure.max_translation_jump_m,
            "max_vertical_jump_m": cfg.failure.max_vertical_jump_m,
            "max_rotation_jump_deg": cfg.failure.max_rotation_jump_deg,
            "huber_k": cfg.huber_k,
        }
        for name, (lo, hi) in cls.bounds().items():
            v = values[name]
            if not lo <= v <= hi:
                values[name] = type(v)(min(max(v, lo), hi))
                log.warning(
                    "config %s = %s is outside the viewer's range [%s, %s]: using %s", name, v, lo, hi, values[name]
                )
        return cls(**values)

    def apply_to(self, cfg: GlobalFusionConfig) -> GlobalFusionConfig:
        """A copy of ``cfg`` with these thresholds (other fields kept)."""
        return cfg.model_copy(
            update={
                "huber_k": self.huber_k,
                "gating": cfg.gating.model_copy(
                    update={
                        "sigma_rms_threshold_m": self.sigma_rms_threshold_m,
                        "chi2_confidence": self.chi2_confidence,
                        "chi2_window": self.chi2_window,
                    }
                ),
                "failure": cfg.failure.model_copy(
                    update={
                        "max_translation_jump_m": self.max_translation_jump_m,
                        "max_vertical_jump_m": self.max_vertical_jump_m,
                        "max_rotation_jump_deg": self.max_rotation_jump_deg,
                    }
                ),
            },
            deep=True,
        )


@dataclass
class Outage:
    """A GNSS outage over log time [start_ns, end_ns); ``end_ns`` None = still cut."""

    id: int
    start_ns: int
    end_ns: int | None
    source: str = "user"  # "user" (interval list) or "live" (cut-now toggle)

    def contains(self, t_ns: int) -> bool:
        return t_ns >= self.start_ns and (self.end_ns is None or t_ns < self.end_ns)


# ----------------------------------------------------------------------------------------------
# Append-only result buffers
# ----------------------------------------------------------------------------------------------
class PoseBuffer:
    """Append-only columnar pose store (times, positions, quaternions wxyz, an int tag).

    The rotations are kept as appended and converted to quaternions when first asked for
    (``wxyz``: an export, a stored run), so recording a run costs no conversion and drawing its
    positions (``view(..., wxyz=False)``) none either; a row converts to the same quaternion
    whenever it is converted."""

    def __init__(self, capacity: int = 1024) -> None:
        self.n = 0
        self.t_ns = np.zeros(capacity, dtype=np.int64)
        self.p = np.zeros((capacity, 3))
        self.tag = np.zeros(capacity, dtype=np.int32)
        self._R = np.zeros((capacity, 3, 3))
        self._q = np.zeros((capacity, 4))
        self._nq = 0  # rows of ``_q`` converted from ``_R`` (or set)

    @classmethod
    def from_arrays(cls, t_ns: np.ndarray, p: np.ndarray, wxyz: np.ndarray, tag: np.ndarray) -> PoseBuffer:
        b = cls(max(len(t_ns), 1))
        b.n = b._nq = len(t_ns)
        b.t_ns[: b.n], b.p[: b.n], b._q[: b.n], b.tag[: b.n] = t_ns, p, wxyz, tag
        return b

    @property
    def wxyz(self) -> np.ndarray:
        """The quaternions (rows ``[0, n)`` valid), converted up to ``n`` now."""
        for i in range(self._nq, self.n):
            self._q[i] = wxyz_from_R(self._R[i])
        self._nq = max(self._nq, self.n)
        return self._q

    def _grow(self) -> None:
        cap = 2 * len(self.t_ns)
        for name in ("t_ns", "p", "tag", "_R", "_q"):
            old = getattr(self, name)
            new = np.zeros((cap,) + old.shape[1:], dtype=old.dtype)
            new[: self.n] = old[: self.n]
            setattr(self, name, new)

    def append(self, t_ns: int, T: np.ndarray, tag: int = 0) -> None:
        if self.n == len(self.t_ns):
            self._grow()
        i = self.n
        self.t_ns[i] = t_ns
        self.p[i] = T[:3, 3]
        self._R[i] = T[:3, :3]
        self.tag[i] = tag
        self.n += 1

    def view(
        self, start: int = 0, stop: int | None = None, wxyz: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Copies of rows [start, stop) (``wxyz=False``: the quaternions left out, an empty array)."""
        stop = self.n if stop is None else min(stop, self.n)
        s = slice(start, stop)
        q = self.wxyz[s].copy() if wxyz else np.zeros((0, 4))
        return self.t_ns[s].copy(), self.p[s].copy(), q, self.tag[s].copy()

    def prefix(self, n: int) -> PoseBuffer:
        """A copy of the first ``n`` rows (the part of a computed run the viewer shows)."""
        b = PoseBuffer(max(n, 1))
        b.n = min(n, self.n)
        b._nq = min(b.n, self._nq)
        for name in ("t_ns", "p", "tag", "_R"):
            getattr(b, name)[: b.n] = getattr(self, name)[: b.n]
        b._q[: b._nq] = self._q[: b._nq]
        return b

    def last_T(self) -> np.ndarray | None:
        if self.n == 0:
            return None
        i = self.n - 1
        T = np.eye(4)
        T[:3, :3] = R_from_wxyz(self._q[i] if i < self._nq else wxyz_from_R(self._R[i]))
        T[:3, 3] = self.p[i]
        return T


def wxyz_from_R(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z) as viser takes it, w >= 0."""
    x, y, z, w = quat_xyzw_from_R(R)
    return np.array([w, x, y, z])


def R_from_wxyz(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return R_from_quat_xyzw((x, y, z, w))


@dataclass
class GnssRecord:
    """One GNSS fix as the viewer shows it: the gate's decision or the outage that cut it."""

    t_ns: int
    p_enu_m: np.ndarray
    cov_enu_m2: np.ndarray
    accepted: bool
    cut: bool  # dropped by an outage before reaching the estimator
    sigma_rms_m: float = math.nan
    chi2_stat: float = math.nan
    chi2_threshold: float = math.nan
    reason: str = ""
    #: a revision of an earlier fix's decision (that fix's stamp; ``t_ns`` is when it was made)
    revises_t_ns: int | None = None


@dataclass
class RunResults:
    """Everything one replay run has produced so far (replaced on a backwards seek)."""

    generation: int
    global_poses: PoseBuffer = field(default_factory=PoseBuffer)  # tag = mode code
    local_poses: PoseBuffer = field(default_factory=PoseBuffer)  # tag = odometry segment id
    #: latest T_enu_odom per odometry segment (global pose @ inverse(local pose) at one time)
    seg_T_enu_odom: dict[int, np.ndarray] = field(default_factory=dict)
    gnss: list[GnssRecord] = field(default_factory=list)
    #: the newest record of each fix (its decision or its latest revision), by the fix's stamp
    gnss_latest: dict[int, GnssRecord] = field(default_factory=dict)
    mode_changes: list[ModeChange] = field(default_factory=list)
    # per global pose, against ground truth (NaN where there is none)
    err_t_ns: list[int] = field(default_factory=list)
    err_global_m: list[float] = field(default_factory=list)
    err_dist_m: list[float] = field(default_factory=list)
    sq_err_sum: float = 0.0
    sq_err_n: int = 0
    local_rmse_m: float = math.nan
    local_err_now_m: float = math.nan
    fixes_received: int = 0
    fixes_accepted: int = 0
    fixes_cut: int = 0
    vio_collapses: int = 0
    mode: FusionMode = FusionMode.INITIALIZING
    last_reason: str = ""
    image_gray: np.ndarray | None = None
    image_t_ns: int = -1
    tracks_px: np.ndarray | None = None  # (N, 2) pixel positions of tracked features
    vio_status: str | None = None
    processed_t_ns: int | None = None  # log time of the last measurement fed
    finished: bool = False
    gnss_calibration: dict | None = None  # online GNSS time offset / lever arm (GnssCalibrationEstimate.as_dict)

    @property
    def global_rmse_m(self) -> float:
        return math.sqrt(self.sq_err_sum / self.sq_err_n) if self.sq_err_n else math.nan


class _Changes:
    """A value of the results that changes at some measurements: the measurement count at each
    change and the value from then on (``at(k)``: the value after the first ``k`` measurements)."""

    __slots__ = ("k", "values", "initial")

    def __init__(self, initial: Any) -> None:
        self.k: list[int] = []
        self.values: list[Any] = []
        self.initial = initial

    def set(self, k: int, value: Any) -> None:
        last = self.values[-1] if self.values else self.initial
        if last is value or (isinstance(value, (str, int)) and type(last) is type(value) and last == value):
            return
        if self.k and self.k[-1] == k:
            self.values[-1] = value
        else:
            self.k.append(k)
            self.values.append(value)

    def at(self, k: int) -> Any:
        i = bisect.bisect_right(self.k, k) - 1
        return self.values[i] if i >= 0 else self.initial


#: the results' values kept as change logs (``ComputedRun.set``) and their values before any change
#: (``image`` is ``(image_t_ns, image_gray)``)
CHANGING: dict[str, Any] = {
    "mode": FusionMode.INITIALIZING,
    "last_reason": "",
    "vio_collapses": 0,
    "image": (-1, None),
    "tracks_px": None,
    "vio_status": None,
    "gnss_calibration": None,
    "seg_T_enu_odom": {},
}


class ComputedRun:
    """One run of the global fusion as far as the engine has computed it, ahead of what the
    viewer shows, kept so that the results after any number of measurements are a prefix of it
    (``prefix``): a seek within the computed part costs a few array copies, not a re-run.

    Nothing is copied per measurement: its stamp goes into a preallocated array (``begin``); each
    result (a pose, a GNSS record, a mode change, an error) is appended with the count of
    measurements fed when it appeared (``k_*``), each changing value (mode, image, calibration...)
    is a change log (``set``), and the counters are cumulative per record. A prefix is a bisection
    per list. Written under the state lock."""

    def __init__(self) -> None:
        self.results = RunResults(generation=0)
        self._t = np.zeros(4096, dtype=np.int64)  # stamp of each measurement fed
        self.n = 0
        self.k_global: list[int] = []
        self.k_local: list[int] = []
        self.k_gnss: list[int] = []
        self.k_modes: list[int] = []
        self.k_err: list[int] = []
        self.gnss_counts: list[tuple[int, int, int]] = []  # (received, accepted, cut) after each record
        self.sq_err_cum: list[float] = []  # sum of squared errors after each error
        self.changes = {name: _Changes(dict(v) if isinstance(v, dict) else v) for name, v in CHANGING.items()}
        self.errors_done = 0  # global poses whose error against ground truth is computed
        self.finished = False  # the engine fed the last measurement of the log

    def __len__(self) -> int:
        return self.n

    @property
    def t_ns(self) -> np.ndarray:
        """The stamps of the measurements fed (a view)."""
        return self._t[: self.n]

    def last_t_ns(self) -> int | None:
        return int(self._t[self.n - 1]) if self.n else None

    def begin(self, t_ns: int) -> None:
        """A measurement is fed: what the recorder appends next belongs to it."""
        if self.n == len(self._t):
            grown = np.zeros(2 * len(self._t), dtype=np.int64)
            grown[: self.n] = self._t[: self.n]
            self._t = grown
        self._t[self.n] = t_ns
        self.n += 1
        self.results.processed_t_ns = int(t_ns)

    def set(self, name: str, value: Any) -> None:
        """A changing value of the results, from the current measurement on."""
        self.changes[name].set(self.n, value)
        if name == "image":
            self.results.image_t_ns, self.results.image_gray = value
        else:
            setattr(self.results, name, value)

    def add_global(self, t_ns: int, T: np.ndarray, tag: int) -> None:
        self.results.global_poses.append(t_ns, T, tag)
        self.k_global.append(self.n)

    def add_local(self, t_ns: int, T: np.ndarray, tag: int) -> None:
        self.results.local_poses.append(t_ns, T, tag)
        self.k_local.append(self.n)

    def add_gnss(self, rec: GnssRecord, received: int, accepted: int, cut: int) -> None:
        """A GNSS record and what it adds to the counters (a revision: accepted +-1)."""
        r = self.results
        r.gnss.append(rec)
        r.fixes_received += received
        r.fixes_accepted += accepted
        r.fixes_cut += cut
        self.k_gnss.append(self.n)
        self.gnss_counts.append((r.fixes_received, r.fixes_accepted, r.fixes_cut))

    def add_mode_change(self, mc: ModeChange) -> None:
        self.results.mode_changes.append(mc)
        self.k_modes.append(self.n)
        self.set("mode", FusionMode(mc.mode))
        self.set("last_reason", mc.reason)

    def settle_errors(self, gt) -> None:
        """The global error against ground truth (``GroundTruthTrack``) of the poses appended since
        the last call, together (the squared errors summed in order)."""
        r, g = self.results, self.results.global_poses
        i0, i1 = self.errors_done, g.n
        if i1 <= i0:
            return
        self.errors_done = i1
        if len(gt.t_ns) < 2:
            return
        t = g.t_ns[i0:i1]
        sel = np.nonzero((t >= gt.t_ns[0]) & (t <= gt.t_ns[-1]))[0]
        if not len(sel):
            return
        err = np.linalg.norm(g.p[i0:i1][sel] - gt.position_at(t[sel]), axis=1)
        dist = gt.distance_at(t[sel])
        cum = np.cumsum(np.concatenate([[r.sq_err_sum], err * err]))[1:]  # in order, from the sum so far
        r.err_t_ns.extend(int(x) for x in t[sel])
        r.err_global_m.extend(err.tolist())
        r.err_dist_m.extend(dist.tolist())
        self.sq_err_cum.extend(cum.tolist())
        r.sq_err_sum, r.sq_err_n = float(cum[-1]), len(r.err_t_ns)
        self.k_err.extend(self.k_global[i0 + j] for j in sel.tolist())

    def count_until(self, t_ns: float) -> int:
        """How many measurements have stamps <= ``t_ns`` (of those computed)."""
        if not math.isfinite(t_ns):
            return self.n if t_ns > 0 else 0
        return int(np.searchsorted(self._t[: self.n], int(t_ns), side="right"))

    def global_count(self, k: int) -> int:
        """Global poses after the first ``k`` measurements."""
        return bisect.bisect_right(self.k_global, k)

    def prefix(self, k: int, generation: int, start_ns: int) -> RunResults:
        """The results after the first ``k`` measurements, as a new ``RunResults``."""
        r = self.results
        out = RunResults(generation=generation)
        k = max(0, min(k, self.n))
        out.processed_t_ns = int(self._t[k - 1]) if k > 0 else start_ns
        out.finished = self.finished and k >= self.n
        if k <= 0:
            return out
        n_gnss = bisect.bisect_right(self.k_gnss, k)
        n_err = bisect.bisect_right(self.k_err, k)
        out.global_poses = r.global_poses.prefix(bisect.bisect_right(self.k_global, k))
        out.local_poses = r.local_poses.prefix(bisect.bisect_right(self.k_local, k))
        out.gnss = r.gnss[:n_gnss]
        out.mode_changes = r.mode_changes[: bisect.bisect_right(self.k_modes, k)]
        out.err_t_ns = r.err_t_ns[:n_err]
        out.err_global_m = r.err_global_m[:n_err]
        out.err_dist_m = r.err_dist_m[:n_err]
        if n_gnss:
            out.fixes_received, out.fixes_accepted, out.fixes_cut = self.gnss_counts[n_gnss - 1]
        if n_err:
            out.sq_err_sum, out.sq_err_n = self.sq_err_cum[n_err - 1], n_err
        for name, ch in self.changes.items():
            value = ch.at(k)
            if name == "image":
                out.image_t_ns, out.image_gray = value
            else:
                setattr(out, name, value)
        return out


@dataclass
class LogInfo:
    """What the viewer knows about the open log."""

    path: Path
    name: str
    start_ns: int
    end_ns: int
    has_images: bool
    has_ground_truth: bool
    enu_origin_lla: tuple[float, float, float] | None
    summary: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / NS_PER_S


@dataclass
class RefuseReport:
    """Outcome of the last "re-fuse from start" (RMSE vs ground truth, metres)."""

    params: dict
    new_rmse_m: float  # causal global poses of the re-fuse
    old_rmse_m: float  # same, previous re-fuse (or the log's starting thresholds)
    new_smoothed_rmse_m: float
    old_smoothed_rmse_m: float
    old_params: dict
    n_poses: int
    wall_s: float
    collapses: int
    gnss_available_rate: float
    outages: list[tuple[float, float | None]]


class ViewerState:
    """The one shared state; the GUI, the API and the worker all go through it."""

    def __init__(self, base_config: GlobalFusionConfig, speed: float = 1.0) -> None:
        self.lock = threading.RLock()
        self.changed = threading.Condition(self.lock)  # notified on any control change
        self.base_config = base_config
        self.params = GatingParams.from_config(base_config)
        #: (t_ns, params) in log-time order: the live changes, re-applied on a re-run
        self.param_schedule: list[tuple[int, GatingParams]] = []
        self.outages: list[Outage] = []
        self._next_outage_id = 1
        self.playing = False
        self.speed = speed
        self.log: LogInfo | None = None
        self.log_error: str | None = None
        self.results = RunResults(generation=0)
        self.refuse: RefuseReport | None = None
        self.refuse_serial = 0
        self.refuse_running = False
        #: progress of the running re-fuse: {"phase", "done", "total"} (measurements fed)
        self.refuse_progress: dict | None = None
        self.real_time_factor = math.nan
        #: earliest log time from which a schedule or outage change alters the results since
        #: the replay last looked (``take_inputs_change``); None: nothing changed
        self._inputs_changed_from_ns: int | None = None
        self.revision = 0  # bumped on every change the GUI should mirror (params, outages...)

    # ---- outages -------------------------------------------------------------------------
    def add_outage(self, start_ns: int, end_ns: int | None, source: str = "user") -> Outage:
        with self.lock:
            o = Outage(self._next_outage_id, int(start_ns), None if end_ns is None else int(end_ns), source)
            self._next_outage_id += 1
            self.outages.append(o)
            self.outages.sort(key=lambda x: x.start_ns)
            self.inputs_changed(o.start_ns)
            self.revision += 1
            self.changed.notify_all()
            return o

    def remove_outage(self, outage_id: int) -> bool:
        with self.lock:
            gone = [o for o in self.outages if o.id == outage_id]
            self.outages = [o for o in self.outages if o.id != outage_id]
            removed = bool(gone)
            if removed:
                self.inputs_changed(gone[0].start_ns)
                self.revision += 1
                self.changed.notify_all()
            return removed

    def inputs_changed(self, from_ns: int) -> None:
        """A schedule or outage change that alters the results from log time ``from_ns`` on."""
        with self.lock:
            t = int(from_ns)
            old = self._inputs_changed_from_ns
            self._inputs_changed_from_ns = t if old is None else min(old, t)
            self.changed.notify_all()

    def take_inputs_change(self) -> int | None:
        """The earliest time changed since the last call (None: no change), and forget it."""
        with self.lock:
            t, self._inputs_changed_from_ns = self._inputs_changed_from_ns, None
            return t

    def live_cut(self) -> Outage | None:
        """The open-ended outage started by "cut GNSS now", if any."""
        with self.lock:
            return next((o for o in self.outages if o.end_ns is None), None)

    def gnss_cut_at(self, t_ns: int) -> bool:
        with self.lock:
            return any(o.contains(t_ns) for o in self.outages)

    def outage_intervals(self) -> list[tuple[int, int | None]]:
        with self.lock:
            return [(o.start_ns, o.end_ns) for o in self.outages]

    # ---- parameters ----------------------------------------------------------------------
    def params_at(self, t_ns: int) -> GatingParams:
        """Parameters in force at log time ``t_ns``: the initial ones, then the schedule."""
        with self.lock:
            current = GatingParams.from_config(self.base_config)
            for t, q in self.param_schedule:
                if t <= t_ns:
                    current = q
            return current

    def schedule_params(self, t_ns: int, params: GatingParams) -> None:
        """Make ``params`` apply from ``t_ns`` on; later scheduled changes are dropped
        (the future is rewritten from the moment of the change)."""
        with self.lock:
            self.param_schedule = [(t, q) for t, q in self.param_schedule if t < t_ns]
            self.param_schedule.append((int(t_ns), params))
            self.params = params
            self.inputs_changed(t_ns)
            self.revision += 1
            self.changed.notify_all()

    def config_for(self, params: GatingParams) -> GlobalFusionConfig:
        return params.apply_to(self.base_config)
