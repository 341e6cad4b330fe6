"""``VioEstimator``: the monocular visual-inertial odometry, fed measurement by measurement.

One short orchestrator over named parts (paper sections 3.1-3.3):

1. :class:`~estimator.vio.frontend.FeatureTracker` tracks features in every image;
2. :class:`~estimator.vio.static_init.StaticInitializer` watches for standstill (stage 1:
   gravity direction and the biases that seed stage 2);
3. once moving, keyframes are collected into an initialisation window; when it is full and
   spans enough time, :func:`~estimator.vio.sfm.reconstruct` (up-to-scale SfM) and
   :func:`~estimator.vio.alignment.align_visual_inertial` (Eqs. 15-16) initialise the metric
   state (stage 2), refined by the visual-inertial BA of
   :meth:`~estimator.vio.window.SlidingWindow.initialize`;
4. :class:`~estimator.vio.window.SlidingWindow` (Eqs. 17-18) is updated on every keyframe;
   between keyframes the newest keyframe state is propagated with the IMU so that a pose
   comes out at camera rate;
5. failure detection (bias norms, pose jumps vs the IMU prediction, speed, too few tracked
   landmarks, long IMU gaps or propagation, solver exceptions) ends the segment: the sample
   at the break has ``failed=True``, the estimator re-initialises and the next segment gets a
   new ``segment_id``.

Statuses (``VioOutput.status``): ``"waiting_for_imu"``, ``"initializing_static"``,
``"initializing_dynamic"``, ``"tracking"``, ``"failed"``. ``VioOutput.detail`` says why
(e.g. the front-end status, the reason of a failed initialisation attempt or of a failure).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import gtsam
import numpy as np

from gvio.estimator.config import VioConfig
from gvio.estimator.geometry import rotation_angle_deg
from gvio.estimator.types import NS_PER_S, Calibration, CameraFrame, ImuSample, OdometrySample
from gvio.estimator.vio.alignment import align_visual_inertial
from gvio.estimator.vio.frontend import FeatureTracker, TrackedFrame
from gvio.estimator.vio.preintegration import (
    ImuBuffer,
    PreintegratedImu,
    bias_random_walks,
    gap_threshold_s,
    make_bias,
    make_preintegration_params,
)
from gvio.estimator.vio.sfm import SfmFrame, reconstruct
from gvio.estimator.vio.static_init import StaticInitializer
from gvio.estimator.vio.window import KeyframeState, SlidingWindow

log = logging.getLogger(__name__)

__all__ = ["InitReport", "VioEstimator", "VioOutput"]

TRACKING = "tracking"
FAILED = "failed"
WAITING_FOR_IMU = "waiting_for_imu"
INIT_STATIC = "initializing_static"
INIT_DYNAMIC = "initializing_dynamic"


@dataclass(frozen=True)
class InitReport:
    """What the dynamic initialisation found (reported once, when it completes)."""

    t_ns: int
    segment_id: int
    scale: float  # metres per SfM unit from the linear alignment
    scale_sigma_rel: float  # its relative standard deviation (from the linear system)
    scale_correction: float  # path-length ratio after / before the visual-inertial BA
    gravity_norm_linear_mps2: float  # |g| from the unconstrained linear solve
    bias_gyro_radps: np.ndarray
    bias_accel_mps2: np.ndarray
    n_keyframes: int
    n_landmarks: int
    sfm_reprojection_rms_px: float
    sfm_ms: float
    alignment_ms: float
    window_ms: float
    total_ms: float  # wall clock
    total_cpu_ms: float  # CPU time of this process (the machine may be shared)
    attempts: int  # attempts in this segment, this one included
    static_seeded: bool  # stage-1 (static) biases were available as seeds
    gravity_prior: str | None = None  # "static" / "previous_segment" / None: source of the gravity prior


@dataclass(frozen=True)
class VioOutput:
    """The VIO's result for one camera frame.

    ``T_odom_body`` / ``v_odom_mps`` are in the segment's odometry frame {W} (z up, origin and
    yaw of the first keyframe of the segment); identity / zeros while initialising.
    ``cov_pose`` is the 6x6 pose covariance in ROS order (x, y, z, rot_x, rot_y, rot_z) in
    the odometry frame (from the newest keyframe's marginal; reused between keyframes).
    ``track_*`` are the front-end's features of this frame (for the viewer).
    """

    t_ns: int
    status: str
    segment_id: int
    T_odom_body: np.ndarray
    v_odom_mps: np.ndarray
    bias_gyro_radps: np.ndarray
    bias_accel_mps2: np.ndarray
    cov_pose: np.ndarray | None
    failed: bool
    is_keyframe: bool
    detail: str
    frontend_status: str
    track_ids: np.ndarray
    track_uv_px: np.ndarray
    track_ages: np.ndarray
    n_tracked_landmarks: int = 0
    init_report: InitReport | None = None
    frontend_ms: float = 0.0
    backend_ms: float = 0.0
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def valid(self) -> bool:
        """True when the pose is a VIO estimate (tracking, or the last pose at a failure)."""
        return self.status in (TRACKING, FAILED)

    def to_odometry_sample(self) -> OdometrySample | None:
        """The pose as local odometry for the global estimator (None while initialising)."""
        if not self.valid:
            return None
        return OdometrySample(
            t_ns=self.t_ns,
            T_odom_body=self.T_odom_body,
            segment_id=self.segment_id,
            cov_pose=self.cov_pose,
            v_odom_mps=self.v_odom_mps,
            failed=self.failed,
        )


def parallax_px(a: TrackedFrame, b: TrackedFrame, focal_px: float) -> tuple[float, int]:
    """Mean displacement (virtual-pinhole px) of the features two frames share, and how many."""
    _, ia, ib = np.intersect1d(a.ids, b.ids, assume_unique=True, return_indices=True)
    if ia.size == 0:
        return 0.0, 0
    d = np.linalg.norm(np.asarray(a.xy_norm)[ia] - np.asarray(b.xy_norm)[ib], axis=1)
    return float(np.mean(d)) * focal_px, int(ia.size)


def tangent_to_ros_covariance(cov_tangent: np.ndarray, R_odom_body: np.ndarray) -> np.ndarray:
    """gtsam Pose3 tangent covariance (rot, trans; body) -> ROS order (trans, rot; odom frame)."""
    J = np.zeros((6, 6))
    J[:3, 3:] = R_odom_body  # world translation from body translation
    J[3:, :3] = R_odom_body  # world rotation from body rotation
    cov = J @ cov_tangent @ J.T
    return 0.5 * (cov + cov.T)


class GravityPrior(NamedTuple):
    """Gravity prior of an init window (``VioEstimator._gravity_prior_c0``)."""

    g_c0_mps2: np.ndarray  # gravity in the first init camera frame c0
    sigma_mps2: float  # its sigma (for stage 1: grown with the rotation since the standstill)
    source: str  # "static" (stage 1) or "previous_segment"
    R_ref_b0: np.ndarray  # gyro rotation from the reference body to the first init keyframe's body
    ref_sigma_mps2: float  # the reference's own sigma (stage 1's noise part)


def _first_sentence(text: str, limit: int = 160) -> str:
    """The first sentence of an exception text (gtsam's go on with general advice)."""
    flat = " ".join(text.split())
    end = flat.find(". ")
    return flat[: end + 1] if 0 <= end < limit else flat[:limit]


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
        self.static = StaticInitializer(cfg, calibration.imu_noise, calibration.gravity_mps2, calibration.imu_rate_hz)
        self.segment_id = -1  # becomes 0 at the first successful initialisation
        self.window: SlidingWindow | None = None
        self._init_frames: list[TrackedFrame] = []
        self._init_preints: list[PreintegratedImu] = []
        self._init_attempts = 0
        self._last_good_bias: gtsam.imuBias.ConstantBias | None = None
        self._last_pose = np.eye(4)
        self._last_vel = np.zeros(3)
        self._last_cov: np.ndarray | None = None
        self._last_cov_tangent: np.ndarray | None = None
        self._last_kf_frame: TrackedFrame | None = None
        self._gravity_ref: tuple[int, np.ndarray, float, str] | None = None
        self._too_few = 0
        self._imu_gap_pending_s = 0.0
        self._last_imu_t_ns: int | None = None
        self.n_imu_gaps = 0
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

    def feed_imu(self, sample: ImuSample) -> None:
        """Add one IMU sample (bad or out-of-order samples are counted in ``imu.rejected``)."""
        if not self.imu.add(sample):
            return
        if self._last_imu_t_ns is not None:
            dt = (sample.t_ns - self._last_imu_t_ns) / NS_PER_S
            if dt > self.gap_s:
                self.n_imu_gaps += 1
                self._imu_gap_pending_s = max(self._imu_gap_pending_s, dt)
                log.warning("IMU gap of %.3f s before t=%d ns", dt, sample.t_ns)
        self._last_imu_t_ns = int(sample.t_ns)
        self.static.add_imu(sample)

    # ----------------------------------------------------------------------------------------
    def _seed_bias(self) -> tuple[gtsam.imuBias.ConstantBias, bool]:
        est = self.static.estimate()
        if est is not None:
            return make_bias(est.accel_bias_mps2, est.gyro_bias_radps), True
        if self._last_good_bias is not None:
            return self._last_good_bias, False
        return gtsam.imuBias.ConstantBias(), False

    def _output(self, tracked: TrackedFrame, status: str, detail: str, **kw) -> VioOutput:
        bias = kw.pop("bias", None)
        out = VioOutput(
            t_ns=int(tracked.t_ns),
            status=status,
            segment_id=max(self.segment_id, 0),
            T_odom_body=kw.pop("T", self._last_pose),
            v_odom_mps=kw.pop("v", self._last_vel),
            bias_gyro_radps=np.asarray(bias.gyroscope(), float) if bias is not None else np.zeros(3),
            bias_accel_mps2=np.asarray(bias.accelerometer(), float) if bias is not None else np.zeros(3),
            cov_pose=kw.pop("cov", None),
            failed=status == FAILED,
            is_keyframe=kw.pop("is_keyframe", False),
            detail=detail,
            frontend_status=tracked.status,
            track_ids=tracked.ids,
            track_uv_px=tracked.uv_px,
            track_ages=tracked.ages,
            **kw,
        )
        self.last_output = out
        return out

    def _is_keyframe(self, tracked: TrackedFrame, last: TrackedFrame | None, min_interval_s: float = 0.0) -> bool:
        """Back-end keyframe policy: parallax to the previous keyframe, few shared tracks, or time.

        ``min_interval_s`` spaces keyframes in time (the initialisation window must span
        ``initialisation.min_span_s`` to make the scale observable).
        """
        if last is None:
            return True
        cfg = self.config
        dt_s = (tracked.t_ns - last.t_ns) / NS_PER_S
        if dt_s < min_interval_s:
            return False
        par, n_common = parallax_px(tracked, last, cfg.frontend.virtual_focal_px)
        return (
            par >= cfg.frontend.keyframe_parallax_px
            or n_common < cfg.window.keyframe_min_common_tracks
            or dt_s >= cfg.window.max_keyframe_interval_s
        )

    def _reset(self, reason: str, t_ns: int) -> None:
        self.n_failures += 1
        self.failure_reasons.append((int(t_ns), reason))
        log.warning("VIO failure at t=%d ns: %s; re-initialising", t_ns, reason)
        self.window = None
        self._last_cov_tangent = None
        self._init_frames = []
        self._init_preints = []
        self._init_attempts = 0
        self._too_few = 0

    # ----------------------------------------------------------------------------------------
    def feed_camera(self, frame: CameraFrame) -> VioOutput:
        """Process one image (front-end, then :meth:`feed_tracked`); returns its VIO output."""
        t_start = time.perf_counter()
        tracked = self.tracker.track(frame)
        return self.feed_tracked(tracked, frontend_ms=(time.perf_counter() - t_start) * 1e3)

    def feed_tracked(self, tracked: TrackedFrame, frontend_ms: float = 0.0) -> VioOutput:
        """Back-end entry point: one frame of tracked features (what the front-end returns)."""
        self.static.add_frame(tracked)
        if self._last_imu_t_ns is None:
            return self._output(tracked, WAITING_FOR_IMU, "no IMU sample yet", frontend_ms=frontend_ms)
        if self.window is None:
            return self._initialising(tracked, frontend_ms)
        return self._tracking(tracked, frontend_ms)

    # ----------------------------------------------------------------------------------------
    def _initialising(self, tracked: TrackedFrame, frontend_ms: float) -> VioOutput:
        cfg = self.config
        t0 = time.perf_counter()
        t_ns = int(tracked.t_ns)
        self._imu_gap_pending_s = 0.0
        if not tracked.ok:
            # Unusable image / too few features: restart the collection.
            self._init_frames, self._init_preints = [], []
            return self._output(tracked, INIT_DYNAMIC, f"front-end: {tracked.status}", frontend_ms=frontend_ms)
        if self.static.is_stationary:
            # Standing still: the init window starts from the newest stationary frame.
            self._init_frames, self._init_preints = [tracked], []
            self.imu.prune_before(t_ns - NS_PER_S)
            return self._output(
                tracked, INIT_STATIC, f"stationary {self.static.stationary_duration_s:.1f} s", frontend_ms=frontend_ms
            )
        spacing_s = cfg.initialisation.min_span_s / max(cfg.initialisation.window_keyframes - 1, 1)
        if not self._is_keyframe(tracked, self._init_frames[-1] if self._init_frames else None, spacing_s):
            return self._output(tracked, INIT_DYNAMIC, "collecting keyframes", frontend_ms=frontend_ms)
        seed, _ = self._seed_bias()
        if self._init_frames:
            pre = self.imu.preintegrate(self._init_frames[-1].t_ns, t_ns, self.params, seed, self.gap_s)
            if not pre.ok or pre.max_gap_s > cfg.failure.max_imu_gap_s:
                self._init_frames, self._init_preints = [tracked], []
                return self._output(tracked, INIT_DYNAMIC, f"IMU {pre.status}", frontend_ms=frontend_ms)
            self._init_preints.append(pre)
        self._init_frames.append(tracked)
        n_max = cfg.initialisation.window_keyframes
        if len(self._init_frames) > n_max:
            self._init_frames = self._init_frames[-n_max:]
            self._init_preints = self._init_preints[-(n_max - 1) :]
        keep_from = self._init_frames[0].t_ns
        ref = self._gravity_reference()
        if ref is not None and (keep_from - ref[0]) / NS_PER_S <= cfg.initialisation.gravity_prior_max_age_s:
            keep_from = min(keep_from, ref[0])
        self.imu.prune_before(keep_from)
        span_s = (self._init_frames[-1].t_ns - self._init_frames[0].t_ns) / NS_PER_S
        if len(self._init_frames) < n_max or span_s < cfg.initialisation.min_span_s:
            return self._output(
                tracked,
                INIT_DYNAMIC,
                f"collecting keyframes ({len(self._init_frames)}/{n_max}, {span_s:.2f} s)",
                frontend_ms=frontend_ms,
                is_keyframe=True,
            )
        report, reason = self._try_initialize(seed)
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
        self._set_last(st, window.marginal_covariance())
        self._last_kf_frame = tracked
        return self._output(
            tracked,
            TRACKING,
            "initialised",
            T=st.T_w_body,
            v=st.v_w_mps,
            bias=st.bias,
            cov=self._last_cov,
            is_keyframe=True,
            init_report=report,
            frontend_ms=frontend_ms,
            backend_ms=backend_ms,
            n_tracked_landmarks=window.n_tracked_landmarks(tracked),
        )

    def _gravity_reference(self) -> tuple[int, np.ndarray, float, str] | None:
        """(t_ns, gravity in the body at t_ns, sigma m/s^2, source) from stage 1 or the last segment."""
        cfg = self.config
        G = self.calibration.gravity_mps2
        est = self.static.estimate()
        refs = [] if self._gravity_ref is None else [self._gravity_ref]
        if est is not None:
            # Noise part only: the horizontal accelerometer bias is absorbed into this gravity
            # (tilt) and the alignment keeps the seed's zero horizontal bias, so the pair stays
            # consistent until the body rotates; _gravity_prior_c0 adds that part.
            sigma = max(
                float(est.accel_bias_along_gravity_sigma_mps2), G * cfg.initialisation.gravity_prior_min_sigma_rad
            )
            refs.append((int(est.t_end_ns), -G * np.asarray(est.gravity_dir_body, float), sigma, "static"))
        # The most recent reference still covered by the IMU buffer.
        first = self.imu.first_t_ns
        refs = [r for r in refs if first is not None and r[0] >= first]
        return max(refs, key=lambda r: r[0]) if refs else None

    def _gravity_prior_c0(self, t0_ns: int, seed: gtsam.imuBias.ConstantBias) -> GravityPrior | None:
        """Gravity in the first init camera frame c0, rotated from its reference time by the gyro.

        For the stage-1 reference the sigma grows with the largest rotation of the init
        keyframes away from the standstill attitude (times the horizontal accelerometer bias
        prior): only a rotation separates that bias from the tilt it was absorbed into.
        """
        ref = self._gravity_reference()
        if ref is None:
            return None
        t_ref, g_ref, sigma, source = ref
        if abs(t0_ns - t_ref) / NS_PER_S > self.config.initialisation.gravity_prior_max_age_s:
            return None
        R_ref_b0 = np.eye(3)
        if t_ref != t0_ns:
            a, b = (t_ref, t0_ns) if t_ref < t0_ns else (t0_ns, t_ref)
            pre = self.imu.preintegrate(a, b, self.params, seed, self.gap_s)
            if not pre.ok:
                return None
            R_ab = pre.pim.deltaRij().matrix()  # R_body(a)_body(b)
            R_ref_b0 = R_ab if t_ref < t0_ns else R_ab.T
        g_b0 = R_ref_b0.T @ g_ref
        ref_sigma = sigma
        if source == "static":
            R, theta = R_ref_b0, rotation_angle_deg(R_ref_b0)
            for p in self._init_preints:
                R = R @ p.pim.deltaRij().matrix()
                theta = max(theta, rotation_angle_deg(R))
            sigma = math.hypot(sigma, self.config.initialisation.static_accel_bias_prior_mps2 * math.radians(theta))
        R_bc = np.asarray(self.calibration.T_body_camera, float)[:3, :3]
        return GravityPrior(R_bc.T @ g_b0, sigma, source, R_ref_b0, ref_sigma)

    def _stage1_priors(self, t0_ns: int, g_prior: GravityPrior | None) -> tuple[float | None, tuple | None, bool]:
        """What stage 1 gives an init window starting at ``t0_ns`` when ``g_prior`` is stage 1's
        gravity: (gyro bias sigma, the specific-force constraint for the first window
        (R_ref_b0, f_ref, sigma), whether the tight scale test applies); else (None, None, False).

        The tight test only right after the standstill: once the window has moved on by
        ``initialisation.static_gate_max_age_s`` without passing it (weak texture, little acceleration),
        the in-motion test, and the segment is treated as one initialised in motion.
        """
        if g_prior is None or g_prior.source != "static":
            return None, None, False
        force = None
        est = self.static.estimate()
        if est is not None and self.config.initialisation.stage1_force_factor:
            f_ref = float(est.accel_magnitude_mps2) * np.asarray(est.gravity_dir_body, float)
            force = (g_prior.R_ref_b0, f_ref, g_prior.ref_sigma_mps2)
        strict = self._since_standstill_s(t0_ns) <= self.config.initialisation.static_gate_max_age_s
        return self._stage1_gyro_bias_sigma(t0_ns), force, strict

    def _stage1_gyro_bias_sigma(self, t_ns: int) -> float | None:
        """Sigma of stage 1's gyroscope bias at ``t_ns``, or None without a stage-1 estimate.

        Stage 1 measures the bias directly while the vehicle stands (a few 1e-5 rad/s from a few
        seconds at 100 Hz), far better than the few seconds of visual rotations of the init
        window can; its covariance, grown by the calibration's random walk since the end of the
        stationary period, is the prior of the alignment and of the first window.
        """
        est = self.static.estimate()
        if est is None:
            return None
        _, rw = bias_random_walks(self.calibration.imu_noise, self.config)
        var = float(np.max(np.diag(est.gyro_bias_cov))) + rw * rw * self._since_standstill_s(t_ns)
        return max(math.sqrt(var), self.config.initialisation.gyro_bias_sigma_floor_radps)

    def _landmark_policy(self, strict_scale: bool) -> tuple[tuple[float, float], int]:
        """((sigma floor m, depth fraction) of the landmark priors, landmark cap) of a new segment.

        A segment whose scale passed the tight test after a standstill
        (``initialisation.max_scale_sigma_rel_static``) gets ``window.landmark_prior_*`` and
        ``window.max_keyframe_landmarks``; any other (re-initialisation in motion, or long after the
        standstill: scale known to ``initialisation.max_scale_sigma_rel``) gets
        ``window.reinit_landmark_prior_*`` and ``window.reinit_max_keyframe_landmarks``: weak priors and many
        landmarks there hold a wrong initial scale in place instead of letting the IMU fix it.
        """
        cfg = self.config
        if strict_scale:
            return (
                cfg.window.landmark_prior_sigma_m,
                cfg.window.landmark_prior_depth_fraction,
            ), cfg.window.max_keyframe_landmarks
        return (
            (cfg.window.reinit_landmark_prior_sigma_m, cfg.window.reinit_landmark_prior_depth_fraction),
            cfg.window.reinit_max_keyframe_landmarks,
        )

    def _since_standstill_s(self, t_ns: int) -> float:
        """Seconds from the end of stage 1's stationary period to ``t_ns`` (0 while standing)."""
        est = self.static.estimate()
        return float("inf") if est is None else max(t_ns - int(est.t_end_ns), 0) / NS_PER_S

    def _try_initialize(self, seed: gtsam.imuBias.ConstantBias) -> tuple[InitReport | None, str]:
        cfg = self.config
        self._init_attempts += 1
        t0 = time.perf_counter()
        c0 = time.process_time()
        frames = list(self._init_frames)
        preints = list(self._init_preints)
        R_bc = np.asarray(self.calibration.T_body_camera, float)[:3, :3]
        rel = [R_bc.T @ p.pim.deltaRij().matrix() @ R_bc for p in preints]
        sfm = reconstruct(
            [SfmFrame(f.ids, f.xy_norm) for f in frames],
            focal_px=cfg.frontend.virtual_focal_px,
            min_parallax_px=cfg.initialisation.parallax_px,
            min_correspondences=cfg.initialisation.min_correspondences,
            ransac_threshold_px=cfg.frontend.ransac_threshold_px,
            ba_iterations=cfg.initialisation.sfm_ba_iterations,
            relative_rotations=rel,
            rotation_sigma_rad=cfg.initialisation.gyro_rotation_sigma_rad,
        )
        t1 = time.perf_counter()
        if not sfm.success:
            return None, f"sfm: {sfm.reason}"
        g_prior = self._gravity_prior_c0(int(frames[0].t_ns), seed)
        bg_sigma, stage1_force, strict = self._stage1_priors(int(frames[0].t_ns), g_prior)
        al = align_visual_inertial(
            sfm.R_c0_cam,
            sfm.p_c0_cam,
            preints,
            self.calibration.T_body_camera,
            self.calibration.gravity_mps2,
            bias_gyro0_radps=np.asarray(seed.gyroscope(), float),
            bias_accel0_mps2=np.asarray(seed.accelerometer(), float),
            estimate_accel_bias=cfg.initialisation.estimate_accel_bias,
            gyro_bias_prior_sigma_radps=cfg.initialisation.align_gyro_bias_prior_sigma_radps
            if bg_sigma is None
            else bg_sigma,
            accel_bias_prior_weight=cfg.initialisation.accel_bias_prior_weight,
            gravity_prior_c0_mps2=None if g_prior is None else g_prior.g_c0_mps2,
            gravity_prior_sigma_mps2=1.0 if g_prior is None else g_prior.sigma_mps2,
            position_sigma_m=cfg.initialisation.position_sigma_m,
            velocity_sigma_mps=cfg.initialisation.velocity_sigma_mps,
            max_scale_sigma_rel=cfg.initialisation.max_scale_sigma_rel_static
            if strict
            else cfg.initialisation.max_scale_sigma_rel,
        )
        t2 = time.perf_counter()
        if not al.success:
            return None, f"alignment: {al.reason}"
        landmarks = {i: al.R_w_c0 @ (al.scale * X) + al.p_w_c0_m for i, X in sfm.points_c0.items()}
        bias = make_bias(al.bias_accel_mps2, al.bias_gyro_radps)
        window = SlidingWindow(self.calibration, cfg, *self._landmark_policy(strict))
        try:
            # Seeded by stage 1 without its specific-force factor (initialisation.stage1_force_factor off),
            # the accelerometer bias relative to the seed is known as well as the gravity its
            # horizontal part was absorbed into (the prior's sigma); with the factor, the window
            # leaves the bias to initialisation.static_accel_bias_prior_mps2 and ignores this.
            ba_sigma = g_prior.sigma_mps2 if g_prior is not None and g_prior.source == "static" else None
            info = window.initialize(
                frames,
                al.R_w_body,
                al.p_w_body_m,
                al.v_w_mps,
                bias,
                al.preintegrations,
                landmarks,
                accel_bias_prior_sigma_mps2=ba_sigma,
                gyro_bias_prior_sigma_radps=bg_sigma,
                stage1_force=stage1_force,
            )
        except RuntimeError as exc:
            return None, f"window: {type(exc).__name__}: {exc}"
        t3 = time.perf_counter()
        st = window.latest
        if (
            np.linalg.norm(st.bias_accel_mps2) > cfg.failure.max_accel_bias_mps2
            or np.linalg.norm(st.bias_gyro_radps) > cfg.failure.max_gyro_bias_radps
        ):
            return None, "window: bias out of range after the initial BA"
        self.window = window
        self.segment_id += 1
        self._too_few = 0
        report = InitReport(
            t_ns=int(frames[-1].t_ns),
            segment_id=self.segment_id,
            scale=al.scale,
            scale_sigma_rel=al.scale_sigma_rel,
            scale_correction=info["scale_correction"],
            gravity_norm_linear_mps2=al.g_norm_linear_mps2,
            bias_gyro_radps=st.bias_gyro_radps,
            bias_accel_mps2=st.bias_accel_mps2,
            n_keyframes=len(frames),
            n_landmarks=int(info["n_landmarks"]),
            sfm_reprojection_rms_px=sfm.reprojection_rms_px,
            sfm_ms=(t1 - t0) * 1e3,
            alignment_ms=(t2 - t1) * 1e3,
            window_ms=(t3 - t2) * 1e3,
            total_ms=(t3 - t0) * 1e3,
            total_cpu_ms=(time.process_time() - c0) * 1e3,
            attempts=self._init_attempts,
            static_seeded=self.static.estimate() is not None,
            gravity_prior=None if g_prior is None else g_prior.source,
        )
        self.init_reports.append(report)
        log.info("VIO initialised (segment %d): scale %.4f, %.1f ms", self.segment_id, al.scale, report.total_ms)
        return report, "ok"

    # ----------------------------------------------------------------------------------------
    def _set_last(self, st: KeyframeState, cov_tangent: np.ndarray | None) -> None:
        self._last_pose = st.T_w_body
        self._last_vel = st.v_w_mps
        if cov_tangent is not None:
            self._last_cov_tangent = cov_tangent
        if self._last_cov_tangent is not None:
            # Body-frame marginal of the last refresh, expressed at the current attitude.
            self._last_cov = tangent_to_ros_covariance(self._last_cov_tangent, st.T_w_body[:3, :3])
        self._last_good_bias = st.bias

    def _restart_window(
        self, tracked: TrackedFrame, latest: KeyframeState, pred: gtsam.NavState, old: SlidingWindow
    ) -> SlidingWindow:
        state = KeyframeState(
            index=0,
            t_ns=int(tracked.t_ns),
            T_w_body=np.asarray(pred.pose().matrix(), float),
            v_w_mps=np.asarray(pred.velocity(), float),
            bias_accel_mps2=latest.bias_accel_mps2,
            bias_gyro_radps=latest.bias_gyro_radps,
        )
        win = SlidingWindow(self.calibration, self.config, old.landmark_prior, old.max_keyframe_landmarks)
        win.restart(tracked, state, dict(old.landmark_points), self._last_cov_tangent, old.last_bias_marginal)
        self.window = win
        return win

    def _fail(self, tracked: TrackedFrame, reason: str, frontend_ms: float, backend_ms: float) -> VioOutput:
        if self.window is not None and not reason.startswith(("bias", "rotation", "non-finite")):
            st = self.window.latest
            G = self.calibration.gravity_mps2
            self._gravity_ref = (
                int(st.t_ns),
                st.T_w_body[:3, :3].T @ np.array([0.0, 0.0, -G]),
                G * self.config.initialisation.gravity_prior_vio_sigma_rad,
                "previous_segment",
            )
        out = self._output(
            tracked,
            FAILED,
            reason,
            frontend_ms=frontend_ms,
            backend_ms=backend_ms,
            cov=self._last_cov,
            bias=self._last_good_bias,
        )
        self._reset(reason, tracked.t_ns)
        # Biases that diverged are not a good seed for the next segment.
        if reason.startswith("bias"):
            self._last_good_bias = None
        return out

    def _tracking(self, tracked: TrackedFrame, frontend_ms: float) -> VioOutput:
        cfg = self.config
        t0 = time.perf_counter()
        win = self.window
        assert win is not None
        t_ns = int(tracked.t_ns)
        latest = win.latest
        if self._imu_gap_pending_s > cfg.failure.max_imu_gap_s:
            gap = self._imu_gap_pending_s
            self._imu_gap_pending_s = 0.0
            return self._fail(tracked, f"IMU gap of {gap:.2f} s", frontend_ms, 0.0)
        self._imu_gap_pending_s = 0.0
        if self._last_imu_t_ns is None or self._last_imu_t_ns < t_ns - int(cfg.failure.max_imu_gap_s * NS_PER_S):
            return self._fail(tracked, "no IMU up to the image time", frontend_ms, 0.0)
        since_kf_s = (t_ns - latest.t_ns) / NS_PER_S
        is_kf = self._is_keyframe(tracked, self._last_kf_frame, cfg.window.keyframe_min_interval_s)
        pre = self.imu.preintegrate(latest.t_ns, t_ns, self.params, latest.bias, self.gap_s)
        if not pre.ok:
            return self._fail(tracked, f"IMU {pre.status}", frontend_ms, 0.0)
        if not is_kf:
            if since_kf_s > cfg.failure.max_propagation_s:
                return self._fail(tracked, f"no keyframe for {since_kf_s:.2f} s", frontend_ms, 0.0)
            nav = pre.predict(latest.nav_state, latest.bias)
            T = np.asarray(nav.pose().matrix(), float)
            backend_ms = (time.perf_counter() - t0) * 1e3
            self._last_pose, self._last_vel = T, np.asarray(nav.velocity(), float)
            return self._output(
                tracked,
                TRACKING,
                "propagated",
                T=T,
                v=self._last_vel,
                bias=latest.bias,
                cov=self._last_cov,
                frontend_ms=frontend_ms,
                backend_ms=backend_ms,
                n_tracked_landmarks=win.n_tracked_landmarks(tracked),
            )
        # Keyframe: solve the window.
        pred = pre.predict(latest.nav_state, latest.bias)
        prev_pos_before = latest.T_w_body[:3, 3].copy()
        prev_index = latest.index
        restarted = False
        try:
            st = win.add_keyframe(tracked, pre, stationary=self.static.is_stationary)
        except RuntimeError as exc:
            # The smoother is inconsistent after an exception: rebuild it, warm, from the
            # prediction and the landmarks it had (same segment); if that fails too, reset.
            msg = f"solver error: {type(exc).__name__}: {_first_sentence(str(exc))}"
            log.warning("%s; restarting the smoother", msg)
            try:
                win = self._restart_window(tracked, latest, pred, win)
            except RuntimeError:
                return self._fail(tracked, msg, frontend_ms, (time.perf_counter() - t0) * 1e3)
            self.n_solver_restarts += 1
            st = win.latest
            restarted = True
        n_lm = win.n_tracked_landmarks(tracked)
        cov = win.marginal_covariance() if st.index % cfg.window.covariance_every_n_keyframes == 0 else None
        backend_ms = (time.perf_counter() - t0) * 1e3
        # Failure detection.
        reason = None
        dp = st.T_w_body[:3, 3] - np.asarray(pred.pose().translation(), float)
        dR = np.asarray(pred.pose().rotation().matrix(), float).T @ st.T_w_body[:3, :3]
        prev_shift = (
            np.linalg.norm(win.states[prev_index].T_w_body[:3, 3] - prev_pos_before)
            if prev_index in win.states and not restarted
            else 0.0
        )
        if np.linalg.norm(st.bias_accel_mps2) > cfg.failure.max_accel_bias_mps2:
            reason = f"bias: accel bias norm {np.linalg.norm(st.bias_accel_mps2):.2f} m/s^2"
        elif np.linalg.norm(st.bias_gyro_radps) > cfg.failure.max_gyro_bias_radps:
            reason = f"bias: gyro bias norm {np.linalg.norm(st.bias_gyro_radps):.2f} rad/s"
        elif np.linalg.norm(dp) > cfg.failure.translation_jump_m or prev_shift > cfg.failure.translation_jump_m:
            reason = f"pose jump {max(np.linalg.norm(dp), prev_shift):.2f} m"
        elif abs(dp[2]) > cfg.failure.vertical_jump_m:
            reason = f"vertical jump {dp[2]:.2f} m"
        elif rotation_angle_deg(dR) > cfg.failure.rotation_jump_deg:
            reason = f"rotation jump {rotation_angle_deg(dR):.1f} deg"
        elif np.linalg.norm(st.v_w_mps) > cfg.failure.max_speed_mps:
            reason = f"speed {np.linalg.norm(st.v_w_mps):.1f} m/s"
        elif not np.all(np.isfinite(st.T_w_body)):
            reason = "non-finite state"
        if n_lm < cfg.failure.min_tracked_landmarks:
            self._too_few += 1
            if reason is None and self._too_few >= cfg.failure.too_few_keyframes:
                reason = f"too few tracked landmarks ({n_lm}) for {self._too_few} keyframes"
        else:
            self._too_few = 0
        if reason is not None:
            return self._fail(tracked, reason, frontend_ms, backend_ms)
        self._set_last(st, cov)
        self._last_kf_frame = tracked
        self.imu.prune_before(st.t_ns)
        return self._output(
            tracked,
            TRACKING,
            "keyframe (smoother restarted)" if restarted else "keyframe",
            T=st.T_w_body,
            v=st.v_w_mps,
            bias=st.bias,
            cov=self._last_cov,
            is_keyframe=True,
            frontend_ms=frontend_ms,
            backend_ms=backend_ms,
            n_tracked_landmarks=n_lm,
            timings_ms={"smoother_ms": win.last_update_ms},
        )
