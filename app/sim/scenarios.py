"""Scenario registry: the town, the route, the driving, the scripted faults and config overrides.

``SCENARIOS[name]`` is a frozen ``Scenario``; ``get_scenario(name)`` raises ``UserError`` listing
the valid names. Times of faults are seconds since the start of the log; faults may instead be
anchored to a route event (``manoeuvre:0``, ``zone:0``: first pass through the first zone).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from gvio.app.errors import UserError
from gvio.app.sim.config import VARIANTS
from gvio.app.sim.faults import FaultSpec
from gvio.app.sim.route import Manoeuvre
from gvio.app.sim.town import TownLayout, Zone
from gvio.app.sim.trajectory import Stop


@dataclass(frozen=True)
class Scenario:
    """Everything that defines a drive except the seed."""

    name: str
    description: str
    layout: TownLayout
    nodes: tuple[tuple[int, int], ...]
    closed: bool = True
    laps: int | None = 2  # None: as many laps as ``duration_s`` needs
    duration_s: float | None = None  # None: the natural length of the route
    start_offset_m: float | None = None
    stops_per_lap: tuple[Stop, ...] = ()  # leg index within one lap
    stops: tuple[Stop, ...] = ()  # leg index in the whole (lap-expanded) route
    manoeuvres: tuple[Manoeuvre, ...] = ()
    faults: tuple[FaultSpec, ...] = ()
    config: dict[str, Any] = field(default_factory=dict)  # SimConfig overrides


def street_zone(
    layout: TownLayout,
    a: tuple[int, int],
    b: tuple[int, int],
    f0: float,
    f1: float,
    kind: str = "blank",
    depth_m: float = 8.0,
) -> Zone:
    """A zone over the street from node ``a`` to node ``b`` between fractions ``f0`` and ``f1``,
    reaching ``depth_m`` into the blocks on both sides (so the facades there are affected)."""
    (xa, ya), (xb, yb) = (layout.street_x(a[0]), layout.street_y(a[1])), (layout.street_x(b[0]), layout.street_y(b[1]))
    half = layout.street_width_m / 2 + layout.pavement_m + depth_m
    x0, x1 = xa + f0 * (xb - xa), xa + f1 * (xb - xa)
    y0, y1 = ya + f0 * (yb - ya), ya + f1 * (yb - ya)
    if abs(xb - xa) > abs(yb - ya):
        return Zone(min(x0, x1), ya - half, max(x0, x1), ya + half, kind)  # type: ignore[arg-type]
    return Zone(xa - half, min(y0, y1), xa + half, max(y0, y1), kind)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------ layouts
CARLA_LIKE = TownLayout()  # 4 x 3 blocks of 70 m, 14 m streets
_CANYON_BASE = TownLayout(
    n_blocks_x=3,
    n_blocks_y=2,
    block_size_m=60.0,
    street_width_m=12.0,
    pavement_m=2.5,
    building_height_range_m=(30.0, 90.0),
)
CANYON = replace(_CANYON_BASE, zones=(street_zone(_CANYON_BASE, (3, 1), (0, 1), 0.1, 0.9, "blank"),))
TINY = TownLayout(
    n_blocks_x=1,
    n_blocks_y=1,
    block_size_m=40.0,
    street_width_m=10.0,
    pavement_m=2.0,
    building_height_range_m=(8.0, 20.0),
)

TINY_2X2 = replace(TINY, n_blocks_x=2, n_blocks_y=2)

LOOP_NODES = ((0, 0), (4, 0), (4, 2), (2, 2), (2, 3), (0, 3))
# A figure eight through a 2 x 2 grid: left, right, right, right, left, left (it crosses itself at (1, 1)).
FIGURE_EIGHT_NODES = ((0, 0), (1, 0), (1, 2), (2, 2), (2, 1), (0, 1))


def _long_drive_faults(duration_s: float = 3600.0) -> tuple[FaultSpec, ...]:
    out: list[FaultSpec] = []
    mags = (5.0, 10.0, 20.0, 30.0)
    t, i = 100.0, 0
    while t < duration_s:
        out.append(FaultSpec("gnss_outage", t, 10.0))
        t += 300.0
    t = 200.0
    while t < duration_s:
        out.append(FaultSpec("gnss_multipath", t, 6.0, mags[i % len(mags)]))
        t, i = t + 420.0, i + 1
    t = 250.0
    while t < duration_s:
        out.append(FaultSpec("gnss_degraded", t, 30.0, 3.0))
        out.append(FaultSpec("gnss_no_fix", t + 40.0, 5.0))
        t += 600.0
    t = 450.0
    while t < duration_s:
        out.append(FaultSpec("camera_blackout", t, 3.0))
        out.append(FaultSpec("odom_reset", t, 3.0))
        out.append(FaultSpec("odom_jump", t + 250.0, 0.0, 8.0, params={"yaw_deg": 15.0}))
        t += 900.0
    return tuple(out)


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            name="urban_loop",
            description="Carla-Town-like loop driven twice, 1 m GNSS, few faults (~300 s, ~2.3 km)",
            layout=CARLA_LIKE,
            nodes=LOOP_NODES,
            laps=2,
            stops_per_lap=(Stop(2, 0.8, 9.0), Stop(4, 0.75, 6.0)),
            faults=(
                FaultSpec("gnss_outage", 95.0, 10.0),
                FaultSpec("gnss_multipath", 150.0, 6.0, 8.0),
                FaultSpec("gnss_degraded", 200.0, 15.0, 2.5),
            ),
        ),
        Scenario(
            name="urban_canyon",
            description="UrbanNav-like canyon: ~20 % of fixes degraded or missing, multipath, two VIO collapses "
            "(~270 s, ~1.1 km)",
            layout=CANYON,
            nodes=((0, 0), (3, 0), (3, 1), (0, 1)),
            laps=2,
            stops_per_lap=(Stop(0, 0.12, 12.0), Stop(1, 0.5, 10.0), Stop(2, 0.85, 8.0)),
            manoeuvres=(Manoeuvre(leg=4, offset_m=3.0, bump_length_m=8.0, a_lat_max_mps2=6.0, brake_mps2=6.0),),
            faults=(
                FaultSpec("gnss_degraded", 30.0, 12.0, 3.0),
                FaultSpec("gnss_multipath", 60.0, 8.0, 12.0),
                FaultSpec("gnss_outage", 88.0, 10.0),
                FaultSpec("camera_blackout", 112.0, 3.0),
                FaultSpec("odom_reset", 112.0, 3.0),
                FaultSpec("gnss_multipath", 125.0, 4.0, 25.0),
                FaultSpec("gnss_degraded", 150.0, 10.0, 4.5),
                FaultSpec("gnss_multipath", 200.0, 10.0, 6.0),
                FaultSpec("gnss_no_fix", 232.0, 6.0),
                FaultSpec("odom_jump", 0.5, 0.0, 8.0, anchor="manoeuvre:0", from_end=True, params={"yaw_deg": 20.0}),
            ),
            config={
                "enu_origin_lat_deg": 22.2988,
                "enu_origin_lon_deg": 114.1722,
                "enu_origin_alt_m": 8.0,
                "vehicle": {"v_cruise_mps": 8.0, "a_accel_mps2": 1.2, "turn_length_m": 24.0},
                "gnss": {"sigma_enu_m": [1.5, 1.5, 2.5]},
            },
        ),
        Scenario(
            name="foreign_loop",
            description="The urban loop at ~10 m/s with the 'foreign' variant and no other scripted faults: "
            "5 Hz fixes, 1.5/3 m sigma, VINS-like /odom, two 45 s NaN outages, multipath, an optimistic "
            "receiver (~360 s, ~2.5 km)",
            layout=CARLA_LIKE,
            nodes=LOOP_NODES,
            laps=None,
            duration_s=360.0,
            stops_per_lap=(Stop(2, 0.8, 9.0), Stop(4, 0.75, 6.0)),
            config=VARIANTS["foreign"],
        ),
        Scenario(
            name="long_drive",
            description="One hour of laps of the urban loop for scale tests (run it with --no-images)",
            layout=CARLA_LIKE,
            nodes=LOOP_NODES,
            laps=None,
            duration_s=3600.0,
            stops_per_lap=(Stop(2, 0.8, 9.0), Stop(4, 0.75, 6.0)),
            faults=_long_drive_faults(),
        ),
        Scenario(
            name="tiny",
            description="A small fast drive for unit tests (~30 s, 320x240): outage, multipath, odometry reset",
            layout=TINY,
            nodes=((0, 0), (1, 0), (1, 1), (0, 1)),
            laps=1,
            duration_s=30.0,
            start_offset_m=12.0,
            faults=(
                FaultSpec("gnss_outage", 9.0, 2.0),
                FaultSpec("gnss_multipath", 12.0, 3.0, 10.0),
                FaultSpec("gnss_no_fix", 15.5, 1.0),
                FaultSpec("camera_blackout", 17.0, 1.5),
                FaultSpec("odom_reset", 17.0, 1.5),
                FaultSpec("gnss_degraded", 20.0, 3.0, 3.0),
                FaultSpec("odom_jump", 24.0, 0.0, 6.0, params={"yaw_deg": 15.0}),
            ),
            config={
                "camera": {"width_px": 320, "height_px": 240},
                "vehicle": {"v_cruise_mps": 10.0, "turn_length_m": 20.0, "stationary_end_s": 2.0},
            },
        ),
        Scenario(
            name="calibration_loop",
            description="Laps of one 40 m block with a stop on two of its four sides (~150 s): turns and speed "
            "changes in every minute, which the online GNSS time-offset and lever-arm estimates feed on",
            layout=TINY,
            nodes=((0, 0), (1, 0), (1, 1), (0, 1)),
            laps=None,
            duration_s=150.0,
            start_offset_m=12.0,
            stops_per_lap=(Stop(1, 0.5, 4.0), Stop(3, 0.5, 4.0)),
            config={"vehicle": {"v_cruise_mps": 10.0, "turn_length_m": 20.0}},
        ),
        Scenario(
            name="calibration_figure8",
            description="Figure eights through a 2 x 2 grid of 40 m blocks with a stop on every leg (~150 s): left "
            "and right turns and 0-13 m/s, the calibration drive for the GNSS lever arm and time offset",
            layout=TINY_2X2,
            nodes=FIGURE_EIGHT_NODES,
            laps=None,
            duration_s=150.0,
            start_offset_m=12.0,
            stops_per_lap=tuple(Stop(i, 0.6, 4.0) for i in range(len(FIGURE_EIGHT_NODES))),
            config={
                "vehicle": {
                    "v_cruise_mps": 14.0,
                    "speed_variation": 0.0,
                    "a_accel_mps2": 3.0,
                    "a_brake_mps2": 4.0,
                    "turn_length_m": 20.0,
                }
            },
        ),
        Scenario(
            name="sample",
            description="The bundled sample: 30 s Carla-like drive at 800x600 (grey JPEG q60) with an outage, a "
            "multipath episode and a camera blackout with an odometry reset",
            layout=CARLA_LIKE,
            nodes=((0, 0), (2, 0), (2, 2), (1, 2)),
            closed=False,
            laps=1,
            duration_s=30.0,
            start_offset_m=20.0,
            faults=(
                FaultSpec("gnss_outage", 9.0, 4.0),
                FaultSpec("gnss_multipath", 16.0, 4.0, 12.0),
                FaultSpec("camera_blackout", 23.5, 1.5),
                FaultSpec("odom_reset", 23.5, 1.5),
            ),
            config={"camera": {"jpeg_quality": 60}},
        ),
    )
}


def get_scenario(name: str) -> Scenario:
    """The registered scenario ``name``; ``UserError`` naming the valid ones otherwise."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise UserError(f"unknown scenario {name!r}; valid scenarios: {', '.join(sorted(SCENARIOS))}") from None
