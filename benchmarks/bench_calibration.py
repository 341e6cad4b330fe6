"""Online GNSS time-offset / lever-arm calibration benchmark (targets below).

    python benchmarks/bench_calibration.py --seeds 1 2 3
    python benchmarks/bench_calibration.py --seeds 1 --comma comma2k19_example1.mcap --plot cal.png
    # turns, few speed changes:
    python benchmarks/bench_calibration.py --seeds 1 2 3 --scenario tiny --duration 150 --no-faults
    # the calibration drive:
    python benchmarks/bench_calibration.py --seeds 1 2 3 4 5 6 7 8 --scenario calibration_figure8
    python benchmarks/bench_calibration.py --seeds 1 2 --scenario calibration_figure8 \
        --sim-set "gnss.sigma_enu_m=[0.05,0.05,0.1]"

Simulator part: for each seed, two ``urban_loop`` logs (``gvio simulate --no-images``, cached in
``--cache``): one with a GNSS latency (``gnss.latency_s``) and an error in the written lever arm
(``gnss.lever_arm_error_m``), one with perfect calibration. Each is re-fused from its cached
odometry and fixes (``estimator.run.refusion``), the latency log with the estimation on and
off. ``--sim-set`` passes simulator overrides to both logs (another receiver, other odometry noise).
Scored with evo against the ground truth (ENU, no alignment). The estimates are read from
the estimator's history ``--at`` seconds after the first estimate and at the end, and compared
with what the simulator recorded in the log's metadata (``gnss_time_offset_s``,
``p_body_gnss_true_m``).

Real-data part (``--comma``): comma2k19 (``gvio import --format comma2k19``), horizontal RMSE of
the fused trajectories against the ground truth, with the estimation on and off, and the raw
fixes; the estimates and how they converge. ``--plot`` writes a PNG of the estimates +- std over
time (first seed of the simulator, and comma2k19 when given).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pickle
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pymap3d

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gvio.app.config import load_config  # noqa: E402
from gvio.app.metrics import ape_metrics  # noqa: E402
from gvio.app.odometry_sources import effective_config  # noqa: E402
from gvio.app.run import NO_CALIBRATION as OFF  # noqa: E402  (what --no-gnss-calibration sets)
from gvio.app.run import load_streams  # noqa: E402
from gvio.estimator.geometry import reexpress_enu  # noqa: E402
from gvio.estimator.run import refusion  # noqa: E402


def cached_log(
    cache: Path, name: str, sim_sets: list[str], seed: int, scenario: str, sim_args: list[str] = ()
) -> tuple:
    cache.mkdir(parents=True, exist_ok=True)
    log = cache / f"{name}.mcap"
    if not log.exists():
        tmp = log.with_name(f"{name}_partial.mcap")
        cmd = [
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
        ] + list(sim_args)
        for s in sim_sets:
            cmd += ["--set", s]
        subprocess.run(cmd, check=True)
        tmp.rename(log)
    return read_cached(log)


def read_cached(log: Path) -> tuple:
    pk = log.with_suffix(".pkl")
    if pk.exists() and pk.stat().st_mtime > log.stat().st_mtime:
        return pickle.loads(pk.read_bytes())
    s, rd = load_streams(log)
    data = (s.odometry, s.fixes, s.imu, s.ground_truth_poses, rd.calibration, rd.enu_origin, dict(rd.metadata))
    pk.write_bytes(pickle.dumps(data))
    return data


def fuse(data, overrides: list[str]):
    odo, fixes, imu, gt, cal, origin, md = data
    cfg = effective_config(load_config(None, overrides), "log", md)  # the log's metadata, as gvio run reads it
    t0 = time.perf_counter()
    res = refusion(cfg, odo, fixes, cal, imu=imu)
    wall = time.perf_counter() - t0
    gt_enu = reexpress_enu(gt, origin, res.enu_origin_lla)
    causal = ape_metrics(gt_enu, [(p.t_ns, p.T_enu_body) for p in res.poses])
    smooth = ape_metrics(gt_enu, res.smoothed)
    return res, causal, smooth, wall


def estimate_at(history, t_after_s: float):
    if not history:
        return None
    t0 = history[0].t_ns
    for e in history:
        if (e.t_ns - t0) * 1e-9 >= t_after_s:
            return e
    return history[-1]


def cal_errors(e, md) -> tuple[float, float]:
    td_true = float(md["gnss_time_offset_s"])
    L_true = np.array(json.loads(md["p_body_gnss_true_m"]), dtype=float)
    return e.time_offset_s - td_true, float(np.linalg.norm(e.lever_arm_m - L_true))


def md_scale(md) -> str:
    """The simulator's odometry scale as the estimator reports it (true distance / odometry distance)."""
    try:
        return ", ".join(f"{1.0 / float(s['scale']):.4f}" for s in json.loads(md["odom_segments"]))
    except (KeyError, ValueError, TypeError, ZeroDivisionError):
        return "unknown"


