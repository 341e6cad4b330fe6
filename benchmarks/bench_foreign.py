#!/usr/bin/env python3
"""The figures of drives our simulator did not make: the ``foreign_loop`` scenario (the
``foreign`` variant: 5 Hz fixes with 1.5 / 3 m sigma, a VINS-like /odom with zero covariance,
1.2 % scale error, yaw drift and a silent reset, two 45 s NaN outages, 15-40 m multipath jumps, a
30 s stretch whose receiver reports 1.5 m while it errs by 5 m), no images (log odometry).

Per seed it simulates the drive (and the same drive with a 150 ms GNSS latency), runs
``gvio run`` with the default fusion and with ``--fusion batch`` and prints:

* causal 3D RMSE, the batch's (its smoothed trajectory) and their ratio;
* vertical error growth in each 45 s outage: the largest ``|e_up(t) - e_up(t_start)|`` of the
  causal poses inside the outage, as % of the distance driven in it (ground truth);
* availability: % of the time after the first fix in ``gnss.csv`` with a causal pose at most
  0.5 s old;
* NEES (3 DOF) of the causal positions against their covariance (``global_lla.csv``): mean and %
  inside the 95 % bound (chi-square, 3 DOF: 7.81);
* gating: % of fixes 5 m or more off horizontally with a reported sigma_RMS under 3 m that were
  rejected, and % of fixes under 2 m off that were rejected, per fix: by its final decision (its
  last revision in ``gnss.csv``: fused in hindsight counts as accepted) and, in brackets, by its
  decision when made (a fix kept for the initial alignment by the alignment's verdict). The true
  error of a fix is computed from the ground truth at the fix's true time (stamp minus the
  simulated latency) plus the true lever arm (the log's metadata); the log records no per-fix
  error;
* mode changes per minute and the largest re-anchor (largest jump between consecutive causal
  poses beyond the true motion between them);
* the GNSS time offset estimated on the 150 ms log against the truth (error / its std) and the
  RMSE ratio latency / no latency.

usage: python benchmarks/bench_foreign.py [--seeds 1 2 3 4 5] [--work DIR] [--scenario foreign_loop]
       [--set KEY=VALUE ...]  (passed to every ``gvio run``; use a fresh --work: runs are reused)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

CHI2_3_95 = 7.814727903251178
NS = 1_000_000_000


def sh(cmd: list[str]) -> None:
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"failed ({r.returncode}): {' '.join(cmd)}\n{r.stderr[-2000:]}")


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """t (s), positions (n, 3), rotations (n, 3, 3)."""
    a = np.loadtxt(path, ndmin=2)
    if a.size == 0:
        return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3, 3))
    return a[:, 0], a[:, 1:4], Rotation.from_quat(a[:, 4:8]).as_matrix()


def interp_p(t_ref: np.ndarray, p_ref: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, t_ref, p_ref[:, i]) for i in range(3)], axis=1)


def simulate(scenario: str, seed: int, out: Path, sets: list[str]) -> None:
    if out.exists():
        return
    cmd = ["gvio", "simulate", "--scenario", scenario, "--seed", str(seed), "--no-images", "--no-progress"]
    for s in sets:
        cmd += ["--set", s]
    sh(cmd + ["--out", str(out)])


def run(log: Path, out: Path, fusion: str | None, sets: list[str] = ()) -> dict:
    if not (out / "metrics.json").exists():
        cmd = ["gvio", "run", str(log), "--out", str(out), "--no-progress"]
        if fusion:
            cmd += ["--fusion", fusion]
        for s in sets:
            cmd += ["--set", s]
        sh(cmd)
    return json.loads((out / "metrics.json").read_text())


def log_metadata(log: Path) -> dict:
    from gvio.app.logio.reader import open_log

    return open_log(log).metadata


def figures(log: Path, run_dir: Path, m: dict) -> dict:
    """The issue-16 figures of one causal run (see the module doc)."""
    meta = log_metadata(log)
    faults = json.loads(meta["faults"])
    t_gt, p_gt, R_gt = read_tum(run_dir / "ground_truth.tum")
    t_est, p_est, _ = read_tum(run_dir / "global.tum")
    out: dict = {"rmse_m": (m.get("ape_global") or {}).get("rmse_m")}
    # vertical growth in the outages
    growth = []
    for f in faults:
        if f["params"].get("source") != "gnss.outages":
            continue
        a, b = f["t_start_ns"] / NS, f["t_end_ns"] / NS
        sel = (t_est >= a) & (t_est < b)
        if sel.sum() < 2:
            growth.append(float("nan"))
            continue
        e_up = p_est[sel, 2] - np.interp(t_est[sel], t_gt, p_gt[:, 2])
        g_sel = (t_gt >= a) & (t_gt < b)
        dist = float(np.sum(np.linalg.norm(np.diff(p_gt[g_sel], axis=0), axis=1)))
        growth.append(100.0 * float(np.max(np.abs(e_up - e_up[0]))) / max(dist, 1e-9))
    out["outage_vertical_growth_pct"] = growth
    # availability after the first fix the estimator saw
    gn = np.genfromtxt(run_dir / "gnss.csv", delimiter=",", names=True, dtype=None, encoding=None)
    gn = np.atleast_1d(gn)
    # one entry per fix: gnss.csv writes a revision (hindsight, the initial alignment's verdict)
    # as its own row whose revises_t is the fix's stamp
    revises = np.array([str(x).strip() not in ("", "nan") for x in gn["revises_t"]])
    first = np.where(~revises)[0]
    t_fix = np.array([float(gn["t"][i]) for i in first])
    latest = {float(gn["t"][i]): i for i in first}
    at_once = dict(latest)  # its decision when made; "provisional" ones by the alignment's verdict
    for i in np.where(revises)[0]:
        t_rev = float(gn["revises_t"][i])
        latest[t_rev] = i
        if str(gn["reason"][at_once[t_rev]]).strip('"').startswith("provisional"):
            at_once[t_rev] = i
    acc_final = np.array([int(gn["accepted"][latest[t]]) == 1 for t in t_fix])
    acc_once = np.array([int(gn["accepted"][at_once[t]]) == 1 for t in t_fix])
    gn = gn[first]
    t0, t1 = float(t_fix.min()), float(t_gt.max())
    grid = np.arange(t0, t1, 0.1)
    j = np.searchsorted(t_est, grid, side="right") - 1
    ok = (j >= 0) & (grid - t_est[np.clip(j, 0, None)] <= 0.5)
    out["availability_pct"] = 100.0 * float(np.mean(ok)) if grid.size else float("nan")
    # NEES of the causal positions
    lla = np.genfromtxt(run_dir / "global_lla.csv", delimiter=",", names=True)
    lla = np.atleast_1d(lla)
    if len(lla) == len(t_est) and len(t_est):
        e = p_est - interp_p(t_gt, p_gt, t_est)
        C = np.zeros((len(lla), 3, 3))
        for (i, k), name in {
            (0, 0): "cov_ee_m2",
            (0, 1): "cov_en_m2",
            (0, 2): "cov_eu_m2",
            (1, 1): "cov_nn_m2",
            (1, 2): "cov_nu_m2",
            (2, 2): "cov_uu_m2",
        }.items():
            C[:, i, k] = C[:, k, i] = lla[name]
        good = np.all(np.isfinite(C.reshape(len(C), -1)), axis=1) & (np.linalg.det(C) > 0)
        nees = np.einsum("ni,ni->n", e[good], np.linalg.solve(C[good], e[good][..., None])[..., 0])
        out["nees_mean"] = float(np.mean(nees)) if nees.size else float("nan")
        out["nees_in_95_pct"] = 100.0 * float(np.mean(nees <= CHI2_3_95)) if nees.size else float("nan")
        out["nees_poses_without_cov"] = int(np.sum(~good))
    # gating against the true error of each fix
    td = float(meta.get("gnss_time_offset_s", 0.0))
    lever = np.asarray(json.loads(meta.get("p_body_gnss_true_m", "[0, 0, 0]")), dtype=float)
    t_true = t_fix - td
    p_body = interp_p(t_gt, p_gt, t_true)
    k = np.clip(np.searchsorted(t_gt, t_true), 0, len(t_gt) - 1)
    p_ant = p_body + np.einsum("nij,j->ni", R_gt[k], lever)
    p_fix = np.stack([gn["e_m"], gn["n_m"], gn["u_m"]], axis=1).astype(float)
    err_h = np.linalg.norm((p_fix - p_ant)[:, :2], axis=1)
    sigma = np.asarray(gn["sigma_rms_m"], dtype=float)
    bad = (err_h >= 5.0) & (sigma < 3.0)
    clean = err_h < 2.0
    out["bad_fixes"] = int(bad.sum())
    out["clean_fixes"] = int(clean.sum())
    # per fix, by its final decision (a chi-square refusal fused in hindsight counts as accepted),
    # and by its decision when made (the causal output's)
    for key, acc in (("", acc_final), ("_at_once", acc_once)):
        out[f"bad_rejected{key}_pct"] = 100.0 * float(np.mean(~acc[bad])) if bad.any() else float("nan")
        out[f"clean_rejected{key}_pct"] = 100.0 * float(np.mean(~acc[clean])) if clean.any() else float("nan")
    # modes and re-anchors
    minutes = max((t1 - t0) / 60.0, 1e-9)
    out["mode_changes_per_min"] = float(m.get("mode_changes", 0)) / minutes
    if len(t_est) >= 2:
        d_est = np.diff(p_est, axis=0)
        d_gt = np.diff(interp_p(t_gt, p_gt, t_est), axis=0)
        out["largest_reanchor_m"] = float(np.max(np.linalg.norm(d_est - d_gt, axis=1)))
    else:
        out["largest_reanchor_m"] = float("nan")
    return out


def fmt(x, spec=".2f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--scenario", default="foreign_loop")
    ap.add_argument("--latency-s", type=float, default=0.15)
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_foreign"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="passed to gvio run")
    args = ap.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in args.seeds:
        log = args.work / f"{args.scenario}_s{seed}.mcap"
        log_td = args.work / f"{args.scenario}_td_s{seed}.mcap"
        simulate(args.scenario, seed, log, [])
        simulate(args.scenario, seed, log_td, [f"gnss.latency_s={args.latency_s}"])
        m = run(log, args.work / f"run_s{seed}", None, args.set)
        mb = run(log, args.work / f"batch_s{seed}", "batch", args.set)
        mt = run(log_td, args.work / f"td_s{seed}", None, args.set)
        f = figures(log, args.work / f"run_s{seed}", m)
        f["seed"] = seed
        f["batch_rmse_m"] = (mb.get("ape_global_smoothed") or {}).get("rmse_m")
        f["ratio"] = f["rmse_m"] / f["batch_rmse_m"] if f["rmse_m"] and f["batch_rmse_m"] else float("nan")
        cal = mt.get("gnss_calibration") or {}
        td, sd = cal.get("time_offset_s"), cal.get("time_offset_sigma_s")
        f["td_ms"] = td * 1e3 if td is not None else float("nan")
        f["td_sigma_ms"] = sd * 1e3 if sd is not None else float("nan")
        f["td_err_sigmas"] = (td - args.latency_s) / sd if td is not None and sd else float("nan")
        rt = (mt.get("ape_global") or {}).get("rmse_m")
        f["latency_rmse_ratio"] = rt / f["rmse_m"] if rt and f["rmse_m"] else float("nan")
        rows.append(f)
        print(json.dumps(f), file=sys.stderr)

    print(f"bench_foreign: scenario {args.scenario}, no images (log odometry), seeds {args.seeds}, sets {args.set}")
    hdr = (
        "seed  causal3D  batch  ratio  outage_vert_growth_%    avail%  NEES  in95%  "
        "bad_rej%(once)  clean_rej%(once)  modes/min  reanchor_m  t_d_ms(+-sd)  td_err/sd  lat_ratio"
    )
    print(hdr)
    for f in rows:
        growth = "/".join(fmt(g, ".2f") for g in f["outage_vertical_growth_pct"]) or "-"
        print(
            f"{f['seed']:>4}  {fmt(f['rmse_m']):>8}  {fmt(f['batch_rmse_m']):>5}  {fmt(f['ratio']):>5}  "
            f"{growth:<20}  {fmt(f['availability_pct'], '.1f'):>6}  {fmt(f.get('nees_mean'), '.1f'):>4}  "
            f"{fmt(f.get('nees_in_95_pct'), '.1f'):>5}  "
            f"{fmt(f['bad_rejected_pct'], '.1f'):>5} ({fmt(f['bad_rejected_at_once_pct'], '.1f'):>4})  "
            f"{fmt(f['clean_rejected_pct'], '.1f'):>7} ({fmt(f['clean_rejected_at_once_pct'], '.1f'):>4})  "
            f"{fmt(f['mode_changes_per_min']):>9}  "
            f"{fmt(f['largest_reanchor_m']):>10}  {fmt(f['td_ms'], '.0f'):>5} +- {fmt(f['td_sigma_ms'], '.0f'):<4}  "
            f"{fmt(f['td_err_sigmas'], '.1f'):>9}  {fmt(f['latency_rmse_ratio']):>9}"
        )

    def mean(key):
        v = np.array([f[key] for f in rows if f[key] is not None], dtype=float)
        v = v[np.isfinite(v)]
        return float(v.mean()) if v.size else float("nan")

    growth_all = np.array([g for f in rows for g in f["outage_vertical_growth_pct"]], dtype=float)
    growth_all = growth_all[np.isfinite(growth_all)]
    growth = f"mean {fmt(float(growth_all.mean()))} max {fmt(float(growth_all.max()))}" if growth_all.size else "n/a"
    print(
        f"mean  {fmt(mean('rmse_m')):>8}  {fmt(mean('batch_rmse_m')):>5}  {fmt(mean('ratio')):>5}  {growth:<20}  "
        f"{fmt(mean('availability_pct'), '.1f'):>6}  {fmt(mean('nees_mean'), '.1f'):>4}  "
        f"{fmt(mean('nees_in_95_pct'), '.1f'):>5}  "
        f"{fmt(mean('bad_rejected_pct'), '.1f'):>5} ({fmt(mean('bad_rejected_at_once_pct'), '.1f'):>4})  "
        f"{fmt(mean('clean_rejected_pct'), '.1f'):>7} ({fmt(mean('clean_rejected_at_once_pct'), '.1f'):>4})  "
        f"{fmt(mean('mode_changes_per_min')):>9}  "
        f"{fmt(max(f['largest_reanchor_m'] for f in rows)):>10}  "
        f"{fmt(mean('td_ms'), '.0f'):>5} +- {fmt(mean('td_sigma_ms'), '.0f'):<4}  "
        f"{fmt(mean('td_err_sigmas'), '.1f'):>9}  {fmt(mean('latency_rmse_ratio')):>9}"
    )
    print(
        "targets (issue 16): ratio <= 1.5, outage growth <= 0.5 %, availability >= 99 %, NEES mean 1.5-4.5 and "
        ">= 90 % in 95 %, bad rejected >= 95 %, clean rejected <= 3 %, t_d within 3 sd, latency ratio <= 1.1"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
