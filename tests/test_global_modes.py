"""Mode transitions (property-based): any sequence of good and bad inputs yields only legal transitions."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from test_global_synth import make_drive, shift_fix

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.global_fusion.estimator import GlobalEstimator
from gvio.estimator.global_fusion.modes import ModeManager, PhiTracker, PsiTracker, mode_for
from gvio.estimator.types import FusionMode, OdometrySample

S = 10**9


def check_history(history, recovery_s=None):
    """Legal transitions: consistent with (aligned, Phi, Psi), no self-loops, never back to INITIALIZING."""
    left_init = False
    prev = FusionMode.INITIALIZING
    for ch in history:
        assert ch.mode != prev, "a change must change the mode"
        assert ch.reason
        if left_init:
            assert ch.mode != FusionMode.INITIALIZING
        left_init = left_init or ch.mode != FusionMode.INITIALIZING
        if ch.mode != FusionMode.INITIALIZING:
            assert ch.mode == mode_for(True, ch.phi, ch.psi)
        prev = ch.mode


events = st.lists(
    st.sampled_from(["odo_ok", "odo_fail", "fix_ok", "fix_bad", "wait", "align"]), min_size=1, max_size=200
)


@settings(max_examples=200, deadline=None)
@given(events)
def test_trackers_and_manager_only_make_legal_transitions(seq):
    phi, psi, mm = PhiTracker(1.0), PsiTracker(2.0, 3), ModeManager()
    t = 0
    aligned = False
    ok_run = 0
    t_fail = None
    for e in seq:
        t += S // 10
        if e == "wait":
            t += 3 * S
        prev_phi, prev_psi = phi.phi, psi.psi
        if e == "odo_ok":
            phi.healthy(t)
        elif e == "odo_fail":
            phi.failure(t, "jump")
            t_fail = t
        elif e in ("fix_ok", "fix_bad"):
            psi.fix(t, e == "fix_ok", "chi2")
            ok_run = ok_run + 1 if e == "fix_ok" else 0
        elif e == "align":
            aligned = True
        psi.tick(t)
        # hysteresis: Phi rises only after recovery_s of health, Psi only after 3 accepted in a row
        if phi.phi and not prev_phi:
            assert e == "odo_ok" and t - t_fail >= 1.0 * S
        if psi.psi and not prev_psi:
            assert e == "fix_ok" and ok_run >= 3
        if prev_psi and not psi.psi:
            assert e not in ("fix_ok",)
        mm.update(t, aligned, phi.phi, psi.psi, phi.reason + "/" + psi.reason)
        assert mm.mode == mode_for(aligned, phi.phi, psi.psi)
    check_history(mm.history)


_DRIVE = make_drive(duration_s=40.0, seed=11)


@settings(max_examples=12, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 39), st.sampled_from(["outage", "outlier", "jump", "fail"])), max_size=4))
def test_estimator_modes_are_legal_under_random_faults(faults):
    d = _DRIVE
    fixes = list(d.fixes)
    odo = list(d.odometry)
    drop = set()
    for sec, kind in faults:
        if kind == "outage":
            drop |= {i for i, f in enumerate(fixes) if sec * S <= f.t_ns < (sec + 5) * S}
        elif kind == "outlier":
            for i in range(sec * 5, min(sec * 5 + 5, len(fixes))):
                fixes[i] = shift_fix(fixes[i], [25.0, 10.0, 0.0])
        elif kind == "jump":
            k = sec * 20
            J = np.eye(4)
            J[:3, 3] = [9.0, 0.0, 0.0]
            odo = odo[:k] + [OdometrySample(o.t_ns, J @ o.T_odom_body, o.segment_id) for o in odo[k:]]
        elif kind == "fail":
            odo = [
                OdometrySample(o.t_ns, o.T_odom_body, o.segment_id, failed=True)
                if sec * S <= o.t_ns < (sec + 2) * S
                else o
                for o in odo
            ]
    fixes = [f for i, f in enumerate(fixes) if i not in drop]
    ge = GlobalEstimator(GlobalFusionConfig(), d.calibration)
    ev = sorted([(o.t_ns, 0, o) for o in odo] + [(f.t_ns, 1, f) for f in fixes], key=lambda e: e[:2])
    for _, kind, m in ev:
        out = ge.feed_odometry(m) if kind == 0 else ge.feed_gnss(m)
        if kind == 0 and out is not None:
            assert out.mode == ge.mode
            assert np.all(np.isfinite(out.T_enu_body))
            assert out.orientation_degraded == (out.mode == FusionMode.GNSS_ONLY)
    check_history(ge.mode_history)
    assert len(ge.latest_decisions()) == len(fixes)
