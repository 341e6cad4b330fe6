"""What a worker does: simulate a log, prepare a log's odometry, fuse one (log, setting).

``run_one`` is the single adapter between the sweep and ``gvio run``: everything else in the
sweep depends on the dict it returns (the figures of metrics.json, plus the NEES the sweep
computes from the run's outputs), not on how the run is done.

Tasks return plain dicts and never raise for a bad log: the error goes into the dict, so a log
that fails is a failed row and the sweep goes on. Only a dead worker process makes Ray retry.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import socket
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from gvio.app.sweep.space import overrides_to_set_args

#: metrics.json keys that are measured timings, not results (left out of "same as gvio run" checks)
TIMING_KEYS = ("run_time_s", "real_time_factor", "run_cpu_s", "stage_time_ms", "update_time_ms")

#: position NEES: 3 degrees of freedom; two-sided 95 % bounds of chi-square(3)
NEES_DOF = 3


def worker_info() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _kill_marker_hit(tag: str) -> None:
    """Test hook: when GVIO_SWEEP_KILL_MARKER names a file that exists and whose text is in
    ``tag`` (the log path), remove the file and die hard (``os._exit``), as a killed worker would.

    The file is removed first, so exactly one worker dies and Ray's retry of the task succeeds.
    """
    marker = os.environ.get("GVIO_SWEEP_KILL_MARKER")
    if not marker or not os.path.exists(marker):
        return
    try:
        wanted = Path(marker).read_text().strip()
        if wanted and wanted not in tag:
            return
        os.remove(marker)
    except FileNotFoundError:  # another worker took it
        return
    os._exit(1)


def simulate_log(scenario: str, seed: int, out_path: str, duration_s: float | None = None) -> dict:
    """``gvio simulate --scenario S --seed N --no-images`` into ``out_path`` (kept when present)."""
    t0 = time.perf_counter()
    out = Path(out_path)
    if out.exists():
        return {"path": str(out), "ok": True, "error": None, "sim_time_s": 0.0, "cached": True}
    from gvio.app.sim import cli as sim_cli

    p = argparse.ArgumentParser()
    sim_cli.add_arguments(p)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.part")
    argv = ["--scenario", scenario, "--seed", str(seed), "--no-images", "--no-progress", "--out", str(tmp)]
    if duration_s is not None:
        argv += ["--duration", str(duration_s)]
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            sim_cli.main(p.parse_args(argv))
        os.replace(tmp, out)  # atomic: a worker killed mid-write leaves no half log under the name
    except BaseException as e:  # noqa: BLE001 - the reason goes into the row
        tmp.unlink(missing_ok=True)
        if isinstance(e, KeyboardInterrupt):
            raise
        return {"path": str(out), "ok": False, "error": f"simulate {scenario} seed {seed}: {_reason(e)}"}
    return {"path": str(out), "ok": True, "error": None, "sim_time_s": time.perf_counter() - t0, "cached": False}


def prepare_odometry(log_path: str) -> dict:
    """The odometry a log's fusion runs will use, checked once per log before its fusion tasks.

    A log with its own odometry (/odom) needs nothing. A log fused with our VIO gets it run once
    here: one ``gvio run`` writes the odometry cache entry (``app.odom_cache``, keyed by the log's
    content, the VIO config and the code, not by the fusion settings), which every fusion task of
    the log then replays instead of running the VIO again. On a cluster the cache folder
    (``$GVIO_CACHE_DIR``) must be on a path all workers see, as the logs are.
    """
    t0 = time.perf_counter()
    try:
        from gvio.app.config import load_config
        from gvio.app.run import open_run_log

        if not Path(log_path).exists():
            raise FileNotFoundError(f"{log_path}: no such log")
        reader, source, _ = open_run_log(str(log_path), load_config(), "auto")
        has = {k: reader.has(k) for k in ("odom", "image", "imu", "gnss")}
        if not has["gnss"]:
            raise ValueError(f"{log_path}: no GNSS topic: nothing to fuse")
        if source == "log" and not has["odom"]:
            raise ValueError(f"{log_path}: no usable odometry (no /odom, no camera + IMU for the VIO)")
        meta = reader.metadata
        vio_s = None
        if source == "vio":  # the VIO once for this log: its output lands in the odometry cache
            t_vio = time.perf_counter()
            run_one(log_path, {}, "vio")
            vio_s = time.perf_counter() - t_vio
        return {
            "ok": True,
            "error": None,
            "odom_source": source,
            "odom_cache": "warmed" if source == "vio" else None,
            "vio_time_s": vio_s,
            "has": has,
            "scenario": meta.get("scenario"),
            "seed": meta.get("seed"),
            "prepare_time_s": time.perf_counter() - t0,
        }
    except Exception as e:  # noqa: BLE001 - the reason goes into the failed rows of this log
        return {"ok": False, "error": _reason(e), "odom_source": None}


def run_one(log_path: str, overrides: dict[str, Any], odom_source: str = "auto", keep_dir: str | None = None) -> dict:
    """Fuse ``log_path`` with the configuration ``overrides`` (dotted key -> value).

    Returns ``{"metrics": <metrics.json>, "nees": {...}}``; raises on a failed run (the task
    wrapper turns that into an error row). The outputs are written to a temporary directory
    (``keep_dir`` keeps them) and read back.
    """
    from gvio.app import run as run_cli

    p = argparse.ArgumentParser()
    run_cli.add_arguments(p)
    with tempfile.TemporaryDirectory(prefix="gvio-sweep-") as tmp:
        out_dir = Path(keep_dir or tmp)
        argv = [str(log_path), "--out", str(out_dir), "--no-progress", "--odom-source", odom_source]
        for s in overrides_to_set_args(overrides):
            argv += ["--set", s]
        with contextlib.redirect_stdout(io.StringIO()):
            rc = run_cli.main(p.parse_args(argv))
        if rc:
            raise RuntimeError(f"gvio run exited with {rc}")
        metrics = json.loads((out_dir / "metrics.json").read_text())
        nees = position_nees(out_dir)
    return {"metrics": metrics, "nees": nees}


def fusion_task(log_path: str, overrides: dict[str, Any], prepared: dict) -> dict:
    """One (log, setting): ``run_one`` with the error caught (a failed row) and the timings."""
    _kill_marker_hit(log_path)
    t0 = time.perf_counter()
    import gvio

    base = {
        "worker": worker_info(),
        "started_unix_s": time.time(),
        "gvio_version": gvio.__version__,  # the worker's code: on a cluster it may differ from the driver's
        "gvio_commit": gvio.commit(),
    }
    if not prepared.get("ok", False):
        return base | {"ok": False, "error": prepared.get("error") or "log not prepared", "task_time_s": 0.0}
    try:
        r = run_one(log_path, overrides, prepared.get("odom_source") or "auto")
    except BaseException as e:  # noqa: BLE001 - the reason goes into the row; SystemExit from argparse too
        if isinstance(e, KeyboardInterrupt):
            raise
        return base | {"ok": False, "error": _reason(e), "task_time_s": time.perf_counter() - t0}
    return base | {"ok": True, "error": None, "task_time_s": time.perf_counter() - t0} | r


def _reason(e: BaseException) -> str:
    msg = str(e).strip() or type(e).__name__
    if not isinstance(e, (ValueError, FileNotFoundError, OSError)) and type(e).__name__ not in (
        "UserError",
        "ConfigError",
    ):
        tb = traceback.extract_tb(e.__traceback__)
        where = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
        msg = f"{type(e).__name__}: {msg}{where}"
    return msg


# --------------------------------------------------------------------------------------------
# NEES of the reported position covariance, from the run's outputs
# --------------------------------------------------------------------------------------------
def _read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    if not path.exists() or path.stat().st_size == 0:
        return np.zeros(0), np.zeros((0, 3))
    a = np.loadtxt(path, ndmin=2)
    return a[:, 0], a[:, 1:4]


def position_nees(out_dir: Path, max_diff_s: float = 0.02) -> dict | None:
    """Position NEES e^T P^-1 e of the causal global output against the ground truth.

    ``global.tum`` gives the estimate (ENU m), ``global_lla.csv`` its 3x3 ENU covariance (same
    rows), ``ground_truth.tum`` the truth in the same ENU frame; poses are matched to the
    nearest ground-truth stamp within ``max_diff_s``. Returns the mean and the share of poses
    inside the two-sided 95 % chi-square(3) interval (95 % for a consistent covariance), plus a
    1 Hz series (seconds since the log's first ground-truth stamp, NEES) for the across-seeds test.
    """
    t_est, p_est = _read_tum(out_dir / "global.tum")
    t_gt, p_gt = _read_tum(out_dir / "ground_truth.tum")
    lla = out_dir / "global_lla.csv"
    if t_est.size < 2 or t_gt.size < 2 or not lla.exists():
        return None
    cov_rows = np.genfromtxt(lla, delimiter=",", skip_header=1, usecols=range(4, 10), ndmin=2)
    if cov_rows.shape[0] != t_est.size:
        return None
    idx = np.clip(np.searchsorted(t_gt, t_est), 1, t_gt.size - 1)
    left_closer = np.abs(t_gt[idx - 1] - t_est) <= np.abs(t_gt[idx] - t_est)
    idx = np.where(left_closer, idx - 1, idx)
    ok = (np.abs(t_gt[idx] - t_est) <= max_diff_s) & np.all(np.isfinite(cov_rows), axis=1)
    if ok.sum() < 2:
        return None
    e = p_est[ok] - p_gt[idx[ok]]
    ee, en, eu, nn, nu, uu = cov_rows[ok].T
    P = np.stack([np.stack([ee, en, eu], -1), np.stack([en, nn, nu], -1), np.stack([eu, nu, uu], -1)], -2)
    try:
        nees = np.einsum("ni,ni->n", e, np.linalg.solve(P, e[..., None])[..., 0])
    except np.linalg.LinAlgError:
        return None
    from scipy.stats import chi2

    lo, hi = chi2.ppf([0.025, 0.975], NEES_DOF)
    t_rel = t_est[ok] - t_gt[0]
    sec = np.floor(t_rel).astype(int)
    first = np.unique(sec, return_index=True)[1]  # the first pose of each second
    return {
        "mean": float(np.mean(nees)),
        "median": float(np.median(nees)),
        "in_bounds_pct": float(100.0 * np.mean((nees >= lo) & (nees <= hi))),
        "n": int(nees.size),
        "dof": NEES_DOF,
        "series_1hz": [[int(sec[i]), round(float(nees[i]), 4)] for i in first if math.isfinite(nees[i])],
    }
