"""Global-estimator benchmark on simulator scenarios, averaged over seeds, with its targets.

    python benchmarks/bench_global.py --scenario urban_loop --seeds 1 2 3 4 5
    python benchmarks/bench_global.py --scenario urban_canyon --seeds 1 2 3 4 5

Simulates each log once (``gvio simulate --no-images``, cached in ``--cache``), reads it, then
re-fuses it from the cached odometry and fixes with every fusion mode (``estimator.run.refusion``)
and scores the trajectories against the ground truth with evo (no alignment: all in ENU).
Fault intervals and magnitudes come from the log's ``gvio`` metadata (what the simulator corrupted).
Prints per-seed rows, the means, and the targets with PASS/FAIL. The re-fusion time target
alone, as a median over repeats and in reference-workload units: ``benchmarks/bench_refusion.py``.
"""

from __future__ import annotations

import argparse
import json
import pickle
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gvio.app.config import load_config  # noqa: E402
from gvio.app.metrics import ape_metrics  # noqa: E402
from gvio.app.run import load_streams  # noqa: E402
from gvio.estimator.geometry import reexpress_enu  # noqa: E402
from gvio.estimator.run import refusion  # noqa: E402
from gvio.estimator.types import FusionMode  # noqa: E402

MODES = ("adaptive", "always", "batch", "odom-only", "gnss-only")


def cached_log(cache: Path, scenario: str, seed: int) -> tuple:
    cache.mkdir(parents=True, exist_ok=True)
    log = cache / f"{scenario}_{seed}.mcap"
    if not log.exists():
        tmp = log.with_name(f"{scenario}_{seed}_partial.mcap")  # a killed simulation leaves no truncated entry
        subprocess.run(
            [
                sys.executable,
                "-m",
                "gvio.app.cli",
                "simulate",
                "--scenario",
                scenario,
                "--seed",
                str(seed),
                "--no-images",
                "--no-progress",
                "--out",
                str(tmp),
            ],
            check=True,
        )
        tmp.rename(log)
    pk = log.with_suffix(".pkl")
    if pk.exists() and pk.stat().st_mtime > log.stat().st_mtime:
        return pickle.loads(pk.read_bytes())
    streams, rd = load_streams(log)
    data = (
        streams.odometry,
        streams.fixes,
        streams.ground_truth_poses,
        rd.calibration,
        rd.enu_origin,
        dict(rd.metadata),
    )
    pk.write_bytes(pickle.dumps(data))
    return data


def in_any(t_ns: int, intervals) -> bool:
    return any(a <= t_ns < b for a, b in intervals)


