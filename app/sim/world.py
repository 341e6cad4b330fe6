"""The simulator's procedural town: textured quads in a world frame (x east, y north, z up).

``World.build(layout, seed)`` turns a :class:`~app.sim.town.TownLayout` into geometry the
:class:`~app.sim.render.Renderer` draws:

* buildings along every block side (several per side, widths 9-22 m, heights drawn from
  ``layout.building_height_range_m``, small set-backs and gaps), plus one row of buildings
  facing the town on the outer side of the boundary streets so the town does not end in a void;
  street-facing walls get a unique seeded facade texture (windows, doors, shops, posters),
  sides and backs share a small pool of plainer walls;
* a road (asphalt grain, repairs, lane markings) in 10 m pieces, zebra-striped intersections,
  kerbed and slabbed pavements, and a courtyard ground inside each block;
* ``Zone(kind="blank")``: every building whose footprint meets the zone, and every road and
  pavement piece inside it, is flat and low-contrast (texture-less stretch for VIO);
* ``Zone(kind="underpass")``: a low (4.5 m) dark concrete box over the zone, open at both ends
  of its long axis, with a dark floor; from inside the camera sees almost nothing.

Each quad is a rectangle ``P(s, t) = origin + s * e_u + t * e_v`` (s, t in [0, 1]) mapped to a
sub-rectangle of one texture (column along ``e_u``, row along ``e_v``); its front face (the
visible one) has normal ``e_v x e_u``. Street-facing walls exist twice: as one quad (drawn
when far) and as strips of at most 10 m x 16 m (drawn when near), which keeps mip-level choice
and depth ordering good close up and the quad count low far away.

Usage::

    from gvio.app.sim.town import TownLayout, Zone
    from gvio.app.sim.world import World
    from gvio.app.sim.render import Renderer
    from gvio.estimator.types import CameraIntrinsics

    layout = TownLayout(zones=(Zone(100, -10, 160, 10, "blank"),))
    world = World.build(layout, seed=7)          # deterministic for a seed
    cam = CameraIntrinsics(800, 600, 400.0, 400.0, 400.0, 300.0)
    renderer = Renderer(world, cam)              # grey; Renderer(world, cam, colour=True) for BGR
    image = renderer.render(T_world_camera)      # uint8 600x800, T_world_camera: 4x4 camera->world
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from gvio.app.sim import textures as tex
from gvio.app.sim.town import TownLayout, Zone

__all__ = ["World", "Building", "Enclosure", "LAYER_GROUND", "LAYER_ROAD", "LAYER_OVERLAY", "LAYER_SORTED"]

# Draw layers: flat ground layers are drawn first in this order (they never occlude anything
# above the ground), then every LAYER_SORTED quad far-to-near.
LAYER_GROUND = 0
LAYER_ROAD = 1
LAYER_OVERLAY = 2
LAYER_SORTED = 10

# Level-of-detail roles of a quad.
LOD_ALWAYS = 0
LOD_FAR = 1
LOD_NEAR = 2

FACADE_PX_PER_M = 20.0
SIDE_PX_PER_M = 10.0
ROAD_PX_PER_M = 40.0
STRIP_MAX_WIDTH_M = 10.0
STRIP_MAX_HEIGHT_M = 16.0
PAVEMENT_PIECE_M = 15.0
GROUND_PIECE_M = 10.0
UNDERPASS_HEIGHT_M = 4.5
SPLIT_HEIGHT_M = 24.0  # street facades above this height are stored at UPPER_PX_PER_M
UPPER_PX_PER_M = 10.0
_SIDE_POOL_SIZE_M = (24.0, 36.0)
_SIDE_POOL_COUNT = 6
# Sun shading baked into wall textures per facing (outward normal): sun in the south-west.
WALL_SHADE = {"s": 1.0, "w": 0.88, "e": 0.74, "n": 0.62}


@dataclass(frozen=True, slots=True)
class Building:
    """An axis-aligned box building (metres, world frame)."""

    x0_m: float
    y0_m: float
    x1_m: float
    y1_m: float
    height_m: float
    blank: bool = False


@dataclass(frozen=True, slots=True)
class Enclosure:
    """A box the camera can be inside (an underpass). Its quads are drawn last from inside."""

    x0_m: float
    y0_m: float
    x1_m: float
    y1_m: float
    z_top_m: float

    def contains(self, p_world_m: np.ndarray) -> bool:
        x, y, z = (float(v) for v in p_world_m[:3])
        return self.x0_m <= x <= self.x1_m and self.y0_m <= y <= self.y1_m and z <= self.z_top_m


class World:
    """Textured quads and their textures. Build one with :meth:`World.build`.

    Quad data are exposed as numpy arrays (one row per quad) once :meth:`freeze` has run
    (``build`` does it): ``origin_m``, ``e_u_m``, ``e_v_m`` (N, 3), ``normal`` (N, 3, unit),
    ``centroid_m`` (N, 3), ``radius_m`` (N,), ``texture_id`` (N,), ``texture_rect_px`` (N, 4:
    x0, y0, x1, y1 in base-level texels), ``layer``, ``order`` (N,), ``lod`` (N,),
    ``lod_centre_m`` (N, 3), ``lod_radius_m`` (N,), ``enclosure`` (N, -1 = none).
    """

    def __init__(self) -> None:
        self.textures: list[np.ndarray] = []
        self.buildings: list[Building] = []
        self.enclosures: list[Enclosure] = []
        self.layout: TownLayout | None = None
        self.seed: int | None = None
        self._rows: list[tuple] = []
        self._frozen = False

    # ---------------------------------------------------------------- construction API
    def add_texture(self, image_bgr: np.ndarray) -> int:
        """Register a texture (HxWx3 BGR or HxW grey uint8); returns its id."""
        img = np.ascontiguousarray(image_bgr)
        if img.dtype != np.uint8 or img.ndim not in (2, 3) or min(img.shape[:2]) < 1:
            raise ValueError(f"texture must be a non-empty uint8 HxW or HxWx3 image, got {img.dtype} {img.shape}")
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        self.textures.append(img)
        self._frozen = False
        return len(self.textures) - 1

    def add_quad(
        self,
        origin_m,
        e_u_m,
        e_v_m,
        texture_id: int,
        texture_rect_px: tuple[float, float, float, float] | None = None,
        layer: int = LAYER_SORTED,
        lod: int = LOD_ALWAYS,
        lod_centre_m=None,
        lod_radius_m: float = 0.0,
        enclosure: int = -1,
    ) -> int:
        """Add the rectangle ``origin + s e_u + t e_v`` textured with ``texture_rect_px`` (default:
        the whole texture). Its visible side is the one ``e_v x e_u`` points to. Returns its index."""
        o, eu, ev = (np.asarray(v, dtype=float).reshape(3) for v in (origin_m, e_u_m, e_v_m))
        n = np.cross(ev, eu)
        nn = float(np.linalg.norm(n))
        if nn < 1e-9:
            raise ValueError("degenerate quad: e_u and e_v are parallel or zero")
        h, w = self.textures[texture_id].shape[:2]
        rect = (0.0, 0.0, float(w), float(h)) if texture_rect_px is None else tuple(float(v) for v in texture_rect_px)
        if not (0 <= rect[0] < rect[2] <= w + 1e-6 and 0 <= rect[1] < rect[3] <= h + 1e-6):
            raise ValueError(f"texture rect {rect} outside texture {texture_id} of {w}x{h}")
        centre = o + 0.5 * eu + 0.5 * ev
        lc = centre if lod_centre_m is None else np.asarray(lod_centre_m, dtype=float)
        self._rows.append(
            (
                o,
                eu,
                ev,
                n / nn,
                centre,
                0.5 * math.hypot(np.linalg.norm(eu), np.linalg.norm(ev)),
                texture_id,
                rect,
                layer,
                len(self._rows),
                lod,
                lc,
                float(lod_radius_m),
                enclosure,
            )
        )
        self._frozen = False
        return len(self._rows) - 1

    def freeze(self) -> World:
        """Pack the quads into arrays (called by ``build``; call again after adding quads)."""
        rows = self._rows
        if not rows:
            raise ValueError("world has no quads")
        cols = list(zip(*rows, strict=True))
        self.origin_m = np.array(cols[0])
        self.e_u_m = np.array(cols[1])
        self.e_v_m = np.array(cols[2])
        self.normal = np.array(cols[3])
        self.centroid_m = np.array(cols[4])
        self.radius_m = np.array(cols[5])
        self.texture_id = np.array(cols[6], dtype=np.int64)
        self.texture_rect_px = np.array(cols[7], dtype=float)
        self.layer = np.array(cols[8], dtype=np.int64)
        self.order = np.array(cols[9], dtype=np.int64)
        self.lod = np.array(cols[10], dtype=np.int64)
        self.lod_centre_m = np.array(cols[11])
        self.lod_radius_m = np.array(cols[12])
        self.enclosure = np.array(cols[13], dtype=np.int64)
        self.corners_m = np.stack(
            [
                self.origin_m,
                self.origin_m + self.e_u_m,
                self.origin_m + self.e_u_m + self.e_v_m,
                self.origin_m + self.e_v_m,
            ],
            axis=1,
        )
        self._frozen = True
        return self

    @property
    def n_quads(self) -> int:
        return len(self._rows)

    @property
    def texture_bytes(self) -> int:
        """Bytes held by the base-level BGR textures."""
        return int(sum(t.nbytes for t in self.textures))

    def check_frozen(self) -> None:
        if not self._frozen:
            raise RuntimeError("World.freeze() must be called after adding quads")

    # ---------------------------------------------------------------- the town
    @classmethod
    def build(cls, layout: TownLayout, seed: int, *, max_unique_facades: int = 400) -> World:
        """Build the town for ``layout``; deterministic for a ``seed`` (same seed, same bytes).

        At most ``max_unique_facades`` street facades get their own texture (~0.35 MB each);
        beyond that, walls reuse a cropped facade of the same facing, which bounds texture
        memory for large towns (the default 4x3 town needs about 250)."""
        return _TownBuilder(layout, int(seed), int(max_unique_facades)).run()


def _face_quads(
    world: World,
    a_xy,
    b_xy,
    z0: float,
    height_m: float,
    texture_id: int,
    rect,
    enclosure: int = -1,
    strips: bool = True,
) -> None:
    """A vertical wall from ground point a to b (viewer outside sees a on the left), textured
    with ``rect`` (x along a->b, y down from the top). Adds a far LOD quad plus near strips."""
    a = np.array([a_xy[0], a_xy[1], z0], float)
    b = np.array([b_xy[0], b_xy[1], z0], float)
    width = float(np.linalg.norm(b - a))
    up = np.array([0.0, 0.0, height_m])
    origin = a + up
    e_u = b - a
    e_v = -up
    x0, y0, x1, y1 = rect
    n_cols = max(1, math.ceil(width / STRIP_MAX_WIDTH_M - 1e-9)) if strips else 1
    n_rows = max(1, math.ceil(height_m / STRIP_MAX_HEIGHT_M - 1e-9)) if strips else 1
    if n_cols * n_rows == 1:
        world.add_quad(origin, e_u, e_v, texture_id, rect, LAYER_SORTED, LOD_ALWAYS, enclosure=enclosure)
        return
    centre = origin + 0.5 * e_u + 0.5 * e_v
    radius = 0.5 * math.hypot(width, height_m)
    world.add_quad(origin, e_u, e_v, texture_id, rect, LAYER_SORTED, LOD_FAR, centre, radius, enclosure)
    for r in range(n_rows):
        for c in range(n_cols):
            o = origin + (c / n_cols) * e_u + (r / n_rows) * e_v
            sub = (
                x0 + (x1 - x0) * c / n_cols,
                y0 + (y1 - y0) * r / n_rows,
                x0 + (x1 - x0) * (c + 1) / n_cols,
                y0 + (y1 - y0) * (r + 1) / n_rows,
            )
            world.add_quad(
                o,
                e_u / n_cols,
                e_v / n_rows,
                texture_id,
                sub,
                LAYER_SORTED,
                LOD_NEAR,
                centre,
                radius,
                enclosure,
            )


def _shade(img: np.ndarray, factor: float) -> np.ndarray:
    """Texture darkened by a facing-dependent sun factor (baked lighting)."""
    if factor == 1.0:
        return img
    return np.clip(img.astype(np.float32) * factor, 0, 255).astype(np.uint8)


def _ground_quad(world: World, origin, e_u, e_v, texture_id: int, layer: int, rect=None, z: float = 0.0) -> None:
    """A horizontal quad facing up (flips the u axis if needed so that e_v x e_u points to +z)."""
    o = np.array([origin[0], origin[1], z], float)
    eu = np.array([e_u[0], e_u[1], 0.0], float)
    ev = np.array([e_v[0], e_v[1], 0.0], float)
    if np.cross(ev, eu)[2] < 0:
        o, eu = o + eu, -eu
    world.add_quad(o, eu, ev, texture_id, rect, layer)


def _split_side(
    rng: np.random.Generator, length_m: float, min_w: float = 9.0, max_w: float = 22.0
) -> list[tuple[float, float]]:
    """Partition [0, length] into building frontages with occasional gaps (alleys)."""
    out: list[tuple[float, float]] = []
    pos = 0.0
    while length_m - pos >= min_w:
        w = rng.uniform(min_w, max_w)
        if length_m - pos - w < min_w + 1.0:
            w = length_m - pos
        out.append((pos, pos + w))
        gap = 0.0 if rng.random() < 0.4 else rng.uniform(1.5, 4.0)
        pos += w + gap
    return out


class _TownBuilder:
    def __init__(self, layout: TownLayout, seed: int, max_unique_facades: int = 400) -> None:
        self.max_unique_facades = max_unique_facades
        self.facades: dict[str, list[tuple]] = {f: [] for f in WALL_SHADE}  # (parts, width_m, height_m)
        self.layout = layout
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6776696F]))
        self.world = World()
        self.world.layout = layout
        self.world.seed = seed
        self.blank_zones = [z for z in layout.zones if z.kind == "blank"]
        self.underpasses = [z for z in layout.zones if z.kind == "underpass"]
        self.blank_base = np.zeros((8, 8, 3), np.uint8)

    def in_blank(self, x0, y0, x1, y1) -> bool:
        lo_x, hi_x = min(x0, x1), max(x0, x1)
        lo_y, hi_y = min(y0, y1), max(y0, y1)
        return any(z.intersects(lo_x, lo_y, hi_x, hi_y) for z in self.blank_zones)

    def run(self) -> World:
        L, rng, w = self.layout, self.rng, self.world
        lo, hi = L.building_height_range_m
        if not (0 < lo <= hi):
            raise ValueError(f"building_height_range_m must be 0 < lo <= hi, got {L.building_height_range_m}")
        pw, ph = _SIDE_POOL_SIZE_M
        ph = max(ph, hi + 1.0)
        self.side_pool_size_m = (pw, ph)
        self.side_pool: dict[str, list[int]] = {f: [] for f in WALL_SHADE}
        for _ in range(_SIDE_POOL_COUNT):
            img = tex.side_wall_texture(rng, pw, ph, SIDE_PX_PER_M)
            for f, shade in WALL_SHADE.items():
                self.side_pool[f].append(w.add_texture(_shade(img, shade)))
        self.build_ground()
        for i in range(L.n_blocks_x):
            for j in range(L.n_blocks_y):
                self.build_block(i, j, sides=("s", "n", "w", "e"))
        # Outer ring: one row of buildings facing the town across each boundary street.
        for i in range(L.n_blocks_x):
            self.build_block(i, -1, sides=("n",))
            self.build_block(i, L.n_blocks_y, sides=("s",))
        for j in range(L.n_blocks_y):
            self.build_block(-1, j, sides=("e",))
            self.build_block(L.n_blocks_x, j, sides=("w",))
        for z in self.underpasses:
            self.build_underpass(z)
        return w.freeze()

    # ------------------------------------------------------------ ground
    def build_ground(self) -> None:
        L, rng, w = self.layout, self.rng, self.world
        sw = L.street_width_m
        seg_len = L.pitch_m - sw
        n_pieces = max(1, math.ceil(seg_len / GROUND_PIECE_M - 1e-9))
        piece = seg_len / n_pieces
        road_tex = [w.add_texture(tex.road_texture(rng, piece, sw, ROAD_PX_PER_M)) for _ in range(6)]
        road_blank = w.add_texture(tex.road_texture(rng, piece, sw, 4.0, blank=True))
        inter_tex = [w.add_texture(tex.intersection_texture(rng, sw, ROAD_PX_PER_M)) for _ in range(2)]
        pav_len = PAVEMENT_PIECE_M
        pav_tex = [w.add_texture(tex.pavement_texture(rng, pav_len, L.pavement_m, ROAD_PX_PER_M)) for _ in range(3)]
        pav_blank = w.add_texture(tex.pavement_texture(rng, pav_len, L.pavement_m, 4.0, blank=True))
        inner = L.block_size_m - 2 * L.pavement_m
        court = w.add_texture(tex.courtyard_texture(rng, max(inner, 1.0)))
        # Intersections.
        for i in range(L.n_blocks_x + 1):
            for j in range(L.n_blocks_y + 1):
                cx, cy = L.street_x(i), L.street_y(j)
                blank = self.in_blank(cx - sw / 2, cy - sw / 2, cx + sw / 2, cy + sw / 2)
                t = road_blank if blank else inter_tex[int(rng.integers(2))]
                rect = (0.0, 0.0, float(w.textures[t].shape[1]), float(w.textures[t].shape[0]))
                _ground_quad(w, (cx - sw / 2, cy + sw / 2), (sw, 0), (0, -sw), t, LAYER_ROAD, rect)
        # Road pieces along x (y = street_y(j)) and along y (x = street_x(i)).
        for j in range(L.n_blocks_y + 1):
            for i in range(L.n_blocks_x):
                x_start = L.street_x(i) + sw / 2
                y = L.street_y(j)
                for k in range(n_pieces):
                    x0 = x_start + k * piece
                    blank = self.in_blank(x0, y - sw / 2, x0 + piece, y + sw / 2)
                    t = road_blank if blank else road_tex[int(rng.integers(len(road_tex)))]
                    _ground_quad(w, (x0, y + sw / 2), (piece, 0), (0, -sw), t, LAYER_ROAD)
        for i in range(L.n_blocks_x + 1):
            for j in range(L.n_blocks_y):
                y_start = L.street_y(j) + sw / 2
                x = L.street_x(i)
                for k in range(n_pieces):
                    y0 = y_start + k * piece
                    blank = self.in_blank(x - sw / 2, y0, x + sw / 2, y0 + piece)
                    t = road_blank if blank else road_tex[int(rng.integers(len(road_tex)))]
                    _ground_quad(w, (x - sw / 2, y0), (0, piece), (sw, 0), t, LAYER_ROAD)
        self.pav_tex, self.pav_blank, self.court_tex, self.pav_len_m = pav_tex, pav_blank, court, pav_len

    def pavement(self, kerb_a, kerb_b, inward) -> None:
        """Pavement strip along the kerb a->b, extending ``pavement_m`` in direction ``inward``."""
        L, w = self.layout, self.world
        a, b, d = np.asarray(kerb_a, float), np.asarray(kerb_b, float), np.asarray(inward, float)
        length = float(np.linalg.norm(b - a))
        n = max(1, math.ceil(length / PAVEMENT_PIECE_M - 1e-9))
        step = (b - a) / n
        for k in range(n):
            p0 = a + k * step
            p1 = p0 + step + d * L.pavement_m
            blank = self.in_blank(p0[0], p0[1], p1[0], p1[1])
            t = self.pav_blank if blank else self.pav_tex[int(self.rng.integers(len(self.pav_tex)))]
            th, tw = w.textures[t].shape[:2]
            frac = min(1.0, float(np.linalg.norm(step)) / self.pav_len_m)
            _ground_quad(w, p0, step, d * L.pavement_m, t, LAYER_ROAD, (0.0, 0.0, max(1.0, tw * frac), th))

    # ------------------------------------------------------------ buildings
    def make_facade(self, face: str, width_m: float, height_m: float) -> list[tuple[int, float, float]]:
        """A new street facade as texture parts ``(texture_id, z0_m, z1_m)``: the lowest
        ``SPLIT_HEIGHT_M`` (seen from close by) at ``FACADE_PX_PER_M``, anything above it at
        ``UPPER_PX_PER_M`` (tall buildings would otherwise need megabytes per wall)."""
        w = self.world
        img = _shade(tex.facade_texture(self.rng, width_m, height_m, FACADE_PX_PER_M), WALL_SHADE[face])
        if height_m <= SPLIT_HEIGHT_M + 2.0:
            return [(w.add_texture(img), 0.0, height_m)]
        H, W = img.shape[:2]
        split_row = H - int(round(SPLIT_HEIGHT_M * H / height_m))
        f = UPPER_PX_PER_M / FACADE_PX_PER_M
        upper = cv2.resize(
            img[:split_row],
            (max(1, round(W * f)), max(1, round(split_row * f))),
            interpolation=cv2.INTER_AREA,
        )
        z_split = height_m * (H - split_row) / H
        return [(w.add_texture(img[split_row:]), 0.0, z_split), (w.add_texture(upper), z_split, height_m)]

    def crop_facade(self, parts, facade_width_m: float, x0_m: float, width_m: float, height_m: float) -> list[tuple]:
        """Parts ``(z0_m, z1_m, texture_id, rect)`` of a wall ``width_m`` x ``height_m`` cut from a
        facade, ``x0_m`` from its left edge, bottom-aligned (shops stay at street level)."""
        out = []
        for t, za_full, zb_full in parts:
            za, zb = za_full, min(zb_full, height_m)
            if zb <= za + 1e-6:
                continue
            th, tw = self.world.textures[t].shape[:2]
            sx, sy = tw / facade_width_m, th / (zb_full - za_full)
            rect = (
                min(tw - 1.0, x0_m * sx),
                max(0.0, (zb_full - zb) * sy),
                min(float(tw), (x0_m + width_m) * sx),
                min(float(th), (zb_full - za) * sy),
            )
            out.append((za, zb, t, rect))
        return out

    def wall_parts(self, building: Building, face: str, street: bool, width_m: float) -> list[tuple]:
        """Texture parts ``(z0_m, z1_m, texture_id, rect)`` covering one wall of ``building``."""
        w, rng, h = self.world, self.rng, building.height_m
        if building.blank:  # flat tone of this building (drawn in add_building), shaded per facing
            return [(0.0, h, w.add_texture(_shade(self.blank_base, WALL_SHADE[face])), (0.0, 0.0, 8.0, 8.0))]
        pw, ph = self.side_pool_size_m
        if street or width_m > pw:
            if sum(len(v) for v in self.facades.values()) >= self.max_unique_facades:
                fits = [f for f in self.facades[face] if f[1] >= width_m and f[2] >= h]
                if fits:  # reuse: crop a large-enough facade of the same facing
                    parts, fw, _ = fits[int(rng.integers(len(fits)))]
                    return self.crop_facade(parts, fw, float(rng.uniform(0.0, fw - width_m)), width_m, h)
                # Over budget and nothing fits: make one big enough for most later walls.
                gen_w, gen_h = max(width_m, 24.0), max(h, self.layout.building_height_range_m[1])
            else:
                gen_w, gen_h = width_m, h
            parts = self.make_facade(face, gen_w, gen_h)
            self.facades[face].append((parts, gen_w, gen_h))
            return self.crop_facade(parts, gen_w, 0.0, width_m, h)
        pool = self.side_pool[face]
        t = pool[int(rng.integers(len(pool)))]
        th, tw = w.textures[t].shape[:2]
        rw, rh = width_m * SIDE_PX_PER_M, h * SIDE_PX_PER_M
        x0 = float(rng.uniform(0, max(0.0, tw - rw)))
        y0 = float(th - rh)  # bottom-aligned so that the ground-floor rows are at street level
        return [(0.0, h, t, (x0, max(0.0, y0), min(float(tw), x0 + rw), float(th)))]

    def add_building(self, b: Building, street_faces: set[str]) -> None:
        w = self.world
        w.buildings.append(b)
        if b.blank:
            self.blank_base = tex.blank_texture(self.rng)
        x0, y0, x1, y1 = b.x0_m, b.y0_m, b.x1_m, b.y1_m
        faces = {  # name: (a, b) with the viewer outside seeing a on the left
            "s": ((x0, y0), (x1, y0)),
            "n": ((x1, y1), (x0, y1)),
            "w": ((x0, y1), (x0, y0)),
            "e": ((x1, y0), (x1, y1)),
        }
        for name, (a, bb) in faces.items():
            street = name in street_faces
            for z0, z1, t, rect in self.wall_parts(b, name, street, math.dist(a, bb)):
                # Only street-facing walls are seen from close by: only they get near strips.
                _face_quads(w, a, bb, z0, z1 - z0, t, rect, strips=street)

    def build_block(self, i: int, j: int, sides: tuple[str, ...]) -> None:
        L, rng = self.layout, self.rng
        x0, y0, x1, y1 = L.block_bounds(i, j)
        if x1 - x0 < 4 or y1 - y0 < 4:
            return
        lo, hi = L.building_height_range_m
        full = len(sides) == 4
        max_depth = max(6.0, min(20.0, (y1 - y0) / 2 - 2.0, (x1 - x0) / 2 - 2.0))
        depth = {s: rng.uniform(min(12.0, max_depth), max_depth) for s in ("s", "n", "w", "e")}
        pav = L.pavement_m
        # Pavement ring pieces for the requested sides (kerb line, inward direction).
        kerbs = {
            "s": ((x0 - pav, y0 - pav), (x1 + pav, y0 - pav), (0, 1)),
            "n": ((x0 - pav, y1 + pav), (x1 + pav, y1 + pav), (0, -1)),
            "w": ((x0 - pav, y0), (x0 - pav, y1), (1, 0)),
            "e": ((x1 + pav, y0), (x1 + pav, y1), (-1, 0)),
        }
        if not full:  # a ring block: its single pavement runs the full side length
            kerbs["w"] = ((x0 - pav, y0 - pav), (x0 - pav, y1 + pav), (1, 0))
            kerbs["e"] = ((x1 + pav, y0 - pav), (x1 + pav, y1 + pav), (-1, 0))
        for s in sides:
            a, b, d = kerbs[s]
            self.pavement(a, b, d)
        if full:
            _ground_quad(self.world, (x0, y1), (x1 - x0, 0), (0, -(y1 - y0)), self.court_tex, LAYER_GROUND)

        def height() -> float:
            return float(rng.uniform(lo, hi))

        for s in sides:
            d = depth[s]
            if s in ("s", "n"):
                span0, span1 = x0, x1
            else:  # west/east rows fit between the south and north rows of a full block
                span0 = y0 + (depth["s"] + 0.5 if full else 0.0)
                span1 = y1 - (depth["n"] + 0.5 if full else 0.0)
            if span1 - span0 < 6.0:
                continue
            for a, b in _split_side(rng, span1 - span0):
                setback = float(rng.uniform(0.0, 1.2)) if rng.random() < 0.5 else 0.0
                dd = d * float(rng.uniform(0.85, 1.0))
                lo_s, hi_s = span0 + a, span0 + b
                first, last = a <= 1e-9, abs((span0 + b) - span1) < 1e-6
                street = {s}
                if s == "s":
                    box = (lo_s, y0 + setback, hi_s, y0 + dd)
                    if full and first:
                        street.add("w")
                    if full and last:
                        street.add("e")
                elif s == "n":
                    box = (lo_s, y1 - dd, hi_s, y1 - setback)
                    if full and first:
                        street.add("w")
                    if full and last:
                        street.add("e")
                elif s == "w":
                    box = (x0 + setback, lo_s, x0 + dd, hi_s)
                else:
                    box = (x1 - dd, lo_s, x1 - setback, hi_s)
                blank = self.in_blank(*box)
                self.add_building(Building(*box, height_m=height(), blank=blank), street)

    # ------------------------------------------------------------ underpass
    def build_underpass(self, z: Zone) -> None:
        w, rng = self.world, self.rng
        h = UNDERPASS_HEIGHT_M
        x0, y0, x1, y1 = z.x_min_m, z.y_min_m, z.x_max_m, z.y_max_m
        enc = len(w.enclosures)
        w.enclosures.append(Enclosure(x0, y0, x1, y1, h))
        along_x = (x1 - x0) >= (y1 - y0)
        dark = [w.add_texture(tex.underpass_texture(rng, 16.0, 16.0)) for _ in range(2)]

        def rect(t):
            th, tw = w.textures[t].shape[:2]
            return (0.0, 0.0, float(tw), float(th))

        # Floor (drawn over road and pavement) and roof (facing down), in pieces.
        length = (x1 - x0) if along_x else (y1 - y0)
        n = max(1, math.ceil(length / 8.0 - 1e-9))
        for k in range(n):
            if along_x:
                a0, a1 = x0 + (x1 - x0) * k / n, x0 + (x1 - x0) * (k + 1) / n
                fo, fu, fv = (a0, y1), (a1 - a0, 0), (0, -(y1 - y0))
            else:
                a0, a1 = y0 + (y1 - y0) * k / n, y0 + (y1 - y0) * (k + 1) / n
                fo, fu, fv = (x0, a0), (0, a1 - a0), (x1 - x0, 0)
            _ground_quad(w, fo, fu, fv, dark[0], LAYER_OVERLAY)
            # Roof: visible from below, so its front normal is -z: swap the role of u and v signs.
            o = np.array([fo[0], fo[1], h])
            eu = np.array([fu[0], fu[1], 0.0])
            ev = np.array([fv[0], fv[1], 0.0])
            if np.cross(ev, eu)[2] > 0:
                o, eu = o + eu, -eu
            w.add_quad(o, eu, ev, dark[1], rect(dark[1]), LAYER_SORTED, enclosure=enc)
        # Side walls (inside and outside faces) and the deck edge above each portal.
        if along_x:
            long_walls = [((x0, y0), (x1, y0)), ((x1, y1), (x0, y1))]  # outside faces (viewer outside)
            portals = [((x0, y1), (x0, y0)), ((x1, y0), (x1, y1))]
        else:
            long_walls = [((x1, y0), (x1, y1)), ((x0, y1), (x0, y0))]
            portals = [((x0, y0), (x1, y0)), ((x1, y1), (x0, y1))]
        for a, b in long_walls:
            for k in range(n):
                pa = np.add(a, np.subtract(b, a) * k / n)
                pb = np.add(a, np.subtract(b, a) * (k + 1) / n)
                _face_quads(w, pa, pb, 0.0, h, dark[0], rect(dark[0]), enclosure=enc, strips=False)  # outside
                _face_quads(w, pb, pa, 0.0, h, dark[1], rect(dark[1]), enclosure=enc, strips=False)  # inside
        deck = 1.2
        for a, b in portals:
            _face_quads(w, a, b, h, deck, dark[0], rect(dark[0]), enclosure=enc, strips=False)
