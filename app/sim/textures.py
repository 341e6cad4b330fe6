"""Seeded procedural textures for the simulator's town (BGR uint8 images, numpy + OpenCV).

Every generator takes a ``numpy.random.Generator`` and is a pure function of it, so a world
built from the same seed has byte-identical textures. Sizes are given in metres and a
resolution in pixels per metre; image column ``x`` runs along the surface's first axis and
row ``y`` along its second (downwards on a facade, across the street on a road piece).

The textures are designed for a corner tracker: facades carry window grids with frames and
mullions, sills, doors, shop fronts, posters with lettering, cladding joints; roads carry
asphalt grain, repairs, manholes and lane markings; pavements carry slab joints. The
``blank_*`` and ``underpass_*`` textures are the opposite: flat, low-contrast surfaces.
"""

from __future__ import annotations

import string

import cv2
import numpy as np

__all__ = [
    "facade_texture",
    "side_wall_texture",
    "blank_texture",
    "road_texture",
    "intersection_texture",
    "pavement_texture",
    "courtyard_texture",
    "underpass_texture",
]

# Wall base colours (BGR): brick reds, sandstone, cream, concrete greys, painted plaster.
_WALL_PALETTE = np.array(
    [
        (60, 70, 150),
        (50, 60, 125),
        (80, 95, 170),
        (120, 160, 200),
        (150, 190, 215),
        (170, 200, 220),
        (140, 140, 140),
        (115, 118, 120),
        (175, 175, 170),
        (150, 130, 110),
        (120, 150, 140),
        (95, 120, 160),
        (185, 205, 230),
        (100, 100, 105),
        (135, 165, 185),
    ],
    dtype=np.float32,
)
_POSTER_COLOURS = [
    (40, 40, 200),
    (200, 60, 30),
    (30, 170, 230),
    (40, 160, 40),
    (180, 40, 160),
    (20, 20, 20),
    (230, 230, 230),
    (0, 120, 255),
    (140, 0, 0),
    (0, 200, 200),
]
_FONTS = [
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
]


def _px(metres: float, ppm: float) -> int:
    return max(1, int(round(metres * ppm)))


def _clip_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(img, 0, 255).astype(np.uint8)


def _noise(rng: np.random.Generator, h: int, w: int, sigma_px: float, amplitude: float) -> np.ndarray:
    """Zero-mean smooth noise (float32, HxW) of roughly ``amplitude`` standard deviation."""
    if sigma_px <= 0.6:
        return rng.standard_normal((h, w), dtype=np.float32) * amplitude
    # Generate at low resolution and upscale: much cheaper than blurring a full-size field.
    step = max(1.0, sigma_px / 1.5)
    hs, ws = max(2, int(np.ceil(h / step)) + 1), max(2, int(np.ceil(w / step)) + 1)
    small = rng.standard_normal((hs, ws), dtype=np.float32)
    big = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    sd = float(big.std()) or 1.0
    return big * (amplitude / sd)


def _add_noise_bgr(img: np.ndarray, n: np.ndarray) -> np.ndarray:
    return _clip_u8(img.astype(np.float32) + n[..., None])


def _random_text(rng: np.random.Generator, n: int) -> str:
    letters = string.ascii_uppercase + string.digits
    return "".join(letters[i] for i in rng.integers(0, len(letters), n))


