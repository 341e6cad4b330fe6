"""Stage 2 of the initialisation: the init window, its gravity and bias priors, and the solve.

Once the vehicle moves, keyframes are collected into an initialisation window (spaced so that
it spans ``initialisation.min_span_s``); when it is full, :func:`~estimator.vio.sfm.reconstruct`
(up-to-scale SfM) and :func:`~estimator.vio.alignment.align_visual_inertial` (Eqs. 15-16)
give the metric state, refined by the visual-inertial BA of
:meth:`~estimator.vio.window.SlidingWindow.initialize`. Priors come from stage 1
(:class:`~estimator.vio.static_init.StaticInitializer`: gravity, gyro bias, specific force) or
from the end of the previous segment (gravity).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import gtsam
import numpy as np

from gvio.estimator.config import VioConfig
from gvio.estimator.geometry import rotation_angle_deg
from gvio.estimator.types import NS_PER_S, Calibration
from gvio.estimator.vio.alignment import align_visual_inertial
from gvio.estimator.vio.frontend import TrackedFrame
from gvio.estimator.vio.keyframes import is_keyframe
from gvio.estimator.vio.preintegration import ImuBuffer, PreintegratedImu, bias_random_walks, make_bias
from gvio.estimator.vio.records import INIT_DYNAMIC, INIT_STATIC, InitReport
from gvio.estimator.vio.sfm import SfmFrame, reconstruct
from gvio.estimator.vio.static_init import StaticInitializer
from gvio.estimator.vio.window import KeyframeState, LandmarkPrior, SlidingWindow, Stage1Force

__all__ = ["DynamicInitializer", "GravityPrior", "GravityRef", "InitSolution", "InitStep", "Stage1Priors"]


@dataclass(frozen=True)
class GravityRef:
    """Gravity in the body at one time, from stage 1 or from the end of the previous segment."""

    t_ns: int
    g_body_mps2: np.ndarray
    sigma_mps2: float
    source: str  # "static" (stage 1) or "previous_segment"


@dataclass(frozen=True)
class GravityPrior:
    """Gravity prior of an init window (:meth:`DynamicInitializer.gravity_prior_c0`)."""

    g_c0_mps2: np.ndarray  # gravity in the first init camera frame c0
    sigma_mps2: float  # its sigma (for stage 1: grown with the rotation since the standstill)
    source: str  # "static" (stage 1) or "previous_segment"
    R_ref_b0: np.ndarray  # gyro rotation from the reference body to the first init keyframe's body
    ref_sigma_mps2: float  # the reference's own sigma (stage 1's noise part)


@dataclass(frozen=True)
class Stage1Priors:
    """What stage 1 gives an init window (all None / False without a stage-1 gravity prior)."""

    gyro_bias_sigma_radps: float | None
    force: Stage1Force | None  # the specific-force constraint for the first window
    strict_scale: bool  # the tight scale test applies (right after the standstill)


@dataclass(frozen=True)
class InitStep:
    """One frame's step of the window collection; ``seed`` is set when the window is full."""

    status: str
    detail: str
    is_keyframe: bool = False
    seed: gtsam.imuBias.ConstantBias | None = None


@dataclass(frozen=True)
class InitSolution:
    """A successful initialisation: the first window of the new segment and its report."""

    window: SlidingWindow
    report: InitReport


