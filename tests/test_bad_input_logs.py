"""Bad input of the kind foreign drives bring: odometry covariance that is NaN, negative or not
positive definite in part of the log, a receiver reporting zero sigma, a fix stream that starts
before or after the odometry, GNSS without odometry. The reader gives a counted, named problem
or passes the data on; ``gvio run`` finishes on each."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from log_support import rewrite_log

from gvio.app import cli
from gvio.app.logio.reader import open_log
from gvio.app.sim.simulate import simulate
from gvio.estimator.types import GnssFix, OdometrySample

NS = 1_000_000_000


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("drive") / "loop.mcap"
    simulate("calibration_loop", 4, p, duration_s=40.0, images=False, progress=False)
    return p


def _t0(drive: Path) -> int:
    return int(open_log(drive).metadata["start_time_ns"])


def _in(m, t0: int, a_s: float, b_s: float) -> bool:
    return t0 + a_s * NS <= m.t_ns < t0 + b_s * NS


def _odom_cov(drive: Path, out: Path, cov_of) -> Path:
    """Odometry covariance replaced between 10 and 20 s by ``cov_of(cov)``."""
    t0 = _t0(drive)

    def change(m):
        if isinstance(m, OdometrySample) and _in(m, t0, 10, 20):
            return dataclasses.replace(m, cov_pose=cov_of(np.array(m.cov_pose)))
        return m

    return rewrite_log(drive, out, change=change)


def _nan(c):
    c[0, 0] = np.nan
    return c


def _negative(c):
    c[1, 1] = -abs(c[1, 1]) - 1e-3
    return c


def _not_pd(c):
    c[0, 1] = c[1, 0] = 10.0 * np.sqrt(c[0, 0] * c[1, 1]) + 1e-3
    return c


CASES = {
    "odom_cov_nan": ("NaN or infinite pose covariance: pose kept without covariance", _nan),
    "odom_cov_negative": ("pose covariance negative variance: passed on as it is", _negative),
    "odom_cov_not_pd": ("pose covariance not positive semi-definite: passed on as it is", _not_pd),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_odometry_covariance_problems_are_counted(drive, tmp_path, name, capsys):
    reason, fn = CASES[name]
    p = _odom_cov(drive, tmp_path / f"{name}.mcap", fn)
    r = open_log(p)
    odo = list(r.measurements(("odom",)))
    assert len(odo) == 801  # every pose passed on
    assert r.problems[("/odom", reason)] == 200  # 10 s at 20 Hz, named and counted
    _run_ok(p, tmp_path, capsys)


def test_zero_sigma_receiver_is_passed_on(drive, tmp_path, capsys):
    t0 = _t0(drive)

    def change(m):
        if isinstance(m, GnssFix) and _in(m, t0, 15, 25):
            return dataclasses.replace(m, cov_enu_m2=np.zeros((3, 3)))
        return m

    p = rewrite_log(drive, tmp_path / "zero_sigma.mcap", change=change)
    r = open_log(p)
    fixes = list(r.measurements(("gnss",)))
    assert len(fixes) == 401 and sum(not np.any(f.cov_enu_m2) for f in fixes) == 100
    assert not r.problems  # judged by the estimator's gate, not dropped here
    m = _run_ok(p, tmp_path, capsys)
    assert m["gnss_fixes"] == 401
    assert m["skipped"]["gnss: zero or negative covariance: default covariance used"] == 100


@pytest.mark.parametrize("first", ["gnss", "odom"])
def test_one_stream_starts_late(drive, tmp_path, first, capsys):
    t0 = _t0(drive)
    late = OdometrySample if first == "gnss" else GnssFix

    def change(m):
        return None if isinstance(m, late) and m.t_ns < t0 + 10 * NS else m

    p = rewrite_log(drive, tmp_path / f"{first}_first.mcap", change=change)
    m = _run_ok(p, tmp_path, capsys)
    assert m["ape_global"] is not None
    # a pose from the first fix on: GNSS-only before the odometry, at once when the fixes come late
    assert m["time_to_first_global_pose_s"] <= (0.2 if first == "gnss" else 10.2)
    assert not any("initialising" in k for k in m["skipped"])


def test_gnss_without_odometry_is_a_gnss_only_run(drive, tmp_path, capsys):
    p = rewrite_log(drive, tmp_path / "gnss_only.mcap", kinds=("imu", "gnss", "ground_truth"))
    m = _run_ok(p, tmp_path, capsys)
    assert m["fusion"] == "gnss-only" and m["ape_global"]["n_poses"] > 300


def _run_ok(p: Path, tmp_path: Path, capsys) -> dict:
    out = tmp_path / f"run_{p.stem}"
    rc = cli.main(["run", str(p), "--out", str(out), "--no-progress"])
    o, e = capsys.readouterr()
    assert rc == 0 and "Traceback" not in o + e
    return json.loads((out / "metrics.json").read_text())


SKIPS = {
    "odom_cov_nan": "odometry: covariance missing in part of the stream: configured sigmas for its step",
    "odom_cov_negative": "odometry: covariance with a negative variance: configured sigmas for its step",
    "odom_cov_not_pd": "odometry: covariance not positive semi-definite: configured sigmas for its step",
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_odometry_covariance_problems_are_counted_skips_of_the_run(drive, tmp_path, name, capsys):
    """The run counts each unusable covariance by name in metrics.json (the reader turns NaN into
    none, so the estimator sees a covariance missing where the stream had one); gvio info says
    how many there are and what a run does with them."""
    _reason, fn = CASES[name]
    p = _odom_cov(drive, tmp_path / f"{name}.mcap", fn)
    m = _run_ok(p, tmp_path, capsys)
    assert m["skipped"][SKIPS[name]] == 200
    assert not any(k.startswith("odometry: covariance") and k != SKIPS[name] for k in m["skipped"])
    assert m["odometry_model"]["factors_by_covariance"].get("configured sigmas", 0) > 0
    assert m["ape_global"]["rmse_m"] < 3.0
    assert cli.main(["info", str(p)]) == 1  # the problems make info's exit code 1
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("odometry covariance:"))
    assert "200 poses with a NaN, negative or not positive semi-definite covariance" in line
