"""Replay of a log through the estimator: a replay clock, a deterministic engine and its worker.

* ``ReplayClock`` maps wall time to log time (pause, play, speed 0.25x .. max, seek).
* ``LogData`` is what is read once per log: info, calibration, ground truth, and the cached
  odometry and GNSS fixes that "re-fuse from start" needs.
* ``ReplayEngine`` feeds the log's measurements, in log-time order, through the run loop of
  ``estimator.run`` (``Run``: the real ``Pipeline``); its ``ViewerRecorder`` records the outputs
  in a ``ComputedRun``, each result with the measurement it came after. With a cold
  odometry cache the VIO runs in a worker process (``app.vio_worker.ViewerFeed``).
* ``ReplaySession`` is the controller the GUI and the API share: every control is a method;
  the work happens on one worker thread, so a browser that disconnects changes nothing. The
  engine computes ahead of the playhead; what is shown is the computed run's prefix at the
  playhead, so a seek within the computed part is immediate and a backwards seek re-runs
  nothing. Same log + same parameter schedule + same outages = same results: a change of
  either re-runs the engine from the start when it had already passed the change.
"""

from __future__ import annotations

import collections
import itertools
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d

from gvio.app import metrics, odom_cache
from gvio.app.config import GvioConfig
from gvio.app.errors import LogError, UserError
from gvio.app.odometry_sources import effective_config, resolve_odom_source
from gvio.app.viewer import runstore
from gvio.app.viewer.state import (
    MODE_STYLE,
    ComputedRun,
    GatingParams,
    GnssRecord,
    LogInfo,
    R_from_wxyz,
    RefuseReport,
    RunResults,
    ViewerState,
    mode_code,
    wxyz_from_R,
)
from gvio.app.vio_worker import WAIT, ViewerFeed
from gvio.estimator.geometry import enu_rotation, reexpress_enu, reexpress_enu_points
from gvio.estimator.global_fusion.prepared import PreparedInputs
from gvio.estimator.pipeline import Pipeline, StepOutput
from gvio.estimator.run import Recorder, Run, Streams, refusion
from gvio.estimator.types import (
    NS_PER_S,
    CameraFrame,
    FusionMode,
    GnssFix,
    GroundTruthPose,
    ImuSample,
    OdometrySample,
)

log = logging.getLogger(__name__)

_LOG_SERIAL = itertools.count(1)
MIN_SPEED = 0.25
MAX_SPEED = 64.0  # above this the replay runs "as fast as possible" (math.inf)
SLICE_WALL_S = 0.03  # longest stretch of estimator work between two looks at the controls
LOCAL_METRICS_PERIOD_S = 1.0


# ----------------------------------------------------------------------------------------------
# Replay clock
# ----------------------------------------------------------------------------------------------
class ReplayClock:
    """Log time as a function of wall time: ``t_log = anchor_log + (now - anchor_wall) * speed``.

    ``speed`` is math.inf for "as fast as possible". Not thread-safe by itself: the session
    calls it under the state lock.
    """

    def __init__(self, start_ns: int = 0, speed: float = 1.0, now: Callable[[], float] = time.monotonic) -> None:
        self._now = now
        self.playing = False
        self.speed = self.check_speed(speed)
        self._anchor_log_ns = int(start_ns)
        self._anchor_wall = now()

    @staticmethod
    def check_speed(speed: float) -> float:
        s = float(speed)
        if math.isnan(s) or s < MIN_SPEED:
            raise UserError(f"speed {speed!r}: must be at least {MIN_SPEED} (or 'max')")
        return math.inf if s > MAX_SPEED else s

    def target_ns(self) -> float:
        """Log time the replay should have reached now (float: may be inf)."""
        if not self.playing:
            return float(self._anchor_log_ns)
        if math.isinf(self.speed):
            return math.inf
        return self._anchor_log_ns + (self._now() - self._anchor_wall) * self.speed * NS_PER_S

    def _reanchor(self, log_ns: float) -> None:
        self._anchor_log_ns = int(log_ns) if math.isfinite(log_ns) else self._anchor_log_ns
        self._anchor_wall = self._now()

    def play(self, at_ns: int) -> None:
        self._reanchor(at_ns)
        self.playing = True

    def pause(self, at_ns: int) -> None:
        self.playing = False
        self._reanchor(at_ns)

    def set_speed(self, speed: float, at_ns: int) -> None:
        self.speed = self.check_speed(speed)
        self._reanchor(at_ns)

    def seek(self, t_ns: int) -> None:
        self._reanchor(t_ns)


# ----------------------------------------------------------------------------------------------
# Data read once per log
# ----------------------------------------------------------------------------------------------
class GroundTruthTrack:
    """Ground-truth poses as arrays, with the distance travelled (for error-vs-distance). The
    orientations (``wxyz``, for an export) are converted from the rotations when first asked for."""

    def __init__(
        self, t_ns: np.ndarray, p_enu_m: np.ndarray, dist_m: np.ndarray, R_enu_body: np.ndarray | None = None
    ) -> None:
        self.t_ns, self.p_enu_m, self.dist_m = t_ns, p_enu_m, dist_m
        self._R_enu_body = R_enu_body  # None: positions only (orientations zero)
        self._wxyz: np.ndarray | None = None

    @property
    def wxyz(self) -> np.ndarray:
        if self._wxyz is None:
            R = self._R_enu_body
            self._wxyz = (
                np.zeros((len(self.t_ns), 4)) if R is None else np.array([wxyz_from_R(r) for r in R]).reshape(-1, 4)
            )
        return self._wxyz

    @classmethod
    def from_poses(cls, poses: list[GroundTruthPose]) -> GroundTruthTrack:
        if not poses:
            return cls(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3, 3)))
        t = np.array([g.t_ns for g in poses], dtype=np.int64)
        T = np.array([g.T_enu_body for g in poses])
        p = T[:, :3, 3].copy()
        return cls(t, p, cls._distance(p), T[:, :3, :3].copy())

    @classmethod
    def from_arrays(cls, t_ns: np.ndarray, p_enu_m: np.ndarray) -> GroundTruthTrack:
        """Positions only (the orientations left zero): for the errors of a run."""
        return cls(t_ns, p_enu_m, cls._distance(p_enu_m))

    @staticmethod
    def _distance(p: np.ndarray) -> np.ndarray:
        return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])

    def __len__(self) -> int:
        return len(self.t_ns)

    def covers(self, t_ns: int) -> bool:
        return len(self.t_ns) > 1 and self.t_ns[0] <= t_ns <= self.t_ns[-1]

    @property
    def _xp_s(self) -> np.ndarray:
        """Stamps as float nanoseconds since the first (the interpolation's abscissa), computed once."""
        xp = self.__dict__.get("_xp")
        if xp is None or len(xp) != len(self.t_ns):
            xp = self.__dict__["_xp"] = (self.t_ns - self.t_ns[0]).astype(float)
        return xp

    def position_at(self, t_ns) -> np.ndarray:
        """Linearly interpolated ENU position(s) at ``t_ns`` (scalar or array)."""
        x = (np.asarray(t_ns, dtype=np.int64) - self.t_ns[0]).astype(float)
        xp = self._xp_s
        return np.stack([np.interp(x, xp, self.p_enu_m[:, k]) for k in range(3)], axis=-1)

    def distance_at(self, t_ns) -> np.ndarray:
        x = (np.asarray(t_ns, dtype=np.int64) - self.t_ns[0]).astype(float)
        return np.interp(x, self._xp_s, self.dist_m)


