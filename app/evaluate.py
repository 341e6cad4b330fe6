"""``gvio eval DIR...``: the paper's Table 1 and Table 2 layout for one or more ``gvio run`` outputs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from gvio.app.errors import UserError

HELP = "print the paper's Table 1 / Table 2 for one or more gvio run output directories"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dirs", nargs="+", help="output directories of gvio run")
    p.add_argument("--json", action="store_true", help="print the rows as JSON instead of tables")


def load_metrics(d: str | Path) -> dict:
    """metrics.json of one run directory (UserError naming the file when missing or invalid)."""
    p = Path(d) / "metrics.json"
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise UserError(f"{p}: not found (is {d} a gvio run output?)") from None
    except json.JSONDecodeError as e:
        raise UserError(f"{p}: not valid JSON: {e}") from None


def _f(v, fmt="{:.3f}") -> str:
    return "NA" if v is None else fmt.format(v)


def tables(runs: list[tuple[str, dict]]) -> tuple[list[list[str]], list[list[str]]]:
    """Rows of Table 1 (RMSE, init time, scale error) and Table 2 (duration, length, collapses, rate, RMSE)."""
    t1 = [["", "RMSE (m)", "Average Initialization Time (ms)", "Average Scale Error (%)"]]
    t2 = [["", "Time Duration (s)", "Length (m)", "VI Collapse Times", "GNSS Available Rate (%)", "RMSE (m)"]]
    truth_done = False
    for name, m in runs:
        loc = m.get("ape_local") or {}
        g = m.get("ape_global") or {}
        gs = m.get("ape_global_smoothed") or {}
        ttfp = m.get("time_to_first_global_pose_s")
        t1.append(
            [
                f"{name} relative",
                _f((loc.get("se3") or {}).get("rmse_m")),
                "NA",
                _f(loc.get("scale_error_pct"), "{:.2f}%"),
            ]
        )
        t1.append(
            [f"{name} absolute", _f(g.get("rmse_m")), _f(ttfp * 1e3 if ttfp is not None else None, "{:.1f}"), "NA"]
        )
        t1.append([f"{name} absolute (smoothed)", _f(gs.get("rmse_m")), "NA", "NA"])
        if not truth_done and "ground_truth" in m.get("length_m", {}):
            t2.append(
                [
                    "truth_traj",
                    _f(m.get("ground_truth_duration_s"), "{:.2f}"),
                    _f(m["length_m"]["ground_truth"], "{:.2f}"),
                    "NA",
                    "NA",
                    "NA",
                ]
            )
            truth_done = True
        rate = m.get("gnss_available_rate_pct")
        t2.append(
            [
                f"{name} ({m.get('fusion')})",
                _f(m.get("duration_s"), "{:.2f}"),
                _f(m["length_m"].get("global"), "{:.2f}"),
                str(m.get("vio_collapses_detected", "NA")),
                _f(rate, "{:.2f}"),
                _f(g.get("rmse_m")),
            ]
        )
    return t1, t2


def _print_table(title: str, rows: list[list[str]]) -> None:
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    print(title)
    for r in rows:
        print("  ".join(c.ljust(w[i]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(r)))
    print()


def main(args: argparse.Namespace) -> int:
    runs = [(Path(d).name or str(d), load_metrics(d)) for d in args.dirs]
    t1, t2 = tables(runs)
    if args.json:
        print(json.dumps({"table1": t1, "table2": t2, "calibration": calibration_table(runs)}, indent=2))
        return 0
    _print_table("Table 1. RMSE of the APE per trajectory, initialisation time and scale error", t1)
    _print_table("Table 2. Trajectory quantitative analysis", t2)
    t3 = calibration_table(runs)
    if len(t3) > 1:
        _print_table("Online GNSS calibration (estimate +- marginal std; * = not yet trustworthy)", t3)
    return 0


def calibration_table(runs: list[tuple[str, dict]]) -> list[list[str]]:
    """Rows of the online calibration: time offset (ms) and lever arm (m) with std, truth when known."""
    t = [
        [
            "",
            "Time offset (ms)",
            "Lever arm x y z (m)",
            "Lever arm std (m)",
            "Odometry scale",
            "Truth offset (ms)",
            "Lever arm error (m)",
        ]
    ]
    for name, m in runs:
        c = m.get("gnss_calibration")
        if not c:
            continue
        td, sd = c.get("time_offset_s"), c.get("time_offset_sigma_s")
        off = (
            "not estimated"
            if not c.get("estimating_time_offset")
            else (
                f"{_f(td * 1e3 if td is not None else None, '{:.1f}')} +- "
                f"{_f(sd * 1e3 if sd is not None else None, '{:.1f}')}" + ("" if c.get("time_offset_trusted") else " *")
            )
        )
        L = c.get("lever_arm_m") or [None] * 3
        sl = c.get("lever_arm_sigma_m") or [None] * 3
        lev = (
            "not estimated"
            if not c.get("estimating_lever_arm")
            else (" ".join(_f(v) for v in L) + ("" if c.get("lever_arm_trusted") else " *"))
        )
        tr = (c.get("truth") or {}).get("time_offset_s")
        scale = (
            f"{_f(c.get('odom_scale'), '{:.4f}')} +- {_f(c.get('odom_scale_sigma'), '{:.4f}')}"
            if c.get("estimating_odom_scale")
            else "not estimated"
        )
        t.append(
            [
                name,
                off,
                lev,
                " ".join(_f(v) for v in sl),
                scale,
                _f(tr * 1e3 if tr is not None else None, "{:.1f}"),
                _f(c.get("lever_arm_error_m")),
            ]
        )
    return t
