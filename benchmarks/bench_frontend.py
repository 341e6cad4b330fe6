"""Benchmark of the VIO front-end (estimator/vio/frontend.py) on real and synthetic images.

1. KITTI odometry sequence 06, frames 0-50 (``../shared/data/kitti_seq06_clip``: left grey
   camera, 1226x370 at 10 Hz; intrinsics read from the clip's ``calib_odometry_P0_P1.txt``,
   P0). Reports features per frame, features tracked from the previous frame, track
   survival (fraction of the corners born in a frame still tracked 1, 5 and 10 frames
   later), the RANSAC inlier ratio, forward-backward rejections, keyframes, and the epipolar
   error of the tracked correspondences against the KITTI ground-truth relative poses
   (``poses_gt_cam0.txt``: an independent check of the tracks).
2. The simulator's town (``app.sim``) rendered at 800x600 (the paper's camera: 90 deg FOV,
   20 Hz), a drive at ``--speed`` m/s along a street; rendering is done before timing.

Times are per frame of ``FeatureTracker.track`` (wall and this thread's CPU time), median /
p90 / p99 / max, with OpenCV on ``--threads`` threads (default 1: the whole pipeline must
fit in 2 cores at 3x real time, i.e. <= 16.7 ms per 20 Hz frame for ALL stages).

    /work/venv/bin/python benchmarks/bench_frontend.py [--kitti DIR] [--intrinsics fx,fy,cx,cy]
        [--frames N] [--speed M_S] [--threads 1] [--skip-synthetic]
"""

from __future__ import annotations

import argparse
import glob
import math
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from gvio.estimator.config import VioConfig
from gvio.estimator.types import CameraFrame, CameraIntrinsics
from gvio.estimator.vio.frontend import FeatureTracker, TrackedFrame

DEFAULT_KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_seq06_clip"


def stats(a) -> str:
    a = np.asarray(a, float)
    return (
        f"median {np.median(a):7.2f}  p90 {np.percentile(a, 90):7.2f}  p99 {np.percentile(a, 99):7.2f}  "
        f"max {a.max():7.2f}  mean {a.mean():7.2f}"
    )


def run_tracker(
    tracker: FeatureTracker, images: list[np.ndarray], dt_ns: int
) -> tuple[list[TrackedFrame], np.ndarray, np.ndarray]:
    tracker.track(CameraFrame(0, images[0]))  # warm-up on a throw-away copy below
    tracker.reset()
    out, wall, cpu = [], [], []
    for k, img in enumerate(images):
        t0, c0 = time.perf_counter(), time.thread_time()
        f = tracker.track(CameraFrame(k * dt_ns, img))
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        out.append(f)
    return out, np.array(wall) * 1e3, np.array(cpu) * 1e3


def survival(frames: list[TrackedFrame], horizons=(1, 5, 10)) -> dict[int, float]:
    """Fraction of corners born in frame f (age 1) still tracked in frame f + h."""
    alive = [set(f.ids.tolist()) for f in frames]
    res = {}
    for h in horizons:
        born = kept = 0
        for k, f in enumerate(frames[: len(frames) - h]):
            new = f.ids[f.ages == 1]
            born += new.size
            kept += sum(1 for i in new.tolist() if i in alive[k + h])
        res[h] = kept / born if born else float("nan")
    return res


def survival_all(frames: list[TrackedFrame], horizons=(1, 5, 10)) -> dict[int, float]:
    """Fraction of ALL features of frame f (any age) still tracked in frame f + h."""
    alive = [set(f.ids.tolist()) for f in frames]
    res = {}
    for h in horizons:
        n = sum(f.ids.size for f in frames[: len(frames) - h])
        kept = sum(len(alive[k] & alive[k + h]) for k in range(len(frames) - h))
        res[h] = kept / n if n else float("nan")
    return res