@dataclass
class LogData:
    """Everything of a log except the IMU and image streams (which are streamed each run)."""

    path: Path
    info: LogInfo
    calibration: Any
    ground_truth: GroundTruthTrack
    odometry: list[OdometrySample]
    fixes: list[GnssFix]
    enu_origin_lla: tuple[float, float, float] | None
    kinds: tuple[str, ...]  # what the replay streams into the pipeline
    odom_source: str
    metadata: dict = field(default_factory=dict)  # the log's metadata (its odometry covariance convention)
    gnss_only: bool = False  # no odometry and no usable VIO: GNSS-only global poses, as ``gvio run``
    serial: int = field(default_factory=lambda: next(_LOG_SERIAL))  # unique per load (export cache key)
    decoded: list = field(default_factory=list, repr=False)  # every non-image measurement, in log-time order
    decoded_note: str = ""  # the decoded-log cache's problem, for the panel
    decoded_hit: bool = False  # the measurements came from the cache (the log was not decoded)

    def config_for(self, config: GvioConfig) -> GvioConfig:
        """The config a run of this log uses (``odometry_sources.effective_config``), as ``gvio run``."""
        cfg = effective_config(config, self.odom_source, self.metadata)
        if self.gnss_only and cfg.global_fusion.fusion != "gnss-only":
            cfg = cfg.model_copy(deep=True)
            cfg.global_fusion.fusion = "gnss-only"
        return cfg

    def stream(self, kinds: tuple[str, ...]) -> list | None:
        """The measurements of ``kinds`` in log-time order, from the decoded log (the reader
        yields a kind's measurements in the same order whatever else it is asked for); None when
        ``kinds`` holds the images (streamed from the log)."""
        if "image" in kinds:
            return None
        types = tuple(_KIND_TYPES[k] for k in kinds if k in _KIND_TYPES)
        memo = self.__dict__.setdefault("_streams", {})
        if kinds not in memo:
            memo[kinds] = [m for m in self.decoded if isinstance(m, types)]
        return memo[kinds]

    def fix_enu(self, fix: GnssFix) -> np.ndarray:
        """The fix in the log's ENU frame (the log's fixes converted once, together)."""
        if self.enu_origin_lla is None:
            return np.full(3, np.nan)
        table = self.__dict__.get("_fix_enu")
        if table is None:
            table = self.__dict__["_fix_enu"] = fix_enu_table(self.fixes, self.enu_origin_lla)
        hit = table.get(_fix_key(fix))
        if hit is not None:
            return hit.copy()
        lat0, lon0, h0 = self.enu_origin_lla
        return np.array(pymap3d.geodetic2enu(fix.lat_deg, fix.lon_deg, fix.alt_m, lat0, lon0, h0))


_KIND_TYPES = {"imu": ImuSample, "gnss": GnssFix, "odom": OdometrySample, "ground_truth": GroundTruthPose}


def _mcap_time_span(path: Path) -> tuple[int, int] | None:
    """Message time span from the MCAP statistics record, if the file has one."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        st = summary.statistics if summary is not None else None
        if st is not None and st.message_count > 0:
            return int(st.message_start_time), int(st.message_end_time)
    except Exception:  # noqa: BLE001 - statistics are an optimisation; fall back to the data
        return None
    return None


ODOM_SOURCES = ("auto", "log", "vio")


def load_log(path: str | Path, config: GvioConfig, name: str | None = None, odom_source: str = "auto") -> LogData:
    """Open and validate a log and cache what every run needs; raises ``LogError``.

    ``odom_source``: ``log`` fuses the log's /odom, ``vio`` runs our VIO on the IMU and images,
    ``auto`` takes the VIO when the log has images and IMU, /odom otherwise.
    """
    if odom_source not in ODOM_SOURCES:
        raise UserError(f"odometry source {odom_source!r}: expected one of {', '.join(ODOM_SOURCES)}")
    from gvio.app.logio import ReaderSettings, open_log

    path = Path(path)
    reader = open_log(path, config.topics, ReaderSettings.from_config(config))
    decoded = odom_cache.decoded_log(reader)  # the cache's copy, else decoded (and kept) now
    calibration = decoded.calibration
    streams = Streams.split(decoded.measurements)
    odometry, fixes, gt = streams.odometry, streams.fixes, streams.ground_truth
    has_images = reader.has("image")
    vio_missing = reader.missing_for_vio() if has_images else []
    vio_ready = has_images and reader.has("imu") and not vio_missing
    gnss_only = False
    if odom_source == "auto":
        if not odometry and not vio_ready:
            if not fixes:
                raise LogError(
                    f"{path}: no {reader.topics.odom} odometry, no GNSS and no camera images with "
                    f"{reader.topics.imu} for the VIO: nothing to replay"
                )
            gnss_only = True
            log.warning(
                "%s: no odometry%s: GNSS-only global poses",
                path,
                (", and the VIO cannot run, missing " + "; ".join(vio_missing)) if vio_missing else "",
            )
        odom_source = resolve_odom_source(
            "auto", has_odom=bool(odometry), has_images=has_images, has_imu=reader.has("imu"), vio_ready=vio_ready
        )
    if odom_source == "vio" and vio_missing:
        raise LogError(f"{path}: the VIO cannot run, missing " + "; ".join(vio_missing))
    if odom_source == "log" and not odometry and not gnss_only:
        raise LogError(
            f"{path}: no usable {config.topics.odom} odometry"
            + (" (try the VIO: --odom-source vio)" if has_images else "")
        )
    if odom_source == "vio" and not (has_images and reader.has("imu")):
        raise LogError(f"{path}: the VIO needs camera images and {config.topics.imu}; this log lacks them")
    span = _mcap_time_span(path) if path.is_file() else None
    times = [x.t_ns for x in (odometry[:1] + odometry[-1:] + fixes[:1] + fixes[-1:] + gt[:1] + gt[-1:])]
    if span is None:
        if not times:
            raise LogError(f"{path}: no odometry, GNSS or ground truth messages")
        span = (min(times), max(times))
    kinds = ("imu", "gnss") + (("odom",) if odom_source == "log" else ()) + (("image",) if has_images else ())
    origin = reader.enu_origin
    if origin is None and fixes:
        origin = (fixes[0].lat_deg, fixes[0].lon_deg, fixes[0].alt_m)
    s = reader.summary()
    summary = {
        "topics": {t.topic: {"type": t.msgtype, "count": t.count} for t in s.topics},
        "problems": {f"{k[0]}: {k[1]}": n for k, n in decoded.problems.items()},
        "metadata": reader.metadata,
    }
    info = LogInfo(
        path=path,
        name=name or path.name,
        start_ns=span[0],
        end_ns=span[1],
        has_images=has_images,
        has_ground_truth=bool(gt),
        enu_origin_lla=origin,
        summary=summary,
    )
    return LogData(
        path,
        info,
        calibration,
        GroundTruthTrack.from_poses(gt),
        odometry,
        fixes,
        origin,
        kinds,
        odom_source,
        dict(reader.metadata),
        gnss_only=gnss_only,
        decoded=decoded.measurements,
        decoded_note=decoded.note,
        decoded_hit=decoded.hit,
    )


# ----------------------------------------------------------------------------------------------
# Engine: one deterministic run
# ----------------------------------------------------------------------------------------------
def default_pipeline_factory(config: GvioConfig, calibration, odom_source: str) -> Pipeline:
    """The real estimator pipeline."""
    return Pipeline(config, calibration, odom_source=odom_source)


class ViewerRecorder(Recorder):
    """The run loop's recorder for the viewer: besides what ``Recorder`` keeps (the odometry the
    pipeline fused, for a re-fuse), it records every step into a ``ComputedRun``, in the log's ENU
    frame (the estimator puts its own ENU origin at its first valid fix).

    ``log_origin`` is the log's ENU origin (None: the first fix's, taken when it is seen);
    ``fix_enu`` gives a fix's position in it (None: the fixes' positions are filled together at
    the end, ``fill_fix_positions``). A measurement that is not fed (ground truth) is not recorded:
    the viewer's run holds the measurements the pipeline was fed."""

    def __init__(
        self,
        lock,
        pipeline: Pipeline,
        computed: ComputedRun,
        log_origin: tuple[float, float, float] | None,
        fix_enu: Callable[[GnssFix], np.ndarray] | None = None,
    ) -> None:
        super().__init__()
        self.lock = lock
        self.computed = computed
        self.global_estimator = pipeline.global_estimator
        self.log_origin = log_origin
        self._origin_from_fix = log_origin is None and fix_enu is None
        self.fix_enu = fix_enu
        self._unplaced: list[tuple[GnssFix, np.ndarray]] = []  # records whose position is filled at the end
        self._fixes_seen: list[GnssFix] = []  # every fix fed, when their positions are filled at the end
        self.est_origin: tuple[float, float, float] | None = None  # the estimator's ENU origin, once known
        self._R_log_est: np.ndarray | None = None  # None: the two ENU frames are the same
        self._p_log_est = np.zeros(3)
        self._calibration = None

    def to_log_enu(self, T_enu_body: np.ndarray) -> np.ndarray:
        """A pose in the estimator's ENU frame -> the log's ENU frame."""
        if self._R_log_est is None:
            return T_enu_body
        T = np.eye(4)
        T[:3, :3] = self._R_log_est @ T_enu_body[:3, :3]
        T[:3, 3] = self._R_log_est @ T_enu_body[:3, 3] + self._p_log_est
        return T

    def _note_origin(self) -> None:
        if self.est_origin is not None or self.global_estimator.enu_origin_lla is None:
            return
        self.est_origin = tuple(self.global_estimator.enu_origin_lla)
        log_origin = self.log_origin
        if log_origin is not None and tuple(log_origin) != self.est_origin:
            # ENU -> ECEF -> ENU is affine: one rotation and the estimator's origin in the log's
            # frame (within 1e-8 m of the geodetic round trip at 3 km, at a fraction of its cost)
            self._R_log_est = enu_rotation(self.est_origin, log_origin)
            self._p_log_est = reexpress_enu_points(np.zeros(3), self.est_origin, log_origin)[0]

    def _fix_position(self, fix: GnssFix) -> np.ndarray:
        if self.fix_enu is not None:
            return self.fix_enu(fix)
        p = np.full(3, np.nan)
        self._unplaced.append((fix, p))
        return p

    def fill_fix_positions(self) -> None:
        """The positions of the fixes recorded without one, in the log's ENU frame, converted
        together as the viewer converts a log's fixes (``fix_enu_table``)."""
        if not self._unplaced or self.log_origin is None:
            return
        table = fix_enu_table(self._fixes_seen, self.log_origin)
        for fix, p in self._unplaced:
            p[:] = table[_fix_key(fix)]
        self._unplaced = []

    def cut(self, fix: GnssFix) -> None:
        """A fix dropped by a GNSS outage of the viewer (not fed to the pipeline)."""
        with self.lock:
            comp = self.computed
            comp.begin(fix.t_ns)
            rec = GnssRecord(fix.t_ns, self._fix_position(fix), fix.cov_enu_m2, False, True, reason="GNSS outage (cut)")
            comp.add_gnss(rec, 0, 0, 1)

    def add(self, m, step: StepOutput | None) -> None:
        super().add(m, step)
        if step is None:
            return
        if self.fix_enu is None and isinstance(m, GnssFix):
            self._fixes_seen.append(m)
            if self._origin_from_fix and self.log_origin is None:
                self.log_origin = (m.lat_deg, m.lon_deg, m.alt_m)
        self._note_origin()
        with self.lock:
            comp = self.computed
            comp.begin(m.t_ns)
            if isinstance(m, CameraFrame):
                # an empty image: a frame whose VIO output was computed elsewhere, decoded when shown
                comp.set("image", (m.t_ns, m.image_gray if m.image_gray.size else None))
            self._draw(m, step, comp)

    def _draw(self, m, step: StepOutput, comp: ComputedRun) -> None:
        res = comp.results
        if step.tracks is not None:
            comp.set("tracks_px", _tracks_px(step.tracks))
        if step.vio_status is not None:
            comp.set("vio_status", str(step.vio_status))
        odom = step.odom
        if odom is not None:
            comp.add_local(odom.t_ns, odom.T_odom_body, odom.segment_id)
        ge = self.global_estimator
        comp.set("vio_collapses", int(ge.collapses))
        cal = ge.calibration_estimate
        if cal is not self._calibration:
            self._calibration = cal
            if cal is not None and (res.gnss_calibration is None or res.gnss_calibration["t_s"] != cal.t_ns * 1e-9):
                comp.set("gnss_calibration", cal.as_dict())
        for mc in step.mode_changes:
            comp.add_mode_change(mc)
        d = step.gnss_decision
        if d is not None and isinstance(m, GnssFix):
            rec = GnssRecord(
                m.t_ns,
                self._fix_position(m),
                m.cov_enu_m2,
                bool(d.accepted),
                False,
                float(d.sigma_rms_m),
                float(d.chi2_stat),
                float(d.chi2_threshold),
                d.reason,
            )
            comp.add_gnss(rec, 1, int(bool(d.accepted)), 0)
            res.gnss_latest[m.t_ns] = rec
        for rv in step.gnss_revisions:  # a new event each, drawn over the fix it revises
            prev = res.gnss_latest.get(rv.revises_t_ns) if rv.revises_t_ns is not None else None
            if prev is None:
                continue
            rec = GnssRecord(
                rv.t_ns,
                prev.p_enu_m,
                prev.cov_enu_m2,
                bool(rv.accepted),
                False,
                float(rv.sigma_rms_m),
                float(rv.chi2_stat),
                float(rv.chi2_threshold),
                rv.reason,
                revises_t_ns=rv.revises_t_ns,
            )
            comp.add_gnss(rec, 0, int(bool(rv.accepted)) - int(prev.accepted), 0)
            res.gnss_latest[rv.revises_t_ns] = rec
        gp = step.global_pose
        if gp is None:
            return
        T_gp = self.to_log_enu(gp.T_enu_body)
        comp.add_global(gp.t_ns, T_gp, mode_code(gp.mode))
        if (
            odom is not None
            and odom.t_ns == gp.t_ns
            and not odom.failed
            and FusionMode(gp.mode) in (FusionMode.FUSED, FusionMode.VIO_ONLY)
        ):
            # a new dict each time: the shown prefix of the run keeps the one of its moment
            comp.set("seg_T_enu_odom", {**res.seg_T_enu_odom, odom.segment_id: T_gp @ np.linalg.inv(odom.T_odom_body)})
        if not step.mode_changes and res.mode != gp.mode and not res.mode_changes:
            comp.set("mode", FusionMode(gp.mode))


