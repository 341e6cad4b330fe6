"""Front-end on synthetic image sequences with known motion, and on bad input."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gvio.estimator.config import VioConfig
from gvio.estimator.types import CameraFrame, CameraIntrinsics
from gvio.estimator.vio.frontend import FeatureTracker, TrackedFrame, spaced_tracks, undistort_points

W, H, F = 800, 600, 400.0  # the paper's CARLA camera: 800x600, 90 deg FOV
INTR = CameraIntrinsics(W, H, F, F, W / 2.0, H / 2.0)
TEX = 2000  # texture pixels
TEX_M = 0.025  # metres per texture pixel (no aliasing at 9 m)


def texture(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (TEX // 8, TEX // 8)).astype(np.uint8)
    tex = cv2.resize(small, (TEX, TEX), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(tex, (0, 0), 1.5)


class Plane:
    """A textured rectangle: texture (u, v) -> world point o + u a + v b, u, v in [0, TEX)."""

    def __init__(self, seed: int, corner: np.ndarray, a_dir, b_dir, m_per_px: float = TEX_M) -> None:
        self.tex = texture(seed)
        self.a = m_per_px * np.asarray(a_dir, float)
        self.b = m_per_px * np.asarray(b_dir, float)
        self.o = np.asarray(corner, float)
        self.valid = np.full((TEX, TEX), 255, np.uint8)

    def H(self, R_cam_world: np.ndarray, t_cam_world: np.ndarray) -> np.ndarray:
        """Homography texture (u, v, 1) -> image pixels of the camera X_c = R X_w + t."""
        M = np.column_stack([R_cam_world @ self.a, R_cam_world @ self.b, R_cam_world @ self.o + t_cam_world])
        return INTR.K @ M

    def depth(self, R, t) -> np.ndarray:
        """Per-pixel depth of this plane in the camera (inf where not visible)."""
        n = R @ np.cross(self.a, self.b)
        d = float(n @ (R @ self.o + t))
        gx, gy = np.meshgrid((np.arange(W) - INTR.cx_px) / F, (np.arange(H) - INTR.cy_px) / F)
        denom = n[0] * gx + n[1] * gy + n[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = d / denom
        inside = cv2.warpPerspective(self.valid, self.H(R, t), (W, H), flags=cv2.INTER_NEAREST, borderValue=0) > 0
        return np.where(inside & (z > 0.1), z, np.inf)


class Scene:
    """Several textured planes at different depths (a non-degenerate fundamental matrix):
    a ground plane 1.5 m below the camera, a far wall at 14 m, a near wall on the left at
    4-5 m, and a box face in the middle at 7 m. Rendered with a z-buffer."""

    def __init__(self, seed: int = 0) -> None:
        ex, ey, ez = np.eye(3)
        self.planes = [
            Plane(seed, np.array([-25.0, 1.5, 2.0]), ex, ez, 0.025),  # ground (y down = below)
            Plane(seed + 1, np.array([-25.0, -20.0, 14.0]), ex, ey, 0.025),  # far wall
            Plane(seed + 2, np.array([-1.2, -20.0, 4.0]) + 0.0, -ex * 0.8 + ez * 0.6, ey, 0.012),  # near left wall
            Plane(seed + 3, np.array([0.6, -1.5, 7.0]), ex, ey, 0.006),  # box face 12 x 12 m... cropped below
        ]
        box = self.planes[3]
        box.valid[:] = 0
        box.valid[: int(2.5 / 0.006), : int(1.8 / 0.006)] = 255  # a 1.8 m wide, 2.5 m tall face

    def _labels(self, k: int, **kw) -> tuple[np.ndarray, np.ndarray]:
        Rt = pose(k, **kw)
        depths = np.stack([p.depth(*Rt) for p in self.planes])
        lab = np.argmin(depths, axis=0)
        lab[~np.isfinite(np.min(depths, axis=0))] = -1
        return lab, depths

    def render(self, k: int, **kw) -> np.ndarray:
        Rt = pose(k, **kw)
        lab, _ = self._labels(k, **kw)
        out = np.zeros((H, W), np.uint8)
        for i, p in enumerate(self.planes):
            img = cv2.warpPerspective(p.tex, p.H(*Rt), (W, H), flags=cv2.INTER_LINEAR, borderValue=0)
            out[lab == i] = img[lab == i]
        return out

    def truth(self, k_from: int, k_to: int, uv: np.ndarray, margin_px: int = 12, **kw):
        """True positions in k_to of points uv of k_from; valid = away from occlusion edges."""
        lab0, _ = self._labels(k_from, **kw)
        lab1, _ = self._labels(k_to, **kw)
        ker = np.ones((2 * margin_px + 1, 2 * margin_px + 1), np.uint8)
        out = np.zeros_like(uv, dtype=float)
        valid = np.zeros(len(uv), bool)
        xi0 = np.clip(np.round(uv).astype(int), 0, [W - 1, H - 1])
        for i, p in enumerate(self.planes):
            in0 = cv2.erode((lab0 == i).astype(np.uint8), ker) > 0
            in1 = cv2.erode((lab1 == i).astype(np.uint8), ker) > 0
            Hm = p.H(*pose(k_to, **kw)) @ np.linalg.inv(p.H(*pose(k_from, **kw)))
            q = np.column_stack([uv, np.ones(len(uv))]) @ Hm.T
            q = q[:, :2] / q[:, 2:]
            xi1 = np.clip(np.round(q).astype(int), 0, [W - 1, H - 1])
            inside = (q[:, 0] >= 0) & (q[:, 0] < W) & (q[:, 1] >= 0) & (q[:, 1] < H)
            on = in0[xi0[:, 1], xi0[:, 0]] & in1[xi1[:, 1], xi1[:, 0]] & inside
            out[on] = q[on]
            valid |= on
        return out, valid


def pose(k: int, step_m: float = 0.12, yaw_rad: float = 0.004) -> tuple[np.ndarray, np.ndarray]:
    """Camera k of a smooth path: forward and sideways motion with a slow yaw."""
    R = Rotation.from_euler("y", yaw_rad * k).as_matrix()  # camera from world
    c = np.array([0.3 * step_m * k, 0.0, step_m * k])  # camera centre in world
    return R, -R @ c


def essential(k_from: int, k_to: int, **kw) -> np.ndarray:
    R1, t1 = pose(k_from, **kw)
    R2, t2 = pose(k_to, **kw)
    R = R2 @ R1.T
    t = t2 - R @ t1
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return tx @ R


def epipolar_px(E: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Distance (pixels at focal F) of x2 from the epipolar line of x1 (normalised coords)."""
    h1 = np.column_stack([x1, np.ones(len(x1))])
    h2 = np.column_stack([x2, np.ones(len(x2))])
    lines = h1 @ E.T
    return np.abs(np.sum(h2 * lines, axis=1)) / np.linalg.norm(lines[:, :2], axis=1) * F


