"""The viewer's whole run, recorded by ``gvio run``: so that ``gvio serve`` on the same log with the
same configuration opens with the run stored (``runstore``) and a seek anywhere is at once.

``gvio run`` computes the global run with the same pipeline, measurements and configuration the
viewer opens with; ``ViewerRun.begin`` gives it the viewer's recorder (``ViewerRecorder``: the
results with the measurement each came after, as the viewer's engine records them) when its
effective configuration is the one the viewer would run (the viewer's key), and ``store`` writes
the run under the viewer's key at the end. The ground truth and the fixes' positions, which the
viewer knows before the run, are taken from the stream and placed at the end, the same way.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from pathlib import Path

import numpy as np

from gvio.app.odometry_sources import effective_config
from gvio.app.viewer import runstore
from gvio.app.viewer.replay import GroundTruthTrack, ViewerRecorder
from gvio.app.viewer.state import ComputedRun, GatingParams
from gvio.estimator.geometry import reexpress_enu
from gvio.estimator.run import Recorder

log = logging.getLogger(__name__)


def viewer_config_json(config, odom_source: str, metadata: dict) -> str:
    """The effective configuration the viewer runs a log with when opened with ``config`` (its
    thresholds through the sliders' ranges, then ``effective_config``), as the key holds it."""
    p0 = GatingParams.from_config(config.global_fusion)
    cfg = config.model_copy(update={"global_fusion": p0.apply_to(config.global_fusion)}, deep=True)
    return effective_config(cfg, odom_source, metadata).model_dump_json()


class ViewerRun:
    """The viewer's recording of one ``gvio run`` and where it is stored."""

    def __init__(self, path: Path, recorder: ViewerRecorder) -> None:
        self.path = path
        self.recorder = recorder

    @classmethod
    def begin(cls, args, config, effective, reader, odom_source: str, pipeline) -> ViewerRun | None:
        """The recorder for the run (None: ``--no-cache``, a configuration the viewer would not
        open with, a log that cannot be hashed, or its run stored already). ``config``: the run's configuration before
        ``effective_config``; ``effective``: the one it runs with."""
        cache_dir = getattr(args, "cache_dir", None)
        folder = runstore.runs_dir(cache_dir, no_cache=bool(getattr(args, "no_cache", False)))
        if folder is None:
            return None
        config_json = viewer_config_json(config, odom_source, reader.metadata)
        if config_json != effective.model_dump_json():
            log.info("viewer run: the run's configuration is not one the viewer opens with: not stored")
            return None
        key = runstore.run_key(list(reader.files), config_json, cache_dir)
        if key is None:
            return None
        path = folder / f"{key}.npz"
        if path.is_file():  # stored by an earlier run of the same log, configuration and code
            with contextlib.suppress(OSError):
                os.utime(path)  # most recently used (the folder keeps the newest MAX_RUNS)
            log.info("viewer run already stored: %s", path)
            return None
        recorder = _RunRecorder(_NoLock(), pipeline, ComputedRun(), reader.enu_origin)
        return cls(path, recorder)

    def store(self, result, odometry_session=None) -> Path | None:
        """Finish the recording with the run's result and write it; None when the folder cannot
        take it (a warning, unless the run's odometry cache session already warned about the
        folder: one message for one folder; the run's own outputs are unaffected)."""
        t0 = time.perf_counter()
        rec = self.recorder
        if rec.failed is not None:
            log.warning("viewer run not stored (its recording failed: %s): gvio serve will compute it", rec.failed)
            return None
        comp = rec.computed
        comp.finished = True
        rec.fill_fix_positions()
        if result.ground_truth:
            t = np.array([g[0] for g in result.ground_truth], dtype=np.int64)
            p = np.array([g[1][:3, 3] for g in result.ground_truth])
            comp.settle_errors(GroundTruthTrack.from_arrays(t, p))
        else:
            comp.errors_done = comp.results.global_poses.n
        smoothed = result.smoothed
        if result.enu_origin_lla is not None and rec.log_origin is not None:
            smoothed = reexpress_enu(smoothed, result.enu_origin_lla, rec.log_origin)
        try:
            runstore.save(self.path, comp, list(rec.local), smoothed)
        except OSError as e:
            warned = getattr(getattr(odometry_session, "cache", None), "warning", None)
            log.log(
                logging.INFO if warned else logging.WARNING,
                "viewer run not stored in %s (%s): gvio serve will compute it",
                self.path.parent,
                e.strerror or e,
            )
            return None
        log.info("viewer run stored: %s (%.2f s)", self.path, time.perf_counter() - t0)
        return self.path


class _RunRecorder(ViewerRecorder):
    """The viewer's recorder in ``gvio run``: a failure of the viewer's part stops it and leaves
    the run's own recording (``Recorder``, which ``ViewerRecorder.add`` does first) going on."""

    failed: str | None = None

    def add(self, m, step) -> None:
        if self.failed is not None:
            Recorder.add(self, m, step)
            return
        try:
            super().add(m, step)
        except Exception as e:  # noqa: BLE001 - the stored run is an optimisation; the run goes on
            self.failed = f"{type(e).__name__}: {e}"


class _NoLock:
    """The recorder's lock in ``gvio run``: one thread."""

    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc) -> None:
        return None
