"""Benchmark of the VIO (front-end + back-end) alone on gvio logs with images and ground truth.

For each log: feeds the IMU and the images to ``VioEstimator`` in log order and prints

* the initialisation: when, attempts, scale found, the init solve time (SfM + alignment +
  window) and the scale error of the initial window (Sim(3) fit of the init keyframes against
  the ground truth, and of the first 10 s of output);
* accuracy per segment: APE RMSE of the camera-rate poses after SE(3) alignment (evo), as m
  and as % of the distance driven; Sim(3) scale error over the segment;
* failures (time, reason) against the log's scripted VIO faults (``vio_*`` entries of the
  ``faults`` metadata, when present) and the re-initialisations that followed;
* time per stage: image decoding, front-end, back-end per frame and per keyframe update,
  median / p99, the real-time factor of VIO alone (log duration / wall time), and CPU time.

    MPLBACKEND=Agg /work/venv/bin/python benchmarks/bench_vio.py LOG.mcap [LOG2.mcap ...]
        [--max-seconds S] [--set vio.section.key=value ...] [--json OUT.json] [--traj-dir DIR]
        [--init-repeats N]

``--init-repeats N`` (default 10) re-solves each successful initialisation N more times on the
same window and reports the median and minimum CPU time of the solve (one measurement moves
by +-30 % on a shared machine).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from gvio.app.config import apply_overrides
from gvio.app.logio import open_log
from gvio.estimator.config import VioConfig
from gvio.estimator.types import NS_PER_S, CameraFrame, GroundTruthPose, ImuSample
from gvio.estimator.vio.vio import VioEstimator


def _umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """R, t, s minimising |dst - (s R src + t)| (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    C = xd.T @ xs / src.shape[0]
    U, D, Vt = np.linalg.svd(C)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / (xs**2).sum(1).mean()) if with_scale else 1.0
    return R, mu_d - s * R @ mu_s, s


def _ape_evo(t_s: np.ndarray, est: list[np.ndarray], ref: list[np.ndarray]) -> float:
    from evo.core import metrics, sync  # noqa: F401
    from evo.core.trajectory import PoseTrajectory3D
    from evo.main_ape import ape

    traj_est = PoseTrajectory3D(poses_se3=[np.array(T) for T in est], timestamps=t_s.copy())
    traj_ref = PoseTrajectory3D(poses_se3=[np.array(T) for T in ref], timestamps=t_s.copy())
    res = ape(traj_ref, traj_est, metrics.PoseRelation.translation_part, align=True, correct_scale=False)
    return float(res.stats["rmse"])


def _pct(a: list[float], q: float) -> float:
    return float(np.percentile(a, q)) if a else float("nan")


def _write_tum(path: Path, t_s: np.ndarray, poses: list[np.ndarray]) -> None:
    from scipy.spatial.transform import Rotation

    with path.open("w") as f:
        for t, T in zip(t_s, poses):
            q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x y z w
            f.write(f"{t:.9f} {T[0, 3]:.6f} {T[1, 3]:.6f} {T[2, 3]:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")


class _RepeatedInitVio(VioEstimator):
    """The estimator, re-solving each successful initialisation ``repeats`` more times.

    The init solve of one window is tens of milliseconds, and on a shared machine one
    measurement moves by +-30 %; the repeats (same frames, same preintegrations, the
    estimator's state restored after each) give its median and minimum CPU time.
    """

    def __init__(self, calibration, config, repeats: int) -> None:
        super().__init__(calibration, config)
        self.repeats = repeats
        self.repeat_cpu_ms: list[list[float]] = []

    def _try_initialize(self, seed):
        report, why = super()._try_initialize(seed)
        if report is not None and self.repeats > 0:
            kept = (self.window, self.segment_id, list(self.init_reports), self.init.attempts)
            cpu = []
            for _ in range(self.repeats):
                again, _ = super()._try_initialize(seed)
                if again is not None:
                    cpu.append(again.total_cpu_ms)
            self.window, self.segment_id, self.init_reports, self.init.attempts = kept
            self.repeat_cpu_ms.append(cpu)
        return report, why


