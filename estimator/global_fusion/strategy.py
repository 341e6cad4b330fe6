"""The fusion strategy (``global_fusion.fusion``), chosen once when the estimator is built.

Each strategy is the adaptive estimator with some of its parts switched off; the properties
below name those parts, so the code asks "does this strategy detect odometry failures?" rather
than comparing strings:

===========  ==========================================================================
adaptive     the paper's estimator: gating, failure detection, modes, online calibration
always       VINS-Fusion-like baseline: every fix with a valid status is fused, no
             failure detection, no chi-square refusal, no calibration or scale correction
odom-only    aligned to ENU once, then the odometry alone (GNSS no longer fused)
gnss-only    the GNSS track alone (odometry never used)
batch        the adaptive estimator, plus an offline Levenberg-Marquardt solve over the
             whole log for the smoothed trajectory
===========  ==========================================================================
"""

from __future__ import annotations

from enum import Enum


class FusionStrategy(str, Enum):
    ADAPTIVE = "adaptive"
    ALWAYS = "always"
    ODOM_ONLY = "odom-only"
    GNSS_ONLY = "gnss-only"
    BATCH = "batch"

    @property
    def uses_odometry(self) -> bool:
        """The odometry drives the output (all but gnss-only)."""
        return self is not FusionStrategy.GNSS_ONLY

    @property
    def fuses_gnss_once_aligned(self) -> bool:
        """Fixes keep being fused after the first alignment (all but odom-only)."""
        return self is not FusionStrategy.ODOM_ONLY

    @property
    def detects_failures(self) -> bool:
        """Odometry failures and jumps are detected (all but always)."""
        return self is not FusionStrategy.ALWAYS

    @property
    def gates_status_and_sigma(self) -> bool:
        """Fixes are refused on their status and sigma_RMS (Eq. 21; always only drops invalid ones)."""
        return self is not FusionStrategy.ALWAYS

    @property
    def refuses_on_chi2(self) -> bool:
        """A failed chi-square window test refuses the fix (adaptive, odom-only, batch)."""
        return self not in (FusionStrategy.ALWAYS, FusionStrategy.GNSS_ONLY)

    @property
    def calibrates_online(self) -> bool:
        """GNSS time offset, lever arm and odometry scale may be states of the graph."""
        return self in (FusionStrategy.ADAPTIVE, FusionStrategy.BATCH)

    @property
    def corrects_scale(self) -> bool:
        """The odometry scale may be corrected from the GNSS track (all but always)."""
        return self is not FusionStrategy.ALWAYS

    @property
    def realigns_after_gap(self) -> bool:
        """A piece that starts after a long gap is aligned to GNSS afresh (all but always)."""
        return self is not FusionStrategy.ALWAYS

    @property
    def holds_odometry_tilt(self) -> bool:
        """Gravity-aligned odometry gives the keyframes' roll and pitch (all but always, which
        stays VINS-Fusion-like)."""
        return self in (FusionStrategy.ADAPTIVE, FusionStrategy.BATCH, FusionStrategy.ODOM_ONLY)

    @property
    def batch(self) -> bool:
        """The smoothed trajectory is an offline solve over every factor (batch)."""
        return self is FusionStrategy.BATCH
