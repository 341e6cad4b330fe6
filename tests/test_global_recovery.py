"""Receiver-offset episodes (``recovery.RefusedFixes``) on hand-made innovations."""

from types import SimpleNamespace

import numpy as np

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.global_fusion.consistency import DriftConsistency
from gvio.estimator.global_fusion.records import PassedFix, RejectedFix
from gvio.estimator.global_fusion.recovery import RefusedFixes

R = np.diag([1.5**2, 1.5**2, 3.0**2])  # one fix's covariance (ENU, m^2)
OFFSET = np.array([5.0, 0.0, 0.0])  # the receiver's offset (ENU, m)
DT_NS = 200_000_000  # 5 Hz


def _episode(rng: np.random.Generator) -> tuple[RefusedFixes, SimpleNamespace, int, np.ndarray]:
    """3 s of clean fixes, then 20 s of fixes 5 m east while the estimate, drifting on the
    odometry alone, moves 3 m towards them; returns the refusals, the piece, the last time and
    the prediction's covariance then."""
    drift = DriftConsistency()  # an earlier 45 s outage measured the odometry 10x better than its sigmas
    drift.accepted(-60 * 10**9, 0, np.zeros(3), R, 0.3 * np.eye(3))
    drift.accepted(-15 * 10**9, 0, np.array([1.0, 0.5, 0.0]), R, 300.0 * np.eye(3))
    assert drift.k < 0.05
    refusals = RefusedFixes(GlobalFusionConfig(), writer=None, drift=drift)
    piece = SimpleNamespace(id=0, in_graph=True)
    t_ns = 0
    P = 0.3 * np.eye(3)
    for _ in range(15):
        t_ns += DT_NS
        r = rng.normal(0.0, 1.5, 3) * [1, 1, 2]
        refusals.passed_test(PassedFix(t_ns, piece.id, r, R, P))
        refusals.passed()
    for i in range(100):
        t_ns += DT_NS
        P = P + 0.1 * np.eye(3)  # the graph's growth, 3.2 m after 20 s
        moved = OFFSET * 0.5 * i / 99  # the estimate moved towards the biased fixes
        r = OFFSET - moved + rng.normal(0.0, 1.5, 3) * [1, 1, 2]
        refusals.refused(RejectedFix(t_ns, r, np.zeros(3), R, P), None)
        assert not refusals.stuck(1, piece)
    assert refusals.episode is not None
    return refusals, piece, t_ns, P


def test_offset_fixes_that_pass_the_gate_stay_refused_until_the_offset_steps_back():
    """After drifting towards the biased fixes the estimate is nearer them than the onset's
    offset, and the gate passes them (its covariance has grown): they are still the receiver's
    (nearer the recent refusals than those less the offset). The first fix that steps back by
    the offset, in a row, ends the episode."""
    refusals, piece, t_ns, P = _episode(np.random.default_rng(3))
    cov_gate = R + P + 4.0 * np.eye(3)  # the gate's covariance, grown
    still = OFFSET * 0.35  # 1.75 m: nearer zero than the onset's 4-5 m
    assert refusals.episode_refusal(t_ns + DT_NS, still, cov_gate, piece) is not None
    assert refusals.episode is not None
    back = still - OFFSET  # the receiver's offset gone: the estimate's own 2.5 m drift
    for k in range(1, 3):  # the first ones stepping back are refused: one could be chance
        assert refusals.episode_refusal(t_ns + (1 + k) * DT_NS, back, cov_gate, piece) is not None
    assert refusals.episode_refusal(t_ns + 4 * DT_NS, back, cov_gate, piece) is None
    assert refusals.episode is None


def test_without_a_rigid_recent_offset_the_onset_offset_decides():
    """Recent refusals that disagree with each other (a burst) give no offset to track: a fix
    nearer zero than the onset's offset ends the episode."""
    refusals, piece, t_ns, P = _episode(np.random.default_rng(4))
    rng = np.random.default_rng(5)
    for _ in range(15):
        t_ns += DT_NS
        r = OFFSET + rng.uniform(-20.0, 20.0, 3)
        refusals.refused(RejectedFix(t_ns, r, np.zeros(3), R, P), None)
    assert refusals.episode is not None
    assert refusals.episode_refusal(t_ns + DT_NS, OFFSET * 0.4, R + P + 4.0 * np.eye(3), piece) is None


def _drive(rng: np.random.Generator, offset_m: np.ndarray, t_on_s: float, t_off_s: float, T_s: float):
    """Fixes at 5 Hz along a straight 10 m/s drive against healthy odometry (the antenna in the
    odometry frame is the truth), 1.5 m / 3 m sigma, ``offset_m`` between ``t_on_s`` and ``t_off_s``."""
    from gvio.estimator.global_fusion.recovery import OdomFix

    cov = np.diag([2.25, 2.25, 9.0])
    for i in range(int(T_s * 5)):
        t_s = i * 0.2
        p_true = np.array([10.0 * t_s, 0.0, 0.0])
        biased = t_on_s <= t_s < t_off_s
        p = p_true + rng.normal(0.0, [1.5, 1.5, 3.0]) + (offset_m if biased else 0.0)
        # the fused fixes pull the estimate: the prediction's innovation is a part of the offset
        innov = p - p_true - (0.5 * offset_m if biased else 0.0)
        yield t_s, biased, OdomFix(int(t_s * 1e9), 0, p, p_true, innov, cov, 0.5 * np.eye(3))