class DynamicInitializer:
    """The init window (keyframes and their preintegrations) and its solve (module docstring)."""

    def __init__(
        self,
        calibration: Calibration,
        config: VioConfig,
        static: StaticInitializer,
        imu: ImuBuffer,
        params: gtsam.PreintegrationCombinedParams,
        gap_s: float,
    ) -> None:
        self.calibration = calibration
        self.config = config
        self.static = static
        self.imu = imu
        self.params = params
        self.gap_s = gap_s
        self.frames: list[TrackedFrame] = []
        self.preints: list[PreintegratedImu] = []
        self.attempts = 0  # solve attempts in this segment
        self.gravity_ref: GravityRef | None = None  # from the end of the previous segment

    def clear(self) -> None:
        """Start over (a failure): empty window, no attempts."""
        self.frames = []
        self.preints = []
        self.attempts = 0

    def end_of_segment(self, st: KeyframeState) -> None:
        """The segment ends at ``st``: its attitude is the next window's gravity reference."""
        G = self.calibration.gravity_mps2
        self.gravity_ref = GravityRef(
            int(st.t_ns),
            st.T_w_body[:3, :3].T @ np.array([0.0, 0.0, -G]),
            G * self.config.initialisation.gravity_prior_vio_sigma_rad,
            "previous_segment",
        )

    def seed_bias(self, last_good_bias: gtsam.imuBias.ConstantBias | None) -> tuple[gtsam.imuBias.ConstantBias, bool]:
        """Bias seed: stage 1's estimate, else the last good one, else zero; and whether stage 1's."""
        est = self.static.estimate()
        if est is not None:
            return make_bias(est.accel_bias_mps2, est.gyro_bias_radps), True
        if last_good_bias is not None:
            return last_good_bias, False
        return gtsam.imuBias.ConstantBias(), False

    # ----------------------------------------------------------------------------------------
    def collect(self, tracked: TrackedFrame, last_good_bias: gtsam.imuBias.ConstantBias | None) -> InitStep:
        """Add a frame to the init window; the step says what happened and, when the window is
        full and spans enough time, carries the bias seed of the solve."""
        cfg = self.config
        t_ns = int(tracked.t_ns)
        if not tracked.ok:
            # Unusable image / too few features: restart the collection.
            self.frames, self.preints = [], []
            return InitStep(INIT_DYNAMIC, f"front-end: {tracked.status}")
        if self.static.is_stationary:
            # Standing still: the init window starts from the newest stationary frame.
            self.frames, self.preints = [tracked], []
            self.imu.prune_before(t_ns - NS_PER_S)
            return InitStep(INIT_STATIC, f"stationary {self.static.stationary_duration_s:.1f} s")
        spacing_s = cfg.initialisation.min_span_s / max(cfg.initialisation.window_keyframes - 1, 1)
        if not is_keyframe(cfg, tracked, self.frames[-1] if self.frames else None, spacing_s):
            return InitStep(INIT_DYNAMIC, "collecting keyframes")
        seed, _ = self.seed_bias(last_good_bias)
        if self.frames:
            pre = self.imu.preintegrate(self.frames[-1].t_ns, t_ns, self.params, seed, self.gap_s)
            if not pre.ok or pre.max_gap_s > cfg.failure.max_imu_gap_s:
                self.frames, self.preints = [tracked], []
                return InitStep(INIT_DYNAMIC, f"IMU {pre.status}")
            self.preints.append(pre)
        self.frames.append(tracked)
        n_max = cfg.initialisation.window_keyframes
        if len(self.frames) > n_max:
            self.frames = self.frames[-n_max:]
            self.preints = self.preints[-(n_max - 1) :]
        keep_from = self.frames[0].t_ns
        ref = self.gravity_reference()
        if ref is not None and (keep_from - ref.t_ns) / NS_PER_S <= cfg.initialisation.gravity_prior_max_age_s:
            keep_from = min(keep_from, ref.t_ns)
        self.imu.prune_before(keep_from)
        span_s = (self.frames[-1].t_ns - self.frames[0].t_ns) / NS_PER_S
        if len(self.frames) < n_max or span_s < cfg.initialisation.min_span_s:
            return InitStep(
                INIT_DYNAMIC, f"collecting keyframes ({len(self.frames)}/{n_max}, {span_s:.2f} s)", is_keyframe=True
            )
        return InitStep(INIT_DYNAMIC, "", is_keyframe=True, seed=seed)

    # ----------------------------------------------------------------------------------------
    def gravity_reference(self) -> GravityRef | None:
        """Gravity in the body at a reference time, from stage 1 or the last segment."""
        cfg = self.config
        G = self.calibration.gravity_mps2
        est = self.static.estimate()
        refs = [] if self.gravity_ref is None else [self.gravity_ref]
        if est is not None:
            # Noise part only: the horizontal accelerometer bias is absorbed into this gravity
            # (tilt) and the alignment keeps the seed's zero horizontal bias, so the pair stays
            # consistent until the body rotates; gravity_prior_c0 adds that part.
            sigma = max(
                float(est.accel_bias_along_gravity_sigma_mps2), G * cfg.initialisation.gravity_prior_min_sigma_rad
            )
            refs.append(GravityRef(int(est.t_end_ns), -G * np.asarray(est.gravity_dir_body, float), sigma, "static"))
        # The most recent reference still covered by the IMU buffer.
        first = self.imu.first_t_ns
        refs = [r for r in refs if first is not None and r.t_ns >= first]
        return max(refs, key=lambda r: r.t_ns) if refs else None

    def gravity_prior_c0(self, t0_ns: int, seed: gtsam.imuBias.ConstantBias) -> GravityPrior | None:
        """Gravity in the first init camera frame c0, rotated from its reference time by the gyro.

        For the stage-1 reference the sigma grows with the largest rotation of the init
        keyframes away from the standstill attitude (times the horizontal accelerometer bias
        prior): only a rotation separates that bias from the tilt it was absorbed into.
        """
        ref = self.gravity_reference()
        if ref is None:
            return None
        t_ref, g_ref, sigma, source = ref.t_ns, ref.g_body_mps2, ref.sigma_mps2, ref.source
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
            for p in self.preints:
                R = R @ p.pim.deltaRij().matrix()
                theta = max(theta, rotation_angle_deg(R))
            sigma = math.hypot(sigma, self.config.initialisation.static_accel_bias_prior_mps2 * math.radians(theta))
        R_bc = np.asarray(self.calibration.T_body_camera, float)[:3, :3]
        return GravityPrior(R_bc.T @ g_b0, sigma, source, R_ref_b0, ref_sigma)

    def stage1_priors(self, t0_ns: int, g_prior: GravityPrior | None) -> Stage1Priors:
        """What stage 1 gives an init window starting at ``t0_ns`` when ``g_prior`` is stage 1's
        gravity: the gyro bias sigma, the specific-force constraint for the first window,
        whether the tight scale test applies.

        The tight test only right after the standstill: once the window has moved on by
        ``initialisation.static_gate_max_age_s`` without passing it (weak texture, little acceleration),
        the in-motion test, and the segment is treated as one initialised in motion.
        """
        if g_prior is None or g_prior.source != "static":
            return Stage1Priors(None, None, False)
        force = None
        est = self.static.estimate()
        if est is not None and self.config.initialisation.stage1_force_factor:
            f_ref = float(est.accel_magnitude_mps2) * np.asarray(est.gravity_dir_body, float)
            force = Stage1Force(g_prior.R_ref_b0, f_ref, g_prior.ref_sigma_mps2)
        strict = self.since_standstill_s(t0_ns) <= self.config.initialisation.static_gate_max_age_s
        return Stage1Priors(self.stage1_gyro_bias_sigma(t0_ns), force, strict)

    def stage1_gyro_bias_sigma(self, t_ns: int) -> float | None:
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
        var = float(np.max(np.diag(est.gyro_bias_cov))) + rw * rw * self.since_standstill_s(t_ns)
        return max(math.sqrt(var), self.config.initialisation.gyro_bias_sigma_floor_radps)

    def landmark_policy(self, strict_scale: bool) -> tuple[LandmarkPrior, int, int, float]:
        """(landmark prior, landmark cap, extra smoother iterations per keyframe, least keyframe
        interval s) of a new segment.

        A segment whose scale passed the tight test after a standstill
        (``initialisation.max_scale_sigma_rel_static``) gets ``window.landmark_prior_*`` and
        ``window.max_keyframe_landmarks``, ``window.smoother_extra_iterations``,
        ``window.keyframe_min_interval_s``; any other (re-initialisation in motion, or long after the
        standstill: scale known to ``initialisation.max_scale_sigma_rel``) gets the ``window.reinit_*``
        ones: weak priors and many landmarks there hold a wrong initial scale in place instead of
        letting the IMU fix it, and sparser keyframes let it drift further before the IMU does.
        """
        cfg = self.config
        if strict_scale:
            return (
                LandmarkPrior(
                    cfg.window.landmark_prior_sigma_m,
                    cfg.window.landmark_prior_depth_fraction,
                ),
                cfg.window.max_keyframe_landmarks,
                cfg.window.smoother_extra_iterations,
                cfg.window.keyframe_min_interval_s,
            )
        return (
            LandmarkPrior(cfg.window.reinit_landmark_prior_sigma_m, cfg.window.reinit_landmark_prior_depth_fraction),
            cfg.window.reinit_max_keyframe_landmarks,
            cfg.window.reinit_smoother_extra_iterations,
            cfg.window.reinit_keyframe_min_interval_s,
        )

    def since_standstill_s(self, t_ns: int) -> float:
        """Seconds from the end of stage 1's stationary period to ``t_ns`` (0 while standing)."""
        est = self.static.estimate()
        return float("inf") if est is None else max(t_ns - int(est.t_end_ns), 0) / NS_PER_S

    # ----------------------------------------------------------------------------------------
    def solve(self, seed: gtsam.imuBias.ConstantBias, segment_id: int) -> tuple[InitSolution | None, str]:
        """SfM, alignment and the initial BA over the full window: the first window of segment
        ``segment_id`` and its report, or None and why not."""
        cfg = self.config
        self.attempts += 1
        t0 = time.perf_counter()
        c0 = time.process_time()
        frames = list(self.frames)
        preints = list(self.preints)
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
        g_prior = self.gravity_prior_c0(int(frames[0].t_ns), seed)
        stage1 = self.stage1_priors(int(frames[0].t_ns), g_prior)
        bg_sigma = stage1.gyro_bias_sigma_radps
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
            if stage1.strict_scale
            else cfg.initialisation.max_scale_sigma_rel,
        )
        t2 = time.perf_counter()
        if not al.success:
            return None, f"alignment: {al.reason}"
        landmarks = {i: al.R_w_c0 @ (al.scale * X) + al.p_w_c0_m for i, X in sfm.points_c0.items()}
        bias = make_bias(al.bias_accel_mps2, al.bias_gyro_radps)
        window = SlidingWindow(self.calibration, cfg, *self.landmark_policy(stage1.strict_scale))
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
                stage1_force=stage1.force,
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
        report = InitReport(
            t_ns=int(frames[-1].t_ns),
            segment_id=segment_id,
            scale=al.scale,
            scale_sigma_rel=al.scale_sigma_rel,
            scale_correction=info.scale_correction,
            gravity_norm_linear_mps2=al.g_norm_linear_mps2,
            bias_gyro_radps=st.bias_gyro_radps,
            bias_accel_mps2=st.bias_accel_mps2,
            n_keyframes=len(frames),
            n_landmarks=info.n_landmarks,
            sfm_reprojection_rms_px=sfm.reprojection_rms_px,
            sfm_ms=(t1 - t0) * 1e3,
            alignment_ms=(t2 - t1) * 1e3,
            window_ms=(t3 - t2) * 1e3,
            total_ms=(t3 - t0) * 1e3,
            total_cpu_ms=(time.process_time() - c0) * 1e3,
            attempts=self.attempts,
            static_seeded=self.static.estimate() is not None,
            gravity_prior=None if g_prior is None else g_prior.source,
        )
        return InitSolution(window, report), "ok"
