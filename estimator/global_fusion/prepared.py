"""What the global fusion derives from each measurement alone, kept across re-fusions of one log.

A re-fusion (the viewer's "re-fuse" button, a slider that moved) feeds the same odometry samples
and fixes again with other thresholds. Part of the work per measurement does not depend on any
of them: whether a sample's pose is a rigid transform and its covariance usable, a fix's usable
covariance (given ``gating.default_sigma_m``), its ENU position (given the ENU origin), the twist
between two neighbouring odometry poses, the step between two samples that the jump tests
compare with their thresholds. ``PreparedInputs`` keeps those results; the estimator
asks it instead of computing them again (``refusion(..., prepared=)``).

Keys, so that a stored result is never used for another input: the measurement *object* itself
(an entry holds a reference to it and is used only when the very same object is fed again, so
an id is never reused while its entry lives) and every configuration value the result depends
on. The results are those of the functions that compute them (``odometry.pose_problem``,
``odometry.covariance_problem``, ``gating.sanitize_covariance``, ``intake.enu_of``,
``geometry.twist_T``, ``failure.step_between``), so a re-fusion with it gives the same bytes as one without. It holds no
thread, file or clock: a value the caller keeps (one per log) and passes in.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from gvio.estimator.geometry import twist_T
from gvio.estimator.global_fusion.gating import CheckedCovariance, sanitize_covariance
from gvio.estimator.types import GnssFix, OdometrySample

# entries beyond this are dropped at once (a caller feeding ever new objects to one memo)
_MAX_ENTRIES = 1_000_000


def _store(d: dict, key: int, entry: tuple) -> None:
    if len(d) >= _MAX_ENTRIES:
        d.clear()
    d[key] = entry


class PreparedInputs:
    """Per-measurement results that depend on the measurement (and named settings) only.

    Pass the same instance to every re-fusion of one log (``estimator.run.refusion``); a fresh
    one costs nothing but the first computation of each result. The measurements are values:
    they must not be modified in place while an instance that has seen them is in use.

    Each table maps ``id(object)`` to ``(object, ..., result)``; an entry is used only when its
    object *is* the one asked about (it holds a reference, so the id is not reused meanwhile).
    """

    def __init__(self) -> None:
        self._pose: dict[int, tuple[OdometrySample, str | None]] = {}
        self._cov: dict[int, tuple[OdometrySample, str]] = {}
        self._fix_cov: dict[float, dict[int, tuple[GnssFix, CheckedCovariance]]] = {}  # by default_sigma_m
        self._enu: dict[tuple[float, float, float], dict[int, tuple[GnssFix, np.ndarray]]] = {}  # by origin
        self._twist: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # by id(T_a)
        self._step: dict[int, tuple[OdometrySample, OdometrySample, tuple]] = {}  # by id(o)
        self._no_cov: dict[int, tuple[OdometrySample, OdometrySample]] = {}  # by id(o)

    def __len__(self) -> int:
        n = len(self._pose) + len(self._cov) + len(self._twist) + len(self._step) + len(self._no_cov)
        return n + sum(map(len, self._fix_cov.values())) + sum(map(len, self._enu.values()))

    def pose_problem(self, o: OdometrySample, compute: Callable[[OdometrySample], str | None]) -> str | None:
        """``compute(o)``: what is wrong with the sample's pose (None: a rigid transform)."""
        hit = self._pose.get(id(o))
        if hit is not None and hit[0] is o:
            return hit[1]
        why = compute(o)
        _store(self._pose, id(o), (o, why))
        return why

    def covariance_problem(self, o: OdometrySample, compute: Callable[[Any], str]) -> str:
        """``compute(o.cov_pose)``: the verdict on the sample's covariance."""
        hit = self._cov.get(id(o))
        if hit is not None and hit[0] is o:
            return hit[1]
        why = compute(o.cov_pose)
        _store(self._cov, id(o), (o, why))
        return why

    def fix_covariance(self, fix: GnssFix, default_sigma_m: float) -> CheckedCovariance:
        """``gating.sanitize_covariance(fix, default_sigma_m)``."""
        d = self._fix_cov.setdefault(default_sigma_m, {})
        hit = d.get(id(fix))
        if hit is not None and hit[0] is fix:
            return hit[1]
        chk = sanitize_covariance(fix, default_sigma_m)
        _store(d, id(fix), (fix, chk))
        return chk

    def fix_enu(
        self, fix: GnssFix, origin_lla: tuple[float, float, float], compute: Callable[[GnssFix], np.ndarray]
    ) -> np.ndarray:
        """``compute(fix)``: the fix's ENU position about ``origin_lla`` (not to be modified)."""
        d = self._enu.setdefault(origin_lla, {})
        hit = d.get(id(fix))
        if hit is not None and hit[0] is fix:
            return hit[1]
        p = compute(fix)
        _store(d, id(fix), (fix, p))
        return p

    def twist(self, T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
        """``geometry.twist_T(T_a, T_b)`` for two poses as they were fed (not copies)."""
        hit = self._twist.get(id(T_a))
        if hit is not None and hit[0] is T_a and hit[1] is T_b:
            return hit[2]
        xi = twist_T(T_a, T_b)
        _store(self._twist, id(T_a), (T_a, T_b, xi))
        return xi

    def step(
        self, last: OdometrySample, o: OdometrySample, compute: Callable[[OdometrySample, OdometrySample], tuple]
    ) -> tuple:
        """``compute(last, o)``: what the jump tests measure between two samples."""
        hit = self._step.get(id(o))
        if hit is not None and hit[0] is last and hit[1] is o:
            return hit[2]
        out = compute(last, o)
        _store(self._step, id(o), (last, o, out))
        return out

    def without_covariance(self, o: OdometrySample) -> OdometrySample:
        """``o`` with its covariance taken out: one object per sample across re-fusions (what is
        kept for the samples after it refers to it)."""
        hit = self._no_cov.get(id(o))
        if hit is not None and hit[0] is o:
            return hit[1]
        out = dataclasses.replace(o, cov_pose=None)
        _store(self._no_cov, id(o), (o, out))
        return out
