"""The fixes of a receiver-offset step fused before the step was seen are taken out of the graph
(``PoseGraph.remove_tagged``, ``GraphWriter.unfuse``) and their decisions revised."""

from __future__ import annotations

import gtsam
import numpy as np
from test_global_synth import make_drive, per_fix, shift_fix

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.global_fusion.consistency import DriftConsistency
from gvio.estimator.global_fusion.decisions import DecisionLog
from gvio.estimator.global_fusion.graph import PoseGraph
from gvio.estimator.global_fusion.recovery import OdomFix, RefusedFixes
from gvio.estimator.run import refusion
from gvio.estimator.types import GnssDecision

_COV6 = np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4])


def _add_keyframe(g: PoseGraph, i: int) -> np.ndarray:
    """Keyframe ``i`` at x = i m (stamp i s): a prior on the first, a 1 m odometry step to the
    previous one on the others; returns its pose."""
    T = np.eye(4)
    T[0, 3] = float(i)
    g.add_node(i, float(i), T)
    if i == 0:
        g.add_prior(0, T, np.eye(6))
    else:
        step = np.eye(4)
        step[0, 3] = 1.0
        g.add_between(i - 1, i, step, _COV6)
    return T


def _chain(keep_all: bool) -> tuple[PoseGraph, list[float]]:
    """Ten keyframes 1 m apart along x, one GNSS fix each (the fifth 10 m off in y, tagged 5),
    one update per keyframe, lag 100 s; returns the graph and the y of the newest keyframe."""
    g = PoseGraph(lag_s=100.0, relinearize_threshold=0.01, keep_all=keep_all)
    ys = []
    for i in range(10):
        _add_keyframe(g, i)
        p = np.array([float(i), 10.0 if i == 5 else 0.0, 0.0])
        g.add_gnss(i, p, np.zeros(3), np.eye(3), None, tag=i)
        g.update(float(i))
        ys.append(float(g.refresh(i)[1, 3]))
    return g, ys


def test_a_removed_gnss_factor_leaves_the_smoother_and_the_batch():
    g, ys = _chain(keep_all=True)
    assert ys[-1] > 0.5  # the fix 10 m off pulls the rigid chain
    assert g.remove_tagged(5)
    assert not g.remove_tagged(5)  # once
    g.update(10.0)
    assert abs(g.refresh(9)[1, 3]) < 0.01 * ys[-1]  # one Gauss-Newton step of ISAM2
    batch = g.batch_estimate()
    assert max(abs(T[1, 3]) for T in batch.values()) < 1e-3


def test_a_factor_whose_node_left_the_window_cannot_be_removed():
    g = PoseGraph(lag_s=2.0, relinearize_threshold=0.01)
    for i in range(8):
        T = _add_keyframe(g, i)
        g.add_gnss(i, T[:3, 3], np.zeros(3), np.eye(3), None, tag=i)
        g.update(float(i))
    assert not g.in_window(1) and not g.remove_tagged(1)
    assert g.remove_tagged(7)
    g.update(8.0)  # the slots reused after marginalisation are not touched


def test_a_calibrated_fix_removed_keeps_the_smoother_usable():
    """The calibration's fix (pose, per-fix lever arm): its measurement removed, the marginalisation
    of that lever arm later does not fail."""
    g = PoseGraph(lag_s=2.0, relinearize_threshold=0.01)
    for i in range(12):
        T = _add_keyframe(g, i)
        e = gtsam.symbol("e", i)
        g.add_aux_point(e, float(i), np.zeros(3))
        g.add_factor(
            gtsam.GPSFactorArmCalib(gtsam.symbol("x", i), e, T[:3, 3], gtsam.noiseModel.Isotropic.Sigma(3, 1.0)), i, i
        )
        g.add_factor(gtsam.PriorFactorPoint3(e, np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 0.01)))
        g.update(float(i))
        if i == 4:
            assert g.remove_tagged(3)
    assert g.failures == 0 and abs(g.refresh(11)[0, 3] - 11.0) < 1e-3