def _fix_key(fix: GnssFix) -> tuple:
    return (fix.t_ns, fix.lat_deg, fix.lon_deg, fix.alt_m)


def fix_enu_table(fixes: list[GnssFix], origin_lla: tuple[float, float, float]) -> dict[tuple, np.ndarray]:
    """The fixes' positions in the ENU frame at ``origin_lla``, converted together, by fix."""
    lat0, lon0, h0 = origin_lla
    lat = np.array([f.lat_deg for f in fixes], float)
    lon = np.array([f.lon_deg for f in fixes], float)
    alt = np.array([f.alt_m for f in fixes], float)
    e, n, u = pymap3d.geodetic2enu(lat, lon, alt, lat0, lon0, h0)
    return {_fix_key(f): np.array([e[i], n[i], u[i]]) for i, f in enumerate(fixes)}


class ReplayEngine:
    """Computes one log's run of the pipeline into a ``ComputedRun`` (``computed``), ahead of what
    the viewer shows; ``restart`` begins a new run from the first measurement.

    Its measurements and VIO outputs come from, in this order: the odometry cache entry (the
    recorded outputs stand in for the VIO, nothing is decoded), the VIO in a worker process
    (``ViewerFeed``: it runs ahead on its own core and writes the entry; a re-run reuses what it
    sent), or the log itself (log odometry, or the VIO in this process with ``--no-vio-worker``).
    """

    def __init__(
        self,
        state: ViewerState,
        data: LogData,
        config: GvioConfig,
        pipeline_factory: Callable[..., Any] = default_pipeline_factory,
    ) -> None:
        self.state = state
        self.data = data
        self.config = config
        self.pipeline_factory = pipeline_factory
        self.pipeline_lock = threading.Lock()  # feed() vs smoothed_trajectory() from API threads
        self.pipeline = None
        self._it: Iterator | None = None
        self._next: Any = _UNSET
        self._applied: GatingParams | None = None
        self._schedule_rev = -1
        self.run: Run | None = None
        self.recorder: ViewerRecorder | None = None
        self.computed = ComputedRun()
        self.generation = 0
        self.cache_entry: Path | None = None  # the odometry cache entry this run replays (None: none)
        self.cache_note = ""  # why there is no entry, when that can be told (the log changed...)
        self._entry_arrays: dict[str, np.ndarray] | None = None  # its recorded measurements and VIO outputs
        self._looked_up = False
        self.feed: ViewerFeed | None = None  # the VIO in a worker process (cold cache)
        self.images: _ImageCursor | None = None  # the camera images, decoded only when shown
        self.stored: Path | None = None  # the stored whole run ``computed`` was loaded from (runstore)
        self._stored_local: list[OdometrySample] = []
        self._stored_smoothed: list[tuple[int, np.ndarray]] = []

    # ---- run control ---------------------------------------------------------------------
    def restart(self) -> None:
        """Start a new run from the first measurement (the computed run so far is dropped)."""
        from gvio.app.logio import ReaderSettings, open_log

        st = self.state
        p0 = st.params_at(self.data.info.start_ns)
        cfg0 = self._config_at(p0)
        with self.pipeline_lock:
            try:
                self.pipeline = self.pipeline_factory(cfg0, self.data.calibration, self.data.odom_source)
            except Exception as e:
                raise UserError(
                    f"{self.data.path}: cannot start the estimator with odometry source "
                    f"{self.data.odom_source!r}: {type(e).__name__}: {e}"
                ) from e
            computed = ComputedRun()
            self.recorder = ViewerRecorder(
                st.lock, self.pipeline, computed, self.data.enu_origin_lla, self.data.fix_enu
            )
            self.run = Run(self.pipeline, self.recorder)
        self._applied = p0
        self._schedule_rev = -1
        has_vio = getattr(self.pipeline, "vio", None) is not None
        if has_vio and not self._looked_up:
            self._looked_up = True
            reader = open_log(self.data.path, self.config.topics, ReaderSettings.from_config(self.config))
            found = odom_cache.lookup_for_viewer(cfg0, reader)
            self.cache_note = found.note
            if found.arrays is not None:
                self._entry_arrays, self.cache_entry = found.arrays, found.path
            elif odom_cache.viewer_uses_worker():
                self.feed = ViewerFeed(self.data.path, cfg0, reader, found.cache_dir, found.key, found.meta)
        if has_vio and self._entry_arrays is not None:
            a = self._entry_arrays
            self.pipeline.vio = odom_cache._ReplayVio(odom_cache._outputs_from_arrays(a), a["t_ns"])
            self._it = _entry_stream(a)
        elif has_vio and self.feed is not None:
            self._it, self.pipeline.vio = self.feed.stream()
        elif (decoded := self.data.stream(self.data.kinds)) is not None:
            self._it = iter(decoded)  # nothing decoded again
        else:
            reader = open_log(self.data.path, self.config.topics, ReaderSettings.from_config(self.config))
            self._it = reader.measurements(kinds=self.data.kinds)
        if (self._entry_arrays is not None or self.feed is not None) and self.data.info.has_images:
            self.images = self.images or _ImageCursor(self.data.path, self.config)
        self._next = _UNSET
        self.generation += 1
        with st.lock:
            self.computed = computed
            self.stored = None
            st.changed.notify_all()

    def use_stored(self, path: Path) -> bool:
        """Show the stored whole run at ``path`` instead of computing it (the VIO worker, if one
        was started, is stopped: a re-run starts what it needs). False: unusable (deleted)."""
        comp = ComputedRun()
        try:
            local, smoothed = runstore.load(path, comp)
        except Exception as e:  # noqa: BLE001 - not a whole stored run (cut short, another format): compute
            log.warning("viewer: stored run %s is unusable (%s: %s): computing the run", path.name, type(e).__name__, e)
            odom_cache._unlink_quietly(path)
            return False
        if self.feed is not None:
            self.feed.close()
            self.feed, self._looked_up = None, False
        if self.data.info.has_images:
            self.images = self.images or _ImageCursor(self.data.path, self.config)
        with self.state.lock:
            self.computed = comp
            self._next = None
            self.stored = path
            self._stored_local, self._stored_smoothed = local, smoothed
        odom_cache.OdomCache(odom_cache._viewer_settings["cache_dir"]).touch(path)
        return True

    def close(self) -> None:
        if self.feed is not None:
            self.feed.close()

    def _config_at(self, params: GatingParams) -> GvioConfig:
        """The effective config with the gating thresholds ``params``."""
        cfg = self.config.model_copy(update={"global_fusion": self.state.config_for(params)}, deep=True)
        return self.data.config_for(cfg)

    def _peek(self) -> Any:
        """The next measurement, ``WAIT`` (the VIO worker has not got there yet) or None (the end)."""
        if self._next is _UNSET or self._next is WAIT:
            self._next = next(self._it, None)
            if self._next is None and not self.computed.finished:
                with self.pipeline_lock:  # the end of the log: pending factors solved, as ``gvio run``
                    self.pipeline.global_estimator.finish()
                with self.state.lock:
                    self.computed.finished = True
        return self._next

    def ready(self) -> bool:
        """A measurement can be fed now."""
        m = self._peek()
        return m is not None and m is not WAIT

    @property
    def waiting(self) -> bool:
        return self._peek() is WAIT

    def next_t_ns(self) -> int | None:
        m = self._peek()
        return None if m is None or m is WAIT else m.t_ns

    @property
    def results(self) -> RunResults:
        """The computed run's results (ahead of what is shown)."""
        return self.computed.results

    def feed_next(self) -> bool:
        """Feed one measurement; False when none can be fed now (the end, or waiting)."""
        if not self.ready():
            return False
        m, self._next = self._next, _UNSET
        self._apply_params(m.t_ns)
        if isinstance(m, GnssFix) and self.state.gnss_cut_at(m.t_ns):
            self.recorder.cut(m)
            return True
        with self.pipeline_lock:
            self.run.step(m)
        return True

    def settle(self) -> None:
        """The global errors of the poses computed since the last call (``ComputedRun.settle_errors``)."""
        with self.state.lock:
            self.computed.settle_errors(self.data.ground_truth)

    def _apply_params(self, t_ns: int) -> None:
        st = self.state
        with st.lock:
            rev = st.revision
            if rev == self._schedule_rev:
                return
            self._schedule_rev = rev
            p = st.params_at(t_ns)
        if p != self._applied:
            with self.pipeline_lock:
                self.pipeline.set_config(self._config_at(p))
            self._applied = p
            log.info("gating parameters applied at t=%.2f s", (t_ns - self.data.info.start_ns) / NS_PER_S)

    def update_local_metrics(self) -> None:
        """RMSE of the shown local trajectory against ground truth after per-segment SE(3) alignment."""
        st = self.state
        gt = self.data.ground_truth
        if len(gt) < 2:
            return
        with st.lock:
            t, p, _, seg = st.results.local_poses.view(wxyz=False)
            gen = st.results.generation
        ok = (t >= gt.t_ns[0]) & (t <= gt.t_ns[-1])
        t, p, seg = t[ok], p[ok], seg[ok]
        if len(t) == 0:
            return
        ref = gt.position_at(t)
        sq, n, last_err = 0.0, 0, math.nan
        for s in np.unique(seg):
            sel = seg == s
            e = metrics.se3_aligned_errors_m(p[sel], ref[sel])
            sq += float(np.sum(e**2))
            n += len(e)
            if sel[-1]:
                last_err = float(e[-1])
        with st.lock:
            if st.results.generation == gen:
                st.results.local_rmse_m = math.sqrt(sq / n) if n else math.nan
                st.results.local_err_now_m = last_err

    # ---- exports needing the pipeline ---------------------------------------------------
    def smoothed_trajectory(self) -> list[tuple[int, np.ndarray]]:
        """The global estimator's smoothed trajectory, as far as the run is computed."""
        if self.stored is not None:
            return list(self._stored_smoothed)
        with self.pipeline_lock:
            if self.pipeline is None:
                return []
            traj = list(self.pipeline.global_estimator.smoothed_trajectory())
            rec = self.recorder
        if rec.est_origin is None or self.data.enu_origin_lla is None:
            return traj
        return reexpress_enu(traj, rec.est_origin, self.data.enu_origin_lla)

    def odometry_for_refuse(self) -> list[OdometrySample]:
        """The log's odometry, or the VIO's as far as the run is computed."""
        if self.data.odom_source == "log":
            return self.data.odometry
        return list(self._stored_local) if self.stored is not None else list(self.recorder.local)

    def stored_local(self) -> list[OdometrySample]:
        """The odometry the computed run fused (kept with a stored run)."""
        return list(self._stored_local) if self.stored is not None else list(self.recorder.local)


