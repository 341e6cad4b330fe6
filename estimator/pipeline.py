"""The estimator pipeline: local odometry source + global estimator, fed one measurement at a time.

Like kiss-icp's orchestrator, each step is one line calling a named part::

    pipeline = Pipeline(config, calibration, odom_source="log")
    for m in measurements:              # log-time order
        step = pipeline.feed(m)         # StepOutput: global pose, GNSS decision, mode changes, ...

``odom_source="log"`` fuses the log's own ``/odom`` (any ``nav_msgs/Odometry`` source);
``odom_source="vio"`` runs our visual-inertial odometry (``estimator.vio.VioEstimator``) on the
IMU and camera and fuses its output. ``refuse()`` re-runs the global fusion over cached
odometry and fixes (the viewer's "re-fuse" button, ``gvio run``).
"""

from __future__ import annotations

import heapq
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gvio.estimator.config import EstimatorConfig, GlobalFusionConfig
from gvio.estimator.global_fusion.estimator import GlobalEstimator
from gvio.estimator.types import (
    Calibration,
    CameraFrame,
    GlobalPose,
    GnssDecision,
    GnssFix,
    ImuSample,
    Measurement,
    ModeChange,
    OdometrySample,
)

ODOM_SOURCES = ("log", "vio")


class OdometrySourceUnavailable(RuntimeError):
    """The requested odometry source cannot be used (e.g. the VIO is not built)."""


@dataclass
class StepOutput:
    """What one ``Pipeline.feed`` produced.

    ``odom`` is the odometry sample fed to the global estimator in this step (from the log or
    the VIO), ``vio_status`` / ``tracks`` what the VIO reported (None with ``odom_source="log"``).
    """

    global_pose: GlobalPose | None = None
    gnss_decision: GnssDecision | None = None
    mode_changes: list[ModeChange] = field(default_factory=list)
    odom: OdometrySample | None = None
    vio_status: Any | None = None
    tracks: Any | None = None
    # wall milliseconds of this step: the VIO (front-end and back-end as it reports them) and the
    # global estimator (for benchmarks and the viewer's real-time figures; 0 when not run)
    vio_ms: float = 0.0
    vio_frontend_ms: float = 0.0
    global_ms: float = 0.0


def fusion_config_for(config: GlobalFusionConfig, odom_source: str) -> GlobalFusionConfig:
    """The global-fusion config for an odometry source.

    Our VIO's pose covariance is the marginal of its newest pose in the sliding window: absolute
    in its odometry frame (0.2-1.5 m, gauge-dependent), neither growing like a dead-reckoning
    covariance nor the covariance of one step. Read as per-step (what ``odom_covariance: auto``
    falls back to when the difference of two is not positive definite) it made every relative
    factor metres loose, so the graph followed the fixes, multipath included (urban_loop seed 1:
    smoothed 1.25 m against 0.62 m). So with ``odom_source="vio"`` an ``auto`` setting becomes
    ``ignore``: the relative factors use the configured drift sigmas (``odom_sigma_*``).

    The online GNSS calibration (time offset, lever arm) is off on the VIO's odometry unless
    ``calibration.with_vio`` is set: the VIO's scale drifts slowly (1-4 % over a cruise), which
    the calibration's model does not have, and it is taken up by t_d and the lever arm (see
    ``GnssCalibrationConfig.with_vio``).
    """
    if odom_source != "vio":
        return config
    update: dict = {}
    if config.odom_covariance == "auto":
        update["odom_covariance"] = "ignore"
    cal = config.calibration
    if not cal.with_vio and (cal.estimate_time_offset or cal.estimate_lever_arm or cal.estimate_odom_scale):
        update["calibration"] = cal.model_copy(
            update={"estimate_time_offset": False, "estimate_lever_arm": False, "estimate_odom_scale": False}
        )
    return config.model_copy(update=update) if update else config


def _make_vio(config: EstimatorConfig, calibration: Calibration):
    try:
        from gvio.estimator.vio import VioEstimator  # lazy: the VIO is optional for log odometry
    except ImportError as e:
        raise OdometrySourceUnavailable(
            f"odometry source 'vio' is not available ({e}); use odom_source='log' with a log that has /odom"
        ) from None
    return VioEstimator(calibration, config.vio)


def _vio_result(res: Any) -> tuple[OdometrySample | None, Any, Any]:
    """(odometry for the global estimator, VIO status, tracks) from what the VIO returned.

    Accepts None, an ``OdometrySample``, or a ``VioOutput``-like object (``T_odom_body``,
    ``segment_id``, ``cov_pose``, ``v_odom_mps``, ``failed``, ``status``, ``track_*``): its pose
    is fed only while it is ``tracking`` or flags a failure (not the identity poses it reports
    while initialising).
    """
    if res is None or isinstance(res, OdometrySample):
        return res, None, None
    status = getattr(res, "status", None)
    tracks = None
    if hasattr(res, "track_ids"):
        tracks = {
            "ids": res.track_ids,
            "uv_px": getattr(res, "track_uv_px", None),
            "ages": getattr(res, "track_ages", None),
        }
    odom = getattr(res, "odometry", None)
    if odom is None and hasattr(res, "T_odom_body"):
        failed = bool(getattr(res, "failed", False)) or status == "failed"
        if status == "tracking" or failed:
            odom = OdometrySample(
                int(res.t_ns),
                res.T_odom_body,
                int(res.segment_id),
                getattr(res, "cov_pose", None),
                getattr(res, "v_odom_mps", None),
                failed,
            )
    return odom, status, tracks