@pytest.fixture(scope="module")
def plane() -> Scene:
    return Scene(0)


@pytest.fixture(scope="module")
def sequence(plane):
    """Six frames tracked on the plane, with the tracker's outputs."""
    tr = FeatureTracker(INTR, VioConfig())
    frames = [tr.track(CameraFrame(k * 50_000_000, plane.render(k))) for k in range(6)]
    return frames


def common(a: TrackedFrame, b: TrackedFrame):
    _, ia, ib = np.intersect1d(a.ids, b.ids, assume_unique=True, return_indices=True)
    return ia, ib


def test_tracks_follow_known_motion(plane, sequence):
    f0, f1 = sequence[0], sequence[1]
    assert f0.status == "ok" and f0.is_keyframe and f0.n_new == 150 and f0.n_tracked == 0
    assert np.isnan(f0.ransac_inlier_ratio)
    ia, ib = common(f0, f1)
    assert ia.size >= 120 and f1.n_tracked == ia.size
    truth, valid = plane.truth(0, 1, f0.uv_px[ia])
    assert np.count_nonzero(valid) >= 100
    err = np.linalg.norm(f1.uv_px[ib] - truth, axis=1)[valid]
    assert np.median(err) < 0.1 and np.percentile(err, 95) < 0.3 and np.max(err) < 1.0
    # Epipolar error (pixels) of all tracked correspondences under the true motion.
    e = epipolar_px(essential(0, 1), f0.xy_norm[ia], f1.xy_norm[ib])
    assert np.median(e) < 0.1 and np.percentile(e, 95) < 0.5 and np.max(e) < 1.5
    assert f1.ransac_inlier_ratio > 0.95


