"""A receiver-offset episode's fixes fused through an offset state (antenna + offset = fix):
refused as position fixes, they still carry the heading and distance travelled."""

from __future__ import annotations

import numpy as np
from test_global_synth import make_drive, per_fix, shift_fix, truth_in_estimator_enu

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.global_fusion.estimator import THROUGH_OFFSET
from gvio.estimator.global_fusion.graph import PoseGraph
from gvio.estimator.run import refusion


def test_the_offset_factor_moves_the_pose_by_the_offset_only():
    """Fixes 5 m east of a chain of keyframes, through an offset state with a prior 5 m east: the
    chain stays where its prior is, the offset takes the fixes' shift."""
    g = PoseGraph(lag_s=100.0, relinearize_threshold=0.01, keep_all=True)
    key = None
    for i in range(10):
        T = np.eye(4)
        T[0, 3] = float(i)
        g.add_node(i, float(i), T)
        if i == 0:
            g.add_prior(0, T, 1e-4 * np.eye(6))
            key = g.add_offset_state(1, 0.0, np.array([4.0, 0.5, 0.0]), 100.0 * np.eye(3))
        else:
            step = np.eye(4)
            step[0, 3] = 1.0
            g.add_between(i - 1, i, step, 1e-4 * np.eye(6))
        lever = np.array([0.0, 0.0, 1.0])
        g.add_offset_gnss(i, T[:3, 3] + lever + np.array([5.0, 0.0, 0.0]), lever, np.eye(3), None, key)
        g.update(float(i))
    assert key is not None
    assert np.allclose(g.vector_estimate(key), [5.0, 0.0, 0.0], atol=0.05)
    assert abs(g.refresh(9)[0, 3] - 9.0) < 0.05 and abs(g.refresh(9)[1, 3]) < 0.05
    batch = g.batch_estimate()
    assert abs(batch[9][0, 3] - 9.0) < 0.01 and np.allclose(g.batch_vectors[key], [5.0, 0.0, 0.0], atol=0.01)


def test_an_offset_stretch_is_fused_through_the_offset_state_and_keeps_the_heading():
    """A 25 s stretch of fixes 5 m off (1.5 m reported) on a synthetic drive: its fixes are refused
    as position fixes but fused through the episode's offset state, so the causal estimate does
    not coast on the odometry alone (refused only: 1.6 m RMS in the stretch, 0.8 m in the 15 s after)."""
    drive = make_drive(duration_s=90.0, seed=3, odom_yaw_drift_radps=2e-4, gnss_sigma_m=1.5)
    t0 = drive.fixes[0].t_ns

    def t_of(t_ns: int) -> float:
        return (t_ns - t0) * 1e-9

    fixes = [shift_fix(f, [4.0, 3.0, 0.0]) if 50.0 <= t_of(f.t_ns) < 75.0 else f for f in drive.fixes]
    r = refusion(GlobalFusionConfig(), drive.odometry, fixes, drive.calibration)
    final = per_fix(r.decisions)
    stretch = [d for f, d in zip(fixes, final, strict=True) if 50.0 <= t_of(f.t_ns) < 75.0]
    assert not any(d.accepted for d in stretch)  # not as position fixes
    assert sum(THROUGH_OFFSET in d.reason for d in stretch) >= 0.5 * len(stretch)  # those clearly off
    after = [d for f, d in zip(fixes, final, strict=True) if t_of(f.t_ns) >= 77.0]
    assert sum(d.accepted for d in after) >= 0.9 * len(after)
    assert not any(THROUGH_OFFSET in d.reason for d in after)
    tru = truth_in_estimator_enu(drive, r.enu_origin_lla)
    err = {p.t_ns: float(np.linalg.norm((p.T_enu_body[:3, 3] - tru[p.t_ns])[:2])) for p in r.poses if p.t_ns in tru}

    def rms(a: float, b: float) -> float:
        return float(np.sqrt(np.mean([e**2 for t, e in err.items() if a <= t_of(t) < b])))

    assert rms(50.0, 75.0) < 1.3
    assert rms(75.0, 90.0) < 0.7
