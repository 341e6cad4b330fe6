"""``gvio run LOG --out DIR``: fuse a log headless and write trajectories, decisions and metrics."""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gvio.app import odom_cache
from gvio.app.config import load_config, save_config
from gvio.app.errors import UserError
from gvio.estimator.geometry import reexpress_enu

HELP = "fuse a log (odometry + GNSS) and write global trajectories, GNSS decisions, modes and metrics"
FUSION_MODES = ("adaptive", "always", "odom-only", "gnss-only", "batch")

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "log", nargs="?", default=None, help="MCAP log (or ROS 2 bag directory); default: the bundled sample drive"
    )
    p.add_argument("--out", default=None, help="output directory (created); default: runs/<log name>")
    p.add_argument("--config", help="YAML configuration overriding the defaults")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one setting, e.g. --set global_fusion.gating.chi2_confidence=0.99",
    )
    p.add_argument("--fusion", choices=FUSION_MODES, help="fusion mode (default from the config: adaptive)")
    p.add_argument(
        "--odom-source",
        choices=("auto", "log", "vio"),
        default="auto",
        help="local odometry: the log's /odom, our VIO on the IMU and camera, or auto "
        "(the VIO when the log has images and IMU, else /odom)",
    )
    p.add_argument(
        "--no-gnss-calibration",
        action="store_true",
        help="do not estimate the GNSS time offset, lever arm and odometry scale (use the log's calibration as it is)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    odom_cache.add_arguments(p)  # --no-cache, --cache-dir


NO_CALIBRATION = [
    "global_fusion.calibration.estimate_time_offset=false",
    "global_fusion.calibration.estimate_lever_arm=false",
    "global_fusion.calibration.estimate_odom_scale=false",
]


def main(args: argparse.Namespace) -> int:
    from gvio.app import export, metrics
    from gvio.app.logio.reader import open_log
    from gvio.estimator.pipeline import OdometrySourceUnavailable, Pipeline
    from gvio.estimator.types import CameraFrame, GnssFix, GroundTruthPose, ImuSample

    cfg = load_config(args.config, list(args.set) + (NO_CALIBRATION if args.no_gnss_calibration else []))
    if args.fusion:
        cfg.global_fusion.fusion = args.fusion
    if args.log is None:
        from gvio.app import SAMPLE_LOG

        args.log = str(SAMPLE_LOG)
    out_dir = Path(args.out) if args.out else Path("runs") / Path(args.log).stem
    reader = open_log(args.log, config=cfg)
    if args.odom_source == "auto":
        from gvio.app.odometry_sources import resolve_odom_source

        args.odom_source = resolve_odom_source(
            "auto", has_odom=reader.has("odom"), has_images=reader.has("image"), has_imu=reader.has("imu")
        )
        log.info("%s: odometry source %s", args.log, args.odom_source)
    if args.odom_source == "log" and not reader.has("odom"):
        raise UserError(f"{args.log}: no usable odometry topic {cfg.topics.odom}; try --odom-source vio")
    if not reader.has("gnss"):
        log.warning("%s: no GNSS topic %s: no global output possible", args.log, cfg.topics.gnss)
    calib = reader.calibration
    if args.odom_source == "log":  # the metadata describes the log's /odom, not our VIO
        _odom_covariance_from_metadata(cfg, reader.metadata)
    try:
        pipe = Pipeline(cfg, calib, odom_source=args.odom_source)
    except OdometrySourceUnavailable as e:
        raise UserError(str(e)) from None
    cache = odom_cache.session_for_run(args, cfg, reader, pipe)  # VIO outputs replayed (hit) or recorded
    kinds = ["imu", "gnss", "ground_truth"] + (["odom"] if args.odom_source == "log" else ["image"])
    counts = {t.topic: t.count for t in reader.summary().topics}
    topics = {
        "imu": cfg.topics.imu,
        "gnss": cfg.topics.gnss,
        "ground_truth": cfg.topics.ground_truth,
        "odom": cfg.topics.odom,
        "image": cfg.topics.image_compressed,
    }
    total = sum(counts.get(topics[k], 0) for k in kinds) or None

    poses, local, gt, fixes_seen = [], [], [], 0
    stages: dict[str, list[float]] = {k: [] for k in STAGES}  # wall seconds per call, by stage
    clock = time.perf_counter
    t_wall, t_cpu = clock(), time.process_time()
    t_first = t_last = None
    with tqdm(total=total, unit="msg", desc="gvio run", disable=args.no_progress, mininterval=0.5) as bar:
        it = iter(cache.measurements(kinds) if cache else reader.measurements(kinds))
        while True:
            t0 = clock()
            m = next(it, None)
            if m is None:
                break
            t_read = clock() - t0
            bar.update(1)
            t_first = m.t_ns if t_first is None else t_first
            t_last = m.t_ns
            if isinstance(m, GroundTruthPose):
                gt.append((m.t_ns, m.T_enu_body))
                continue
            step = pipe.feed(m)
            if isinstance(m, CameraFrame):
                stages["read_decode_image"].append(t_read)
                stages["vio_frontend"].append(step.vio_frontend_ms * 1e-3)
                stages["vio_backend"].append((step.vio_ms - step.vio_frontend_ms) * 1e-3)
            elif isinstance(m, ImuSample) and pipe.vio is not None:
                stages["vio_imu"].append(step.vio_ms * 1e-3)
            if step.odom is not None or isinstance(m, GnssFix):
                stages["global"].append(step.global_ms * 1e-3)
            if isinstance(m, GnssFix):
                fixes_seen += 1
            if step.odom is not None:
                local.append(step.odom)
            if step.global_pose is not None:
                poses.append(step.global_pose)
    ge = pipe.global_estimator
    ge.finish()
    smoothed = ge.smoothed_trajectory()
    run_time_s = clock() - t_wall
    run_cpu_s = time.process_time() - t_cpu

    out_dir.mkdir(parents=True, exist_ok=True)
    origin = ge.enu_origin_lla
    causal = [(p.t_ns, p.T_enu_body) for p in poses]
    export.write_tum(out_dir / "global.tum", causal)
    export.write_tum(out_dir / "global_smoothed.tum", smoothed)
    export.write_tum(out_dir / "local.tum", [(o.t_ns, o.T_odom_body) for o in local])
    export.write_gnss_csv(out_dir / "gnss.csv", ge.decisions)
    export.write_modes_csv(out_dir / "modes.csv", ge.mode_history)
    if origin is not None:
        export.write_lla_csv(out_dir / "global_lla.csv", causal, [export.position_cov_enu(p) for p in poses], origin)
        export.write_lla_csv(out_dir / "global_smoothed_lla.csv", smoothed, None, origin)
    save_config(cfg, out_dir / "config.yaml")

    log_duration_s = (t_last - t_first) * 1e-9 if t_first is not None else 0.0
    n_acc = sum(d.accepted for d in ge.decisions)
    m: dict = {
        "log": str(args.log),
        "fusion": cfg.global_fusion.fusion,
        "odom_source": args.odom_source,
        "enu_origin_lla": list(origin) if origin else None,
        "duration_s": metrics.duration_s(causal),
        "log_duration_s": log_duration_s,
        "length_m": {
            "global": metrics.path_length_m(causal),
            "global_smoothed": metrics.path_length_m(smoothed),
            "local": metrics.path_length_m([(o.t_ns, o.T_odom_body) for o in local]),
        },
        "gnss_fixes": fixes_seen,
        "gnss_accepted": n_acc,
        "gnss_available_rate_pct": 100.0 * n_acc / fixes_seen if fixes_seen else None,
        "vio_collapses_detected": ge.collapses,
        "mode_changes": len(ge.mode_history),
        "time_to_first_global_pose_s": ge.time_to_first_pose_ns * 1e-9
        if ge.time_to_first_pose_ns is not None
        else None,
        "run_time_s": run_time_s,
        "real_time_factor": log_duration_s / run_time_s if run_time_s > 0 else None,
        "run_cpu_s": run_cpu_s,
        "stage_time_ms": {k: dict(_percentiles(v), total_s=float(np.sum(v))) for k, v in stages.items() if v},
        "update_time_ms": _percentiles(ge.update_times_s),
        "skipped": {k: int(v) for k, v in sorted(ge.skipped.items())},
        "log_problems": {f"{t}: {r}": int(n) for (t, r), n in sorted(reader.problems.items())},
        "gnss_calibration": _calibration_metrics(ge, calib, reader.metadata),
    }
    gt_origin = reader.enu_origin
    if gt and origin is not None and gt_origin is None:
        log.warning("%s: ground truth present but no ENU origin in the metadata: no metrics", args.log)
    if gt and origin is not None and gt_origin is not None:
        gt_enu = reexpress_enu(gt, gt_origin, origin)
        export.write_tum(out_dir / "ground_truth.tum", gt_enu)
        m["length_m"]["ground_truth"] = metrics.path_length_m(gt_enu)
        m["ground_truth_duration_s"] = metrics.duration_s(gt_enu)
        m["ape_global"] = metrics.ape_metrics(gt_enu, causal)
        m["ape_global_smoothed"] = metrics.ape_metrics(gt_enu, smoothed)
        seg_ids = [o.segment_id for o in local]
        if local:
            best = max(set(seg_ids), key=seg_ids.count)
            seg = [(o.t_ns, o.T_odom_body) for o in local if o.segment_id == best]
            m["ape_local"] = metrics.aligned_ape_metrics(gt_enu, seg)
            if m["ape_local"] is not None:
                m["ape_local"]["segment_id"] = best
                m["ape_local"]["segments"] = len(set(seg_ids))
    (out_dir / "metrics.json").write_text(json.dumps(m, indent=2, sort_keys=False) + "\n")
    _print_summary(out_dir, m)
    if cache:
        cache.close()  # odometry cache: store the entry after a cold run
    return 0


def _calibration_metrics(ge, calib, metadata: dict) -> dict | None:
    """Online GNSS time offset / lever arm: final estimate with std, configured value, truth when the log has it."""
    est = ge.calibration_estimate
    if est is None:
        return None
    out = est.as_dict()
    out["lever_arm_configured_m"] = [float(v) for v in np.asarray(calib.p_body_gnss_m).reshape(3)]
    truth = {}
    if "gnss_time_offset_s" in metadata:  # simulated logs record what they did
        try:
            truth["time_offset_s"] = float(metadata["gnss_time_offset_s"])
            if "p_body_gnss_true_m" in metadata:
                truth["lever_arm_m"] = [float(v) for v in json.loads(metadata["p_body_gnss_true_m"])]
        except (TypeError, ValueError):
            truth = {}
    if truth:
        out["truth"] = truth
        if "time_offset_s" in truth and est.time_offset_s == est.time_offset_s:
            out["time_offset_error_s"] = est.time_offset_s - truth["time_offset_s"]
        if "lever_arm_m" in truth:
            out["lever_arm_error_m"] = float(np.linalg.norm(np.asarray(est.lever_arm_m) - truth["lever_arm_m"]))
    return out


def _odom_covariance_from_metadata(cfg, metadata: dict) -> None:
    """With ``odom_covariance: auto``, follow what the log says its odometry covariance means."""
    if cfg.global_fusion.odom_covariance != "auto":
        return
    note = str(metadata.get("odom_covariance", "")).lower()
    if note.startswith("per-step"):
        cfg.global_fusion.odom_covariance = "per-step"
    elif "odometry frame" in note or "absolute" in note:
        cfg.global_fusion.odom_covariance = "absolute"


# per-call wall time recorded by `gvio run` (metrics.json "stage_time_ms"): reading + decoding an
# image from the log, the VIO front-end and back-end per frame, the VIO's IMU handling per
# sample, the global estimator per odometry sample or fix
STAGES = ("read_decode_image", "vio_frontend", "vio_backend", "vio_imu", "global")


def _percentiles(xs) -> dict | None:
    if not xs:
        return None
    a = np.asarray(xs) * 1e3
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max()), "n": int(a.size)}


