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
from gvio.estimator.types import CameraFrame, ImuSample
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


def _work(log_path: str, cfg_json: str, cache_dir: str | None, key: str | None, meta: dict, q) -> None:
    from gvio.app.config import GvioConfig
    from gvio.app.logio.reader import ReaderSettings, open_log
    from gvio.estimator.pipeline import _make_vio

    cfg = GvioConfig.model_validate_json(cfg_json)
    reader = open_log(log_path, cfg.topics, ReaderSettings.from_config(cfg))
    holder = _Vio(_make_vio(cfg, reader.calibration))
    rec = Recording(OdomCache(cache_dir), key or "", reader, cfg, holder, meta) if key else None
    vio = holder.vio
    stream = rec.measurements(CACHED_KINDS) if rec else reader.measurements(CACHED_KINDS)
    pos, batch = 0, []
    for m in stream:
        if isinstance(m, CameraFrame):
            batch.append((pos, m.t_ns, _as_replayed(vio.feed_camera(m))))
            if len(batch) >= BATCH_FRAMES:
                q.put(batch)
                batch = []
            continue
        if isinstance(m, ImuSample):
            vio.feed_imu(m)
        pos += 1
    image_topics = {cfg.topics.image_compressed, cfg.topics.image_raw}
    problems = [[t, r, int(n)] for (t, r), n in reader.problems.items() if t in image_topics]
    q.put(batch)
    q.put(("done", problems))
    if rec is not None:
        rec.close()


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
