"""Viewer performance: first render, live update rate, message size on a long log, export time.

    /work/venv/bin/python benchmarks/bench_viewer.py [--log LOG] [--skip-browser] [--hours 1]

A. First render: Debian chromium (Playwright) opens the page N times; in-page
   ``performance.now()`` from navigation start to (a) connected (no "Connecting...") and
   (b) control panel + mode badge rendered. Target: <= 3 s.
B. Live updates at 1x: a websocket client through the FastAPI proxy (as a browser) decodes
   viser's frames for 10 s of 1x replay: vehicle pose updates per second (target >= 10) and
   bytes per frame.
C. Long log: one hour of global poses (10 Hz), local poses and GNSS fixes (5 Hz) is pushed
   through the real scene at 60x while the same client measures bytes per frame in the first
   and last five minutes of log time (frozen chunks: the ratio should stay ~1).
E. The odometry cache (a log with images): warm (an entry exists: make one with ``gvio run LOG``)
   and cold (``--no-cache``: the VIO in its worker process): time for the page's session to
   open, a forward and a backward seek right after it, warm the time until the whole run is
   computed and seeks after that, then a 16x replay (vehicle pose updates/s through the
   websocket, target >= 10); cold the whole log at max speed (its real-time factor from the
   open against that of ``gvio run --no-cache`` alone on the same log, target >= 0.9x; give
   ``--run-rtf`` to reuse a figure measured in the same session instead of running it).
F. First open with the odometry cached and no stored whole run (a ~300 s log): a seek to 80 %
   right after the open, the time until the page shows it (target < 1 s); again after ``gvio run``
   on the log (which stores the viewer's whole run).
D. Export of a 300 s drive (simulated, no images, replayed through the real estimator): wall
   time of GET /api/trajectories/{name}?format=... for every trajectory and format (target < 1 s).
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

CHROMIUM = "/usr/bin/chromium"
FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def pct(xs, q):
    return float(np.percentile(np.asarray(xs, float), q)) if len(xs) else float("nan")


class Served:
    """A ViewerApp behind uvicorn on a free port, in this process."""

    def __init__(self, log: Path, speed: float = 1.0):
        import uvicorn

        from gvio.app.viewer.server import ViewerApp, free_port

        self.viewer = ViewerApp(log, speed=speed)
        self.port = free_port()
        self.server = uvicorn.Server(
            uvicorn.Config(self.viewer.app, host="127.0.0.1", port=self.port, log_level="warning")
        )
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        while not self.server.started:
            time.sleep(0.05)
        self.base = f"http://127.0.0.1:{self.port}"

    def close(self):
        self.server.should_exit = True
        self.thread.join(10)
        self.viewer.close()


def decode_frame(data: bytes) -> list[dict]:
    """viser's wire format: sizes, zstd-compressed msgpack, then raw buffers."""
    import msgspec
    import zstandard

    n_comp = int.from_bytes(data[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(
        data[16 : 16 + n_comp], max_output_size=int.from_bytes(data[:8], "little")
    )
    return msgspec.msgpack.decode(inner)["messages"]


async def record_ws(port: int, seconds: float, on_frame=None) -> list[tuple[float, int, int]]:
    """(wall time, frame bytes, vehicle pose updates in the frame) for every frame received."""
    import websockets

    out = []
    async with websockets.connect(f"ws://127.0.0.1:{port}/", subprotocols=["viser-v1.1.1"], max_size=None) as ws:
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            try:
                data = await asyncio.wait_for(ws.recv(), timeout=max(0.05, seconds - (time.monotonic() - t0)))
            except TimeoutError:
                break
            msgs = decode_frame(data)
            veh = sum(1 for m in msgs if m.get("type") == "SetPositionMessage" and m.get("name") == "/vehicle")
            out.append((time.monotonic(), len(data), veh))
            if on_frame is not None:
                on_frame(len(data))
    return out


# ------------------------------------------------------------------------------------------
def bench_first_render(log: Path, n: int) -> dict:
    from playwright.sync_api import sync_playwright

    s = Served(log)
    init = """
      window.__t = {};
      const obs = new MutationObserver(() => {
        const txt = document.body ? document.body.innerText : '';
        if (!window.__t.conn && txt.length > 0 && txt.indexOf('Connecting') < 0) window.__t.conn = performance.now();
        if (!window.__t.panel && document.querySelector('#gvio-mode-badge')
            && document.querySelector('.mantine-Slider-root'))
          window.__t.panel = performance.now();
      });
      obs.observe(document, {subtree: true, childList: true, characterData: true});
    """
    conn, panel = [], []
    try:
        with sync_playwright() as p:
            ctx = p.chromium.launch_persistent_context(
                tempfile.mkdtemp(prefix="gvio-bench-"),
                executable_path=CHROMIUM,
                headless=True,
                args=FLAGS,
                viewport={"width": 1600, "height": 1000},
            )
            ctx.add_init_script(init)
            for _ in range(n):
                page = ctx.new_page()
                page.goto(s.base + "/")
                page.wait_for_function("() => window.__t && window.__t.panel", timeout=60000, polling=100)
                t = page.evaluate("window.__t")
                conn.append(t["conn"] / 1000)
                panel.append(t["panel"] / 1000)
                page.close()
            ctx.close()
    finally:
        s.close()
    return {"connected_s": conn, "panel_s": panel}


def bench_live_updates(log: Path, seconds: float = 10.0) -> dict:
    s = Served(log, speed=1.0)
    try:
        sess = s.viewer.session
        dur = sess.data.info.duration_s
        t = 0.0
        while sess.status()["figures"]["global_poses"] == 0 and t < dur - seconds - 2:  # past initialisation
            t += 5.0
            sess.seek(t)
        sess.play()
        time.sleep(1.0)
        frames = asyncio.run(record_ws(s.port, seconds + 1.0))
        st = s.viewer.session.status()
    finally:
        s.close()
    frames = [f for f in frames if f[0] - frames[0][0] >= 1.0]  # skip the initial scene replay
    span = frames[-1][0] - frames[0][0] if len(frames) > 1 else float("nan")
    veh = sum(f[2] for f in frames)
    sizes = [f[1] for f in frames]
    per_s = [0] * (int(span) + 1)
    for f in frames:
        if f[2]:
            per_s[min(int(f[0] - frames[0][0]), len(per_s) - 1)] += f[2]
    return {
        "frames_per_s": len(frames) / span,
        "vehicle_updates_per_s": veh / span,
        "min_updates_in_a_second": min(per_s[:-1] or per_s),
        "bytes_median": pct(sizes, 50),
        "bytes_p99": pct(sizes, 99),
        "rtf": st["figures"]["real_time_factor"],
    }


def _wait(pred, timeout_s: float) -> float:
    t0 = time.perf_counter()
    while not pred():
        if time.perf_counter() - t0 > timeout_s:
            return float("nan")
        time.sleep(0.02)
    return time.perf_counter() - t0


def _timed_seek(sess, t_s: float) -> float:
    t0 = time.perf_counter()
    sess.seek(t_s, timeout=600.0)
    return time.perf_counter() - t0


def bench_cache(log: Path, warm: bool, seconds: float) -> dict:
    """Warm: seeks right after the open (the engine computing the run meanwhile) and once the
    whole run is computed, then 16x from 20 %. Cold (no entry: the VIO in its worker process):
    a seek to 80 % right after the open (it waits for the VIO), back to 20 %, then play at max to
    the end; the replay's real-time factor is the log's duration over the wall time from the open."""
    from gvio.app import odom_cache

    odom_cache.configure_viewer(no_cache=not warm, cache_dir=None)
    t0 = time.perf_counter()
    s = Served(log, speed=16.0 if warm else 1.0)
    out: dict = {"open_s": time.perf_counter() - t0}
    try:
        sess = s.viewer.session
        dur = sess.data.info.duration_s
        out["odometry"] = sess.status()["odometry"]["source"]
        out["seek_forward_s"] = _timed_seek(sess, 0.8 * dur)
        out["seek_back_s"] = _timed_seek(sess, 0.2 * dur)
        if warm:
            _wait(lambda: sess.preview.get("state") == "ready", 300.0)
            out["preview_s"] = time.perf_counter() - t0
            out["preview"] = dict(sess.preview)
            seeks = []
            for f in (0.8, 0.2, 0.95, 0.5):
                seeks.append(_timed_seek(sess, f * dur))
            out["seeks_computed_s"] = seeks
            sess.seek(0.2 * dur)
            window = min(seconds, 0.75 * dur / 16.0 - 0.5)
            out["window_s"] = window
            sess.play()
            time.sleep(0.5)
            frames = asyncio.run(record_ws(s.port, window))
            out["rtf"] = sess.status()["figures"]["real_time_factor"]
            frames = [f for f in frames if f[0] - frames[0][0] >= 0.5]  # skip the initial scene replay
            span = frames[-1][0] - frames[0][0] if len(frames) > 1 else float("nan")
            out["vehicle_updates_per_s"] = sum(f[2] for f in frames) / span
        else:
            sess.set_speed(float("inf"))
            sess.play()
            _wait(lambda: sess.status()["finished"], 3600.0)
            out["wall_s"] = time.perf_counter() - t0
            out["rtf"] = dur / out["wall_s"]
            out["worker"] = sess.status()["odometry"].get("worker")
    finally:
        s.close()
        odom_cache.configure_viewer(no_cache=False, cache_dir=None)
    return out


def bench_first_open(log: Path, cache_dir: Path, runs: int, after_run: bool) -> dict:
    """A log's first open in the viewer with its odometry cached (log odometry, or a warm entry in
    ``cache_dir``) and no stored whole run: right after the session opens, a seek to 80 %; the time
    until the page's playhead is there (the seeked pose shown), the time the seek call took, and
    when the whole run's trajectory is ready. ``after_run``: ``gvio run LOG`` first (it stores the
    viewer's whole run), the time of that run apart."""
    import shutil
    import subprocess

    from gvio.app import odom_cache

    out: dict = {
        "shown_s": [],
        "call_s": [],
        "preview_s": [],
        "open_s": [],
        "run_s": [],
        "stored": [],
        "cpu_open_s": [],
        "cpu_shown_s": [],
        "decoded": [],
    }
    for _ in range(runs):
        shutil.rmtree(cache_dir / "viewer-runs", ignore_errors=True)
        if after_run:
            with tempfile.TemporaryDirectory(prefix="gvio-bench-") as d:
                t0 = time.perf_counter()
                cmd = [sys.executable, "-m", "gvio", "run", str(log), "--cache-dir", str(cache_dir), "--out", d]
                subprocess.run([*cmd, "--no-progress"], check=True, capture_output=True)
                out["run_s"].append(time.perf_counter() - t0)
        odom_cache.configure_viewer(no_cache=False, cache_dir=str(cache_dir))
        t0, c0 = time.perf_counter(), time.process_time()
        s = Served(log)
        try:
            sess = s.viewer.session
            out["open_s"].append(time.perf_counter() - t0)
            out["cpu_open_s"].append(time.process_time() - c0)
            out["decoded"].append(bool(getattr(sess.data, "decoded_hit", False)))
            out["stored"].append(sess.engine.stored is not None)
            target = 0.8 * sess.data.info.duration_s
            t1 = time.perf_counter()
            sess.seek(target, wait=False)
            out["call_s"].append(time.perf_counter() - t1)
            _wait(lambda sess=sess, target=target: sess.status()["t_s"] >= target - 0.5, 600.0)
            out["shown_s"].append(time.perf_counter() - t1)
            out["cpu_shown_s"].append(time.process_time() - c0)
            _wait(lambda sess=sess: sess.preview.get("state") != "running", 600.0)
            ready = sess.preview.get("state") == "ready"
            out["preview_s"].append(time.perf_counter() - t0 if ready else float("nan"))
        finally:
            s.close()
            odom_cache.configure_viewer(no_cache=False, cache_dir=None)
    return out


def run_rtf(log: Path) -> float:
    """Real-time factor of ``gvio run --no-cache`` alone on ``log`` (log seconds / wall seconds)."""
    import subprocess

    with tempfile.TemporaryDirectory(prefix="gvio-bench-") as d:
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "gvio", "run", str(log), "--no-cache", "--out", d],
            check=True,
            capture_output=True,
        )
        wall = time.perf_counter() - t0
    from gvio.app.config import GvioConfig
    from gvio.app.viewer.replay import load_log

    return load_log(log, GvioConfig()).info.duration_s / wall


