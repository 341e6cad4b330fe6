"""``gvio run`` / ``gvio eval`` end to end on the simulator's ``tiny`` scenario."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from gvio.app.cli import main as cli
from gvio.app.export import write_gnss_csv
from gvio.estimator.types import GnssDecision

FILES = [
    "global.tum",
    "global_smoothed.tum",
    "global_lla.csv",
    "global_smoothed_lla.csv",
    "local.tum",
    "gnss.csv",
    "modes.csv",
    "ground_truth.tum",
    "metrics.json",
    "config.yaml",
]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny")
    log = d / "tiny.mcap"
    assert (
        cli(["simulate", "--scenario", "tiny", "--seed", "3", "--no-images", "--no-progress", "--out", str(log)]) == 0
    )
    return log


@pytest.fixture(scope="module")
def run_dir(tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert cli(["run", str(tiny), "--out", str(out), "--no-progress"]) == 0
    return out


def test_run_writes_every_file_with_metrics(run_dir):
    for f in FILES:
        assert (run_dir / f).is_file(), f
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["ape_global"]["rmse_m"] < 2.0 and m["ape_global_smoothed"]["rmse_m"] < m["ape_global"]["rmse_m"] + 0.2
    assert m["ape_local"]["se3"]["rmse_m"] > 0 and "scale_error_pct" in m["ape_local"]
    assert m["vio_collapses_detected"] == 2  # tiny scripts one reset and one jump
    assert 50 < m["gnss_available_rate_pct"] < 100
    assert m["real_time_factor"] > 1
    tum = np.loadtxt(run_dir / "global.tum")
    assert tum.shape[1] == 8 and np.all(np.diff(tum[:, 0]) > 0)
    assert np.allclose(np.linalg.norm(tum[:, 4:], axis=1), 1.0, atol=1e-6)
    modes = (run_dir / "modes.csv").read_text().splitlines()
    assert modes[0] == "t,mode,phi,psi,reason" and any("GNSS_ONLY" in r for r in modes)
    gnss = (run_dir / "gnss.csv").read_text().splitlines()
    assert gnss[0].startswith("t,e_m,n_m,u_m,sigma_rms_m,chi2_stat")
    assert sum(',"invalid status -1"' in r for r in gnss) >= 5


def test_run_is_deterministic(tiny, run_dir, tmp_path):
    assert cli(["run", str(tiny), "--out", str(tmp_path), "--no-progress"]) == 0
    for f in FILES:
        if f != "metrics.json":
            assert (tmp_path / f).read_bytes() == (run_dir / f).read_bytes(), f


def test_baselines_and_eval_tables(tiny, run_dir, tmp_path, capsys):
    alw = tmp_path / "always"
    assert (
        cli(
            [
                "run",
                str(tiny),
                "--out",
                str(alw),
                "--fusion",
                "always",
                "--no-progress",
                "--set",
                "global_fusion.huber_k=1.0",
            ]
        )
        == 0
    )
    m = json.loads((alw / "metrics.json").read_text())
    assert m["fusion"] == "always" and m["gnss_available_rate_pct"] > 90
    capsys.readouterr()
    assert cli(["eval", str(run_dir), str(alw)]) == 0
    out = capsys.readouterr().out
    assert "Table 1" in out and "Table 2" in out and "truth_traj" in out and "VI Collapse Times" in out


def test_user_errors_are_one_line(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "gvio.app.cli", "run", str(tmp_path / "missing.mcap"), "--out", str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr and "missing.mcap" in r.stderr
    r = subprocess.run([sys.executable, "-m", "gvio.app.cli", "eval", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 2 and "metrics.json" in r.stderr


def test_odometry_sources():
    from types import SimpleNamespace

    from gvio.estimator.config import EstimatorConfig
    from gvio.estimator.pipeline import OdometrySourceUnavailable, Pipeline, _vio_result
    from gvio.estimator.types import Calibration

    try:
        import gvio.estimator.vio  # noqa: F401
    except ImportError:
        with pytest.raises(OdometrySourceUnavailable, match="vio"):
            Pipeline(EstimatorConfig(), Calibration(), odom_source="vio")
    with pytest.raises(OdometrySourceUnavailable, match="unknown odometry source"):
        Pipeline(EstimatorConfig(), Calibration(), odom_source="lidar")
    # a VioOutput-like result: fed while tracking or failed, not while initialising
    out = {
        "t_ns": 5,
        "T_odom_body": np.eye(4),
        "segment_id": 2,
        "cov_pose": None,
        "v_odom_mps": np.zeros(3),
        "failed": False,
        "track_ids": np.arange(3),
        "track_uv_px": np.zeros((3, 2)),
        "track_ages": np.ones(3),
    }
    odom, status, tracks = _vio_result(SimpleNamespace(status="initializing_static", **out))
    assert odom is None and status == "initializing_static" and len(tracks["ids"]) == 3
    odom, status, _ = _vio_result(SimpleNamespace(status="tracking", **out))
    assert odom.segment_id == 2 and odom.t_ns == 5 and not odom.failed
    out["failed"] = True
    assert _vio_result(SimpleNamespace(status="failed", **out))[0].failed


def test_effective_config_is_resolved_once_and_not_mutated():
    """The config a run saves is the one its pipeline runs with: the VIO's settings and the
    log metadata's covariance convention are applied to a copy, before the run."""
    from gvio.app.config import GvioConfig
    from gvio.app.odometry_sources import effective_config
    from gvio.estimator.pipeline import Pipeline
    from gvio.estimator.types import Calibration

    cfg = GvioConfig()
    assert cfg.global_fusion.odom_covariance == "auto" and cfg.global_fusion.calibration.estimate_time_offset
    vio = effective_config(cfg, "vio", {"odom_covariance": "per-step (simulator)"})
    assert vio.global_fusion.odom_covariance == "ignore"  # the metadata describes the log's /odom only
    assert not vio.global_fusion.calibration.estimate_time_offset
    log = effective_config(cfg, "log", {"odom_covariance": "per-step (simulator)"})
    assert log.global_fusion.odom_covariance == "per-step" and log.global_fusion.calibration.estimate_time_offset
    assert isinstance(log, GvioConfig) and cfg.global_fusion.odom_covariance == "auto"  # the input is untouched
    assert effective_config(cfg, "log", {}) is cfg
    pipe = Pipeline(log, Calibration(), odom_source="log")
    assert pipe.config == log and pipe.global_estimator is not None
    assert effective_config(vio, "vio", {}) == vio  # resolving again changes nothing


