"""VIO + GNSS through the global estimator: accuracy per fusion mode, VIO failures.

    python benchmarks/bench_vio_global.py /tmp/vio/urban_loop_{1,2,3,4,5}.mcap
    python benchmarks/bench_vio_global.py /tmp/vio/urban_canyon_{1,2}.mcap --modes adaptive always

For each log (rendered by ``gvio simulate``, with images), the pipeline runs once with our VIO as
the odometry source (``estimator.pipeline.Pipeline(odom_source="vio")``, a progress bar on
stderr); the VIO's odometry samples, the fixes and the IMU are cached in ``--cache`` (keyed by
the log, the VIO config and the source of ``estimator/vio``), then every fusion mode is
re-fused from that cache (``estimator.run.refusion``: the same VIO output for each mode) and
scored with evo against the ground truth (ENU, no alignment).

Per log: global APE RMSE causal / smoothed / max per mode; the VIO's failures (its ``failed``
samples) and re-initialisations (first sample of each new segment); for each scripted camera
fault in the log's metadata (``camera_blackout``, ``textureless``, ``aggressive_manoeuvre``) and
each ``vio_collapse_times_ns``, whether a failure was reported within it (+-``--grace`` s; from
``--lookahead`` s before a texture-less zone, which the forward camera sees before the vehicle
enters it) and
how long until the next segment started. Targets printed with PASS/FAIL: urban_loop adaptive
smoothed <= 0.45 m; every scripted collapse detected and re-initialised; adaptive RMSE below
``always``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gvio.app.config import load_config  # noqa: E402
from gvio.app.logio.reader import ReaderSettings, open_log  # noqa: E402
from gvio.app.metrics import ape_metrics  # noqa: E402
from gvio.estimator.geometry import reexpress_enu  # noqa: E402
from gvio.estimator.pipeline import Pipeline  # noqa: E402
from gvio.estimator.run import refusion, run  # noqa: E402
from gvio.estimator.types import GnssFix, ImuSample  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CAMERA_FAULTS = ("camera_blackout", "textureless", "aggressive_manoeuvre")


def _cache_key(log: Path, cfg) -> str:
    h = hashlib.sha1()
    h.update(str(log.resolve()).encode())
    h.update(str(log.stat().st_mtime_ns).encode())
    h.update(cfg.vio.model_dump_json().encode())  # the VIO's output depends on its own section only
    for f in sorted((ROOT / "estimator" / "vio").glob("*.py")):
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def vio_run(log: Path, cfg, cache: Path) -> dict:
    """The VIO's odometry, the fixes, IMU, ground truth and metadata of one log (cached)."""
    cache.mkdir(parents=True, exist_ok=True)
    pk = cache / f"{log.stem}_{_cache_key(log, cfg)}.pkl"
    if pk.exists():
        return pickle.loads(pk.read_bytes())
    rd = open_log(log, cfg.topics, ReaderSettings.from_config(cfg))
    pipe = Pipeline(cfg, rd.calibration, odom_source="vio")
    fixes, imu = [], []
    total = sum(
        t.count
        for t in rd.summary().topics
        if t.topic in (cfg.topics.imu, cfg.topics.image_compressed, cfg.topics.gnss, cfg.topics.ground_truth)
    )
    w0, c0 = time.perf_counter(), time.process_time()
    with tqdm(total=total, unit="msg", desc=log.stem, mininterval=1.0) as bar:

        def keep(m, step) -> None:  # the fixes and IMU, for the re-fusions
            bar.update(1)
            if isinstance(m, GnssFix):
                fixes.append(m)
            elif isinstance(m, ImuSample):
                imu.append(m)

        res = run(pipe, rd.measurements(("imu", "image", "gnss", "ground_truth")), on_step=keep)
    data = {
        "odometry": res.local,
        "fixes": fixes,
        "imu": imu,
        "gt": res.ground_truth,
        "calibration": rd.calibration,
        "origin": rd.enu_origin,
        "metadata": dict(rd.metadata),
        "pipeline_wall_s": time.perf_counter() - w0,
        "pipeline_cpu_s": time.process_time() - c0,
    }
    pk.write_bytes(pickle.dumps(data))
    return data


def vio_events(odo) -> tuple[list[int], list[int]]:
    """(stamps of failed samples, stamps of the first sample of each later segment)."""
    failed = [o.t_ns for o in odo if o.failed]
    starts, seg = [], None
    for o in odo:
        if o.failed:
            continue
        if seg is not None and o.segment_id != seg:
            starts.append(o.t_ns)
        seg = o.segment_id
    return failed, starts


