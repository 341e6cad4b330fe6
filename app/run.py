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
from gvio.app.config import GvioConfig, load_config, save_config
from gvio.app.errors import UserError
from gvio.app.odometry_sources import effective_config, resolve_odom_source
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
    """Parse, build the pipeline, run it, write the outputs, print a summary."""
    from gvio.estimator.run import run

    cfg = load_config(args.config, list(args.set) + (NO_CALIBRATION if args.no_gnss_calibration else []))
    if args.fusion:
        cfg.global_fusion.fusion = args.fusion
    log_path = str(args.log) if args.log is not None else str(_sample_log())
    out_dir = Path(args.out) if args.out else Path("runs") / Path(log_path).stem
    reader, odom_source, run_cfg = open_run_log(log_path, cfg, args.odom_source, fusion_given=bool(args.fusion))
    cfg = effective_config(run_cfg, odom_source, reader.metadata)
    pipeline = build_pipeline(cfg, reader.calibration, odom_source)
    viewer_run = _viewer_run(args, run_cfg, cfg, reader, odom_source, pipeline)  # for `gvio serve` to open at once
    # odometry cache: the VIO's outputs replayed (hit) or recorded (miss; in a worker with --vio-worker)
    cache = odom_cache.session_for_run(args, cfg, reader, pipeline, worker_session=_worker_session_class(args))
    timer = StageTimer(vio=pipeline.vio is not None)
    kinds = run_kinds(odom_source)
    with tqdm(
        total=_message_total(reader, cfg, kinds),
        unit="msg",
        desc="gvio run",
        disable=args.no_progress,
        mininterval=0.5,
    ) as bar:
        measurements = cache.measurements(kinds) if cache else reader.measurements(kinds)
        recorder = viewer_run.recorder if viewer_run else None
        result = run(pipeline, timer.timed(measurements), recorder=recorder, on_step=timer.on_step(bar))
    timer.stop()
    metrics = run_metrics(
        result,
        reader,
        log_path=log_path,
        fusion=cfg.global_fusion.fusion,
        odom_source=odom_source,
        timing=timer.metrics(result),
    )
    write_run(result, out_dir, pipeline.config, metrics, reader.enu_origin)
    _print_summary(out_dir, metrics)
    if cache:
        cache.close()  # odometry cache: store the entry after a cold run
    if viewer_run:
        viewer_run.store(result, cache)
    return 0


def _viewer_run(args, run_cfg, cfg, reader, odom_source, pipeline):
    """The viewer's recording of this run (``app.viewer.run_entry``), or None."""
    from gvio.app.viewer.run_entry import ViewerRun

    return ViewerRun.begin(args, run_cfg, cfg, reader, odom_source, pipeline)


def _worker_session_class(args):
    if not getattr(args, "vio_worker", False):
        return None
    from gvio.app.vio_worker import WorkerSession

    return WorkerSession


def _sample_log() -> Path:
    from gvio.app import SAMPLE_LOG

    return SAMPLE_LOG


def open_run_log(path: str, cfg: GvioConfig, requested_source: str = "auto", fusion_given: bool = False):
    """Open a log for a run and choose what it can do: (reader, odometry source, config).

    The odometry source is ``vio`` when the log has images and the VIO has what it needs (camera
    intrinsics, IMU: ``reader.missing_for_vio()``), else the log's odometry, else none: then the
    run is GNSS-only (the returned config says so unless a fusion mode was given).
    """
    from gvio.app.logio.reader import ReaderSettings, open_log

    reader = open_log(path, cfg.topics, ReaderSettings.from_config(cfg))
    vio_missing = reader.missing_for_vio() if (requested_source == "vio" or reader.has("image")) else []
    source = resolve_odom_source(
        requested_source,
        has_odom=reader.has("odom"),
        has_images=reader.has("image"),
        has_imu=reader.has("imu"),
        vio_ready=not vio_missing,
    )
    if requested_source == "auto":
        log.info("%s: odometry source %s", path, source)
        if vio_missing and reader.has("image"):
            log.warning(
                "%s: the VIO cannot run, missing %s: fusing %s",
                path,
                "; ".join(vio_missing),
                f"the log's {reader.topics.odom}" if reader.has("odom") else "GNSS only",
            )
    if source == "vio" and vio_missing:
        raise UserError(f"{path}: the VIO cannot run, missing " + "; ".join(vio_missing))
    if source == "log" and not reader.has("odom"):
        if not reader.has("gnss"):
            raise UserError(f"{path}: no usable odometry topic {reader.topics.odom} and no GNSS: nothing to fuse")
        if not vio_missing:  # else the warning above said it
            log.warning("%s: no odometry topic %s: GNSS-only global poses", path, reader.topics.odom)
        if not fusion_given:  # the fusion modes that need odometry would publish nothing
            cfg = cfg.model_copy(deep=True)
            cfg.global_fusion.fusion = "gnss-only"
    if not reader.has("gnss"):
        log.warning("%s: no GNSS topic %s: no global output possible", path, reader.topics.gnss)
    if reader.topics != cfg.topics:  # found by message type: the saved config names what was read
        cfg = cfg.model_copy(update={"topics": reader.topics})
    return reader, source, cfg


