"""Landmark bookkeeping of the sliding window: which tracks are landmarks (and their last
keyframe), their points, the observations of tracks not yet triangulated, triangulation,
the reprojection gates, rejection, and forgetting what the smoother marginalised."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import gtsam
import numpy as np

from gvio.estimator.config import VioConfig
from gvio.estimator.vio.frontend import TrackedFrame
from gvio.estimator.vio.records import KeyframeState, LandmarkPrior
from gvio.estimator.vio.window_factors import FactorBuilder, L

__all__ = ["LandmarkMap"]


class LandmarkMap:
    """The window's landmarks ``L(track id)`` (see module docstring)."""

    def __init__(
        self,
        config: VioConfig,
        factors: FactorBuilder,
        fxy_px: tuple[float, float, float, float],
        focal_px: float,
    ) -> None:
        """``fxy_px`` = (fx, fy, cx, cy) of the camera, ``focal_px`` their mean focal length."""
        self.config = config
        self.factors = factors
        self.K = factors.K
        self.T_body_camera = factors.T_body_camera
        self.focal_px = focal_px
        self._fxy = fxy_px
        self._cam_cache: dict[int, tuple[KeyframeState, np.ndarray, np.ndarray]] = {}
        self.landmarks: dict[int, int] = {}  # track id -> last keyframe index that saw it
        self.points: dict[int, np.ndarray] = {}
        # Observations of tracks that are not (yet) landmarks: id -> [(kf index, pixel)]
        self.pending: dict[int, list[tuple[int, np.ndarray]]] = {}
        self.rejected: set[int] = set()  # track ids no longer used (outliers)
        self.n_rejected = 0

    def n_tracked(self, frame: TrackedFrame) -> int:
        """How many of the frame's tracks are landmarks in the window."""
        return int(sum(1 for t in frame.ids if int(t) in self.landmarks))

    # ----------------------------------------------------------------------------------------
    def add_initial(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        stamps: dict[int, float],
        frames: Sequence[TrackedFrame],
        p_w_body_m: np.ndarray,
        landmarks_w: Mapping[int, np.ndarray],
    ) -> int:
        """The SfM points seen by two or more init keyframes as landmarks (with the
        initialisation's prior); the other tracks pending. Returns the observations added."""
        cfg = self.config
        pix = [self.factors.pixels(f) for f in frames]
        n_obs = 0
        init_prior = LandmarkPrior(
            cfg.initialisation.landmark_prior_sigma_m, cfg.initialisation.landmark_prior_depth_fraction
        )
        index = [{int(t): j for j, t in enumerate(f.ids)} for f in frames]
        for track, p_w in landmarks_w.items():
            seen = [(k, pix[k][j]) for k, ix in enumerate(index) if (j := ix.get(int(track))) is not None]
            if len(seen) < 2:
                continue
            values.insert(L(track), np.asarray(p_w, float))
            depth = float(np.linalg.norm(np.asarray(p_w) - p_w_body_m[seen[-1][0]]))
            graph.add(self.factors.landmark(track, np.asarray(p_w, float), depth, init_prior))
            for k, uv in seen:
                graph.add(self.factors.projection(uv, k, track))
                n_obs += 1
            stamps[L(track)] = float(seen[-1][0])
            self.landmarks[track] = seen[-1][0]
        # Tracks seen by the init frames that are not SfM points: pending, for triangulation.
        for k, f in enumerate(frames):
            for j, track in enumerate(f.ids):
                t = int(track)
                if t not in self.landmarks:
                    self.pending.setdefault(t, []).append((k, pix[k][j]))
        return n_obs

    def add_restart(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        stamps: dict[int, float],
        frame: TrackedFrame,
        landmarks_w: Mapping[int, np.ndarray],
    ) -> None:
        """The old window's landmarks that ``frame`` (keyframe 0) observes, each with a prior of
        ``window.restart_landmark_sigma_m``; its other tracks pending."""
        cfg = self.config
        pix = self.factors.pixels(frame)
        lm_noise = gtsam.noiseModel.Isotropic.Sigma(3, cfg.window.restart_landmark_sigma_m)
        for j, track in enumerate(frame.ids):
            t = int(track)
            p_w = landmarks_w.get(t)
            if p_w is None:
                self.pending.setdefault(t, []).append((0, pix[j]))
                continue
            values.insert(L(t), np.asarray(p_w, float))
            graph.add(gtsam.PriorFactorPoint3(L(t), np.asarray(p_w, float), lm_noise))
            graph.add(self.factors.projection(pix[j], 0, t))
            stamps[L(t)] = 0.0
            self.landmarks[t] = 0
            self.points[t] = np.asarray(p_w, float)

    def add_keyframe(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        stamps: dict[int, float],
        frame: TrackedFrame,
        pix: np.ndarray,
        k: int,
        oldest: int,
        states: Mapping[int, KeyframeState],
        max_keyframe_landmarks: int,
    ) -> tuple[int, int, int]:
        """Observations of keyframe ``k`` (its state in ``states`` is the IMU prediction):
        existing landmarks first, gated against the prediction, then new ones triangulated
        while the keyframe sees fewer than ``max_keyframe_landmarks``. Returns (observations
        added, new landmarks, gated out)."""
        cfg = self.config
        T_c_w_pred = np.linalg.inv(states[k].T_w_body @ self.T_body_camera)
        n_obs = 0
        n_new = 0
        n_gated = 0
        # Existing landmarks first, then new ones while this keyframe sees fewer than the cap.
        order = sorted(range(len(frame.ids)), key=lambda j: (int(frame.ids[j]) not in self.landmarks, j))
        n_seen = 0
        for j in order:
            track = frame.ids[j]
            t = int(track)
            if t in self.rejected:
                continue
            uv = pix[j]
            if t in self.landmarks:
                # Gate against the IMU-predicted pose (KLT slips, occlusion boundaries).
                pc = T_c_w_pred[:3, :3] @ self.points[t] + T_c_w_pred[:3, 3]
                if pc[2] <= cfg.window.min_landmark_depth_m:
                    e2 = np.inf
                else:
                    du = self.K.fx() * pc[0] / pc[2] + self.K.px() - uv[0]
                    dv = self.K.fy() * pc[1] / pc[2] + self.K.py() - uv[1]
                    e2 = du * du + dv * dv
                if e2 > cfg.window.outlier_gate_px**2:
                    self.reject(t)
                    n_gated += 1
                    continue
                graph.add(self.factors.projection(uv, k, t))
                self.landmarks[t] = k
                stamps[L(t)] = float(k)
                n_obs += 1
                n_seen += 1
                continue
            obs = [o for o in self.pending.get(t, []) if o[0] >= oldest]
            obs.append((k, uv))
            self.pending[t] = obs
            if len(obs) < cfg.window.min_landmark_observations or n_seen >= max_keyframe_landmarks:
                continue
            tri = self.triangulate(obs, states)
            if tri is None:
                continue
            p_w, depth = tri
            values.insert(L(t), p_w)
            graph.add(self.factors.landmark(t, p_w, depth))
            for kk, uvk in obs:
                graph.add(self.factors.projection(uvk, kk, t))
                n_obs += 1
            stamps[L(t)] = float(k)
            self.landmarks[t] = k
            self.points[t] = p_w
            del self.pending[t]
            n_new += 1
            n_seen += 1
        return n_obs, n_new, n_gated

    # ----------------------------------------------------------------------------------------
    def _camera_T_c_w(self, k: int, states: Mapping[int, KeyframeState]) -> tuple[np.ndarray, np.ndarray]:
        """(T_camera_world 3x4, camera centre in {W}) of keyframe k, cached per state."""
        st = states[k]
        hit = self._cam_cache.get(k)
        if hit is not None and hit[0] is st:
            return hit[1], hit[2]
        T_w_c = st.T_w_body @ self.T_body_camera
        R = T_w_c[:3, :3]
        P = np.hstack([R.T, (-R.T @ T_w_c[:3, 3]).reshape(3, 1)])
        self._cam_cache[k] = (st, P, T_w_c[:3, 3].copy())
        return P, T_w_c[:3, 3]

    def triangulate(
        self, obs: Sequence[tuple[int, np.ndarray]], states: Mapping[int, KeyframeState]
    ) -> tuple[np.ndarray, float] | None:
        """DLT over the observations in the window; None if ill-posed or inconsistent."""
        cfg = self.config
        Ps = []
        xs = []
        centres = []
        fx, fy, px, py = self._fxy
        for k, uv in obs:
            P, c = self._camera_T_c_w(k, states)
            Ps.append(P)
            xs.append(((uv[0] - px) / fx, (uv[1] - py) / fy))
            centres.append(c)
        A = np.zeros((2 * len(Ps), 4))
        for i, (P, m) in enumerate(zip(Ps, xs)):
            A[2 * i] = m[0] * P[2] - P[0]
            A[2 * i + 1] = m[1] * P[2] - P[1]
        _, _, vt = np.linalg.svd(A)
        h = vt[-1]
        if abs(h[3]) < 1e-12:
            return None
        p = h[:3] / h[3]
        # Parallax angle between the extreme rays.
        r0 = p - centres[0]
        r1 = p - centres[-1]
        cosang = float(r0 @ r1 / (np.linalg.norm(r0) * np.linalg.norm(r1) + 1e-12))
        if cosang > np.cos(np.radians(cfg.window.min_triangulation_angle_deg)):
            return None
        depth = 0.0
        for P, m in zip(Ps, xs):
            pc = P[:, :3] @ p + P[:, 3]
            if pc[2] < cfg.window.min_landmark_depth_m or pc[2] > cfg.window.max_landmark_depth_m:
                return None
            e = (pc[:2] / pc[2] - m) * self.focal_px
            if float(e @ e) > cfg.window.max_triangulation_error_px**2:
                return None
            depth = pc[2]
        return p, float(depth)

    def reject(self, t: int) -> None:
        """Stop using a landmark: no further observations are added; its variable and factors
        stay until the smoother marginalises them. (Removing its factors from ISAM2 was tried:
        mixed with the fixed-lag marginalisation it made Cholesky fail, so it is not done.)"""
        self.rejected.add(t)
        self.landmarks.pop(t, None)
        self.points.pop(t, None)
        self.n_rejected += 1

    def check_outliers(self, frame: TrackedFrame, pix: np.ndarray, est: gtsam.Values, latest: KeyframeState) -> int:
        """The frame's landmarks: refresh their points from ``est``, reject those reprojecting
        worse than ``window.outlier_reprojection_px`` into the ``latest`` keyframe."""
        cfg = self.config
        T_c_w = np.linalg.inv(latest.T_w_body @ self.T_body_camera)
        n_out = 0
        for j, track in enumerate(frame.ids):
            t = int(track)
            if t not in self.landmarks or not est.exists(L(t)):
                continue
            p = np.asarray(est.atPoint3(L(t)), float)
            self.points[t] = p
            pc = T_c_w[:3, :3] @ p + T_c_w[:3, 3]
            if pc[2] <= cfg.window.min_landmark_depth_m:
                bad = True
            else:
                du = self.K.fx() * pc[0] / pc[2] + self.K.px() - pix[j][0]
                dv = self.K.fy() * pc[1] / pc[2] + self.K.py() - pix[j][1]
                bad = du * du + dv * dv > cfg.window.outlier_reprojection_px**2
            if bad:
                self.reject(t)
                n_out += 1
        return n_out

    def forget_before(self, oldest: int) -> None:
        """Forget the landmarks and pending tracks last seen before keyframe ``oldest``
        (the smoother marginalised them)."""
        for t in [t for t, last in self.landmarks.items() if last < oldest]:
            del self.landmarks[t]
            self.points.pop(t, None)
        for t in [t for t, o in self.pending.items() if not o or o[-1][0] < oldest]:
            del self.pending[t]

    def forget_keyframe(self, k: int) -> None:
        self._cam_cache.pop(k, None)
