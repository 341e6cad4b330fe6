"""The viser scene and control panel of the viewer, and the thread that keeps them current.

Growing trajectories are drawn in *frozen chunks* (``ChunkedPolyline`` & co.): a chunk of
``CHUNK_SEGMENTS`` segments is sent once and never again; only the short tail chunk is re-sent
on each update, so the message size stays the same on a one-hour log. The updater runs at
``UPDATE_HZ`` and reads the shared state under its lock, then talks to viser outside it.
All controls call ``ReplaySession`` methods, exactly like the API.
"""

from __future__ import annotations

import html
import io
import itertools
import logging
import math
import threading
import time
import warnings
from dataclasses import dataclass

import cv2
import numpy as np
import viser

from gvio.app.errors import UserError
from gvio.app.viewer.exports import FORMATS, TRAJECTORIES, export_trajectory
from gvio.app.viewer.state import MODE_CODES, MODE_STYLE, GatingParams, mode_rgb, wxyz_from_R
from gvio.estimator.types import NS_PER_S, FusionMode

log = logging.getLogger(__name__)
# A tab that closes between our look at the client list and the send: nothing to deliver, no harm.
warnings.filterwarnings("ignore", message=r"Queued a \w+ on a closed connection", category=UserWarning)

UPDATE_HZ = 15.0
CHUNK_SEGMENTS = 200
CHUNK_POINTS = 200
CHUNK_ELLIPSES = 12
ELLIPSE_SIDES = 16
IMAGE_HZ = 5.0
PLOT_PERIOD_S = 1.0
FIGURES_PERIOD_S = 0.25
PLOT_MAX_POINTS = 1500
CHI2_PLOT_FIXES = 600
GT_MIN_SPACING_M = 0.25

RGB_GT = (60, 60, 60)
RGB_FIX_TRACK = (175, 175, 195)  # the log's raw GNSS fixes, drawn at open when there is no ground truth
RGB_LOCAL = (150, 70, 200)
RGB_REFUSED = (220, 0, 160)
RGB_PREVIEW = (130, 170, 235)  # the whole run from the odometry cache, under the replay
PREVIEW_HZ = 2.0  # the whole run's pale line grows at most this often while it is computed
RGB_ACCEPTED = (0, 190, 200)
RGB_REJECTED = (230, 25, 75)
RGB_CUT = (160, 160, 160)
ELLIPSE_SCALE = 1.0  # 1-sigma horizontal covariance ellipse (39 % in 2-D)

# The camera at open: from the south, this far above the horizon; the viewport's assumed aspect
# (the real one is the browser's) and the share of its width left free by the control panel.
VIEW_ELEVATION_DEG = 65.0
VIEW_FOV_RAD = math.radians(50.0)  # vertical; narrower than three.js' 75 deg: less distortion
VIEW_ASPECT = 1.6
VIEW_FREE_WIDTH = 0.74
SPEEDS = {"0.25x": 0.25, "0.5x": 0.5, "1x": 1.0, "2x": 2.0, "4x": 4.0, "8x": 8.0, "16x": 16.0, "max": math.inf}


def _speed_label(speed: float) -> str:
    for k, v in SPEEDS.items():
        if v == speed:
            return k
    return f"{speed:g}x"


# ----------------------------------------------------------------------------------------------
# Frozen-chunk primitives
# ----------------------------------------------------------------------------------------------
class _FrozenChunks:
    """Scene handles of a growing item: frozen chunks (sent once) and one live tail."""

    def __init__(self, scene, name: str) -> None:
        self.scene, self.name = scene, name
        self._frozen: list = []
        self._tail: object | None = None
        self._dirty = False
        self.visible = True

    def _reset_points(self) -> None:
        """Empty the not-yet-frozen points and colours (the polyline and point cloud buffers)."""
        self._pts = np.zeros((0, 3), dtype=np.float32)
        self._rgb = np.zeros((0, 3), dtype=np.uint8)

    def _handles(self) -> list:
        return self._frozen + ([self._tail] if self._tail is not None else [])

    def set_visible(self, visible: bool) -> None:
        self.visible = visible
        for h in self._handles():
            h.visible = visible

    def _remove_handles(self) -> None:
        for h in self._handles():
            h.remove()
        self._frozen, self._tail = [], None


