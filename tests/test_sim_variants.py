"""Simulator variants standing for drives recorded by other means: each config key does what it
says in the written log (read back with mcap_ros2, not with our reader), and the logs conform."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pymap3d
import pytest
from sim_support import read_log

from gvio.app.errors import UserError
from gvio.app.sim.config import VARIANTS, make_sim_config
from gvio.app.sim.simulate import simulate

CHECK_LOG = Path("/work/shared/tools/check_log.py")
NS = 1_000_000_000

# every variant on, with parameters of this test's own (not the preset's), on a drive without
# scripted faults; noise off so that each systematic effect can be measured exactly
SETS = [
    "gnss.rate_hz=4",
    "gnss.sigma_enu_m=[1.2,1.2,2.5]",
    "gnss.outages.count=1",
    "gnss.outages.duration_s=12",
    "gnss.outages.first_s=20",
    "gnss.multipath.count=2",
    "gnss.multipath.duration_s=2",
    "gnss.multipath.first_s=8",
    "gnss.multipath_min_m=15",
    "gnss.multipath_max_m=40",
    "gnss.optimistic.count=1",
    "gnss.optimistic.duration_s=6",
    "gnss.optimistic.first_s=40",
    "gnss.optimistic_error_m=5",
    "odom.covariance=zero",
    "odom.covariance_in_metadata=false",
    "odom.scale_error=0.012",
    "odom.yaw_drift_rad_per_s=0.001",
    "odom.origin_resets_s=[35]",
    "odom.frame_id=world",
]


@pytest.fixture(scope="module")
def variant_log(tmp_path_factory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("variants") / "v.mcap"
    simulate("calibration_loop", 3, out, duration_s=55.0, noise=False, images=False, sets=SETS, progress=False)
    return out, read_log(out)


def _faults(L, source: str) -> list[dict]:
    return [f for f in L.fault_list() if f["params"].get("source") == source]


def test_variant_log_conforms(variant_log):
    path, _ = variant_log
    if not CHECK_LOG.exists():
        pytest.skip("check_log.py not available")
    r = subprocess.run([sys.executable, str(CHECK_LOG), str(path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_gnss_rate_and_reported_sigma(variant_log):
    _, L = variant_log
    valid = L.gnss_status >= 0
    dt = np.diff(L.gnss_t[valid]) / NS
    assert np.median(dt) == pytest.approx(0.25)
    cov = L.gnss_cov[valid]
    assert np.allclose(np.sqrt(cov[:, 0, 0]), 1.2) and np.allclose(np.sqrt(cov[:, 2, 2]), 2.5)


def test_outage_is_written_as_nan_no_fix(variant_log):
    _, L = variant_log
    (f,) = _faults(L, "gnss.outages")
    assert f["kind"] == "gnss_no_fix_nan" and f["t_end_s"] - f["t_start_s"] == pytest.approx(12.0)
    t = (L.gnss_t - int(L.meta["start_time_ns"])) / NS
    inside = (t >= f["t_start_s"]) & (t < f["t_end_s"])
    assert inside.sum() == 48  # 12 s at 4 Hz: the receiver keeps publishing
    assert np.all(L.gnss_status[inside] == -1) and np.all(L.gnss_covtype[inside] == 0)
    assert np.all(np.isnan(L.gnss_lla[inside])) and np.all(np.isfinite(L.gnss_lla[~inside]))


def _fix_errors_enu(L) -> tuple[np.ndarray, np.ndarray]:
    """(t since start s, ENU error of each fix against the true antenna) with noise off."""
    lat0, lon0, alt0 = (float(L.meta[k]) for k in ("enu_origin_lat_deg", "enu_origin_lon_deg", "enu_origin_alt_m"))
    t = (L.gnss_t - int(L.meta["start_time_ns"])) / NS
    e, n, u = pymap3d.geodetic2enu(L.gnss_lla[:, 0], L.gnss_lla[:, 1], L.gnss_lla[:, 2], lat0, lon0, alt0)
    gt_t = (L.gt_t - int(L.meta["start_time_ns"])) / NS
    k = np.clip(np.searchsorted(gt_t, t), 0, len(gt_t) - 1)
    lever = np.asarray(L.jmeta("p_body_gnss_true_m"))
    p_ant = L.gt_p[k] + np.einsum("nij,j->ni", L.gt_R[k], lever)
    return t, np.stack([e, n, u], axis=1) - p_ant


def test_multipath_jumps_and_optimistic_stretch(variant_log):
    _, L = variant_log
    t, err = _fix_errors_enu(L)
    mp = _faults(L, "gnss.multipath")
    assert len(mp) == 2
    for f in mp:
        assert 15.0 <= f["magnitude"] <= 40.0
        inside = (t >= f["t_start_s"]) & (t < f["t_end_s"])
        assert np.allclose(np.linalg.norm(err[inside, :2], axis=1), f["magnitude"], atol=1e-3)
    (op,) = _faults(L, "gnss.optimistic")
    inside = (t >= op["t_start_s"]) & (t < op["t_end_s"])
    assert inside.sum() == 24
    assert np.allclose(np.linalg.norm(err[inside], axis=1), 5.0, atol=1e-3)
    assert np.allclose(np.sqrt(L.gnss_cov[inside, 0, 0]), 1.2)  # reported as nominal
    clean = ~inside & (L.gnss_status >= 0)
    for f in mp:
        clean &= ~((t >= f["t_start_s"]) & (t < f["t_end_s"]))
    assert np.abs(err[clean]).max() < 1e-3
    assert json.loads(L.meta["gnss_corrupted_intervals"])  # the truth a checker needs


def test_vins_like_odometry(variant_log):
    _, L = variant_log
    assert "odom_covariance" not in L.meta
    assert set(L.odom_frame) == {"world"} and not np.any(L.odom_cov)
    t = (L.odom_t - int(L.meta["start_time_ns"])) / NS
    i = int(np.searchsorted(t, 35.0))
    assert np.linalg.norm(L.odom_p[i]) < 1e-9 < np.linalg.norm(L.odom_p[i - 1])  # back to its origin
    segs = L.jmeta("odom_segments")
    assert [s["t_start_s"] for s in segs] == [0.0, pytest.approx(35.0)]
    # scale: distance in the odometry / true distance over the first segment
    gt_t = (L.gt_t - int(L.meta["start_time_ns"])) / NS
    sel = t < 35.0
    d_odom = np.sum(np.linalg.norm(np.diff(L.odom_p[sel], axis=0), axis=1))
    g = gt_t < t[sel][-1] + 1e-6
    d_true = np.sum(np.linalg.norm(np.diff(L.gt_p[g][::2], axis=0), axis=1))
    assert d_odom / d_true == pytest.approx(1.012, abs=2e-3)
    # yaw drift: heading error grows at 1 mrad/s from the segment start

    def yaw(R):
        return np.arctan2(R[:, 1, 0], R[:, 0, 0])

    k = np.clip(np.searchsorted(gt_t, t), 0, len(gt_t) - 1)
    dyaw = np.unwrap(yaw(L.odom_R) - yaw(L.gt_R[k]))
    j = int(np.searchsorted(t, 30.0))
    assert (dyaw[j] - dyaw[0]) == pytest.approx(0.030, abs=2e-3)


def test_absolute_covariance_grows_and_is_described(tmp_path):
    out = tmp_path / "abs.mcap"
    sets = ["odom.covariance=absolute", "odom.origin_resets_s=[20]"]
    simulate("calibration_loop", 1, out, duration_s=30.0, images=False, sets=sets, progress=False)
    L = read_log(out)
    assert L.meta["odom_covariance"].startswith("absolute")
    t = (L.odom_t - int(L.meta["start_time_ns"])) / NS
    tr = np.trace(L.odom_cov[:, :3, :3], axis1=1, axis2=2)
    first = t < 20.0
    # grows (a yaw-position correlation may take a hair off the position block now and then)
    assert np.all(tr[first] >= 0.999 * np.maximum.accumulate(tr[first])) and tr[first][-1] > 20 * tr[0]
    assert tr[~first][0] < 0.01 * tr[first][-1]  # a new segment starts afresh
    for C in L.odom_cov[::50]:
        assert np.all(np.linalg.eigvalsh(C) > 0)


@pytest.mark.parametrize("style, status, finite", [("no_fix_frozen", -1, True), ("absent", None, None)])
def test_outage_message_styles(tmp_path, style, status, finite):
    out = tmp_path / f"{style}.mcap"
    sets = [
        "gnss.outages.count=1",
        "gnss.outages.duration_s=5",
        "gnss.outages.first_s=10",
        f"gnss.outage_messages={style}",
    ]
    simulate("calibration_loop", 1, out, duration_s=20.0, images=False, sets=sets, progress=False)
    L = read_log(out)
    t = (L.gnss_t - int(L.meta["start_time_ns"])) / NS
    inside = (t >= 10.0) & (t < 15.0)
    if status is None:
        assert not inside.any()
    else:
        assert inside.sum() == 50 and np.all(L.gnss_status[inside] == status)
        assert np.all(np.isfinite(L.gnss_lla[inside])) == finite


def test_preset_turns_everything_on_and_sets_override_it():
    cfg = make_sim_config({}, None, ["gnss.rate_hz=2"], variant="foreign")
    assert cfg.gnss.rate_hz == 2.0 and cfg.gnss.sigma_enu_m == (1.5, 1.5, 3.0)
    assert cfg.gnss.outages.count == 2 and cfg.gnss.outages.duration_s == 45.0
    assert cfg.odom.covariance == "zero" and not cfg.odom.covariance_in_metadata
    assert cfg.odom.scale_error == pytest.approx(0.012) and cfg.odom.origin_resets_s
    assert set(VARIANTS) >= {"foreign"}
    with pytest.raises(UserError, match="unknown"):
        make_sim_config({}, None, None, variant="nope")
    with pytest.raises(UserError, match="multipath_max_m"):
        make_sim_config({}, None, ["gnss.multipath_min_m=20", "gnss.multipath_max_m=10"])


def test_episodes_do_not_overlap_and_stay_in_the_drive():
    from gvio.app.sim.faults import config_faults

    cfg = make_sim_config({}, None, None, variant="foreign")
    faults = config_faults(cfg, 300.0, np.random.default_rng(0))
    gnss = sorted((f.t_start_s, f.t_end_s) for f in faults if f.kind.startswith("gnss"))
    assert all(b0 <= a1 for (a0, b0), (a1, b1) in zip(gnss, gnss[1:]))
    assert all(0 <= a < b <= 300.0 for a, b in gnss)


def test_gvio_info_says_what_the_odometry_covariance_looks_like(variant_log, tmp_path):
    from gvio.app.info import format_info, inspect_log

    path, _ = variant_log
    info = inspect_log(path)
    assert info.odom_covariance.startswith("zero in all of the first") and "metadata: silent" in info.odom_covariance
    p = tmp_path / "abs.mcap"
    simulate("calibration_loop", 1, p, duration_s=25.0, images=False, sets=["odom.covariance=absolute"], progress=False)
    info = inspect_log(p)
    assert info.odom_covariance.startswith("growing along the segment") and "absolute:" in info.odom_covariance
    assert "odometry covariance: growing" in format_info(info)
    p = tmp_path / "step.mcap"
    simulate("calibration_loop", 1, p, duration_s=25.0, images=False, progress=False)
    assert inspect_log(p).odom_covariance.startswith("not growing")
