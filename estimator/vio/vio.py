"""``VioEstimator``: the monocular visual-inertial odometry, fed measurement by measurement.

A short orchestrator over named parts (paper sections 3.1-3.3):

1. :class:`~estimator.vio.frontend.FeatureTracker` tracks features in every image;
2. :class:`~estimator.vio.static_init.StaticInitializer` watches for standstill (stage 1:
   gravity direction and the biases that seed stage 2);
3. :class:`~estimator.vio.dynamic_init.DynamicInitializer`: once moving, keyframes are
   collected into an initialisation window; when it is full and spans enough time,
   :func:`~estimator.vio.sfm.reconstruct` (up-to-scale SfM) and
   :func:`~estimator.vio.alignment.align_visual_inertial` (Eqs. 15-16) initialise the metric
   state (stage 2), refined by the visual-inertial BA of
   :meth:`~estimator.vio.window.SlidingWindow.initialize`;
4. :class:`~estimator.vio.window.SlidingWindow` (Eqs. 17-18) is updated on every keyframe
   (:class:`~estimator.vio.tracking.KeyframeTracker`); between keyframes the newest keyframe
   state is propagated with the IMU so that a pose comes out at camera rate;
5. failure detection (:mod:`~estimator.vio.failure`: bias norms, pose jumps vs the IMU
   prediction, speed, too few tracked landmarks, long IMU gaps or propagation, solver
   exceptions) ends the segment: the sample
   at the break has ``failed=True``, the estimator re-initialises and the next segment gets a
   new ``segment_id``.

Statuses (``VioOutput.status``): ``"waiting_for_imu"``, ``"initializing_static"``,
``"initializing_dynamic"``, ``"tracking"``, ``"failed"``. ``VioOutput.detail`` says why
(e.g. the front-end status, the reason of a failed initialisation attempt or of a failure).
"""

from __future__ import annotations

import logging
import time

import gtsam
import numpy as np

from gvio.estimator.config import VioConfig
from gvio.estimator.types import NS_PER_S, Calibration, CameraFrame, ImuSample, OdometrySample
from gvio.estimator.vio.dynamic_init import DynamicInitializer
from gvio.estimator.vio.failure import FailureChecks, ImuGapWatch
from gvio.estimator.vio.frontend import FeatureTracker, TrackedFrame
from gvio.estimator.vio.keyframes import is_keyframe, parallax_px
from gvio.estimator.vio.preintegration import ImuBuffer, gap_threshold_s, make_preintegration_params
from gvio.estimator.vio.records import (
    FAILED,
    INIT_DYNAMIC,
    INIT_STATIC,
    TRACKING,
    WAITING_FOR_IMU,
    InitReport,
    VioOutput,
)
from gvio.estimator.vio.static_init import StaticInitializer
from gvio.estimator.vio.tracking import KeyframeTracker, tangent_to_ros_covariance
from gvio.estimator.vio.window import SlidingWindow

log = logging.getLogger(__name__)

__all__ = [
    "FAILED",
    "INIT_DYNAMIC",
    "INIT_STATIC",
    "TRACKING",
    "WAITING_FOR_IMU",
    "InitReport",
    "VioEstimator",
    "VioOutput",
    "parallax_px",
    "tangent_to_ros_covariance",
]


