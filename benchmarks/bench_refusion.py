"""Re-fusion of one log from its odometry and fixes (the viewer's "re-fuse" button): CPU and wall.

    python benchmarks/bench_refusion.py --log /tmp/cmp/logs/urban_loop_odom.mcap --repeats 5
    python benchmarks/bench_refusion.py --log LOG --set global_fusion.calibration.estimate_odom_scale=false
    python benchmarks/bench_refusion.py --log LOG --profile /tmp/refusion.prof --repeats 1
    python benchmarks/bench_refusion.py --log LOG --read-covariances

Reads the log's odometry (its ``/odom``) and fixes once, then runs ``estimator.run.refusion``
``--repeats`` times with the default configuration (online GNSS calibration on) plus any
``--set`` overrides, as ``benchmarks/bench_global.py`` does, and prints the median CPU and wall
time. Each repeat is a pair: the *first* re-fusion of the log (a fresh
``global_fusion.prepared.PreparedInputs``) and a *repeated* one (the same instance again: what a
moved slider in the viewer costs; the results are the same). ``--no-prepared`` times re-fusions
without one (as the code before it). Before and after, in the same process, it times the fixed reference workload of
``benchmarks/reference_workload.py`` and gives the median re-fusion CPU time in reference units,
so that a figure from a busy machine can be set beside one from an idle one. The target: a 300 s
log re-fused in <= 2 s CPU. ``--profile FILE`` writes a cProfile of the first re-fusion
(``python -m pstats FILE``) and prints its top functions. A pose's drift-scaled covariance is
computed when it is first read (``types.DeferredCovariance``); the viewer's re-fusion reads none,
``gvio run`` reads them all: ``--read-covariances`` reads every pose's inside the timed re-fusion.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from reference_workload import ReferenceWorkload, summarise, time_reference  # noqa: E402

from gvio.app.config import load_config  # noqa: E402
from gvio.app.run import load_streams  # noqa: E402
from gvio.estimator.global_fusion.prepared import PreparedInputs  # noqa: E402
from gvio.estimator.run import refusion  # noqa: E402

TARGET_CPU_S = 2.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--log", type=Path, default=Path("/tmp/cmp/logs/urban_loop_odom.mcap"))
    ap.add_argument("--repeats", type=int, default=5, help="re-fusions to time (the median is reported)")
    ap.add_argument("--set", action="append", default=[], help="config override, e.g. global_fusion.fusion=always")
    ap.add_argument("--profile", type=Path, help="write a cProfile of the first re-fusion here")
    ap.add_argument("--no-reference", action="store_true", help="skip the reference workload")
    ap.add_argument("--json", type=Path, help="write the figures to this file")
    ap.add_argument(
        "--read-covariances", action="store_true", help="read every pose's covariance inside the timed re-fusion"
    )
    ap.add_argument("--no-prepared", action="store_true", help="re-fusions without PreparedInputs (one per repeat)")
    a = ap.parse_args()

    streams, _reader = load_streams(a.log, kinds=("odom", "gnss"))
    cal = _reader.calibration
    cfg = load_config(None, a.set)
    span_s = (streams.odometry[-1].t_ns - streams.odometry[0].t_ns) * 1e-9 if streams.odometry else 0.0
    print(f"{a.log}: {len(streams.odometry)} odometry samples, {len(streams.fixes)} fixes, {span_s:.0f} s")

    workload = None if a.no_reference else ReferenceWorkload()
    ref_passes = []
    if workload is not None:
        _, ref_passes = time_reference(workload=workload)

    kinds = ("none",) if a.no_prepared else ("first", "repeated")
    cpu: dict[str, list[float]] = {k: [] for k in kinds}
    wall: dict[str, list[float]] = {k: [] for k in kinds}
    result = None
    for i in range(a.repeats):
        prepared = None if a.no_prepared else PreparedInputs()
        for kind in kinds:
            prof = cProfile.Profile(time.process_time) if (a.profile and i == 0 and kind == kinds[-1]) else None
            c0, w0 = time.process_time(), time.perf_counter()
            if prof is not None:
                prof.enable()
            result = refusion(cfg, streams.odometry, streams.fixes, cal, prepared=prepared)
            if a.read_covariances:
                for p in result.poses:
                    _ = p.cov_tangent
            if prof is not None:
                prof.disable()
            cpu[kind].append(time.process_time() - c0)
            wall[kind].append(time.perf_counter() - w0)
            print(
                f"  re-fusion {i + 1} ({kind}): {cpu[kind][-1]:.2f} s CPU, {wall[kind][-1]:.2f} s wall"
                + (" (profiled)" if prof else "")
            )
            if prof is not None:
                prof.dump_stats(str(a.profile))
                pstats.Stats(str(a.profile)).sort_stats("cumulative").print_stats(30)
                pstats.Stats(str(a.profile)).sort_stats("tottime").print_stats(25)
    skip = 1 if a.profile and a.repeats > 1 else 0  # a profiled run is slower
    timed_cpu = {k: v[skip:] for k, v in cpu.items()}
    timed_wall = {k: v[skip:] for k, v in wall.items()}
    med_cpu = {k: statistics.median(v) for k, v in timed_cpu.items()}
    med_wall = {k: statistics.median(v) for k, v in timed_wall.items()}

    out: dict = {
        "log": str(a.log),
        "log_s": span_s,
        "overrides": a.set,
        "read_covariances": a.read_covariances,
        "refusion_cpu_s": timed_cpu,
        "refusion_wall_s": timed_wall,
        "median_cpu_s": med_cpu,
        "median_wall_s": med_wall,
        "graph_updates": len(result.update_times_s) if result else 0,
    }
    for k in kinds:
        print(
            f"{k}: median of {len(timed_cpu[k])}: {med_cpu[k]:.2f} s CPU, {med_wall[k]:.2f} s wall "
            f"for {span_s:.0f} s of log"
        )
    if workload is not None:
        _, ref_passes = time_reference(passes=ref_passes, workload=workload, repeats_min=len(ref_passes) + 5)
        ref = summarise(ref_passes)
        print("  " + ref.summary())
        out["reference_cpu_s"] = ref.cpu_s
        out["refusion_reference_units_cpu"] = {k: med_cpu[k] / ref.cpu_s for k in kinds}
        out["refusion_reference_units_wall"] = {k: med_wall[k] / ref.wall_s for k in kinds}
        for k in kinds:
            print(
                f"  re-fusion ({k}): {med_cpu[k] / ref.cpu_s:.1f} reference units (CPU), "
                f"{med_wall[k] / ref.wall_s:.1f} on the wall clock"
            )
    if result is not None and result.calibration is not None:
        c = result.calibration
        print(
            f"  calibration at the end: t_d {c.time_offset_s * 1e3:.1f} +- {c.time_offset_sigma_s * 1e3:.1f} ms, "
            f"lever arm {[round(float(x), 3) for x in c.lever_arm_m]} m, odometry scale {c.odom_scale:.4f}"
        )
    for k in kinds:
        ok = med_cpu[k] <= TARGET_CPU_S
        print(f"  {'PASS' if ok else 'FAIL'}  re-fusion ({k}) <= {TARGET_CPU_S:.0f} s CPU (median)")
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
