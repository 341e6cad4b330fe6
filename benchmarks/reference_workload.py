"""A fixed reference workload: a yardstick for speed figures taken on a shared or slow machine.

    python benchmarks/reference_workload.py [--repeats-min 9] [--repeats-max 41]

The same work every time, built from fixed inputs (no files, no randomness that is not seeded),
made of the three kinds of work the pipeline does:

* ``opencv``: the front-end's calls on a synthetic textured 800x600 image shifted by a known
  sub-pixel motion over 8 frames: Shi-Tomasi corners (``goodFeaturesToTrack``, 150, 30 px
  apart), pyramidal KLT forward and backward (21 px window, 3 levels), on one OpenCV thread;
* ``gtsam``: a fixed smoothing problem: a pose graph of 400 ``Pose3`` on a circle with seeded
  noisy odometry and 20 loop closures, fed to ISAM2 pose by pose, then solved in one batch by
  Levenberg-Marquardt (10 iterations) from the odometry's dead-reckoned initial guess;
* ``numpy``: a Python loop of small numpy operations (3x3 products, a norm, an ``exp``), the
  per-message overhead the estimator's Python code pays.

One *reference unit* is the CPU time of one pass of all three. It is repeated until its median is
stable (the median of all passes moves by less than ``tolerance`` when a batch of passes is
added); the pipeline's cost divided by it is a figure that two days of different load can share.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import asdict, dataclass, field

import cv2
import gtsam
import numpy as np

IMAGE_SIZE_PX = (600, 800)  # rows, columns: the simulated logs' camera
N_FRAMES = 8
SHIFT_PX_PER_FRAME = (1.7, 0.6)  # x, y
N_POSES = 400
N_LOOP_CLOSURES = 20
N_NUMPY_ITERATIONS = 10_000


def textured_image(seed: int = 7) -> np.ndarray:
    """An 8-bit grey image with texture at several scales (blurred seeded noise)."""
    rng = np.random.default_rng(seed)
    h, w = IMAGE_SIZE_PX
    img = np.zeros((h, w), np.float32)
    for sigma, weight in ((1.5, 0.5), (4.0, 1.0), (12.0, 1.5)):
        noise = rng.standard_normal((h, w)).astype(np.float32)
        layer = cv2.GaussianBlur(noise, (0, 0), sigma)
        img += weight * layer / (layer.std() + 1e-9)
    img = (img - img.min()) / (img.max() - img.min()) * 255.0
    return img.astype(np.uint8)


def shifted_frames(base: np.ndarray) -> list[np.ndarray]:
    """``base`` translated by a known sub-pixel shift per frame (bilinear, border reflected)."""
    frames = []
    for k in range(N_FRAMES):
        dx, dy = SHIFT_PX_PER_FRAME[0] * k, SHIFT_PX_PER_FRAME[1] * k
        m = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]], np.float32)
        frames.append(cv2.warpAffine(base, m, base.shape[::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))
    return frames


def opencv_work(frames: list[np.ndarray]) -> int:
    """Detection on every frame and forward-backward KLT between neighbours; tracked points."""
    lk = {
        "winSize": (21, 21),
        "maxLevel": 3,
        "criteria": (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01),
    }
    n_tracked = 0
    prev = frames[0]
    pts = cv2.goodFeaturesToTrack(prev, 150, 0.01, 30)
    for img in frames[1:]:
        fwd, st, _ = cv2.calcOpticalFlowPyrLK(prev, img, pts, None, **lk)
        back, st_b, _ = cv2.calcOpticalFlowPyrLK(img, prev, fwd, pts.copy(), **lk)
        ok = (st[:, 0] == 1) & (st_b[:, 0] == 1) & (np.linalg.norm((back - pts)[:, 0], axis=1) < 0.5)
        n_tracked += int(ok.sum())
        pts = cv2.goodFeaturesToTrack(img, 150, 0.01, 30)
        prev = img
    return n_tracked


def pose_graph() -> tuple[list[gtsam.NonlinearFactorGraph], list[gtsam.Values]]:
    """The fixed problem: per pose, the new factors and the new initial value (dead reckoning)."""
    rng = np.random.default_rng(11)
    step = 2.0 * np.pi / N_POSES
    radius_m = 20.0
    odom_true = gtsam.Pose3(gtsam.Rot3.Yaw(step), gtsam.Point3(radius_m * step, 0.0, 0.0))
    odom_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01, 0.01, 0.02, 0.05, 0.05, 0.02]))
    loop_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.02, 0.02, 0.04, 0.1, 0.1, 0.05]))
    graphs, values = [], []
    guess = gtsam.Pose3()
    g0 = gtsam.NonlinearFactorGraph()
    g0.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    v0 = gtsam.Values()
    v0.insert(0, guess)
    graphs.append(g0)
    values.append(v0)
    truth = [gtsam.Pose3()]
    for k in range(1, N_POSES):
        truth.append(truth[-1].compose(odom_true))
        measured = odom_true.compose(gtsam.Pose3.Expmap(rng.normal(0.0, 1.0, 6) * [0.01, 0.01, 0.02, 0.05, 0.05, 0.02]))
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.BetweenFactorPose3(k - 1, k, measured, odom_noise))
        if k >= N_POSES // 2 and k % (N_POSES // (2 * N_LOOP_CLOSURES)) == 0:
            j = k - N_POSES // 2
            g.add(gtsam.BetweenFactorPose3(j, k, truth[j].between(truth[k]), loop_noise))
        guess = guess.compose(measured)
        v = gtsam.Values()
        v.insert(k, guess)
        graphs.append(g)
        values.append(v)
    return graphs, values


def gtsam_work(graphs: list[gtsam.NonlinearFactorGraph], values: list[gtsam.Values]) -> float:
    """ISAM2 fed pose by pose, then a batch LM of the whole graph; the LM's final error."""
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    full = gtsam.NonlinearFactorGraph()
    init = gtsam.Values()
    for g, v in zip(graphs, values, strict=True):
        isam.update(g, v)
        full.push_back(g)
        init.insert(v)
    isam.calculateEstimate()
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(10)
    result = gtsam.LevenbergMarquardtOptimizer(full, init, params).optimize()
    return float(full.error(result))