class ChunkedPolyline(_FrozenChunks):
    """A growing polyline sent as frozen chunks of ``chunk`` segments plus one live tail."""

    def __init__(self, scene, name: str, thickness: float = 3.0, chunk: int = CHUNK_SEGMENTS) -> None:
        super().__init__(scene, name)
        self.thickness, self.chunk = thickness, chunk
        self._reset_points()

    def extend(self, p: np.ndarray, rgb: np.ndarray) -> None:
        """Append points (N, 3) with the colour (N, 3) of the segment ending at each point."""
        if len(p) == 0:
            return
        self._pts = np.concatenate([self._pts, np.asarray(p, np.float32)])
        self._rgb = np.concatenate([self._rgb, np.asarray(rgb, np.uint8).reshape(-1, 3)])
        while len(self._pts) > self.chunk + 1:
            seg, col = self._segments(self._pts[: self.chunk + 1], self._rgb[: self.chunk + 1])
            self._frozen.append(
                self.scene.add_line_segments(
                    f"{self.name}/c{len(self._frozen)}",
                    seg,
                    col,
                    thickness=self.thickness,
                    thickness_units="screen",
                    visible=self.visible,
                )
            )
            self._pts, self._rgb = self._pts[self.chunk :], self._rgb[self.chunk :]
        self._dirty = True

    @staticmethod
    def _segments(p: np.ndarray, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        seg = np.stack([p[:-1], p[1:]], axis=1)
        col = np.repeat(rgb[1:, None, :], 2, axis=1)
        return seg, col

    def flush(self) -> None:
        """Send the tail if it changed (the only part ever re-sent)."""
        if not self._dirty or len(self._pts) < 2:
            return
        seg, col = self._segments(self._pts, self._rgb)
        if self._tail is None:
            self._tail = self.scene.add_line_segments(
                f"{self.name}/tail", seg, col, thickness=self.thickness, thickness_units="screen", visible=self.visible
            )
        else:
            self._tail.points = seg
            self._tail.colors = col
        self._dirty = False

    def clear(self) -> None:
        self._remove_handles()
        self._reset_points()

    @property
    def n_frozen(self) -> int:
        return len(self._frozen)


class ChunkedPoints(_FrozenChunks):
    """A growing point cloud in frozen chunks."""

    def __init__(self, scene, name: str, point_size: float = 0.8, chunk: int = CHUNK_POINTS) -> None:
        super().__init__(scene, name)
        self.point_size, self.chunk = point_size, chunk
        self._reset_points()

    def _add(self, name, p, c):
        return self.scene.add_point_cloud(
            name, p, c, point_size=self.point_size, point_shape="circle", precision="float32", point_shading="flat"
        )

    def extend(self, p: np.ndarray, rgb: np.ndarray) -> None:
        if len(p) == 0:
            return
        self._pts = np.concatenate([self._pts, np.asarray(p, np.float32)])
        self._rgb = np.concatenate([self._rgb, np.asarray(rgb, np.uint8).reshape(-1, 3)])
        while len(self._pts) >= self.chunk:
            self._frozen.append(
                self._add(f"{self.name}/c{len(self._frozen)}", self._pts[: self.chunk], self._rgb[: self.chunk])
            )
            self._pts, self._rgb = self._pts[self.chunk :], self._rgb[self.chunk :]
            if self._tail is not None and len(self._pts) == 0:
                self._tail.remove()
                self._tail = None
        self._dirty = True

    def flush(self) -> None:
        if not self._dirty or len(self._pts) == 0:
            return
        if self._tail is None:
            self._tail = self._add(f"{self.name}/tail", self._pts, self._rgb)
        else:
            self._tail.points = self._pts
            self._tail.colors = self._rgb
        self._dirty = False

    def clear(self) -> None:
        self._remove_handles()
        self._reset_points()


class ChunkedSegments(_FrozenChunks):
    """Growing independent segments (covariance ellipses) in frozen chunks of whole items."""

    def __init__(self, scene, name: str, per_chunk: int = CHUNK_ELLIPSES, thickness: float = 1.5) -> None:
        super().__init__(scene, name)
        self.per_chunk, self.thickness = per_chunk, thickness
        self._items: list[tuple[np.ndarray, np.ndarray]] = []

    def _add(self, name, items):
        seg = np.concatenate([s for s, _ in items]).astype(np.float32)
        col = np.concatenate([c for _, c in items]).astype(np.uint8)
        return self.scene.add_line_segments(
            name, seg, col, thickness=self.thickness, thickness_units="screen", visible=self.visible
        )

    def extend(self, items: list[tuple[np.ndarray, np.ndarray]]) -> None:
        if not items:
            return
        self._items.extend(items)
        while len(self._items) >= self.per_chunk:
            self._frozen.append(self._add(f"{self.name}/c{len(self._frozen)}", self._items[: self.per_chunk]))
            self._items = self._items[self.per_chunk :]
            if self._tail is not None and not self._items:
                self._tail.remove()
                self._tail = None
        self._dirty = True

    def flush(self) -> None:
        if not self._dirty or not self._items:
            return
        seg = np.concatenate([s for s, _ in self._items]).astype(np.float32)
        col = np.concatenate([c for _, c in self._items]).astype(np.uint8)
        if self._tail is None:
            self._tail = self.scene.add_line_segments(
                f"{self.name}/tail", seg, col, thickness=self.thickness, thickness_units="screen", visible=self.visible
            )
        else:
            self._tail.points = seg
            self._tail.colors = col
        self._dirty = False

    def clear(self) -> None:
        self._remove_handles()
        self._items = []


_RING_ANGLES = np.linspace(0, 2 * np.pi, ELLIPSE_SIDES + 1)
_RING_COS, _RING_SIN = np.cos(_RING_ANGLES), np.sin(_RING_ANGLES)  # the unit circle, computed once


def ellipse_segments(center: np.ndarray, cov_enu_m2: np.ndarray, rgb) -> tuple[np.ndarray, np.ndarray] | None:
    """1-sigma horizontal covariance ellipse plus a +-1 sigma vertical bar, as segments."""
    c2 = np.asarray(cov_enu_m2, float)[:2, :2]
    if not np.all(np.isfinite(c2)) or not np.all(np.isfinite(center)):
        return None
    w, V = np.linalg.eigh(0.5 * (c2 + c2.T))
    w = np.sqrt(np.clip(w, 0.0, None)) * ELLIPSE_SCALE
    xy = (V @ (np.stack([_RING_COS * w[0], _RING_SIN * w[1]]))).T
    ring = np.column_stack([xy + center[:2], np.full(len(_RING_COS), center[2])])
    seg = np.stack([ring[:-1], ring[1:]], axis=1)
    su = math.sqrt(max(float(cov_enu_m2[2, 2]), 0.0)) if np.isfinite(cov_enu_m2[2, 2]) else 0.0
    if su > 0:
        seg = np.concatenate([seg, [[center - [0, 0, su], center + [0, 0, su]]]])
    col = np.tile(np.asarray(rgb, np.uint8), (len(seg), 2, 1))
    return seg, col


def _decimate_path(p: np.ndarray, min_spacing: float) -> np.ndarray:
    """Indices of a polyline keeping points at least ``min_spacing`` apart (and the last)."""
    if len(p) == 0:
        return np.zeros(0, dtype=int)
    keep = [0]
    last = p[0]
    for i in range(1, len(p)):
        if np.linalg.norm(p[i] - last) >= min_spacing:
            keep.append(i)
            last = p[i]
    if keep[-1] != len(p) - 1:
        keep.append(len(p) - 1)
    return np.asarray(keep)


def _downsample_max(x: np.ndarray, y: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """At most ~n points, keeping each bin's maximum (error peaks stay visible)."""
    if len(x) <= n:
        return x, y
    edges = np.linspace(0, len(x), n + 1).astype(int)
    idx = [
        a + int(np.nanargmax(y[a:b])) if np.any(np.isfinite(y[a:b])) else a
        for a, b in itertools.pairwise(edges)
        if b > a
    ]
    return x[idx], y[idx]


# ----------------------------------------------------------------------------------------------
# Camera
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraView:
    """A camera pose in the ENU scene: where it is, what it looks at, its far clipping plane."""

    position: np.ndarray
    look_at: np.ndarray
    far_m: float


def drive_extent_points(data) -> tuple[np.ndarray, str]:
    """The ENU points whose extent the camera frames at open, known before the replay starts:
    the ground truth, else the log's GNSS fixes (without the 1 % wildest at either end of each
    axis), else the log's first odometry poses (in the
    odometry frame: close to ENU at the start only); (N x 3, what they are)."""
    gt = data.ground_truth
    if len(gt):
        return np.asarray(gt.p_enu_m, float).reshape(-1, 3), "ground truth"
    fixes = getattr(data, "fixes", None) or []
    if fixes and data.enu_origin_lla is not None:
        p = np.array([data.fix_enu(f) for f in fixes], float).reshape(-1, 3)
        p = p[np.all(np.isfinite(p), axis=1)]
        if len(p) >= 20:  # a few wild fixes (multipath) must not set the frame
            lo, hi = np.percentile(p, 1, axis=0), np.percentile(p, 99, axis=0)
            pad = 0.1 * (hi - lo)
            p = p[np.all((p >= lo - pad) & (p <= hi + pad), axis=1)]
        if len(p):
            return p, "GNSS fixes"
    p = np.array([o.T_odom_body[:3, 3] for o in data.odometry[:2000]], float).reshape(-1, 3)
    return p[np.all(np.isfinite(p), axis=1)], "first odometry poses"


def project_ndc(points: np.ndarray, position: np.ndarray, look_at: np.ndarray, fov_vertical_rad: float, aspect: float):
    """Normalised device coordinates (x right, y up, both -1..1 across the viewport) of
    ``points`` seen by a z-up pinhole camera at ``position`` looking at ``look_at``; and depths."""
    f = np.asarray(look_at, float) - np.asarray(position, float)
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    q = np.asarray(points, float).reshape(-1, 3) - position
    depth = q @ f
    tan_v = math.tan(fov_vertical_rad / 2)
    return np.column_stack([(q @ r) / depth / (tan_v * aspect), (q @ u) / depth / tan_v]), depth


def frame_points(
    points_enu: np.ndarray,
    fov_vertical_rad: float = VIEW_FOV_RAD,
    aspect: float = VIEW_ASPECT,
    free_width_fraction: float = VIEW_FREE_WIDTH,
    elevation_deg: float = VIEW_ELEVATION_DEG,
    fill: float = 0.85,
    min_extent_m: float = 20.0,
) -> CameraView:
    """A camera from the south, ``elevation_deg`` above the horizon, that shows the horizontal
    bounding box of ``points_enu`` whole, in perspective, centred in the left
    ``free_width_fraction`` of a viewport of ``aspect`` (the control panel covers the rest) and
    filling ``fill`` of that part in its limiting direction."""
    p = np.asarray(points_enu, float).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) == 0:
        p = np.zeros((1, 3))
    lo, hi = p.min(0), p.max(0)
    centre = (lo + hi) / 2
    half = np.maximum((hi - lo)[:2], min_extent_m) / 2
    corners = np.array(
        [
            [centre[0] + sx * half[0], centre[1] + sy * half[1], z]
            for sx in (-1, 1)
            for sy in (-1, 1)
            for z in (lo[2], hi[2])
        ]
    )
    e = math.radians(elevation_deg)
    back = np.array([0.0, -math.cos(e), math.sin(e)])  # from the target towards the camera
    want_x = (-1.0, -1.0 + 2.0 * free_width_fraction)
    want_y = (-1.0, 0.9)  # the mode badge covers the top
    mid_x, mid_y = sum(want_x) / 2, sum(want_y) / 2
    tan_v = math.tan(fov_vertical_rad / 2)
    d = float(np.hypot(*half)) / tan_v
    target = centre.copy()
    for _ in range(40):  # fixed point: scale the distance, shift the target; converges in ~10
        ndc, depth = project_ndc(corners, target + d * back, target, fov_vertical_rad, aspect)
        if np.any(depth <= 0):
            d *= 2.0
            continue
        (x0, y0), (x1, y1) = ndc.min(0), ndc.max(0)
        size = max((x1 - x0) / (want_x[1] - want_x[0]), (y1 - y0) / (want_y[1] - want_y[0])) / fill
        dx, dy = (x0 + x1) / 2 - mid_x, (y0 + y1) / 2 - mid_y
        if abs(size - 1.0) < 1e-3 and abs(dx) < 1e-3 and abs(dy) < 1e-3:
            break
        # Move the target so the box's centre moves towards the middle of the free part (screen x
        # is east; screen y is north on the ground, foreshortened by sin(elevation)), then rescale.
        target = target + np.array([dx * d * tan_v * aspect, dy * d * tan_v / math.sin(e), 0.0])
        d *= size
    return CameraView(target + d * back, target, far_m=max(1000.0, 4.0 * (d + 2 * float(half.max()))))


def chase_offset(current_offset: np.ndarray, extent_m: float) -> np.ndarray:
    """Camera offset from the vehicle when following starts: the current viewing direction
    (kept at least 20 deg above the horizon), at a distance that shows the vehicle and its
    surroundings (a third of the drive's extent, 40..200 m)."""
    o = np.asarray(current_offset, float)
    n = float(np.linalg.norm(o))
    u = o / n if math.isfinite(n) and n > 1e-6 else np.array([0.0, -0.57, 0.82])
    if u[2] < math.sin(math.radians(20.0)):
        h = np.hypot(u[0], u[1])
        u = np.array([u[0] / h, u[1] / h, 0.0]) if h > 1e-6 else np.array([0.0, -1.0, 0.0])
        u = u * math.cos(math.radians(20.0)) + np.array([0.0, 0.0, math.sin(math.radians(20.0))])
    return u * float(np.clip(extent_m / 3.0, 40.0, 200.0))


def _camera_known(cam) -> bool:
    """Whether the browser has reported this client's camera yet (viser asserts otherwise)."""
    try:
        return cam.update_timestamp > 0
    except AssertionError:
        return False


def _place_camera(client, position: np.ndarray, look_at: np.ndarray) -> None:
    """Moves a client's camera; the position first, since viser's position setter translates
    the look-at point with it."""
    with client.atomic():
        client.camera.position = tuple(float(x) for x in position)
        client.camera.look_at = tuple(float(x) for x in look_at)


class _Chase:
    """One client's following camera: its offset from the vehicle, and the poses we sent.

    The browser reports its camera back with a delay, sometimes with our position applied and
    our look-at not yet: taking such a report for the user's view would add the vehicle's
    motion to the offset at every update (the camera slowly swings round). A report made of
    poses we sent is ours; anything else is the user orbiting or zooming."""

    def __init__(self, offset: np.ndarray) -> None:
        self.offset = np.asarray(offset, float)
        self._positions: list[np.ndarray] = []
        self._targets: list[np.ndarray] = []

    def sent(self, position: np.ndarray, look_at: np.ndarray, keep: int = 30) -> None:
        self._positions = [*self._positions[-(keep - 1) :], np.asarray(position, float)]
        self._targets = [*self._targets[-(keep - 1) :], np.asarray(look_at, float)]

    def adopt_user_view(self, position: np.ndarray, look_at: np.ndarray, tol_m: float = 1e-3) -> None:
        def ours(x, sent):
            return any(np.linalg.norm(x - s) < tol_m for s in sent)

        if not self._positions or (ours(position, self._positions) and ours(look_at, self._targets)):
            return
        offset = position - look_at
        if np.all(np.isfinite(offset)) and np.linalg.norm(offset) > 1.0:
            self.offset = offset


# ----------------------------------------------------------------------------------------------
# HTML snippets
# ----------------------------------------------------------------------------------------------
def badge_html(mode: FusionMode, reason: str, gnss_cut: bool) -> str:
    """The mode badge: pinned at the top centre of the window (outside the scrolling panel)."""
    label, colour = MODE_STYLE[FusionMode(mode)]
    cut = (
        (
            '<span class="gvio-cut" style="margin-left:10px;padding:2px 8px;border-radius:6px;background:#222;'
            'color:#fff;font-size:14px;vertical-align:middle">GNSS CUT</span>'
        )
        if gnss_cut
        else ""
    )
    return (
        '<div id="gvio-badge-overlay" style="position:fixed;top:14px;left:50%;transform:translateX(-50%);'
        'z-index:1000;text-align:center;pointer-events:none;max-width:60vw">'
        f'<div><div id="gvio-mode-badge" class="gvio-badge" data-mode="{mode.value}" '
        f'style="display:inline-block;background:{colour};color:#fff;font:700 30px/1.15 system-ui,sans-serif;'
        f'padding:10px 28px;border-radius:12px;letter-spacing:.5px;box-shadow:0 3px 10px rgba(0,0,0,.3)">'
        f'<span id="gvio-mode-label">{html.escape(label)}</span>{cut}</div></div>'
        '<div style="margin-top:4px"><span id="gvio-mode-reason" style="font:500 13px/1.3 system-ui,sans-serif;'
        'color:#222;background:rgba(255,255,255,.85);border-radius:6px;padding:2px 8px">'
        f"{html.escape(reason or 'waiting for the first mode change')}</span></div></div>"
    )


def timeline_html(
    changes: list[tuple[int, FusionMode]],
    start_ns: int,
    now_ns: int,
    end_ns: int,
    outages: list[tuple[int, int | None]],
) -> str:
    """A bar over the log so far, one coloured stretch per mode, outages marked beneath."""
    span = max(now_ns - start_ns, 1)
    parts = []
    pts = [(max(t, start_ns), m) for t, m in changes] or [(start_ns, FusionMode.INITIALIZING)]
    if pts[0][0] > start_ns:
        pts.insert(0, (start_ns, FusionMode.INITIALIZING))
    for i, (t, m) in enumerate(pts):
        t1 = pts[i + 1][0] if i + 1 < len(pts) else now_ns
        w = 100.0 * max(t1 - t, 0) / span
        if w <= 0:
            continue
        parts.append(
            f'<span title="{MODE_STYLE[m][0]} from {(t - start_ns) / NS_PER_S:.1f} s" '
            f'style="display:inline-block;height:100%;width:{w:.3f}%;background:{MODE_STYLE[m][1]}"></span>'
        )
    cuts = []
    for a, b in outages:
        a2, b2 = max(a, start_ns), min(b if b is not None else now_ns, now_ns)
        if b2 > a2:
            cuts.append(
                f'<span style="position:absolute;left:{100 * (a2 - start_ns) / span:.3f}%;'
                f'width:{100 * (b2 - a2) / span:.3f}%;height:100%;background:#333"></span>'
            )
    legend = " ".join(f'<span style="color:{c}">&#9632;</span>{html.escape(lbl)}' for lbl, c in MODE_STYLE.values())
    return (
        '<div style="font-size:12px">Mode timeline (0 .. '
        f"{(now_ns - start_ns) / NS_PER_S:.1f} s of {(end_ns - start_ns) / NS_PER_S:.1f} s)</div>"
        f'<div id="gvio-timeline" style="height:14px;width:100%;background:#eee;border-radius:3px;overflow:hidden;'
        f'white-space:nowrap;font-size:0">{"".join(parts)}</div>'
        f'<div style="position:relative;height:4px;width:100%;margin-top:1px">{"".join(cuts)}</div>'
        f'<div style="font-size:11px;margin-top:2px">{legend} <span style="color:#333">&#9644;</span>GNSS cut</div>'
    )


def _fmt(v, unit: str = "", digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "&ndash;"
    return f"{v:.{digits}f}{unit}"


def figures_html(s: dict) -> str:
    f = s["figures"]
    rate = f["gnss_available_rate"]
    rows = [
        ("Global error now / RMSE", f"{_fmt(f['global_error_now_m'], ' m')} / <b>{_fmt(f['global_rmse_m'], ' m')}</b>"),
        ("Local error now / RMSE", f"{_fmt(f['local_error_now_m'], ' m')} / <b>{_fmt(f['local_rmse_m'], ' m')}</b>"),
        (
            "GNSS available rate",
            (
                f"{_fmt(None if rate is None or not math.isfinite(rate) else 100 * rate, ' %', 1)} "
                f"({f['fixes_accepted']}/{f['fixes_received']}, {f['fixes_cut']} cut)"
            ),
        ),
        ("VIO collapses", str(f["vio_collapses"])),
        ("Real-time factor", _fmt(f["real_time_factor"], "x", 2)),
        ("Distance", _fmt(f["distance_m"], " m", 0)),
    ]
    rows += calibration_rows(s.get("gnss_calibration"))
    body = "".join(
        f'<tr><td style="color:#555;padding-right:6px">{k}</td><td style="text-align:right">{v}</td></tr>'
        for k, v in rows
    )
    return f'<table id="gvio-figures" style="width:100%;font-size:12.5px;border-collapse:collapse">{body}</table>'


def calibration_rows(c: dict | None) -> list[tuple[str, str]]:
    """Figure rows of the online GNSS calibration (estimate +- std; grey while not yet trustworthy)."""
    if not c:
        return []

    def shade(txt: str, ok: bool) -> str:
        return txt if ok else f'<span style="color:#999" title="not yet trustworthy">{txt} ?</span>'

    rows = []
    if c.get("estimating_time_offset") and c.get("time_offset_s") is not None:
        sd = c.get("time_offset_sigma_s")
        rows.append(
            (
                "GNSS time offset",
                shade(
                    f"{1e3 * c['time_offset_s']:.1f} &plusmn; {_fmt(None if sd is None else 1e3 * sd, ' ms', 1)}",
                    bool(c.get("time_offset_trusted")),
                ),
            )
        )
    if c.get("estimating_lever_arm") and c.get("lever_arm_m"):
        L = " ".join(_fmt(v, "", 2) for v in c["lever_arm_m"])
        sl = " ".join(_fmt(v, "", 2) for v in (c.get("lever_arm_sigma_m") or []))
        rows.append(("GNSS lever arm (m)", shade(f"{L} &plusmn; {sl}", bool(c.get("lever_arm_trusted")))))
    if c.get("estimating_odom_scale") and c.get("odom_scale") is not None:
        rows.append(("Odometry scale", f"{c['odom_scale']:.4f} &plusmn; {_fmt(c.get('odom_scale_sigma'), '', 4)}"))
    if c.get("note"):
        rows.append(("", f'<span style="color:#777;font-size:11px">{html.escape(c["note"])}</span>'))
    return rows


def status_html(s: dict) -> str:
    state = "finished" if s["finished"] else ("playing" if s["playing"] else "paused")
    speed = "max" if not math.isfinite(s["speed"]) else f"{s['speed']:g}x"
    return (
        f'<div id="gvio-status" style="font-size:12.5px;padding:0 8px">'
        f"<b>{html.escape(s['log'])}</b><br>t = <b>{s['t_s']:.1f}</b> / {s['duration_s']:.1f} s &middot; "
        f"{state} &middot; {speed}"
        f"{odometry_html(s.get('odometry'), s.get('computed_s'), s['duration_s'])}{seek_html(s.get('seek'))}</div>"
    )


def seek_html(sk: dict | None) -> str:
    """A seek beyond the computed run: how far the run is computed towards its target, over a bar."""
    if not sk:
        return ""
    target, done = sk["target_s"], min(sk["computed_s"], sk["target_s"])
    pct = 100.0 * done / target if target > 0 else 100.0
    return (
        f'<div id="gvio-seek" style="font-size:12.5px">computing the run to {target:.1f} s: <b>{pct:.0f} %</b> '
        f'(at {done:.1f} s)<div style="height:4px;background:#ddd"><div style="height:4px;width:{pct:.0f}%;'
        'background:#2b6fd6"></div></div></div>'
    )


def odometry_html(o: dict | None, computed_s: float | None = None, duration_s: float | None = None) -> str:
    """Where the odometry comes from: the cache or the log (and the whole run: being computed, how
    far; shown), or the VIO (in its worker process: how far it is ahead of the playhead, a death
    and its restart in red; in this process: its rate)."""
    if not o or o.get("source") not in ("cache", "log", "vio-live", "vio-worker"):
        return ""
    note = o.get("note") or ""
    extra = f'<br><span style="color:#777">{html.escape(note)}</span>' if note else ""
    if o["source"] in ("cache", "log"):
        pv = o.get("preview") or {}
        if pv.get("state") not in ("running", "ready", "failed"):
            return ""
        pct = f": {100.0 * computed_s / duration_s:.0f} % of the log" if computed_s is not None and duration_s else ""
        what = {
            "running": f"whole run being computed{pct}",
            "ready": "whole run shown"
            + (" (stored)" if pv.get("stored") else f" (computed in {pv.get('wall_s', math.nan):.1f} s)"),
            "failed": "whole run unavailable",
        }[pv["state"]]
        source = "odometry cached" if o["source"] == "cache" else "log odometry"
        store = "; ".join(x for x in (pv.get("store_note"), (o.get("decoded") or {}).get("note")) if x)
        store_line = f'<br><span style="color:#a05a00">{html.escape(store)}</span>' if store else ""
        return f'<br><span id="gvio-odometry">{source} &middot; {html.escape(what)}</span>{store_line}'
    if o["source"] == "vio-worker":
        w = o.get("worker", {})
        state = w.get("state", "")
        if state == "done":
            line = f"VIO done ({o.get('vio_s', 0.0):.1f} s of log)"
        elif state in ("starting", "restarting") and not w.get("frames"):
            line = "VIO worker starting..."
        else:
            line = f"VIO {o.get('ahead_s', 0.0):.1f} s ahead (at {o.get('vio_s', 0.0):.1f} s)"
        msg = w.get("message") or ""
        alarm = ""
        if msg:
            colour = "#c0392b" if state in ("restarting", "failed") else "#a05a00"
            alarm = f'<br><span id="gvio-worker-alarm" style="color:{colour};font-weight:600">{html.escape(msg)}</span>'
        cache = "; ".join(x for x in (w.get("cache"), (o.get("preview") or {}).get("store_note")) if x)
        cache_line = f'<br><span style="color:#777">{html.escape(cache)}</span>' if cache else ""
        return f'<br><span id="gvio-odometry">{html.escape(line)}</span>{alarm}{cache_line}{extra}'
    rate = o.get("rate_x")
    pace = f"{rate:.2f}x real time" if rate is not None and math.isfinite(rate) else "paused"
    return (
        f'<br><span id="gvio-odometry">VIO running live: {pace} &middot; '
        f"{o.get('processed_s', 0.0):.1f} s processed</span>{extra}"
    )


def refuse_progress_html(p: dict | None) -> str:
    """The running re-fuse's progress line."""
    if not p:
        return '<div id="gvio-refuse" style="font-size:12.5px">re-fusing&hellip;</div>'
    total = p.get("total") or 0
    pct = 100.0 * p.get("done", 0) / total if total else 0.0
    run = f" (run {p['run']} of {p['runs']})" if p.get("runs", 1) > 1 else ""
    return (
        f'<div id="gvio-refuse" style="font-size:12.5px">re-fusing with the {html.escape(str(p.get("phase", "")))}'
        f"{run}: <b>{pct:.0f} %</b>"
        f'<div style="height:4px;background:#ddd"><div style="height:4px;width:{pct:.0f}%;background:#2b6fd6">'
        "</div></div></div>"
    )


# ----------------------------------------------------------------------------------------------
# The scene and its GUI
# ----------------------------------------------------------------------------------------------
class ViewerScene:
    """Builds the GUI and keeps the 3D scene in step with the shared state."""

    def __init__(self, server: viser.ViserServer, viewer) -> None:
        self.server = server
        self.viewer = viewer
        self.session = viewer.session
        self.scene = server.scene
        self._stop = threading.Event()
        self._gen = -1
        self._info = None
        self._refuse_drawn = None
        self._last_image_t = -1
        self._last_image_wall = 0.0
        self._last_plot = 0.0
        self._last_figures = 0.0
        self._last_rev = -1
        self._last_mode_key = None
        self._last_timeline_key = None
        self._last_logs_refresh = 0.0
        self._last_slider_sync = 0.0
        self._extent_m = 100.0
        self._frame_points = np.zeros((1, 3))
        self._chasing: dict[int, _Chase] = {}  # clients whose camera follows the vehicle
        self.ticks = 0
        server.gui.configure_theme(
            control_width="large", show_share_button=False, show_logo=False, brand_color=(30, 110, 200)
        )
        server.scene.set_up_direction("+z")
        # Lines and points need no image-based lighting or shadows; skipping them keeps the first
        # frame cheap (software WebGL spends seconds on the environment map otherwise).
        server.scene.configure_environment_map(hdri=None)
        server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self._build_gui()
        self._thread = threading.Thread(target=self._run, name="gvio-scene", daemon=True)
        self._thread.start()

    # ---- GUI -----------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        s = self.session
        st = s.state
        self.badge = gui.add_html(badge_html(FusionMode.INITIALIZING, "", False))
        self.status = gui.add_html(status_html(s.status()))

        with gui.add_folder("Replay"):
            self.transport = gui.add_button_group("Control", ["Play", "Pause", "Step", "Restart"])
            self.speed = gui.add_dropdown("Speed", list(SPEEDS), initial_value=_speed_label(st.speed))
            info = s.data.info
            self.time_slider = gui.add_slider("Time (s)", 0.0, max(info.duration_s, 0.1), 0.1, 0.0)

        with gui.add_folder("Camera"):
            # The frame shown, readable from any view: in the scene the image is a vertical plane
            # on the frustum, seen edge-on or from behind (a dark sliver) from the framing view.
            self.camera_image = gui.add_image(
                np.full((2, 2, 3), 128, np.uint8), label=None, format="jpeg", jpeg_quality=70, visible=False
            )

        with gui.add_folder("Mode and figures"):
            self.timeline = gui.add_html("")
            self.figures = gui.add_html(figures_html(s.status()))
            self.err_plot = gui.add_uplot(
                (np.zeros(1), np.zeros(1)),
                ({"label": "distance (m)"}, {"label": "global error (m)", "stroke": "#1e9e4a", "width": 2}),
                scales={"x": {"time": False}},
                title="Global error (m) vs distance (m)",
                aspect=2.0,
            )
            self.chi2_plot = gui.add_uplot(
                (np.zeros(1), np.ones(1), np.ones(1)),
                (
                    {"label": "t (s)"},
                    {"label": "chi-square", "stroke": "#2b6fd6", "width": 1.5},
                    {"label": "threshold", "stroke": "#e6194b", "width": 1.5, "dash": [6, 4]},
                ),
                scales={"x": {"time": False}, "y": {"distr": 3}},
                title="GNSS chi-square vs threshold (log)",
                aspect=2.0,
            )

        with gui.add_folder("Gating thresholds"):
            p = st.params
            labels = {
                "sigma_rms_threshold_m": ("sigma_RMS (m)", 0.1),
                "chi2_confidence": ("chi2 confidence", 0.0005),
                "chi2_window": ("chi2 window (fixes)", 1),
                "max_translation_jump_m": ("VIO jump (m)", 0.1),
                "max_vertical_jump_m": ("VIO vertical jump (m)", 0.05),
                "max_rotation_jump_deg": ("VIO rotation jump (deg)", 1.0),
                "huber_k": ("Huber k", 0.005),
            }
            bounds = GatingParams.bounds()
            self.sliders = {}
            for name, (label, step) in labels.items():
                lo, hi = bounds[name]
                v = getattr(p, name)
                if isinstance(step, int):
                    lo, hi = int(lo), int(hi)
                self.sliders[name] = gui.add_slider(
                    label, lo, hi, step, v, hint=GatingParams.model_fields[name].description
                )
            for name, h in self.sliders.items():
                h.on_update(self._param_callback(name))
            self.refuse_btn = gui.add_button(
                "Re-fuse from start",
                hint="re-run the global fusion over the whole log "
                "with these thresholds and outages (from cached odometry)",
            )
            self.refuse_out = gui.add_html('<div id="gvio-refuse" style="font-size:12.5px">&nbsp;</div>')

        with gui.add_folder("GNSS outages"):
            self.cut_btn = gui.add_button("Cut GNSS now", color="red")
            self.outage_list = gui.add_html("")
            self.outage_start = gui.add_number("Outage start (s)", 0.0, min=0.0, step=0.1)
            self.outage_end = gui.add_number("Outage end (s)", 10.0, min=0.0, step=0.1)
            self.outage_add = gui.add_button("Add outage interval")
            self.outage_pick = gui.add_dropdown("Outage", ["(none)"])
            self.outage_remove = gui.add_button("Remove outage")

        with gui.add_folder("View"):
            self.follow = gui.add_checkbox(
                "Follow vehicle", True, hint="while playing, the camera moves with the vehicle (off: it stays put)"
            )
            self.frame_btn = gui.add_button("Frame the drive", hint="show the whole drive (turns following off)")
            self.local_aligned = gui.add_checkbox(
                "Local through alignment",
                True,
                hint="show the local trajectory through its segment's current "
                "VIO-to-ENU alignment (off: in its own frame)",
            )
            self.show_gt = gui.add_checkbox("Ground truth", True)
            self.show_local = gui.add_checkbox("Local trajectory", True)
            self.show_cov = gui.add_checkbox("GNSS covariance", True)

        with gui.add_folder("Export"):
            self.export_name = gui.add_dropdown("Trajectory", list(TRAJECTORIES), initial_value="global")
            self.export_fmt = gui.add_dropdown("Format", list(FORMATS), initial_value="tum")
            self.export_btn = gui.add_button("Download")

        with gui.add_folder("Logs", expand_by_default=False):
            self.log_pick = gui.add_dropdown("Log", self._log_names())
            self.log_open = gui.add_button("Open log")
            self.log_upload = gui.add_upload_button("Upload .mcap", mime_type="*/*")
            self.log_msg = gui.add_html("")

        self.transport.on_click(self._on_transport)
        self.speed.on_update(self._on_speed)
        self.time_slider.on_update(self._on_seek)
        self.refuse_btn.on_click(self._on_refuse)
        self.cut_btn.on_click(self._on_cut)
        self.outage_add.on_click(self._on_outage_add)
        self.outage_remove.on_click(self._on_outage_remove)
        self.export_btn.on_click(self._on_export)
        self.frame_btn.on_click(self._on_frame)
        self.follow.on_update(lambda _e: self._chasing.clear())
        self.log_open.on_click(self._on_log_open)
        self.log_upload.on_upload(self._on_upload)
        for h in (self.show_gt, self.show_local, self.show_cov):
            h.on_update(lambda _e: self._apply_visibility())

    def _log_names(self) -> list[str]:
        names = [e["name"] for e in self.viewer.list_logs()]
        return names or ["(none)"]

    @staticmethod
    def _notify(event, title: str, body: str, error: bool = False) -> None:
        if event.client is not None:
            event.client.add_notification(title, body, color="red" if error else "blue", auto_close_seconds=6.0)

    def _guard(self, event, what: str, fn) -> None:
        try:
            fn()
        except UserError as e:
            self._notify(event, f"{what} failed", str(e), error=True)
        except Exception as e:
            log.exception("%s failed", what)
            self._notify(event, f"{what} failed", f"{type(e).__name__}: {e}", error=True)

    def _param_callback(self, name: str):
        def cb(event) -> None:
            if event.client is None:  # set from code (mirroring the API): not a user change
                return
            log.debug("slider %s -> %s from client %s", name, event.target.value, event.client.client_id)
            self._guard(event, "threshold", lambda: self.session.update_params(**{name: event.target.value}))

        return cb

    def _on_transport(self, event) -> None:
        action = event.target.value
        s = self.session
        fn = {"Play": s.play, "Pause": s.pause, "Step": s.step, "Restart": lambda: s.restart(wait=False)}[action]
        self._guard(event, action, fn)

    def _on_speed(self, event) -> None:
        if event.client is None:
            return
        self._guard(event, "speed", lambda: self.session.set_speed(SPEEDS[event.target.value]))

    def _on_seek(self, event) -> None:
        if event.client is None:
            return
        self._guard(event, "seek", lambda: self.session.seek(float(event.target.value), wait=False))

    def _on_refuse(self, event) -> None:
        def run():
            self.refuse_out.content = refuse_progress_html(None)
            rep = self.session.refuse()
            self.refuse_out.content = (
                f'<div id="gvio-refuse" style="font-size:12.5px">RMSE new <b>{_fmt(rep.new_rmse_m, " m")}</b> '
                f"vs old {_fmt(rep.old_rmse_m, ' m')} &middot; {rep.n_poses} poses in {rep.wall_s:.2f} s</div>"
            )

        self._guard(event, "re-fuse", run)

    def _on_cut(self, event) -> None:
        s = self.session

        def run():
            if s.state.live_cut() is None:
                s.cut_gnss()
            else:
                s.restore_gnss()

        self._guard(event, "GNSS cut", run)

    def _on_outage_add(self, event) -> None:
        self._guard(
            event,
            "add outage",
            lambda: self.session.add_outage(float(self.outage_start.value), float(self.outage_end.value)),
        )

    def _on_outage_remove(self, event) -> None:
        v = self.outage_pick.value
        if v == "(none)":
            return
        self._guard(event, "remove outage", lambda: self.session.remove_outage(int(v.split(":")[0].lstrip("#"))))

    def _on_export(self, event) -> None:
        def run():
            fname, data, _ = export_trajectory(self.session, self.export_name.value, self.export_fmt.value)
            if event.client is not None:
                event.client.send_file_download(fname, data, save_immediately=True)

        self._guard(event, "export", run)

    def _on_log_open(self, event) -> None:
        name = self.log_pick.value
        if name == "(none)":
            return

        def run():
            try:
                self.viewer.open_log_by_name(name)
            except FileNotFoundError:
                raise UserError(f"no log named {name!r}") from None
            self.log_msg.content = f'<div style="font-size:12px;padding:0 8px">opened {html.escape(name)}</div>'

        self._guard(event, "open log", run)

    def _on_upload(self, event) -> None:
        f = event.target.value

        def run():
            buf = io.BytesIO(f.content)
            path = self.viewer.store_upload(f.name, buf.read, declared_size=len(f.content))
            self.log_msg.content = (
                f'<div style="font-size:12px;padding:0 8px">uploaded and opened {html.escape(path.name)}</div>'
            )

        self._guard(event, "upload", run)

    def _apply_visibility(self) -> None:
        if hasattr(self, "gt_line"):
            self.gt_line.set_visible(self.show_gt.value)
            self.cov.set_visible(self.show_cov.value)
            for line in self.local_lines.values():
                line.set_visible(self.show_local.value)

    # ---- scene lifecycle -----------------------------------------------------------------
    def _reset_scene(self, info, data) -> None:
        """(Re)build the per-log scene: grid, ground truth, camera, empty trajectories."""
        sc = self.scene
        sc.reset()
        gt = data.ground_truth
        ref, what = drive_extent_points(data)
        if len(ref):
            lo, hi = ref.min(0), ref.max(0)
        else:
            lo, hi = np.array([-50.0, -50, 0]), np.array([50.0, 50, 0])
        centre = (lo + hi) / 2
        extent = float(max(hi[0] - lo[0], hi[1] - lo[1], 40.0))
        self._extent_m = extent
        self._frame_points = ref if len(ref) else np.array([lo, hi])
        cell = 10.0 if extent < 1500 else 100.0
        sc.add_grid(
            "/grid",
            width=extent * 1.4,
            height=extent * 1.4,
            cell_size=cell,
            section_size=cell * 5,
            position=(float(centre[0]), float(centre[1]), float(lo[2]) - 0.05),
            infinite_grid=False,
            fade_distance=extent * 3,
            shadow_opacity=0.0,
        )
        view = frame_points(self._frame_points)
        log.info("viewer: camera frames the %s (%.0f m across)", what, extent)
        cam0 = self.server.initial_camera
        cam0.up = (0.0, 0.0, 1.0)
        cam0.fov = VIEW_FOV_RAD
        cam0.far = view.far_m
        cam0.look_at = tuple(float(x) for x in view.look_at)
        cam0.position = tuple(float(x) for x in view.position)
        self._frame_clients()
        self.gt_line = ChunkedPolyline(sc, "/ground_truth", thickness=2.0, chunk=2000)
        if len(gt):
            idx = _decimate_path(gt.p_enu_m, GT_MIN_SPACING_M)
            self.gt_line.extend(gt.p_enu_m[idx], np.tile(RGB_GT, (len(idx), 1)))
            self.gt_line.flush()
        if not len(gt) and what == "GNSS fixes":  # no ground truth: the raw fixes show the route
            track = ChunkedPolyline(sc, "/gnss/track", thickness=1.5, chunk=2000)
            idx = _decimate_path(ref, GT_MIN_SPACING_M)
            track.extend(ref[idx], np.tile(RGB_FIX_TRACK, (len(idx), 1)))
            track.flush()
        self.preview_line: ChunkedPolyline | None = None
        self._preview_drawn = None
        self._preview_run: object = None  # the computed run the pale line is drawn from while it is computed
        self._preview_n = 0  # its global poses drawn
        self._preview_wall = -math.inf
        self.global_line = ChunkedPolyline(sc, "/global", thickness=4.0)
        self.refused_line: ChunkedPolyline | None = None
        self.local_frames: dict[int, object] = {}
        self.local_lines: dict[int, ChunkedPolyline] = {}
        self.fix_points = ChunkedPoints(sc, "/gnss/fixes", point_size=max(0.3, extent / 500))
        self.cov = ChunkedSegments(sc, "/gnss/cov", thickness=1.0)
        self.vehicle = sc.add_frame(
            "/vehicle", axes_length=max(2.5, extent / 80), axes_radius=max(0.12, extent / 1600), visible=False
        )  # shown with the first global pose
        cal = data.calibration
        self.frustum = None
        self.camera_image.visible = False  # until this log's first frame is shown
        if info.has_images and cal.camera is not None:
            cam = cal.camera
            T = cal.T_body_camera
            self.frustum = sc.add_camera_frustum(
                "/vehicle/camera",
                fov=2 * math.atan2(cam.height_px / 2, cam.fy_px),
                aspect=cam.width_px / cam.height_px,
                scale=max(2.0, extent / 40),
                color=(40, 40, 40),
                wxyz=wxyz_from_R(T[:3, :3]),
                position=T[:3, 3],
                format="jpeg",
                jpeg_quality=70,
            )
        self._local_seen = 0
        self._global_seen = 0
        self._gnss_seen = 0
        self._last_image_t = -1
        self._refuse_drawn = None
        self.time_slider.max = max(info.duration_s, 0.1)
        self._apply_visibility()

    def _run(self) -> None:
        period = 1.0 / UPDATE_HZ
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self._tick()
            except Exception:
                log.exception("scene update failed")
                time.sleep(0.5)
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:
                next_t = time.monotonic()
            elif delay > 0:
                self._stop.wait(delay)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=3)

    # ---- one update ----------------------------------------------------------------------
    def _tick(self) -> None:
        s = self.session
        st = s.state
        now = time.monotonic()
        with st.lock:
            info = st.log
            data = s.data
            res = st.results
            gen = res.generation
        if info is not self._info:
            self._info = info
            self._gen = -1
            self._reset_scene(info, data)
        if gen != self._gen:
            self._gen = gen
            self._clear_run()
        with st.lock:
            res = st.results
            g = res.global_poses.view(self._global_seen, wxyz=False)  # lines: positions only
            loc = res.local_poses.view(self._local_seen, wxyz=False)
            recs = res.gnss[self._gnss_seen :]
            self._global_seen += len(g[0])
            self._local_seen += len(loc[0])
            self._gnss_seen += len(recs)
            last_T = res.global_poses.last_T()
            aligns = dict(res.seg_T_enu_odom)
            img = res.image_gray if res.image_t_ns != self._last_image_t else None
            img_t = res.image_t_ns
            lazy = res.image_gray is None and img_t >= 0 and img_t != self._last_image_t
            tracks = None if res.tracks_px is None else res.tracks_px.copy()
            rev = st.revision
            refuse_rep = st.refuse
        status = s.status()
        images = s.engine.images
        if lazy and images is not None and self.frustum is not None and now - self._last_image_wall >= 1.0 / IMAGE_HZ:
            img = images.image_at(img_t)  # a frame replayed from the odometry cache: decoded when shown
        with self.server.atomic():
            self._update_trajectories(g, loc, recs, aligns)
            if last_T is not None and len(g[0]):  # only when the vehicle moved
                self.vehicle.position = last_T[:3, 3]
                self.vehicle.wxyz = wxyz_from_R(last_T[:3, :3])
                if not self.vehicle.visible:
                    self.vehicle.visible = True
                if self.follow.value and status.get("playing"):
                    self._follow(last_T[:3, 3])
            if img is not None and self.frustum is not None and now - self._last_image_wall >= 1.0 / IMAGE_HZ:
                shown = self._render_image(img, tracks)
                self.frustum.image = shown
                self.camera_image.image = shown
                if not self.camera_image.visible:
                    self.camera_image.visible = True
                self._last_image_t = img_t
                self._last_image_wall = now
            if s.preview.get("state") == "ready" and s.preview is not self._preview_drawn:
                self._draw_preview()
            elif s.preview.get("state") == "running" and now - self._preview_wall >= 1.0 / PREVIEW_HZ:
                self._preview_wall = now
                self._extend_preview()
            if refuse_rep is not self._refuse_drawn:
                self._draw_refused()
                self._refuse_drawn = refuse_rep
            self._update_gui(status, rev, now)
        self.ticks += 1

    def _clear_run(self) -> None:
        self.global_line.clear()
        for line in self.local_lines.values():
            line.clear()
        for fr in self.local_frames.values():
            fr.remove()
        self.local_lines, self.local_frames = {}, {}
        self.fix_points.clear()
        self.cov.clear()
        self._global_seen = self._local_seen = self._gnss_seen = 0

    def _update_trajectories(self, g, loc, recs, aligns) -> None:
        t, p, _, tag = g
        if len(t):
            rgb = np.array([mode_rgb(MODE_CODES[i]) for i in tag], dtype=np.uint8)
            self.global_line.extend(p, rgb)
        self.global_line.flush()
        t, p, _, seg = loc
        for sid in np.unique(seg) if len(seg) else ():
            sid = int(sid)
            if sid not in self.local_lines:
                self.local_frames[sid] = self.scene.add_frame(f"/local/s{sid}", show_axes=False)
                line = ChunkedPolyline(self.scene, f"/local/s{sid}/line", thickness=2.0)
                line.visible = self.show_local.value
                self.local_lines[sid] = line
            sel = seg == sid
            self.local_lines[sid].extend(p[sel], np.tile(RGB_LOCAL, (int(sel.sum()), 1)))
        for line in self.local_lines.values():
            line.flush()
        for sid, fr in self.local_frames.items():
            T = aligns.get(sid) if self.local_aligned.value else None
            if T is None:
                T = np.eye(4)
            fr.position = T[:3, 3]
            fr.wxyz = wxyz_from_R(T[:3, :3])
        if recs:
            pts = np.array([r.p_enu_m for r in recs], dtype=float).reshape(-1, 3)
            ok = np.all(np.isfinite(pts), axis=1)
            cols = np.array(
                [RGB_CUT if r.cut else (RGB_ACCEPTED if r.accepted else RGB_REJECTED) for r in recs], np.uint8
            )
            self.fix_points.extend(pts[ok], cols[ok])
            items = []
            for r, c in zip(recs, cols):
                e = ellipse_segments(np.asarray(r.p_enu_m, float), r.cov_enu_m2, c)
                if e is not None:
                    items.append(e)
            self.cov.extend(items)
        self.fix_points.flush()
        self.cov.flush()

    def _extend_preview(self) -> None:
        """While the whole run is computed: its global trajectory as far as it is known, pale under
        the replay and growing ahead of the playhead (the part after a restart drawn afresh)."""
        run, p = self.session.computed_positions(self._preview_n, self._preview_run)
        if run is not self._preview_run:
            if self.preview_line is not None:
                self.preview_line.clear()
            self.preview_line = ChunkedPolyline(self.scene, "/preview", thickness=3.0, chunk=2000)
            self._preview_run, self._preview_n = run, 0
        if len(p) and self.preview_line is not None:
            self.preview_line.extend(p, np.tile(RGB_PREVIEW, (len(p), 1)))
            self.preview_line.flush()
            self._preview_n += len(p)

    def _draw_preview(self) -> None:
        """The whole run's global trajectory (odometry cache), thin and pale under the replay."""
        with self.session.state.lock:
            poses = list(self.session.preview_trajectory)
            self._preview_drawn = self.session.preview
            run = self.session.preview_run
        if run is not None and run is self._preview_run:
            self._extend_preview()  # drawn as it was computed: only its end is left to send
            return
        if self.preview_line is not None:
            self.preview_line.clear()
        self._preview_run, self._preview_n = None, 0
        if not poses:
            return
        p = np.array([T[:3, 3] for _, T in poses])
        self.preview_line = ChunkedPolyline(self.scene, "/preview", thickness=3.0, chunk=2000)
        self.preview_line.extend(p, np.tile(RGB_PREVIEW, (len(p), 1)))
        self.preview_line.flush()

    def _draw_refused(self) -> None:
        if self.refused_line is not None:
            self.refused_line.clear()
        poses = list(self.session.refused_trajectory)
        if not poses:
            return
        self.refused_line = ChunkedPolyline(self.scene, f"/refused/r{id(poses) % 100000}", thickness=2.0, chunk=2000)
        p = np.array([T[:3, 3] for _, T in poses])
        self.refused_line.extend(p, np.tile(RGB_REFUSED, (len(p), 1)))
        self.refused_line.flush()

    def _follow(self, p: np.ndarray) -> None:
        """Keeps each client's camera on the vehicle at its own offset. The first time (per
        client, and after following is turned back on) the offset is brought to the chase
        distance, so the vehicle is seen and not the whole drive; after that it changes only
        when the user orbits or zooms."""
        for client in self.server.get_clients().values():
            cam = client.camera
            if not _camera_known(cam):
                continue
            chase = self._chasing.get(client.client_id)
            if chase is None:
                offset = np.asarray(cam.position, float) - np.asarray(cam.look_at, float)
                chase = _Chase(chase_offset(offset, self._extent_m))
                self._chasing[client.client_id] = chase
            else:
                chase.adopt_user_view(np.asarray(cam.position, float), np.asarray(cam.look_at, float))
            position = p + chase.offset
            chase.sent(position, p)
            _place_camera(client, position, p)

    def _frame_clients(self) -> None:
        """Puts every connected client's camera on the framing of the whole drive."""
        self._chasing.clear()
        for client in self.server.get_clients().values():
            cam = client.camera
            if not _camera_known(cam):  # it starts from the initial camera, framed already
                continue
            aspect = cam.aspect if cam.image_height > 0 else VIEW_ASPECT
            view = frame_points(self._frame_points, aspect=aspect)
            with client.atomic():
                cam.fov = VIEW_FOV_RAD
                cam.far = view.far_m
                cam.up_direction = (0.0, 0.0, 1.0)
            _place_camera(client, view.position, view.look_at)

    def _on_frame(self, event) -> None:
        self.follow.value = False
        self._frame_clients()

    @staticmethod
    def _render_image(img: np.ndarray, tracks: np.ndarray | None) -> np.ndarray:
        h, w = img.shape[:2]
        scale = min(1.0, 480.0 / w)
        small = cv2.resize(img, (int(w * scale), int(h * scale)), interpolation=cv2.INTER_AREA) if scale < 1 else img
        rgb = cv2.cvtColor(small, cv2.COLOR_GRAY2RGB)
        if tracks is not None:
            for u, v in tracks:
                if math.isfinite(u) and math.isfinite(v):
                    cv2.circle(rgb, (int(u * scale), int(v * scale)), 3, (40, 255, 40), 1, cv2.LINE_AA)
        return rgb

    def _update_gui(self, status: dict, rev: int, now: float) -> None:
        s = self.session
        st = s.state
        mode = FusionMode(status["mode"])
        key = (mode, status["last_reason"], status["gnss_cut"])
        if key != self._last_mode_key:
            self.badge.content = badge_html(mode, status["last_reason"], status["gnss_cut"])
            self._last_mode_key = key
            self.cut_btn.label = "Restore GNSS" if st.live_cut() is not None else "Cut GNSS now"
            self.cut_btn.color = "green" if st.live_cut() is not None else "red"
        if now - self._last_figures >= FIGURES_PERIOD_S:
            self._last_figures = now
            self._set(self.status, "content", status_html(status))
            self._set(self.figures, "content", figures_html(status))
            rf = status.get("refuse") or {}
            if rf.get("running"):
                self._set(self.refuse_out, "content", refuse_progress_html(rf.get("progress")))
            self._set(self.time_slider, "value", round(min(status["t_s"], self.time_slider.max), 1))
            with st.lock:
                changes = [(m.t_ns, FusionMode(m.mode)) for m in st.results.mode_changes[-400:]]
                outages = st.outage_intervals()
                info = st.log
            tkey = (len(changes), int(status["t_s"] * 4), tuple(outages))
            if tkey != self._last_timeline_key:
                self._last_timeline_key = tkey
                self.timeline.content = timeline_html(changes, info.start_ns, status["t_ns"], info.end_ns, outages)
        if rev != self._last_rev:
            self._last_rev = rev
            self._sync_controls(status)
        if now - self._last_plot >= PLOT_PERIOD_S:
            self._last_plot = now
            self._update_plots()
        if now - self._last_logs_refresh > 5.0:
            self._last_logs_refresh = now
            names = self._log_names()
            if tuple(names) != tuple(self.log_pick.options):
                self.log_pick.options = names

    @staticmethod
    def _set(handle, attr: str, value) -> None:
        """Assign only on change (every assignment is a message to every client)."""
        if getattr(handle, attr) != value:
            setattr(handle, attr, value)

    def _sync_controls(self, status: dict) -> None:
        """Mirror state changed elsewhere (API, other tabs) into the controls."""
        st = self.session.state
        with st.lock:
            p = st.params
            outages = list(st.outages)
            start = st.log.start_ns
            speed = st.speed
            live = st.live_cut()
        for name, h in self.sliders.items():
            v = getattr(p, name)
            if abs(float(h.value) - float(v)) > 1e-9:
                h.value = v
        lbl = _speed_label(speed)
        if lbl in SPEEDS and self.speed.value != lbl:
            self.speed.value = lbl
        rows = []
        for o in outages:
            end = "now (cut)" if o.end_ns is None else f"{(o.end_ns - start) / NS_PER_S:.1f} s"
            rows.append(f"#{o.id}: {(o.start_ns - start) / NS_PER_S:.1f} s &rarr; {end} ({o.source})")
        self.outage_list.content = (
            '<div id="gvio-outages" style="font-size:12px;padding:0 8px">'
            + ("<br>".join(rows) if rows else "no outages")
            + "</div>"
        )
        opts = [
            f"#{o.id}: {(o.start_ns - start) / NS_PER_S:.1f}-"
            + ("now" if o.end_ns is None else f"{(o.end_ns - start) / NS_PER_S:.1f}")
            for o in outages
        ] or ["(none)"]
        if tuple(opts) != tuple(self.outage_pick.options):
            self.outage_pick.options = opts
        self.cut_btn.label = "Restore GNSS" if live is not None else "Cut GNSS now"
        self.cut_btn.color = "green" if live is not None else "red"

    def _update_plots(self) -> None:
        st = self.session.state
        with st.lock:
            res = st.results
            d = np.asarray(res.err_dist_m, float)
            e = np.asarray(res.err_global_m, float)
            recs = [r for r in res.gnss[-4 * CHI2_PLOT_FIXES :] if not r.cut and math.isfinite(r.chi2_stat)][
                -CHI2_PLOT_FIXES:
            ]
            start = st.log.start_ns
        if len(d) >= 2:
            x, y = _downsample_max(d, e, PLOT_MAX_POINTS)
            self.err_plot.data = (x, y)
        if len(recs) >= 2:
            t = np.array([(r.t_ns - start) / NS_PER_S for r in recs])
            c = np.clip(np.array([r.chi2_stat for r in recs]), 1e-3, None)
            th = np.clip(np.array([r.chi2_threshold for r in recs]), 1e-3, None)
            self.chi2_plot.data = (t, c, th)
