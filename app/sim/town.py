"""Layout of the procedural town shared by the route planner and the renderer.

The town is a regular grid of rectangular blocks separated by streets, in a local ENU-aligned
world frame (x east, y north, z up, metres, ground at z = 0). Street centre lines run along
``x = street_x(i)`` (i = 0..n_blocks_x) and ``y = street_y(j)`` (j = 0..n_blocks_y); block
(i, j) occupies the square between streets i, i+1 and j, j+1, minus the pavement.

Zones mark stretches that are hard for vision: a ``Zone`` is an axis-aligned rectangle in xy;
facades of buildings whose footprint intersects a ``blank`` zone are texture-less, and a
``underpass`` zone is covered by a low dark roof (the camera sees almost nothing).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True, slots=True)
class Zone:
    x_min_m: float
    y_min_m: float
    x_max_m: float
    y_max_m: float
    kind: Literal["blank", "underpass"] = "blank"

    def contains(self, x_m: float, y_m: float) -> bool:
        return self.x_min_m <= x_m <= self.x_max_m and self.y_min_m <= y_m <= self.y_max_m

    def intersects(self, x0: float, y0: float, x1: float, y1: float) -> bool:
        return not (x1 < self.x_min_m or x0 > self.x_max_m or y1 < self.y_min_m or y0 > self.y_max_m)


@dataclass(frozen=True, slots=True)
class TownLayout:
    n_blocks_x: int = 4
    n_blocks_y: int = 3
    block_size_m: float = 70.0
    street_width_m: float = 14.0
    pavement_m: float = 3.0
    building_height_range_m: tuple[float, float] = (8.0, 30.0)
    zones: tuple[Zone, ...] = field(default_factory=tuple)

    @property
    def pitch_m(self) -> float:
        """Distance between neighbouring street centre lines."""
        return self.block_size_m + self.street_width_m

    def street_x(self, i: int) -> float:
        return i * self.pitch_m

    def street_y(self, j: int) -> float:
        return j * self.pitch_m

    def block_bounds(self, i: int, j: int) -> tuple[float, float, float, float]:
        """Footprint (x0, y0, x1, y1) of the buildable area of block (i, j), pavement excluded."""
        half = self.street_width_m / 2 + self.pavement_m
        return (
            self.street_x(i) + half,
            self.street_y(j) + half,
            self.street_x(i + 1) - half,
            self.street_y(j + 1) - half,
        )

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) of the whole town including a margin of one street width."""
        m = self.street_width_m
        return (-m, -m, self.street_x(self.n_blocks_x) + m, self.street_y(self.n_blocks_y) + m)
