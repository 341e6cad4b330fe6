"""Byte-for-byte comparison of ``gvio run`` outputs between two versions of the code.

A refactor must not change what a run writes. This script runs ``gvio run`` on a fixed set of
cases (the bundled sample, simulated drives with log odometry and with our VIO, the comma2k19
import) and compares every output file with a baseline made the same way by another version:

    # once, on the version before the change (a checkout of it, installed or on PYTHONPATH):
    python benchmarks/compare_outputs.py --logs /tmp/cmp/logs --make-logs
    python benchmarks/compare_outputs.py --logs /tmp/cmp/logs --out /tmp/cmp/base
    # after the change:
    python benchmarks/compare_outputs.py --logs /tmp/cmp/logs --out /tmp/cmp/new --baseline /tmp/cmp/base

``--run-cmd`` selects the command (default ``gvio``; a checkout before the ``gvio`` namespace is
run with ``--run-cmd "python -m app.cli" --pythonpath CHECKOUT``).

Trajectories (TUM, WGS84 CSV), ``gnss.csv`` and ``modes.csv`` must be identical bytes;
``metrics.json`` is compared figure by figure without its timings (run time, CPU, per-stage and
per-update times). ``config.yaml`` is reported, not required to match (its layout may change).
Exit code 0 when everything required matches, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "sample_data" / "sample.mcap"
COMMA = REPO.parent / "shared" / "data" / "comma2k19_example1"

#: case name -> (log file name in --logs, or "@sample", and extra ``gvio run`` arguments)
CASES: dict[str, tuple[str, list[str]]] = {
    "sample": ("@sample", []),
    "urban_loop_odom": ("urban_loop_odom.mcap", []),
    "urban_canyon_odom": ("urban_canyon_odom.mcap", []),
    "urban_loop_vio60": ("urban_loop_vio60.mcap", ["--odom-source", "vio"]),
    "urban_canyon_vio60": ("urban_canyon_vio60.mcap", ["--odom-source", "vio"]),
    "urban_loop_vio60_logodom": ("urban_loop_vio60.mcap", ["--odom-source", "log"]),
    "comma": ("comma.mcap", []),
}

#: how each simulated log is made (``gvio simulate`` arguments)
SIM_LOGS = {
    "urban_loop_odom.mcap": ["--scenario", "urban_loop", "--seed", "1", "--no-images"],
    "urban_canyon_odom.mcap": ["--scenario", "urban_canyon", "--seed", "1", "--no-images"],
    "urban_loop_vio60.mcap": ["--scenario", "urban_loop", "--seed", "1", "--duration", "60"],
    "urban_canyon_vio60.mcap": ["--scenario", "urban_canyon", "--seed", "1", "--duration", "60"],
}

BYTE_FILES = (
    "global.tum",
    "global_smoothed.tum",
    "local.tum",
    "gnss.csv",
    "modes.csv",
    "global_lla.csv",
    "global_smoothed_lla.csv",
    "ground_truth.tum",
)
TIMING_KEYS = {"run_time_s", "real_time_factor", "run_cpu_s", "stage_time_ms", "update_time_ms", "log"}


def _env(pythonpath: str | None) -> dict:
    env = dict(os.environ, MPLBACKEND="Agg")
    if pythonpath:
        env["PYTHONPATH"] = pythonpath + os.pathsep + env.get("PYTHONPATH", "")
    return env


def make_logs(logs: Path, run_cmd: list[str], env: dict) -> None:
    logs.mkdir(parents=True, exist_ok=True)
    for name, sim_args in SIM_LOGS.items():
        if not (logs / name).exists():
            subprocess.run(
                run_cmd + ["simulate", *sim_args, "--no-progress", "--out", str(logs / name)], check=True, env=env
            )
    if not (logs / "comma.mcap").exists() and COMMA.exists():
        subprocess.run(run_cmd + ["import", str(COMMA), str(logs / "comma.mcap"), "--no-progress"], check=True, env=env)


def run_cases(logs: Path, out: Path, run_cmd: list[str], env: dict, only: list[str] | None) -> list[str]:
    done = []
    for case, (log, extra) in CASES.items():
        if only and case not in only:
            continue
        path = SAMPLE if log == "@sample" else logs / log
        if not path.exists():
            print(f"{case}: {path} missing, skipped")
            continue
        dst = out / case
        r = subprocess.run(
            run_cmd + ["run", str(path), "--out", str(dst), "--no-progress", *extra],
            env=env,
            capture_output=True,
            text=True,
        )
        if r.returncode != 0:
            print(f"{case}: gvio run failed (exit {r.returncode}):\n{r.stderr[-2000:]}")
            continue
        print(f"{case}: ran -> {dst}")
        done.append(case)
    return done


def _strip(d):
    if isinstance(d, dict):
        return {k: _strip(v) for k, v in d.items() if k not in TIMING_KEYS}
    if isinstance(d, list):
        return [_strip(v) for v in d]
    return d


def _diff_json(a, b, path="") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(f"{path}.{k}: only in {'new' if k in b else 'baseline'}")
            else:
                out += _diff_json(a[k], b[k], f"{path}.{k}")
        return out
    if a != b:
        return [f"{path}: {a!r} != {b!r}"]
    return []


def _gnss_final(path: Path) -> tuple[dict[str, tuple], int]:
    """Per fix stamp: (e, n, u, sigma, final accepted flag), and the number of revision rows.

    A revision row (column ``revises_t`` set) changes the accepted flag of the fix it names."""
    import csv

    rows, n_rev = {}, 0
    with path.open() as f:
        for r in csv.DictReader(f):
            rev = r.get("revises_t") or ""
            if rev:
                n_rev += 1
                rows[rev] = rows[rev][:4] + (r["accepted"],)
            else:
                rows[r["t"]] = (r["e_m"], r["n_m"], r["u_m"], r["sigma_rms_m"], r["accepted"])
    return rows, n_rev


def compare(base: Path, new: Path, cases: list[str], allow_revision_rows: bool = False) -> bool:
    ok = True
    for case in cases:
        b, n = base / case, new / case
        if not b.exists():
            print(f"{case}: no baseline")
            ok = False
            continue
        problems, notes = [], []
        for f in BYTE_FILES:
            fb, fn = b / f, n / f
            if fb.exists() != fn.exists():
                problems.append(f"{f}: present only in {'baseline' if fb.exists() else 'new'}")
            elif fb.exists() and fb.read_bytes() != fn.read_bytes():
                if f == "gnss.csv" and allow_revision_rows:
                    (old, _), (now, n_rev) = _gnss_final(fb), _gnss_final(fn)
                    if old == now and n_rev:
                        notes.append(f"gnss.csv: {n_rev} revision rows added, each fix's final decision as before")
                        continue
                problems.append(f"{f}: bytes differ")
        mb = _strip(json.loads((b / "metrics.json").read_text()))
        mn = _strip(json.loads((n / "metrics.json").read_text()))
        problems += [f"metrics.json{d}" for d in _diff_json(mb, mn)[:20]]
        same_cfg = (b / "config.yaml").read_bytes() == (n / "config.yaml").read_bytes()
        nfiles = sum(1 for f in BYTE_FILES if (b / f).exists())
        if problems:
            ok = False
            print(f"{case}: DIFFERENT")
            for p in problems:
                print(f"    {p}")
        else:
            print(
                f"{case}: identical ({nfiles - len(notes)} files byte for byte, metrics.json figure for figure; "
                f"config.yaml {'identical' if same_cfg else 'differs (reported only)'})"
                + "".join(f"; {n}" for n in notes)
            )
    return ok


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--logs", type=Path, default=Path("/tmp/gvio-compare/logs"), help="folder of the input logs")
    p.add_argument("--make-logs", action="store_true", help="simulate / import the input logs that are missing")
    p.add_argument("--out", type=Path, help="folder for this version's runs")
    p.add_argument("--baseline", type=Path, help="folder of the baseline version's runs to compare with")
    p.add_argument("--run-cmd", default="gvio", help="the gvio command (default: gvio)")
    p.add_argument("--pythonpath", help="prepended to PYTHONPATH (to run another checkout)")
    p.add_argument("--cases", nargs="*", help=f"a subset of {list(CASES)}")
    p.add_argument(
        "--allow-revision-rows",
        action="store_true",
        help="gnss.csv may add revision rows (revises_t) if every fix's final decision is unchanged",
    )
    p.add_argument("--only-compare", action="store_true", help="compare --out with --baseline without running")
    a = p.parse_args()
    run_cmd, env = shlex.split(a.run_cmd), _env(a.pythonpath)
    if a.make_logs:
        make_logs(a.logs, run_cmd, env)
    if a.out is None:
        return 0
    if a.only_compare:
        cases = [c for c in CASES if (not a.cases or c in a.cases) and (a.out / c).is_dir()]
    else:
        cases = run_cases(a.logs, a.out, run_cmd, env, a.cases)
    if a.baseline is None:
        return 0
    ok = compare(a.baseline, a.out, cases, a.allow_revision_rows)
    print("ALL IDENTICAL" if ok else "DIFFERENCES FOUND")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
