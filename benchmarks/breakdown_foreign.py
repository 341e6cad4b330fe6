#!/usr/bin/env python3
"""Where the causal estimate loses to the batch on the ``foreign_loop`` drives: the 3D error of
the causal poses (``global.tum`` of ``run_sN``) and of the batch's smoothed trajectory
(``global_smoothed.tum`` of ``batch_sN``) by part of the drive, from a ``bench_foreign.py``
work directory (run it first; this script runs nothing).

Parts (log time; the fault intervals from the log's metadata, the GNSS-only start from the
causal run's ``modes.csv``), each pose in the first part that claims it, in this order:

* ``start``: from the first pose to the first FUSED mode (GNSS-only poses, the first alignment);
* ``outage k``: inside the k-th GNSS outage;
* ``after k``: the ``--after-s`` seconds after it (re-convergence);
* ``biased``: the stretch whose receiver reports 1.5 m while it errs by 5 m, and ``--after-s``
  after it;
* ``reset``: from 2 s before the odometry's origin reset to ``--after-s`` after it;
* ``multipath``: each multipath burst and 2 s after it;
* ``fused``: the rest.

Per part and seed: the seconds it covers, the RMSE of the causal and the batch 3D errors
(horizontal in brackets), the mean causal yaw error (deg), and its share of the whole drive's
causal squared error; then ``ratio if``: the whole drive's causal / batch RMSE if the causal
errors of that part alone were the batch's (how much of the ratio the part makes).

For each outage also ``DR bound``: the RMSE of dead reckoning on the odometry (``local.tum``)
from the true pose at the outage's start, yaw and position exact and the odometry's true scale
error (the log's ``odom_segments``) removed: what a causal estimate that entered the outage
perfectly would make; the same over the 30 s of the biased stretch (for an estimate that refuses
its fixes). The last line per seed, ``bound``, is the ratio the causal estimate would have if it
matched the batch everywhere but in the outages, and there the DR bound; then the same with the
biased stretch's 30 s dead-reckoned too.

usage: python benchmarks/breakdown_foreign.py --work DIR [--seeds 1 2 3 4 5] [--after-s 20]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_foreign import NS, interp_p, log_metadata, read_tum  # noqa: E402


def first_fused_s(modes_csv: Path) -> float | None:
    for line in modes_csv.read_text().splitlines()[1:]:
        cells = line.split(",")
        if len(cells) > 1 and cells[1] == "FUSED":
            return float(cells[0])
    return None


def parts_of(t: np.ndarray, faults: list[dict], t_fused_s: float | None, after_s: float) -> np.ndarray:
    """A part name per pose stamp (module doc)."""
    label = np.full(t.shape, "fused", dtype=object)
    free = np.ones(t.shape, dtype=bool)

    def claim(name: str, a: float, b: float) -> None:
        sel = free & (t >= a) & (t < b)
        label[sel] = name
        free[sel] = False

    if t_fused_s is not None:
        claim("start", -np.inf, t_fused_s)
    outages = sorted((f for f in faults if f["params"].get("source") == "gnss.outages"), key=lambda f: f["t_start_ns"])
    for k, f in enumerate(outages, 1):
        claim(f"outage {k}", f["t_start_ns"] / NS, f["t_end_ns"] / NS)
    for k, f in enumerate(outages, 1):
        claim(f"after {k}", f["t_end_ns"] / NS, f["t_end_ns"] / NS + after_s)
    for f in faults:
        if f["params"].get("source") == "gnss.optimistic":
            claim("biased", f["t_start_ns"] / NS, f["t_end_ns"] / NS + after_s)
    for f in faults:
        if f["kind"] == "odom_origin_reset":
            claim("reset", f["t_start_ns"] / NS - 2.0, f["t_start_ns"] / NS + after_s)
    for f in faults:
        if f["params"].get("source") == "gnss.multipath":
            claim("multipath", f["t_start_ns"] / NS, f["t_end_ns"] / NS + 2.0)
    return label


def yaw_err_deg(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Heading error of the body x axis projected on the horizontal plane (deg, signed)."""
    a = np.arctan2(R_est[:, 1, 0], R_est[:, 0, 0]) - np.arctan2(R_gt[:, 1, 0], R_gt[:, 0, 0])
    return np.degrees((a + np.pi) % (2 * np.pi) - np.pi)