def test_ids_and_ages_stable(plane, sequence):
    for prev, cur in itertools.pairwise(sequence):
        assert np.all(np.diff(cur.ids) > 0)  # unique, ascending
        ia, ib = common(prev, cur)
        assert np.array_equal(cur.ages[ib], prev.ages[ia] + 1)
        new = np.setdiff1d(cur.ids, prev.ids)
        assert new.size == cur.n_new
        assert new.size == 0 or new.min() > prev.ids.max()
        assert np.all(cur.ages[np.isin(cur.ids, new)] == 1)
        assert cur.n_features <= 150
    last = sequence[-1]
    first_ids = set(sequence[0].ids.tolist())
    survivors = [i for i, a in zip(last.ids, last.ages) if i in first_ids]
    assert len(survivors) >= 80  # most tracks last five frames
    assert np.all(last.ages[np.isin(last.ids, survivors)] == 6)


def test_long_tracks_keep_epipolar_consistency(sequence):
    f0, f5 = sequence[0], sequence[5]
    ia, ib = common(f0, f5)
    e = epipolar_px(essential(0, 5), f0.xy_norm[ia], f5.xy_norm[ib])
    assert np.percentile(e, 95) < 0.5


def test_keyframes_by_parallax(sequence):
    # 0.12 m steps toward a plane ~8 m away: a few px per frame; keyframe when >= 10 px.
    par = [f.mean_parallax_px for f in sequence]
    kf = [f.is_keyframe for f in sequence]
    assert kf[0]
    for p, k in zip(par[1:], kf[1:]):
        assert k == (p >= VioConfig().frontend.keyframe_parallax_px)
    assert not all(kf[1:]) and any(kf[1:])
    assert 0.0 < par[1] < 10.0


def test_outliers_rejected(plane):
    # A keyframe-sized step (0.3 m: ~10 px mean parallax), so that F is well conditioned.
    kw = {"step_m": 0.3}
    tr = FeatureTracker(INTR, VioConfig())
    img0 = plane.render(0, **kw)
    img1 = plane.render(1, **kw).copy()
    f0 = tr.track(CameraFrame(0, img0))
    # An independently moving object: a patch of the far wall slides 12 px sideways, across
    # the epipolar lines there (KLT follows it consistently both ways: RANSAC must reject it)
    img1[40:200, 412:652] = img0[40:200, 400:640]
    # ... and a region whose texture changes completely (the forward-backward check's case).
    img1[380:560, 40:300] = texture(99)[:180, :260]
    f1 = tr.track(CameraFrame(50_000_000, img1))
    assert f1.status == "ok"
    moved = (f0.uv_px[:, 0] > 405) & (f0.uv_px[:, 0] < 635) & (f0.uv_px[:, 1] > 45) & (f0.uv_px[:, 1] < 195)
    assert np.count_nonzero(moved) >= 10
    assert not np.any(np.isin(f0.ids[moved], f1.ids))
    assert f1.n_rejected_ransac >= np.count_nonzero(moved) - 2  # a few fail KLT/FB first
    changed = (f0.uv_px[:, 0] > 45) & (f0.uv_px[:, 0] < 295) & (f0.uv_px[:, 1] > 385) & (f0.uv_px[:, 1] < 555)
    assert np.count_nonzero(changed) >= 5
    assert not np.any(np.isin(f0.ids[changed], f1.ids))
    assert f1.n_rejected_fb + f1.n_lost_klt >= 5
    # Every surviving track away from occlusion edges is where the geometry says.
    ia, ib = common(f0, f1)
    truth, valid = plane.truth(0, 1, f0.uv_px[ia], **kw)
    assert np.count_nonzero(valid) >= 50
    err = np.linalg.norm(f1.uv_px[ib] - truth, axis=1)[valid]
    assert np.max(err) < 1.0, np.sort(err)[-5:]
    e = epipolar_px(essential(0, 1, **kw), f0.xy_norm[ia], f1.xy_norm[ib])
    assert np.percentile(e, 95) < 1.0


def test_deterministic(plane):
    imgs = [plane.render(k) for k in range(3)]
    outs = []
    for _ in range(2):
        tr = FeatureTracker(INTR, VioConfig())
        outs.append([tr.track(CameraFrame(k, im)) for k, im in enumerate(imgs)])
    for a, b in zip(*outs):
        assert np.array_equal(a.ids, b.ids)
        assert np.array_equal(a.uv_px, b.uv_px)
        assert np.array_equal(a.xy_norm, b.xy_norm)
        assert a.is_keyframe == b.is_keyframe and a.mean_parallax_px == b.mean_parallax_px


