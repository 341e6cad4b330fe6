"""Visual front-end: corner detection, KLT tracking and outlier rejection (paper section 3.1.2).

The pipeline per image follows VINS-Mono's ``feature_tracker``:

1. validate the image (type, size against the intrinsics, black / saturated / tiny): a bad
   image ends every track and is reported in :attr:`TrackedFrame.status`, never raised;
2. optional CLAHE histogram equalisation;
3. pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``) from the previous image, then back
   again (forward-backward check: the round trip must return within ``frontend.fb_max_error_px``);
4. undistortion (``cv2.undistortPoints``, plumb_bob / rational_polynomial; ``cv2.fisheye`` for
   equidistant) and a fundamental-matrix RANSAC (``frontend.ransac_threshold_px``, ~1 px) on the
   undistorted points re-projected into a virtual pinhole camera of focal
   ``frontend.virtual_focal_px`` (460 px, VINS-Mono's choice, so thresholds do not depend on the lens);
5. a minimum-distance mask around the surviving tracks (older tracks win) and new
   Shi-Tomasi corners (``cv2.goodFeaturesToTrack``) up to ``frontend.max_features``;
6. keyframe selection: first frame, mean parallax since the last keyframe
   >= ``frontend.keyframe_parallax_px`` (virtual-pinhole pixels) or fewer than ``frontend.keyframe_min_tracked``
   tracked features.

Everything is deterministic (no random state; OpenCV's RANSAC uses a fixed seed per call).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from gvio.estimator.config import VioConfig, VioFrontendConfig
from gvio.estimator.types import CameraFrame, CameraIntrinsics

log = logging.getLogger(__name__)

__all__ = ["FeatureTracker", "TrackedFrame", "check_image", "undistort_points"]

#: statuses meaning the image itself was unusable (tracks are ended)
BAD_IMAGE_STATUSES = (
    "bad_image",
    "bad_image_type",
    "tiny_image",
    "size_mismatch",
    "black_image",
    "saturated",
)


@dataclass(frozen=True)
class TrackedFrame:
    """Features of one image after tracking.

    Arrays are aligned (index i is one feature), ordered by ascending ``ids``.

    * ``ids`` (int64, N): track ids, unique over the tracker's life, never reused.
    * ``uv_px`` (N, 2): measured (distorted) pixel coordinates.
    * ``xy_norm`` (N, 2): undistorted normalised image coordinates (the point is (x, y, 1) in
      the camera optical frame).
    * ``ages`` (int, N): number of frames the feature has been seen in, this one included
      (1 for a new corner).
    * ``n_tracked``: features carried over from the previous image (passed KLT, the
      forward-backward check and RANSAC); ``n_new``: corners detected in this image.
    * ``ransac_inlier_ratio``: RANSAC inliers / candidates, NaN when RANSAC was not run (fewer
      than 8 candidates, or all flow below the threshold, where F is degenerate).
    * ``mean_parallax_px``: mean displacement of the features shared with the last keyframe,
      in virtual-pinhole pixels (``config.frontend.virtual_focal_px``); 0 when none are shared.
    * ``is_keyframe``; ``status``: ``"ok"``, ``"too_few_features"`` (< ``frontend.min_features_ok``),
      ``"no_features"``, or a bad image: ``"black_image"``, ``"saturated"``, ``"tiny_image"``,
      ``"size_mismatch"``, ``"bad_image"`` (not a 2-D array), ``"bad_image_type"``.
    """

    t_ns: int
    ids: np.ndarray
    uv_px: np.ndarray
    xy_norm: np.ndarray
    ages: np.ndarray
    n_tracked: int
    n_new: int
    ransac_inlier_ratio: float
    mean_parallax_px: float
    is_keyframe: bool
    status: str
    n_lost_klt: int = 0  # KLT status 0 or left the image
    n_rejected_fb: int = 0  # failed the forward-backward check
    n_rejected_ransac: int = 0  # fundamental-matrix outliers
    frame_index: int = 0  # images seen by the tracker, this one included (1-based)

    @property
    def n_features(self) -> int:
        return int(self.ids.shape[0])

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def undistort_points(intrinsics: CameraIntrinsics, uv_px: np.ndarray) -> np.ndarray:
    """Distorted pixels (N, 2) -> undistorted normalised coordinates (N, 2), float64.

    Supports ``plumb_bob`` (k1 k2 p1 p2 k3), ``rational_polynomial`` (8 coefficients) and
    ``equidistant`` (fisheye k1..k4); raises ``ValueError`` for another model.
    """
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    if uv.shape[0] == 0:
        return np.zeros((0, 2))
    model = intrinsics.distortion_model
    dist = intrinsics.dist_coeffs
    if model in ("plumb_bob", "rational_polynomial", "none", ""):
        if dist.size == 0 or not np.any(dist):
            return np.column_stack(
                (
                    (uv[:, 0] - intrinsics.cx_px) / intrinsics.fx_px,
                    (uv[:, 1] - intrinsics.cy_px) / intrinsics.fy_px,
                )
            )
        out = cv2.undistortPoints(uv.reshape(-1, 1, 2), intrinsics.K, dist)
        return out.reshape(-1, 2).astype(np.float64)
    if model in ("equidistant", "fisheye", "kannala_brandt"):
        d = np.zeros(4)
        d[: min(4, dist.size)] = dist[:4]
        out = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), intrinsics.K, d)
        return out.reshape(-1, 2).astype(np.float64)
    raise ValueError(f"unsupported camera distortion model {model!r} (plumb_bob, rational_polynomial, equidistant)")


def check_image(
    image: object, intrinsics: CameraIntrinsics, config: VioFrontendConfig
) -> tuple[np.ndarray | None, str]:
    """Validate and convert an image to 2-D uint8; returns (image or None, status)."""
    if not isinstance(image, np.ndarray):
        return None, "bad_image"
    img = image
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3 and img.shape[2] in (3, 4) and img.dtype == np.uint8:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.ndim != 2:
        return None, "bad_image"
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        return None, "bad_image_type"
    h, w = img.shape
    if min(h, w) < config.min_image_size_px:
        return None, "tiny_image"
    if (w, h) != (intrinsics.width_px, intrinsics.height_px):
        return None, "size_mismatch"
    img = np.ascontiguousarray(img)
    # Pixel counts only where the mean allows the verdict (exact, ~15x cheaper on normal images):
    # a fraction f of pixels <= dark needs mean <= f*dark + (1-f)*255, one >= bright needs mean >= f*bright.
    f, n = config.bad_image_fraction, float(img.size)
    mean = cv2.mean(img)[0]
    if mean <= f * config.dark_level + (1.0 - f) * 255.0 + 1e-9:
        dark = cv2.threshold(img, config.dark_level, 1, cv2.THRESH_BINARY_INV)[1]
        if cv2.countNonZero(dark) / n >= f:
            return None, "black_image"
    if mean >= f * config.bright_level - 1e-9:
        bright = cv2.threshold(img, config.bright_level - 1, 1, cv2.THRESH_BINARY)[1]
        if cv2.countNonZero(bright) / n >= f:
            return None, "saturated"
    return img, "ok"


def spaced_tracks(uv_px: np.ndarray, order: np.ndarray, radius_px: float) -> np.ndarray:
    """Which tracks to keep so that none lies within ``radius_px`` of a kept one earlier in
    ``order`` (a greedy pass in that order, on pixel centres rounded to integers); a bool mask."""
    n = uv_px.shape[0]
    p = np.round(uv_px[order]).astype(np.float64)
    dx = p[:, 0, None] - p[None, :, 0]
    dy = p[:, 1, None] - p[None, :, 1]
    rank = np.arange(n)
    close = (dx * dx + dy * dy <= radius_px * radius_px) & (rank[:, None] < rank[None, :])  # [i, j]: j later, near
    # Decided in rounds, each vectorised: a track with a kept one earlier nearby is dropped; one
    # whose earlier neighbours are all dropped is kept (the first undecided one always is).
    kept = ~close.any(axis=0)
    dropped = np.zeros(n, bool)
    while not np.all(kept | dropped):
        dropped |= ~kept & (close & kept[:, None]).any(axis=0)
        kept |= ~dropped & ~(close & ~dropped[:, None]).any(axis=0)
    keep_sorted = kept
    keep = np.zeros(n, bool)
    keep[order[keep_sorted]] = True
    return keep


def detection_mask(uv_px: np.ndarray, shape: tuple[int, int], radius_px: float) -> np.ndarray:
    """uint8 mask for new corners: 0 within ``radius_px`` of a track and on a 2-pixel border."""
    h, w = shape
    mask = np.full((h, w), 255, np.uint8)
    border = 2
    mask[:border, :] = 0
    mask[-border:, :] = 0
    mask[:, :border] = 0
    mask[:, -border:] = 0
    r = max(1, round(radius_px))
    for x, y in np.round(uv_px).astype(np.int64):
        cv2.circle(mask, (int(x), int(y)), r, 0, -1)
    return mask


class FeatureTracker:
    """KLT feature tracker for one monocular camera; call :meth:`track` on each image in order."""

    def __init__(self, intrinsics: CameraIntrinsics, config: VioConfig | None = None) -> None:
        self.intrinsics = intrinsics
        self.config = config or VioConfig()
        undistort_points(intrinsics, np.zeros((1, 2)))  # fail fast on an unsupported model
        c = self.config.frontend
        self._win = (c.klt_window_px, c.klt_window_px)
        self._criteria = (
            cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
            c.klt_max_iterations,
            c.klt_epsilon,
        )
        self._clahe = cv2.createCLAHE(clipLimit=c.clahe_clip_limit, tileGridSize=(c.clahe_tile_grid,) * 2)
        self._virtual_c = np.array([intrinsics.width_px / 2.0, intrinsics.height_px / 2.0])
        if c.opencv_threads > 0:
            cv2.setNumThreads(c.opencv_threads)
        self._next_id = 0
        self._frame_index = 0
        self._reset_tracks()

    # ----------------------------------------------------------------------------------------
    def _reset_tracks(self) -> None:
        self._prev_img: np.ndarray | None = None
        self._uv = np.zeros((0, 2), np.float32)
        self._xy = np.zeros((0, 2))
        self._ids = np.zeros(0, np.int64)
        self._ages = np.zeros(0, np.int64)
        self._kf_ids: np.ndarray | None = None
        self._kf_xy = np.zeros((0, 2))

    def reset(self) -> None:
        """End every track (ids keep increasing); the next image starts afresh as a keyframe."""
        self._reset_tracks()

    @property
    def n_active(self) -> int:
        return int(self._ids.shape[0])

    def _virtual(self, xy: np.ndarray) -> np.ndarray:
        return xy * self.config.frontend.virtual_focal_px + self._virtual_c

    def _empty(self, t_ns: int, status: str) -> TrackedFrame:
        return TrackedFrame(
            t_ns=int(t_ns),
            ids=np.zeros(0, np.int64),
            uv_px=np.zeros((0, 2)),
            xy_norm=np.zeros((0, 2)),
            ages=np.zeros(0, np.int64),
            n_tracked=0,
            n_new=0,
            ransac_inlier_ratio=float("nan"),
            mean_parallax_px=0.0,
            is_keyframe=False,
            status=status,
            frame_index=self._frame_index,
        )

    def _detect(self, img: np.ndarray, tracks_uv_px: np.ndarray, want: int) -> np.ndarray:
        """Shi-Tomasi corners at least ``frontend.min_feature_distance_px`` from every track and
        off a 2-pixel border; on a pyrDown image when wide."""
        c = self.config.frontend
        scale = 1
        small = img
        while small.shape[1] > c.detect_max_width_px and min(small.shape) >= 2 * c.min_image_size_px:
            small = cv2.pyrDown(small)
            scale *= 2
        r_px = float(round(c.min_feature_distance_px))
        small_mask = detection_mask((tracks_uv_px + 0.5) / scale - 0.5, small.shape, r_px / scale)
        corners = cv2.goodFeaturesToTrack(
            small, want, c.feature_quality_level, c.min_feature_distance_px / scale, mask=small_mask
        )
        if corners is None or not len(corners):
            return np.zeros((0, 2), np.float32)
        pts: np.ndarray = corners.reshape(-1, 2).astype(np.float32)
        if scale > 1:
            # pyrDown pixel centres: full = (small + 0.5) * scale - 0.5; refine at full resolution.
            pts = (pts + 0.5) * scale - 0.5
            pts = np.clip(pts, [0, 0], [img.shape[1] - 1, img.shape[0] - 1]).astype(np.float32)
            w = max(2, scale)
            pts = cv2.cornerSubPix(
                img,
                pts.reshape(-1, 1, 2),
                (w, w),
                (-1, -1),
                (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.03),
            ).reshape(-1, 2)
            # Keep only corners that stayed clear of the tracks and the border after refinement.
            h, w = img.shape
            q = np.round(pts)
            ok = (q[:, 0] >= 2) & (q[:, 0] <= w - 3) & (q[:, 1] >= 2) & (q[:, 1] <= h - 3)
            if tracks_uv_px.shape[0]:
                d2 = np.sum((q[:, None, :] - np.round(tracks_uv_px)[None, :, :]) ** 2, axis=2)
                ok &= d2.min(axis=1) > r_px * r_px
            pts = pts[ok]
        return pts.astype(np.float32)

    # ----------------------------------------------------------------------------------------
    def track(self, frame: CameraFrame) -> TrackedFrame:
        """Track the previous features into ``frame``, reject outliers, add new corners."""
        c = self.config.frontend
        self._frame_index += 1
        img, status = check_image(frame.image_gray, self.intrinsics, c)
        if img is None:
            if self.n_active:
                log.debug("image at %d ns: %s, ending %d tracks", frame.t_ns, status, self.n_active)
            self._reset_tracks()
            return self._empty(frame.t_ns, status)
        if c.use_clahe:
            img = self._clahe.apply(img)
        h, w = img.shape

        uv, xy, ids, ages = self._uv, self._xy, self._ids, self._ages
        n_lost = n_fb = n_ransac = 0
        inlier_ratio = float("nan")
        if self._prev_img is not None and uv.shape[0] > 0:
            p0 = uv.reshape(-1, 1, 2)
            p1, st1, _ = cv2.calcOpticalFlowPyrLK(
                self._prev_img,
                img,
                p0,
                None,
                winSize=self._win,
                maxLevel=c.klt_pyramid_levels,
                criteria=self._criteria,
            )
            p0b, st2, _ = cv2.calcOpticalFlowPyrLK(
                img,
                self._prev_img,
                p1,
                p0.copy(),
                winSize=self._win,
                maxLevel=c.fb_pyramid_levels,
                criteria=self._criteria,
                flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
            )
            p1 = p1.reshape(-1, 2)
            inside = (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
            klt_ok = (st1.ravel() == 1) & inside & np.all(np.isfinite(p1), axis=1)
            fb_err = np.linalg.norm(p0b.reshape(-1, 2) - uv, axis=1)
            fb_ok = klt_ok & (st2.ravel() == 1) & (fb_err <= c.fb_max_error_px)
            n_lost = int(np.count_nonzero(~klt_ok))
            n_fb = int(np.count_nonzero(klt_ok & ~fb_ok))
            prev_xy = xy[fb_ok]
            uv, ids, ages = p1[fb_ok].astype(np.float32), ids[fb_ok], ages[fb_ok] + 1
            xy = undistort_points(self.intrinsics, uv)
            finite = np.all(np.isfinite(xy), axis=1)
            if not np.all(finite):  # undistortion diverged (outside the lens model's range)
                n_lost += int(np.count_nonzero(~finite))
                uv, xy, ids, ages, prev_xy = (
                    uv[finite],
                    xy[finite],
                    ids[finite],
                    ages[finite],
                    prev_xy[finite],
                )
            if uv.shape[0] >= 8:
                v0 = self._virtual(prev_xy)
                v1 = self._virtual(xy)
                if np.max(np.linalg.norm(v1 - v0, axis=1)) > c.ransac_threshold_px:
                    try:
                        _, mask = cv2.findFundamentalMat(
                            v0, v1, cv2.FM_RANSAC, c.ransac_threshold_px, c.ransac_confidence
                        )
                    except cv2.error as exc:  # degenerate configuration: keep the tracks
                        log.debug("findFundamentalMat failed: %s", exc)
                        mask = None
                    if mask is not None and mask.shape[0] == uv.shape[0]:
                        inl = mask.ravel().astype(bool)
                        n_ransac = int(np.count_nonzero(~inl))
                        inlier_ratio = float(np.count_nonzero(inl)) / float(inl.shape[0])
                        uv, xy, ids, ages = uv[inl], xy[inl], ids[inl], ages[inl]
        n_tracked = int(ids.shape[0])

        # Minimum distance between tracks: older tracks first (ties: lower id), VINS-Mono's setMask.
        # A track is dropped when it comes within 0.8 * min distance of an older one (the slack
        # keeps corners that sub-pixel refinement moved by a pixel or two).
        min_distance_px = c.min_feature_distance_px
        if n_tracked:
            keep = spaced_tracks(uv, np.lexsort((ids, -ages)), max(1.0, round(0.8 * min_distance_px)))
            uv, xy, ids, ages = uv[keep], xy[keep], ids[keep], ages[keep]
            n_tracked = int(ids.shape[0])

        n_new = 0
        want = c.max_features - n_tracked
        if want >= max(1, c.detect_min_missing):
            corners = self._detect(img, uv, want)
            if corners.shape[0]:
                n_new = int(corners.shape[0])
                new_ids = np.arange(self._next_id, self._next_id + n_new, dtype=np.int64)
                self._next_id += n_new
                uv = np.vstack([uv, corners])
                xy = np.vstack([xy, undistort_points(self.intrinsics, corners)])
                ids = np.concatenate([ids, new_ids])
                ages = np.concatenate([ages, np.ones(n_new, np.int64)])
        ok_xy = np.all(np.isfinite(xy), axis=1)
        if not np.all(ok_xy):
            uv, xy, ids, ages = uv[ok_xy], xy[ok_xy], ids[ok_xy], ages[ok_xy]
        # Parallax against the last keyframe (ids are ascending in both).
        parallax = 0.0
        if self._kf_ids is not None and self._kf_ids.size and ids.size:
            _, ia, ib = np.intersect1d(ids, self._kf_ids, assume_unique=True, return_indices=True)
            if ia.size:
                d = np.linalg.norm(xy[ia] - self._kf_xy[ib], axis=1)
                parallax = float(np.mean(d) * c.virtual_focal_px)
        n_total = int(ids.shape[0])
        if n_total == 0:
            status = "no_features"
        elif n_total < c.min_features_ok:
            status = "too_few_features"
        is_kf = n_total > 0 and (
            self._kf_ids is None or parallax >= c.keyframe_parallax_px or n_tracked < c.keyframe_min_tracked
        )
        if is_kf:
            self._kf_ids, self._kf_xy = ids.copy(), xy.copy()

        self._prev_img = img  # (the Python binding takes images, not prebuilt pyramids)
        self._uv, self._xy, self._ids, self._ages = uv, xy, ids, ages
        return TrackedFrame(
            t_ns=int(frame.t_ns),
            ids=ids.copy(),
            uv_px=uv.astype(np.float64),
            xy_norm=xy.copy(),
            ages=ages.copy(),
            n_tracked=n_tracked,
            n_new=n_new,
            ransac_inlier_ratio=inlier_ratio,
            mean_parallax_px=parallax,
            is_keyframe=bool(is_kf),
            status=status,
            n_lost_klt=n_lost,
            n_rejected_fb=n_fb,
            n_rejected_ransac=n_ransac,
            frame_index=self._frame_index,
        )
