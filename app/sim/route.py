"""Route geometry: a horizontal path along the street centre lines of a ``TownLayout``.

The path is parametrised by horizontal arc length ``s`` (metres). Its heading is an analytic
piecewise function: a sequence of pieces, each of length ``L`` turning the heading by ``delta``
with a raised-cosine curvature profile ``kappa(u) = delta / L * (1 - cos(2 pi u / L))`` (curvature
ramps in and out smoothly, like a clothoid; straights are pieces with ``delta = 0``). Positions are
the integral of the unit tangent, computed once on a fine grid with a quintic spline
(antiderivative), so position, heading and curvature are mutually consistent to ~1e-6 m.

Corners at grid nodes are 90 degree turns centred on the node: the turn starts a distance ``d``
before the node (``d`` follows from the turn shape) and ends ``d`` after it, so every straight lies
exactly on a centre line. An optional double lane change (the "aggressive manoeuvre") is a
sequence of four bumps that leaves the vehicle on the same centre line with the same heading.

The road height ``z(x, y)`` is a small smooth undulation, a function of position (not of ``s``), so
repeated laps see the same road.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import make_interp_spline

from gvio.app.sim.town import TownLayout


@dataclass(frozen=True, slots=True)
class Manoeuvre:
    """A double lane change on one leg of the route (leg index in the full, lap-expanded route)."""

    leg: int
    offset_m: float = 3.0  # lateral offset of the lane change
    bump_length_m: float = 8.0  # length of each of the four curvature bumps
    a_lat_max_mps2: float = 6.0  # lateral acceleration allowed through it
    brake_mps2: float = 6.0  # hard braking to a stop right after it
    stop_s: float = 2.0  # how long the vehicle stands after the hard stop


@dataclass(frozen=True, slots=True)
class RoadSurface:
    """Road height above the town ground plane: a sum of two plane waves (metres)."""

    amplitude_m: float = 0.25
    wavelengths_m: tuple[float, float] = (170.0, 260.0)
    directions_rad: tuple[float, float] = (0.4, 2.1)
    phases_rad: tuple[float, float] = (0.0, 1.3)

    def _waves(self):
        for lam, ang, ph in zip(self.wavelengths_m, self.directions_rad, self.phases_rad):
            k = 2.0 * np.pi / lam
            yield k * np.cos(ang), k * np.sin(ang), ph

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Road height (m) at world positions ``x``, ``y``."""
        z = np.zeros_like(np.asarray(x, dtype=float))
        for kx, ky, ph in self._waves():
            z = z + 0.5 * self.amplitude_m * np.sin(kx * x + ky * y + ph)
        return z

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy) of the road height."""
        gx = np.zeros_like(np.asarray(x, dtype=float))
        gy = np.zeros_like(gx)
        for kx, ky, ph in self._waves():
            c = 0.5 * self.amplitude_m * np.cos(kx * x + ky * y + ph)
            gx = gx + kx * c
            gy = gy + ky * c
        return gx, gy


def _turn_shape(delta_rad: float, length_m: float, n: int = 4001) -> tuple[float, float]:
    """End point (x, y) of a raised-cosine turn starting at the origin heading +x."""
    u = np.linspace(0.0, length_m, n)
    psi = delta_rad / length_m * (u - length_m / (2 * np.pi) * np.sin(2 * np.pi * u / length_m))
    from scipy.integrate import simpson

    return float(simpson(np.cos(psi), x=u)), float(simpson(np.sin(psi), x=u))


def turn_corner_distance(delta_rad: float, length_m: float) -> tuple[float, float]:
    """(d_in, d_out): distance from the turn's entry point to the corner along the incoming line,
    and from the corner to the exit point along the outgoing line."""
    if abs(delta_rad) < 1e-12:
        return 0.0, 0.0
    ex, ey = _turn_shape(delta_rad, length_m)
    t = ey / np.sin(delta_rad)
    return float(ex - t * np.cos(delta_rad)), float(t)


@dataclass
class Route:
    """A horizontal path as pieces of (length, heading change) with analytic heading.

    ``piece_s0`` are the start arc lengths, ``piece_len`` the lengths, ``piece_delta`` the heading
    changes and ``piece_psi0`` the heading at each piece start. ``legs`` gives, per leg of the
    expanded route, ``(s_start, s_end)`` of its straight part. ``manoeuvre_s`` lists
    ``(s_start, s_end)`` of each double lane change.
    """

    piece_s0: np.ndarray
    piece_len: np.ndarray
    piece_delta: np.ndarray
    piece_psi0: np.ndarray
    start_xy: np.ndarray
    length_m: float
    legs: list[tuple[float, float]]
    corners_s: list[float]
    manoeuvres: list[tuple[float, float, Manoeuvre]]
    surface: RoadSurface
    grid_step_m: float = 0.1

    def __post_init__(self) -> None:
        n = int(np.ceil(self.length_m / self.grid_step_m)) + 1
        s = np.linspace(0.0, self.length_m, n)
        psi = self.heading(s)
        spl = make_interp_spline(s, np.column_stack([np.cos(psi), np.sin(psi)]), k=5)
        self._xy = spl.antiderivative()
        self._xy0 = self._xy(0.0)

    # --- analytic heading and curvature
    def _piece(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length_m)
        i = np.clip(np.searchsorted(self.piece_s0, s, side="right") - 1, 0, len(self.piece_s0) - 1)
        return i, s - self.piece_s0[i]

    def heading(self, s) -> np.ndarray:
        """Heading (rad, from east towards north, unwrapped) at arc length ``s``."""
        i, u = self._piece(s)
        L = self.piece_len[i]
        d = self.piece_delta[i]
        return self.piece_psi0[i] + d / L * (u - L / (2 * np.pi) * np.sin(2 * np.pi * u / L))

    def curvature(self, s) -> np.ndarray:
        """Signed curvature (1/m, positive = turning left) at ``s``."""
        i, u = self._piece(s)
        L = self.piece_len[i]
        return self.piece_delta[i] / L * (1.0 - np.cos(2 * np.pi * u / L))

    def position_xy(self, s) -> np.ndarray:
        """(..., 2) horizontal position (x east, y north) at ``s``."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length_m)
        return self.start_xy + (self._xy(s) - self._xy0)