def test_undistort_inverts_plumb_bob():
    intr = CameraIntrinsics(W, H, F, F * 1.01, 401.0, 298.0, "plumb_bob", (-0.28, 0.07, 1e-4, -2e-4, 0.0))
    rng = np.random.default_rng(0)
    xy = rng.uniform([-0.8, -0.6], [0.8, 0.6], (200, 2))
    pts3 = np.column_stack([xy, np.ones(200)])
    uv, _ = cv2.projectPoints(pts3, np.zeros(3), np.zeros(3), intr.K, intr.dist_coeffs)
    back = undistort_points(intr, uv.reshape(-1, 2))
    assert np.max(np.abs(back - xy)) < 1e-3  # iterative inverse: ~0.4 px at the corners
    assert np.median(np.abs(back - xy)) < 1e-5
    fish = CameraIntrinsics(W, H, F, F, 400.0, 300.0, "equidistant", (0.01, -0.002, 0.0, 0.0))
    uvf, _ = cv2.fisheye.projectPoints(pts3.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), fish.K, fish.dist_coeffs)
    assert np.max(np.abs(undistort_points(fish, uvf.reshape(-1, 2)) - xy)) < 1e-5
    with pytest.raises(ValueError, match="distortion model"):
        FeatureTracker(CameraIntrinsics(W, H, F, F, 400, 300, "mystery", (0.1,)), VioConfig())


def test_distorted_camera_tracks_with_small_epipolar_error(plane):
    # Render through a plumb_bob lens: remap the pinhole image with the distortion.
    intr = CameraIntrinsics(W, H, F, F, W / 2.0, H / 2.0, "plumb_bob", (-0.2, 0.04, 0.0, 0.0, 0.0))
    gx, gy = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    und = undistort_points(intr, np.column_stack([gx.ravel(), gy.ravel()]))
    map_x = (und[:, 0] * F + W / 2.0).reshape(H, W).astype(np.float32)
    map_y = (und[:, 1] * F + H / 2.0).reshape(H, W).astype(np.float32)
    tr = FeatureTracker(intr, VioConfig())
    fr = [tr.track(CameraFrame(k, cv2.remap(plane.render(k), map_x, map_y, cv2.INTER_LINEAR))) for k in range(2)]
    ia, ib = common(fr[0], fr[1])
    assert ia.size >= 100
    e = epipolar_px(essential(0, 1), fr[0].xy_norm[ia], fr[1].xy_norm[ib])
    assert np.percentile(e, 95) < 0.5


# ---------------------------------------------------------------------------------------------
# Bad input: reported in the status, never a crash
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "image, status",
    [
        (np.zeros((H, W), np.uint8), "black_image"),
        (np.full((H, W), 3, np.uint8), "black_image"),
        (np.full((H, W), 255, np.uint8), "saturated"),
        (np.zeros((10, 12), np.uint8), "tiny_image"),
        (np.zeros((0, 0), np.uint8), "tiny_image"),
        (np.full((480, 640), 128, np.uint8), "size_mismatch"),
        (np.full((H, W), 0.5, np.float32), "bad_image_type"),
        (np.zeros((H, W, 2), np.uint8), "bad_image"),
        (np.zeros(5, np.uint8), "bad_image"),
        (None, "bad_image"),
        (np.full((H, W), 128, np.uint8), "no_features"),
    ],
)
def test_bad_images_reported(plane, image, status):
    tr = FeatureTracker(INTR, VioConfig())
    good = tr.track(CameraFrame(0, plane.render(0)))
    out = tr.track(CameraFrame(1, image))
    assert out.status == status
    assert out.n_features == 0 and not out.is_keyframe and not out.ok
    # The tracker recovers on the next good image: new ids, a keyframe.
    nxt = tr.track(CameraFrame(2, plane.render(1)))
    assert nxt.status == "ok" and nxt.is_keyframe and nxt.n_features > 100
    assert nxt.ids.min() > good.ids.max()