def bench_long_log(log: Path, hours: float, accel: float) -> dict:
    """Push `hours` of synthetic results through the live scene at `accel` x real time."""
    from gvio.app.viewer.state import GnssRecord, RunResults, mode_code
    from gvio.estimator.types import FusionMode

    s = Served(log)
    sess = s.viewer.session
    st = sess.state
    total_s = hours * 3600.0
    t0_ns = st.log.start_ns
    sizes: list[tuple[float, int]] = []  # (log time s, frame bytes)
    progress = {"log_s": 0.0}

    def on_frame(nbytes):
        sizes.append((progress["log_s"], nbytes))

    def producer():
        with st.lock:
            st.results = RunResults(generation=st.results.generation + 1)
        time.sleep(0.5)
        wall0 = time.monotonic()
        done_s = 0.0
        pose_dt, fix_dt = 0.1, 0.2
        next_fix = 0.0
        R = 200.0
        while done_s < total_s:
            target = min((time.monotonic() - wall0) * accel, total_s)
            with st.lock:
                res = st.results
                while done_s < target:
                    a = done_s / 60.0
                    p = np.array([R * np.cos(a) + done_s * 0.01, R * np.sin(a), 0.0])
                    T = np.eye(4)
                    T[:3, 3] = p
                    t_ns = t0_ns + int(done_s * 1e9)
                    mode = FusionMode.FUSED if int(done_s / 120) % 4 else FusionMode.VIO_ONLY
                    res.global_poses.append(t_ns, T, mode_code(mode))
                    res.local_poses.append(t_ns, T, 0)
                    if done_s >= next_fix:
                        res.gnss.append(GnssRecord(t_ns, p + 0.5, np.eye(3), True, False, 1.0, 2.0, 7.8, "accepted"))
                        next_fix += fix_dt
                    res.processed_t_ns = t_ns
                    done_s += pose_dt
                progress["log_s"] = done_s
            time.sleep(0.02)

    th = threading.Thread(target=producer, daemon=True)
    try:
        th.start()
        asyncio.run(record_ws(s.port, total_s / accel + 2.0, on_frame=on_frame))
        th.join(5)
        n_chunks = s.viewer.scene.global_line.n_frozen
    finally:
        s.close()
    early = [b for t, b in sizes if 10.0 < t <= 300.0]
    late = [b for t, b in sizes if t > total_s - 300.0]
    return {
        "early_median": pct(early, 50),
        "early_p99": pct(early, 99),
        "late_median": pct(late, 50),
        "late_p99": pct(late, 99),
        "frames": len(sizes),
        "frozen_chunks": n_chunks,
        "ratio_median": pct(late, 50) / pct(early, 50),
        "ratio_p99": pct(late, 99) / pct(early, 99),
    }


