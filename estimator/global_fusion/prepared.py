"""What the global fusion derives from each measurement alone, kept across re-fusions of one log.

A re-fusion (the viewer's "re-fuse" button, a slider that moved) feeds the same odometry samples
and fixes again with other thresholds. Part of the work per measurement does not depend on any
of them: whether a sample's pose is a rigid transform and its covariance usable, a fix's usable
covariance (given ``gating.default_sigma_m``), its ENU position (given the ENU origin), the twist
between two neighbouring odometry poses. ``PreparedInputs`` keeps those results; the estimator
asks it instead of computing them again (``refusion(..., prepared=)``).

Keys, so that a stored result is never used for another input: the measurement *object* itself
(an entry holds a reference to it and is used only when the very same object is fed again, so
an id is never reused while its entry lives) and every configuration value the result depends
on. The results are those of the functions that compute them (``odometry.pose_problem``,
``odometry.covariance_problem``, ``gating.sanitize_covariance``, ``intake.enu_of``,
``geometry.twist_T``), so a re-fusion with it gives the same bytes as one without. It holds no
thread, file or clock: a value the caller keeps (one per log) and passes in.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from gvio.estimator.geometry import twist_T
from gvio.estimator.global_fusion.gating import CheckedCovariance, sanitize_covariance
from gvio.estimator.types import GnssFix, OdometrySample

# entries beyond this are dropped at once (a caller feeding ever new objects to one memo)
_MAX_ENTRIES = 1_000_000


class _Memo:
    """Results by the objects they were computed from (and an extra key), used only for the
    very same objects: an entry holds references to them, so their ids are not reused meanwhile."""

    def __init__(self) -> None:
        self._d: dict[tuple, tuple[tuple, Any]] = {}

    def get(self, objs: tuple, extra: Any, compute: Callable[[], Any]) -> Any:
        k = (*map(id, objs), extra)
        hit = self._d.get(k)
        if hit is not None and all(a is b for a, b in zip(hit[0], objs)):
            return hit[1]
        v = compute()
        if len(self._d) >= _MAX_ENTRIES:
            self._d.clear()
        self._d[k] = (objs, v)
        return v

    def __len__(self) -> int:
        return len(self._d)


class PreparedInputs:
    """Per-measurement results that depend on the measurement (and named settings) only.

    Pass the same instance to every re-fusion of one log (``estimator.run.refusion``); a fresh
    one costs nothing but the first computation of each result. The measurements are values:
    they must not be modified in place while an instance that has seen them is in use.
    """

    def __init__(self) -> None:
        self._pose = _Memo()
        self._cov = _Memo()
        self._fix_cov = _Memo()
        self._enu = _Memo()
        self._twist = _Memo()

    def __len__(self) -> int:
        return len(self._pose) + len(self._cov) + len(self._fix_cov) + len(self._enu) + len(self._twist)

    def pose_problem(self, o: OdometrySample, compute: Callable[[OdometrySample], str | None]) -> str | None:
        """``compute(o)``: what is wrong with the sample's pose (None: a rigid transform)."""
        return self._pose.get((o,), None, lambda: compute(o))

    def covariance_problem(self, o: OdometrySample, compute: Callable[[Any], str]) -> str:
        """``compute(o.cov_pose)``: the verdict on the sample's covariance."""
        return self._cov.get((o,), None, lambda: compute(o.cov_pose))

    def fix_covariance(self, fix: GnssFix, default_sigma_m: float) -> CheckedCovariance:
        """``gating.sanitize_covariance(fix, default_sigma_m)``."""
        return self._fix_cov.get((fix,), default_sigma_m, lambda: sanitize_covariance(fix, default_sigma_m))

    def fix_enu(
        self, fix: GnssFix, origin_lla: tuple[float, float, float], compute: Callable[[], np.ndarray]
    ) -> np.ndarray:
        """``compute()``: the fix's ENU position about ``origin_lla`` (not to be modified)."""
        return self._enu.get((fix,), origin_lla, compute)

    def twist(self, T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
        """``geometry.twist_T(T_a, T_b)`` for two poses as they were fed (not copies)."""
        return self._twist.get((T_a, T_b), None, lambda: twist_T(T_a, T_b))
