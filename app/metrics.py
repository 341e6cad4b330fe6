"""Trajectory metrics with evo (APE, alignment, lengths, RMSE) for ``gvio run``, ``gvio eval`` and the viewer."""

from __future__ import annotations

import copy
import logging
import math
import os
from collections.abc import Sequence

import numpy as np

os.environ.setdefault("MPLBACKEND", "Agg")
logging.getLogger("evo").setLevel(logging.WARNING)

from evo.core import sync  # noqa: E402
from evo.core.metrics import PoseRelation  # noqa: E402
from evo.core.trajectory import Plane, PoseTrajectory3D  # noqa: E402
from evo.main_ape import ape  # noqa: E402

from gvio.estimator.geometry import quat_xyzw_from_R  # noqa: E402


def to_evo(poses: Sequence[tuple[int, np.ndarray]]) -> PoseTrajectory3D:
    """(t_ns, T) list -> evo trajectory (quaternions w, x, y, z as evo wants)."""
    t = np.array([p[0] for p in poses], dtype=float) * 1e-9
    xyz = np.array([p[1][:3, 3] for p in poses], dtype=float).reshape(-1, 3)
    q = np.array([quat_xyzw_from_R(p[1][:3, :3]) for p in poses], dtype=float).reshape(-1, 4)
    return PoseTrajectory3D(xyz, q[:, [3, 0, 1, 2]], t)


def _stats(res) -> dict[str, float]:
    s = res.stats
    return {
        "rmse_m": float(s["rmse"]),
        "mean_m": float(s["mean"]),
        "max_m": float(s["max"]),
        "median_m": float(s["median"]),
    }


def ape_metrics(
    gt: Sequence[tuple[int, np.ndarray]], est: Sequence[tuple[int, np.ndarray]], max_diff_s: float = 0.02
) -> dict | None:
    """APE (translation) without alignment: 3D and horizontal (evo's XY projection)."""
    if len(gt) < 2 or len(est) < 2:
        return None
    ref, e = sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=max_diff_s)
    if ref.num_poses < 2:
        return None
    out = _stats(ape(copy.deepcopy(ref), copy.deepcopy(e), PoseRelation.translation_part))
    h = _stats(ape(copy.deepcopy(ref), copy.deepcopy(e), PoseRelation.translation_part, project_to_plane=Plane.XY))
    out.update({f"horizontal_{k}": v for k, v in h.items()})
    out["n_poses"] = int(ref.num_poses)
    return out


def aligned_ape_metrics(
    gt: Sequence[tuple[int, np.ndarray]], est: Sequence[tuple[int, np.ndarray]], max_diff_s: float = 0.02
) -> dict | None:
    """APE after SE(3) and after Sim(3) Umeyama alignment, with the Sim(3) scale error (%)."""
    if len(gt) < 3 or len(est) < 3:
        return None
    ref, e = sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=max_diff_s)
    if ref.num_poses < 3:
        return None
    se3 = _stats(ape(copy.deepcopy(ref), copy.deepcopy(e), PoseRelation.translation_part, align=True))
    e_sim = copy.deepcopy(e)
    _, _, s = e_sim.align(ref, correct_scale=True)
    sim3 = _stats(ape(copy.deepcopy(ref), e_sim, PoseRelation.translation_part))
    return {
        "se3": se3,
        "sim3": sim3,
        "sim3_scale": float(s),
        "scale_error_pct": float(abs(1.0 - s) * 100.0),
        "n_poses": int(ref.num_poses),
    }


def path_length_m(poses: Sequence[tuple[int, np.ndarray]]) -> float:
    """Path length via evo."""
    if len(poses) < 2:
        return 0.0
    return float(to_evo(poses).path_length)


def duration_s(poses: Sequence[tuple[int, np.ndarray]]) -> float:
    if len(poses) < 2:
        return 0.0
    return (poses[-1][0] - poses[0][0]) * 1e-9


def se3_aligned_errors_m(est_p: np.ndarray, ref_p: np.ndarray) -> np.ndarray:
    """Per-point position errors (m) of ``est_p`` (N, 3) against ``ref_p`` after the least-squares
    SE(3) alignment of est to ref (Umeyama, evo); translation only for fewer than 3 points or a
    degenerate track (a standing vehicle)."""
    from evo.core.geometry import umeyama_alignment

    est_p, ref_p = np.asarray(est_p, dtype=float), np.asarray(ref_p, dtype=float)
    if len(est_p) == 0:
        return np.zeros(0)
    r, t = np.eye(3), ref_p.mean(0) - est_p.mean(0)
    if len(est_p) >= 3:
        try:
            r, t, _ = umeyama_alignment(est_p.T, ref_p.T, with_scale=False)
        except Exception:  # noqa: BLE001 - degenerate geometry: keep the translation-only fit
            r, t = np.eye(3), ref_p.mean(0) - est_p.mean(0)
    return np.linalg.norm((r @ est_p.T).T + t - ref_p, axis=1)


def rmse_m(errors_m) -> float:
    """Root mean square of position errors (m); NaN for none."""
    e = np.asarray(errors_m, dtype=float)
    return float(np.sqrt(np.mean(e**2))) if e.size else math.nan
