"""Scripted faults: what goes wrong, when, and how badly; recorded in the log's metadata.

Kinds (times are seconds since the start of the log; an interval is ``[t_start_s, t_end_s)``):

GNSS (applied by fix stamp time):
* ``gnss_degraded``: per-axis noise sigma raised to ``magnitude`` m, reported honestly.
* ``gnss_multipath``: a constant offset of ``magnitude`` m (direction in ``params``) added to every
  fix while the reported covariance stays nominal (optimistic): the fixes are *corrupted*.
* ``gnss_outage``: no fix messages at all.
* ``gnss_no_fix``: messages with status -1 (NO_FIX), position frozen at the last fix, covariance
  type UNKNOWN with a zero covariance (ROS convention).
* ``gnss_no_fix_nan``: messages with status -1 (NO_FIX), NaN latitude, longitude, altitude and
  covariance, covariance type UNKNOWN: what nmea_navsat_driver publishes from a GGA sentence
  with quality 0 and empty fields.

Vision (hard for a VIO; the synthetic odometry reacts only to the ``odom_*`` faults):
* ``camera_blackout``: frames are (near-)black.
* ``textureless`` / ``underpass``: the vehicle drives through a blank / underpass ``Zone``.
* ``aggressive_manoeuvre``: a double lane change at high lateral acceleration and a hard stop.

Local odometry:
* ``odom_jump``: at ``t_start_s`` the odometry pose jumps by ``magnitude`` m (direction and yaw
  jump in ``params``) and continues in the same segment, with no failure flag (silent failure).
* ``odom_reset``: the source fails at ``t_start_s`` (poses frozen, failure flag set) and restarts
  at ``t_end_s`` in a new local frame with a new segment id.
* ``odom_origin_reset``: at ``t_start_s`` the source restarts silently in a new local frame at the
  current body pose (its pose jumps back to the identity), with no failure flag and no gap.

Faults come from a scenario's script (``FaultSpec``) and from the simulator config's episode
sections (``config_faults``: ``gnss.outages``, ``gnss.multipath``, ``gnss.optimistic``,
``odom.origin_resets_s``); the latter carry ``params["source"]`` naming the config key.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

GNSS_KINDS = ("gnss_degraded", "gnss_multipath", "gnss_outage", "gnss_no_fix", "gnss_no_fix_nan")
VISION_KINDS = ("camera_blackout", "textureless", "underpass", "aggressive_manoeuvre")
ODOM_KINDS = ("odom_jump", "odom_reset", "odom_origin_reset")
ALL_KINDS = GNSS_KINDS + VISION_KINDS + ODOM_KINDS

UNITS = {
    "gnss_degraded": "m (sigma per axis)",
    "gnss_multipath": "m (offset)",
    "odom_jump": "m (translation jump)",
    "aggressive_manoeuvre": "m/s^2 (peak lateral acceleration)",
}


@dataclass(frozen=True)
class FaultSpec:
    """A fault as a scenario scripts it: absolute times, or relative to a named route event.

    ``anchor`` names an event (``manoeuvre:0``, ``zone:0`` = first pass through the first zone);
    then ``t_start_s`` is an offset from the event's start (or end if ``from_end``).
    """

    kind: str
    t_start_s: float
    duration_s: float = 0.0
    magnitude: float = 0.0
    anchor: str | None = None
    from_end: bool = False
    params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in ALL_KINDS:
            raise ValueError(f"unknown fault kind {self.kind!r}; valid: {', '.join(ALL_KINDS)}")


@dataclass(frozen=True)
class Fault:
    """A resolved fault: absolute interval in seconds since the log start, magnitude, parameters."""

    kind: str
    t_start_s: float
    t_end_s: float
    magnitude: float = 0.0
    params: dict[str, Any] = field(default_factory=dict)

    def active(self, t_s: np.ndarray) -> np.ndarray:
        """Mask of the times (s since the log start) inside ``[t_start_s, t_end_s)``."""
        t = np.asarray(t_s, dtype=float)
        return (t >= self.t_start_s) & (t < self.t_end_s)

    def to_json(self, start_time_ns: int) -> dict[str, Any]:
        """The record written into the ``faults`` metadata key (times also as absolute log ns)."""
        return {
            "kind": self.kind,
            "t_start_s": round(self.t_start_s, 9),
            "t_end_s": round(self.t_end_s, 9),
            "t_start_ns": int(start_time_ns + round(self.t_start_s * 1e9)),
            "t_end_ns": int(start_time_ns + round(self.t_end_s * 1e9)),
            "magnitude": self.magnitude,
            "unit": UNITS.get(self.kind, ""),
            "params": self.params,
        }


def resolve_faults(
    specs: tuple[FaultSpec, ...],
    events: dict[str, tuple[float, float]],
    duration_s: float,
    rng: np.random.Generator,
) -> list[Fault]:
    """Absolute faults, with random parameters drawn (multipath direction, jump direction/yaw).

    Faults that start after ``duration_s`` are dropped, and intervals are clipped to it.
    """
    out: list[Fault] = []
    for sp in specs:
        t0 = sp.t_start_s
        if sp.anchor is not None:
            if sp.anchor not in events:
                continue  # the event is not on this (possibly shortened) drive
            a0, a1 = events[sp.anchor]
            t0 = (a1 if sp.from_end else a0) + sp.t_start_s
        t1 = t0 + sp.duration_s
        params = dict(sp.params)
        if sp.kind == "gnss_multipath":
            ang = float(rng.uniform(-np.pi, np.pi))
            up = float(params.pop("up_fraction", 0.3)) * float(rng.uniform(-1, 1))
            d = np.array([np.cos(ang), np.sin(ang), up])
            params["offset_enu_m"] = [float(x) for x in sp.magnitude * d / np.linalg.norm(d[:2])]
        elif sp.kind == "odom_jump":
            ang = float(rng.uniform(-np.pi, np.pi))
            yaw = float(params.pop("yaw_deg", 20.0)) * float(rng.choice([-1.0, 1.0]))
            params["translation_odom_m"] = [float(sp.magnitude * np.cos(ang)), float(sp.magnitude * np.sin(ang)), 0.0]
            params["yaw_jump_deg"] = yaw
        if t0 >= duration_s:
            continue
        out.append(Fault(sp.kind, float(t0), float(min(t1, duration_s)), float(sp.magnitude), params))
    out.sort(key=lambda f: (f.t_start_s, f.kind))
    return out


def _place(
    count: int, duration_s: float, first_s: float, spacing_s: float, drive_s: float, taken: list[tuple[float, float]]
) -> list[tuple[float, float]]:
    """Start and end of ``count`` episodes (see ``EpisodesConfig``), shifted past the ``taken``
    intervals they would overlap; those that no longer start inside the drive are dropped."""
    if count == 0:
        return []
    step = spacing_s if spacing_s > 0 else (drive_s - first_s) / count
    out: list[tuple[float, float]] = []
    for k in range(count):
        t0 = first_s + k * step
        moved = True
        while moved:
            moved = False
            for a, b in taken + out:
                if t0 < b and t0 + duration_s > a:
                    t0, moved = b, True
        if t0 < drive_s:
            out.append((t0, min(t0 + duration_s, drive_s)))
    return out


def config_faults(cfg, drive_s: float, rng: np.random.Generator) -> list[Fault]:
    """The faults the simulator config asks for (``cfg``: a ``SimConfig``) on a drive of
    ``drive_s`` seconds; multipath magnitudes and directions are drawn from ``rng``."""
    g, o = cfg.gnss, cfg.odom
    out: list[Fault] = []
    taken: list[tuple[float, float]] = []
    kind = {"no_fix_nan": "gnss_no_fix_nan", "no_fix_frozen": "gnss_no_fix", "absent": "gnss_outage"}[g.outage_messages]
    ep = g.outages
    for a, b in _place(ep.count, ep.duration_s, ep.first_s, ep.spacing_s, drive_s, taken):
        out.append(Fault(kind, a, b, 0.0, {"source": "gnss.outages"}))
    taken += [(f.t_start_s, f.t_end_s) for f in out]
    for key, ep, lo, hi in (
        ("gnss.multipath", g.multipath, g.multipath_min_m, g.multipath_max_m),
        ("gnss.optimistic", g.optimistic, g.optimistic_error_m, g.optimistic_error_m),
    ):
        placed = _place(ep.count, ep.duration_s, ep.first_s, ep.spacing_s, drive_s, taken)
        for a, b in placed:
            mag = float(rng.uniform(lo, hi))
            ang = float(rng.uniform(-np.pi, np.pi))
            up = g.multipath_up_fraction * float(rng.uniform(-1, 1)) if key == "gnss.multipath" else 0.0
            d = np.array([np.cos(ang), np.sin(ang), up])
            offset = [float(x) for x in mag * d]
            out.append(Fault("gnss_multipath", a, b, round(mag, 6), {"source": key, "offset_enu_m": offset}))
        taken += placed
    for t in o.origin_resets_s:
        if 0.0 < t < drive_s:
            out.append(Fault("odom_origin_reset", float(t), float(t), 0.0, {"source": "odom.origin_resets_s"}))
    return out


def intervals(faults: list[Fault], kinds: tuple[str, ...]) -> list[tuple[float, float]]:
    """(t_start_s, t_end_s) of the faults of the given kinds."""
    return [(f.t_start_s, f.t_end_s) for f in faults if f.kind in kinds]


def any_active(faults: list[Fault], kinds: tuple[str, ...], t_s: np.ndarray) -> np.ndarray:
    """Mask of the times at which any fault of the given kinds is active."""
    m = np.zeros(np.shape(t_s), dtype=bool)
    for f in faults:
        if f.kind in kinds:
            m |= f.active(t_s)
    return m


def faults_json(faults: list[Fault], start_time_ns: int) -> str:
    """The ``faults`` metadata value: a compact JSON list."""
    return json.dumps([f.to_json(start_time_ns) for f in faults], separators=(",", ":"))


def label_fixes(metadata: dict[str, str], t_ns) -> np.ndarray:
    """Per-fix truth for a checker: the scripted GNSS fault active at each fix stamp ``t_ns``
    (log time, ns), read from a log's ``gvio`` metadata record: ``"multipath"`` (corrupted: the
    covariance does not describe the error), ``"degraded"`` (noisier, reported honestly),
    ``"no_fix"`` or ``"clean"``. Multipath wins where intervals overlap."""
    t = np.asarray(t_ns, dtype=np.int64)
    out = np.full(t.shape, "clean", dtype="<U9")
    for key, label in (
        ("gnss_no_fix_intervals", "no_fix"),
        ("gnss_degraded_intervals", "degraded"),
        ("gnss_corrupted_intervals", "multipath"),
    ):
        for a, b in json.loads(metadata.get(key, "[]")):
            out[(t >= int(a)) & (t < int(b))] = label
    return out