def score(scenario: str, seed: int, data, overrides: list[str], modes=MODES) -> dict:
    odo, fixes, gt, cal, origin, md = data
    faults = json.loads(md.get("faults", "[]"))
    cfg = load_config(None, overrides)
    row: dict = {"seed": seed}
    for mode in modes:
        cfg.global_fusion.fusion = mode
        c0 = time.process_time()
        r = refusion(cfg, odo, fixes, cal)
        cpu_s = time.process_time() - c0
        g = reexpress_enu(gt, origin, r.enu_origin_lla)
        causal = [(p.t_ns, p.T_enu_body) for p in r.poses]
        a = ape_metrics(g, causal)
        s = ape_metrics(g, r.smoothed)
        row[mode] = {
            "causal_rmse_m": a["rmse_m"],
            "causal_max_m": a["max_m"],
            "smoothed_rmse_m": s["rmse_m"],
            "refusion_wall_s": r.wall_time_s,
            "accepted_pct": 100.0 * np.mean([d.accepted for d in r.fix_decisions]),
            "collapses": r.collapses,
            "refusion_cpu_s": cpu_s,
            "solver_failures": r.solver_failures,
        }
        if mode != "adaptive":
            continue
        ut = np.asarray(r.update_times_s) * 1e3
        row[mode]["update_ms_median"] = float(np.median(ut))
        row[mode]["update_ms_p99"] = float(np.percentile(ut, 99))
        # gating against what the simulator corrupted
        mp5 = [
            (f["t_start_ns"], f["t_end_ns"]) for f in faults if f["kind"] == "gnss_multipath" and f["magnitude"] >= 5.0
        ]
        mp_all = [(f["t_start_ns"], f["t_end_ns"]) for f in faults if f["kind"] == "gnss_multipath"]
        bad = mp_all + [(f["t_start_ns"], f["t_end_ns"]) for f in faults if f["kind"] in ("gnss_no_fix", "gnss_outage")]
        corrupted = [d for d in r.fix_decisions if in_any(d.t_ns, mp5)]
        clean = [d for d in r.fix_decisions if not in_any(d.t_ns, bad)]
        row[mode]["gating_recall_5m"] = float(np.mean([not d.accepted for d in corrupted])) if corrupted else None
        row[mode]["clean_rejected"] = float(np.mean([not d.accepted for d in clean])) if clean else None
        gd = dict(g)
        err = {p.t_ns: float(np.linalg.norm(p.T_enu_body[:3, 3] - gd[p.t_ns][:3, 3])) for p in r.poses if p.t_ns in gd}
        mp_err = [e for t, e in err.items() if in_any(t, mp_all)]
        row[mode]["max_err_multipath_m"] = max(mp_err) if mp_err else None
        # every scripted odometry collapse detected within 0.5 s
        lat = []
        for f in faults:
            if f["kind"] in ("odom_reset", "odom_jump"):
                det = [c.t_ns for c in r.mode_changes if c.phi == 0 and c.t_ns >= f["t_start_ns"] - 1]
                lat.append((det[0] - f["t_start_ns"]) * 1e-9 if det else float("inf"))
        row[mode]["collapse_latency_s"] = lat
        row[mode]["scripted_collapses"] = len(lat)
        row[mode]["gnss_only_s"] = float(
            sum(
                (b.t_ns - a.t_ns) * 1e-9
                for a, b in zip(r.mode_changes, r.mode_changes[1:])
                if a.mode == FusionMode.GNSS_ONLY
            )
        )
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="urban_loop")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--cache", default="/tmp/gvio_bench")
    ap.add_argument(
        "--set", action="append", default=[], help="config override, e.g. global_fusion.gating.chi2_window=1"
    )
    ap.add_argument("--json", help="write all rows to this file")
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    args = ap.parse_args()
    modes = ["adaptive"] + [m for m in args.modes if m != "adaptive"]
    rows = []
    for seed in args.seeds:
        data = cached_log(Path(args.cache), args.scenario, seed)
        row = score(args.scenario, seed, data, args.set, modes)
        rows.append(row)
        ad = row["adaptive"]
        print(
            f"seed {seed}: "
            + "  ".join(f"{m} {row[m]['causal_rmse_m']:.3f}/{row[m]['smoothed_rmse_m']:.3f}" for m in modes)
            + f"  | refusion {ad['refusion_wall_s']:.2f} s wall / {ad['refusion_cpu_s']:.2f} s CPU, recall "
            f"{ad['gating_recall_5m']}, clean rej {ad['clean_rejected']:.3f},"
            f" mp max {ad['max_err_multipath_m']}, collapse latency {ad['collapse_latency_s']}",
            flush=True,
        )

    def mean(mode, key):
        v = [r[mode][key] for r in rows if r[mode].get(key) is not None]
        return float(np.mean(v)) if v else None

    print(f"\n{args.scenario}, seeds {args.seeds}: mean APE RMSE causal / smoothed (m)")
    for m in modes:
        print(
            f"  {m:10s} {mean(m, 'causal_rmse_m'):.3f} / {mean(m, 'smoothed_rmse_m'):.3f}   max "
            f"{mean(m, 'causal_max_m'):.2f}"
            f"   accepted {mean(m, 'accepted_pct'):.1f} %   refusion {mean(m, 'refusion_wall_s'):.2f} s wall,"
            f" {mean(m, 'refusion_cpu_s'):.2f} s CPU   solver failures {mean(m, 'solver_failures'):.1f}"
        )
    ad = lambda k: mean("adaptive", k)  # noqa: E731
    lat = [x for r in rows for x in r["adaptive"]["collapse_latency_s"]]
    print(f"  adaptive update median {ad('update_ms_median'):.2f} ms, p99 {ad('update_ms_p99'):.2f} ms")
    checks = []
    if args.scenario == "urban_loop":
        checks = [
            ("smoothed <= 0.45 m", ad("smoothed_rmse_m") <= 0.45),
            ("causal <= 0.6 m", ad("causal_rmse_m") <= 0.6),
        ]
        if "batch" in modes:
            checks.append(
                ("smoothed within 15 % of batch", ad("smoothed_rmse_m") <= 1.15 * mean("batch", "smoothed_rmse_m"))
            )
    if args.scenario == "urban_canyon":
        checks = [
            (
                "adaptive <= 0.8 x always",
                "always" in modes and ad("causal_rmse_m") <= 0.8 * mean("always", "causal_rmse_m"),
            ),
            ("max error in multipath <= 3 m", (ad("max_err_multipath_m") or 0) <= 3.0),
            ("gating recall >= 90 % (jumps >= 5 m)", (ad("gating_recall_5m") or 0) >= 0.9),
            ("clean rejected <= 5 %", ad("clean_rejected") <= 0.05),
            ("collapses detected within 0.5 s", bool(lat) and max(lat) <= 0.5),
        ]
    checks.append(
        ("re-fusion of the log < 2 s (CPU time; wall time depends on the machine's load)", ad("refusion_cpu_s") < 2.0)
    )
    for name, ok in checks:
        print(f"  {'PASS' if ok else 'FAIL'}  {name}")
    if lat:
        print(f"  collapse detection latencies (s): {lat}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