_UNSET = object()


class _ImageCursor:
    """The log's camera images by stamp, decoded one at a time on request: it walks the image
    topic forward (re-opening the log for an earlier stamp) and decodes only the frame asked for."""

    def __init__(self, path: Path, config: GvioConfig) -> None:
        self.path, self.config = path, config
        self._it: Iterator | None = None
        self._last_t = math.inf

    def _open(self) -> None:
        from gvio.app.logio import ReaderSettings, open_log

        self.reader = open_log(self.path, self.config.topics, ReaderSettings.from_config(self.config))
        kinds = {t: k for k, t in self.reader._usable.items() if k in ("image", "image_raw")}
        self._kinds = kinds
        self._it = self.reader.iter_raw(kinds)
        self._last_t = -math.inf

    def image_at(self, t_ns: int) -> np.ndarray | None:
        """The gray image stamped ``t_ns``, or None (no such frame, or it cannot be decoded)."""
        if self._it is None or t_ns <= self._last_t:
            self._open()
        for raw in self._it:
            try:
                stamp = int(raw.msg.header.stamp.sec) * NS_PER_S + int(raw.msg.header.stamp.nanosec)
            except AttributeError:
                continue
            self._last_t = stamp
            if stamp < t_ns:
                continue
            if stamp > t_ns:
                return None
            try:
                return self.reader._convert(self._kinds[raw.topic], raw, {}).image_gray
            except Exception:  # noqa: BLE001 - a bad image leaves the panel as it was
                return None
        return None