class Pipeline:
    """Odometry source (log ``/odom`` or the VIO) + ``GlobalEstimator``."""

    def __init__(self, config: EstimatorConfig, calibration: Calibration, odom_source: str = "log") -> None:
        if odom_source not in ODOM_SOURCES:
            raise OdometrySourceUnavailable(f"unknown odometry source {odom_source!r} (expected one of {ODOM_SOURCES})")
        self.config = config
        self.odom_source = odom_source
        self.vio = _make_vio(config, calibration) if odom_source == "vio" else None
        self.global_estimator = GlobalEstimator(fusion_config_for(config.global_fusion, odom_source), calibration)

    def feed(self, m: Measurement) -> StepOutput:
        """Route one measurement; returns what it produced."""
        out = StepOutput()
        ge = self.global_estimator
        clock = time.perf_counter
        t0 = clock()
        if isinstance(m, ImuSample):
            ge.feed_imu(m)
            if self.vio is not None:
                t1 = clock()
                out.odom, out.vio_status, out.tracks = _vio_result(self.vio.feed_imu(m))
                out.vio_ms = (clock() - t1) * 1e3
        elif isinstance(m, CameraFrame):
            if self.vio is not None:
                res = self.vio.feed_camera(m)
                out.vio_ms = (clock() - t0) * 1e3
                out.vio_frontend_ms = float(getattr(res, "frontend_ms", 0.0) or 0.0)
                out.odom, out.vio_status, out.tracks = _vio_result(res)
        elif isinstance(m, OdometrySample):
            if self.odom_source == "log":
                out.odom = m
        elif isinstance(m, GnssFix):
            out.gnss_decision = ge.feed_gnss(m)
            out.global_pose = ge.coast(m.t_ns)  # GNSS_ONLY while the odometry sends nothing
        t2 = clock()
        if out.odom is not None:
            out.global_pose = ge.feed_odometry(out.odom)
        out.mode_changes = ge.drain_mode_changes()
        t3 = clock()
        out.global_ms = (t3 - t2) * 1e3 + ((t2 - t0) * 1e3 if isinstance(m, GnssFix) else 0.0)
        return out

    def set_config(self, config: EstimatorConfig) -> None:
        """Live threshold change (applies from the next measurement)."""
        self.config = config
        self.global_estimator.set_config(fusion_config_for(config.global_fusion, self.odom_source))


@dataclass
class FusionResult:
    """Everything a full (re-)fusion produced."""

    poses: list[GlobalPose]  # causal, at odometry rate
    smoothed: list[tuple[int, np.ndarray]]  # (t_ns, T_enu_body) after the whole input
    decisions: list[GnssDecision]
    mode_changes: list[ModeChange]
    enu_origin_lla: tuple[float, float, float] | None
    collapses: int
    skipped: Counter
    update_times_s: list[float]
    time_to_first_pose_ns: int | None
    wall_time_s: float
    solver_failures: int = 0
    calibration: Any | None = None  # GnssCalibrationEstimate at the end (None: not estimated)
    calibration_history: list = field(default_factory=list)  # the estimates over time


def _kind_order(m: Measurement) -> int:
    return 0 if isinstance(m, ImuSample) else 1 if isinstance(m, OdometrySample) else 2


def refuse(
    config: EstimatorConfig | GlobalFusionConfig,
    odometry: Iterable[OdometrySample],
    fixes: Iterable[GnssFix],
    calibration: Calibration,
    imu: Iterable[ImuSample] | None = None,
    progress: Any | None = None,
    odom_source: str = "log",
) -> FusionResult:
    """Full global fusion from cached odometry and fixes (deterministic; no VIO re-run).

    Streams are merged by stamp (IMU, then odometry, then GNSS at equal stamps). ``progress``
    is an optional callable taking the number of measurements processed since its last call.
    ``odom_source``: where the odometry came from (``fusion_config_for``).
    """
    gcfg = fusion_config_for(config.global_fusion if isinstance(config, EstimatorConfig) else config, odom_source)
    t0 = time.perf_counter()
    ge = GlobalEstimator(gcfg, calibration)
    streams = [iter(odometry), iter(fixes)] + ([iter(imu)] if imu is not None else [])
    merged = heapq.merge(*streams, key=lambda m: (m.t_ns, _kind_order(m)))
    poses: list[GlobalPose] = []
    n = 0
    for m in merged:
        if isinstance(m, OdometrySample):
            g = ge.feed_odometry(m)
            if g is not None:
                poses.append(g)
        elif isinstance(m, GnssFix):
            ge.feed_gnss(m)
            g = ge.coast(m.t_ns)
            if g is not None:
                poses.append(g)
        else:
            ge.feed_imu(m)
        n += 1
        if progress is not None and n % 2000 == 0:
            progress(2000)
    ge.finish()
    if progress is not None:
        progress(n % 2000)
    smoothed = ge.smoothed_trajectory()
    return FusionResult(
        poses,
        smoothed,
        list(ge.decisions),
        ge.mode_history,
        ge.enu_origin_lla,
        ge.collapses,
        Counter(ge.skipped),
        list(ge.update_times_s),
        ge.time_to_first_pose_ns,
        time.perf_counter() - t0,
        ge.solver_failures,
        ge.calibration_estimate,
        ge.calibration_history,
    )