def dead_reckoning_sq(run_dir: Path, meta: dict, a_s: float, b_s: float, t: np.ndarray, t_gt, p_gt, R_gt) -> np.ndarray:
    """Squared 3D errors at stamps ``t`` (inside ``[a_s, b_s)``) of the odometry dead-reckoned
    from the true pose at ``a_s`` with its true scale error removed (see the module doc)."""
    tl, pl, Rl = read_tum(run_dir / "local.tum")
    a_rel_s = a_s - int(meta.get("start_time_ns", 0)) / NS  # since the simulation's t = 0
    seg = [s for s in json.loads(meta.get("odom_segments", "[]")) if s["t_start_s"] <= a_rel_s]
    scale = float(seg[-1]["scale"]) if seg else 1.0
    i, g = np.searchsorted(tl, a_s), np.searchsorted(t_gt, a_s)
    dyaw = np.arctan2(R_gt[g, 1, 0], R_gt[g, 0, 0]) - np.arctan2(Rl[i, 1, 0], Rl[i, 0, 0])
    c, s = np.cos(dyaw), np.sin(dyaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    p = p_gt[g] + (interp_p(tl, pl, t) - pl[i]) @ Rz.T / scale
    return np.sum((p - interp_p(t_gt, p_gt, t)) ** 2, axis=1)


def errors(run_dir: Path, name: str, t_gt, p_gt, R_gt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stamps, ENU errors and yaw errors of one trajectory file against the ground truth."""
    t, p, R = read_tum(run_dir / name)
    e = p - interp_p(t_gt, p_gt, t)
    k = np.clip(np.searchsorted(t_gt, t), 0, len(t_gt) - 1)
    return t, e, yaw_err_deg(R, R_gt[k])


ORDER = ["start", "fused", "multipath", "outage 1", "after 1", "reset", "outage 2", "after 2", "biased"]


def breakdown(work: Path, seed: int, scenario: str, after_s: float) -> list[dict]:
    log = work / f"{scenario}_s{seed}.mcap"
    run_c, run_b = work / f"run_s{seed}", work / f"batch_s{seed}"
    meta = log_metadata(log)
    faults = json.loads(meta["faults"])
    t_gt, p_gt, R_gt = read_tum(run_c / "ground_truth.tum")
    tc, ec, yc = errors(run_c, "global.tum", t_gt, p_gt, R_gt)
    tb, eb, _ = errors(run_b, "global_smoothed.tum", t_gt, p_gt, R_gt)
    # the batch at the causal stamps (both come at odometry rate; interpolate for safety)
    eb = interp_p(tb, eb, tc)
    lab = parts_of(tc, faults, first_fused_s(run_c / "modes.csv"), after_s)
    sc, sb = np.sum(ec**2, axis=1), np.sum(eb**2, axis=1)
    n = len(tc)
    rmse_b = float(np.sqrt(sb.mean()))
    dt = float(np.median(np.diff(tc))) if n > 1 else 0.0
    rows = []
    # the dead-reckoning bound in each outage
    dr = {}
    s_bound = sb.copy()
    outages = sorted((f for f in faults if f["params"].get("source") == "gnss.outages"), key=lambda f: f["t_start_ns"])
    for k, f in enumerate(outages, 1):
        a, b = f["t_start_ns"] / NS, f["t_end_ns"] / NS
        sel = lab == f"outage {k}"
        if sel.any():
            d2 = dead_reckoning_sq(run_c, meta, a, b, tc[sel], t_gt, p_gt, R_gt)
            dr[f"outage {k}"] = float(np.sqrt(d2.mean()))
            s_bound[sel] = d2
    # and in the biased stretch, for a causal estimate that refuses its fixes (its stamps inside
    # the stretch dead-reckoned, the 20 s after it at the batch's errors)
    s_bound_refused = s_bound.copy()
    for f in faults:
        if f["params"].get("source") == "gnss.optimistic":
            a, b = f["t_start_ns"] / NS, f["t_end_ns"] / NS
            sel = (lab == "biased") & (tc >= a) & (tc < b)
            if sel.any():
                d2 = dead_reckoning_sq(run_c, meta, a, b, tc[sel], t_gt, p_gt, R_gt)
                dr["biased"] = float(np.sqrt(d2.mean()))
                s_bound_refused[sel] = d2
    names = [x for x in ORDER if x in set(lab)] + sorted(set(lab) - set(ORDER))
    for name in names + ["all"]:
        sel = np.ones(n, dtype=bool) if name == "all" else lab == name
        if not sel.any():
            continue
        swapped = np.where(sel, sb, sc)
        rows.append(
            {
                "seed": seed,
                "part": name,
                "s": float(sel.sum() * dt),
                "causal_m": float(np.sqrt(sc[sel].mean())),
                "causal_h_m": float(np.sqrt(np.sum(ec[sel, :2] ** 2, axis=1).mean())),
                "batch_m": float(np.sqrt(sb[sel].mean())),
                "batch_h_m": float(np.sqrt(np.sum(eb[sel, :2] ** 2, axis=1).mean())),
                "yaw_deg": float(np.mean(np.abs(yc[sel]))),
                "share_pct": 100.0 * float(sc[sel].sum() / sc.sum()),
                "ratio_if": float(np.sqrt(swapped.mean())) / rmse_b,
                "dr_bound_m": dr.get(name, float("nan")),
            }
        )
    rows.append(
        {
            "seed": seed,
            "part": "bound",
            "ratio_bound": float(np.sqrt(s_bound.mean())) / rmse_b,
            "ratio_bound_refused": float(np.sqrt(s_bound_refused.mean())) / rmse_b,
        }
    )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="a bench_foreign.py --work directory")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--scenario", default="foreign_loop")
    ap.add_argument("--after-s", type=float, default=20.0)
    ap.add_argument("--json", type=Path, help="write the rows to this file")
    args = ap.parse_args(argv)
    rows = []
    for seed in args.seeds:
        rows += breakdown(args.work, seed, args.scenario, args.after_s)
    print(f"breakdown_foreign: {args.work}, seeds {args.seeds}, after {args.after_s:.0f} s")
    print("seed  part        s     causal (h)     batch (h)      |yaw|deg  share%  ratio_if  DR bound")
    for r in rows:
        if r["part"] == "bound":
            print(
                f"{r['seed']:>4}  bound: ratio {r['ratio_bound']:.2f} (the batch's errors, DR in the outages), "
                f"{r['ratio_bound_refused']:.2f} (and in the refused biased stretch)"
            )
            continue
        dr = f"{r['dr_bound_m']:>8.2f}" if np.isfinite(r["dr_bound_m"]) else ""
        print(
            f"{r['seed']:>4}  {r['part']:<9} {r['s']:>5.0f}  {r['causal_m']:>5.2f} ({r['causal_h_m']:>5.2f})  "
            f"{r['batch_m']:>5.2f} ({r['batch_h_m']:>5.2f})  {r['yaw_deg']:>8.2f}  {r['share_pct']:>6.1f}  "
            f"{r['ratio_if']:>8.2f}  {dr}"
        )
    print("mean over seeds")
    parts = [p for p in dict.fromkeys(r["part"] for r in rows) if p != "bound"]
    keys = ("s", "causal_m", "batch_m", "yaw_deg", "share_pct", "ratio_if", "dr_bound_m")
    for part in parts:
        sel = [r for r in rows if r["part"] == part]
        m = {k: float(np.mean([r[k] for r in sel])) for k in keys}
        dr = f"{m['dr_bound_m']:>8.2f}" if np.isfinite(m["dr_bound_m"]) else ""
        print(
            f"   -  {part:<9} {m['s']:>5.0f}  {m['causal_m']:>5.2f}          {m['batch_m']:>5.2f}          "
            f"{m['yaw_deg']:>8.2f}  {m['share_pct']:>6.1f}  {m['ratio_if']:>8.2f}  {dr}"
        )
    bound = [r["ratio_bound"] for r in rows if r["part"] == "bound"]
    print(f"   -  bound: ratio {' / '.join(f'{b:.2f}' for b in bound)} (mean {np.mean(bound):.2f})")
    bound = [r["ratio_bound_refused"] for r in rows if r["part"] == "bound"]
    print(f"   -  bound, stretch refused: ratio {' / '.join(f'{b:.2f}' for b in bound)} (mean {np.mean(bound):.2f})")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