@pytest.mark.parametrize("fraction", [0.5, 0.98, 1.0])
def test_black_and_saturated_verdicts_match_pixel_counts(fraction):
    """The mean-based shortcut decides as counting the pixels would, right at the boundary."""
    from gvio.estimator.vio.frontend import check_image

    c = VioConfig(frontend={"bad_image_fraction": fraction}).frontend
    rng = np.random.default_rng(3)
    n = H * W
    for k in range(40):
        share = rng.uniform(fraction - 0.02, min(1.0, fraction + 0.02))
        img = rng.integers(c.dark_level + 1, c.bright_level, size=n, dtype=np.uint8)
        m = int(round(share * n))
        if k % 2:  # dark pixels (at and below dark_level), the rest mid-grey or bright
            img[:m] = rng.integers(0, c.dark_level + 1, size=m)
            img[m:] = np.where(rng.random(n - m) < 0.5, img[m:], 255)
        else:
            img[:m] = rng.integers(c.bright_level, 256, size=m)
        img = rng.permutation(img).reshape(H, W).astype(np.uint8)
        if np.count_nonzero(img <= c.dark_level) / n >= fraction:
            want = "black_image"
        elif np.count_nonzero(img >= c.bright_level) / n >= fraction:
            want = "saturated"
        else:
            want = "ok"
        assert check_image(img, INTR, c)[1] == want


def test_few_features_and_conversions(plane):
    tr = FeatureTracker(INTR, VioConfig())
    img = np.full((H, W), 128, np.uint8)
    for k in range(4):  # four small squares: a few corners only
        cv2.rectangle(img, (100 + 150 * k, 300), (130 + 150 * k, 330), 20, -1)
    out = tr.track(CameraFrame(0, img))
    assert out.status == "too_few_features" and 0 < out.n_features < VioConfig().frontend.min_features_ok
    # BGR colour and 16-bit images are converted.
    rgb = cv2.cvtColor(plane.render(0), cv2.COLOR_GRAY2BGR)
    assert FeatureTracker(INTR, VioConfig()).track(CameraFrame(0, rgb)).status == "ok"
    img16 = plane.render(0).astype(np.uint16) * 257
    assert FeatureTracker(INTR, VioConfig()).track(CameraFrame(0, img16)).status == "ok"


def test_static_camera_no_parallax(plane):
    tr = FeatureTracker(INTR, VioConfig())
    img = plane.render(0)
    outs = [tr.track(CameraFrame(k, img)) for k in range(4)]
    assert [o.is_keyframe for o in outs] == [True, False, False, False]
    assert all(o.mean_parallax_px < 0.05 for o in outs[1:])
    assert all(o.n_tracked >= 145 and o.n_features == 150 for o in outs[1:])
    assert all(np.isnan(o.ransac_inlier_ratio) for o in outs[1:])  # degenerate: not run


def test_clahe_option_on_a_dim_low_contrast_sequence(plane):
    # A dark, low-contrast camera (values 10..40): CLAHE (VINS-Mono's EQUALIZE) keeps tracking.
    cfg = VioConfig(frontend={"use_clahe": True})
    tr = FeatureTracker(INTR, cfg)
    dim = [(plane.render(k).astype(np.float32) * (30.0 / 255.0) + 10.0).astype(np.uint8) for k in range(2)]
    f0 = tr.track(CameraFrame(0, dim[0]))
    f1 = tr.track(CameraFrame(1, dim[1]))
    assert f0.status == f1.status == "ok" and f1.n_tracked >= 100
    ia, ib = common(f0, f1)
    truth, valid = plane.truth(0, 1, f0.uv_px[ia])
    err = np.linalg.norm(f1.uv_px[ib] - truth, axis=1)[valid]
    assert np.median(err) < 0.15


@pytest.mark.parametrize("seed", range(6))
def test_spaced_tracks_is_the_greedy_pass(seed):
    """The vectorised spacing keeps exactly what the greedy loop over the tracks in order keeps."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 200))
    uv = rng.uniform(0, [800, 600], size=(n, 2))
    order = rng.permutation(n)
    r = 24.0
    expected = np.zeros(n, bool)
    kept_pts: list[np.ndarray] = []
    for i in order:
        p = np.round(uv[i])
        if all(np.sum((p - q) ** 2) > r * r for q in kept_pts):
            expected[i] = True
            kept_pts.append(p)
    assert np.array_equal(spaced_tracks(uv, order, r), expected)
