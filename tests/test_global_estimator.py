"""GlobalEstimator on synthetic drives: accuracy, outage, outlier, failures, determinism, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from test_global_synth import (
    Drive,
    make_drive,
    per_fix,
    position_errors,
    replace_fix,
    shift_fix,
    truth_in_estimator_enu,
)

from gvio.app.export import tum_lines
from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.global_fusion.estimator import GlobalEstimator
from gvio.estimator.run import refusion
from gvio.estimator.types import CovarianceType, FusionMode, GnssStatus, OdometrySample


def rmse(x):
    return float(np.sqrt(np.mean(np.asarray(x) ** 2)))


@pytest.fixture(scope="module")
def drive() -> Drive:
    return make_drive(duration_s=120.0, seed=2)


@pytest.fixture(scope="module")
def adaptive(drive):
    return refusion(GlobalFusionConfig(), drive.odometry, drive.fixes, drive.calibration)


def test_fusion_beats_gnss_and_odometry(drive, adaptive):
    tru = truth_in_estimator_enu(drive, adaptive.enu_origin_lla)
    causal = rmse(position_errors(adaptive.poses, tru))
    smooth = rmse(position_errors(adaptive.smoothed, tru))
    odo = refusion(GlobalFusionConfig(fusion="odom-only"), drive.odometry, drive.fixes, drive.calibration)
    gnss = refusion(GlobalFusionConfig(fusion="gnss-only"), drive.odometry, drive.fixes, drive.calibration)
    # 1 m per-axis GNSS: horizontal RMS of raw fixes ~1.41 m
    assert smooth < 0.45 and causal < 0.7
    assert smooth < causal
    assert causal < 0.6 * rmse(position_errors(gnss.poses, tru))
    assert causal < rmse(position_errors(odo.poses, tru))
    # GNSS-only poses from the first fix, FUSED once the odometry is aligned
    assert adaptive.mode_changes[0].mode == FusionMode.GNSS_ONLY
    assert "until the odometry is aligned" in adaptive.mode_changes[0].reason
    assert adaptive.mode_changes[1].mode == FusionMode.FUSED
    assert "aligned to ENU" in adaptive.mode_changes[1].reason
    # clean fixes: the 95 % chi-square test rejects about 5 % of them, no more
    final = per_fix(adaptive.decisions)
    rejected = sum(not d.accepted for d in final)
    assert rejected / len(final) < 0.08


def test_batch_matches_fixed_lag_smoother(drive, adaptive):
    batch = refusion(GlobalFusionConfig(fusion="batch"), drive.odometry, drive.fixes, drive.calibration)
    tru = truth_in_estimator_enu(drive, batch.enu_origin_lla)
    b, a = rmse(position_errors(batch.smoothed, tru)), rmse(position_errors(adaptive.smoothed, tru))
    assert a <= 1.15 * b


def test_every_output_carries_a_covariance(adaptive):
    covs = [p.cov_tangent for p in adaptive.poses]
    assert all(c is not None and c.shape == (6, 6) for c in covs)
    sig = np.sqrt(np.array([np.diag(c)[3:] for c in covs]))
    assert np.all(sig > 0.01) and np.median(sig) < 1.0


def test_outage_of_60s_stays_within_odometry_drift():
    d = make_drive(duration_s=150.0, seed=3)
    t0, t1 = 50 * 10**9, 110 * 10**9
    fixes = [f for f in d.fixes if not (t0 <= f.t_ns < t1)]
    r = refusion(GlobalFusionConfig(), d.odometry, fixes, d.calibration)
    tru = truth_in_estimator_enu(d, r.enu_origin_lla)
    modes = [(c.t_ns, c.mode) for c in r.mode_changes]
    assert any(m == FusionMode.VIO_ONLY and t0 < t <= t0 + 2.5e9 for t, m in modes)
    assert any(m == FusionMode.FUSED and t1 < t <= t1 + 2e9 for t, m in modes)
    err = {p.t_ns: e for p, e in zip(r.poses, position_errors(r.poses, tru))}
    e_start = err[min(t for t in err if t >= t0)]
    during = [e for t, e in err.items() if t0 <= t < t1]
    # odometry drift over the outage: 1 % scale and 0.002 rad/s yaw drift over 60 s x 8 m/s = 480 m
    drift_bound = 0.01 * 480 + 0.5 * 0.002 * 60 * 480
    assert max(during) < e_start + drift_bound
    assert max(during) > 1.0  # the outage really hurt: this is not a test that cannot fail
    after = [e for t, e in err.items() if t >= t1 + 10e9]
    assert rmse(after) < 0.8  # and GNSS pulled it back


def test_30m_outlier_with_optimistic_covariance_is_rejected(drive):
    fixes = list(drive.fixes)
    bad = [200, 350, 420] + list(range(450, 460))  # three single outliers and a 2 s burst
    for i in bad:
        fixes[i] = shift_fix(fixes[i], [30.0, 0.0, 0.0])  # still reports 1 m sigma
    r = refusion(GlobalFusionConfig(), drive.odometry, fixes, drive.calibration)
    final = per_fix(r.decisions)
    for i in bad:
        assert not final[i].accepted and final[i].reason.startswith("chi2")
    always = refusion(GlobalFusionConfig(fusion="always"), drive.odometry, fixes, drive.calibration)
    assert all(per_fix(always.decisions)[i].accepted for i in bad)
    tru = truth_in_estimator_enu(drive, r.enu_origin_lla)
    t0, t1 = fixes[450].t_ns, fixes[459].t_ns + 3 * 10**9
    e_ad = position_errors([p for p in r.poses if t0 <= p.t_ns <= t1], tru)
    e_al = position_errors([p for p in always.poses if t0 <= p.t_ns <= t1], tru)
    assert e_al.max() > 2.0 and e_ad.max() < 0.5 * e_al.max()


def test_receiver_offset_stretch_is_refused_not_reanchored():
    """A 25 s stretch of fixes 6 m off that report their nominal 1 m sigma, against healthy
    odometry (a tenth of the other drives' yaw drift) whose drift an earlier 15 s outage has
    measured: a step of the fixes, so no re-anchoring onto them after reanchor_after_s; they
    stay refused and the fixes after it are fused. Held longer than reanchor_max_s, the offset
    is taken (re-anchored onto)."""
    drive = make_drive(duration_s=120.0, seed=2, odom_yaw_drift_radps=2e-4)
    t0 = drive.fixes[0].t_ns

    def fixes_with(offset_until_s: float) -> list:
        out = []
        for f in drive.fixes:
            t = (f.t_ns - t0) * 1e-9
            if 20.0 <= t < 35.0:
                continue  # the outage
            out.append(shift_fix(f, [0.0, 6.0, 0.0]) if 50.0 <= t < offset_until_s else f)
        return out

    def seconds_of(f) -> float:
        return (f.t_ns - t0) * 1e-9

    fixes = fixes_with(75.0)
    r = refusion(GlobalFusionConfig(), drive.odometry, fixes, drive.calibration)
    final = per_fix(r.decisions)
    stretch = [d for f, d in zip(fixes, final) if 50.0 <= seconds_of(f) < 75.0]
    assert sum(d.accepted for d in stretch) <= 0.05 * len(stretch)
    assert not any("re-anchored" in m.reason for m in r.mode_changes)
    after = [d for f, d in zip(fixes, final) if seconds_of(f) >= 80.0]
    assert sum(d.accepted for d in after) >= 0.9 * len(after)
    assert r.odometry_model["receiver_offset_episodes"] >= 1 and r.odometry_model["drift_scale_gaps"] >= 1
    # the same offset for the rest of the drive: taken after reanchor_max_s
    fixes = fixes_with(1e9)
    r = refusion(GlobalFusionConfig(reanchor_max_s=20.0), drive.odometry, fixes, drive.calibration)
    assert sum("re-anchored" in m.reason for m in r.mode_changes) == 1
    late = [d for f, d in zip(fixes, per_fix(r.decisions)) if seconds_of(f) >= 75.0]
    assert sum(d.accepted for d in late) >= 0.9 * len(late)


def test_clean_fixes_refused_after_a_burst_are_fused_in_hindsight(drive):
    """The windowed chi2 still holds a burst's statistics for p-1 fixes after it: the clean fixes
    right after a burst are refused at the time, and accepted once the estimate has re-converged;
    the burst itself stays refused."""
    fixes = list(drive.fixes)
    burst = list(range(450, 470))
    for i in burst:
        fixes[i] = shift_fix(fixes[i], [15.0, 0.0, 0.0])
    after = range(470, 470 + GlobalFusionConfig().gating.chi2_window - 1)
    off = refusion(GlobalFusionConfig(gating={"hindsight_regate": False}), drive.odometry, fixes, drive.calibration)
    on = refusion(GlobalFusionConfig(), drive.odometry, fixes, drive.calibration)
    off_final, on_final = per_fix(off.decisions), per_fix(on.decisions)
    assert all(not off_final[i].accepted for i in after)
    assert all(on_final[i].accepted and on_final[i].reason.startswith("accepted in hindsight") for i in after)
    assert all(not on_final[i].accepted for i in burst)
    refused = [i for i, d in enumerate(off_final) if not d.accepted]
    regated = [i for i, d in enumerate(on_final) if d.reason.startswith("accepted in hindsight")]
    # each is a revision made after the refusal, which stays in the history as it was returned
    on_refusals = {d.t_ns: d for d in on.decisions if d.revises_t_ns is None}
    for i in regated:
        assert on_final[i].revises_t_ns == fixes[i].t_ns and on_final[i].t_ns > fixes[i].t_ns
        assert on_refusals[fixes[i].t_ns].reason.startswith("chi2") and not on_refusals[fixes[i].t_ns].accepted
    assert set(regated) <= set(refused) and not set(regated) & set(burst)
    tru = truth_in_estimator_enu(drive, on.enu_origin_lla)
    assert rmse(position_errors(on.smoothed, tru)) <= rmse(position_errors(off.smoothed, tru)) + 1e-3


def test_odometry_jump_starts_a_new_piece_and_is_re_anchored(drive):
    odo = list(drive.odometry)
    k = 60 * 20
    J = np.eye(4)
    J[:3, 3] = [7.0, -3.0, 0.0]
    c, s = np.cos(0.3), np.sin(0.3)
    J[:2, :2] = [[c, -s], [s, c]]
    odo = odo[:k] + [OdometrySample(o.t_ns, J @ o.T_odom_body, o.segment_id) for o in odo[k:]]
    r = refusion(GlobalFusionConfig(), odo, drive.fixes, drive.calibration)
    assert r.collapses == 1
    t_jump = odo[k].t_ns
    ch = [c for c in r.mode_changes if c.t_ns >= t_jump]
    assert ch[0].mode == FusionMode.GNSS_ONLY and ch[0].t_ns - t_jump < 0.5e9 and "jump" in ch[0].reason
    assert ch[1].mode == FusionMode.FUSED
    tru = truth_in_estimator_enu(drive, r.enu_origin_lla)
    err = {p.t_ns: e for p, e in zip(r.poses, position_errors(r.poses, tru))}
    assert max(e for t, e in err.items() if t_jump <= t < t_jump + 30e9) < 4.0
    assert rmse([e for t, e in err.items() if t >= t_jump + 20e9]) < 0.8
    # the 'always' baseline has no failure handling: the jump hurts it
    al = refusion(GlobalFusionConfig(fusion="always"), odo, drive.fixes, drive.calibration)
    e_al = {p.t_ns: e for p, e in zip(al.poses, position_errors(al.poses, tru))}
    assert max(e_al[t] for t in e_al if t >= t_jump) > max(e for t, e in err.items() if t >= t_jump)


def test_source_failure_flag_and_reset_give_gnss_only_then_fused(drive):
    odo = []
    for o in drive.odometry:
        t = o.t_ns / 1e9
        if 40 <= t < 43:
            odo.append(OdometrySample(o.t_ns, np.eye(4), 0, failed=True))
        elif t >= 43:
            odo.append(OdometrySample(o.t_ns, o.T_odom_body, 1))  # new segment id, new frame (shifted)
        else:
            odo.append(o)
    r = refusion(GlobalFusionConfig(), odo, drive.fixes, drive.calibration)
    modes = [(c.t_ns / 1e9, c.mode) for c in r.mode_changes]
    assert (40.0, FusionMode.GNSS_ONLY) in modes
    assert any(m == FusionMode.FUSED and 43 < t < 45.5 for t, m in modes)
    degraded = [p for p in r.poses if 40 <= p.t_ns / 1e9 < 43]
    assert degraded and all(p.orientation_degraded and p.mode == FusionMode.GNSS_ONLY for p in degraded)
    tru = truth_in_estimator_enu(drive, r.enu_origin_lla)
    assert rmse(position_errors(degraded, tru)) < 3.0


def _fail_then_silent(drive, t_fail_s: float, t_back_s: float, T_new_old=None) -> list[OdometrySample]:
    """The drive's odometry with one failed sample at ``t_fail_s``, nothing until ``t_back_s``
    (a VIO re-initialising), then segment 1 (its frame turned by ``T_new_old`` if given)."""
    out = []
    for o in drive.odometry:
        t = o.t_ns / 1e9
        if t_fail_s <= t < t_fail_s + 0.05:
            out.append(OdometrySample(o.t_ns, o.T_odom_body, 0, failed=True))
        elif t_fail_s + 0.05 <= t < t_back_s:
            continue
        elif t >= t_back_s:
            T = o.T_odom_body if T_new_old is None else T_new_old @ o.T_odom_body
            out.append(OdometrySample(o.t_ns, T, 1))
        else:
            out.append(o)
    return out


def test_silent_odometry_after_a_failure_gives_gnss_only_poses_at_fix_rate(drive):
    """A VIO sends one failed sample, then nothing while it re-initialises: the trajectory has no
    hole, there is a GNSS-only pose at every fix of the silence, then FUSED again on the new
    segment; nothing is output twice and the stamps stay increasing."""
    odo = _fail_then_silent(drive, 40.0, 46.0)
    r = refusion(GlobalFusionConfig(), odo, drive.fixes, drive.calibration)
    stamps = [p.t_ns for p in r.poses]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    silent = [p for p in r.poses if 40.5 <= p.t_ns / 1e9 < 46]
    fixes = [f for f in drive.fixes if 40.5 <= f.t_ns / 1e9 < 46]
    assert len(silent) >= 0.9 * len(fixes)
    assert all(p.mode == FusionMode.GNSS_ONLY and p.orientation_degraded for p in silent)
    tru = truth_in_estimator_enu(drive, r.enu_origin_lla)
    tt = np.array(sorted(tru))
    P = np.array([tru[t] for t in tt])
    err = [np.linalg.norm(p.T_enu_body[:2, 3] - [np.interp(p.t_ns, tt, P[:, i]) for i in range(2)]) for p in silent]
    assert rmse(err) < 3.0
    assert any(p.mode == FusionMode.FUSED for p in r.poses if p.t_ns / 1e9 > 48)
    # with the odometry streaming, no extra poses appear at the fixes (but the first fix, which
    # comes before the first odometry-driven pose: the GNSS-only start)
    full = refusion(GlobalFusionConfig(), drive.odometry, drive.fixes, drive.calibration)
    odo_t = {o.t_ns for o in drive.odometry}
    first_odo_pose = next(p.t_ns for p in full.poses if p.t_ns in odo_t)
    at_fixes = [p.t_ns for p in full.poses if p.t_ns not in odo_t]
    assert at_fixes == [f.t_ns for f in drive.fixes if f.t_ns < first_odo_pose]
    assert len(full.poses) - len(at_fixes) == sum(1 for o in drive.odometry if o.t_ns >= first_odo_pose)


def test_segment_after_a_long_gap_is_aligned_to_gnss_afresh(drive):
    """A new odometry segment 10 s after the last one, in a frame turned by 90 deg: continuity
    would give a wrong heading, so the piece waits (GNSS_ONLY) until it has moved enough for its
    own yaw + translation fit, then FUSED again and accurate."""
    c, s_ = np.cos(np.pi / 2), np.sin(np.pi / 2)
    R = np.eye(4)
    R[:2, :2] = [[c, -s_], [s_, c]]
    odo = _fail_then_silent(drive, 40.0, 50.0, R)
    r = refusion(GlobalFusionConfig(), odo, drive.fixes, drive.calibration)
    fused = [c_ for c_ in r.mode_changes if c_.mode == FusionMode.FUSED and c_.t_ns / 1e9 > 50]
    assert fused and "new segment aligned" in fused[0].reason and fused[0].t_ns / 1e9 < 60
    tru = truth_in_estimator_enu(drive, r.enu_origin_lla)
    after = [p for p in r.poses if p.t_ns / 1e9 > fused[0].t_ns / 1e9 + 3.0]
    assert rmse(position_errors(after, tru)) < 1.0
    waiting = [p for p in r.poses if 50.5 < p.t_ns / 1e9 < fused[0].t_ns / 1e9]
    assert waiting and all(p.mode == FusionMode.GNSS_ONLY for p in waiting)


def test_determinism_same_bytes(drive):
    a = refusion(GlobalFusionConfig(), drive.odometry[:1200], drive.fixes[:300], drive.calibration)
    b = refusion(GlobalFusionConfig(), drive.odometry[:1200], drive.fixes[:300], drive.calibration)
    assert tum_lines([(p.t_ns, p.T_enu_body) for p in a.poses]) == tum_lines([(p.t_ns, p.T_enu_body) for p in b.poses])
    assert tum_lines(a.smoothed) == tum_lines(b.smoothed)
    assert [d.reason for d in a.decisions] == [d.reason for d in b.decisions]


def test_bad_input_is_skipped_with_counted_reasons(drive):
    ge = GlobalEstimator(GlobalFusionConfig(), drive.calibration)
    fixes = drive.fixes[:200]
    odo = drive.odometry[:800]
    bad_fixes = {
        20: replace_fix(fixes[20], lat_deg=float("nan")),
        30: replace_fix(fixes[30], status=int(GnssStatus.NO_FIX)),
        40: replace_fix(fixes[40], cov_enu_m2=np.zeros((3, 3))),
        50: replace_fix(fixes[50], cov_enu_m2=-np.eye(3)),
        60: replace_fix(fixes[60], covariance_type=9),
        70: replace_fix(fixes[70], covariance_type=int(CovarianceType.UNKNOWN)),
    }
    events = []
    for o in odo:
        events.append(("o", o))
    for i, f in enumerate(fixes):
        events.append(("g", bad_fixes.get(i, f)))
    events.sort(key=lambda e: (e[1].t_ns, e[0] == "g"))
    for k, (kind, m) in enumerate(events):
        if kind == "o":
            ge.feed_odometry(m)
            if k == 100:
                ge.feed_odometry(m)  # duplicate odometry stamp
                ge.feed_odometry(OdometrySample(m.t_ns + 1, np.full((4, 4), np.nan)))
        else:
            d = ge.feed_gnss(m)
            assert isinstance(d.reason, str) and d.reason
            if m is fixes[80]:
                assert not ge.feed_gnss(m).accepted  # duplicate stamp
                assert not ge.feed_gnss(fixes[79]).accepted  # backwards
    s = ge.skipped
    assert s["gnss: bad coordinates (NaN, infinite or out of range)"] == 1
    assert s["gnss: zero or negative covariance: default covariance used"] == 2
    assert s["gnss: unknown covariance type 9: default covariance used"] == 1
    assert s["gnss: covariance type UNKNOWN: default covariance used"] == 1
    assert s["gnss: duplicate stamp"] == 1 and s["gnss: backwards stamp"] == 1
    assert s["odometry: duplicate stamp"] == 1
    assert s["odometry: non-finite or malformed pose"] == 1
    reasons = [d.reason for d in ge.decisions]
    assert "invalid status -1" in reasons
    assert len(ge.latest_decisions()) == 202
    assert ge.mode == FusionMode.FUSED  # and it kept working


def test_live_threshold_change_applies_from_now(drive):
    ge = GlobalEstimator(GlobalFusionConfig(), drive.calibration)
    ev = sorted(
        [(o.t_ns, 0, o) for o in drive.odometry[:1600]] + [(f.t_ns, 1, f) for f in drive.fixes[:400]],
        key=lambda e: e[:2],
    )
    for t, kind, m in ev:
        if t > 50e9 and ge.config.gating.sigma_rms_threshold_m > 1:
            cfg = GlobalFusionConfig()
            cfg.gating.sigma_rms_threshold_m = 0.5  # every fix (sigma_rms 1.22 m) now fails Eq. 21
            ge.set_config(cfg)
        ge.feed_odometry(m) if kind == 0 else ge.feed_gnss(m)
    before = [d for d in ge.latest_decisions() if 20e9 < d.t_ns < 50e9]
    after = [d for d in ge.latest_decisions() if d.t_ns > 50e9]
    assert sum(d.accepted for d in before) > 0.85 * len(before)
    assert not any(d.accepted for d in after) and after[0].reason.startswith("sigma_rms")
    assert ge.mode == FusionMode.VIO_ONLY


def test_decisions_are_final_and_revisions_are_new_events(drive):
    """A returned decision is never changed: the first alignment's verdict on the fixes it was
    fitted to, and a fix accepted in hindsight, are new decisions naming the fix they revise,
    drained at the step that made them; the history's accepted count is what was finally fused."""
    fixes = list(drive.fixes[:400])
    fixes[3] = shift_fix(fixes[3], [40.0, 0.0, 0.0])  # an outlier while initialising
    ge = GlobalEstimator(GlobalFusionConfig(), drive.calibration)
    ev = sorted([(o.t_ns, 0, o) for o in drive.odometry[:1600]] + [(f.t_ns, 1, f) for f in fixes], key=lambda e: e[:2])
    returned, drained = {}, []
    for _, kind, m in ev:
        if kind == 0:
            ge.feed_odometry(m)
        else:
            d = ge.feed_gnss(m)
            returned[m.t_ns] = (d, d.accepted, d.reason)
        for r in ge.drain_gnss_revisions():
            assert r.t_ns == m.t_ns  # made at this step
            drained.append(r)
    assert ge.drain_gnss_revisions() == []
    revisions = [d for d in ge.decisions if d.is_revision]
    assert revisions == drained and revisions
    firsts = [d for d in ge.decisions if not d.is_revision]
    assert [d.t_ns for d in firsts] == [f.t_ns for f in fixes]
    for d in firsts:  # the history holds each decision as it was returned, unchanged
        got, accepted, reason = returned[d.t_ns]
        assert got is d and d.accepted == accepted and d.reason == reason
    by_fix = {d.t_ns: d for d in firsts}
    fitted = [r for r in revisions if "initial alignment" in r.reason]
    assert fitted and len({r.revises_t_ns for r in fitted}) == len(fitted)
    for r in fitted:
        assert by_fix[r.revises_t_ns].reason.startswith("provisional") and not by_fix[r.revises_t_ns].accepted
    outlier = [r for r in fitted if r.revises_t_ns == fixes[3].t_ns]
    assert len(outlier) == 1 and not outlier[0].accepted and outlier[0].reason == "outlier of the initial alignment"
    assert sum(r.accepted for r in fitted) >= 0.9 * len(fitted)
    latest = ge.latest_decisions()
    assert len(latest) == len(fixes) and latest == per_fix(ge.decisions)
    assert sum(d.accepted for d in ge.decisions) == sum(d.accepted for d in latest)


def test_odometry_covariance_check_agrees_with_the_eigenvalues():
    """The per-sample covariance check (Gershgorin's discs first, then the eigenvalues) keeps
    every positive semi-definite covariance and drops the others, diagonally dominant or not."""
    from collections import Counter

    from gvio.estimator.global_fusion.odometry import OdometryTrack

    rng = np.random.default_rng(3)
    track = OdometryTrack(GlobalFusionConfig(), Counter())
    kept = dropped = 0
    for i in range(400):
        B = rng.normal(size=(6, 6))
        C = B @ B.T * 1e-4  # positive definite, rarely diagonally dominant
        if i % 3 == 1:
            C = np.diag(rng.uniform(0.0, 1e-3, 6))  # diagonal: the discs decide
        if i % 3 == 2:
            C = C - 1.2 * np.linalg.eigvalsh(C)[0] * np.eye(6) - 1e-6 * np.eye(6)  # one negative eigenvalue
            C[np.diag_indices(6)] = np.abs(np.diag(C))
        psd = np.linalg.eigvalsh(0.5 * (C + C.T))[0] >= -1e-9 * max(1.0, float(np.abs(C).max()))
        out = track.checked_covariance(OdometrySample(i, np.eye(4), cov_pose=C))
        assert (out.cov_pose is not None) == psd
        kept += psd
        dropped += not psd
    assert kept > 200 and dropped > 50