def test_a_step_seen_on_all_fixes_against_the_odometry_starts_an_episode_until_it_steps_back():
    rng = np.random.default_rng(3)
    refusals = RefusedFixes(GlobalFusionConfig(), writer=None, drift=DriftConsistency())
    refused = {True: 0, False: 0}
    n = {True: 0, False: 0}
    started_s = None
    for t_s, biased, fix in _drive(rng, np.array([5.0, 1.2, 0.0]), 20.0, 50.0, 70.0):
        refusals.observe(fix, np.eye(3))
        if refusals.episode is not None and started_s is None:
            started_s = t_s
        why = refusals.episode_refusal(
            fix.t_ns, fix.innovation_m, fix.cov_enu_m2 + fix.cov_pred_m2, SimpleNamespace(id=0)
        )
        n[biased] += 1
        refused[biased] += int(why is not None)
    assert started_s is not None and 20.0 < started_s <= 23.0
    assert refusals.steps_seen == 1  # the step back at the end starts none
    assert refused[True] / n[True] >= 0.85  # all but the step's first ~2 s
    assert refused[False] / n[False] <= 0.03


def test_clean_fixes_against_healthy_odometry_start_no_episode():
    rng = np.random.default_rng(4)
    refusals = RefusedFixes(GlobalFusionConfig(), writer=None, drift=DriftConsistency())
    for _, _, fix in _drive(rng, np.zeros(3), 0.0, 0.0, 600.0):
        refusals.observe(fix, np.eye(3))
        assert refusals.episode is None


def _hold(rng: np.random.Generator, offset_m: np.ndarray) -> tuple[float, float, int]:
    """Share of the biased and of the clean fixes refused on a 70 s drive with a 30 s offset
    from 20 s, and the episodes started."""
    refusals = RefusedFixes(GlobalFusionConfig(), writer=None, drift=DriftConsistency())
    refused = {True: 0, False: 0}
    n = {True: 0, False: 0}
    for _, biased, fix in _drive(rng, offset_m, 20.0, 50.0, 70.0):
        refusals.observe(fix, np.eye(3))
        why = refusals.episode_refusal(
            fix.t_ns, fix.innovation_m, fix.cov_enu_m2 + fix.cov_pred_m2, SimpleNamespace(id=0)
        )
        n[biased] += 1
        refused[biased] += int(why is not None)
    return refused[True] / n[True], refused[False] / n[False], refusals.steps_seen


def test_a_step_seen_against_the_odometry_holds_for_the_whole_offset_whatever_the_noise():
    """The step is placed where it splits the fixes best and a step back must be as sure as the
    step: over 20 noise draws and offsets across and along the track, no episode ends before
    the offset does (a step measured short by its first fixes' noise, or a level lifted by the
    noise of its last seconds, ended one after 11 of 30 s)."""
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        angle = rng.uniform(-np.pi, np.pi)
        offset = 5.0 * np.array([np.cos(angle), np.sin(angle), 0.0])
        biased, clean, steps = _hold(rng, offset)
        assert biased >= 0.9, (seed, biased)  # all but the step's first ~2 s
        assert clean <= 0.05, (seed, clean)  # the ~2 s of fixes stepping back at its end
        assert steps == 1, seed


def test_a_step_across_the_last_episodes_offset_is_a_new_offset_not_its_return():
    """After a 36 m burst's episode, a step back along the burst's offset is its end (seen from
    an estimate pulled towards it), but a 5 m step across it a few seconds later is a new
    receiver offset (once: a new offset mostly across a burst's offset was taken for its return
    because its dot product with it was negative, and re-anchored onto)."""
    from gvio.estimator.global_fusion.recovery import BiasEpisode

    refusals = RefusedFixes(GlobalFusionConfig(), writer=None, drift=DriftConsistency())
    burst = np.array([20.9, -29.3, 3.6])
    refusals._ended = (0, BiasEpisode(-4 * 10**9, 0, burst, R / 10), False)
    S = R / 10 + R / 15
    assert refusals._returns_from_episode(-0.3 * burst, S, 10**9, 0)  # back along it, partly
    assert refusals._returns_from_episode(-burst + np.array([0.5, -0.5, 1.0]), S, 10**9, 0)
    across = np.array([2.7, 3.0, 0.0])  # 4 m, slightly against the burst's offset
    assert float(across @ burst) < 0.0
    assert not refusals._returns_from_episode(across, S, 10**9, 0)
    assert not refusals._returns_from_episode(0.3 * burst, S, 10**9, 0)  # further along it
    assert not refusals._returns_from_episode(-0.3 * burst, S, 10**9, 1)  # another piece
