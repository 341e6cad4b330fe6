"""The estimator pipeline: local odometry source + global estimator, fed one measurement at a time.

Like kiss-icp's orchestrator, each step is one line calling a named part::

    pipeline = Pipeline(config, calibration, odom_source="log")
    for m in measurements:              # log-time order
        step = pipeline.feed(m)         # StepOutput: global pose, GNSS decision, mode changes, ...

``odom_source="log"`` fuses the log's own ``/odom`` (any ``nav_msgs/Odometry`` source);
``odom_source="vio"`` runs our visual-inertial odometry (``estimator.vio.VioEstimator``) on the
IMU and camera and fuses its output. The loop that feeds a whole stream and collects the
results is ``estimator.run`` (``run``, ``Run``, ``refusion``).

The config a pipeline runs with is ``effective_config(config, odom_source)``, resolved once when
it is built (``Pipeline.config``): that is what a run saves.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from gvio.estimator.config import EstimatorConfig, GlobalFusionConfig
from gvio.estimator.geometry import yaw_of
from gvio.estimator.global_fusion.estimator import GlobalEstimator
from gvio.estimator.global_fusion.prepared import PreparedInputs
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
    #: later revisions of earlier fixes' decisions made in this step (``GnssDecision.revises_t_ns``)
    gnss_revisions: list[GnssDecision] = field(default_factory=list)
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
    falls back to when the difference of two is not positive definite) it makes every relative
    factor metres loose, so the graph follows the fixes, multipath included
    (docs/global-estimator.md). So with ``odom_source="vio"`` an ``auto`` setting becomes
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


def effective_config(config: EstimatorConfig, odom_source: str) -> EstimatorConfig:
    """``config`` with its global fusion set for ``odom_source`` (``fusion_config_for``); the
    same object when nothing changes. Applying it twice changes nothing more."""
    gf = fusion_config_for(config.global_fusion, odom_source)
    return config if gf is config.global_fusion else config.model_copy(update={"global_fusion": gf})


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
    """Odometry source + ``GlobalEstimator``.

    ``odom_source="log"`` fuses the ``OdometrySample`` measurements it is fed (a log's /odom, or
    cached odometry); ``"vio"`` runs the VIO on the IMU and camera frames and fuses its output.
    ``config`` is the effective config (``effective_config``) it runs with.
    """

    def __init__(
        self,
        config: EstimatorConfig,
        calibration: Calibration,
        odom_source: str = "log",
        prepared: PreparedInputs | None = None,
    ) -> None:
        if odom_source not in ODOM_SOURCES:
            raise OdometrySourceUnavailable(f"unknown odometry source {odom_source!r} (expected one of {ODOM_SOURCES})")
        self.config = effective_config(config, odom_source)
        self.odom_source = odom_source
        self.vio = _make_vio(self.config, calibration) if odom_source == "vio" else None
        self.global_estimator = GlobalEstimator(self.config.global_fusion, calibration, prepared)
        self._static_passed: Any = None  # the static initialisation whose heading was passed on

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
                self._pass_static_heading()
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
        out.gnss_revisions = ge.drain_gnss_revisions()
        t3 = clock()
        out.global_ms = (t3 - t2) * 1e3 + ((t2 - t0) * 1e3 if isinstance(m, GnssFix) else 0.0)
        return out

    def _pass_static_heading(self) -> None:
        """A static initialisation's heading (the VIO's double-vector solution, where the gyroscope
        senses the earth's rotation) to the global estimator's GNSS-only poses, once per standstill."""
        static = getattr(self.vio, "static", None)
        res = getattr(static, "last_completed", None)
        if res is None or res is self._static_passed or getattr(res, "R_enu_world", None) is None:
            return
        self._static_passed = res
        R_enu_body = res.R_enu_world @ res.R_body_world.T
        self.global_estimator.set_initial_heading(res.t_end_ns, yaw_of(R_enu_body), res.yaw_sigma_rad)

    def set_config(self, config: EstimatorConfig) -> None:
        """Live threshold change (applies from the next measurement)."""
        self.config = effective_config(config, self.odom_source)
        self.global_estimator.set_config(self.config.global_fusion)