def test_a_fused_fix_refused_in_hindsight_is_a_revision():
    log = DecisionLog()
    for i, acc in enumerate([True, True, False]):
        log.append(GnssDecision(i * 10, np.zeros(3), 1.5, 1.0, 25.0, acc, "accepted" if acc else "chi2"))
    assert log.refused_in_hindsight(10, 30, "refused in hindsight: after the receiver-offset step at 1.0 s (5.0 m)")
    assert not log.refused_in_hindsight(20, 30, "x")  # not fused
    assert not log.refused_in_hindsight(99, 30, "x")  # no such fix
    assert sum(d.accepted for d in log.latest()) == 1
    r = log.drain_revisions()
    assert len(r) == 1 and r[0].revises_t_ns == 10 and not r[0].accepted and "(was accepted)" in r[0].reason


def test_an_episode_names_the_fixes_of_its_step_seen_after_them():
    """Fixes against healthy odometry with a 5 m step at 20 s: the detector sees it a second or
    two later; the fixes it names are the step's (at or after 20 s), the last ones before it."""
    rng = np.random.default_rng(3)
    refusals = RefusedFixes(GlobalFusionConfig(), writer=None, drift=DriftConsistency())  # type: ignore[arg-type]
    cov = np.diag([2.25, 2.25, 9.0])
    offset = np.array([5.0, 1.2, 0.0])
    onset = None
    for i in range(150):
        t_s = i * 0.2
        p_true = np.array([10.0 * t_s, 0.0, 0.0])
        p = p_true + rng.normal(0.0, [1.5, 1.5, 3.0]) + (offset if t_s >= 20.0 else 0.0)
        refusals.observe(OdomFix(int(round(t_s * 1e9)), 0, p, p_true, p - p_true, cov, 0.5 * np.eye(3)), np.eye(3))
        onset = onset or refusals.take_onset()
    assert onset is not None and refusals.take_onset() is None
    named_s = np.array(onset.fix_t_ns) * 1e-9
    assert len(named_s) >= 3 and named_s.min() >= 19.9 and named_s.max() < 24.0
    assert abs(np.linalg.norm(onset.step_m) - np.linalg.norm(offset)) < 2.0


def test_the_onset_fixes_of_an_offset_stretch_fused_before_it_was_seen_are_taken_out():
    """A 25 s stretch of fixes 5 m off (1.5 m reported) on a synthetic drive: its first fixes pass
    the gate and are fused before the step is seen; then they are revised ("refused in
    hindsight", accepted 0), the latest word on each fix says what was finally fused, and
    none of the stretch's fixes is fused in the end, in the causal run and in the batch."""
    drive = make_drive(duration_s=90.0, seed=3, odom_yaw_drift_radps=2e-4, gnss_sigma_m=1.5)
    t0 = drive.fixes[0].t_ns

    def in_stretch(f) -> bool:
        return 50.0 <= (f.t_ns - t0) * 1e-9 < 75.0

    fixes = [shift_fix(f, [4.0, 3.0, 0.0]) if in_stretch(f) else f for f in drive.fixes]
    for fusion in ("adaptive", "batch"):
        r = refusion(GlobalFusionConfig(fusion=fusion), drive.odometry, fixes, drive.calibration)
        revised = [d for d in r.decisions if d.revises_t_ns is not None and "receiver-offset step" in d.reason]
        assert len(revised) >= 2 and not any(d.accepted for d in revised)
        at = {f.t_ns: f for f in fixes}
        assert sum(in_stretch(at[d.revises_t_ns]) for d in revised) >= len(revised) - 1  # the place: +- a fix
        final = per_fix(r.decisions)
        assert [d.accepted for d in final] == [d.accepted for d in r.fix_decisions]
        assert sum(d.accepted for f, d in zip(fixes, final, strict=True) if in_stretch(f)) == 0