def numpy_work() -> float:
    """A Python loop of small numpy operations."""
    r = np.eye(3)
    w = np.array([0.001, -0.002, 0.0015])
    acc = np.zeros(3)
    total = 0.0
    for k in range(N_NUMPY_ITERATIONS):
        wx = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
        r = r @ (np.eye(3) + wx + 0.5 * wx @ wx)
        acc += r @ np.array([0.1, 0.0, 9.81]) * 0.01
        total += float(np.linalg.norm(acc)) + float(np.exp(-1e-4 * k))
    return total


@dataclass
class ReferencePass:
    cpu_s: dict[str, float]
    wall_s: dict[str, float]


@dataclass
class ReferenceTiming:
    """Medians over ``n_passes`` passes (seconds), per part and in total (= one reference unit)."""

    n_passes: int
    cpu_s: float
    wall_s: float
    cpu_parts_s: dict[str, float]
    wall_parts_s: dict[str, float]
    cpu_iqr_rel: float  # interquartile range of the passes' CPU time over the median
    passes_cpu_s: list[float] = field(default_factory=list)

    def summary(self) -> str:
        parts = ", ".join(f"{k} {1e3 * v:.1f}" for k, v in self.cpu_parts_s.items())
        return (
            f"reference unit: {1e3 * self.cpu_s:.1f} ms CPU ({parts}), {1e3 * self.wall_s:.1f} ms wall; "
            f"median of {self.n_passes} passes, IQR {100 * self.cpu_iqr_rel:.1f} % of the median"
        )


class ReferenceWorkload:
    """Builds the fixed inputs once; :meth:`run_pass` times one pass of the three parts."""

    def __init__(self) -> None:
        self.frames = shifted_frames(textured_image())
        self.graphs, self.values = pose_graph()
        self.check: dict[str, float] = {}

    def run_pass(self) -> ReferencePass:
        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            cpu, wall = {}, {}
            for name, fn in (
                ("opencv", lambda: opencv_work(self.frames)),
                ("gtsam", lambda: gtsam_work(self.graphs, self.values)),
                ("numpy", numpy_work),
            ):
                t_wall, t_cpu = time.perf_counter(), time.process_time()
                out = fn()
                cpu[name] = time.process_time() - t_cpu
                wall[name] = time.perf_counter() - t_wall
                if name in self.check and not np.isclose(self.check[name], out, rtol=1e-9, atol=0.0):
                    raise RuntimeError(f"reference workload {name}: result changed ({self.check[name]} -> {out})")
                self.check[name] = out
        finally:
            cv2.setNumThreads(threads)
        return ReferencePass(cpu, wall)


def time_reference(
    passes: list[ReferencePass] | None = None,
    workload: ReferenceWorkload | None = None,
    repeats_min: int = 9,
    repeats_max: int = 41,
    batch: int = 4,
    tolerance: float = 0.01,
) -> tuple[ReferenceTiming, list[ReferencePass]]:
    """Adds passes to ``passes`` until the median CPU time is stable; the timing and all passes."""
    workload = workload or ReferenceWorkload()
    passes = list(passes or [])
    workload.run_pass()  # warm-up (first calls allocate, import and fill caches): not counted
    while len(passes) < repeats_min:
        passes.append(workload.run_pass())
    while len(passes) < repeats_max:
        before = statistics.median(sum(p.cpu_s.values()) for p in passes)
        for _ in range(batch):
            passes.append(workload.run_pass())
        after = statistics.median(sum(p.cpu_s.values()) for p in passes)
        if abs(after - before) <= tolerance * before:
            break
    return summarise(passes), passes


def summarise(passes: list[ReferencePass]) -> ReferenceTiming:
    cpu = [sum(p.cpu_s.values()) for p in passes]
    q1, _, q3 = statistics.quantiles(cpu, n=4) if len(cpu) > 1 else (cpu[0], 0, cpu[0])
    med = statistics.median(cpu)
    names = list(passes[0].cpu_s)
    return ReferenceTiming(
        n_passes=len(passes),
        cpu_s=med,
        wall_s=statistics.median(sum(p.wall_s.values()) for p in passes),
        cpu_parts_s={k: statistics.median(p.cpu_s[k] for p in passes) for k in names},
        wall_parts_s={k: statistics.median(p.wall_s[k] for p in passes) for k in names},
        cpu_iqr_rel=(q3 - q1) / med if med > 0 else float("nan"),
        passes_cpu_s=cpu,
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats-min", type=int, default=9)
    ap.add_argument("--repeats-max", type=int, default=41)
    ap.add_argument("--json", action="store_true", help="print the timing as JSON")
    a = ap.parse_args()
    timing, _ = time_reference(repeats_min=a.repeats_min, repeats_max=a.repeats_max)
    print(json.dumps(asdict(timing), indent=1) if a.json else timing.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
