"""The estimator's outputs: the causal pose at odometry rate, coasting, and the smoothed trajectory.

The causal pose is the latest alignment of the odometry frame applied to the local pose (it
never waits for the solver), or in GNSS_ONLY mode a pose from the GNSS track (position from
the fixes, heading from their course; orientation flagged degraded). Every output sample is
recorded with the keyframe it hangs from, so the smoothed trajectory is the same samples
re-expressed with the optimised keyframes.
"""

from __future__ import annotations

import numpy as np

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.geometry import inv_T, level_with_yaw
from gvio.estimator.global_fusion.anchoring import EnuAnchoring
from gvio.estimator.global_fusion.odometry import OdometryTrack
from gvio.estimator.global_fusion.prediction import GnssTrack
from gvio.estimator.global_fusion.records import LastFused
from gvio.estimator.global_fusion.strategy import FusionStrategy
from gvio.estimator.global_fusion.writer import GraphWriter
from gvio.estimator.types import FusionMode, GlobalPose, OdometrySample, seconds

_MISSING = object()


class OutputTrajectory:
    """Causal poses as they are given, and the record behind the smoothed trajectory."""

    def __init__(
        self,
        config: GlobalFusionConfig,
        strategy: FusionStrategy,
        odom: OdometryTrack,
        writer: GraphWriter,
        track: GnssTrack,
        anchoring: EnuAnchoring,
    ) -> None:
        self.config = config
        self._strategy = strategy
        self._odom = odom
        self._writer = writer
        self._track = track
        self._anchoring = anchoring
        # samples for the smoothed trajectory: (t_ns, keyframe index or -1, T_odom_body or T_enu_body)
        self._out_t: list[int] = []
        self._out_kf: list[int] = []
        self._out_T: list[np.ndarray] = []
        self._last_out: GlobalPose | None = None
        self._last_odom_out_ns: int | None = None  # stamp of the last output made with an odometry sample
        self._t_first_ns: int | None = None
        self.time_to_first_pose_ns: int | None = None

    def note_first(self, t_ns: int) -> None:
        """Stamp of the first valid odometry sample (for ``time_to_first_pose_ns``)."""
        if self._t_first_ns is None:
            self._t_first_ns = t_ns

    def pose(self, o: OdometrySample, mode: FusionMode) -> GlobalPose | None:
        """The causal pose for odometry sample ``o`` in ``mode`` (None while INITIALIZING)."""
        p = self._odom.piece
        if mode == FusionMode.INITIALIZING:
            if p is not None and p.kfs:
                self._record(o.t_ns, p.kfs[-1], o.T_odom_body)
            return None
        if mode in (FusionMode.FUSED, FusionMode.VIO_ONLY) and p is not None and p.T_enu_odom is not None and p.kfs:
            T = p.T_enu_odom @ o.T_odom_body
            self._record(o.t_ns, p.kfs[-1], o.T_odom_body)
            out = GlobalPose(o.t_ns, T, mode, p.id, self._writer.last_cov, False)
            last = self._anchoring.last_fused
            if last is not None and o.t_ns > last.t_ns:
                v = (T[:3, 3] - last.T_enu_body[:3, 3]) / seconds(o.t_ns - last.t_ns)
            else:
                v = np.zeros(3)
            self._anchoring.last_fused = LastFused(o.t_ns, T, v)
        else:
            T, cov = self._gnss_only_pose(o.t_ns)
            if T is None:
                return None
            self._record(o.t_ns, -1, T)
            out = GlobalPose(o.t_ns, T, mode, p.id if p else -1, cov, True)
        self._last_out = out
        self._last_odom_out_ns = o.t_ns
        if self.time_to_first_pose_ns is None and self._t_first_ns is not None:
            self.time_to_first_pose_ns = o.t_ns - self._t_first_ns
        return out

    def coast(self, t_ns: int, mode: FusionMode) -> GlobalPose | None:
        """A GNSS-only pose at ``t_ns`` when nothing else has produced output for ``coast_after_s``."""
        if mode != FusionMode.GNSS_ONLY or not self._strategy.fuses_gnss_once_aligned:
            return None
        if self._last_odom_out_ns is not None and seconds(t_ns - self._last_odom_out_ns) < self.config.coast_after_s:
            return None
        if self._out_t and t_ns <= self._out_t[-1]:
            return None
        T, cov = self._gnss_only_pose(t_ns)
        if T is None:
            return None
        self._record(t_ns, -1, T)
        p = self._odom.piece
        out = GlobalPose(t_ns, T, FusionMode.GNSS_ONLY, p.id if p else -1, cov, True)
        self._last_out = out
        return out

    def smoothed(self, estimates: dict[int, np.ndarray]) -> list[tuple[int, np.ndarray]]:
        """``(t_ns, T_enu_body)`` at every output sample, re-expressed with ``estimates`` (keyframe -> T_enu_body)."""
        out = []
        align: dict[int, np.ndarray | None] = {}  # keyframe -> T_enu_odom implied by its estimate
        for t, k, T in zip(self._out_t, self._out_kf, self._out_T):
            if k < 0:
                out.append((t, T))
                continue
            A = align.get(k, _MISSING)
            if A is _MISSING:
                kf = self._odom.kfs[k]
                T_kf = estimates.get(k, kf.fixed_T_enu)
                A = None if T_kf is None else T_kf @ inv_T(kf.T_odom_body)
                align[k] = A
            if A is None:
                continue
            out.append((t, A @ T))
        return out

    def _record(self, t_ns: int, k: int, T: np.ndarray) -> None:
        self._out_t.append(t_ns)
        self._out_kf.append(k)
        self._out_T.append(T)

    def _gnss_only_pose(self, t_ns: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """GNSS_ONLY: position from the GNSS track, heading from its course (orientation degraded)."""
        last = self._last_out
        R = last.T_enu_body[:3, :3] if last is not None else np.eye(3)
        if not self._track or not self._strategy.fuses_gnss_once_aligned:
            if last is None:
                return None, None
            return last.T_enu_body.copy(), last.cov_tangent
        fix = self._track.last
        v = self._track.velocity()
        dt = max(seconds(t_ns - fix.t_ns), 0.0)
        p_ant = fix.p_enu_m + (v * min(dt, 2.0) if v is not None else 0.0)
        course = self._track.course()
        if course is not None:
            R = level_with_yaw(R, course)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = p_ant - R @ self._writer.lever_now()
        s = fix.sigma_rms_m + 2.0 * dt
        cov = np.diag([0.05**2, 0.05**2, 0.3**2, s * s, s * s, s * s])
        return T, cov
