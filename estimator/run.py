"""One run loop for every front end: ``gvio run``, the viewer's replay, re-fusion, the benchmarks.

::

    result = run(pipeline, measurements)        # RunResult: poses, decisions, modes, smoothed, ...

is the incremental form below fed to the end::

    r = Run(pipeline, recorder)                 # the viewer keeps one per replay generation
    for m in measurements:
        step = r.step(m)                        # Pipeline.feed + recorder.add(m, step)
    result = r.finish()                         # flush the global estimator, collect its results

A ``Recorder`` collects what each step produced; the viewer's recorder extends it to draw. Timing
per stage stays with the caller (``on_step``). ``refusion`` is the same loop over cached
odometry and fixes merged by stamp (no VIO re-run). ``Streams`` splits a measurement stream by
kind, the inverse of ``merge_streams``.
"""

from __future__ import annotations

import heapq
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gvio.estimator.config import EstimatorConfig, GlobalFusionConfig
from gvio.estimator.global_fusion.prepared import PreparedInputs
from gvio.estimator.pipeline import Pipeline, StepOutput, effective_config
from gvio.estimator.types import (
    Calibration,
    GlobalPose,
    GnssDecision,
    GnssFix,
    GroundTruthPose,
    ImuSample,
    Measurement,
    ModeChange,
    OdometrySample,
)


@dataclass
class RunResult:
    """Everything one run of the pipeline over a measurement stream produced."""

    poses: list[GlobalPose]  # causal global poses, as the estimator returned them
    local: list[OdometrySample]  # the odometry fed to the global estimator (the log's or the VIO's)
    ground_truth: list[tuple[int, np.ndarray]]  # (t_ns, T_enu_body) in the log's ENU frame
    smoothed: list[tuple[int, np.ndarray]]  # (t_ns, T_enu_body) after the whole input
    decisions: list[GnssDecision]  # the history: each fix's decision as returned, then each later revision
    fix_decisions: list[GnssDecision]  # one per fix fed: its latest revision, else its decision
    mode_changes: list[ModeChange]
    enu_origin_lla: tuple[float, float, float] | None  # of the estimator's ENU frame
    collapses: int
    skipped: Counter
    update_times_s: list[float]
    time_to_first_pose_ns: int | None
    solver_failures: int
    calibration: Any | None  # GnssCalibrationEstimate at the end (None: not estimated)
    calibration_history: list
    fixes_fed: int  # GNSS fixes given to the estimator
    first_t_ns: int | None  # stamps of the first and last measurement (ground truth included)
    last_t_ns: int | None
    wall_time_s: float  # from Run() to the end of finish()
    odometry_model: dict = field(default_factory=dict)  # GlobalEstimator.odometry_model at the end

    @property
    def log_duration_s(self) -> float:
        if self.first_t_ns is None or self.last_t_ns is None:
            return 0.0
        return (self.last_t_ns - self.first_t_ns) * 1e-9

    @property
    def causal(self) -> list[tuple[int, np.ndarray]]:
        """The causal poses as (t_ns, T_enu_body)."""
        return [(p.t_ns, p.T_enu_body) for p in self.poses]

    @property
    def local_poses(self) -> list[tuple[int, np.ndarray]]:
        """The local odometry as (t_ns, T_odom_body)."""
        return [(o.t_ns, o.T_odom_body) for o in self.local]


class Recorder:
    """Collects the outputs of a run, one ``add(measurement, step)`` at a time.

    ``step`` is None for a measurement that is not fed to the pipeline (ground truth). Subclass
    it to show a run while it happens (the viewer); ``result`` reads the rest from the global
    estimator at the end.
    """

    def __init__(self) -> None:
        self.poses: list[GlobalPose] = []
        self.local: list[OdometrySample] = []
        self.ground_truth: list[tuple[int, np.ndarray]] = []
        self.fixes_fed = 0
        self.first_t_ns: int | None = None
        self.last_t_ns: int | None = None

    def add(self, m: Measurement | GroundTruthPose, step: StepOutput | None) -> None:
        if self.first_t_ns is None:
            self.first_t_ns = m.t_ns
        self.last_t_ns = m.t_ns
        if step is None:
            if isinstance(m, GroundTruthPose):
                self.ground_truth.append((m.t_ns, m.T_enu_body))
            return
        if isinstance(m, GnssFix):
            self.fixes_fed += 1
        if step.odom is not None:
            self.local.append(step.odom)
        if step.global_pose is not None:
            self.poses.append(step.global_pose)

    def result(self, pipeline: Pipeline, wall_time_s: float) -> RunResult:
        """The run's result after ``pipeline.global_estimator.finish()``."""
        ge = pipeline.global_estimator
        return RunResult(
            poses=self.poses,
            local=self.local,
            ground_truth=self.ground_truth,
            smoothed=ge.smoothed_trajectory(),
            decisions=list(ge.decisions),
            fix_decisions=ge.latest_decisions(),
            mode_changes=list(ge.mode_history),
            enu_origin_lla=ge.enu_origin_lla,
            collapses=ge.collapses,
            skipped=Counter(ge.skipped),
            update_times_s=list(ge.update_times_s),
            time_to_first_pose_ns=ge.time_to_first_pose_ns,
            solver_failures=ge.solver_failures,
            calibration=ge.calibration_estimate,
            calibration_history=ge.calibration_history,
            fixes_fed=self.fixes_fed,
            first_t_ns=self.first_t_ns,
            last_t_ns=self.last_t_ns,
            wall_time_s=wall_time_s,
            odometry_model=ge.odometry_model(),
        )


