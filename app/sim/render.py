"""Camera renderer for the simulator's town: OpenCV homography warps of textured quads.

For each frame the renderer

1. paints the background: a sky gradient above the true horizon and a hazy ground below it
   (one ``cv2.warpAffine`` of a 1-D colour ramp indexed by the world-z of each pixel's ray);
2. culls quads by level of detail, distance (``far_m``), facing (back faces) and frustum, all
   vectorised over the world's quad arrays;
3. clips each remaining quad against the near plane ``z_cam > near_m`` in 3-D (a clipped quad
   becomes a convex polygon);
4. picks a mip level per quad from the texel-to-pixel Jacobian at the centre of its visible
   part (anisotropy-weighted), so far and grazing surfaces do not alias and cost little;
5. draws flat ground layers first, then the other quads far to near (painter's algorithm),
   and the inside of an underpass last when the camera is inside it. Each quad is one
   ``cv2.warpPerspective`` of its texture sub-rectangle into the bounding box of its projection
   only, in place, with ``BORDER_TRANSPARENT`` (the quad's own outline is the mask); a clipped
   quad is warped with the homography of its plane and masked with the clipped polygon;
   surfaces beyond ``fog_start_m`` fade towards the horizon haze, fully at ``far_m``;
6. applies the camera's plumb_bob distortion with a precomputed ``cv2.remap`` when the
   intrinsics have any non-zero coefficient (the pinhole image is rendered on a canvas large
   enough to cover the distorted field of view), then a small Gaussian optical blur.

Camera convention: ``T_world_camera`` (4x4) maps optical-frame coordinates (x right, y down,
z forward) to the world frame (x east, y north, z up).

Usage::

    world = World.build(TownLayout(), seed=1)
    renderer = Renderer(world, CameraIntrinsics(800, 600, 400.0, 400.0, 400.0, 300.0))
    grey = renderer.render(T_world_camera)       # (600, 800) uint8
    # colour: Renderer(world, intrinsics, colour=True).render(T) -> (600, 800, 3) BGR uint8

Rendering uses OpenCV's thread pool; call ``cv2.setNumThreads(1)`` for one-core runs.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from gvio.app.sim.world import LAYER_SORTED, LOD_ALWAYS, LOD_FAR, LOD_NEAR, World
from gvio.estimator.types import CameraIntrinsics

__all__ = ["Renderer", "camera_pose_looking"]

HAZE_BGR = (225, 215, 205)  # sky colour at the horizon, also the colour distant surfaces fade to
_RAMP_LEN = 2048
_RAMP_SCALE = 512.0  # ramp texels per unit of world-z of an un-normalised ray (K^-1 [u v 1])


def camera_pose_looking(p_world_m, yaw_rad: float, pitch_rad: float = 0.0, roll_rad: float = 0.0) -> np.ndarray:
    """``T_world_camera`` for a camera at ``p_world_m`` whose optical axis points along heading
    ``yaw_rad`` (counter-clockwise from +x/east), tilted up by ``pitch_rad``, rolled by
    ``roll_rad`` (positive: clockwise as seen by the camera). Convenience for tests/benchmarks."""
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    # Body-like frame: forward f, left l, up u (world), then pitch about left, roll about forward.
    f = np.array([cy, sy, 0.0])
    left = np.array([-sy, cy, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    f, up = cp * f + sp * up, -sp * f + cp * up
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    left, up = cr * left + sr * up, -sr * left + cr * up
    R_world_camera = np.column_stack([-left, -up, f])  # camera x right, y down, z forward
    T = np.eye(4)
    T[:3, :3] = R_world_camera
    T[:3, 3] = np.asarray(p_world_m, dtype=float).reshape(3)
    return T


def _build_pyramid(img: np.ndarray, min_size: int = 4) -> list[np.ndarray]:
    levels = [img]
    while min(levels[-1].shape[:2]) >= 2 * min_size:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def _make_ramp(colour: bool) -> np.ndarray:
    """Sky/ground colour as a function of the world-z of the (un-normalised) ray."""
    z = (np.arange(_RAMP_LEN, dtype=np.float32) - _RAMP_LEN / 2) / _RAMP_SCALE
    ramp = np.zeros((_RAMP_LEN, 3), np.float32)
    sky = z >= 0
    a = np.clip(z / 1.2, 0.0, 1.0)[:, None] ** 0.6
    haze, zenith = np.array(HAZE_BGR, np.float32), np.array([200, 140, 85], np.float32)
    ramp[sky] = ((1 - a) * haze + a * zenith)[sky]
    g = np.clip(-z / 0.3, 0.0, 1.0)[:, None]
    far_ground, near_ground = np.array([185, 185, 180], np.float32), np.array([75, 95, 90], np.float32)
    ramp[~sky] = ((1 - g) * far_ground + g * near_ground)[~sky]
    ramp = np.clip(ramp, 0, 255).astype(np.uint8)[None, :, :].repeat(2, axis=0)
    if not colour:
        return cv2.cvtColor(ramp, cv2.COLOR_BGR2GRAY)
    return ramp


def _clip_near(pts_c: np.ndarray, near: float) -> list[np.ndarray]:
    """Sutherland-Hodgman clip of a convex polygon (K x 3, camera frame) against z >= near."""
    out: list[np.ndarray] = []
    n = len(pts_c)
    for k in range(n):
        a, b = pts_c[k], pts_c[(k + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return out


class Renderer:
    """Renders grey (HxW) or BGR (HxWx3) uint8 images of a :class:`World`.

    Parameters: ``near_m`` near-plane distance, ``far_m`` quads whose nearest possible point is
    farther are culled, ``lod_switch_m`` facades farther than this are drawn as one quad instead
    of strips, ``mip_bias`` added to the chosen mip level (positive = blurrier, cheaper),
    ``fog_start_m`` distance where surfaces start fading to the horizon haze, reaching it fully
    at ``far_m`` so that culling never pops (``None``: no haze), ``exact_edges`` mask every quad
    with its projected outline (``False``: rely on BORDER_TRANSPARENT alone, a little faster,
    edges up to half a texel too far out), ``blur_sigma_px`` Gaussian point-spread of the optics
    applied to the final image (softens polygon-edge staircases, which a real lens never shows
    and a KLT tracker dislikes; 0 = off).
    """

    def __init__(
        self,
        world: World,
        intrinsics: CameraIntrinsics,
        colour: bool = False,
        *,
        near_m: float = 0.15,
        far_m: float = 160.0,
        lod_switch_m: float = 45.0,
        mip_bias: float = 0.0,
        fog_start_m: float | None = 60.0,
        exact_edges: bool = True,
        blur_sigma_px: float = 0.7,
    ) -> None:
        world.check_frozen()
        if intrinsics.width_px <= 0 or intrinsics.height_px <= 0 or intrinsics.fx_px <= 0 or intrinsics.fy_px <= 0:
            raise ValueError(f"invalid camera intrinsics: {intrinsics}")
        self.world = world
        self.intrinsics = intrinsics
        self.colour = bool(colour)
        self.near_m = float(near_m)
        self.far_m = float(far_m)
        self.lod_switch_m = float(lod_switch_m)
        self.mip_bias = float(mip_bias)
        self.fog_start_m = None if fog_start_m is None else float(fog_start_m)
        self.exact_edges = bool(exact_edges)
        if not (0.0 <= blur_sigma_px <= 5.0):
            raise ValueError(f"blur_sigma_px must be in [0, 5], got {blur_sigma_px}")
        self.blur_sigma_px = float(blur_sigma_px)
        haze = np.array(HAZE_BGR, np.float64)
        self._haze = haze if self.colour else np.array([0.114 * haze[0] + 0.587 * haze[1] + 0.299 * haze[2]])
        self.width_px, self.height_px = int(intrinsics.width_px), int(intrinsics.height_px)
        self._setup_distortion()
        # Mip pyramids (grey or BGR) and per-level texel scales.
        self.levels: list[list[np.ndarray]] = []
        self._padded: list[list[np.ndarray]] = []
        for t in world.textures:
            base = t if self.colour else cv2.cvtColor(t, cv2.COLOR_BGR2GRAY)
            pyr = _build_pyramid(base)
            self.levels.append(pyr)
            # With BORDER_TRANSPARENT OpenCV skips every pixel whose 2x2 bilinear neighbourhood
            # leaves the source, i.e. half a texel along each edge: adjacent quads would show
            # cracks. Each level gets a 1-texel replicated border and each quad's source ROI is
            # widened by one texel, so neighbours overlap by half a texel instead.
            self._padded.append([cv2.copyMakeBorder(im, 1, 1, 1, 1, cv2.BORDER_REPLICATE) for im in pyr])
        n_lv = max(len(lv) for lv in self.levels)
        self.n_levels = np.array([len(lv) for lv in self.levels], dtype=np.int64)
        self.level_scale = np.ones((len(self.levels), n_lv, 2))
        for k, lv in enumerate(self.levels):
            h0, w0 = lv[0].shape[:2]
            for i, im in enumerate(lv):
                self.level_scale[k, i] = (im.shape[1] / w0, im.shape[0] / h0)
        self.level_shape = np.zeros((len(self.levels), n_lv, 2))
        for k, lv in enumerate(self.levels):
            for i, im in enumerate(lv):
                self.level_shape[k, i] = (im.shape[1], im.shape[0])
        self.levels = self._padded  # the unpadded pyramids are no longer needed
        self._ramp = _make_ramp(self.colour)
        # Per-quad texel->world affine: world(s, t) = p0 + s a_s + t a_t (base texels).
        w = world
        x0, y0, x1, y1 = w.texture_rect_px.T
        self._a_s = w.e_u_m / (x1 - x0)[:, None]
        self._a_t = w.e_v_m / (y1 - y0)[:, None]
        self._p0 = w.origin_m - x0[:, None] * self._a_s - y0[:, None] * self._a_t
        self._rect = w.texture_rect_px
        self._eu_len2 = np.einsum("ij,ij->i", w.e_u_m, w.e_u_m)
        self._ev_len2 = np.einsum("ij,ij->i", w.e_v_m, w.e_v_m)
        self.stats: dict[str, int] = {}

    # ------------------------------------------------------------------ set-up
    def _setup_distortion(self) -> None:
        intr = self.intrinsics
        self.K = intr.K.astype(float)
        dist = np.asarray(intr.distortion, dtype=float)
        self.distorted = bool(np.any(np.abs(dist) > 0))
        self.canvas_w, self.canvas_h = self.width_px, self.height_px
        self.K_canvas = self.K.copy()
        self._maps = None
        if not self.distorted:
            return
        if intr.distortion_model not in ("plumb_bob", "rational_polynomial", ""):
            raise ValueError(f"unsupported distortion model {intr.distortion_model!r}")
        W, H = self.width_px, self.height_px
        uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        pts = np.stack([uu.ravel(), vv.ravel()], axis=1)[:, None, :]
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        und = cv2.undistortImagePoints(pts, self.K, dist, criteria=crit).reshape(H, W, 2)  # pinhole pixels
        px, py = und[..., 0].astype(np.float64), und[..., 1].astype(np.float64)
        # Canvas covering the field of view of the distorted image (bounded margins).
        mx0 = int(min(W // 2, max(0, math.ceil(-px.min()) + 2)))
        mx1 = int(min(W // 2, max(0, math.ceil(px.max() - (W - 1)) + 2)))
        my0 = int(min(H // 2, max(0, math.ceil(-py.min()) + 2)))
        my1 = int(min(H // 2, max(0, math.ceil(py.max() - (H - 1)) + 2)))
        self.canvas_w, self.canvas_h = W + mx0 + mx1, H + my0 + my1
        self.K_canvas[0, 2] += mx0
        self.K_canvas[1, 2] += my0
        mapx = (px + mx0).astype(np.float32)
        mapy = (py + my0).astype(np.float32)
        self._maps = cv2.convertMaps(mapx, mapy, cv2.CV_16SC2)

    # ------------------------------------------------------------------ per frame
    def _background(self, R_wc: np.ndarray) -> np.ndarray:
        K = self.K_canvas
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        r = R_wc[2]
        a, b = r[0] / fx, r[1] / fy
        c = r[2] - r[0] * cx / fx - r[1] * cy / fy
        s, o = _RAMP_SCALE, _RAMP_LEN / 2
        M = np.array([[s * a, s * b, s * c + o], [0.0, 0.0, 0.5]])
        return cv2.warpAffine(
            self._ramp,
            M,
            (self.canvas_w, self.canvas_h),
            # Nearest is exact here: neighbouring ramp entries differ by < 1 grey level away from
            # the horizon, which stays a crisp step; 3x cheaper than bilinear.
            flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )

    def render(self, T_world_camera: np.ndarray) -> np.ndarray:
        """Render the view of a camera with pose ``T_world_camera`` (4x4, optical frame -> world)."""
        T = np.asarray(T_world_camera, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_camera must be a finite 4x4 matrix, got shape {T.shape}")
        R_wc = T[:3, :3]
        p = T[:3, 3]
        R_cw = R_wc.T
        canvas = self._background(R_wc)
        w = self.world
        near, Wc, Hc = self.near_m, self.canvas_w, self.canvas_h
        K = self.K_canvas
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

        # ---- culling (vectorised)
        far_face = np.linalg.norm(w.lod_centre_m - p, axis=1) - w.lod_radius_m > self.lod_switch_m
        sel = (w.lod == LOD_ALWAYS) | ((w.lod == LOD_FAR) & far_face) | ((w.lod == LOD_NEAR) & ~far_face)
        dist = np.linalg.norm(w.centroid_m - p, axis=1)
        sel &= dist - w.radius_m < self.far_m
        sel &= np.einsum("ij,ij->i", w.normal, p - w.origin_m) > 1e-6
        idx = np.flatnonzero(sel)
        cc = (w.corners_m[idx] - p) @ R_wc  # (M, 4, 3) camera coordinates
        x, y, z = cc[..., 0], cc[..., 1], cc[..., 2]
        out = (
            (z <= near).all(1)
            | (fx * x + cx * z < 0).all(1)
            | (fx * x - (Wc - cx) * z > 0).all(1)
            | (fy * y + cy * z < 0).all(1)
            | (fy * y - (Hc - cy) * z > 0).all(1)
        )
        keep = ~out
        idx, cc, dist_v = idx[keep], cc[keep], dist[idx[keep]]
        if len(idx) == 0:
            self.stats = {"drawn": 0}
            return self._finish(canvas)
        clipped = (cc[..., 2] < near).any(1)

        # ---- homographies texel(base) -> canvas pixel: H = K [R a_s, R a_t, R p0 + t]
        A = np.stack([self._a_s[idx] @ R_wc, self._a_t[idx] @ R_wc, (self._p0[idx] - p) @ R_wc], axis=2)  # (M,3,3) cols
        H = np.einsum("ij,mjk->mik", K, A)
        # Sample point for the mip choice: centre of the visible part (texel coordinates).
        rect = self._rect[idx]
        s_c = 0.5 * (rect[:, 0] + rect[:, 2])
        t_c = 0.5 * (rect[:, 1] + rect[:, 3])
        polys: dict[int, np.ndarray] = {}
        for m in np.flatnonzero(clipped):
            poly = _clip_near(cc[m], near)
            if len(poly) < 3:
                continue
            poly = np.array(poly)
            polys[m] = poly
            centre_w = poly.mean(axis=0) @ R_cw.T + p  # camera -> world
            q = idx[m]
            rel = centre_w - w.origin_m[q]
            fu = float(rel @ w.e_u_m[q]) / self._eu_len2[q]
            fv = float(rel @ w.e_v_m[q]) / self._ev_len2[q]
            s_c[m] = rect[m, 0] + fu * (rect[m, 2] - rect[m, 0])
            t_c[m] = rect[m, 1] + fv * (rect[m, 3] - rect[m, 1])
        h = H @ np.stack([s_c, t_c, np.ones_like(s_c)], axis=1)[..., None]
        h = h[..., 0]
        h2 = np.where(np.abs(h[:, 2]) < 1e-9, 1e-9, h[:, 2])
        u, v = h[:, 0] / h2, h[:, 1] / h2
        j00 = (H[:, 0, 0] - u * H[:, 2, 0]) / h2
        j01 = (H[:, 0, 1] - u * H[:, 2, 1]) / h2
        j10 = (H[:, 1, 0] - v * H[:, 2, 0]) / h2
        j11 = (H[:, 1, 1] - v * H[:, 2, 1]) / h2
        e = j00**2 + j01**2 + j10**2 + j11**2
        det = np.abs(j00 * j11 - j01 * j10)
        disc = np.sqrt(np.maximum(e * e - 4 * det * det, 0.0))
        s_max = np.sqrt(np.maximum((e + disc) / 2, 1e-18))
        s_min = np.sqrt(np.maximum((e - disc) / 2, 1e-18))
        s_eff = s_min**0.7 * s_max**0.3  # pixels per texel, weighted towards the compressed axis
        tex_id = w.texture_id[idx]
        lvl = np.floor(-np.log2(s_eff) + 0.5 + self.mip_bias)
        lvl = np.clip(lvl, 0, self.n_levels[tex_id] - 1).astype(np.int64)
        sc = self.level_scale[tex_id, lvl]  # (M, 2)
        shp = self.level_shape[tex_id, lvl]
        ix0 = np.floor(rect[:, 0] * sc[:, 0]).astype(np.int64)
        iy0 = np.floor(rect[:, 1] * sc[:, 1]).astype(np.int64)
        ix1 = np.minimum(shp[:, 0], np.ceil(rect[:, 2] * sc[:, 0])).astype(np.int64)
        iy1 = np.minimum(shp[:, 1], np.ceil(rect[:, 3] * sc[:, 1])).astype(np.int64)
        ix1 = np.maximum(ix1, ix0 + 1)
        iy1 = np.maximum(iy1, iy0 + 1)
        # H for ROI-local texel indices at the chosen level: base = (roi + i0 - 1 + 0.5) / scale.
        S = np.zeros((len(idx), 3, 3))
        S[:, 0, 0] = 1.0 / sc[:, 0]
        S[:, 1, 1] = 1.0 / sc[:, 1]
        # OpenCV samples texel k at its centre, i.e. continuous level coordinate k + 0.5; the
        # ROI starts one texel before ix0 (padded index ix0 = real index ix0 - 1).
        S[:, 0, 2] = (ix0 - 0.5) / sc[:, 0]
        S[:, 1, 2] = (iy0 - 0.5) / sc[:, 1]
        S[:, 2, 2] = 1.0
        H_roi = H @ S

        # Worst-case overshoot of the padded source ROI beyond the quad's edges (half a texel of
        # the chosen level, in pixels, scaled to the nearest corner): masks are only needed where
        # it exceeds half a pixel (close, magnified quads).
        z_near = np.maximum(cc[..., 2].min(1), near)
        overshoot_px = 0.5 * s_max * (np.abs(h2) / z_near) / np.minimum(sc[:, 0], sc[:, 1])
        need_mask = (overshoot_px > 0.5) if self.exact_edges else np.zeros(len(idx), bool)

        # ---- image-space bounding boxes
        zc = np.maximum(cc[..., 2], near)
        pu = fx * cc[..., 0] / zc + cx
        pv = fy * cc[..., 1] / zc + cy
        bb = np.stack([pu.min(1), pv.min(1), pu.max(1), pv.max(1)], axis=1)
        for m, poly in polys.items():
            qu = fx * poly[:, 0] / poly[:, 2] + cx
            qv = fy * poly[:, 1] / poly[:, 2] + cy
            bb[m] = (qu.min(), qv.min(), qu.max(), qv.max())
        bx0 = np.clip(np.floor(bb[:, 0]), 0, Wc).astype(np.int64)
        by0 = np.clip(np.floor(bb[:, 1]), 0, Hc).astype(np.int64)
        bx1 = np.clip(np.ceil(bb[:, 2]) + 1, 0, Wc).astype(np.int64)
        by1 = np.clip(np.ceil(bb[:, 3]) + 1, 0, Hc).astype(np.int64)
        # dst -> src (inverse) maps: src = inv(Tdst @ H_roi) @ dst
        Tdst = np.zeros((len(idx), 3, 3))
        Tdst[:, 0, 0] = Tdst[:, 1, 1] = Tdst[:, 2, 2] = 1.0
        Tdst[:, 0, 2] = -bx0
        Tdst[:, 1, 2] = -by0
        Hd = Tdst @ H_roi
        dets = np.linalg.det(Hd)
        ok = (bx1 > bx0) & (by1 > by0) & np.isfinite(dets) & (np.abs(dets) > 1e-12 * np.abs(Hd).max(axis=(1, 2)) ** 3)
        ok &= ~clipped | np.isin(np.arange(len(idx)), list(polys.keys()))
        Hinv = np.zeros_like(Hd)
        if ok.any():
            Hinv[ok] = np.linalg.inv(Hd[ok])

        # ---- draw order: ground layers by (layer, order); then far to near; enclosure (inside) last
        layer = w.layer[idx]
        inside = [e for e, enc in enumerate(w.enclosures) if enc.contains(p)]
        enc_last = np.isin(w.enclosure[idx], inside) if inside else np.zeros(len(idx), bool)
        ground = layer < LAYER_SORTED
        key_ground = layer * 10_000_000 + w.order[idx]
        g_idx = np.flatnonzero(ground & ok)
        g_idx = g_idx[np.argsort(key_ground[g_idx], kind="stable")]
        s_mask = ~ground & ok
        s_idx = np.flatnonzero(s_mask & ~enc_last)
        s_idx = s_idx[np.argsort(-dist_v[s_idx], kind="stable")]
        e_idx = np.flatnonzero(s_mask & enc_last)
        e_idx = e_idx[np.argsort(-dist_v[e_idx], kind="stable")]
        order = np.concatenate([g_idx, s_idx, e_idx])
        # Aerial perspective: fade to the haze with distance (fully hazy at far_m: no popping).
        if self.fog_start_m is not None and self.far_m > self.fog_start_m:
            fog = np.clip((dist_v - self.fog_start_m) / (self.far_m - self.fog_start_m), 0.0, 1.0) ** 1.5
        else:
            fog = np.zeros(len(idx))
        fogl = fog.tolist()
        haze = self._haze

        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        transparent = cv2.BORDER_TRANSPARENT
        levels = self._padded
        tl, ll = tex_id.tolist(), lvl.tolist()
        bx0l, by0l, bx1l, by1l = bx0.tolist(), by0.tolist(), bx1.tolist(), by1.tolist()
        ix0l, iy0l, ix1l, iy1l = ix0.tolist(), iy0.tolist(), ix1.tolist(), iy1.tolist()
        n_clipped = 0
        maskl = need_mask.tolist()
        # Outlines of unclipped quads relative to their boxes, 1/16 px fixed point (fillConvexPoly).
        quad_pts16 = np.clip(
            np.rint(np.stack([pu - bx0[:, None], pv - by0[:, None]], axis=2) * 16.0), -2.0e7, 2.0e7
        ).astype(np.int32)
        for m in order.tolist():
            src = levels[tl[m]][ll[m]][iy0l[m] : iy1l[m] + 2, ix0l[m] : ix1l[m] + 2]
            f = fogl[m]
            if f > 0.004:
                if src.ndim == 2:
                    src = cv2.convertScaleAbs(src, alpha=1.0 - f, beta=f * float(haze[0]))
                else:
                    src = cv2.transform(src, np.hstack([np.eye(3) * (1.0 - f), (f * haze)[:, None]]))
            x0_, y0_, x1_, y1_ = bx0l[m], by0l[m], bx1l[m], by1l[m]
            roi = canvas[y0_:y1_, x0_:x1_]
            poly = polys.get(m)
            if poly is None:
                if not maskl[m]:
                    cv2.warpPerspective(
                        src, Hinv[m], (x1_ - x0_, y1_ - y0_), dst=roi, flags=flags, borderMode=transparent
                    )
                    continue
                pts = quad_pts16[m]
            else:
                n_clipped += 1
                qu = fx * poly[:, 0] / poly[:, 2] + cx - x0_
                qv = fy * poly[:, 1] / poly[:, 2] + cy - y0_
                pts = np.clip(np.stack([qu, qv], axis=1) * 16.0, -2.0e7, 2.0e7).astype(np.int32)
            # The exact projected outline is the mask: the source ROI carries one extra texel
            # on each side (so no pixel inside the quad is skipped by BORDER_TRANSPARENT), which
            # would otherwise overshoot the quad's edges by half a texel.
            mask = np.zeros((y1_ - y0_, x1_ - x0_), np.uint8)
            cv2.fillConvexPoly(mask, pts, 255, lineType=cv2.LINE_8, shift=4)
            patch = roi.copy()
            cv2.warpPerspective(src, Hinv[m], (x1_ - x0_, y1_ - y0_), dst=patch, flags=flags, borderMode=transparent)
            cv2.copyTo(patch, mask, roi)
        self.stats = {
            "candidates": int(sel.sum()),
            "drawn": int(len(order)),
            "clipped": n_clipped,
            "masked": int(need_mask[order].sum()),
        }
        return self._finish(canvas)

    def _finish(self, canvas: np.ndarray) -> np.ndarray:
        img = canvas
        if self._maps is not None:
            img = cv2.remap(canvas, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if self.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma_px, borderType=cv2.BORDER_REPLICATE)
        return img

    @property
    def texture_bytes(self) -> int:
        """Bytes held by this renderer's mip pyramids."""
        return int(sum(im.nbytes for lv in self._padded for im in lv))
