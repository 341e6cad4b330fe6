"""Up-to-scale visual structure from motion over the initialisation window (paper 3.2.2).

VINS-Mono's ``GlobalSFM`` order, on OpenCV and gtsam:

1. pick the reference frame ``l``: the oldest keyframe that shares enough features with the
   newest one and whose mean parallax to it exceeds ``min_parallax_px`` (virtual pinhole);
2. relative pose ``l -> newest`` from the essential matrix (``cv2.findEssentialMat``, RANSAC
   on normalised coordinates) and ``cv2.recoverPose``; the baseline is set to 1;
3. triangulate (``cv2.triangulatePoints``) the features of ``l`` and the newest frame;
4. every other keyframe by PnP (``cv2.solvePnPRansac`` + iterative refinement) on the
   triangulated points, each new pose triangulating the features it adds (multi-view DLT
   over all posed frames that see a feature);
5. a small bundle adjustment in gtsam (Levenberg-Marquardt, ``GenericProjectionFactorCal3_S2``
   in normalised coordinates under a Huber kernel; gauge: frame ``l`` fixed and the newest
   frame's distance from ``l`` held by a tight range factor).

Poses are returned in the frame of the first keyframe ``c0``: ``R_c0_cam[k]`` and the camera
centres ``p_c0_cam[k]`` (scale arbitrary).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import gtsam
import numpy as np

log = logging.getLogger(__name__)

__all__ = ["SfmFrame", "SfmResult", "reconstruct", "relative_pose", "triangulate_multiview"]


@dataclass(frozen=True)
class SfmFrame:
    """Observations of one keyframe: track ids (N,) and undistorted normalised coords (N, 2)."""

    ids: np.ndarray
    xy_norm: np.ndarray

    def as_dict(self) -> dict[int, np.ndarray]:
        return {int(i): self.xy_norm[k] for k, i in enumerate(self.ids)}


@dataclass
class SfmResult:
    """Reconstruction of the window (camera poses in the first keyframe's frame, up to scale)."""

    success: bool
    reason: str
    R_c0_cam: list[np.ndarray] = field(default_factory=list)
    p_c0_cam: list[np.ndarray] = field(default_factory=list)
    points_c0: dict[int, np.ndarray] = field(default_factory=dict)
    reference_index: int = -1
    reprojection_rms_px: float = float("nan")
    time_ms: float = 0.0


def relative_pose(
    xy_a: np.ndarray, xy_b: np.ndarray, threshold_norm: float, min_inliers: int = 15
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Rotation and unit translation of frame ``b`` seen from ``a`` (``X_b = R X_a + t``).

    Inputs are matched normalised coordinates (N, 2). Returns (R_b_a, t_b_a, inlier mask) or
    None when the essential matrix cannot be found or too few points pass the cheirality test.
    """
    if xy_a.shape[0] < max(8, min_inliers):
        return None
    a = np.ascontiguousarray(xy_a, dtype=np.float64)
    b = np.ascontiguousarray(xy_b, dtype=np.float64)
    E, mask = cv2.findEssentialMat(a, b, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=threshold_norm)
    if E is None or E.shape != (3, 3):
        return None
    n_in, R, t, mask2 = cv2.recoverPose(E, a, b, np.eye(3), mask=mask.copy())
    if n_in < min_inliers:
        return None
    return R, t.reshape(3), mask2.reshape(-1) > 0


def triangulate_multiview(T_cam_c0: Sequence[np.ndarray], xy: Sequence[np.ndarray]) -> np.ndarray:
    """Linear (DLT) triangulation of one point from >= 2 views.

    ``T_cam_c0[k]`` are 3x4 (or 4x4) projection matrices in normalised coordinates, ``xy[k]``
    the observations. Returns the point in ``c0``.
    """
    A = np.zeros((2 * len(xy), 4))
    for k, (P, m) in enumerate(zip(T_cam_c0, xy)):
        P = P[:3]
        A[2 * k] = m[0] * P[2] - P[0]
        A[2 * k + 1] = m[1] * P[2] - P[1]
    _, _, vt = np.linalg.svd(A)
    X = vt[-1]
    return X[:3] / X[3] if abs(X[3]) > 1e-12 else np.full(3, np.nan)


def _proj(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """3x4 [R_cam_c0 | t] from camera rotation R_c0_cam and centre p_c0_cam."""
    Rt = R.T
    return np.hstack([Rt, (-Rt @ p).reshape(3, 1)])


def _good_point(X: np.ndarray, poses: list[tuple[np.ndarray, np.ndarray, np.ndarray]], max_err: float) -> bool:
    """Positive depth and small reprojection error (normalised units) in every view."""
    if not np.all(np.isfinite(X)):
        return False
    for R, p, m in poses:
        Xc = R.T @ (X - p)
        if Xc[2] <= 1e-3:
            return False
        e = Xc[:2] / Xc[2] - m
        if float(e @ e) > max_err * max_err:
            return False
    return True


def reconstruct(
    frames: Sequence[SfmFrame],
    focal_px: float,
    min_parallax_px: float = 20.0,
    min_correspondences: int = 20,
    ransac_threshold_px: float = 1.0,
    max_reprojection_px: float = 3.0,
    ba_iterations: int = 10,
    relative_rotations: Sequence[np.ndarray] | None = None,
    rotation_sigma_rad: float = 2e-3,
    max_ba_points: int = 80,
    ba_lambda_initial: float = 100.0,
) -> SfmResult:
    """Reconstruct the window (see module docstring). ``focal_px`` converts px thresholds.

    ``relative_rotations[k]`` (optional) is ``R_cam_k_cam_k+1`` predicted by the gyroscope
    (preintegrated rotation seen through the camera extrinsics); when given, the bundle
    adjustment adds a rotation factor per consecutive pair with sigma ``rotation_sigma_rad``.
    This removes the rotation/translation ambiguity of forward motion, which otherwise leaves
    centimetre-level lateral errors that spoil the scale found by the alignment.
    """
    t_start = time.perf_counter()
    n = len(frames)

    def fail(why: str) -> SfmResult:
        return SfmResult(False, why, time_ms=(time.perf_counter() - t_start) * 1e3)

    if n < 3:
        return fail(f"need >= 3 keyframes, got {n}")
    obs = [f.as_dict() for f in frames]
    last = obs[-1]
    thr = ransac_threshold_px / focal_px
    max_err = max_reprojection_px / focal_px

    # 1-2. Reference frame and relative pose.
    ref = None
    for l in range(n - 1):
        common = sorted(set(obs[l]) & set(last))
        if len(common) < min_correspondences:
            continue
        a = np.array([obs[l][i] for i in common])
        b = np.array([last[i] for i in common])
        parallax = float(np.mean(np.linalg.norm(a - b, axis=1))) * focal_px
        if parallax < min_parallax_px:
            continue
        rel = relative_pose(a, b, thr, min_inliers=min_correspondences)
        if rel is None:
            continue
        ref = (l, rel)
        break
    if ref is None:
        return fail("no keyframe with enough parallax and correspondences to the newest")
    l, (R_n_l, t_n_l, _) = ref
    # Work in frame l: camera l at identity; newest camera centre p = -R^T t.
    # The keyframes posed so far: index -> R_l_cam, p_l_cam.
    R_w: dict[int, np.ndarray] = {l: np.eye(3), n - 1: R_n_l.T}
    p_w: dict[int, np.ndarray] = {l: np.zeros(3), n - 1: -R_n_l.T @ t_n_l}
    points: dict[int, np.ndarray] = {}

    # Dense observation table over the union of track ids (vectorised triangulation).
    all_ids = sorted(set().union(*[set(o) for o in obs]))
    row = {i: r for r, i in enumerate(all_ids)}
    OBS = np.zeros((len(all_ids), n, 2))
    MASK = np.zeros((len(all_ids), n), dtype=bool)
    for k, f in enumerate(frames):
        r = np.fromiter((row[int(i)] for i in f.ids), dtype=np.int64, count=len(f.ids))
        OBS[r, k] = f.xy_norm
        MASK[r, k] = True
    done = np.zeros(len(all_ids), dtype=bool)

    def triangulate_new(posed: list[int]) -> None:
        posed = sorted(posed)
        m = MASK[:, posed]
        cand = np.nonzero(~done & (m.sum(axis=1) >= 2))[0]
        if cand.size == 0:
            return
        P = np.array([_proj(R_w[k], p_w[k]) for k in posed])  # (v, 3, 4)
        C = np.array([p_w[k] for k in posed])
        xy = OBS[cand][:, posed]  # (c, v, 2)
        mm = m[cand].astype(float)[:, :, None]  # (c, v, 1)
        A1 = (xy[:, :, 0:1] * P[None, :, 2, :] - P[None, :, 0, :]) * mm
        A2 = (xy[:, :, 1:2] * P[None, :, 2, :] - P[None, :, 1, :]) * mm
        A = np.concatenate([A1, A2], axis=1)  # (c, 2v, 4); rows of unseen views are zero
        _, _, vt = np.linalg.svd(A)
        h = vt[:, -1, :]
        ok = np.abs(h[:, 3]) > 1e-12
        X = h[:, :3] / np.where(ok, h[:, 3], 1.0)[:, None]
        # Depth and reprojection in every observing view.
        Xc = np.einsum("vij,cj->cvi", P[:, :, :3], X) + P[None, :, :, 3]
        z = Xc[:, :, 2]
        seen = m[cand]
        zpos = np.where(seen, z > 1e-3, True).all(axis=1)
        err = Xc[:, :, :2] / np.where(np.abs(z) > 1e-9, z, 1e-9)[:, :, None] - xy
        e2 = np.where(seen, (err**2).sum(axis=2), 0.0).max(axis=1)
        # Some baseline between the first and last observing views.
        first = seen.argmax(axis=1)
        last = seen.shape[1] - 1 - seen[:, ::-1].argmax(axis=1)
        base = np.linalg.norm(C[last] - C[first], axis=1) > 1e-6
        good = ok & zpos & (e2 <= max_err * max_err) & base & np.all(np.isfinite(X), axis=1)
        for c, g, x in zip(cand, good, X):
            if g:
                points[all_ids[c]] = x
                done[c] = True

    def pnp(k: int, guess: int) -> bool:
        ids = [i for i in obs[k] if i in points]
        if len(ids) < 10:
            return False
        X = np.array([points[i] for i in ids], dtype=np.float64)
        m = np.array([obs[k][i] for i in ids], dtype=np.float64)
        R0 = R_w[guess].T
        rvec0, _ = cv2.Rodrigues(R0)
        tvec0 = (-R0 @ p_w[guess]).reshape(3, 1)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X,
            m,
            np.eye(3),
            None,
            rvec0.copy(),
            tvec0.copy(),
            useExtrinsicGuess=True,
            iterationsCount=100,
            reprojectionError=3 * thr,
            confidence=0.99,
            flags=cv2.SOLVEPNP_ITERATIVE,
        )
        if not ok or inl is None or len(inl) < 8:
            return False
        inl = inl.reshape(-1)
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], m[inl], np.eye(3), None, rvec, tvec)
        R, _ = cv2.Rodrigues(rvec)
        R_w[k] = R.T
        p_w[k] = (-R.T @ tvec).reshape(3)
        return True

    triangulate_new([l, n - 1])
    # 3-4. Frames after l toward the newest, then frames before l.
    for k in range(l + 1, n - 1):
        if not pnp(k, k - 1):
            return fail(f"PnP failed for keyframe {k}")
        triangulate_new([j for j in range(n) if j in R_w])
    for k in range(l - 1, -1, -1):
        if not pnp(k, k + 1):
            return fail(f"PnP failed for keyframe {k}")
        triangulate_new([j for j in range(n) if j in R_w])
    if len(points) < min_correspondences:
        return fail(f"only {len(points)} points triangulated")

    # 5. Bundle adjustment (normalised camera, sigma = 1 px / focal).
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    K = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)
    noise = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(1.345), gtsam.noiseModel.Isotropic.Sigma(2, 1.0 / focal_px)
    )
    X = gtsam.symbol_shorthand.X
    L = gtsam.symbol_shorthand.L
    for k in range(n):
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3(R_w[k]), p_w[k]))
    # The BA uses the best-observed points only (cost); the others are re-triangulated after.
    counts = MASK.sum(axis=1)
    n_seen = {i: int(counts[row[i]]) for i in points}
    ba_ids = sorted(points, key=lambda i: (-n_seen[i], i))[:max_ba_points]
    for i in ba_ids:
        values.insert(L(i), points[i])
        r_i = row[i]
        for k_obs in np.nonzero(MASK[r_i])[0]:
            graph.add(
                gtsam.GenericProjectionFactorCal3_S2(OBS[r_i, k_obs], noise, X(int(k_obs)), L(i), K, False, False)
            )
    graph.add(gtsam.PriorFactorPose3(X(l), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    # Scale gauge: only the distance l -> newest is held (holding the whole position would
    # freeze the essential matrix's translation-direction error into the rotations).
    baseline = float(np.linalg.norm(p_w[n - 1]))
    graph.add(gtsam.RangeFactorPose3(X(l), X(n - 1), baseline, gtsam.noiseModel.Isotropic.Sigma(1, 1e-4)))
    if relative_rotations is not None:
        # Pose3 between factor with a free translation: its rotation residual is Log(dR).
        rot_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([rotation_sigma_rad] * 3 + [1e4] * 3))
        for k, R_rel in enumerate(relative_rotations[: n - 1]):
            T_rel = gtsam.Pose3(gtsam.Rot3(np.asarray(R_rel, float)), np.zeros(3))
            graph.add(gtsam.BetweenFactorPose3(X(k), X(k + 1), T_rel, rot_noise))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(ba_iterations)
    # The DLT / PnP start is far from the optimum: from gtsam's default damping (1e-5) the
    # first iteration rejects several steps before its damping reaches ~1e2; starting there
    # gives the same solution in about half the time (docs/vio-backend.md).
    params.setlambdaInitial(ba_lambda_initial)
    try:
        est = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    except RuntimeError as exc:  # gtsam raises IndeterminantLinearSystem etc. as RuntimeError
        return fail(f"bundle adjustment failed: {exc}")
    R_l = [est.atPose3(X(k)).rotation().matrix() for k in range(n)]
    p_l = [np.asarray(est.atPose3(X(k)).translation(), float) for k in range(n)]
    # Every point again from the refined poses (vectorised DLT, depth and reprojection checks).
    R_w.update(enumerate(R_l))
    p_w.update(enumerate(p_l))
    points.clear()
    done[:] = False
    triangulate_new(list(range(n)))
    if len(points) < min_correspondences:
        return fail(f"only {len(points)} points after the bundle adjustment")
    rows_ok = np.array([row[i] for i in points])
    Pts = np.array(list(points.values()))
    Rs = np.array(R_l)
    ps = np.array(p_l)
    Xc = np.einsum("vji,cvj->cvi", Rs, Pts[:, None, :] - ps[None, :, :])  # R^T (P - p)
    e = (Xc[:, :, :2] / Xc[:, :, 2:3] - OBS[rows_ok]) * focal_px
    errs = (e**2).sum(axis=2)[MASK[rows_ok]]
    # Re-express in the first keyframe's frame c0.
    R0, p0 = R_l[0], p_l[0]
    R_c0 = [R0.T @ R for R in R_l]
    p_c0 = [R0.T @ (p - p0) for p in p_l]
    pts_c0 = {i: R0.T @ (P - p0) for i, P in points.items()}
    return SfmResult(
        success=True,
        reason="ok",
        R_c0_cam=R_c0,
        p_c0_cam=p_c0,
        points_c0=pts_c0,
        reference_index=l,
        reprojection_rms_px=float(np.sqrt(np.mean(errs))) if errs.size else float("nan"),
        time_ms=(time.perf_counter() - t_start) * 1e3,
    )