def bench_export(log300: Path, repeats: int = 5) -> dict:
    from fastapi.testclient import TestClient

    from gvio.app.viewer import exports
    from gvio.app.viewer.exports import FORMATS, TRAJECTORIES
    from gvio.app.viewer.server import ViewerApp

    v = ViewerApp(log300, speed=float("inf"))
    out = {}
    try:
        v.session.play()
        t0 = time.monotonic()
        while not v.session.state.results.finished:
            time.sleep(0.2)
        out["replay_wall_s"] = time.monotonic() - t0
        v.session.refuse()
        out["poses"] = v.session.status()["figures"]["global_poses"]
        out["duration_s"] = v.session.data.info.duration_s
        with TestClient(v.app) as c:
            for name in TRAJECTORIES:
                for fmt in FORMATS:
                    times, size = [], 0
                    for _ in range(repeats):
                        exports._CACHE.clear()  # measure the real work, not the export cache
                        t = time.perf_counter()
                        r = c.get(f"/api/trajectories/{name}", params={"format": fmt})
                        times.append(time.perf_counter() - t)
                        assert r.status_code == 200, (name, fmt, r.text)
                        size = len(r.content)
                    out[(name, fmt)] = (statistics.median(times), max(times), size)
    finally:
        v.close()
    return out