def report(name: str, frames: list[TrackedFrame], wall: np.ndarray, cpu: np.ndarray) -> None:
    n = np.array([f.n_features for f in frames])
    tr = np.array([f.n_tracked for f in frames[1:]])
    new = np.array([f.n_new for f in frames[1:]])
    inl = np.array([f.ransac_inlier_ratio for f in frames[1:]])
    fb = np.array([f.n_rejected_fb for f in frames[1:]])
    lost = np.array([f.n_lost_klt for f in frames[1:]])
    rs = np.array([f.n_rejected_ransac for f in frames[1:]])
    par = np.array([f.mean_parallax_px for f in frames[1:]])
    kf = sum(f.is_keyframe for f in frames)
    statuses = {}
    for f in frames:
        statuses[f.status] = statuses.get(f.status, 0) + 1
    s = survival(frames)
    print(f"== {name}: {len(frames)} frames, statuses {statuses}, keyframes {kf}")
    print(f"features per frame      : median {np.median(n):.0f}  min {n.min()}  max {n.max()}")
    print(f"tracked from previous   : median {np.median(tr):.0f}  min {tr.min()}  mean {tr.mean():.1f}")
    print(f"new corners per frame   : median {np.median(new):.0f}  mean {new.mean():.1f}")
    print(
        "lost (KLT) / FB-rejected / RANSAC-rejected per frame: "
        f"mean {lost.mean():.1f} / {fb.mean():.1f} / {rs.mean():.1f}"
    )
    ok = inl[np.isfinite(inl)]
    if ok.size:
        print(
            f"RANSAC inlier ratio     : median {np.median(ok):.3f}  mean {ok.mean():.3f}  min {ok.min():.3f}  "
            f"(RANSAC run on {ok.size}/{inl.size} frames)"
        )
    print(f"parallax vs keyframe px : median {np.median(par):.1f}  max {par.max():.1f}")
    print("survival of new corners : " + "  ".join(f"{h} frames {v:.3f}" for h, v in s.items()))
    print("survival of all features: " + "  ".join(f"{h} frames {v:.3f}" for h, v in survival_all(frames).items()))
    print(f"time per frame wall ms  : {stats(wall)}")
    print(f"time per frame CPU ms   : {stats(cpu)}")


def read_kitti_p0(path: Path) -> np.ndarray:
    first = path.read_text().splitlines()[0].split()
    return np.array([float(v) for v in first[-12:]]).reshape(3, 4)


def kitti(args) -> int:
    d = Path(args.kitti)
    files = sorted(glob.glob(str(d / "image_0" / "*.png")))
    if not files:
        print(f"KITTI clip not found at {d} (skipping the real-image part)")
        return 0
    P0 = read_kitti_p0(d / "calib_odometry_P0_P1.txt")
    images = []
    for f in files:
        img = cv2.imread(f, cv2.IMREAD_GRAYSCALE)
        if img is None:
            print(f"{f}: unreadable PNG, skipped")
            continue
        images.append(img)
    h, w = images[0].shape
    fx, fy, cx, cy = P0[0, 0], P0[1, 1], P0[0, 2], P0[1, 2]
    if args.intrinsics:
        fx, fy, cx, cy = (float(v) for v in args.intrinsics.split(","))
    intr = CameraIntrinsics(w, h, fx, fy, cx, cy)
    print(
        f"KITTI seq 06 clip: {len(images)} images {w}x{h}, fx={intr.fx_px} fy={intr.fy_px} "
        f"cx={intr.cx_px} cy={intr.cy_px} ({'--intrinsics' if args.intrinsics else 'P0 of the clip'}; rectified)"
    )
    frames, wall, cpu = run_tracker(FeatureTracker(intr, VioConfig()), images, 103_600_000)
    report("KITTI 06 (real)", frames, wall, cpu)
    # Epipolar error against the ground-truth relative poses.
    gt_path = d / "poses_gt_cam0.txt"
    if gt_path.exists():
        T = [
            np.vstack([np.array(line.split(), float).reshape(3, 4), [0, 0, 0, 1]])
            for line in gt_path.read_text().splitlines()
            if line.strip()
        ]
        errs = []
        for k in range(1, min(len(frames), len(T))):
            a, b = frames[k - 1], frames[k]
            _, ia, ib = np.intersect1d(a.ids, b.ids, assume_unique=True, return_indices=True)
            if ia.size == 0:
                continue
            T21 = np.linalg.inv(T[k]) @ T[k - 1]  # cam(k-1) -> cam(k)
            R, t = T21[:3, :3], T21[:3, 3]
            E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
            x1 = np.column_stack([a.xy_norm[ia], np.ones(ia.size)])
            x2 = np.column_stack([b.xy_norm[ib], np.ones(ib.size)])
            lines = x1 @ E.T
            e = np.abs(np.sum(x2 * lines, axis=1)) / np.linalg.norm(lines[:, :2], axis=1)
            errs.append(e * intr.fx_px)
        e = np.concatenate(errs)
        print(
            f"epipolar error vs KITTI ground truth (px, {e.size} tracked pairs): median {np.median(e):.3f}  "
            f"p90 {np.percentile(e, 90):.3f}  p99 {np.percentile(e, 99):.3f}  "
            f"fraction > 2 px {np.mean(e > 2.0):.4f}"
        )
    return 0