class VioEstimator:
    """Monocular VIO over a camera and an IMU (see module docstring).

    Feed IMU samples with :meth:`feed_imu` and images with :meth:`feed_camera` in time order
    (IMU up to the image time first); each image returns a :class:`VioOutput`. Pure and
    deterministic: the same inputs give the same outputs.
    """

    def __init__(self, calibration: Calibration, config: VioConfig | None = None) -> None:
        if calibration.camera is None:
            raise ValueError("VioEstimator needs camera intrinsics in the calibration")
        self.calibration = calibration
        self.config = config or VioConfig()
        cfg = self.config
        self.tracker = FeatureTracker(calibration.camera, cfg)
        self.params = make_preintegration_params(calibration.imu_noise, calibration.gravity_mps2, cfg)
        self.imu = ImuBuffer()
        self.gap_s = gap_threshold_s(cfg, calibration.imu_rate_hz)
        self.imu_gaps = ImuGapWatch(self.gap_s)
        self.static = StaticInitializer(cfg, calibration.imu_noise, calibration.gravity_mps2, calibration.imu_rate_hz)
        self.init = DynamicInitializer(calibration, cfg, self.static, self.imu, self.params, self.gap_s)
        self.keyframes = KeyframeTracker(calibration, cfg)
        self.failures = FailureChecks(cfg)
        self.segment_id = -1  # becomes 0 at the first successful initialisation
        self.window: SlidingWindow | None = None
        self.n_solver_restarts = 0
        self.n_failures = 0
        self.failure_reasons: list[tuple[int, str]] = []
        self.init_reports: list[InitReport] = []
        self.last_output: VioOutput | None = None

    # ----------------------------------------------------------------------------------------
    def to_odometry_sample(self) -> OdometrySample | None:
        """The last output as local odometry (None before any output or while initialising)."""
        return None if self.last_output is None else self.last_output.to_odometry_sample()

    @property
    def status(self) -> str:
        """Status of the last output (``waiting_for_imu`` before any image)."""
        return WAITING_FOR_IMU if self.last_output is None else self.last_output.status

    @property
    def n_imu_gaps(self) -> int:
        """IMU gaps longer than the gap threshold so far."""
        return self.imu_gaps.n_gaps

    def feed_imu(self, sample: ImuSample) -> None:
        """Add one IMU sample (bad or out-of-order samples are counted in ``imu.rejected``)."""
        if not self.imu.add(sample):
            return
        self.imu_gaps.add(int(sample.t_ns))
        self.static.add_imu(sample)

    def feed_camera(self, frame: CameraFrame) -> VioOutput:
        """Process one image (front-end, then :meth:`feed_tracked`); returns its VIO output."""
        t_start = time.perf_counter()
        tracked = self.tracker.track(frame)
        return self.feed_tracked(tracked, frontend_ms=(time.perf_counter() - t_start) * 1e3)

    def feed_tracked(self, tracked: TrackedFrame, frontend_ms: float = 0.0) -> VioOutput:
        """Back-end entry point: one frame of tracked features (what the front-end returns)."""
        self.static.add_frame(tracked)
        if self.imu_gaps.last_t_ns is None:
            return self._output(tracked, WAITING_FOR_IMU, "no IMU sample yet", frontend_ms=frontend_ms)
        if self.window is None:
            return self._initialising(tracked, frontend_ms)
        return self._tracking(tracked, frontend_ms)

    # ----------------------------------------------------------------------------------------
    def _initialising(self, tracked: TrackedFrame, frontend_ms: float) -> VioOutput:
        t0 = time.perf_counter()
        self.imu_gaps.take_pending_s()  # a gap before the initialisation ends nothing
        step = self.init.collect(tracked, self.keyframes.last.good_bias)
        if step.seed is None:
            return self._output(
                tracked, step.status, step.detail, frontend_ms=frontend_ms, is_keyframe=step.is_keyframe
            )
        report, reason = self._try_initialize(step.seed)
        backend_ms = (time.perf_counter() - t0) * 1e3
        if report is None:
            return self._output(
                tracked,
                INIT_DYNAMIC,
                f"initialisation failed: {reason}",
                frontend_ms=frontend_ms,
                backend_ms=backend_ms,
                is_keyframe=True,
            )
        window = self.window
        assert window is not None  # a successful initialisation sets it
        st = window.latest
        self.keyframes.last.set(st, window.marginal_covariance())
        self.keyframes.last.keyframe = tracked
        return self._output(
            tracked,
            TRACKING,
            "initialised",
            T=st.T_w_body,
            v=st.v_w_mps,
            bias=st.bias,
            cov=self.keyframes.last.cov_pose,
            is_keyframe=True,
            init_report=report,
            frontend_ms=frontend_ms,
            backend_ms=backend_ms,
            n_tracked_landmarks=window.n_tracked_landmarks(tracked),
        )

    def _try_initialize(self, seed: gtsam.imuBias.ConstantBias) -> tuple[InitReport | None, str]:
        """Solve the full init window; on success the new segment starts with its window."""
        solution, reason = self.init.solve(seed, self.segment_id + 1)
        if solution is None:
            return None, reason
        self.window = solution.window
        self.segment_id += 1
        self.failures.reset()
        report = solution.report
        self.init_reports.append(report)
        log.info("VIO initialised (segment %d): scale %.4f, %.1f ms", self.segment_id, report.scale, report.total_ms)
        return report, reason

    # ----------------------------------------------------------------------------------------
    def _tracking(self, tracked: TrackedFrame, frontend_ms: float) -> VioOutput:
        cfg = self.config
        t0 = time.perf_counter()
        win = self.window
        assert win is not None
        t_ns = int(tracked.t_ns)
        latest = win.latest
        imu_failure = self.failures.check_imu(t_ns, self.imu_gaps)
        if imu_failure is not None:
            return self._fail(tracked, imu_failure, frontend_ms, 0.0)
        since_kf_s = (t_ns - latest.t_ns) / NS_PER_S
        kf = is_keyframe(cfg, tracked, self.keyframes.last.keyframe, win.keyframe_min_interval_s)
        pre = self.imu.preintegrate(latest.t_ns, t_ns, self.params, latest.bias, self.gap_s)
        if not pre.ok:
            return self._fail(tracked, f"IMU {pre.status}", frontend_ms, 0.0)
        if not kf:
            if since_kf_s > cfg.failure.max_propagation_s:
                return self._fail(tracked, f"no keyframe for {since_kf_s:.2f} s", frontend_ms, 0.0)
            T, v = self.keyframes.propagate(latest, pre)
            return self._output(
                tracked,
                TRACKING,
                "propagated",
                T=T,
                v=v,
                bias=latest.bias,
                cov=self.keyframes.last.cov_pose,
                frontend_ms=frontend_ms,
                backend_ms=(time.perf_counter() - t0) * 1e3,
                n_tracked_landmarks=win.n_tracked_landmarks(tracked),
            )
        solve = self.keyframes.solve(win, tracked, pre, stationary=self.static.is_stationary)
        if isinstance(solve, str):
            return self._fail(tracked, solve, frontend_ms, (time.perf_counter() - t0) * 1e3)
        self.window = win = solve.window
        if solve.restarted:
            self.n_solver_restarts += 1
        backend_ms = (time.perf_counter() - t0) * 1e3
        st = solve.state
        reason = self.failures.check_keyframe(st, solve.pred, solve.prev_shift_m, solve.n_tracked_landmarks)
        if reason is not None:
            return self._fail(tracked, reason, frontend_ms, backend_ms)
        self.keyframes.last.set(st, solve.cov_tangent)
        self.keyframes.last.keyframe = tracked
        self.imu.prune_before(st.t_ns)
        return self._output(
            tracked,
            TRACKING,
            "keyframe (smoother restarted)" if solve.restarted else "keyframe",
            T=st.T_w_body,
            v=st.v_w_mps,
            bias=st.bias,
            cov=self.keyframes.last.cov_pose,
            is_keyframe=True,
            frontend_ms=frontend_ms,
            backend_ms=backend_ms,
            n_tracked_landmarks=solve.n_tracked_landmarks,
            timings_ms={"smoother_ms": win.last_update_ms},
        )

    # ----------------------------------------------------------------------------------------
    def _fail(self, tracked: TrackedFrame, reason: str, frontend_ms: float, backend_ms: float) -> VioOutput:
        """End the segment at ``tracked``: a ``failed`` output with the last state, then reset."""
        if self.window is not None and not reason.startswith(("bias", "rotation", "non-finite")):
            self.init.end_of_segment(self.window.latest)
        last = self.keyframes.last
        out = self._output(
            tracked,
            FAILED,
            reason,
            frontend_ms=frontend_ms,
            backend_ms=backend_ms,
            cov=last.cov_pose,
            bias=last.good_bias,
        )
        self.n_failures += 1
        self.failure_reasons.append((int(tracked.t_ns), reason))
        log.warning("VIO failure at t=%d ns: %s; re-initialising", tracked.t_ns, reason)
        self.window = None
        last.cov_tangent = None
        self.init.clear()
        self.failures.reset()
        # Biases that diverged are not a good seed for the next segment.
        if reason.startswith("bias"):
            last.good_bias = None
        return out

    def _output(
        self,
        tracked: TrackedFrame,
        status: str,
        detail: str,
        *,
        T: np.ndarray | None = None,
        v: np.ndarray | None = None,
        bias: gtsam.imuBias.ConstantBias | None = None,
        cov: np.ndarray | None = None,
        is_keyframe: bool = False,
        init_report: InitReport | None = None,
        frontend_ms: float = 0.0,
        backend_ms: float = 0.0,
        n_tracked_landmarks: int = 0,
        timings_ms: dict[str, float] | None = None,
    ) -> VioOutput:
        """The output of one frame (pose and velocity default to the last published ones)."""
        last = self.keyframes.last
        out = VioOutput(
            t_ns=int(tracked.t_ns),
            status=status,
            segment_id=max(self.segment_id, 0),
            T_odom_body=last.T_odom_body if T is None else T,
            v_odom_mps=last.v_odom_mps if v is None else v,
            bias_gyro_radps=np.asarray(bias.gyroscope(), float) if bias is not None else np.zeros(3),
            bias_accel_mps2=np.asarray(bias.accelerometer(), float) if bias is not None else np.zeros(3),
            cov_pose=cov,
            failed=status == FAILED,
            is_keyframe=is_keyframe,
            detail=detail,
            frontend_status=tracked.status,
            track_ids=tracked.ids,
            track_uv_px=tracked.uv_px,
            track_ages=tracked.ages,
            n_tracked_landmarks=n_tracked_landmarks,
            init_report=init_report,
            frontend_ms=frontend_ms,
            backend_ms=backend_ms,
            timings_ms={} if timings_ms is None else timings_ms,
        )
        self.last_output = out
        return out