def run_log(
    path: Path, config: VioConfig, max_seconds: float | None, traj_dir: Path | None = None, init_repeats: int = 0
) -> dict:
    reader = open_log(path)
    calib = reader.calibration
    vio = _RepeatedInitVio(calib, config, init_repeats)
    meta = reader.metadata
    faults = []
    try:
        faults = [f for f in json.loads(meta.get("faults", "[]")) if str(f.get("kind", "")).startswith("vio")]
    except (ValueError, TypeError):
        faults = []
    truth: dict[int, np.ndarray] = {}
    truth_t: list[int] = []
    outs = []
    decode_ms: list[float] = []
    t_first = None
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    it = reader.measurements(kinds=("imu", "image", "ground_truth"))
    while True:
        t_dec = time.perf_counter()
        m = next(it, None)
        if m is None:
            break
        if t_first is None:
            t_first = m.t_ns
        if max_seconds is not None and (m.t_ns - t_first) / NS_PER_S > max_seconds:
            break
        if isinstance(m, ImuSample):
            vio.feed_imu(m)
        elif isinstance(m, CameraFrame):
            decode_ms.append((time.perf_counter() - t_dec) * 1e3)
            outs.append(vio.feed_camera(m))
        elif isinstance(m, GroundTruthPose):
            truth[m.t_ns] = m.T_enu_body
            truth_t.append(m.t_ns)
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    duration_s = (outs[-1].t_ns - outs[0].t_ns) / NS_PER_S if outs else 0.0
    tt = np.array(truth_t)

    def gt(t_ns: int) -> np.ndarray:
        if t_ns in truth:
            return truth[t_ns]
        i = int(np.clip(np.searchsorted(tt, t_ns), 1, len(tt) - 1))
        j = i if abs(tt[i] - t_ns) < abs(tt[i - 1] - t_ns) else i - 1
        return truth[int(tt[j])]

    res: dict = {"log": str(path), "duration_s": duration_s, "frames": len(outs)}
    statuses: dict[str, int] = {}
    for o in outs:
        statuses[o.status] = statuses.get(o.status, 0) + 1
    res["statuses"] = statuses
    res["failures"] = [(round((t - t_first) / NS_PER_S, 2), r) for t, r in vio.failure_reasons]
    res["solver_restarts"] = vio.n_solver_restarts  # warm restarts after an ISAM2 exception (same segment)
    res["vio_faults"] = [(f.get("kind"), f.get("t_start_s"), f.get("t_end_s")) for f in faults]
    res["inits"] = [
        {
            "t_s": round((r.t_ns - t_first) / NS_PER_S, 2),
            "segment": r.segment_id,
            "total_ms": round(r.total_ms, 1),
            "total_cpu_ms": round(r.total_cpu_ms, 1),
            "scale_sigma_rel": round(r.scale_sigma_rel, 4),
            "sfm_ms": round(r.sfm_ms, 1),
            "align_ms": round(r.alignment_ms, 1),
            "window_ms": round(r.window_ms, 1),
            "attempts": r.attempts,
            "scale_correction": round(r.scale_correction, 4),
            "g_linear": round(r.gravity_norm_linear_mps2, 3),
            "static_seeded": r.static_seeded,
        }
        for r in vio.init_reports
    ]
    for entry, rep_ms in zip(res["inits"], vio.repeat_cpu_ms):
        if rep_ms:
            entry["repeat_cpu_ms_median"] = round(float(np.median(rep_ms)), 1)
            entry["repeat_cpu_ms_min"] = round(float(np.min(rep_ms)), 1)
            entry["repeats"] = len(rep_ms)
    # Per segment accuracy (only "tracking" outputs; the failed sample ends a segment).
    segs: dict[int, list] = {}
    for o in outs:
        if o.status == "tracking":
            segs.setdefault(o.segment_id, []).append(o)
    seg_res = []
    for sid, so in sorted(segs.items()):
        if len(so) < 10:
            continue
        t_s = np.array([o.t_ns / NS_PER_S for o in so])
        est = [o.T_odom_body for o in so]
        ref = [gt(o.t_ns) for o in so]
        pe = np.array([T[:3, 3] for T in est])
        pr = np.array([T[:3, 3] for T in ref])
        dist = float(np.sum(np.linalg.norm(np.diff(pr, axis=0), axis=1)))
        ape = _ape_evo(t_s, est, ref)
        if traj_dir is not None:
            traj_dir.mkdir(parents=True, exist_ok=True)
            _write_tum(traj_dir / f"{path.stem}_seg{sid}_vio.tum", t_s, est)
            _write_tum(traj_dir / f"{path.stem}_seg{sid}_gt.tum", t_s, ref)
        _, _, s_all = _umeyama(pe, pr, True)
        first10 = t_s - t_s[0] <= 10.0
        s10 = _umeyama(pe[first10], pr[first10], True)[2] if first10.sum() > 10 else float("nan")
        # Scale of the first 3 s (the init window and right after).
        first3 = t_s - t_s[0] <= 3.0
        s3 = _umeyama(pe[first3], pr[first3], True)[2] if first3.sum() > 10 else float("nan")
        seg_res.append(
            {
                "segment": sid,
                "t0_s": round(t_s[0] - t_first / NS_PER_S, 2),
                "duration_s": round(float(t_s[-1] - t_s[0]), 2),
                "distance_m": round(dist, 1),
                "ape_se3_rmse_m": round(ape, 3),
                "ape_pct_of_distance": round(100 * ape / dist, 3) if dist > 0 else float("nan"),
                "scale_err_first3s_pct": round(100 * (1 / s3 - 1), 3) if np.isfinite(s3) else None,
                "scale_err_first10s_pct": round(100 * (1 / s10 - 1), 3) if np.isfinite(s10) else None,
                "scale_err_segment_pct": round(100 * (1 / s_all - 1), 3),
            }
        )
    res["segments"] = seg_res
    fe = [o.frontend_ms for o in outs]
    be = [o.backend_ms for o in outs]
    bk = [o.backend_ms for o in outs if o.is_keyframe and o.status == "tracking" and o.init_report is None]
    res["timing_ms"] = {
        "decode_median": round(_pct(decode_ms, 50), 2),
        "decode_p99": round(_pct(decode_ms, 99), 2),
        "frontend_median": round(_pct(fe, 50), 2),
        "frontend_p99": round(_pct(fe, 99), 2),
        "backend_per_frame_median": round(_pct(be, 50), 2),
        "backend_per_frame_p99": round(_pct(be, 99), 2),
        "backend_per_frame_mean": round(float(np.mean(be)) if be else float("nan"), 2),
        "backend_keyframe_median": round(_pct(bk, 50), 2),
        "backend_keyframe_p99": round(_pct(bk, 99), 2),
        "keyframes": len(bk),
    }
    res["wall_s"] = round(wall, 2)
    res["cpu_s"] = round(cpu, 2)
    res["realtime_factor_wall"] = round(duration_s / wall, 2) if wall > 0 else None
    res["realtime_factor_cpu"] = round(duration_s / cpu, 2) if cpu > 0 else None
    res["reader_problems"] = dict(reader.problems) if hasattr(reader, "problems") else {}
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--max-seconds", type=float, default=None)
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        help="vio.section.key=value (VioConfig field, e.g. vio.window.keyframes=8)",
    )
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--traj-dir", type=Path, default=None, help="write TUM trajectories per segment (evo_ape tum ...)")
    ap.add_argument(
        "--init-repeats",
        type=int,
        default=10,
        help="re-solve each successful initialisation N more times for its median CPU time (0: off)",
    )
    ap.add_argument("-v", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO if args.v else logging.WARNING, stream=sys.stderr)
    tree = apply_overrides({}, [kv if kv.startswith("vio.") else f"vio.{kv}" for kv in args.set])
    config = VioConfig.model_validate(tree.get("vio", {}))
    results = []
    for p in args.logs:
        r = run_log(p, config, args.max_seconds, args.traj_dir, args.init_repeats)
        results.append(r)
        print(json.dumps(r, indent=1, default=float))
        sys.stdout.flush()
    if len(results) > 1:
        apes = [s["ape_pct_of_distance"] for r in results for s in r["segments"]]
        inits = [i["total_ms"] for r in results for i in r["inits"]]
        inits_cpu = [i["total_cpu_ms"] for r in results for i in r["inits"]]
        first_rep = [
            r["inits"][0]["repeat_cpu_ms_median"]
            for r in results
            if r["inits"] and "repeat_cpu_ms_median" in r["inits"][0]
        ]
        apes_m = [s["ape_se3_rmse_m"] for r in results for s in r["segments"]]
        print(
            f"summary over {len(results)} logs: APE m mean {np.mean(apes_m):.3f} max {np.max(apes_m):.3f}; "
            f"APE % of distance median {np.median(apes):.3f} max {np.max(apes):.3f}; "
            f"init ms median {np.median(inits):.1f} max {np.max(inits):.1f} (CPU ms median "
            f"{np.median(inits_cpu):.1f} max {np.max(inits_cpu):.1f})"
            + (
                f"; first init, median of repeats, CPU ms: mean {np.mean(first_rep):.1f} max {np.max(first_rep):.1f}"
                if first_rep
                else ""
            )
        )
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
