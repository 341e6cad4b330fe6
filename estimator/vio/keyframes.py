"""The back-end's keyframe policy (used by the initialisation window and by tracking)."""

from __future__ import annotations

import numpy as np

from gvio.estimator.config import VioConfig
from gvio.estimator.types import NS_PER_S
from gvio.estimator.vio.frontend import TrackedFrame

__all__ = ["is_keyframe", "parallax_px"]


def parallax_px(a: TrackedFrame, b: TrackedFrame, focal_px: float) -> tuple[float, int]:
    """Mean displacement (virtual-pinhole px) of the features two frames share, and how many."""
    _, ia, ib = np.intersect1d(a.ids, b.ids, assume_unique=True, return_indices=True)
    if ia.size == 0:
        return 0.0, 0
    d = np.linalg.norm(np.asarray(a.xy_norm)[ia] - np.asarray(b.xy_norm)[ib], axis=1)
    return float(np.mean(d)) * focal_px, int(ia.size)


def is_keyframe(
    config: VioConfig, tracked: TrackedFrame, last: TrackedFrame | None, min_interval_s: float = 0.0
) -> bool:
    """Parallax to the previous keyframe ``last``, few shared tracks, or time.

    ``min_interval_s`` spaces keyframes in time (the initialisation window must span
    ``initialisation.min_span_s`` to make the scale observable).
    """
    if last is None:
        return True
    cfg = config
    dt_s = (tracked.t_ns - last.t_ns) / NS_PER_S
    if dt_s < min_interval_s:
        return False
    par, n_common = parallax_px(tracked, last, cfg.frontend.virtual_focal_px)
    return (
        par >= cfg.frontend.keyframe_parallax_px
        or n_common < cfg.window.keyframe_min_common_tracks
        or dt_s >= cfg.window.max_keyframe_interval_s
    )
