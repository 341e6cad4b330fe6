"""Local-odometry failure detection (paper section 3.4.2).

A sample is judged against the previous one of the source: the source's own failure flag, a
reset (new ``segment_id``), or a jump between consecutive poses above the configured
thresholds (translation, vertical, rotation, implied speed; VINS-Mono's live values are the
defaults). A jump or reset starts a new *piece*: no relative factor may span it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from gvio.estimator.config import FailureDetectionConfig
from gvio.estimator.geometry import rotation_angle_between_rad
from gvio.estimator.global_fusion.prepared import PreparedInputs
from gvio.estimator.types import OdometrySample, seconds


class OdomEvent(str, Enum):
    FIRST = "first"  # first usable sample ever (or after a failure flag): starts a piece
    HEALTHY = "healthy"  # continues the current piece
    BREAK = "break"  # usable, but starts a new piece (reset or jump)
    FAILED = "failed"  # unusable (source failure flag)


@dataclass(frozen=True, slots=True)
class OdomCheck:
    event: OdomEvent
    reason: str


def step_between(last: OdometrySample, o: OdometrySample) -> tuple[float, float, float, float]:
    """The step from ``last`` to ``o`` the jump tests look at: (distance m, |vertical| m, rotation
    deg, time s, at least 1 ns)."""
    dp = o.T_odom_body[:3, 3] - last.T_odom_body[:3, 3]
    dist = math.sqrt(float(dp @ dp))
    ang = math.degrees(rotation_angle_between_rad(last.T_odom_body[:3, :3], o.T_odom_body[:3, :3]))
    return dist, abs(float(dp[2])), ang, max(seconds(o.t_ns - last.t_ns), 1e-9)


class FailureDetector:
    """Classifies each odometry sample; counts collapses (healthy -> failed/break transitions)."""

    def __init__(self, config: FailureDetectionConfig) -> None:
        self.config = config
        self.prepared: PreparedInputs | None = None  # steps kept across re-fusions (``prepared``)
        self._last: OdometrySample | None = None
        self._in_failure = False
        self.collapses = 0

    def check(self, o: OdometrySample) -> OdomCheck:
        """Classify ``o`` (stamps must already be strictly increasing)."""
        c = self.config
        last = self._last
        if o.failed:
            if not self._in_failure and last is not None:
                self.collapses += 1
            self._in_failure = True
            self._last = None
            return OdomCheck(OdomEvent.FAILED, "odometry source reports failure")
        self._last = o
        if last is None:
            was = self._in_failure
            self._in_failure = False
            return OdomCheck(OdomEvent.FIRST, "odometry recovered from failure flag" if was else "first odometry")
        if o.segment_id != last.segment_id:
            self.collapses += 1
            return OdomCheck(OdomEvent.BREAK, f"odometry reset (segment {last.segment_id} -> {o.segment_id})")
        pp = self.prepared
        dist, dz, ang, dt = step_between(last, o) if pp is None else pp.step(last, o, step_between)
        reason = None
        if dist > c.max_translation_jump_m:
            reason = f"translation jump {dist:.2f} m > {c.max_translation_jump_m:.2f} m"
        elif dz > c.max_vertical_jump_m:
            reason = f"vertical jump {dz:.2f} m > {c.max_vertical_jump_m:.2f} m"
        elif ang > c.max_rotation_jump_deg:
            reason = f"rotation jump {ang:.1f} deg > {c.max_rotation_jump_deg:.1f} deg"
        elif dist / dt > c.max_speed_mps and dist > 0.5:
            reason = f"implied speed {dist / dt:.1f} m/s > {c.max_speed_mps:.1f} m/s"
        if reason is not None:
            self.collapses += 1
            return OdomCheck(OdomEvent.BREAK, reason)
        return OdomCheck(OdomEvent.HEALTHY, "")