def _entry_stream(arrays: dict[str, np.ndarray]) -> Iterator:
    """The measurements of a cache entry as the viewer streams them (no ground truth), with an
    empty image at each camera frame: nothing is decoded."""
    others = odom_cache._stream_from_arrays(arrays)
    pos, t_ns = arrays["pos"], arrays["t_ns"]
    empty = np.zeros((0, 0), np.uint8)
    j, n_frames = 0, len(pos)
    for i, m in enumerate(others):
        while j < n_frames and pos[j] == i:
            yield CameraFrame(int(t_ns[j]), empty)
            j += 1
        if not isinstance(m, GroundTruthPose):
            yield m
    while j < n_frames:
        yield CameraFrame(int(t_ns[j]), empty)
        j += 1


def _tracks_px(tracks: dict) -> np.ndarray:
    """(N, 2) pixel positions of the tracked features (``StepOutput.tracks``)."""
    uv = tracks.get("uv_px")
    arr = np.asarray(uv if uv is not None else (), dtype=float)
    return arr.reshape(-1, 2) if arr.size else np.zeros((0, 2))


# ----------------------------------------------------------------------------------------------
# Session: the controller shared by the GUI and the API, and its worker thread
# ----------------------------------------------------------------------------------------------
@dataclass
class _Command:
    kind: str
    arg: Any = None
    done: threading.Event = field(default_factory=threading.Event)
    error: str | None = None


