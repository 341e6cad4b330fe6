"""The VIO in a worker process for ``gvio run --vio-worker``: pipelined with the global fusion.

The worker reads the log (images included), runs the VIO and streams each camera frame's output
with its position in the measurement sequence (how many IMU samples, fixes and ground-truth
poses came before it); it also writes the odometry cache entry. The main process reads the
non-image measurements itself and runs the global estimator, feeding each streamed output at its
position, as ``Pipeline.feed`` would have: the results are those of the in-process run, and the
wall time approaches the slower of the two stages instead of their sum. A worker that dies is
reported with its exit code, never waited for forever.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from gvio.app.errors import UserError
from gvio.app.odom_cache import (
    CACHED_KINDS,
    OdomCache,
    Recording,
    _fortran,
    _ReplayVio,
)
from gvio.estimator.types import CameraFrame, GroundTruthPose, ImuSample
from gvio.estimator.vio.records import VioOutput

log = logging.getLogger(__name__)

BATCH_FRAMES = 10
POLL_S = 0.5


def _as_replayed(res) -> VioOutput | None:
    """A picklable copy of a VIO output (numpy keeps each array's memory layout through pickle)."""
    if res is None:
        return None
    T = np.asarray(res.T_odom_body)
    return VioOutput(
        int(res.t_ns),
        str(getattr(res.status, "value", res.status)),
        int(res.segment_id),
        np.asfortranarray(T) if _fortran(T) else T.copy(),
        np.array(res.v_odom_mps, dtype=np.float64),
        np.array(getattr(res, "bias_gyro_radps", np.zeros(3)), dtype=np.float64),
        np.array(getattr(res, "bias_accel_mps2", np.zeros(3)), dtype=np.float64),
        None if res.cov_pose is None else np.array(res.cov_pose, order="K"),
        bool(res.failed),
        bool(getattr(res, "is_keyframe", False)),
        str(getattr(res, "detail", "") or ""),
        str(getattr(res, "frontend_status", "") or ""),
        np.asarray(getattr(res, "track_ids", np.zeros(0)), dtype=np.int64).copy(),
        np.asarray(getattr(res, "track_uv_px", np.zeros((0, 2))), dtype=np.float64).reshape(-1, 2).copy(),
        np.asarray(getattr(res, "track_ages", np.zeros(0)), dtype=np.int64).copy(),
        int(getattr(res, "n_tracked_landmarks", 0) or 0),
    )


class _Vio:
    """Holds the VIO for the worker's Recording (``Recording`` wraps ``pipe.vio``)."""

    def __init__(self, vio) -> None:
        self.vio = vio


def _put(q, item, parent_pid: int) -> None:
    """``q.put`` that gives up when the process that reads the queue is gone (never an orphan
    blocked on a full queue, nor one running the VIO for nobody)."""
    while True:
        try:
            q.put(item, timeout=POLL_S)
            return
        except queue.Full:
            pass
        if os.getppid() != parent_pid:
            raise SystemExit(0)


def _work(log_path: str, cfg_json: str, cache_dir: str | None, key: str | None, meta: dict, q, skip: int = 0) -> None:
    """The worker's body: ``skip`` frames already delivered by a worker before it are computed
    again (the VIO cannot start mid-log) but not sent. It stops when its parent is gone."""
    parent = os.getppid()
    from gvio.app.config import GvioConfig
    from gvio.app.logio.reader import ReaderSettings, open_log
    from gvio.estimator.pipeline import _make_vio

    cfg = GvioConfig.model_validate_json(cfg_json)
    reader = open_log(log_path, cfg.topics, ReaderSettings.from_config(cfg))
    holder = _Vio(_make_vio(cfg, reader.calibration))
    cache = OdomCache(cache_dir)
    rec = Recording(cache, key or "", reader, cfg, holder, meta) if key else None
    vio = holder.vio
    stream = rec.measurements(CACHED_KINDS) if rec else reader.measurements(CACHED_KINDS)
    pos, batch, n_frames = 0, [], 0
    for m in stream:
        if isinstance(m, CameraFrame):
            out = _as_replayed(vio.feed_camera(m))
            n_frames += 1
            if os.getppid() != parent:
                return
            if n_frames <= skip:
                continue
            batch.append((pos, m.t_ns, out))
            if len(batch) >= BATCH_FRAMES:
                _put(q, batch, parent)
                batch = []
            continue
        if isinstance(m, ImuSample):
            vio.feed_imu(m)
        pos += 1
    image_topics = {cfg.topics.image_compressed, cfg.topics.image_raw}
    problems = [[t, r, int(n)] for (t, r), n in reader.problems.items() if t in image_topics]
    _put(q, batch, parent)
    _put(q, ("done", problems), parent)
    if rec is not None:
        path = rec.close()
        _put(q, ("cache", None if path is None else str(path), cache.warning), parent)


class WorkerSession:
    """``gvio run``'s side: non-image measurements read here, the VIO's outputs streamed in."""

    hit = False

    def __init__(self, log_path: Path, cfg, reader, pipe, cache_dir: str | None, key: str | None, meta: dict) -> None:
        self.reader = reader
        self._vio = _StreamVio()
        pipe.vio = self._vio
        ctx = mp.get_context("spawn")  # no fork of a process holding OpenCV / gtsam threads
        self._q = ctx.Queue(maxsize=64)
        self._proc = ctx.Process(
            target=_work,
            args=(str(log_path), cfg.model_dump_json(), cache_dir, key, meta, self._q),
            name="gvio-vio-worker",
            daemon=False,
        )
        self._proc.start()
        self._frames_seen = 0

    def _frames(self) -> Iterator[tuple[int, int, VioOutput | None]]:
        while True:
            try:
                item = self._q.get(timeout=POLL_S)
            except queue.Empty:
                if not self._proc.is_alive():
                    raise UserError(
                        f"the VIO worker process died (exit code {self._proc.exitcode}) after "
                        f"{self._frames_seen} frames; run without --vio-worker to see its error"
                    ) from None
                continue
            if isinstance(item, tuple) and item[0] == "done":
                for t, r, n in item[1]:
                    self.reader.problems[(t, r)] += int(n)
                return
            for f in item:
                self._frames_seen += 1
                yield f

    def measurements(self, kinds: Iterable[str]) -> Iterator:
        if set(kinds) != set(CACHED_KINDS):
            raise UserError(f"--vio-worker: measurement kinds {sorted(kinds)} not supported")
        empty = np.zeros((0, 0), np.uint8)
        frames = self._frames()
        nxt = next(frames, None)
        for i, m in enumerate(self.reader.measurements([k for k in CACHED_KINDS if k != "image"])):
            while nxt is not None and nxt[0] == i:
                self._vio.push(nxt[1], nxt[2])
                yield CameraFrame(nxt[1], empty)
                nxt = next(frames, None)
            yield m
        while nxt is not None:
            self._vio.push(nxt[1], nxt[2])
            yield CameraFrame(nxt[1], empty)
            nxt = next(frames, None)

    def close(self) -> None:
        """Wait for the worker (it writes the cache entry after streaming the last frame)."""
        self._proc.join()
        if self._proc.exitcode not in (0, None):
            log.warning("the VIO worker exited with code %s while writing the cache entry", self._proc.exitcode)


class _StreamVio(_ReplayVio):
    """The VIO's stand-in: the streamed output of each frame, in order."""

    def __init__(self) -> None:
        super().__init__([], np.zeros(0, np.int64))
        self._pending: list[tuple[int, VioOutput | None]] = []

    def push(self, t_ns: int, out: VioOutput | None) -> None:
        self._pending.append((t_ns, out))

    def feed_camera(self, frame):
        t_ns, out = self._pending.pop(0)
        if t_ns != frame.t_ns:
            raise RuntimeError(f"VIO worker stream out of step at the frame t_ns={frame.t_ns}")
        return out


class _Wait:
    """Yielded by a viewer stream when the worker has not delivered the next frame yet."""

    def __repr__(self) -> str:
        return "WAIT"


WAIT = _Wait()
MAX_RESTARTS = 3


class ViewerFeed:
    """``gvio serve``'s VIO in a worker process, for one log: the worker runs ahead of the
    replay and streams each frame's output; this side decodes the non-image measurements once,
    keeps every output it received, and gives each run of the global fusion (the first one,
    and each re-run after a threshold or outage change) the same measurement sequence as the
    in-process VIO would (``stream``). It never blocks: where the worker has not got to yet the
    stream yields ``WAIT``. A worker that dies is reported (``status``) and replaced by a new one
    from the start of the log whose outputs up to where the dead one got are not sent again
    (the VIO is deterministic); after ``MAX_RESTARTS`` deaths the replay stops there.
    The worker also writes the odometry cache entry (``key``), so the next open is warm.
    """

    def __init__(self, log_path: Path, cfg, reader, cache_dir: str | None, key: str | None, meta: dict) -> None:
        self.log_path, self.cfg, self.reader = Path(log_path), cfg, reader
        self.cache_dir, self.key, self.meta = cache_dir, key, meta
        self.frames: list[tuple[int, int, VioOutput | None]] = []  # (position, t_ns, output)
        self.others: list = []  # the non-image measurements in log order (ground truth included)
        self._others_it = reader.measurements([k for k in CACHED_KINDS if k != "image"])
        self._others_done = False
        self.done = False  # the worker streamed its last frame
        self.state = "starting"  # starting, running, done, restarting, failed
        self.restarts = 0
        self.events: list[str] = []  # deaths and restarts, for the user
        self.cache_note = ""  # what became of the cache entry
        self._ctx = mp.get_context("spawn")  # no fork of a process holding OpenCV / gtsam threads
        self._proc = None
        self._q = None
        self._start(skip=0)

    # ---- the worker ----------------------------------------------------------------------
    def _start(self, skip: int) -> None:
        self._q = self._ctx.Queue(maxsize=64)
        self._proc = self._ctx.Process(
            target=_work,
            args=(str(self.log_path), self.cfg.model_dump_json(), self.cache_dir, self.key, self.meta, self._q, skip),
            name="gvio-vio-worker",
            daemon=True,
        )
        self._proc.start()
        self.state = "starting" if skip == 0 else "restarting"

    @property
    def alive(self) -> bool:
        """A worker process is there (streaming, or writing the cache entry)."""
        return self._proc is not None

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def t_s(self, t_ns: int | None) -> float:
        first = self.others[0].t_ns if self.others else t_ns
        return 0.0 if t_ns is None or first is None else (t_ns - first) / 1e9

    def poll(self) -> None:
        """Take what the worker sent; notice a worker that died."""
        if self._proc is None:
            return
        while True:
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                break
            except (EOFError, OSError):
                break
            if isinstance(item, tuple) and item[0] == "done":
                for t, r, n in item[1]:
                    self.reader.problems[(t, r)] += int(n)
                self.done = True
                self.state = "done"
            elif isinstance(item, tuple) and item[0] == "cache":
                self.cache_note = (
                    f"odometry cache entry written: {Path(item[1]).name}" if item[1] else (item[2] or "not cached")
                )
            else:
                if item and self.state in ("starting", "restarting"):
                    self.state = "running"
                self.frames.extend(item)
        if self._proc.is_alive():
            return
        code = self._proc.exitcode
        self._proc.join()
        self._proc = None
        if self.done:
            if code not in (0, None) and not self.cache_note:
                self.cache_note = f"the VIO worker exited with code {code} while writing the cache entry: not cached"
            return
        got = self.frames[-1][1] if self.frames else None
        what = (
            f"the VIO worker process died (exit code {code}) after {len(self.frames)} frames "
            f"({self.t_s(got):.1f} s of log)"
        )
        if self.restarts >= MAX_RESTARTS:
            self.state = "failed"
            self.events.append(f"{what}; it died {self.restarts + 1} times: the replay stops there")
            log.error("viewer: %s", self.events[-1])
            return
        self.restarts += 1
        self.events.append(f"{what}; restarted from the start of the log ({self.restarts} of {MAX_RESTARTS})")
        log.warning("viewer: %s", self.events[-1])
        self._start(skip=len(self.frames))

    def status(self) -> dict:
        last = self.frames[-1][1] if self.frames else None
        return {
            "state": self.state,
            "pid": self.pid,
            "frames": len(self.frames),
            "ahead_to_ns": last,
            "restarts": self.restarts,
            "message": self.events[-1] if self.events else "",
            "cache": self.cache_note,
        }

    def close(self) -> None:
        """Stop the worker (a replay switched to another log, or the server stops)."""
        p, self._proc = self._proc, None
        if p is not None and self.done:  # it streamed everything and is writing the cache entry
            p.join(30)
        if p is not None and p.is_alive():
            p.terminate()
            p.join(5)
            if p.is_alive():
                p.kill()
                p.join(5)
        if self._q is not None:
            self._q.close()
            self._q.cancel_join_thread()

    # ---- one run's measurements ----------------------------------------------------------
    def _other(self, i: int):
        """The i-th non-image measurement (decoded here on first use), None past the end."""
        while i >= len(self.others) and not self._others_done:
            for _ in range(256):
                m = next(self._others_it, None)
                if m is None:
                    self._others_done = True
                    break
                self.others.append(m)
        return self.others[i] if i < len(self.others) else None

    def stream(self) -> tuple[Iterator, _StreamVio]:
        """A fresh run's measurement stream (no ground truth, an empty image at each frame) and
        the VIO stand-in that gives the pipeline each frame's output."""
        vio = _StreamVio()
        return self._stream(vio), vio

    def _stream(self, vio: _StreamVio) -> Iterator:
        empty = np.zeros((0, 0), np.uint8)
        i = j = 0
        while True:
            m = self._other(i)
            while True:  # the frames that came before the i-th measurement
                while j < len(self.frames) and self.frames[j][0] <= i:
                    _, t_ns, out = self.frames[j]
                    vio.push(t_ns, out)
                    yield CameraFrame(t_ns, empty)
                    j += 1
                if self.done or (j < len(self.frames) and self.frames[j][0] > i):
                    break
                if self.state == "failed":
                    return
                yield WAIT
                self.poll()
            if m is None:
                return
            i += 1
            if not isinstance(m, GroundTruthPose):
                yield m