class Run:
    """One run of a pipeline, fed one measurement at a time (the incremental form of ``run``)."""

    def __init__(self, pipeline: Pipeline, recorder: Recorder | None = None) -> None:
        self.pipeline = pipeline
        self.recorder = recorder if recorder is not None else Recorder()
        self._t0 = time.perf_counter()

    def step(self, m: Measurement | GroundTruthPose) -> StepOutput | None:
        """Feed one measurement (ground truth is recorded, not fed); returns what it produced."""
        step = None if isinstance(m, GroundTruthPose) else self.pipeline.feed(m)
        self.recorder.add(m, step)
        return step

    def finish(self) -> RunResult:
        """End of the input: flush the global estimator and collect the result."""
        self.pipeline.global_estimator.finish()
        return self.recorder.result(self.pipeline, time.perf_counter() - self._t0)


def run(
    pipeline: Pipeline,
    measurements: Iterable[Measurement | GroundTruthPose],
    recorder: Recorder | None = None,
    on_step: Callable[[Any, StepOutput | None], None] | None = None,
) -> RunResult:
    """Feed ``measurements`` (log-time order) through ``pipeline`` to the end.

    ``on_step(m, step)`` is called after each measurement (progress, timing per stage).
    """
    r = Run(pipeline, recorder)
    for m in measurements:
        step = r.step(m)
        if on_step is not None:
            on_step(m, step)
    return r.finish()


def _kind_order(m: Measurement) -> int:
    return 0 if isinstance(m, ImuSample) else 1 if isinstance(m, OdometrySample) else 2


def merge_streams(*streams: Iterable[Measurement]) -> Iterator[Measurement]:
    """Time-ordered streams merged by stamp: IMU, then odometry, then the rest at equal stamps."""
    return heapq.merge(*streams, key=lambda m: (m.t_ns, _kind_order(m)))


@dataclass
class Streams:
    """A measurement stream split by kind (each list in stream order)."""

    odometry: list[OdometrySample] = field(default_factory=list)
    fixes: list[GnssFix] = field(default_factory=list)
    imu: list[ImuSample] = field(default_factory=list)
    ground_truth: list[GroundTruthPose] = field(default_factory=list)
    other: list[Any] = field(default_factory=list)  # camera frames and anything else

    @classmethod
    def split(cls, measurements: Iterable[Any]) -> Streams:
        s = cls()
        for m in measurements:
            if isinstance(m, OdometrySample):
                s.odometry.append(m)
            elif isinstance(m, GnssFix):
                s.fixes.append(m)
            elif isinstance(m, ImuSample):
                s.imu.append(m)
            elif isinstance(m, GroundTruthPose):
                s.ground_truth.append(m)
            else:
                s.other.append(m)
        return s

    @property
    def ground_truth_poses(self) -> list[tuple[int, np.ndarray]]:
        """Ground truth as (t_ns, T_enu_body) in the log's ENU frame."""
        return [(g.t_ns, g.T_enu_body) for g in self.ground_truth]


def refusion(
    config: EstimatorConfig | GlobalFusionConfig,
    odometry: Iterable[OdometrySample],
    fixes: Iterable[GnssFix],
    calibration: Calibration,
    imu: Iterable[ImuSample] | None = None,
    odom_source: str = "log",
    on_step: Callable[[Any, StepOutput | None], None] | None = None,
    prepared: PreparedInputs | None = None,
) -> RunResult:
    """The global fusion again over cached odometry and fixes (deterministic; no VIO re-run).

    The streams are merged by stamp (``merge_streams``) and fed through ``run``. ``odom_source``
    says where the cached odometry came from (``log`` or ``vio``), which sets the effective
    fusion config (``effective_config``). ``prepared``: what the fusion derives from each
    measurement alone, kept across the re-fusions of one log (``global_fusion.prepared``; the
    caller keeps one per log and passes it to each): the same result, computed once.
    """
    cfg = config if isinstance(config, EstimatorConfig) else EstimatorConfig(global_fusion=config)
    pipeline = Pipeline(effective_config(cfg, odom_source), calibration, odom_source="log", prepared=prepared)
    streams: list[Iterable[Measurement]] = [odometry, fixes]
    if imu is not None:
        streams.append(imu)
    return run(pipeline, merge_streams(*streams), on_step=on_step)