class ReplaySession:
    """One replay that every browser tab and API client shares.

    The engine computes the run ahead of the playhead (as fast as it can, paused or not); what
    the viewer shows (``state.results``) is the computed run's prefix at the playhead. A seek
    within the computed part is a prefix (a few copies of arrays), a seek beyond it waits for
    the engine. A threshold or outage change re-runs the engine from the start only when the
    run has already passed the time it changes; until the new run reaches the playhead the
    shown results stay (they are the same up to there).
    """

    def __init__(
        self,
        log_path: str | Path,
        config: GvioConfig | None = None,
        speed: float = 1.0,
        pipeline_factory: Callable[..., Any] = default_pipeline_factory,
        autoplay: bool = False,
        odom_source: str = "auto",
    ) -> None:
        self.config = config or GvioConfig()
        self.odom_source = odom_source
        self.state = ViewerState(self.config.global_fusion, speed=ReplayClock.check_speed(speed))
        self.pipeline_factory = pipeline_factory
        data = load_log(log_path, self.config, odom_source=odom_source)
        self.clock = ReplayClock(data.info.start_ns, self.state.speed)
        self._commands: collections.deque[_Command] = collections.deque()
        self._stop = threading.Event()
        self._rtf_window: collections.deque[tuple[float, int]] = collections.deque(maxlen=200)
        self._last_local_metrics = 0.0
        self._refuse_lock = threading.Lock()
        # what the re-fusion derives from each measurement alone, kept across re-fusions of this log
        self._refuse_prepared: tuple[Any, PreparedInputs] | None = None
        self.refused_trajectory: list[tuple[int, np.ndarray]] = []
        self.preview: dict = {"state": "none"}  # the whole run's trajectory, once computed
        self.preview_trajectory: list[tuple[int, np.ndarray]] = []
        self.preview_run: ComputedRun | None = None  # the computed run the whole-run trajectory is of
        self.shown = 0  # measurements of the computed run shown (the playhead)
        self._display_gen = 0
        self._hold: tuple[int, bool] | None = None  # (playhead t_ns, same results) while a re-run catches up
        self._seeking: int | None = None  # the target (t_ns) of a seek beyond the computed run, while pending
        self._seeks_pending = 0  # seeks submitted and not yet done
        self.reruns = 0
        self.engine = ReplayEngine(self.state, data, self.config, pipeline_factory)
        with self.state.lock:
            self.state.log = data.info
        self._open_engine()
        self._thread = threading.Thread(target=self._run, name="gvio-replay", daemon=True)
        self._thread.start()
        if autoplay:
            self.play()

    # ---- public controls (thread-safe; called by the GUI and the API) --------------------
    @property
    def data(self) -> LogData:
        return self.engine.data

    def computed_positions(self, start: int, run: object = None) -> tuple[ComputedRun, np.ndarray]:
        """The run being computed and its global positions (log ENU, m) from pose ``start`` on
        (from the first when ``run`` is not that run): the whole run as far as it is known."""
        with self.state.lock:
            comp = self.engine.computed
            gp = comp.results.global_poses
            start = start if comp is run else 0
            return comp, gp.p[start : gp.n].copy()

    def now_ns(self) -> int:
        """The playhead: the log time of the last measurement shown."""
        with self.state.lock:
            t = self.state.results.processed_t_ns
        return int(t if t is not None else self.data.info.start_ns)

    def play(self) -> None:
        with self.state.lock:
            if self.state.results.finished:
                self._submit(_Command("seek", self.data.info.start_ns), wait=False)
            self.clock.play(self.now_ns())
            self.state.playing = True
            self.state.revision += 1
            self.state.changed.notify_all()

    def pause(self) -> None:
        with self.state.lock:
            self.clock.pause(self.now_ns())
            self.state.playing = False
            self.state.revision += 1
            self.state.changed.notify_all()

    def set_speed(self, speed: float) -> float:
        with self.state.lock:
            self.clock.set_speed(speed, self.now_ns())
            self.state.speed = self.clock.speed
            self.state.revision += 1
            self.state.changed.notify_all()
            return self.state.speed

    def step(self, timeout: float = 10.0) -> None:
        """Advance to the next global pose (pauses first)."""
        self.pause()
        self._submit(_Command("step"), wait=True, timeout=timeout)

    def seek(self, t_s: float, wait: bool = True, timeout: float = 120.0) -> None:
        """Go to ``t_s`` seconds after the start (within what is computed: at once)."""
        info = self.data.info
        if not math.isfinite(t_s) or t_s < 0 or t_s > info.duration_s + 1e-9:
            raise UserError(f"seek to {t_s} s: outside the log (0 .. {info.duration_s:.3f} s)")
        self._submit(_Command("seek", info.start_ns + round(t_s * NS_PER_S)), wait=wait, timeout=timeout)

    def wait_for_seek(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the seeks submitted to be shown; False: still computing."""
        t_end = time.monotonic() + timeout_s
        with self.state.lock:
            while self._seeks_pending and time.monotonic() < t_end:
                self.state.changed.wait(min(0.05, max(t_end - time.monotonic(), 0.0)))
            return not self._seeks_pending

    def restart(self, wait: bool = True) -> None:
        self._submit(_Command("seek", self.data.info.start_ns), wait=wait)

    def _change_ns(self) -> int:
        """Where a live change takes effect: just after the measurement shown last, so what is
        shown stays what a re-run gives."""
        return self.now_ns() + 1

    def set_params(self, params: GatingParams) -> GatingParams:
        """Apply new gating thresholds from the current log time on."""
        self.state.schedule_params(self._change_ns(), params)
        return params

    def update_params(self, **changes) -> GatingParams:
        with self.state.lock:
            merged = self.state.params.model_dump()
            merged.update(changes)
            p = GatingParams.model_validate(merged)
            self.state.schedule_params(self._change_ns(), p)
            return p

    def cut_gnss(self):
        """Cut GNSS from now on (an open-ended outage), until ``restore_gnss``."""
        with self.state.lock:
            o = self.state.live_cut()
            return o if o is not None else self.state.add_outage(self._change_ns(), None, source="live")

    def restore_gnss(self):
        with self.state.lock:
            o = self.state.live_cut()
            if o is None:
                return None
            o.end_ns = max(self._change_ns(), o.start_ns + 1)
            self.state.inputs_changed(o.end_ns)
            self.state.revision += 1
            self.state.changed.notify_all()
            return o

    def add_outage(self, start_s: float, end_s: float):
        info = self.data.info
        if not (math.isfinite(start_s) and math.isfinite(end_s)) or start_s < 0 or end_s <= start_s:
            raise UserError(f"outage {start_s}..{end_s} s: need 0 <= start < end")
        return self.state.add_outage(info.start_ns + int(start_s * NS_PER_S), info.start_ns + int(end_s * NS_PER_S))

    def remove_outage(self, outage_id: int) -> bool:
        return self.state.remove_outage(outage_id)

    def open_log(self, path: str | Path, name: str | None = None, timeout: float = 300.0) -> LogInfo:
        """Validate and cache a new log, then switch the replay to it (paused at its start)."""
        data = load_log(path, self.config, name=name, odom_source=self.odom_source)  # LogError -> caller
        try:  # the estimator must start on it before the replay switches
            self.pipeline_factory(self.config, data.calibration, data.odom_source)
        except Exception as e:
            raise UserError(
                f"{path}: cannot start the estimator with odometry source {data.odom_source!r}: {type(e).__name__}: {e}"
            ) from e
        self._submit(_Command("open", data), wait=True, timeout=timeout)
        return data.info

    def close(self) -> None:
        self._stop.set()
        with self.state.lock:
            self.state.changed.notify_all()
        self._thread.join(timeout=5)
        self.engine.close()
        storing = getattr(self, "_storing", None)
        if storing is not None:  # a whole run being stored: let it finish
            storing.join(timeout=60)

    def status(self) -> dict:
        """Time, mode and live figures as plain values (the API, the badge and the figures)."""
        st = self.state
        with st.lock:
            info = st.log
            res = st.results
            t_ns = res.processed_t_ns if res.processed_t_ns is not None else info.start_ns
            live = st.live_cut()
            n_err = len(res.err_global_m)
            rate = res.fixes_accepted / res.fixes_received if res.fixes_received else math.nan
            comp = self.engine.computed
            computed_ns = comp.last_t_ns() or info.start_ns
            computed_s = (computed_ns - info.start_ns) / NS_PER_S
            return {
                "log": info.name,
                "t_s": (t_ns - info.start_ns) / NS_PER_S,
                "t_ns": int(t_ns),
                "duration_s": info.duration_s,
                "computed_s": computed_s,
                "playing": st.playing,
                "speed": st.speed,
                "finished": res.finished,
                "generation": res.generation,
                "mode": res.mode.value,
                "mode_label": MODE_STYLE[res.mode][0],
                "last_reason": res.last_reason,
                "gnss_cut": live is not None or any(o.contains(t_ns) for o in st.outages),
                "vio_status": res.vio_status,
                "odometry": self._odometry_status(),
                "refuse": {"running": st.refuse_running, "progress": st.refuse_progress},
                "seek": None
                if self._seeking is None
                else {"target_s": (self._seeking - info.start_ns) / NS_PER_S, "computed_s": computed_s},
                "figures": {
                    "global_error_now_m": res.err_global_m[-1] if n_err else math.nan,
                    "global_rmse_m": res.global_rmse_m,
                    "local_error_now_m": res.local_err_now_m,
                    "local_rmse_m": res.local_rmse_m,
                    "gnss_available_rate": rate,
                    "fixes_received": res.fixes_received,
                    "fixes_accepted": res.fixes_accepted,
                    "fixes_cut": res.fixes_cut,
                    "vio_collapses": res.vio_collapses,
                    "real_time_factor": st.real_time_factor if st.playing else math.nan,
                    "global_poses": res.global_poses.n,
                    "distance_m": res.err_dist_m[-1] if n_err else math.nan,
                },
                "gnss_calibration": res.gnss_calibration
                if res.gnss_calibration is not None or self.data.odom_source != "vio"
                else {
                    "note": "GNSS time offset, lever arm and odometry scale not estimated on the VIO's odometry "
                    "(global_fusion.calibration.with_vio)"
                },
            }

    def _odometry_status(self) -> dict:
        """Where the odometry comes from, for the user: the cache (and the whole-run trajectory),
        the VIO in its worker process (how far ahead it is, a death and its restart), the VIO
        running in this process (its rate against real time), or the log; and whether the log's
        measurements came decoded from the cache (``decoded``). Under the state lock."""
        out = self._odometry_source()
        out["decoded"] = {"cached": self.data.decoded_hit, "note": self.data.decoded_note}
        return out

    def _odometry_source(self) -> dict:
        data, eng = self.data, self.engine
        if data.odom_source != "vio":
            return {"source": data.odom_source, "preview": dict(self.preview)}
        if eng.cache_entry is not None:
            return {"source": "cache", "entry": eng.cache_entry.name, "preview": dict(self.preview)}
        st = self.state
        start = data.info.start_ns
        playhead_s = ((st.results.processed_t_ns or start) - start) / NS_PER_S
        if eng.feed is not None:
            w = eng.feed.status()
            last_ns = w.pop("ahead_to_ns")
            ahead_to_s = (last_ns - start) / NS_PER_S if last_ns is not None else 0.0
            return {
                "source": "vio-worker",
                "worker": w,
                "vio_s": ahead_to_s,
                "ahead_s": max(ahead_to_s - playhead_s, 0.0),
                "processed_s": playhead_s,
                "note": eng.cache_note,
                "preview": dict(self.preview),
            }
        return {
            "source": "vio-live",
            "rate_x": st.real_time_factor if st.playing and math.isfinite(st.real_time_factor) else None,
            "processed_s": playhead_s,
            "note": eng.cache_note,
        }

    def mode_timeline(self) -> list[dict]:
        st = self.state
        with st.lock:
            start = st.log.start_ns
            return [
                {
                    "t_s": (m.t_ns - start) / NS_PER_S,
                    "mode": FusionMode(m.mode).value,
                    "phi": m.phi,
                    "psi": m.psi,
                    "reason": m.reason,
                }
                for m in st.results.mode_changes
            ]

    # ---- what is shown: a prefix of the computed run ---------------------------------------
    def _open_engine(self) -> None:
        """Start the engine's first run of the log shown at its start, paused; with a stored run
        of this log and configuration (``runstore``) that run is shown instead of computed."""
        self._opened_wall = time.perf_counter()
        self.reruns = 0
        self.engine.restart()
        eng = self.engine
        self._run_path = self._stored_run_path()
        if self._run_path is not None and self._run_path.exists() and eng.use_stored(self._run_path):
            log.info("viewer: the whole run is stored: %s", self._run_path)
        with self.state.lock:
            self._hold = None
            self.preview_trajectory = []
            self.preview_run = None
            whole = eng.cache_entry is not None or eng.feed is not None or self.data.odom_source != "vio"
            self.preview = {"state": "running", "serial": eng.data.serial} if whole else {"state": "none"}
            self._reveal(0, new_generation=True)
        if eng.stored is not None:
            self._note_whole_run()

    def _stored_run_path(self) -> Path | None:
        """Where the whole run of the open's thresholds is (or would be) stored."""
        from gvio.app.logio import ReaderSettings, open_log

        folder = runstore.runs_dir()
        if folder is None:
            return None
        try:
            reader = open_log(self.data.path, self.config.topics, ReaderSettings.from_config(self.config))
            p0 = GatingParams.from_config(self.state.base_config)
            key = runstore.run_key(list(reader.files), self.engine._config_at(p0).model_dump_json())
        except Exception as e:  # noqa: BLE001 - the stored run is an optimisation
            log.info("viewer: no stored run for %s (%s)", self.data.path, e)
            return None
        return None if key is None else folder / f"{key}.npz"

    def _store_run(self, comp: ComputedRun, local: list, smoothed: list, path: Path) -> None:
        t0 = time.perf_counter()
        try:
            runstore.save(path, comp, local, smoothed)
        except Exception as e:  # noqa: BLE001 - a folder that cannot take it costs nothing but the speed-up
            why = getattr(e, "strerror", None) or f"{type(e).__name__}: {e}"
            note = f"whole run not stored in {path.parent} ({why}): the next open computes it again"
            log.warning("viewer: %s", note)
            with self.state.lock:
                self.preview = {**self.preview, "store_note": note}
                self.state.revision += 1
            return
        log.info("viewer: whole run stored: %s (%.2f s)", path, time.perf_counter() - t0)

    def _reveal(self, k: int, new_generation: bool = False) -> None:
        """Show the computed run's first ``k`` measurements (a new generation: drawn afresh)."""
        st = self.state
        with st.lock:
            comp = self.engine.computed
            k = max(0, min(k, len(comp)))
            old = st.results
            if new_generation:
                self._display_gen += 1
            res = comp.prefix(k, self._display_gen, self.data.info.start_ns)
            if not new_generation and old.generation == res.generation:
                res.local_rmse_m, res.local_err_now_m = old.local_rmse_m, old.local_err_now_m
            st.results = res
            self.shown = k
            if res.finished and st.playing:
                st.playing = False
                self.clock.pause(res.processed_t_ns)
            if new_generation:
                st.revision += 1
            st.changed.notify_all()

    def _compute(self, wall_budget_s: float) -> bool:
        """Feed the engine for up to ``wall_budget_s``; False when it can feed nothing more now
        (the end of the log, or the VIO worker has not got further)."""
        eng = self.engine
        t_end = time.perf_counter() + wall_budget_s
        fed = False
        while eng.feed_next():
            fed = True
            if time.perf_counter() > t_end:
                break
        waiting = eng.waiting  # a look at the next measurement: it may find the end of the log
        if fed:
            eng.settle()
        if eng.computed.finished:  # (also when the end was found just now: the whole run is shown)
            self._note_whole_run()
        if self._hold is not None:
            self._release_hold()
        return fed and not eng.computed.finished and not waiting

    def _release_hold(self) -> None:
        """After a re-run: show it once it has passed the playhead."""
        t_ns, same = self._hold
        comp = self.engine.computed
        if not comp.finished and (not comp.n or comp.last_t_ns() <= t_ns):
            return
        self._hold = None
        self._reveal(comp.count_until(t_ns), new_generation=not same)

    def _check_inputs(self) -> None:
        """A threshold or outage change: re-run when the computed run already passed its time."""
        st = self.state
        t_inv = st.take_inputs_change()
        if t_inv is None:
            return
        comp = self.engine.computed
        if not comp.n or comp.last_t_ns() < t_inv:
            return  # the run applies it when it gets there
        playhead = self.now_ns() if self._hold is None else self._hold[0]
        same = t_inv > playhead and (self._hold is None or self._hold[1])
        self.reruns += 1
        log.info(
            "viewer: thresholds or outages changed from t=%.2f s: the run is computed again",
            (t_inv - self.data.info.start_ns) / NS_PER_S,
        )
        self.engine.restart()
        self._hold = (playhead, same)
        if playhead <= self.data.info.start_ns:
            self._hold = None
            self._reveal(0, new_generation=not same)

    def _note_whole_run(self) -> None:
        """The first whole run of a log: its global trajectory is drawn faintly under the replay."""
        if self.preview.get("state") == "ready":
            return
        comp = self.engine.computed
        with self.state.lock:
            gp = comp.results.global_poses
            poses = []
            for i in range(gp.n):
                T = np.eye(4)
                T[:3, :3] = R_from_wxyz(gp.wxyz[i])
                T[:3, 3] = gp.p[i]
                poses.append((int(gp.t_ns[i]), T))
            self.preview_trajectory = poses
            self.preview_run = comp
            wall = time.perf_counter() - self._opened_wall
            self.preview = {
                "state": "ready",
                "serial": self.data.serial,
                "poses": len(poses),
                "wall_s": wall,
                "stored": self.engine.stored is not None,
            }
            self.state.revision += 1
        log.info("viewer: whole run computed: %d global poses, %.2f s after the open", len(poses), wall)
        gt = self.data.ground_truth  # its orientations for an export, converted aside now that the run is done
        threading.Thread(target=lambda: gt.wxyz, name="gvio-gt-orientations", daemon=True).start()
        st = self.state
        with st.lock:
            pristine = self.reruns == 0 and not st.param_schedule and not st.outages
        eng = self.engine
        path = getattr(self, "_run_path", None)
        if eng.stored is None and pristine and path is not None and not path.exists():
            local, smoothed = eng.stored_local(), eng.smoothed_trajectory()
            self._storing = threading.Thread(
                target=self._store_run, args=(comp, local, smoothed, path), name="gvio-store-run", daemon=True
            )
            self._storing.start()

    # ---- re-fuse -------------------------------------------------------------------------
    def refuse(self) -> RefuseReport:
        """Re-run the global fusion over the whole log from cached odometry and fixes, with the
        current thresholds and outages; report the new RMSE beside the previous one. Runs on the
        caller's thread (the replay goes on); ``state.refuse_progress`` says how far it is."""
        if not self._refuse_lock.acquire(blocking=False):
            raise UserError("a re-fuse is already running")
        try:
            with self.state.lock:
                self.state.refuse_running = True
                self.state.refuse_progress = {"phase": "starting", "done": 0, "total": 0}
                params = self.state.params
                outages = self.state.outage_intervals()
                previous = self.state.refuse
            data = self.data
            if self._refuse_prepared is None or self._refuse_prepared[0] is not data:
                self._refuse_prepared = (data, PreparedInputs())
            odometry = self.engine.odometry_for_refuse()
            if not odometry:
                raise UserError("nothing to re-fuse yet: no odometry (play the replay first)")
            fixes = [f for f in data.fixes if not any(a <= f.t_ns and (b is None or f.t_ns < b) for a, b in outages)]
            runs = 1 if previous is not None else 2
            new = self._run_refuse(params, odometry, fixes, "new thresholds", runs)
            if previous is not None:
                old = (previous.new_rmse_m, previous.new_smoothed_rmse_m, previous.params)
            else:
                p0 = GatingParams.from_config(self.state.base_config)
                base = self._run_refuse(p0, odometry, fixes, "starting thresholds", runs)
                old = (base["rmse"], base["smoothed_rmse"], p0.model_dump())
            start = data.info.start_ns
            rep = RefuseReport(
                params=params.model_dump(),
                new_rmse_m=new["rmse"],
                old_rmse_m=old[0],
                new_smoothed_rmse_m=new["smoothed_rmse"],
                old_smoothed_rmse_m=old[1],
                old_params=old[2],
                n_poses=len(new["result"].poses),
                wall_s=new["wall_s"],
                collapses=int(new["result"].collapses),
                gnss_available_rate=new["rate"],
                outages=[((a - start) / NS_PER_S, None if b is None else (b - start) / NS_PER_S) for a, b in outages],
            )
            with self.state.lock:
                self.state.refuse = rep
                self.state.refuse_serial += 1
                self.refused_trajectory = new["smoothed"]
                self.state.revision += 1
            return rep
        finally:
            with self.state.lock:
                self.state.refuse_running = False
                self.state.refuse_progress = None
            self._refuse_lock.release()

    def _run_refuse(self, params: GatingParams, odometry, fixes, phase: str, runs: int) -> dict:
        cfg = self.engine._config_at(params)
        st = self.state
        total = len(odometry) + len(fixes)
        with st.lock:
            prog = st.refuse_progress or {}
            run_i = prog.get("run", 0) + 1
            st.refuse_progress = {"phase": phase, "run": run_i, "runs": runs, "done": 0, "total": total}
        count = [0]

        def on_step(m, step) -> None:
            count[0] += 1
            if count[0] % 25 == 0:
                with st.lock:
                    st.refuse_progress = {"phase": phase, "run": run_i, "runs": runs, "done": count[0], "total": total}

        t0 = time.perf_counter()
        prepared = self._refuse_prepared[1] if self._refuse_prepared is not None else None
        result = refusion(
            cfg,
            odometry,
            fixes,
            self.data.calibration,
            odom_source=self.data.odom_source,
            on_step=on_step,
            prepared=prepared,
        )
        wall = time.perf_counter() - t0
        gt = self.data.ground_truth
        origin, log_origin = result.enu_origin_lla, self.data.enu_origin_lla
        causal, smoothed = result.causal, result.smoothed
        if origin is not None and log_origin is not None:
            causal, smoothed = reexpress_enu(causal, origin, log_origin), reexpress_enu(smoothed, origin, log_origin)
        n_acc = sum(1 for d in result.fix_decisions if d.accepted)  # the latest decision per fix
        n_fixes = sum(1 for d in result.decisions if not d.is_revision)
        return {
            "result": result,
            "wall_s": wall,
            "rmse": trajectory_rmse(causal, gt),
            "smoothed": smoothed,
            "smoothed_rmse": trajectory_rmse(smoothed, gt),
            "rate": n_acc / n_fixes if n_fixes else math.nan,
        }

    # ---- worker --------------------------------------------------------------------------
    def _submit(self, cmd: _Command, wait: bool, timeout: float = 30.0) -> None:
        with self.state.lock:
            self._commands.append(cmd)
            self._seeks_pending += cmd.kind == "seek"
            self.state.changed.notify_all()
        if wait and threading.current_thread() is not self._thread:
            if not cmd.done.wait(timeout):
                raise UserError(f"{cmd.kind}: the replay did not finish it within {timeout:.0f} s")
            if cmd.error:
                raise UserError(cmd.error)

    def _idle(self) -> bool:
        """Nothing to do: no command, not playing, nothing left to compute or to re-run. Under the lock."""
        st = self.state
        return (
            not self._commands
            and not (st.playing and not st.results.finished)
            and self.engine.computed.finished
            and not (self.engine.feed is not None and self.engine.feed.alive)
            and st._inputs_changed_from_ns is None
            and self._hold is None
        )

    def _run(self) -> None:
        st = self.state
        while not self._stop.is_set():
            with st.lock:
                while not self._stop.is_set() and self._idle():
                    st.changed.wait(0.25)
                cmds = list(self._commands)
                self._commands.clear()
            for cmd in cmds:
                try:
                    self._handle(cmd)
                except Exception as e:
                    log.exception("replay command %s failed", cmd.kind)
                    cmd.error = f"{cmd.kind} failed: {type(e).__name__}: {e}"
                finally:
                    cmd.done.set()
            if self._commands or self._stop.is_set():
                continue
            try:
                if self.engine.feed is not None:  # the worker's news (frames, a death) at once
                    self.engine.feed.poll()
                self._check_inputs()
                if st.playing and not st.results.finished:
                    self._play_slice()
                elif not self._compute(SLICE_WALL_S):
                    self._wait_for_worker()  # (also takes the worker's last word on the cache entry)
            except Exception as e:
                log.exception("replay stopped by an estimator error")
                with st.lock:
                    st.playing = False
                    st.results.finished = True
                    st.results.last_reason = f"replay stopped: {type(e).__name__}: {e}"
                    self.engine.computed.finished = True

    def _wait_for_worker(self) -> None:
        """The engine waits for the VIO worker: look again shortly (or at once on a control)."""
        feed = self.engine.feed
        if feed is not None:
            feed.poll()
        with self.state.lock:
            if not self._commands:
                self.state.changed.wait(0.02 if feed is not None and not feed.done else 0.1)

    def _handle(self, cmd: _Command) -> None:
        if cmd.kind == "seek":
            try:
                self._seek(int(cmd.arg))
            finally:
                with self.state.lock:
                    self._seeks_pending = max(self._seeks_pending - 1, 0)
                    self._seeking = None
                    self.state.changed.notify_all()
        elif cmd.kind == "step":
            self._step()
        elif cmd.kind == "open":
            data: LogData = cmd.arg
            old = self.engine
            with self.state.lock:
                self.state.playing = False
                self.clock.pause(data.info.start_ns)
                self.state.outages = []
                self.state.param_schedule = []
                self.state.params = GatingParams.from_config(self.state.base_config)
                self.state.take_inputs_change()
                self.state.refuse = None
                self.refused_trajectory = []
                self.engine = ReplayEngine(self.state, data, self.config, self.pipeline_factory)
                self.state.log = data.info
            old.close()
            self._open_engine()

    def _seek(self, t_ns: int) -> None:
        """Show the run at ``t_ns``: a prefix of the computed run, computing up to it first when
        the engine has not got there (shown as it goes; a newer control abandons it)."""
        self._check_inputs()
        comp = self.engine.computed
        start = self.data.info.start_ns
        t_ns = start if t_ns <= start else t_ns
        last_show = -math.inf  # the part computed already is shown at once, then every 0.5 s
        with self.state.lock:
            self._seeking = t_ns  # (the status shows how far the run is computed towards it)
        while self._hold is not None or (not comp.finished and (not comp.n or comp.last_t_ns() <= t_ns)):
            if self._stop.is_set() or self._commands:
                break
            if not self._compute(SLICE_WALL_S) and not comp.finished:
                self._wait_for_worker()
            comp = self.engine.computed
            if self._hold is None and time.perf_counter() - last_show > 0.5:  # on the way: show the progress
                last_show = time.perf_counter()
                k = comp.count_until(t_ns)
                if k > self.shown:
                    self._reveal(k)
        if self._hold is not None:
            return
        k = comp.count_until(t_ns)
        self._reveal(k, new_generation=k < self.shown)
        self.engine.update_local_metrics()
        with self.state.lock:
            self.clock.seek(self.now_ns())

    def _step(self) -> None:
        """Show the run up to its next global pose."""
        t_end = time.perf_counter() + 10.0
        while self._hold is not None and time.perf_counter() < t_end and not self._stop.is_set():
            if not self._compute(SLICE_WALL_S):
                self._wait_for_worker()
        comp = self.engine.computed
        n0 = comp.global_count(self.shown)
        k = self.shown
        while time.perf_counter() < t_end and not self._stop.is_set():
            if k < len(comp):
                k += 1
                if comp.global_count(k) > n0:
                    break
                continue
            if comp.finished:
                break
            if not self._compute(SLICE_WALL_S) and not comp.finished:
                self._wait_for_worker()
        self._reveal(k)
        with self.state.lock:
            self.clock.seek(self.now_ns())

    def _play_slice(self) -> None:
        st = self.state
        with st.lock:
            target = self.clock.target_ns()
            speed = self.clock.speed
        comp = self.engine.computed
        t_end = time.perf_counter() + SLICE_WALL_S
        if self._hold is None:
            while not comp.finished and (not comp.n or comp.last_t_ns() <= target) and time.perf_counter() < t_end:
                if not self._compute(t_end - time.perf_counter()):
                    break
            if self._hold is None:  # (a re-run may have started meanwhile)
                k = comp.count_until(target)
                if k != self.shown:
                    self._reveal(k)
        else:
            self._compute(SLICE_WALL_S)
        now = time.monotonic()
        proc = self.now_ns()
        self._rtf_window.append((now, proc))
        while len(self._rtf_window) > 2 and now - self._rtf_window[0][0] > 2.0:
            self._rtf_window.popleft()
        if len(self._rtf_window) >= 2:
            (w0, l0), (w1, l1) = self._rtf_window[0], self._rtf_window[-1]
            if w1 - w0 > 0.2:
                with st.lock:
                    st.real_time_factor = (l1 - l0) / NS_PER_S / (w1 - w0)
        if now - self._last_local_metrics > LOCAL_METRICS_PERIOD_S:
            self._last_local_metrics = now
            self.engine.update_local_metrics()
        comp = self.engine.computed
        at_frontier = self._hold is not None or self.shown >= len(comp)
        if at_frontier and not comp.finished:
            with st.lock:
                target = self.clock.target_ns()
                if math.isfinite(target) and target - proc > 0.5 * NS_PER_S * max(speed, 1.0):
                    # the run cannot keep up: the clock follows it instead of piling up lag
                    self.clock.seek(proc)
            if self.engine.waiting:
                self._wait_for_worker()
            return
        if math.isinf(speed) or self.shown >= len(comp):
            return
        nt = int(comp.t_ns[self.shown])
        with st.lock:
            target = self.clock.target_ns()
        if nt <= target:
            return
        wait_s = min((nt - target) / NS_PER_S / speed, 0.02)
        if comp.finished or not self._compute(wait_s):  # the time to the next measurement computes ahead
            with st.lock:
                st.changed.wait(wait_s)


# ----------------------------------------------------------------------------------------------
# Metrics of a re-fuse
# ----------------------------------------------------------------------------------------------
def trajectory_rmse(poses: list[tuple[int, np.ndarray]], gt: GroundTruthTrack) -> float:
    """Position RMSE (m) against ground truth at the poses' times (ENU, no alignment)."""
    if len(gt) < 2 or not poses:
        return math.nan
    t = np.array([p[0] for p in poses], dtype=np.int64)
    p = np.array([T[:3, 3] for _, T in poses])
    ok = (t >= gt.t_ns[0]) & (t <= gt.t_ns[-1])
    if not ok.any():
        return math.nan
    return metrics.rmse_m(np.linalg.norm(p[ok] - gt.position_at(t[ok]), axis=1))
