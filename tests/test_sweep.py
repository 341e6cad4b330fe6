"""``gvio sweep`` on Ray: a row is ``gvio run``, failures are rows, a killed worker is retried,
``--resume`` and Ctrl-C keep the database whole, and ``--address`` joins a separate head."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

pytest.importorskip("ray")
pytest.importorskip("duckdb")

from gvio.app.sweep.db import SweepDB  # noqa: E402
from gvio.app.sweep.driver import LogSpec, SweepPlan, run_sweep  # noqa: E402
from gvio.app.sweep.space import Objective, parse_space, setting_id  # noqa: E402
from gvio.app.sweep.task import TIMING_KEYS  # noqa: E402

GVIO = [sys.executable, "-m", "gvio.app.cli"]
SPACE = {"parameters": {"global_fusion.gating.chi2_confidence": [0.99]}}
SETTING = {"global_fusion.gating.chi2_confidence": 0.99}


def _without_timings(m: dict) -> dict:
    return {k: v for k, v in m.items() if k not in TIMING_KEYS}


def _drop_topics(src: Path, dst: Path, drop: set[str]) -> None:
    """A copy of an MCAP log without some topics (a log with no GNSS, no odometry)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        summary = reader.get_summary()
        w = Writer(f_out)
        w.start(profile=reader.get_header().profile, library="test")
        schema_ids, channel_ids = {}, {}
        for m in reader.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        for schema, channel, msg in reader.iter_messages():
            if channel.topic in drop:
                continue
            if schema is not None and schema.id not in schema_ids:
                schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channel_ids:
                channel_ids[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schema_ids.get(channel.schema_id, 0), channel.metadata
                )
            w.add_message(channel_ids[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()
        assert summary is not None


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep_logs")
    good = d / "tiny1.mcap"
    subprocess.run(
        GVIO + ["simulate", "--scenario", "tiny", "--seed", "1", "--no-images", "--no-progress", "--out", str(good)],
        check=True,
        capture_output=True,
    )
    corrupt = d / "corrupt.mcap"
    corrupt.write_bytes(b"\x89MCAP0\r\n" + os.urandom(4096))
    no_gnss = d / "no_gnss.mcap"
    _drop_topics(good, no_gnss, {"/gnss/fix"})
    no_odom = d / "no_odom.mcap"
    _drop_topics(good, no_odom, {"/odom"})
    return {"good": good, "corrupt": corrupt, "no_gnss": no_gnss, "no_odom": no_odom, "missing": d / "missing.mcap"}


@pytest.fixture(scope="module")
def ray_local(tmp_path_factory):
    """One local Ray (2 CPUs) for the in-process sweeps; workers see the kill-marker variable."""
    import ray

    marker = tmp_path_factory.mktemp("kill") / "marker"
    os.environ["GVIO_SWEEP_KILL_MARKER"] = str(marker)
    temp_dir = tempfile.mkdtemp(prefix="gvr", dir="/tmp")
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False, _temp_dir=temp_dir)
    yield marker
    ray.shutdown()
    shutil.rmtree(temp_dir, ignore_errors=True)
    os.environ.pop("GVIO_SWEEP_KILL_MARKER", None)


def _plan(paths: list[Path]) -> SweepPlan:
    return SweepPlan(
        logs=[LogSpec(str(p), str(p), "search") for p in paths],
        space=parse_space(SPACE),
        objective=Objective.parse("ape_global.rmse_m:mean"),
    )


def _runs(db_path: Path) -> dict[tuple[str, str], dict]:
    db = SweepDB(db_path, read_only=True)
    try:
        cur = db.con.execute("SELECT * FROM runs")
        cols = [c[0] for c in cur.description]
        return {(r[0], r[1]): dict(zip(cols, r)) for r in cur.fetchall()}
    finally:
        db.close()


@pytest.fixture(scope="module")
def good_sweep(logs, ray_local, tmp_path_factory):
    db = tmp_path_factory.mktemp("good") / "sweep.duckdb"
    summary = run_sweep(_plan([logs["good"]]), db, jobs=2, progress=False)
    return db, summary


def test_a_sweep_row_is_gvio_run_figure_for_figure(logs, good_sweep, tmp_path):
    db, summary = good_sweep
    assert summary.rows_written == 2 and summary.rows_failed == 0
    runs = _runs(db)
    for overrides in ({}, SETTING):
        row = runs[(setting_id(overrides), str(logs["good"]))]
        assert row["status"] == "ok", row["error"]
        out = tmp_path / setting_id(overrides)
        sets = [a for k, v in overrides.items() for a in ("--set", f"{k}={v}")]
        subprocess.run(
            GVIO + ["run", str(logs["good"]), "--out", str(out), "--no-progress"] + sets,
            check=True,
            capture_output=True,
        )
        expected = json.loads((out / "metrics.json").read_text())
        assert _without_timings(json.loads(row["metrics"])) == _without_timings(expected)
        assert row["ape_global_rmse_m"] == expected["ape_global"]["rmse_m"]
        assert row["nees_mean"] is not None and row["nees_mean"] > 0
        assert row["gvio_version"] and row["task_time_s"] > 0
    # the two settings differ (the setting reached the run)
    a, b = (json.loads(runs[(setting_id(o), str(logs["good"]))]["metrics"]) for o in ({}, SETTING))
    assert a["gnss_accepted"] != b["gnss_accepted"]


def test_bad_logs_are_failed_rows_and_a_killed_worker_is_retried(logs, good_sweep, ray_local, tmp_path):
    marker = ray_local
    marker.write_text(str(logs["good"]))  # the first worker fusing the good log dies (os._exit) once
    paths = [logs[k] for k in ("good", "corrupt", "no_gnss", "no_odom", "missing")]
    db = tmp_path / "bad.duckdb"
    summary = run_sweep(_plan(paths), db, jobs=2, progress=False)
    assert not marker.exists(), "no worker was killed"
    runs = _runs(db)
    assert len(runs) == 10 and summary.rows_failed == 8
    reasons = {Path(log_id).name: r["error"] for (sid, log_id), r in runs.items() if sid == "defaults"}
    assert reasons["tiny1.mcap"] is None
    assert "no GNSS" in reasons["no_gnss.mcap"]
    assert "no usable odometry" in reasons["no_odom.mcap"]
    assert "no such log" in reasons["missing.mcap"]
    assert reasons["corrupt.mcap"]
    # the good log's rows (one of them re-run after the kill) equal the clean sweep's
    clean = _runs(good_sweep[0])
    for sid in ("defaults", setting_id(SETTING)):
        k = (sid, str(logs["good"]))
        assert _without_timings(json.loads(runs[k]["metrics"])) == _without_timings(json.loads(clean[k]["metrics"]))
    # a setting with a failed log is never best
    d = SweepDB(db, read_only=True)
    agg = d.con.execute("SELECT n_failed, objective FROM aggregates WHERE setting_id = 'defaults'").fetchone()
    d.close()
    assert agg == (4, None)


def test_resume_runs_only_what_is_missing(logs, good_sweep, ray_local, tmp_path):
    db = tmp_path / "resume.duckdb"
    db.write_bytes(good_sweep[0].read_bytes())
    key = (setting_id(SETTING), str(logs["good"]))
    con = SweepDB(db)
    con.con.execute("DELETE FROM runs WHERE setting_id = ?", [key[0]])
    con.close()
    summary = run_sweep(_plan([logs["good"]]), db, jobs=2, resume=True, progress=False)
    assert (summary.rows_written, summary.rows_skipped) == (1, 1)
    again, clean = _runs(db), _runs(good_sweep[0])
    assert _without_timings(json.loads(again[key]["metrics"])) == _without_timings(json.loads(clean[key]["metrics"]))
    with pytest.raises(Exception, match="exists: add --resume"):
        run_sweep(_plan([logs["good"]]), db, jobs=2, progress=False)


def _space_file(tmp_path: Path, values: list[float]) -> Path:
    p = tmp_path / "space.yaml"
    p.write_text(json.dumps({"parameters": {"global_fusion.gating.chi2_confidence": values}}))
    return p


def test_unknown_key_is_refused_before_any_work(logs, tmp_path):
    p = tmp_path / "space.yaml"
    p.write_text("parameters:\n  global_fusion.gating.chi2_confidense: [0.9]\n")
    r = subprocess.run(
        GVIO + ["sweep", str(logs["good"]), "--space", str(p), "--out", str(tmp_path / "x.duckdb")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2
    assert "global_fusion.gating.chi2_confidense: unknown configuration key" in r.stderr
    assert not (tmp_path / "x.duckdb").exists()


def test_ctrl_c_leaves_a_consistent_database_that_resume_completes(logs, tmp_path):
    values = [0.8, 0.82, 0.84, 0.86, 0.88, 0.9, 0.92, 0.93, 0.95, 0.97, 0.98, 0.99]
    total = len(values) + 1  # the settings and the defaults
    space = _space_file(tmp_path, values)
    db = tmp_path / "int.duckdb"
    cmd = GVIO + ["sweep", str(logs["good"]), "--space", str(space), "--out", str(db), "--jobs", "2"]
    env = os.environ | {"RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("GVIO_SWEEP_KILL_MARKER", None)
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    seen = ""
    t_end = time.monotonic() + 240

    def written() -> int:  # the progress bar's "done=N" (it refreshes at most twice a second: N may jump)
        found = re.findall(r"done=(\d+)", seen)
        return int(found[-1]) if found else 0

    while written() < 2 and time.monotonic() < t_end:  # at least two runs written
        ch = proc.stderr.read(1)
        if not ch:
            break
        seen += ch
    assert written() >= 2, seen[-2000:]
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    runs = _runs(db)
    assert 2 <= len(runs) < total
    d = SweepDB(db, read_only=True)
    agg = d.con.execute(
        "SELECT a.setting_id, a.n_logs, count(r.log_id) FROM aggregates a JOIN runs r USING (setting_id) GROUP BY ALL"
    ).fetchall()
    d.close()
    assert agg and all(n == m for _, n, m in agg)  # each aggregate was written with its setting's last run
    r = subprocess.run(cmd + ["--resume", "--no-progress"], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"{total - len(runs)} runs written" in r.stdout
    assert len(_runs(db)) == total


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _processes_using(path: str) -> list[int]:
    """PIDs whose command line or open files mention ``path`` (the head's own temp dir)."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            if path in (d / "cmdline").read_bytes().decode(errors="replace"):
                pids.append(int(d.name))
                continue
            if any(path in os.readlink(fd) for fd in (d / "fd").iterdir()):
                pids.append(int(d.name))
        except (OSError, PermissionError):
            continue
    return pids


def _stop_head(temp_dir: str) -> None:
    """Stops the processes of the head started with ``temp_dir`` (and only those: not ``ray stop``)."""
    for sig, wait_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        pids = _processes_using(temp_dir)
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        t_end = time.monotonic() + wait_s
        while _processes_using(temp_dir) and time.monotonic() < t_end:
            time.sleep(0.2)
    assert not _processes_using(temp_dir)


def test_sweep_joins_a_separate_ray_head_by_address(logs, tmp_path):
    temp_dir = tempfile.mkdtemp(prefix="gvh", dir="/tmp")
    port = _free_port()
    env = os.environ | {"RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("GVIO_SWEEP_KILL_MARKER", None)
    ray_bin = str(Path(sys.executable).parent / "ray")
    try:
        subprocess.run(
            [ray_bin, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=2",
             "--include-dashboard=false", f"--temp-dir={temp_dir}", "--disable-usage-stats"],
            check=True, capture_output=True, env=env, timeout=120,
        )  # fmt: skip
        space = _space_file(tmp_path, [0.99])
        db = tmp_path / "cluster.duckdb"
        r = subprocess.run(
            GVIO + ["sweep", str(logs["good"]), "--space", str(space), "--out", str(db), "--no-progress",
                    "--address", f"127.0.0.1:{port}"],
            capture_output=True, text=True, env=env, timeout=600,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr[-3000:]
        runs = _runs(db)
        assert len(runs) == 2 and all(v["status"] == "ok" for v in runs.values())
    finally:
        _stop_head(temp_dir)
        shutil.rmtree(temp_dir, ignore_errors=True)


def test_report_writes_a_best_yaml_that_gvio_run_takes(logs, good_sweep, tmp_path):
    from gvio.app.sweep.report import write_report

    db, _ = good_sweep
    rep = write_report(db, out_dir=tmp_path / "report")
    assert rep.best_id in ("defaults", setting_id(SETTING))
    assert rep.html.exists() and "Best settings" in rep.html.read_text()
    assert "objective ape_global.rmse_m:mean" in rep.summary_text
    out = tmp_path / "run"
    subprocess.run(
        GVIO + ["run", str(logs["good"]), "--config", str(rep.best_yaml), "--out", str(out), "--no-progress"],
        check=True,
        capture_output=True,
    )
    row = _runs(db)[(rep.best_id, str(logs["good"]))]
    assert _without_timings(json.loads((out / "metrics.json").read_text())) == _without_timings(
        json.loads(row["metrics"])
    )
    # export
    d = SweepDB(db, read_only=True)
    written = d.export(tmp_path / "export", fmt="csv")
    d.close()
    assert {p.name for p in written} >= {"runs.csv", "aggregates.csv"}
    assert (tmp_path / "export" / "runs.csv").read_text().count("\n") == 3  # header + 2 rows


def test_tpe_search_runs_its_trials_and_resumes(logs, ray_local, tmp_path):
    space = parse_space(
        {
            "parameters": {
                "global_fusion.gating.chi2_confidence": {"low": 0.8, "high": 0.999},
                "global_fusion.gating.chi2_window": {"low": 2, "high": 8, "int": True},
            }
        }
    )
    plan = SweepPlan(
        logs=[LogSpec(str(logs["good"]), str(logs["good"]), "search")],
        space=space,
        objective=Objective.parse("ape_global.rmse_m:mean"),
        search="tpe",
        trials=3,
    )
    db = tmp_path / "tpe.duckdb"
    s1 = run_sweep(plan, db, jobs=2, progress=False)
    assert s1.rows_written == 4 and s1.rows_failed == 0  # 3 trials + the defaults
    d = SweepDB(db, read_only=True)
    trials = d.con.execute("SELECT overrides FROM settings WHERE origin = 'tpe'").fetchall()
    d.close()
    for (ov,) in trials:
        v = json.loads(ov)
        assert 0.8 <= v["global_fusion.gating.chi2_confidence"] <= 0.999
        assert isinstance(v["global_fusion.gating.chi2_window"], int)
    plan.trials = 5  # resume: the 3 trials are given back to the sampler, 2 more are run
    s2 = run_sweep(plan, db, jobs=2, resume=True, progress=False)
    assert (s2.rows_written, s2.rows_skipped) == (2, 4)


def test_a_ctrl_c_swallowed_inside_a_library_callback_still_stops_the_loop():
    """Ray's waits and DuckDB's statements run Python signal handlers inside C code, which may
    swallow the KeyboardInterrupt or turn it into their own error: the driver remembers the
    Ctrl-C and its loop raises it at the next step instead of running the sweep to its end."""
    from collections import deque

    from gvio.app.sweep.driver import _Driver

    d = _Driver.__new__(_Driver)
    d.queue, d.inflight, d.interrupted = deque([("s", None)]), {}, False
    steps = []
    d._step = lambda logs: steps.append(1) or (len(steps) > 3 and d.queue.clear())
    try:
        d._on_sigint(signal.SIGINT, None)
    except KeyboardInterrupt:
        pass  # what a C callback swallowing it would do
    with pytest.raises(KeyboardInterrupt):
        d._drain([])
    assert steps == []
