"""Tests of the simulator's town world and camera renderer (app/sim/world.py, render.py)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from gvio.app.sim.render import Renderer, camera_pose_looking
from gvio.app.sim.town import TownLayout, Zone
from gvio.app.sim.world import World
from gvio.estimator.types import CameraIntrinsics

PAPER_CAMERA = CameraIntrinsics(800, 600, 400.0, 400.0, 400.0, 300.0)  # 90 deg hfov, 800x600
CAM_HEIGHT_M = 1.5
PITCH = TownLayout().pitch_m  # 84 m between street centre lines

# A 3x2 town with a texture-less stretch on street y = 84 (x 88..250) and an underpass on
# street x = 0 (y 15..70).
BLANK = Zone(88.0, PITCH - 40.0, 250.0, PITCH + 40.0, "blank")
UNDERPASS = Zone(-10.0, 15.0, 10.0, 70.0, "underpass")
LAYOUT = TownLayout(n_blocks_x=3, n_blocks_y=2, zones=(BLANK, UNDERPASS))


@pytest.fixture(scope="module")
def world() -> World:
    return World.build(LAYOUT, seed=3)


@pytest.fixture(scope="module")
def renderer(world) -> Renderer:
    return Renderer(world, PAPER_CAMERA)


def street_pose(x_m: float, y_m: float, yaw_rad: float) -> np.ndarray:
    """Camera in the right-hand lane, 1.5 m up, looking along the street."""
    return camera_pose_looking([x_m, y_m, CAM_HEIGHT_M], yaw_rad)


def corners(img: np.ndarray) -> np.ndarray:
    c = cv2.goodFeaturesToTrack(img, maxCorners=2000, qualityLevel=0.01, minDistance=10)
    return np.zeros((0, 1, 2), np.float32) if c is None else c


def test_world_is_deterministic_bounded_and_zoned(world):
    again = World.build(LAYOUT, seed=3)
    assert again.n_quads == world.n_quads
    assert np.array_equal(again.corners_m, world.corners_m)
    assert all(np.array_equal(a, b) for a, b in zip(again.textures, world.textures, strict=True))
    other = World.build(LAYOUT, seed=4)
    assert not np.array_equal(other.corners_m, world.corners_m) or other.n_quads != world.n_quads
    assert 300 <= world.n_quads <= 2500
    lo, hi = LAYOUT.building_height_range_m
    heights = np.array([b.height_m for b in world.buildings])
    assert heights.min() >= lo and heights.max() <= hi and heights.std() > 2.0
    blank = [b for b in world.buildings if b.blank]
    assert blank and all(BLANK.intersects(b.x0_m, b.y0_m, b.x1_m, b.y1_m) for b in blank)
    assert len(world.enclosures) == 1
    # Buildings never stand on streets: their footprints stay inside block bounds.
    half = LAYOUT.street_width_m / 2 + LAYOUT.pavement_m
    for b in world.buildings:
        for lo_m, hi_m in ((b.x0_m, b.x1_m), (b.y0_m, b.y1_m)):
            k = math.floor((lo_m + half) / PITCH)
            assert lo_m >= k * PITCH + half - 1e-6 and hi_m <= (k + 1) * PITCH - half + 1e-6


def test_full_town_quads_and_texture_memory():
    w = World.build(TownLayout(), seed=1)  # the default 4x3 town
    assert 500 <= w.n_quads <= 2500
    r = Renderer(w, PAPER_CAMERA)
    assert w.texture_bytes + r.texture_bytes < 300e6


def test_facade_budget_bounds_texture_memory(world):
    capped = World.build(LAYOUT, seed=3, max_unique_facades=20)
    assert capped.texture_bytes < 0.7 * world.texture_bytes
    img = Renderer(capped, PAPER_CAMERA).render(street_pose(20.0, PITCH - 3.5, 0.0))
    assert len(corners(img)) >= 100


def test_tall_facades_are_split_and_seamless():
    """Walls of 40-60 m buildings: the part above 24 m is stored at half resolution, and the
    seam between the two parts leaves no gap (no sky shows through a facade)."""
    layout = TownLayout(n_blocks_x=1, n_blocks_y=1, building_height_range_m=(40.0, 60.0))
    w = World.build(layout, seed=2)
    # No texture is taller than 24 m at 20 px/m or the full height at 10 px/m (unsplit, a 60 m
    # facade would be 1200 rows).
    assert max(t.shape[0] for t in w.textures) <= max(24 * 20, 61 * 10) + 2
    pose = camera_pose_looking([42.0, -3.5, 1.5], math.pi / 2, math.radians(35))
    img = Renderer(w, PAPER_CAMERA, fog_start_m=None).render(pose)
    # Same geometry with every texture black: any non-black pixel on the facades is background
    # showing through a crack. The 24 m seam of the facades ~13.5 m ahead is near row 120.
    w.textures[:] = [np.zeros_like(t) for t in w.textures]
    black = Renderer(w, PAPER_CAMERA, fog_start_m=None).render(pose)
    assert np.all(black[100:400, 100:600] == 0)
    assert len(corners(img)) >= 100


def test_street_view_has_many_corners(renderer):
    img = renderer.render(street_pose(20.0, PITCH - 3.5, 0.0))
    assert img.shape == (600, 800) and img.dtype == np.uint8
    assert len(corners(img)) >= 100
    # Sky above the horizon in the middle of the street's vanishing point, road below.
    assert img[5, 400] > img[590, 400]


def test_klt_survival_driving_straight(renderer):
    a = renderer.render(street_pose(10.0, PITCH - 3.5, 0.0))
    b = renderer.render(street_pose(10.75, PITCH - 3.5, 0.0))
    p0 = corners(a)
    # Points near the border of the frame legitimately leave it when driving forward (a facade
    # 6.5 m to the side moves > 50 px at the edge): count those starting >= 100 px inside.
    uv = p0.reshape(-1, 2)
    p0 = p0[(uv[:, 0] > 100) & (uv[:, 0] < 700) & (uv[:, 1] > 100) & (uv[:, 1] < 500)]
    assert len(p0) >= 100
    p1, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, None, winSize=(21, 21), maxLevel=3)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, None, winSize=(21, 21), maxLevel=3)
    fb = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
    good = (st.ravel() == 1) & (st2.ravel() == 1) & (fb < 1.0)
    assert good.mean() >= 0.8, f"KLT survival {good.mean():.2f}"
    # Driving forward: tracked points move away from the focus of expansion (the image centre).
    d0 = np.linalg.norm(p0.reshape(-1, 2)[good] - (400, 300), axis=1)
    d1 = np.linalg.norm(p1.reshape(-1, 2)[good] - (400, 300), axis=1)
    assert np.median(d1 - d0) > 0.5


def test_blank_zone_has_far_fewer_corners(renderer):
    textured = len(corners(renderer.render(street_pose(10.0, PITCH - 3.5, 0.0))))
    blank = len(corners(renderer.render(street_pose(100.0, PITCH - 3.5, 0.0))))
    assert blank < 0.3 * textured, (blank, textured)


def test_underpass_is_dark(renderer):
    inside = renderer.render(street_pose(3.5, 30.0, math.pi / 2))
    outside = renderer.render(street_pose(3.5, PITCH + 20.0, math.pi / 2))
    assert inside.mean() < 45 and outside.mean() > 80
    assert np.percentile(inside, 75) < 40
    assert len(corners(inside)) < 0.3 * len(corners(outside))


def _marker_world(marker_uv_px=(37, 21), size_px=(100, 60), marker: bool = True):
    """A single 10 m x 6 m wall facing -y at y = 20, with one bright texel (if ``marker``)."""
    tex = np.full((size_px[1], size_px[0], 3), 40, np.uint8)
    if marker:
        tex[marker_uv_px[1], marker_uv_px[0]] = 255
    w = World()
    t = w.add_texture(tex)
    origin = np.array([-5.0, 20.0, 6.0])
    e_u, e_v = np.array([10.0, 0.0, 0.0]), np.array([0.0, 0.0, -6.0])
    w.add_quad(origin, e_u, e_v, t)
    w.freeze()
    # World point of the centre of the marker texel.
    su, sv = (marker_uv_px[0] + 0.5) / size_px[0], (marker_uv_px[1] + 0.5) / size_px[1]
    return w, origin + su * e_u + sv * e_v


def _blob_centroid(img: np.ndarray, without: np.ndarray) -> np.ndarray:
    f = img.astype(float) - without.astype(float)
    assert f.max() > 50
    f[f < 0.2 * f.max()] = 0
    ys, xs = np.nonzero(f)
    wts = f[ys, xs]
    return np.array([np.sum(xs * wts) / wts.sum(), np.sum(ys * wts) / wts.sum()])


@pytest.mark.parametrize("distortion", [(0.0, 0.0, 0.0, 0.0, 0.0), (-0.12, 0.03, 0.001, -0.0005, 0.0)])
def test_projection_matches_pinhole_model(distortion):
    cam = CameraIntrinsics(640, 480, 350.0, 352.0, 318.0, 245.0, distortion=distortion)
    w, p_marker = _marker_world()
    r = Renderer(w, cam)
    r_plain = Renderer(_marker_world(marker=False)[0], cam)
    for pose in (
        camera_pose_looking([1.0, 12.0, 2.5], math.radians(95), math.radians(8), math.radians(3)),
        camera_pose_looking([-3.0, 14.0, 1.0], math.radians(70), math.radians(-5)),
    ):
        img = r.render(pose)
        T_cw = np.linalg.inv(pose)
        rvec, _ = cv2.Rodrigues(T_cw[:3, :3])
        uv, _ = cv2.projectPoints(p_marker[None, :], rvec, T_cw[:3, 3], cam.K, np.asarray(distortion))
        found = _blob_centroid(img, r_plain.render(pose))
        assert np.linalg.norm(found - uv.ravel()) < 1.5, (found, uv.ravel())


def test_quad_outline_matches_projection():
    """Silhouette accuracy: the wall's pixels are its projected polygon, to within ~1 px."""
    w, _ = _marker_world(marker=False)
    r = Renderer(w, PAPER_CAMERA, fog_start_m=None, blur_sigma_px=0.0)
    for pose in (
        camera_pose_looking([1.0, 8.0, 2.5], math.radians(100), math.radians(6), math.radians(2)),
        camera_pose_looking([-9.0, 14.0, 1.0], math.radians(40)),  # grazing view: coarse mip level
    ):
        img = r.render(pose)
        T_cw = np.linalg.inv(pose)
        corners_w = w.corners_m[0]
        pc = corners_w @ T_cw[:3, :3].T + T_cw[:3, 3]
        uv = pc[:, :2] / pc[:, 2:] * 400.0 + (400.0, 300.0)
        expected = np.zeros_like(img)
        cv2.fillConvexPoly(expected, np.round(uv * 16).astype(np.int32), 255, cv2.LINE_8, shift=4)
        wall = np.abs(img.astype(int) - 40) <= 2
        inner = cv2.erode(expected, np.ones((3, 3), np.uint8)) > 0
        outer = cv2.dilate(expected, np.ones((3, 3), np.uint8)) > 0
        assert inner.sum() > 2000
        assert np.all(wall[inner]), "pixels inside the projected wall not drawn"
        assert not np.any(wall & ~outer), "wall drawn outside its projection"