def scripted_collapses(md: dict) -> list[tuple[str, int, int]]:
    faults = json.loads(md.get("faults", "[]")) if isinstance(md.get("faults"), str) else (md.get("faults") or [])
    # vio_collapse_times_ns are the collapses the simulator scripts into its synthetic /odom
    # (camera blackout, the odometry jump after the aggressive manoeuvre): listed for reference
    out = [(f["kind"], int(f["t_start_ns"]), int(f["t_end_ns"])) for f in faults if f["kind"] in CAMERA_FAULTS]
    raw = md.get("vio_collapse_times_ns")
    times = json.loads(raw) if isinstance(raw, str) else (raw or [])
    for t in times:
        if not any(a - 1 <= t <= b + 1 for _, a, b in out):
            out.append(("odom_collapse", int(t), int(t)))
    return sorted(out, key=lambda x: x[1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--modes", nargs="+", default=["adaptive", "always", "batch"])
    ap.add_argument("--cache", type=Path, default=Path("/tmp/gvio_bench_vio_global"))
    ap.add_argument("--set", action="append", default=[], help="config override (VIO and global)")
    ap.add_argument("--grace", type=float, default=1.0, help="a failure up to this long after a fault counts (s)")
    ap.add_argument(
        "--lookahead",
        type=float,
        default=3.0,
        help="a failure up to this long before a texture-less zone counts: the camera sees it coming (s)",
    )
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    cfg = load_config(None, a.set)
    rows = []
    for log in a.logs:
        if not log.exists():
            print(f"{log}: no such log", file=sys.stderr)
            return 2
        d = vio_run(log, cfg, a.cache)
        row = {"log": log.stem, "pipeline_wall_s": d["pipeline_wall_s"], "pipeline_cpu_s": d["pipeline_cpu_s"]}
        for mode in a.modes:
            c = load_config(None, a.set)
            c.global_fusion.fusion = mode
            r = refusion(c, d["odometry"], d["fixes"], d["calibration"], imu=d["imu"], odom_source="vio")
            g = reexpress_enu(d["gt"], d["origin"], r.enu_origin_lla)
            ca = ape_metrics(g, [(p.t_ns, p.T_enu_body) for p in r.poses]) or {}
            sm = ape_metrics(g, r.smoothed) or {}
            row[mode] = {
                "causal_rmse_m": ca.get("rmse_m"),
                "causal_max_m": ca.get("max_m"),
                "smoothed_rmse_m": sm.get("rmse_m"),
                "n_poses": len(r.poses),
            }
        failed, starts = vio_events(d["odometry"])
        t0 = d["gt"][0][0] if d["gt"] else 0
        checks = []
        for kind, s, e in scripted_collapses(d["metadata"]):
            before = a.lookahead if kind == "textureless" else a.grace
            det = [t for t in failed if s - int(before * 1e9) <= t <= e + int(a.grace * 1e9)]
            re = [t for t in starts if det and t > det[0]]
            checks.append(
                {
                    "kind": kind,
                    "t_s": (s - t0) * 1e-9,
                    "detected_s": (det[0] - t0) * 1e-9 if det else None,
                    "reinit_s": (re[0] - t0) * 1e-9 if re else None,
                }
            )
        row["failures_s"] = [(t - t0) * 1e-9 for t in failed]
        row["reinit_s"] = [(t - t0) * 1e-9 for t in starts]
        row["scripted"] = checks
        rows.append(row)
        dur = (d["gt"][-1][0] - d["gt"][0][0]) * 1e-9 if d["gt"] else float("nan")
        print(
            f"{log.stem}: pipeline {row['pipeline_wall_s']:.0f} s wall / {row['pipeline_cpu_s']:.0f} s CPU for "
            f"{dur:.0f} s of log; "
            + "; ".join(
                f"{m} {row[m]['causal_rmse_m']:.3f} / {row[m]['smoothed_rmse_m']:.3f} m (max "
                f"{row[m]['causal_max_m']:.1f})"
                for m in a.modes
                if row[m]["causal_rmse_m"] is not None
            )
        )
        print(
            f"  VIO failures at {[round(x, 2) for x in row['failures_s']]} s, new segments at "
            f"{[round(x, 2) for x in row['reinit_s']]} s"
        )
        for ch in checks:
            if ch["detected_s"] is None:
                what = "no VIO failure reported (it kept tracking or had already failed)"
            else:
                what = f"failure at {ch['detected_s']:.2f} s, " + (
                    f"re-initialised at {ch['reinit_s']:.2f} s" if ch["reinit_s"] is not None else "not re-initialised"
                )
            print(f"  scripted {ch['kind']:20s} at {ch['t_s']:7.2f} s: {what}")

    def mean(mode, key):
        v = [r[mode][key] for r in rows if mode in r and r[mode][key] is not None]
        return float(np.mean(v)) if v else float("nan")

    print(
        "\nmean over the logs: "
        + "; ".join(
            f"{m} causal {mean(m, 'causal_rmse_m'):.3f} / smoothed {mean(m, 'smoothed_rmse_m'):.3f} m" for m in a.modes
        )
    )
    if all("urban_loop" in r["log"] for r in rows) and "adaptive" in a.modes:
        s = mean("adaptive", "smoothed_rmse_m")
        print(f"  {'PASS' if s <= 0.45 else 'FAIL'}  urban_loop adaptive smoothed {s:.3f} m <= 0.45 m")
    if "always" in a.modes and "adaptive" in a.modes:
        ok = all(r["adaptive"]["causal_rmse_m"] < r["always"]["causal_rmse_m"] for r in rows)
        print(f"  {'PASS' if ok else 'FAIL'}  adaptive causal RMSE below always on every log")
    sc = [c for r in rows for c in r["scripted"]]
    if sc:
        det = sum(c["detected_s"] is not None for c in sc)
        rei = sum(c["reinit_s"] is not None for c in sc)
        print(
            f"  scripted camera faults / collapses: {len(sc)}, VIO failure reported for {det}, re-initialised "
            f"after {rei} "
            f"(every reported failure re-initialised: {'PASS' if det == rei else 'FAIL'})"
        )
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
