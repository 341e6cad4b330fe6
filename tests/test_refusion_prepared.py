"""``PreparedInputs``: re-fusions of one log that keep what each measurement alone gives them
(``refusion(..., prepared=)``) produce what re-fusions without it produce, for any thresholds."""

from __future__ import annotations

import dataclasses

import numpy as np
from test_global_synth import make_drive

from gvio.app.export import tum_lines
from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.global_fusion.prepared import PreparedInputs
from gvio.estimator.run import refusion
from gvio.estimator.types import CovarianceType, GnssFix


def _with_bad_inputs(d):
    """The drive's streams with a few inputs the checks refuse or repair (their verdicts are kept too)."""
    odo = list(d.odometry)
    cov = np.eye(6) * 1e-4
    for i in range(len(odo)):
        odo[i] = dataclasses.replace(odo[i], cov_pose=cov)
    T_nan = odo[100].T_odom_body.copy()
    T_nan[0, 3] = np.nan
    odo[100] = dataclasses.replace(odo[100], T_odom_body=T_nan)
    bad = -np.eye(6)  # a negative variance
    odo[200] = dataclasses.replace(odo[200], cov_pose=bad)
    odo[300] = dataclasses.replace(odo[300], cov_pose=None)  # missing where the stream had one
    fixes = list(d.fixes)
    fixes[40] = dataclasses.replace(fixes[40], covariance_type=CovarianceType.UNKNOWN)
    fixes[50] = dataclasses.replace(fixes[50], lat_deg=float("nan"))
    return odo, fixes


def _same(a, b) -> None:
    assert tum_lines(a.causal) == tum_lines(b.causal)
    assert tum_lines(a.smoothed) == tum_lines(b.smoothed)
    assert [(x.t_ns, x.accepted, x.reason, repr(x.chi2_stat)) for x in a.decisions] == [
        (x.t_ns, x.accepted, x.reason, repr(x.chi2_stat)) for x in b.decisions
    ]
    assert [np.asarray(x.p_enu_m).tobytes() for x in a.decisions] == [
        np.asarray(x.p_enu_m).tobytes() for x in b.decisions
    ]
    assert list(a.skipped.items()) == list(b.skipped.items())
    assert [m.reason for m in a.mode_changes] == [m.reason for m in b.mode_changes]
    assert [c.as_dict() for c in a.calibration_history] == [c.as_dict() for c in b.calibration_history]


def test_refusions_with_one_prepared_instance_match_refusions_without():
    d = make_drive(duration_s=60.0, seed=5)
    odo, fixes = _with_bad_inputs(d)
    base = GlobalFusionConfig()
    tight = base.model_copy(
        update={"gating": base.gating.model_copy(update={"chi2_confidence": 0.9, "chi2_window": 2})}
    )
    prepared = PreparedInputs()
    for cfg in (base, tight, base):
        plain = refusion(cfg, odo, fixes, d.calibration)
        kept = refusion(cfg, odo, fixes, d.calibration, prepared=prepared)
        _same(plain, kept)
        assert plain.skipped["odometry: non-finite or malformed pose"] == 1
    n = len(prepared)
    assert n > len(odo)  # per-sample verdicts, fixes and twists were kept ...
    refusion(base, odo, fixes[:-20], d.calibration, prepared=prepared)
    assert len(prepared) == n  # ... and a subset of the same objects (an outage) adds nothing


def test_prepared_results_are_keyed_by_the_object_and_the_setting():
    pp = PreparedInputs()
    fix = GnssFix(1, 48.0, 11.0, 500.0, np.eye(3) * 4.0, covariance_type=CovarianceType.DIAGONAL_KNOWN)
    same_stamp = dataclasses.replace(fix, cov_enu_m2=np.eye(3) * 9.0)
    assert pp.fix_covariance(fix, 5.0).sigma_rms_m == 2.0
    assert pp.fix_covariance(same_stamp, 5.0).sigma_rms_m == 3.0  # another object: its own result
    unknown = dataclasses.replace(fix, covariance_type=CovarianceType.UNKNOWN)
    assert pp.fix_covariance(unknown, 5.0).sigma_rms_m == 5.0
    assert pp.fix_covariance(unknown, 7.0).sigma_rms_m == 7.0  # another default sigma: computed again
    T_a, T_b = np.eye(4), np.eye(4)
    T_b[0, 3] = 1.0
    T_c = T_b.copy()
    T_c[1, 3] = 1.0
    assert np.allclose(pp.twist(T_a, T_b)[3:], [1.0, 0.0, 0.0])
    assert np.allclose(pp.twist(T_a, T_c)[3:], [1.0, 1.0, 0.0])  # same first pose, another second