def test_same_seed_same_bytes_and_colour(world, renderer):
    pose = street_pose(33.0, PITCH - 3.5, 0.1)
    img = renderer.render(pose)
    again = Renderer(World.build(LAYOUT, seed=3), PAPER_CAMERA).render(pose)
    assert img.tobytes() == again.tobytes()
    other = Renderer(World.build(LAYOUT, seed=5), PAPER_CAMERA).render(pose)
    assert other.tobytes() != img.tobytes()
    colour = Renderer(world, PAPER_CAMERA, colour=True).render(pose)
    assert colour.shape == (600, 800, 3)
    grey_of_colour = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
    assert np.mean(np.abs(grey_of_colour.astype(int) - img.astype(int))) < 3.0


def test_near_plane_clipping_is_robust():
    w, _ = _marker_world()
    r = Renderer(w, PAPER_CAMERA)
    background = Renderer(w, PAPER_CAMERA, far_m=0.0).render(camera_pose_looking([0.0, 0.0, 3.0], math.pi / 2))
    # Very close in front of the wall, looking at it: the wall fills the whole frame.
    img = r.render(camera_pose_looking([0.0, 19.75, 3.0], math.pi / 2))
    assert np.all(np.abs(img.astype(int) - 40) <= 2)
    # Exactly in the wall's plane, looking along it: edge-on, nothing drawn, no crash.
    img = r.render(camera_pose_looking([0.0, 20.0, 3.0], 0.0))
    assert np.isfinite(img).all() and img.shape == (600, 800)
    # Just in front of the plane, looking along it: the wall crosses the near plane and must
    # appear only on the left half (it is on the camera's left), never on the right half.
    for eps in (1e-4, 0.05, 0.5):
        pose = camera_pose_looking([-2.0, 20.0 - eps, 3.0], 0.0)
        img = r.render(pose)
        bg = Renderer(w, PAPER_CAMERA, far_m=0.0).render(pose)
        assert np.array_equal(img[:, 410:], bg[:, 410:])
        if eps >= 0.05:
            assert np.mean(img[:, :390] == 40) > 0.3
    # Inside the quad's extent, camera behind it (back face): culled.
    img = r.render(camera_pose_looking([0.0, 20.5, 3.0], -math.pi / 2))
    assert not np.any(img == 40) or np.mean(img == 40) < 0.01
    assert background.shape == (600, 800)


def test_bad_pose_is_rejected(renderer):
    with pytest.raises(ValueError):
        renderer.render(np.full((4, 4), np.nan))
    with pytest.raises(ValueError):
        renderer.render(np.eye(3))