def _print_summary(out_dir: Path, m: dict) -> None:
    def rm(key):
        v = m.get(key)
        return f"{v['rmse_m']:.3f} m" if v else "n/a"

    rate = m["gnss_available_rate_pct"]
    print(f"gvio run: {m['fusion']} -> {out_dir}")
    print(
        f"  APE RMSE causal {rm('ape_global')}, smoothed {rm('ape_global_smoothed')}; GNSS available {rate:.1f} %"
        if rate is not None
        else "  no GNSS fixes"
    )
    print(
        f"  collapses detected {m['vio_collapses_detected']}, mode changes {m['mode_changes']}, "
        f"run time {m['run_time_s']:.2f} s (x{m['real_time_factor'] or 0:.1f} real time)"
    )
    st = m.get("stage_time_ms") or {}
    if "vio_frontend" in st:
        print(
            "  per frame (median / p99 ms): "
            + ", ".join(
                f"{k.replace('_', ' ')} {st[k]['median']:.1f} / {st[k]['p99']:.1f}"
                for k in ("read_decode_image", "vio_frontend", "vio_backend", "global")
                if k in st
            )
        )
    c = m.get("gnss_calibration")
    if c:
        print("  " + calibration_line(c))
    elif m.get("odom_source") == "vio":
        print(
            "  GNSS time offset, lever arm and odometry scale not estimated on the VIO's odometry "
            "(--set global_fusion.calibration.with_vio=true estimates them; docs/global-estimator.md)"
        )


