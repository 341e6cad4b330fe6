"""The viewer's camera at open and while following: the framing is checked by projecting the
drive through the pinhole camera it returns, not by comparing numbers with themselves."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from gvio.app.viewer.scene import (
    VIEW_FOV_RAD,
    VIEW_FREE_WIDTH,
    chase_offset,
    drive_extent_points,
    frame_points,
    project_ndc,
)


def _drive(rng, w_m, d_m, n=400):
    """A closed loop through a w x d box with a random offset and some height."""
    t = np.linspace(0, 2 * np.pi, n)
    origin = rng.uniform(-2000, 2000, 2)
    return np.column_stack(
        [origin[0] + w_m / 2 * np.cos(t), origin[1] + d_m / 2 * np.sin(t), rng.uniform(-3, 3) + np.sin(3 * t)]
    )


@pytest.mark.parametrize("aspect", [1.0, 1.6, 2.2])
@pytest.mark.parametrize("w_m, d_m", [(150.0, 80.0), (2300.0, 600.0), (40.0, 900.0), (5.0, 5.0)])
def test_the_whole_drive_is_seen_left_of_the_panel_and_fills_it(aspect, w_m, d_m):
    rng = np.random.default_rng(int(w_m + d_m))
    p = _drive(rng, w_m, d_m)
    view = frame_points(p, aspect=aspect)
    ndc, depth = project_ndc(p, view.position, view.look_at, VIEW_FOV_RAD, aspect)
    assert np.all(depth > 0) and np.all(depth < view.far_m)
    right_edge = -1.0 + 2.0 * VIEW_FREE_WIDTH  # the control panel covers the rest
    assert ndc[:, 0].min() >= -1.0 and ndc[:, 0].max() <= right_edge
    assert ndc[:, 1].min() >= -1.0 and ndc[:, 1].max() <= 1.0
    # Not small in a corner: the drive fills most of the free part in its limiting direction
    # (a drive smaller than the 20 m minimum extent is shown at that size, in the middle).
    span_x = (ndc[:, 0].max() - ndc[:, 0].min()) / (right_edge + 1.0)
    span_y = (ndc[:, 1].max() - ndc[:, 1].min()) / 1.9
    if min(w_m, d_m) >= 20:
        assert max(span_x, span_y) > 0.7
    mid_x = (ndc[:, 0].max() + ndc[:, 0].min()) / 2
    assert abs(mid_x - (right_edge - 1.0) / 2) < 0.1
    # From the south and above, z up.
    back = view.position - view.look_at
    assert back[1] < 0 and back[2] > 0 and abs(back[0]) < 1e-6


def test_an_empty_or_degenerate_drive_still_gives_a_camera():
    for p in (np.zeros((0, 3)), np.full((3, 3), np.nan), np.zeros((1, 3))):
        view = frame_points(p)
        assert np.all(np.isfinite(view.position)) and np.linalg.norm(view.position - view.look_at) > 1


class _Track:
    def __init__(self, p):
        self.p_enu_m = np.asarray(p, float)

    def __len__(self):
        return len(self.p_enu_m)


def _data(gt, fixes, odometry, origin):
    """The parts of ``replay.LogData`` that the framing reads."""
    return SimpleNamespace(
        ground_truth=_Track(gt),
        fixes=list(fixes),
        odometry=list(odometry),
        enu_origin_lla=origin,
        fix_enu=lambda f: np.asarray(f, float),
    )


def test_the_extent_comes_from_ground_truth_then_gnss_then_odometry():
    gt = [[0, 0, 0], [100, 50, 0]]
    fixes = [[5, 5, 0], [float("nan"), 0, 0], [80, 40, 0]]
    odom = [SimpleNamespace(T_odom_body=np.eye(4)), SimpleNamespace(T_odom_body=np.diag([1.0, 1, 1, 1]))]
    d = _data(gt, fixes, odom, origin=(48.0, 11.0, 500.0))
    p, what = drive_extent_points(d)
    assert what == "ground truth" and np.allclose(p, gt)
    d.ground_truth = _Track(np.zeros((0, 3)))
    p, what = drive_extent_points(d)
    assert what == "GNSS fixes" and np.allclose(p, [[5, 5, 0], [80, 40, 0]])  # the NaN fix dropped
    # A wild fix (multipath) among many does not set the frame.
    many = [[x, 0.5 * x, 0.0] for x in np.linspace(0, 100, 200)] + [[900.0, -700.0, 0.0]]
    p, what = drive_extent_points(_data([], many, odom, origin=(48.0, 11.0, 500.0)))
    assert what == "GNSS fixes" and len(p) == 200 and p[:, 0].max() == 100.0
    d.enu_origin_lla = None  # fixes cannot be placed without an ENU origin
    p, what = drive_extent_points(d)
    assert what == "first odometry poses" and p.shape == (2, 3)


def test_following_starts_close_from_the_current_direction_and_above_the_horizon():
    far_view = np.array([0.0, -600.0, 850.0])
    o = chase_offset(far_view, extent_m=2300.0)
    assert np.allclose(o / np.linalg.norm(o), far_view / np.linalg.norm(far_view))
    assert 40.0 <= np.linalg.norm(o) <= 200.0
    low = chase_offset(np.array([10.0, 0.0, -1.0]), extent_m=150.0)  # from below the ground
    assert low[2] / np.linalg.norm(low) >= math.sin(math.radians(20.0)) - 1e-9
    assert np.linalg.norm(low) == pytest.approx(50.0)
    assert np.all(np.isfinite(chase_offset(np.zeros(3), 100.0)))


def test_a_followed_camera_keeps_its_offset_against_late_reports_and_takes_the_users():
    from gvio.app.viewer.scene import _Chase

    offset = np.array([0.0, -30.0, 40.0])
    chase = _Chase(offset)
    targets = [np.array([float(k), 0.0, 0.0]) for k in range(5)]  # the vehicle drives east
    for t in targets:
        chase.sent(t + offset, t)
    # A late report with our newer position and our older look-at is ours: no swing.
    chase.adopt_user_view(targets[4] + offset, targets[2])
    assert np.allclose(chase.offset, offset)
    # The user orbits round the vehicle: taken.
    user = np.array([25.0, 0.0, 40.0])
    chase.adopt_user_view(targets[4] + user, targets[4])
    assert np.allclose(chase.offset, user)
