"""Benchmark of ``gvio info`` (app.info.inspect_log) on a 300 s log with images.

Writes a synthetic 300 s log (IMU and ground truth at 100 Hz, 800x600 JPEG and odometry at
20 Hz, GNSS at 10 Hz with a 20 s outage) unless a log is given, then times ``inspect_log``
(images not decoded) a few times and prints the median and the worst run, plus the time with
``--check-images`` once.

usage: python benchmarks/bench_info.py [LOG] [--runs N]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from gvio.app.info import inspect_log
from gvio.app.logio.writer import LogWriter
from gvio.estimator.types import CameraIntrinsics, GnssFix, GroundTruthPose, ImuSample, OdometrySample


def make_log(path: Path, duration_s: float = 300.0) -> None:
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 255, (600, 800), dtype=np.uint8), (5, 5), 0)
    jpgs = [
        cv2.imencode(".jpg", np.roll(img, 7 * i, axis=1), [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()
        for i in range(10)
    ]
    n = int(duration_s * 100)
    with LogWriter(path) as w:
        w.add_metadata({"enu_origin_lat_deg": 48.0, "enu_origin_lon_deg": 11.0, "enu_origin_alt_m": 500.0})
        w.write_tf_static(0, np.eye(4), np.array([0.1, 0.0, 1.0]))
        w.write_camera_info(0, CameraIntrinsics(800, 600, 400.0, 400.0, 400.0, 300.0))
        for i in range(n):
            t = 1_000_000_000 + i * 10_000_000
            w.write_imu(ImuSample(t, np.zeros(3), np.array([0.0, 0.0, 9.81])))
            w.write_ground_truth(GroundTruthPose(t, np.eye(4)))
            if i % 5 == 0:
                w.write_image_jpeg(t, jpgs[i % 10])
                w.write_odom(OdometrySample(t, np.eye(4), 0))
            if i % 10 == 0 and not (10000 <= i < 12000):
                w.write_gnss(GnssFix(t, 48.0, 11.0, 500.0, np.eye(3)))


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("log", nargs="?")
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        path = Path(a.log) if a.log else Path(d) / "bench300.mcap"
        if not a.log:
            t = time.perf_counter()
            make_log(path)
            print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - t:.1f} s")
        times, cpu = [], []
        for _ in range(a.runs):
            t, c = time.perf_counter(), time.process_time()
            info = inspect_log(path)
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        n_img = sum(t.count for t in info.topics if "image" in t.topic)
        print(f"log {info.duration_s:.0f} s, {info.readable_messages} messages ({n_img} images)")
        print(
            f"inspect_log: median {statistics.median(times):.2f} s wall, {statistics.median(cpu):.2f} s CPU; "
            f"worst {max(times):.2f} s wall ({a.runs} runs)"
        )
        t = time.perf_counter()
        inspect_log(path, check_images=True)
        print(f"inspect_log --check-images (every JPEG decoded): {time.perf_counter() - t:.2f} s wall")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