def build_pipeline(cfg: GvioConfig, calibration, odom_source: str):
    """The estimator pipeline for a run; ``UserError`` when the odometry source is not available."""
    from gvio.estimator.pipeline import OdometrySourceUnavailable, Pipeline

    try:
        return Pipeline(cfg, calibration, odom_source=odom_source)
    except OdometrySourceUnavailable as e:
        raise UserError(str(e)) from None


def run_kinds(odom_source: str) -> list[str]:
    """The log streams a run reads: IMU, GNSS, ground truth and the odometry or the images."""
    return ["imu", "gnss", "ground_truth"] + (["odom"] if odom_source == "log" else ["image"])


def _message_total(reader, cfg: GvioConfig, kinds: list[str]) -> int | None:
    counts = {t.topic: t.count for t in reader.summary().topics}
    topics = {
        "imu": reader.topics.imu,
        "gnss": reader.topics.gnss,
        "ground_truth": reader.topics.ground_truth,
        "odom": reader.topics.odom,
        "image": reader.topics.image_compressed,
    }
    return sum(counts.get(topics[k], 0) for k in kinds) or None


# per-call wall time recorded by `gvio run` (metrics.json "stage_time_ms"): reading + decoding an
# image from the log, the VIO front-end and back-end per frame, the VIO's IMU handling per
# sample, the global estimator per odometry sample or fix
STAGES = ("read_decode_image", "vio_frontend", "vio_backend", "vio_imu", "global")


class StageTimer:
    """Wall time per stage of a run (``STAGES``), the run's wall and CPU time.

    ``timed`` wraps the log's measurement iterator (to time reading and decoding), ``on_step``
    is the run loop's callback; ``metrics`` gives the figures of metrics.json.
    """

    def __init__(self, vio: bool) -> None:
        self.vio = vio
        self.stages: dict[str, list[float]] = {k: [] for k in STAGES}  # wall seconds per call
        self._read_s = 0.0
        self._t_wall, self._t_cpu = time.perf_counter(), time.process_time()
        self.run_time_s = self.run_cpu_s = 0.0

    def timed(self, measurements):
        it = iter(measurements)
        clock = time.perf_counter
        while True:
            t0 = clock()
            m = next(it, None)
            if m is None:
                return
            self._read_s = clock() - t0
            yield m

    def on_step(self, bar=None):
        from gvio.estimator.types import CameraFrame, GnssFix, ImuSample

        stages = self.stages

        def record(m, step) -> None:
            if bar is not None:
                bar.update(1)
            if step is None:
                return
            if isinstance(m, CameraFrame):
                stages["read_decode_image"].append(self._read_s)
                stages["vio_frontend"].append(step.vio_frontend_ms * 1e-3)
                stages["vio_backend"].append((step.vio_ms - step.vio_frontend_ms) * 1e-3)
            elif isinstance(m, ImuSample) and self.vio:
                stages["vio_imu"].append(step.vio_ms * 1e-3)
            if step.odom is not None or isinstance(m, GnssFix):
                stages["global"].append(step.global_ms * 1e-3)

        return record

    def stop(self) -> None:
        self.run_time_s = time.perf_counter() - self._t_wall
        self.run_cpu_s = time.process_time() - self._t_cpu

    def metrics(self, result) -> dict:
        rt = self.run_time_s
        return {
            "run_time_s": rt,
            "real_time_factor": result.log_duration_s / rt if rt > 0 else None,
            "run_cpu_s": self.run_cpu_s,
            "stage_time_ms": {k: dict(_percentiles(v), total_s=float(np.sum(v))) for k, v in self.stages.items() if v},
            "update_time_ms": _percentiles(result.update_times_s),
        }