def main() -> int:
    from gvio.app import SAMPLE_LOG

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, default=SAMPLE_LOG, help="log for A and B (default: the bundled sample)")
    ap.add_argument("--loads", type=int, default=3, help="page loads for A")
    ap.add_argument("--hours", type=float, default=1.0, help="length of the synthetic long log for C")
    ap.add_argument("--accel", type=float, default=60.0, help="speed-up of the long-log push in C")
    ap.add_argument("--export-log", type=Path, default=None, help="a ~300 s log for D (default: simulate one)")
    ap.add_argument("--skip-browser", action="store_true")
    ap.add_argument("--sections", default="ABCD", help="which parts to run, e.g. AB or D (E: the odometry cache)")
    ap.add_argument("--cache-log", type=Path, default=None, help="log with images for E (default: --log)")
    ap.add_argument("--seconds", type=float, default=8.0, help="wall seconds of replay measured in E")
    ap.add_argument("--run-rtf", type=float, default=None, help="E: gvio run's cold real-time factor, if measured")
    ap.add_argument("--warm-only", action="store_true", help="E: only the warm part")
    ap.add_argument("--first-open-log", type=Path, default=None, help="F: a ~300 s log (default: --log)")
    ap.add_argument("--cache-dir", type=Path, default=None, help="F: the cache folder (odometry entries kept)")
    ap.add_argument("--runs", type=int, default=3, help="F: opens per case")
    ap.add_argument("--first-open-cases", default="first,after-run", help="F: first (no stored run), after-run")
    args = ap.parse_args()
    import logging

    logging.basicConfig(level=logging.WARNING)
    print(f"log: {args.log}")

    sec = args.sections.upper()
    if "A" in sec and not args.skip_browser and Path(CHROMIUM).exists():
        a = bench_first_render(args.log, args.loads)
        print(
            f"A first render ({args.loads} loads): connected median {statistics.median(a['connected_s']):.2f} s, "
            f"panel+badge median {statistics.median(a['panel_s']):.2f} s, max {max(a['panel_s']):.2f} s "
            f"(target <= 3 s) {'OK' if max(a['panel_s']) <= 3.0 else 'SLOW'}"
        )
    elif "A" in sec:
        print("A first render: skipped (no chromium or --skip-browser)")

    if "B" in sec:
        b = bench_live_updates(args.log)
        print(
            f"B live 1x: vehicle updates {b['vehicle_updates_per_s']:.1f}/s (min "
            f"{b['min_updates_in_a_second']} in any second; "
            f"target >= 10), frames {b['frames_per_s']:.1f}/s, bytes/frame median {b['bytes_median']:.0f} "
            f"p99 {b['bytes_p99']:.0f}, real-time factor {b['rtf']:.2f}"
        )
    if "C" in sec:
        c = bench_long_log(args.log, args.hours, args.accel)
        print(
            f"C long log ({args.hours:g} h at {args.accel:g}x, {c['frames']} frames, {c['frozen_chunks']} "
            f"frozen chunks): "
            f"bytes/frame first 5 min median {c['early_median']:.0f} p99 {c['early_p99']:.0f}; last 5 min median "
            f"{c['late_median']:.0f} p99 {c['late_p99']:.0f}; ratio median {c['ratio_median']:.2f} "
            f"p99 {c['ratio_p99']:.2f}"
        )
    if "E" in sec:
        log_e = args.cache_log or args.log
        w = bench_cache(log_e, warm=True, seconds=args.seconds)
        seeks = ", ".join(f"{x:.3f}" for x in w["seeks_computed_s"])
        print(
            f"E warm ({log_e.name}, odometry {w['odometry']}): open {w['open_s']:.2f} s; right after the open: "
            f"seek to 80% {w['seek_forward_s']:.2f} s, back to 20% {w['seek_back_s']:.3f} s (target < 1 s); "
            f"whole run computed {w.get('preview_s', float('nan')):.2f} s after the start; then seeks to "
            f"80/20/95/50% {seeks} s; 16x: vehicle updates {w['vehicle_updates_per_s']:.1f}/s over "
            f"{w['window_s']:.1f} s (target >= 10), real-time factor {w['rtf']:.2f}"
        )
    if "E" in sec and not args.warm_only:
        c = bench_cache(log_e, warm=False, seconds=args.seconds)
        ref = args.run_rtf if args.run_rtf is not None else run_rtf(log_e)
        print(
            f"E cold (odometry {c['odometry']}): open {c['open_s']:.2f} s, seek to 80% {c['seek_forward_s']:.2f} s "
            f"(waits for the VIO), back to 20% {c['seek_back_s']:.3f} s; the whole log at max in {c['wall_s']:.1f} s "
            f"from the start: {c['rtf']:.2f}x real time vs gvio run {ref:.2f}x: ratio {c['rtf'] / ref:.2f} "
            f"(target >= 0.9); worker {c['worker']}"
        )
    if "F" in sec:
        log_f = args.first_open_log or args.log
        cache_f = args.cache_dir or Path(tempfile.mkdtemp(prefix="gvio-bench-cache-"))
        for after_run in [c == "after-run" for c in args.first_open_cases.split(",")]:
            f = bench_first_open(log_f, cache_f, args.runs, after_run)
            med = {k: statistics.median(v) for k, v in f.items() if v and k not in ("stored", "decoded")}
            print(
                f"F first open of {log_f.name}{' after gvio run' if after_run else ''} (odometry cached, "
                f"{args.runs} runs, stored run {f['stored']}): seek to 80% right after the open: shown after "
                f"median {med['shown_s']:.2f} s (each {', '.join(f'{x:.2f}' for x in f['shown_s'])}; target < 1 s), "
                f"the call returned in {med['call_s'] * 1e3:.0f} ms; whole run drawn {med['preview_s']:.2f} s after "
                f"the open began (session open {med['open_s']:.2f} s; each "
                f"{', '.join(f'{x:.2f}' for x in f['open_s'])}); "
                f"process CPU from the open to the seek shown: median {med['cpu_shown_s']:.2f} s (of which the open "
                f"{med['cpu_open_s']:.2f} s); decoded log from the cache {f['decoded']}"
                + (f"; gvio run {med['run_s']:.2f} s" if after_run else "")
            )
    if "D" not in sec:
        return 0

    log300 = args.export_log
    tmp = None
    if log300 is None:
        from gvio.app.sim.simulate import simulate

        tmp = tempfile.TemporaryDirectory(prefix="gvio-bench-")
        log300 = Path(tmp.name) / "drive300.mcap"
        simulate("urban_loop", 1, log300, duration_s=300.0, images=False, progress=False)
    d = bench_export(log300)  # every request uncached (cache cleared before each)
    print(
        f"D export ({d['duration_s']:.0f} s log, {d['poses']} global poses; replay at max speed "
        f"{d['replay_wall_s']:.1f} s):"
    )
    worst = 0.0
    for k, v in d.items():
        if not isinstance(k, tuple):
            continue
        med, mx, size = v
        worst = max(worst, mx)
        print(f"  {k[0]:16s} {k[1]:8s} median {med * 1000:7.1f} ms  max {mx * 1000:7.1f} ms  {size / 1024:8.1f} KiB")
    print(f"D worst export {worst * 1000:.0f} ms (target < 1000 ms) {'OK' if worst < 1.0 else 'SLOW'}")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