def calibration_line(c: dict) -> str:
    """One line with the estimated GNSS time offset and lever arm (+- std) for a user's calibration."""

    def num(v, fmt):
        return "n/a" if v is None else fmt.format(v)

    parts = []
    if c.get("estimating_time_offset"):
        td, sd = c.get("time_offset_s"), c.get("time_offset_sigma_s")
        parts.append(
            f"GNSS time offset {num(td and td * 1e3, '{:.1f}')} +- {num(sd and sd * 1e3, '{:.1f}')} ms"
            + ("" if c.get("time_offset_trusted") else " (not yet trustworthy)")
        )
    if c.get("estimating_lever_arm"):
        L, sl = c.get("lever_arm_m") or [None] * 3, c.get("lever_arm_sigma_m") or [None] * 3
        parts.append(
            "lever arm p_body_gnss ["
            + ", ".join(num(v, "{:.3f}") for v in L)
            + "] +- ["
            + ", ".join(num(v, "{:.3f}") for v in sl)
            + "] m"
            + ("" if c.get("lever_arm_trusted") else " (not yet trustworthy)")
        )
    if c.get("estimating_odom_scale"):
        parts.append(
            f"odometry scale {num(c.get('odom_scale'), '{:.4f}')} +- {num(c.get('odom_scale_sigma'), '{:.4f}')}"
        )
    return "; ".join(parts) if parts else "GNSS calibration not estimated"


def load_streams(path, config=None):
    """Read a log into lists: (odometry, fixes, imu, ground truth (t_ns, T) in the log's ENU, reader)."""
    from gvio.app.logio.reader import open_log
    from gvio.estimator.types import GnssFix, GroundTruthPose, ImuSample, OdometrySample

    reader = open_log(path, config=config)
    odo, fixes, imu, gt = [], [], [], []
    for m in reader.measurements(("imu", "gnss", "odom", "ground_truth")):
        if isinstance(m, OdometrySample):
            odo.append(m)
        elif isinstance(m, GnssFix):
            fixes.append(m)
        elif isinstance(m, ImuSample):
            imu.append(m)
        elif isinstance(m, GroundTruthPose):
            gt.append((m.t_ns, m.T_enu_body))
    return odo, fixes, imu, gt, reader