def ground_truth_in_run_enu(result, gt_origin) -> list[tuple[int, np.ndarray]] | None:
    """The run's ground truth re-expressed in the estimator's ENU frame (None: no ground truth,
    no estimator origin, or no origin of the log's ENU frame)."""
    if not result.ground_truth or result.enu_origin_lla is None or gt_origin is None:
        return None
    return reexpress_enu(result.ground_truth, gt_origin, result.enu_origin_lla)


def run_metrics(result, reader, *, log_path: str, fusion: str, odom_source: str, timing: dict | None = None) -> dict:
    """The figures of metrics.json for a run of the log ``reader`` read; ``timing``: the wall and
    CPU figures (``StageTimer.metrics``), placed after the time to the first pose."""
    from gvio.app import metrics

    origin = result.enu_origin_lla
    causal, smoothed, local = result.causal, result.smoothed, result.local
    n_acc = sum(d.accepted for d in result.fix_decisions)  # the latest word on each fix: what was finally fused
    fixes = result.fixes_fed
    m: dict = {
        "log": log_path,
        "fusion": fusion,
        "odom_source": odom_source,
        "enu_origin_lla": list(origin) if origin else None,
        "duration_s": metrics.duration_s(causal),
        "log_duration_s": result.log_duration_s,
        "length_m": {
            "global": metrics.path_length_m(causal),
            "global_smoothed": metrics.path_length_m(smoothed),
            "local": metrics.path_length_m(result.local_poses),
        },
        "gnss_fixes": fixes,
        "gnss_accepted": n_acc,
        "gnss_available_rate_pct": 100.0 * n_acc / fixes if fixes else None,
        "vio_collapses_detected": result.collapses,
        "mode_changes": len(result.mode_changes),
        "time_to_first_global_pose_s": result.time_to_first_pose_ns * 1e-9
        if result.time_to_first_pose_ns is not None
        else None,
        **(timing or {}),
        "skipped": {k: int(v) for k, v in sorted(result.skipped.items())},
        "log_problems": {f"{t}: {r}": int(n) for (t, r), n in sorted(reader.problems.items())},
        "gnss_calibration": _calibration_metrics(result, reader.calibration, reader.metadata),
        "odometry_model": result.odometry_model,
    }
    if result.ground_truth and origin is not None and reader.enu_origin is None:
        log.warning("%s: ground truth present but no ENU origin in the metadata: no metrics", log_path)
    gt_enu = ground_truth_in_run_enu(result, reader.enu_origin)
    if gt_enu is not None:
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
    return m


def write_run(result, out_dir: Path, config, metrics: dict | None = None, gt_origin=None) -> None:
    """Write a run's outputs into ``out_dir`` (created): the global, smoothed and local
    trajectories (TUM; WGS84 CSV once there is an ENU origin), gnss.csv, modes.csv, the config it
    ran with, the ground truth in the run's ENU frame (with ``gt_origin``, the log's ENU origin)
    and metrics.json (with ``metrics``, ``run_metrics``)."""
    from gvio.app import export

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    origin = result.enu_origin_lla
    causal = result.causal
    export.write_tum(out_dir / "global.tum", causal)
    export.write_tum(out_dir / "global_smoothed.tum", result.smoothed)
    export.write_tum(out_dir / "local.tum", result.local_poses)
    export.write_gnss_csv(out_dir / "gnss.csv", result.decisions)
    export.write_modes_csv(out_dir / "modes.csv", result.mode_changes)
    if origin is not None:
        covs = [export.position_cov_enu(p) for p in result.poses]
        export.write_lla_csv(out_dir / "global_lla.csv", causal, covs, origin)
        export.write_lla_csv(out_dir / "global_smoothed_lla.csv", result.smoothed, None, origin)
    save_config(config, out_dir / "config.yaml")
    gt_enu = ground_truth_in_run_enu(result, gt_origin)
    if gt_enu is not None:
        export.write_tum(out_dir / "ground_truth.tum", gt_enu)
    if metrics is not None:
        (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=False) + "\n")


def _calibration_metrics(result, calib, metadata: dict) -> dict | None:
    """Online GNSS time offset / lever arm: final estimate with std, configured value, truth when
    the log has it. ``result``: a ``RunResult`` (or anything with ``calibration``)."""
    est = result.calibration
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


def load_streams(path, config=None, kinds=("imu", "gnss", "odom", "ground_truth")):
    """Read a log's streams into lists: (``estimator.run.Streams``, reader)."""
    from gvio.app.logio.reader import ReaderSettings, open_log
    from gvio.estimator.run import Streams

    reader = open_log(path, config.topics if config else None, ReaderSettings.from_config(config) if config else None)
    return Streams.split(reader.measurements(kinds)), reader