def test_one_loop_incremental_batch_and_refusion_agree():
    """``run`` is ``Run.step`` to the end; ``refusion`` is ``run`` over the merged streams; the
    recorder keeps what ``gvio run`` writes (poses, odometry, ground truth, counts)."""
    from test_global_synth import make_drive

    from gvio.app.export import tum_lines
    from gvio.estimator.config import EstimatorConfig
    from gvio.estimator.pipeline import Pipeline
    from gvio.estimator.run import Run, Streams, merge_streams, refusion, run
    from gvio.estimator.types import GroundTruthPose

    d = make_drive(duration_s=40.0, seed=3)
    truth = [GroundTruthPose(o.t_ns, np.eye(4)) for o in d.odometry[::50]]
    stream = list(merge_streams(d.odometry, d.fixes, truth))
    batch = run(Pipeline(EstimatorConfig(), d.calibration), stream)
    r = Run(Pipeline(EstimatorConfig(), d.calibration))
    for m in stream:
        r.step(m)
    inc = r.finish()
    again = refusion(EstimatorConfig(), d.odometry, d.fixes, d.calibration)
    for other in (inc, again):
        assert tum_lines(other.causal) == tum_lines(batch.causal)
        assert tum_lines(other.smoothed) == tum_lines(batch.smoothed)
        assert [x.reason for x in other.decisions] == [x.reason for x in batch.decisions]
    assert batch.fixes_fed == len(d.fixes) == sum(not x.is_revision for x in batch.decisions) and len(
        batch.local
    ) == len(d.odometry)
    assert len(batch.ground_truth) == len(truth) and not again.ground_truth
    assert batch.first_t_ns == stream[0].t_ns and batch.last_t_ns == stream[-1].t_ns
    assert len(batch.poses) > 0.9 * len(d.odometry)
    s = Streams.split(stream)
    assert (len(s.odometry), len(s.fixes), len(s.ground_truth)) == (len(d.odometry), len(d.fixes), len(truth))


def test_gnss_csv_writes_a_revision_as_its_own_row(tmp_path):
    p = np.array([1.0, 2.0, 3.0])
    nan = float("nan")
    d = GnssDecision(5_000_000_000, p, 1.2, 2.5, 11.3, False, "chi2 14.1 > 11.3")
    r = GnssDecision(6_500_000_000, p, 1.2, 3.1, 7.8, True, "accepted in hindsight", revises_t_ns=d.t_ns)
    write_gnss_csv(tmp_path / "gnss.csv", [d, GnssDecision(5_100_000_000, p, 1.2, nan, nan, True, "accepted"), r])
    rows = (tmp_path / "gnss.csv").read_text().splitlines()
    assert rows[0].endswith(",accepted,reason,revises_t")
    assert rows[1] == '5.000000000,1.0000,2.0000,3.0000,1.2000,2.5000,11.3000,0,"chi2 14.1 > 11.3",'
    assert rows[2].endswith(',,1,"accepted",')
    assert rows[3] == '6.500000000,1.0000,2.0000,3.0000,1.2000,3.1000,7.8000,1,"accepted in hindsight",5.000000000'