def synthetic(args) -> int:
    try:
        from gvio.app.sim.render import Renderer, camera_pose_looking
        from gvio.app.sim.town import TownLayout
        from gvio.app.sim.world import World
    except ImportError as exc:  # the simulator is another part of the project
        print(f"synthetic part skipped: {exc}")
        return 0
    layout = TownLayout()
    world = World.build(layout, seed=1)
    intr = CameraIntrinsics(800, 600, 400.0, 400.0, 400.0, 300.0)
    renderer = Renderer(world, intr)
    step = args.speed / 20.0
    y = layout.street_y(1) - 3.5 / 2
    x0 = layout.street_x(0) + 5.0
    images = []
    for k in range(args.frames):
        yaw = 0.03 * math.sin(0.05 * k)
        T = camera_pose_looking([x0 + step * k, y, 1.5], yaw, 0.01 * math.sin(0.07 * k), 0.005 * math.sin(0.031 * k))
        images.append(renderer.render(T))
    print(f"\nsynthetic town: {len(images)} frames 800x600 grey at 20 Hz, {args.speed} m/s ({step:.2f} m per frame)")
    frames, wall, cpu = run_tracker(FeatureTracker(intr, VioConfig()), images, 50_000_000)
    report("synthetic town 800x600", frames, wall, cpu)
    budget = 1000.0 / 20.0 / 3.0 * 2  # 2 cores, 3x real time at 20 Hz
    print(
        f"front-end share of the per-frame budget ({budget:.1f} ms CPU over 2 cores): "
        f"{np.median(cpu) / budget * 100:.0f} % at the median"
    )
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kitti", default=str(DEFAULT_KITTI))
    ap.add_argument("--intrinsics", default="", help="fx,fy,cx,cy instead of the clip's P0")
    ap.add_argument("--frames", type=int, default=300, help="synthetic frames")
    ap.add_argument("--speed", type=float, default=10.0, help="synthetic drive speed (m/s)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--skip-synthetic", action="store_true")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    shown = {
        "max_features",
        "min_feature_distance_px",
        "klt_window_px",
        "klt_pyramid_levels",
        "fb_max_error_px",
        "ransac_threshold_px",
        "use_clahe",
        "detect_max_width_px",
    }
    print(
        f"OpenCV {cv2.__version__}, threads {cv2.getNumThreads()}, load average {os.getloadavg()[0]:.1f}, "
        f"config: {VioConfig().frontend.model_dump(include=shown)}"
    )
    rc = kitti(args)
    if not args.skip_synthetic:
        rc = rc or synthetic(args)
    return rc


if __name__ == "__main__":
    sys.exit(main())
