"""Benchmark of the simulator's renderer along a drive through the default 4x3 town.

Renders ``--frames`` frames (default 1200, i.e. 900 m at 0.75 m per frame = 15 m/s at 20 Hz)
from a camera 1.5 m up in the right-hand lane, following streets around the town (turns at
intersections, small pitch/roll), with OpenCV on ONE thread. Prints world build time, quad
count, texture memory, render time per frame (median / p90 / p99 / max), JPEG encoding time,
corners per frame, and the projected time for 6000 frames (the urban_loop scenario).

    /work/venv/bin/python benchmarks/bench_render.py [--frames N] [--colour] [--threads 1]
        [--scenario urban_loop|urban_canyon|...] [--save /tmp/frame_]
"""

from __future__ import annotations

import argparse
import math
import os
import time

import cv2
import numpy as np

from gvio.app.sim.render import Renderer, camera_pose_looking
from gvio.app.sim.town import TownLayout, Zone
from gvio.app.sim.world import World
from gvio.estimator.types import CameraIntrinsics


def drive(layout: TownLayout, n_frames: int, step_m: float = 0.75, lane_m: float = 3.5, nodes=None) -> list[np.ndarray]:
    """Camera poses along a closed loop of streets through ``nodes`` (intersection indices;
    default: interior and boundary streets), right-hand lane, rounded corners."""
    X, Y = layout.street_x, layout.street_y
    nx, ny = layout.n_blocks_x, layout.n_blocks_y
    if nodes is None:
        nodes = [(0, 0), (nx, 0), (nx, 1), (1, 1), (1, ny), (nx, ny), (nx, ny - 1), (0, ny - 1)]
        if nx < 2 or ny < 2:
            nodes = [(0, 0), (nx, 0), (nx, ny), (0, ny)]
    loop = list(nodes) + [nodes[0]]
    pts = np.array([(X(i), Y(j)) for i, j in loop], float)
    lane_m = min(lane_m, layout.street_width_m / 4)
    # Dense centre line, then a smoothing window rounds the corners (radius ~ 10 m).
    dense = []
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        n = max(2, int(np.linalg.norm(b - a) / 0.25))
        dense.append(a + (b - a) * np.linspace(0, 1, n, endpoint=False)[:, None])
    c = np.concatenate(dense)
    k = 81
    pad = np.concatenate([c[-k:], c, c[:k]])
    ker = np.ones(k) / k
    c = np.stack([np.convolve(pad[:, d], ker, mode="same")[k:-k] for d in range(2)], axis=1)
    seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    poses = []
    for f in range(n_frames):
        d = (f * step_m) % s[-1]
        i = min(int(np.searchsorted(s, d)), len(c) - 2)
        t = c[i + 1] - c[i]
        yaw = math.atan2(t[1], t[0])
        right = np.array([math.sin(yaw), -math.cos(yaw)])
        p = c[i] + right * lane_m
        pitch = 0.01 * math.sin(0.05 * f)
        roll = 0.008 * math.sin(0.031 * f)
        poses.append(camera_pose_looking([p[0], p[1], 1.5], yaw, pitch, roll))
    return poses


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1200)
    ap.add_argument("--colour", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--jpeg-quality", type=int, default=90)
    ap.add_argument("--save", default="", help="write every 100th frame as PNG with this prefix")
    ap.add_argument(
        "--scenario",
        default="",
        help="use the layout and route nodes of this simulator scenario (app/sim/scenarios.py) instead "
        "of the default 4x3 town with a blank zone and an underpass",
    )
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    nodes = None
    if args.scenario:
        from gvio.app.sim.scenarios import get_scenario

        scn = get_scenario(args.scenario)
        layout, nodes = scn.layout, list(scn.nodes)
    else:
        P = TownLayout().pitch_m
        layout = TownLayout(
            zones=(
                Zone(P + 10, -12, 2 * P - 10, 12, "blank"),
                Zone(P + 15, 2 * P - 10, 2 * P - 15, 2 * P + 10, "underpass"),
            )
        )
    t0 = time.perf_counter()
    world = World.build(layout, seed=1)
    t_build = time.perf_counter() - t0
    cam = CameraIntrinsics(800, 600, 400.0, 400.0, 400.0, 300.0)
    t0 = time.perf_counter()
    renderer = Renderer(world, cam, colour=args.colour)
    t_setup = time.perf_counter() - t0
    poses = drive(layout, args.frames, nodes=nodes)
    renderer.render(poses[0])  # warm-up
    t_render, t_jpeg, c_render, c_jpeg, n_corners, drawn = [], [], [], [], [], []
    for f, T in enumerate(poses):
        t0, c0 = time.perf_counter(), time.thread_time()
        img = renderer.render(T)
        t1, c1 = time.perf_counter(), time.thread_time()
        ok, _ = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, args.jpeg_quality])
        t2, c2 = time.perf_counter(), time.thread_time()
        t_render.append(t1 - t0)
        t_jpeg.append(t2 - t1)
        c_render.append(c1 - c0)
        c_jpeg.append(c2 - c1)
        drawn.append(renderer.stats.get("drawn", 0))
        if f % 20 == 0:
            g = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            c = cv2.goodFeaturesToTrack(g, 2000, 0.01, 10)
            n_corners.append(0 if c is None else len(c))
        if args.save and f % 100 == 0:
            cv2.imwrite(f"{args.save}{f:05d}.png", img)
    r = np.array(t_render) * 1e3
    j = np.array(t_jpeg) * 1e3
    rc = np.array(c_render) * 1e3
    jc = np.array(c_jpeg) * 1e3
    print(f"town: {args.scenario or 'default 4x3 with zones'}: {layout}")
    print(
        f"world: {world.n_quads} quads, {len(world.buildings)} buildings, {len(world.textures)} textures, "
        f"{world.texture_bytes / 1e6:.1f} MB base textures + {renderer.texture_bytes / 1e6:.1f} MB "
        f"{'BGR' if args.colour else 'grey'} mip pyramids; build {t_build:.2f} s, "
        f"renderer set-up {t_setup:.2f} s"
    )
    print(
        f"frames: {len(poses)} at {cam.width_px}x{cam.height_px} {'BGR' if args.colour else 'grey'}, "
        f"OpenCV threads {cv2.getNumThreads()}, "
        f"quads drawn per frame median {np.median(drawn):.0f} max {max(drawn)}"
    )
    for name, a in (("render wall", r), ("render CPU ", rc), ("jpeg wall  ", j), ("jpeg CPU   ", jc)):
        print(
            f"{name} ms/frame: median {np.median(a):6.2f}  p90 {np.percentile(a, 90):6.2f}  "
            f"p99 {np.percentile(a, 99):6.2f}  max {a.max():6.2f}  mean {a.mean():6.2f}"
        )
    print(
        f"(JPEG quality {args.jpeg_quality}; CPU = this thread's CPU time, unaffected by other processes "
        f"on a shared machine when OpenCV runs on one thread; load average now {os.getloadavg()[0]:.1f})"
    )
    print(
        f"corners per frame (Shi-Tomasi q0.01 d10, every 20th frame): median {np.median(n_corners):.0f}  "
        f"min {min(n_corners)}  p10 {np.percentile(n_corners, 10):.0f}"
    )
    print(
        f"projected render+jpeg for 6000 frames (urban_loop): wall {(r.mean() + j.mean()) * 6:.0f} s, "
        f"CPU {(rc.mean() + jc.mean()) * 6:.0f} s (budget 300 s for the whole scenario)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