def _poster(rng: np.random.Generator, img: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> None:
    """A poster / sign: coloured panel, border, shapes and lettering (many strong corners)."""
    if x1 - x0 < 6 or y1 - y0 < 6:
        return
    bg = _POSTER_COLOURS[int(rng.integers(len(_POSTER_COLOURS)))]
    fg = _POSTER_COLOURS[int(rng.integers(len(_POSTER_COLOURS)))]
    if fg == bg:
        fg = (255 - bg[0], 255 - bg[1], 255 - bg[2])
    cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), bg, -1)
    cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), (235, 235, 235), max(1, (x1 - x0) // 40))
    w, h = x1 - x0, y1 - y0
    for _ in range(int(rng.integers(1, 4))):
        kind = int(rng.integers(3))
        cx, cy = int(x0 + rng.uniform(0.2, 0.8) * w), int(y0 + rng.uniform(0.2, 0.8) * h)
        s = max(2, int(min(w, h) * rng.uniform(0.1, 0.3)))
        if kind == 0:
            cv2.circle(img, (cx, cy), s, fg, -1)
        elif kind == 1:
            cv2.rectangle(img, (cx - s, cy - s), (cx + s, cy + s), fg, -1)
        else:
            pts = np.array([[cx, cy - s], [cx + s, cy + s], [cx - s, cy + s]], np.int32)
            cv2.fillConvexPoly(img, pts, fg)
    scale = max(0.25, h / 60.0)
    text = _random_text(rng, int(rng.integers(3, 8)))
    font = _FONTS[int(rng.integers(len(_FONTS)))]
    (tw, th), _ = cv2.getTextSize(text, font, scale, 1)
    if tw > 0.9 * w:
        scale *= 0.9 * w / tw
    cv2.putText(
        img,
        text,
        (x0 + max(1, w // 20), y1 - max(2, h // 8)),
        font,
        scale,
        fg,
        max(1, int(scale * 1.5)),
        cv2.LINE_AA,
    )


def _window(
    rng: np.random.Generator,
    img: np.ndarray,
    x0: int,
    y0: int,
    x1: int,
    y1: int,
    frame_col,
    ppm: float,
    style: dict,
) -> None:
    """One window: frame, glass with a gradient or blinds, mullions, sill, sometimes a lintel."""
    fw = max(1, _px(0.08, ppm))
    cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), frame_col, -1)
    gx0, gy0, gx1, gy1 = x0 + fw, y0 + fw, x1 - fw, y1 - fw
    if gx1 - gx0 < 2 or gy1 - gy0 < 2:
        return
    lit = rng.random() < 0.2
    base = np.array((95, 75, 60) if not lit else (120, 190, 220), np.float32) * rng.uniform(0.6, 1.2)
    grad = np.linspace(1.15, 0.7, gy1 - gy0, dtype=np.float32)[:, None, None]
    glass = base[None, None, :] * grad * np.ones((1, gx1 - gx0, 1), np.float32)
    img[gy0:gy1, gx0:gx1] = _clip_u8(glass)
    r = rng.random()
    if r < 0.3:  # blinds: horizontal slats over the top part
        yb = gy0 + int((gy1 - gy0) * rng.uniform(0.2, 0.9))
        col = tuple(int(c) for c in rng.integers(150, 235, 3))
        img[gy0:yb, gx0:gx1] = col
        step = max(2, _px(0.06, ppm))
        img[gy0:yb:step, gx0:gx1] = (np.array(col) * 0.7).astype(np.uint8)
    elif r < 0.5:  # curtains at the sides
        cw = max(1, (gx1 - gx0) // 4)
        col = tuple(int(c) for c in rng.integers(60, 220, 3))
        img[gy0:gy1, gx0 : gx0 + cw] = col
        img[gy0:gy1, gx1 - cw : gx1] = col
    mw = max(1, fw // 2 + 1)
    n_v = style["mullions_v"]
    for k in range(1, n_v + 1):
        xm = gx0 + (gx1 - gx0) * k // (n_v + 1)
        cv2.rectangle(img, (xm - mw // 2, gy0), (xm + mw // 2, gy1 - 1), frame_col, -1)
    if style["transom"]:
        ym = gy0 + (gy1 - gy0) // 3
        cv2.rectangle(img, (gx0, ym - mw // 2), (gx1 - 1, ym + mw // 2), frame_col, -1)
    sill = style["sill_col"]
    sh = max(1, _px(0.12, ppm))
    cv2.rectangle(img, (x0 - fw, y1), (x1 - 1 + fw, min(img.shape[0] - 1, y1 + sh)), sill, -1)
    if style["lintel"]:
        cv2.rectangle(img, (x0 - fw, max(0, y0 - 2 * sh)), (x1 - 1 + fw, y0 - 1), sill, -1)


def facade_texture(rng: np.random.Generator, width_m: float, height_m: float, ppm: float = 20.0) -> np.ndarray:
    """A street facade (BGR): cladding, floors of windows, a ground floor of shops, a cornice."""
    W, H = _px(width_m, ppm), _px(height_m, ppm)
    wall = _WALL_PALETTE[int(rng.integers(len(_WALL_PALETTE)))] * rng.uniform(0.85, 1.1)
    img = np.empty((H, W, 3), np.uint8)
    img[:] = _clip_u8(wall)
    # Cladding / masonry joints: courses of blocks with staggered vertical joints.
    material = int(rng.integers(3))
    joint = _clip_u8(wall * 0.72)
    if material == 0:  # stone / brick-like blocks
        ch, cw = _px(rng.uniform(0.25, 0.45), ppm), _px(rng.uniform(0.5, 0.9), ppm)
        # Each block its own tone (distinctive corners, no repetitive pattern for a tracker).
        rows = np.arange(H) // ch
        cols = (np.arange(W)[None, :] + (cw // 2) * (rows[:, None] % 2)) // cw
        tones = rng.uniform(0.82, 1.12, (rows[-1] + 1, int(cols.max()) + 1)).astype(np.float32)
        img[:] = _clip_u8(wall[None, None, :] * tones[rows[:, None], cols][..., None])
        img[::ch, :] = joint
        img[np.broadcast_to(((np.arange(W)[None, :] + (cw // 2) * (rows[:, None] % 2)) % cw) == 0, (H, W))] = joint
    elif material == 1:  # panels
        ph, pw = _px(rng.uniform(1.0, 1.6), ppm), _px(rng.uniform(1.2, 2.4), ppm)
        img[::ph, :] = joint
        img[:, ::pw] = joint
    img = _add_noise_bgr(img, _noise(rng, H, W, 0.5, 4.0) + _noise(rng, H, W, 6.0, 7.0))
    style = {
        "mullions_v": int(rng.integers(0, 3)),
        "transom": bool(rng.random() < 0.5),
        "lintel": bool(rng.random() < 0.5),
        "sill_col": tuple(int(c) for c in _clip_u8(wall * rng.uniform(1.15, 1.4) + 15)),
    }
    frame_col = tuple(int(c) for c in (rng.integers(200, 250, 3) if rng.random() < 0.6 else rng.integers(20, 90, 3)))
    ground_h = rng.uniform(3.8, 4.6)
    floor_h = rng.uniform(2.9, 3.6)
    win_w = rng.uniform(0.9, 1.8)
    win_h = rng.uniform(1.3, 2.0)
    pitch = win_w + rng.uniform(0.8, 1.8)
    n_win = max(1, int((width_m - 0.8) / pitch))
    margin = (width_m - n_win * pitch) / 2 + (pitch - win_w) / 2
    cornice_h = rng.uniform(0.4, 0.9)
    # Upper floors (y grows downwards: row 0 is the roof line).
    z = ground_h
    while z + floor_h <= height_m - cornice_h + 0.2:
        y_bottom = height_m - (z + 0.9)
        y_top = y_bottom - win_h
        if y_top < cornice_h:
            break
        for k in range(n_win):
            x_l = margin + k * pitch
            if rng.random() < 0.04:
                continue  # a bricked-up window
            _window(
                rng,
                img,
                _px(x_l, ppm),
                _px(y_top, ppm),
                _px(x_l + win_w, ppm),
                _px(y_bottom, ppm),
                frame_col,
                ppm,
                style,
            )
        if rng.random() < 0.25:  # string course between floors
            yb = _px(height_m - z, ppm)
            cv2.rectangle(img, (0, yb - _px(0.15, ppm)), (W - 1, yb), style["sill_col"], -1)
        z += floor_h
    # Cornice with dentils.
    ch = _px(cornice_h, ppm)
    corn = _clip_u8(wall * 0.6)
    img[:ch] = corn
    dent = max(2, _px(0.2, ppm))
    img[ch - dent : ch, :: 2 * dent] = style["sill_col"]
    # Ground floor: shop windows, doors, posters, a fascia sign.
    g0 = _px(height_m - ground_h, ppm)
    fascia = _px(0.7, ppm)
    fascia_col = _POSTER_COLOURS[int(rng.integers(len(_POSTER_COLOURS)))]
    cv2.rectangle(img, (0, g0), (W - 1, g0 + fascia), fascia_col, -1)
    x = _px(rng.uniform(0.3, 1.0), ppm)
    while x < W - _px(1.0, ppm):
        kind = rng.random()
        if kind < 0.3:  # door
            dw = _px(rng.uniform(0.9, 1.6), ppm)
            dh = _px(rng.uniform(2.1, 2.6), ppm)
            x1 = min(W - 1, x + dw)
            cv2.rectangle(img, (x, H - dh), (x1, H - 1), tuple(int(c) for c in rng.integers(20, 120, 3)), -1)
            cv2.rectangle(img, (x, H - dh), (x1, H - 1), frame_col, max(1, _px(0.06, ppm)))
            hx = x + (x1 - x) * 4 // 5
            cv2.circle(img, (hx, H - dh // 2), max(1, _px(0.05, ppm)), (200, 200, 200), -1)
            x = x1 + _px(rng.uniform(0.3, 1.0), ppm)
        elif kind < 0.75:  # shop window with display
            sw = _px(rng.uniform(1.5, 4.0), ppm)
            x1 = min(W - 1, x + sw)
            top = g0 + fascia + _px(0.3, ppm)
            bot = H - _px(0.5, ppm)
            _window(
                rng,
                img,
                x,
                top,
                x1,
                bot,
                frame_col,
                ppm,
                {**style, "mullions_v": int(rng.integers(0, 2)), "lintel": False},
            )
            for _ in range(int(rng.integers(0, 3))):  # goods / stickers in the window
                px0 = int(rng.integers(x, max(x + 1, x1 - 4)))
                py0 = int(rng.integers(top, max(top + 1, bot - 4)))
                s = _px(rng.uniform(0.2, 0.5), ppm)
                cv2.rectangle(
                    img,
                    (px0, py0),
                    (min(x1 - 1, px0 + s), min(bot - 1, py0 + s)),
                    _POSTER_COLOURS[int(rng.integers(len(_POSTER_COLOURS)))],
                    -1,
                )
            x = x1 + _px(rng.uniform(0.3, 0.8), ppm)
        else:  # poster on the wall
            pw = _px(rng.uniform(0.6, 1.4), ppm)
            ph = _px(rng.uniform(0.8, 1.6), ppm)
            y0 = H - _px(rng.uniform(1.0, 1.4), ppm) - ph
            _poster(rng, img, x, max(g0 + fascia + 1, y0), min(W - 1, x + pw), max(g0 + fascia + 8, y0 + ph))
            x += pw + _px(rng.uniform(0.3, 0.8), ppm)
    # Fascia lettering.
    text = _random_text(rng, int(rng.integers(4, 10)))
    scale = fascia / 30.0
    cv2.putText(
        img,
        text,
        (_px(rng.uniform(0.5, 2.0), ppm), g0 + fascia - max(2, fascia // 5)),
        _FONTS[int(rng.integers(4))],
        scale,
        (240, 240, 240),
        max(1, int(scale * 1.6)),
        cv2.LINE_AA,
    )
    # Drain pipe and grime.
    if rng.random() < 0.5:
        xp = int(rng.integers(0, W))
        cv2.rectangle(img, (xp, 0), (min(W - 1, xp + _px(0.12, ppm)), H - 1), (70, 70, 75), -1)
    grime = np.linspace(0.0, -12.0, H, dtype=np.float32)[:, None]
    return _clip_u8(img.astype(np.float32) + grime[..., None] * (rng.random() < 0.5))


def side_wall_texture(rng: np.random.Generator, width_m: float, height_m: float, ppm: float = 10.0) -> np.ndarray:
    """A plainer wall for building sides and backs: fewer, smaller windows, a cornice."""
    W, H = _px(width_m, ppm), _px(height_m, ppm)
    wall = _WALL_PALETTE[int(rng.integers(len(_WALL_PALETTE)))] * rng.uniform(0.8, 1.0)
    img = np.empty((H, W, 3), np.uint8)
    img[:] = _clip_u8(wall)
    img = _add_noise_bgr(img, _noise(rng, H, W, 5.0, 8.0) + _noise(rng, H, W, 0.5, 3.0))
    style = {
        "mullions_v": 1,
        "transom": False,
        "lintel": False,
        "sill_col": tuple(int(c) for c in _clip_u8(wall * 1.3)),
    }
    frame_col = (210, 210, 210)
    pitch = rng.uniform(3.0, 5.0)
    floor_h = rng.uniform(3.0, 3.5)
    z = 3.5
    while z + floor_h < height_m:
        y_top = height_m - (z + 2.1)
        for x_l in np.arange(rng.uniform(0.5, 2.0), width_m - 1.0, pitch):
            if rng.random() < 0.6:
                _window(
                    rng,
                    img,
                    _px(x_l, ppm),
                    _px(y_top, ppm),
                    _px(x_l + 0.9, ppm),
                    _px(y_top + 1.2, ppm),
                    frame_col,
                    ppm,
                    style,
                )
        z += floor_h
    img[: _px(0.5, ppm)] = _clip_u8(wall * 0.6)
    return img


def blank_texture(rng: np.random.Generator) -> np.ndarray:
    """A texture-less wall: an 8x8 flat tone with a barely visible smooth gradient."""
    tone = rng.uniform(130.0, 185.0)
    tint = rng.uniform(0.95, 1.05, 3).astype(np.float32)
    g = np.linspace(-3.0, 3.0, 8, dtype=np.float32)[:, None]
    img = (tone + g)[..., None] * tint[None, None, :] * np.ones((8, 8, 1), np.float32)
    return _clip_u8(img)


def _asphalt(rng: np.random.Generator, H: int, W: int, ppm: float, base: float, contrast: float = 1.0) -> np.ndarray:
    # Grain at a few centimetres (trackable close up) rather than single-texel speckle, whose
    # corners do not survive the strong scale change of the road just ahead of the camera.
    n = (
        _noise(rng, H, W, 0.5, 2.5 * contrast)
        + _noise(rng, H, W, 0.05 * ppm, 6.0 * contrast)
        + _noise(rng, H, W, 0.25 * ppm, 5.0 * contrast)
        + _noise(rng, H, W, 1.0 * ppm, 5.0 * contrast)
    )
    return np.full((H, W), base, np.float32) + n


def _grey_to_bgr(img: np.ndarray, tint=(1.0, 1.0, 1.0)) -> np.ndarray:
    return _clip_u8(img[..., None] * np.asarray(tint, np.float32)[None, None, :])


def road_texture(
    rng: np.random.Generator,
    length_m: float,
    width_m: float,
    ppm: float = 40.0,
    markings: bool = True,
    blank: bool = False,
) -> np.ndarray:
    """A piece of road: x along the street, y across it (y = 0 is the left kerb looking along +x).

    Markings: a double centre line, dashed lane lines (3 m dash per piece), edge lines, a few
    repair patches, cracks and sometimes a manhole. ``blank`` gives freshly laid, almost
    featureless asphalt with no markings (for texture-less zones).
    """
    W, H = _px(length_m, ppm), _px(width_m, ppm)
    if blank:
        g = np.full((H, W), 85.0, np.float32) + np.linspace(-2, 2, W, dtype=np.float32)[None, :]
        return _grey_to_bgr(g, (1.0, 1.0, 1.02))
    img = _asphalt(rng, H, W, ppm, 86.0)
    for _ in range(int(rng.integers(0, 3))):  # repair patch
        pw, ph = _px(rng.uniform(0.8, 3.0), ppm), _px(rng.uniform(0.6, 2.0), ppm)
        x0, y0 = int(rng.integers(0, max(1, W - pw))), int(rng.integers(0, max(1, H - ph)))
        img[y0 : y0 + ph, x0 : x0 + pw] += rng.uniform(-18, -8)
    u8 = _clip_u8(img)
    for _ in range(int(rng.integers(0, 2))):  # cracks
        pts = [(int(rng.integers(0, W)), int(rng.integers(0, H)))]
        for _ in range(4):
            pts.append(
                (
                    pts[-1][0] + int(rng.integers(-ppm, ppm)),
                    pts[-1][1] + int(rng.integers(-ppm // 2, ppm // 2)),
                )
            )
        cv2.polylines(u8, [np.array(pts, np.int32)], False, 55, max(2, _px(0.05, ppm)), cv2.LINE_AA)
    if rng.random() < 0.3:
        c = (int(rng.integers(W // 5, 4 * W // 5)), int(rng.integers(H // 5, 4 * H // 5)))
        r = _px(0.35, ppm)
        cv2.circle(u8, c, r, 60, -1)
        cv2.circle(u8, c, r, 120, max(1, _px(0.04, ppm)))
        for k in range(-2, 3):
            cv2.line(u8, (c[0] - r + 3, c[1] + k * r // 3), (c[0] + r - 3, c[1] + k * r // 3), 110, 1)
    out = cv2.cvtColor(u8, cv2.COLOR_GRAY2BGR)
    if markings:
        lw = _px(0.15, ppm)
        white, yellow = (215, 220, 220), (40, 180, 215)
        mid = H // 2
        cv2.rectangle(out, (0, mid - 2 * lw), (W - 1, mid - lw), yellow, -1)
        cv2.rectangle(out, (0, mid + lw), (W - 1, mid + 2 * lw), yellow, -1)
        for y_m in (0.35, width_m - 0.35):
            y = _px(y_m, ppm)
            cv2.rectangle(out, (0, y - lw // 2), (W - 1, y + lw // 2), white, -1)
        dash = _px(3.0, ppm)
        x0 = 0  # regular dashes: one 3 m dash at the start of every piece
        for y_m in (width_m / 4, 3 * width_m / 4):
            y = _px(y_m, ppm)
            cv2.rectangle(out, (x0, y - lw // 2), (min(W - 1, x0 + dash), y + lw // 2), white, -1)
    return out


def intersection_texture(rng: np.random.Generator, size_m: float, ppm: float = 40.0) -> np.ndarray:
    """An intersection square: asphalt with zebra crossings along its four sides."""
    S = _px(size_m, ppm)
    out = cv2.cvtColor(_clip_u8(_asphalt(rng, S, S, ppm, 86.0)), cv2.COLOR_GRAY2BGR)
    stripe, gap, depth = _px(0.5, ppm), _px(0.6, ppm), _px(2.5, ppm)
    white = (215, 220, 220)
    for a in range(_px(1.0, ppm), S - _px(1.0, ppm) - stripe, stripe + gap):
        cv2.rectangle(out, (a, 0), (a + stripe, depth), white, -1)
        cv2.rectangle(out, (a, S - 1 - depth), (a + stripe, S - 1), white, -1)
        cv2.rectangle(out, (0, a), (depth, a + stripe), white, -1)
        cv2.rectangle(out, (S - 1 - depth, a), (S - 1, a + stripe), white, -1)
    return out


def pavement_texture(
    rng: np.random.Generator, length_m: float, width_m: float, ppm: float = 40.0, blank: bool = False
) -> np.ndarray:
    """A pavement strip: x along the kerb, y away from it (y = 0 at the kerb stone)."""
    W, H = _px(length_m, ppm), _px(width_m, ppm)
    if blank:
        return _grey_to_bgr(np.full((H, W), 150.0, np.float32), (1.0, 1.0, 1.02))
    img = (
        np.full((H, W), rng.uniform(140.0, 170.0), np.float32)
        + _noise(rng, H, W, 0.5, 5.0)
        + _noise(rng, H, W, 0.1 * ppm, 6.0)
    )
    slab = rng.uniform(0.4, 0.8)
    sp = _px(slab, ppm)
    # Per-slab tone variation.
    ny, nx = H // sp + 1, W // sp + 1
    tones = rng.uniform(-22, 22, (ny, nx)).astype(np.float32)
    img += np.repeat(np.repeat(tones, sp, 0), sp, 1)[:H, :W]
    img[::sp, :] -= 25
    img[:, ::sp] -= 25
    kerb = _px(0.25, ppm)
    img[:kerb] = 185 + _noise(rng, kerb, W, 0.5, 4.0)
    img[kerb : kerb + max(1, _px(0.03, ppm))] = 70
    img[:kerb, :: _px(1.0, ppm)] = 100
    return _grey_to_bgr(img, (1.0, 1.0, 1.03))


def courtyard_texture(rng: np.random.Generator, size_m: float, ppm: float = 8.0) -> np.ndarray:
    """Block interior seen through gaps between buildings: patchy grass and gravel."""
    S = _px(size_m, ppm)
    g = _noise(rng, S, S, 3.0 * ppm, 1.0)
    base = np.where(g[..., None] > 0, np.array((60, 120, 90), np.float32), np.array((120, 135, 140), np.float32))
    img = base + (_noise(rng, S, S, 0.5, 10.0) + _noise(rng, S, S, 0.3 * ppm, 8.0))[..., None]
    return _clip_u8(img)


def underpass_texture(rng: np.random.Generator, width_m: float, height_m: float, ppm: float = 4.0) -> np.ndarray:
    """Dark, nearly uniform concrete for the inside of an underpass."""
    W, H = _px(width_m, ppm), _px(height_m, ppm)
    img = np.full((H, W), rng.uniform(16.0, 24.0), np.float32) + _noise(rng, H, W, 3.0 * ppm, 1.5)
    return _grey_to_bgr(img)
