"""The drift scale of the prediction's growth between fixes (``consistency.DriftConsistency``)."""

from __future__ import annotations

import numpy as np

from gvio.estimator.global_fusion.consistency import DriftConsistency

R = np.diag([2.25, 2.25, 9.0])  # 1.5 m horizontal, 3 m vertical fix sigma
NS = 10**9


def _gap(d: DriftConsistency, t_s: float, growth_m2: float, innovation_m: np.ndarray) -> float:
    """A fused fix, then after a gap one whose prediction grew by ``growth_m2`` per axis; the
    time of the second."""
    P_ref = 0.3 * np.eye(3)
    d.accepted(int(t_s * NS), 0, np.zeros(3), R, P_ref)
    t_s += 3.0 if growth_m2 < 10.0 else 45.0
    d.accepted(int(t_s * NS), 0, innovation_m, R, P_ref + growth_m2 * np.eye(3))
    return t_s + 1.0


def test_short_gaps_with_the_fix_noise_do_not_pin_the_reported_scale():
    d = DriftConsistency(weighted_report=True)
    t = 0.0
    for _ in range(3):  # 3 s gaps whose innovations are smaller than the fix noise alone
        t = _gap(d, t, 1.0, np.array([0.5, -0.3, 0.8]))
    assert d.events == 3
    assert d.k == DriftConsistency.K_MIN  # the ratio of the sums reads them as a precise odometry
    assert d.k_reported > 0.1  # weighted by the share of the growth in the innovation: each says little
    assert DriftConsistency().k_reported == DriftConsistency().k  # unweighted: the reported scale is k


def test_outages_move_the_reported_scale_towards_what_they_measured():
    d = DriftConsistency(weighted_report=True)
    t = 0.0
    tr_rest = np.trace(R) + 0.9
    e_small = np.sqrt((tr_rest + 0.1 * 900.0) / 3.0) * np.ones(3)  # each says k = 0.1 (tr G 900 m^2)
    t = _gap(d, t, 300.0, e_small)
    assert abs(d.k - (10.0 + 90.0) / (10.0 + 900.0)) < 1e-9  # one outage decides the ratio of sums
    one = d.k_reported
    assert 0.3 < one < 0.6  # one outage is one draw: the prior worth half a gap holds a third
    for _ in range(30):
        t = _gap(d, t, 300.0, e_small)
    assert one > d.k_reported and abs(d.k_reported - 0.1) < 0.05
    # an outage that drifted as its sigmas say brings it back up
    e_full = np.sqrt((tr_rest + 900.0) / 3.0) * np.ones(3)
    before = d.k_reported
    t = _gap(d, t, 300.0, e_full)
    assert d.k_reported > before