def _unit(a: tuple[float, float], b: tuple[float, float]) -> tuple[np.ndarray, float]:
    d = np.asarray(b, dtype=float) - np.asarray(a, dtype=float)
    n = float(np.hypot(*d))
    if n == 0:
        raise ValueError("route has two identical consecutive nodes")
    return d / n, n


def build_route(
    layout: TownLayout,
    nodes: list[tuple[int, int]],
    closed: bool = True,
    laps: int = 1,
    turn_length_m: float = 30.0,
    start_offset_m: float | None = None,
    end_offset_m: float | None = None,
    manoeuvres: tuple[Manoeuvre, ...] = (),
    surface: RoadSurface | None = None,
) -> Route:
    """Route through grid ``nodes`` ((i, j) street intersections).

    A closed route is driven ``laps`` times and starts and ends on the first leg, ``start_offset_m``
    after node 0 (default: the middle of the leg). An open route starts ``start_offset_m`` after the
    first node and ends ``end_offset_m`` before the last.
    """
    pts = [(layout.street_x(i), layout.street_y(j)) for i, j in nodes]
    if closed:
        seq = pts * laps + [pts[0], pts[1]]
    else:
        seq = list(pts)
    n_legs = len(seq) - 1
    dirs, lens = zip(*(_unit(seq[k], seq[k + 1]) for k in range(n_legs)))
    heading0 = float(np.arctan2(dirs[0][1], dirs[0][0]))
    # heading change at each interior node
    deltas = []
    for k in range(1, n_legs):
        a, b = dirs[k - 1], dirs[k]
        deltas.append(float(np.arctan2(a[0] * b[1] - a[1] * b[0], a @ b)))
    if any(abs(abs(d) - np.pi) < 1e-6 for d in deltas):
        raise ValueError("route contains a U-turn")
    corner = [turn_corner_distance(d, turn_length_m) for d in deltas]
    mby_leg: dict[int, Manoeuvre] = {m.leg: m for m in manoeuvres}
    if start_offset_m is None:
        start_offset_m = 0.5 * lens[0]
    if end_offset_m is None:
        end_offset_m = 0.5 * lens[-1] if not closed else lens[-1] - start_offset_m
    pieces: list[tuple[float, float]] = []  # (length, delta)
    legs: list[tuple[float, float]] = []
    corners_s: list[float] = []
    man_s: list[tuple[float, float, Manoeuvre]] = []
    s = 0.0
    for k in range(n_legs):
        start_cut = start_offset_m if k == 0 else corner[k - 1][1]
        end_cut = end_offset_m if k == n_legs - 1 else corner[k][0]
        straight = lens[k] - start_cut - end_cut
        m = mby_leg.get(k)
        if m is not None:
            # four bumps: +a, -a, -a, +a; solve for a giving the requested lateral offset
            lb = m.bump_length_m
            a = _lane_change_angle(m.offset_m, lb)
            adv = _bumps_advance(a, lb)
            free = straight - adv
            if free < 10.0:
                raise ValueError(f"leg {k} is too short for the manoeuvre")
            pieces.append((0.5 * free, 0.0))
            s0 = s + 0.5 * free
            for d in (a, -a, -a, a):
                pieces.append((lb, d))
            man_s.append((s0, s0 + 4 * lb, m))
            pieces.append((0.5 * free, 0.0))
            leg_len = free + 4 * lb
        else:
            if straight < -1e-9:
                raise ValueError(f"leg {k} is too short for its turns ({lens[k]:.1f} m)")
            if straight > 1e-9:
                pieces.append((straight, 0.0))
            leg_len = max(straight, 0.0)
        legs.append((s, s + leg_len))
        s += leg_len
        if k < n_legs - 1:
            corners_s.append(s + 0.5 * turn_length_m)
            if abs(deltas[k]) > 1e-12:
                pieces.append((turn_length_m, deltas[k]))
                s += turn_length_m
    L = np.array([p[0] for p in pieces])
    D = np.array([p[1] for p in pieces])
    s0 = np.concatenate([[0.0], np.cumsum(L)[:-1]])
    psi0 = heading0 + np.concatenate([[0.0], np.cumsum(D)[:-1]])
    start_xy = np.asarray(seq[0], dtype=float) + start_offset_m * dirs[0]
    return Route(
        piece_s0=s0,
        piece_len=L,
        piece_delta=D,
        piece_psi0=psi0,
        start_xy=start_xy,
        length_m=float(np.sum(L)),
        legs=legs,
        corners_s=corners_s,
        manoeuvres=man_s,
        surface=surface or RoadSurface(),
    )


def _bumps_psi(a: float, lb: float, n: int = 2001) -> tuple[np.ndarray, np.ndarray]:
    u = np.linspace(0.0, lb, n)
    ramp = a / lb * (u - lb / (2 * np.pi) * np.sin(2 * np.pi * u / lb))
    psi = np.concatenate([ramp, a - ramp[1:], -ramp[1:], -a + ramp[1:]])
    x = np.linspace(0.0, 4 * lb, len(psi))
    return x, psi


def _bumps_advance(a: float, lb: float) -> float:
    from scipy.integrate import simpson

    x, psi = _bumps_psi(a, lb)
    return float(simpson(np.cos(psi), x=x))


def _lane_change_angle(offset_m: float, lb: float) -> float:
    """Peak heading of the lane change that moves the vehicle sideways by ``offset_m``."""
    from scipy.integrate import simpson
    from scipy.optimize import brentq

    def lateral(a: float) -> float:
        x, psi = _bumps_psi(a, lb)
        half = len(psi) // 2 + 1
        return float(simpson(np.sin(psi[:half]), x=x[:half])) - offset_m

    return float(brentq(lateral, 1e-6, 1.2))