def raw_fix_hrmse(data, tau_s: float = 0.0) -> float:
    """Raw fixes against the ground truth interpolated at the fix stamps minus ``tau_s`` (no lever arm), horizontal."""
    odo, fixes, imu, gt, cal, origin, md = data
    tg = np.array([t for t, _ in gt], dtype=float)
    P = np.array([T[:3, 3] for _, T in gt])
    e, n, _u = pymap3d.geodetic2enu(
        [f.lat_deg for f in fixes], [f.lon_deg for f in fixes], [f.alt_m for f in fixes], *origin
    )
    tf = np.array([f.t_ns for f in fixes], dtype=float) - tau_s * 1e9
    ok = (tf >= tg[0]) & (tf <= tg[-1])
    ref = np.stack([np.interp(tf[ok], tg, P[:, i]) for i in range(2)], axis=1)
    return float(np.sqrt(np.mean(np.sum((np.stack([e, n], axis=1)[ok] - ref) ** 2, axis=1))))


def plot(path: Path, series: list[tuple[str, list, dict | None]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(series), 2, figsize=(11, 3.2 * len(series)), squeeze=False)
    for row, (title, hist, truth) in enumerate(series):
        t = np.array([(e.t_ns - hist[0].t_ns) * 1e-9 for e in hist])
        td = np.array([e.time_offset_s for e in hist]) * 1e3
        sd = np.array([e.time_offset_sigma_s for e in hist]) * 1e3
        ax = axes[row][0]
        ax.plot(t, td, "b-", label="t_d estimate")
        ax.fill_between(t, td - sd, td + sd, color="b", alpha=0.2, label="+- std")
        if truth and "time_offset_s" in truth:
            ax.axhline(truth["time_offset_s"] * 1e3, color="k", ls="--", label="truth")
        ax.set_title(f"{title}: GNSS time offset")
        ax.set_xlabel("s since the first estimate")
        ax.set_ylabel("ms")
        ax.legend(fontsize=8)
        ax = axes[row][1]
        for i, (c, name) in enumerate(zip("rgb", "xyz")):
            L = np.array([e.lever_arm_m[i] for e in hist])
            s = np.array([e.lever_arm_sigma_m[i] for e in hist])
            ax.plot(t, L, c + "-", label=f"lever {name}")
            ax.fill_between(t, L - s, L + s, color=c, alpha=0.15)
            if truth and "lever_arm_m" in truth:
                ax.axhline(truth["lever_arm_m"][i], color=c, ls="--", lw=0.8)
        ax.set_title(f"{title}: lever arm (dashed: truth)")
        ax.set_xlabel("s since the first estimate")
        ax.set_ylabel("m")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    print(f"wrote {path}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="*", default=[1, 2, 3], help="simulator seeds (none: comma2k19 only)")
    ap.add_argument("--scenario", default="urban_loop")
    ap.add_argument(
        "--duration", type=float, default=None, help="drive length (s; gvio simulate --duration: more laps)"
    )
    ap.add_argument(
        "--no-faults", action="store_true", help="without the scenario's scripted faults (gvio simulate --no-faults)"
    )
    ap.add_argument(
        "--sim-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="simulator override for both logs (gvio simulate --set), e.g. gnss.sigma_enu_m=[0.5,0.5,1.0]",
    )
    ap.add_argument("--latency", type=float, default=0.15, help="simulated GNSS latency t_d (s)")
    ap.add_argument(
        "--lever-error", type=float, nargs=3, default=[0.4, -0.3, 0.0], help="error in the written lever arm (m)"
    )
    ap.add_argument("--at", type=float, default=60.0, help="report the estimates this long after the first one (s)")
    ap.add_argument("--set", action="append", default=[], help="estimator override for the calibrated runs")
    ap.add_argument(
        "--rough-priors",
        action="store_true",
        default=True,
        help="priors for a roughly known calibration (t_d sigma 0.2 s, lever arm 0.5 m) in the calibrated runs",
    )
    ap.add_argument("--default-priors", dest="rough_priors", action="store_false", help="the default priors instead")
    ap.add_argument("--cache", default="/tmp/gvio_bench_calib")
    ap.add_argument("--comma", default=None, help="comma2k19 MCAP (gvio import --format comma2k19)")
    ap.add_argument("--plot", default=None, help="PNG of the estimates +- std over time")
    a = ap.parse_args()
    cache = Path(a.cache)
    on = list(a.set)
    if a.rough_priors:
        on = [
            "global_fusion.calibration.time_offset_prior_sigma_s=0.2",
            "global_fusion.calibration.lever_arm_prior_sigma_m=0.5",
        ] + on
    err_sets = [
        f"gnss.latency_s={a.latency}",
        "gnss.lever_arm_error_m=[" + ",".join(str(v) for v in a.lever_error) + "]",
    ]
    sim_args = (["--duration", str(a.duration)] if a.duration else []) + (["--no-faults"] if a.no_faults else [])
    for kv in a.sim_set:
        sim_args += ["--set", kv]
    print(
        f"simulator {' '.join([a.scenario] + sim_args)}: latency {a.latency * 1e3:.0f} ms, written lever arm "
        f"error {a.lever_error} m "
        f"(|{np.linalg.norm(a.lever_error):.2f}| m); calibrated runs: {' '.join(on) or 'defaults'}"
    )
    hdr = (
        "seed",
        "td@60 ms",
        "dtd@60",
        "dL@60 m",
        "td end",
        "dtd end",
        "dL end",
        "std td",
        "RMSE on",
        "RMSE off",
        "RMSE perf",
        "ratio",
        "sm on",
        "sm perf",
        "t on s",
        "t off s",
    )
    print(" ".join(f"{h:>9}" for h in hdr))
    rows, plots = [], []
    name = a.scenario + (f"_d{a.duration:g}" if a.duration else "") + ("_nofaults" if a.no_faults else "")
    if a.sim_set:  # a short digest of the overrides keeps the cache apart
        name += "_" + hashlib.sha1("\n".join(a.sim_set).encode()).hexdigest()[:8]
    for seed in a.seeds:
        lat = cached_log(cache, f"{name}_{seed}_lat{int(a.latency * 1e3)}", err_sets, seed, a.scenario, sim_args)
        perf = cached_log(cache, f"{name}_{seed}_perfect", [], seed, a.scenario, sim_args)
        r_on, c_on, s_on, w_on = fuse(lat, on)
        _r_off, c_off, _s_off, w_off = fuse(lat, OFF)
        _r_pf, c_pf, s_pf, _w = fuse(perf, OFF)
        _r_pn, c_pn, s_pn, _w = fuse(perf, on)  # the same (calibrating) run on the perfectly calibrated log
        e60 = estimate_at(r_on.calibration_history, a.at)
        eend = r_on.calibration
        d60, L60 = cal_errors(e60, lat[6])
        dend, Lend = cal_errors(eend, lat[6])
        row = {
            "seed": seed,
            "td60": e60.time_offset_s,
            "dtd60": d60,
            "dL60": L60,
            "tdend": eend.time_offset_s,
            "dtdend": dend,
            "dLend": Lend,
            "std_td": eend.time_offset_sigma_s,
            "rmse_on": c_on["rmse_m"],
            "rmse_off": c_off["rmse_m"],
            "rmse_perfect": c_pf["rmse_m"],
            "rmse_perfect_on": c_pn["rmse_m"],
            "smooth_perfect_on": s_pn["rmse_m"],
            "smooth_on": s_on["rmse_m"],
            "smooth_perfect": s_pf["rmse_m"],
            "wall_on": w_on,
            "wall_off": w_off,
            "h_on": c_on["horizontal_rmse_m"],
            "h_off": c_off["horizontal_rmse_m"],
            "std_td60": e60.time_offset_sigma_s,
            "h_perfect": c_pf["horizontal_rmse_m"],
            "lever_end": eend.lever_arm_m.tolist(),
            "lever_std_end": eend.lever_arm_sigma_m.tolist(),
            "lever60": e60.lever_arm_m.tolist(),
            "lever_std60": e60.lever_arm_sigma_m.tolist(),
        }
        rows.append(row)
        vals = (
            seed,
            e60.time_offset_s * 1e3,
            d60 * 1e3,
            L60,
            eend.time_offset_s * 1e3,
            dend * 1e3,
            Lend,
            eend.time_offset_sigma_s * 1e3,
            row["rmse_on"],
            row["rmse_off"],
            row["rmse_perfect"],
            row["rmse_on"] / row["rmse_perfect"],
            row["smooth_on"],
            row["smooth_perfect"],
            w_on,
            w_off,
        )
        print(" ".join(f"{v:>9}" if isinstance(v, int) else f"{v:9.3f}" for v in vals))
        print(
            f"          odometry scale @60 s {e60.odom_scale:.4f} +- {e60.odom_scale_sigma:.4f}, end "
            f"{eend.odom_scale:.4f}"
            f" +- {eend.odom_scale_sigma:.4f}; true {md_scale(lat[6])}"
        )
        print(
            f"          t_d @60 s {e60.time_offset_s * 1e3:.1f} +- {e60.time_offset_sigma_s * 1e3:.1f} ms "
            f"(error {d60 / max(e60.time_offset_sigma_s, 1e-12):+.2f} std); true "
            f"{float(lat[6]['gnss_time_offset_s']) * 1e3:.1f} ms"
        )
        print(
            f"          lever @60 s {np.round(e60.lever_arm_m, 3)} +- {np.round(e60.lever_arm_sigma_m, 3)}; end "
            f"{np.round(eend.lever_arm_m, 3)} +- {np.round(eend.lever_arm_sigma_m, 3)}; true "
            f"{json.loads(lat[6]['p_body_gnss_true_m'])}"
        )
        if not plots:
            plots.append(
                (
                    f"{a.scenario} seed {seed}",
                    r_on.calibration_history,
                    {
                        "time_offset_s": float(lat[6]["gnss_time_offset_s"]),
                        "lever_arm_m": json.loads(lat[6]["p_body_gnss_true_m"]),
                    },
                )
            )
    if rows:
        m = {
            k: float(np.mean([abs(r[k]) if k.startswith("d") else r[k] for r in rows]))
            for k in (
                "dtd60",
                "dL60",
                "dtdend",
                "dLend",
                "rmse_on",
                "rmse_off",
                "rmse_perfect",
                "smooth_on",
                "smooth_perfect",
                "rmse_perfect_on",
                "smooth_perfect_on",
            )
        }
        ratio = m["rmse_on"] / m["rmse_perfect"]
        L_true_h = np.array(json.loads(lat[6]["p_body_gnss_true_m"])[:2])
        dL60_h = [np.array(r["lever60"][:2]) - L_true_h for r in rows]  # horizontal lever-arm error per seed
        h60 = float(np.mean([np.linalg.norm(d) for d in dL60_h]))
        print(
            f"mean |t_d error| @{a.at:.0f} s {m['dtd60'] * 1e3:.1f} ms (target <= 10) "
            f"{'PASS' if m['dtd60'] <= 0.010 else 'FAIL'}; at the end {m['dtdend'] * 1e3:.1f} ms"
        )
        print(
            f"mean |lever arm error| @{a.at:.0f} s {m['dL60']:.3f} m (horizontal {h60:.3f} m; target <= 0.15) "
            f"{'PASS' if m['dL60'] <= 0.15 else 'FAIL'}; at the end {m['dLend']:.3f} m"
        )
        n = len(rows)
        ok_td = [abs(r["dtd60"]) <= 0.010 for r in rows]
        ok_L = [r["dL60"] <= 0.15 for r in rows]
        z_td = np.array([r["dtd60"] / max(r["std_td60"], 1e-12) for r in rows])
        z_L = np.array(
            [np.linalg.norm(d / np.maximum(np.array(r["lever_std60"][:2]), 1e-12)) for d, r in zip(dL60_h, rows)]
        )
        print(
            f"seeds within target @{a.at:.0f} s: t_d {sum(ok_td)} of {n}, lever arm {sum(ok_L)} of {n}, both "
            f"{sum(x and y for x, y in zip(ok_td, ok_L))} of {n}; reported std @{a.at:.0f} s (mean): t_d "
            f"{np.mean([r['std_td60'] for r in rows]) * 1e3:.1f} ms, lever x/y "
            f"{np.mean([r['lever_std60'][0] for r in rows]):.3f} / {np.mean([r['lever_std60'][1] for r in rows]):.3f} m"
        )
        print(
            f"errors in reported stds @{a.at:.0f} s (consistent estimates: t_d RMS ~1, lever horizontal RMS ~1.4): "
            f"t_d RMS {np.sqrt(np.mean(z_td**2)):.2f}, lever RMS {np.sqrt(np.mean(z_L**2)):.2f}"
        )
        ratio_on = m["rmse_on"] / m["rmse_perfect_on"]
        print(
            f"causal RMSE: calibrated {m['rmse_on']:.3f} m; the same run on the perfectly calibrated log "
            f"{m['rmse_perfect_on']:.3f} m (ratio {ratio_on:.3f}, target <= 1.10 "
            f"{'PASS' if ratio_on <= 1.10 else 'FAIL'}); "
            f"perfect log with the estimation off {m['rmse_perfect']:.3f} m (ratio {ratio:.3f} "
            f"{'PASS' if ratio <= 1.10 else 'FAIL'}); this log with the estimation off {m['rmse_off']:.3f} m"
        )
        print(
            f"smoothed RMSE: calibrated {m['smooth_on']:.3f} m, perfect log estimation on "
            f"{m['smooth_perfect_on']:.3f} m, "
            f"off {m['smooth_perfect']:.3f} m"
        )
        hm = {k: float(np.mean([r[k] for r in rows])) for k in ("h_on", "h_off", "h_perfect")}
        print(
            f"causal horizontal RMSE: calibrated {hm['h_on']:.3f} m, perfect {hm['h_perfect']:.3f} m "
            f"(ratio {hm['h_on'] / hm['h_perfect']:.3f}), estimation off {hm['h_off']:.3f} m"
        )
        print(
            f"re-fusion wall time: calibration on {np.median([r['wall_on'] for r in rows]):.2f} s, "
            f"off {np.median([r['wall_off'] for r in rows]):.2f} s (median)"
        )
    if a.comma:
        data = read_cached(Path(a.comma))
        print(
            f"\ncomma2k19 {a.comma}: raw fixes horizontal RMSE {raw_fix_hrmse(data):.3f} m; shifted by tau "
            "(fix at stamp - tau): "
            + ", ".join(f"{tau * 1e3:.0f} ms {raw_fix_hrmse(data, tau):.2f} m" for tau in (0.05, 0.08, 0.1, 0.15))
        )
        rough = [
            "global_fusion.calibration.time_offset_prior_sigma_s=0.2",
            "global_fusion.calibration.lever_arm_prior_sigma_m=0.5",
        ]
        # the log has no fix accuracy (covariance type 0): the estimator then uses gating.default_sigma_m (2 m)
        tight = ["global_fusion.gating.default_sigma_m=0.5"]
        no_scale = ["global_fusion.calibration.estimate_odom_scale=false"]
        for label, sets in (
            ("estimation on (default priors)", list(a.set)),
            ("estimation on (rough priors)", rough + a.set),
            ("on (rough), scale not estimated", rough + no_scale + a.set),
            ("estimation off", OFF + a.set),
            ("on, fixes sigma 0.5 m", tight + a.set),
            ("off, fixes sigma 0.5 m", tight + OFF + a.set),
        ):
            r, c, s, w = fuse(data, sets)
            print(
                f"  {label:32s} causal horizontal RMSE {c['horizontal_rmse_m']:.3f} m, smoothed "
                f"{s['horizontal_rmse_m']:.3f} m"
                f" (3-D {c['rmse_m']:.3f} / {s['rmse_m']:.3f}), {w:.1f} s"
            )
            if r.calibration is not None:
                e = r.calibration
                print(
                    f"    t_d {e.time_offset_s * 1e3:.1f} +- {e.time_offset_sigma_s * 1e3:.1f} ms, lever "
                    f"{np.round(e.lever_arm_m, 3)} +- {np.round(e.lever_arm_sigma_m, 3)} m, odometry scale "
                    f"{e.odom_scale:.4f} +- {e.odom_scale_sigma:.4f}; {e.note}"
                )
                for q in (10, 20, 30, 45):
                    x = estimate_at(r.calibration_history, q)
                    print(
                        f"    @{q:>2} s: t_d {x.time_offset_s * 1e3:6.1f} +- "
                        f"{x.time_offset_sigma_s * 1e3:5.1f} ms, lever "
                        f"{np.round(x.lever_arm_m, 2)} +- {np.round(x.lever_arm_sigma_m, 2)}, scale {x.odom_scale:.4f}"
                    )
                if label.endswith("(rough priors)"):
                    plots.append(("comma2k19 (rough priors)", r.calibration_history, None))
    if a.plot and plots:
        plot(Path(a.plot), plots)
    return 0


if __name__ == "__main__":
    sys.exit(main())
