"""Online calibration of the GNSS time offset t_d and lever arm in the pose graph.

``OnlineCalibration`` holds the calibration states of the fixed-lag graph and builds the GNSS
factors that use them; it is owned by ``writer.GraphWriter``, the graph's one writer, and
reached through it only (``calib.native_gnss_calib_factors``: the model of ``calib.gnss_calib_factor``
in gtsam's C++ factors).

Variables and marginalisation. Time is cut into epochs of ``epoch_s``; each epoch has its own
offset key (Vector1, s) and lever-arm key (Vector3, m, body frame), re-stamped at every update
while its epoch lasts (so it leaves the window after the poses it connects to), linked to the
previous epoch by a random-walk ``BetweenFactorVector`` (sigma = random_walk * sqrt(epoch
length)). The prior sits on the first epoch only. When an old epoch leaves the smoother's
window, gtsam marginalises it: its prior, the random walk and every fix
it saw are folded into a Gaussian on the next epoch's key, so nothing is lost or counted twice,
the prior still holds where the data say nothing (standing still, straight road), and the
estimate can follow a slowly drifting offset. (A single never-marginalised key would need no
random walk, but could not drift.)

The offset is seen only through changes of speed (at constant speed t_d * v and the along-track
lever arm move the antenna along the same body axis, and a free t_d takes up the odometry's
systematic errors): it gets its keys, under its prior, only once the odometry's speed has changed
by ``time_offset_min_speed_change_mps`` (``note_speed_change``). Until then it is ``offset_held``:
the writer widens each fix's covariance along the motion by the prior's std of t_d instead.

The readout gives the estimates at every update and their joint marginal covariance every
``report_every_s`` (``ISAM2.jointMarginalCovariance``), with trust flags and a note on what is
not observable: the offset is separable from the along-track lever arm only when the speed
changes (t_d * v and L_x move the antenna along the same body axis), the horizontal lever arm
is observable only in turns, the vertical one not on level roads.
"""

from __future__ import annotations

import math
from collections import deque

import gtsam
import numpy as np

from gvio.estimator.config import GnssCalibrationConfig
from gvio.estimator.global_fusion.calib import GnssCalibrationEstimate, native_gnss_calib_factors, scaled_between_factor
from gvio.estimator.global_fusion.graph import PoseGraph, fix_noise, gaussian, key_of


def offset_key(epoch: int) -> int:
    """gtsam key of the time offset of calibration epoch ``epoch``."""
    return gtsam.symbol("d", epoch)


def lever_key(epoch: int) -> int:
    """gtsam key of the lever arm of calibration epoch ``epoch``."""
    return gtsam.symbol("l", epoch)


def scale_key(n: int) -> int:
    """gtsam key of the ``n``-th odometry-scale variable (one per epoch of each odometry piece)."""
    return gtsam.symbol("s", n)


class OnlineCalibration:
    """Calibration variables, their factors and the readout (see the module docstring)."""

    def __init__(self, config: GnssCalibrationConfig, lever_configured_m: np.ndarray, graph: PoseGraph) -> None:
        self.config = config
        self.est_offset = config.estimate_time_offset
        self.est_lever = config.estimate_lever_arm
        self.est_scale = config.estimate_odom_scale
        self.lever_configured_m = np.asarray(lever_configured_m, dtype=float).reshape(3).copy()
        self._graph = graph
        self.epoch = -1
        self._epoch_t_s = -math.inf
        # the offset is seen only through changes of speed: its keys start at the first epoch
        # after the speed has changed by time_offset_min_speed_change_mps (module docstring)
        self.offset_active = self.est_offset and config.time_offset_min_speed_change_mps <= 0.0
        self._offset_first_epoch = -1
        self.time_offset_s = config.time_offset_prior_s if self.est_offset else 0.0
        self.lever_arm_m = self.lever_configured_m.copy()
        self.time_offset_sigma_s = config.time_offset_prior_sigma_s if self.est_offset else 0.0
        self.lever_arm_sigma_m = self._lever_prior_sigma() if self.est_lever else np.zeros(3)
        self.odom_scale_error = 0.0  # of the newest piece: true distance / odometry distance - 1
        self.odom_scale_sigma = config.odom_scale_prior_sigma if self.est_scale else 0.0
        self._scale_piece = -1  # odometry piece of the newest scale key
        self._scale_n = -1  # scale keys issued
        self._scale_t_s = -math.inf  # start of the newest scale key's epoch
        self._corr = np.full(3, np.nan)
        self._have_marginal = False
        self._next_report_s = -math.inf
        self._aux = 0  # per-fix effective-lever-arm keys issued
        self._noise_models: dict[tuple[bytes, float | None], gtsam.noiseModel.Base] = {}  # ``_fix_noise``
        self._motion: deque[tuple[float, float, float]] = deque()  # (t_s, speed, heading) of fused fixes
        self.history: list[GnssCalibrationEstimate] = []
        self._latest: GnssCalibrationEstimate | None = None
        self._latest_due_ns: int | None = None  # an update since: ``latest`` is made when read

    # ------------------------------------------------------------------ variables
    def ensure_keys(self, t_s: float) -> None:
        """Create the first epoch (with the prior) or a new one when the current is ``epoch_s`` old."""
        c = self.config
        activate = self.offset_active and self._offset_first_epoch < 0
        if not activate and self.epoch >= 0 and t_s - self._epoch_t_s < c.epoch_s and self._keys_alive():
            for k in self._current_keys():  # alive until lag_s after its last fix (see PoseGraph.touch_vector)
                self._graph.touch_vector(k, t_s)
            return
        prev, prev_t = self.epoch, self._epoch_t_s
        alive = prev >= 0 and self._keys_alive()
        self.epoch += 1
        self._epoch_t_s = t_s
        if self.offset_active:
            first = self._offset_first_epoch < 0
            if first:
                self._offset_first_epoch = self.epoch
            # first epoch (or the chain was lost): the prior, or the current estimate and its std
            mean = c.time_offset_prior_s if first else self.time_offset_s
            sig = c.time_offset_prior_sigma_s if first else max(self.time_offset_sigma_s, 1e-4)
            self._add_epoch_key(
                offset_key(self.epoch),
                t_s,
                np.array([self.time_offset_s]),
                np.array([self.time_offset_sigma_s]),
                offset_key(prev) if alive and not first else None,
                t_s - prev_t,
                c.time_offset_random_walk_s_per_rts,
                np.array([mean]),
                gtsam.noiseModel.Isotropic.Sigma(1, sig),
            )
        if self.est_lever:
            mean_m = self.lever_configured_m if prev < 0 else self.lever_arm_m
            sig_m = self._lever_prior_sigma() if prev < 0 else np.maximum(self.lever_arm_sigma_m, 1e-4)
            self._add_epoch_key(
                lever_key(self.epoch),
                t_s,
                self.lever_arm_m,
                self.lever_arm_sigma_m,
                lever_key(prev) if alive else None,
                t_s - prev_t,
                c.lever_arm_random_walk_m_per_rts,
                mean_m,
                gtsam.noiseModel.Diagonal.Sigmas(sig_m),
            )

    def _add_epoch_key(
        self,
        k: int,
        t_s: float,
        value: np.ndarray,
        sigma: np.ndarray,
        prev_k: int | None,
        dt_s: float,
        random_walk_per_rts: float,
        prior_mean: np.ndarray,
        prior_noise: gtsam.noiseModel.Base,
    ) -> None:
        """A new epoch's vector key ``k`` (estimate ``value``, std ``sigma``), tied to the previous
        epoch's ``prev_k`` by a random walk over ``dt_s``, or, without one, under the prior."""
        g = self._graph
        g.add_vector(k, t_s, value, sigma)
        if prev_k is not None:
            n = np.asarray(value).size
            s = max(random_walk_per_rts * math.sqrt(max(dt_s, 0.0)), 1e-6)
            g.add_factor(gtsam.BetweenFactorVector(prev_k, k, np.zeros(n), gtsam.noiseModel.Isotropic.Sigma(n, s)))
        else:
            g.add_factor(gtsam.PriorFactorVector(k, prior_mean, prior_noise))

    def _scale_key(self) -> int | None:
        """The newest odometry-scale key (None before the first)."""
        return scale_key(self._scale_n) if self._scale_n >= 0 else None

    def _current_keys(self) -> list[int]:
        keys = [offset_key(self.epoch)] if self.offset_active and self._offset_first_epoch >= 0 else []
        return keys + ([lever_key(self.epoch)] if self.est_lever else [])

    def _lever_prior_sigma(self) -> np.ndarray:
        c = self.config
        return np.array([c.lever_arm_prior_sigma_m, c.lever_arm_prior_sigma_m, c.lever_arm_vertical_prior_sigma_m])

    def note_speed_change(self, speed_change_mps: float) -> None:
        """The odometry's recent change of speed (``OdometryTrack.speed_change_mps``): the offset gets
        its keys at the next update once it reaches ``time_offset_min_speed_change_mps``."""
        if self.offset_held and speed_change_mps >= self.config.time_offset_min_speed_change_mps:
            self.offset_active = True

    @property
    def offset_held(self) -> bool:
        """t_d is to be estimated but has no key yet (the speed has not changed enough)."""
        return self.est_offset and not self.offset_active

    def _offset_keyed(self) -> bool:
        """Whether fixes are tied to an offset key (estimated, and the speed has changed enough)."""
        return self.offset_active and self._offset_first_epoch >= 0

    def _keys_alive(self) -> bool:
        return all(self._graph.has_vector(k) for k in self._current_keys())

    def add_gnss(
        self,
        index: int,
        t_s: float,
        p_enu: np.ndarray,
        cov: np.ndarray,
        huber_k: float | None,
        T_node_body: np.ndarray,
        v_body_mps: np.ndarray,
        omega_body_radps: np.ndarray,
        offset_origin_s: float,
        tag: int | None = None,
    ) -> None:
        """Add the fix on keyframe ``index`` with C++ factors only (``calib.native_gnss_calib_factors``):
        a per-fix effective-lever-arm Point3 (stamped ``t_s``, marginalised with its keyframe),
        ``GPSFactorArmCalib`` with the fix covariance and Huber kernel, and the linear equality to
        the current epoch's offset / lever-arm keys. With ``tag`` the measurement factor (the first)
        can be removed later (``PoseGraph.remove_tagged``); the equality keeps the Point3 determined."""
        model = self._fix_noise(cov, huber_k)
        self._aux += 1
        e_key = gtsam.symbol("e", self._aux)
        factors, e0 = native_gnss_calib_factors(
            key_of(index),
            e_key,
            p_enu,
            model,
            v_body_mps,
            omega_body_radps,
            self.lever_arm_m if self.est_lever else self.lever_configured_m,
            offset_key=offset_key(self.epoch) if self._offset_keyed() else None,
            lever_key=lever_key(self.epoch) if self.est_lever else None,
            offset_origin_s=offset_origin_s if self._offset_keyed() else 0.0,
            T_node_body=T_node_body,
            equality_sigma_m=self.config.effective_lever_sigma_m,
        )
        self._graph.add_aux_point(e_key, t_s, e0)
        for j, f in enumerate(factors):
            self._graph.add_factor(f, tag if j == 0 else None, index)

    def _fix_noise(self, cov: np.ndarray, huber_k: float | None) -> gtsam.noiseModel.Base:
        """The fix's noise model (Gaussian of ``cov``, under a Huber kernel when ``huber_k``); one
        model per distinct covariance (a receiver reports a few), shared by its factors."""
        c = np.ascontiguousarray(cov, dtype=float)
        key = (c.tobytes(), huber_k)
        model = self._noise_models.get(key)
        if model is None:
            model = fix_noise(c, huber_k)
            if len(self._noise_models) >= 256:
                self._noise_models.clear()
            self._noise_models[key] = model
        return model

    def add_between(self, i: int, j: int, piece: int, t_s: float, T_i_j: np.ndarray, cov: np.ndarray) -> None:
        """The odometry factor between keyframes ``i`` and ``j`` of ``piece`` with the piece's scale error.

        Like the offset and lever arm, the scale error has a key per epoch (``epoch_s``) linked by
        a random walk (``odom_scale_random_walk_per_rts``): the scale may change slowly, and each
        pose connects to one nearby key (the graph stays banded). A new piece starts under the prior (mean 0,
        sigma ``odom_scale_prior_sigma``); a key lost (a gap, a rebuild of the graph) comes back
        with its last estimate and std as the prior.
        """
        c = self.config
        g = self._graph
        k = self._scale_key()
        alive = k is not None and g.has_vector(k)
        new_piece = piece != self._scale_piece
        if new_piece or not alive or t_s - self._scale_t_s >= c.epoch_s:
            prev, prev_t = k, self._scale_t_s
            self._scale_n += 1
            k = scale_key(self._scale_n)
            self._scale_t_s = t_s
            if new_piece:
                self._scale_piece = piece
                self.odom_scale_error, self.odom_scale_sigma = 0.0, c.odom_scale_prior_sigma
            # the next epoch of the same piece: the random walk; else the prior
            self._add_epoch_key(
                k,
                t_s,
                np.array([self.odom_scale_error]),
                np.array([self.odom_scale_sigma]),
                prev if alive and not new_piece else None,
                t_s - prev_t,
                c.odom_scale_random_walk_per_rts,
                np.array([self.odom_scale_error]),
                gtsam.noiseModel.Isotropic.Sigma(1, max(self.odom_scale_sigma, 1e-4)),
            )
        else:
            assert k is not None  # alive
            g.touch_vector(k, t_s)
        g.add_factor(scaled_between_factor(key_of(i), key_of(j), k, T_i_j, gaussian(cov)))

    def note_motion(self, t_s: float, speed_mps: float, heading_rad: float) -> None:
        """Speed and heading (odometry frame) at a fused fix, for the excitation check."""
        m = self._motion
        if m:
            heading_rad = m[-1][2] + math.remainder(heading_rad - m[-1][2], math.tau)  # unwrapped
        m.append((t_s, speed_mps, heading_rad))
        while m and t_s - m[0][0] > self.config.excitation_window_s:
            m.popleft()

    # ------------------------------------------------------------------ readout
    def after_update(self, t_ns: int) -> None:
        """Read the estimates (every update) and their marginal covariance (every ``report_every_s``)."""
        if self.epoch < 0:
            return
        g = self._graph
        keys = []
        if self.est_offset:
            k = offset_key(self.epoch)
            if g.has_vector(k):
                self.time_offset_s = float(g.vector_estimate(k)[0])
                keys.append(k)
        if self.est_lever:
            k = lever_key(self.epoch)
            if g.has_vector(k):
                self.lever_arm_m = np.asarray(g.vector_estimate(k), dtype=float).copy()
                keys.append(k)
        k_s = self._scale_key()
        if k_s is not None and g.has_vector(k_s):
            self.odom_scale_error = float(g.vector_estimate(k_s)[0])
            keys.append(k_s)
        t_s = t_ns * 1e-9
        if keys and t_s >= self._next_report_s:
            self._next_report_s = t_s + self.config.report_every_s
            P = g.joint_marginal_covariance(keys)
            if P is not None and np.all(np.isfinite(P)) and np.all(np.diag(P) > 0):
                self._have_marginal = True
                sd = np.sqrt(np.diag(P))
                i = 0
                if self.est_offset and keys[0] == offset_key(self.epoch):
                    self.time_offset_sigma_s = float(sd[0])
                    g.vec_sigmas[keys[0]] = sd[:1]
                    i = 1
                if self.est_lever and i < len(keys) and keys[i] == lever_key(self.epoch):
                    self.lever_arm_sigma_m = sd[i : i + 3].copy()
                    g.vec_sigmas[keys[i]] = sd[i : i + 3]
                    if i == 1:
                        self._corr = P[0, 1:4] / (sd[0] * sd[1:4])
                if keys[-1] == k_s:
                    self.odom_scale_sigma = float(sd[-1])
                    g.vec_sigmas[k_s] = sd[-1:]
            self._latest, self._latest_due_ns = self._estimate(t_ns), None
            self.history.append(self._latest)
        elif self._latest is None or keys:
            self._latest_due_ns = t_ns

    @property
    def latest(self) -> GnssCalibrationEstimate | None:
        """The estimate after the newest update (made when first read: most updates are not read;
        its excitation note uses the fused fixes up to then)."""
        if self._latest_due_ns is not None:
            self._latest, self._latest_due_ns = self._estimate(self._latest_due_ns), None
        return self._latest

    def _excitation(self) -> tuple[float, float]:
        """(speed range m/s, heading range deg) of the fused fixes in the excitation window."""
        m = self._motion
        if len(m) < 2:
            return 0.0, 0.0
        sp = [x[1] for x in m]
        hd = [x[2] for x in m]
        return max(sp) - min(sp), math.degrees(max(hd) - min(hd))

    def _estimate(self, t_ns: int) -> GnssCalibrationEstimate:
        c = self.config
        notes = []
        dv, dh = self._excitation()
        corr_x = abs(float(self._corr[0])) if np.isfinite(self._corr[0]) else 0.0
        separable = True
        if self.est_offset and self.est_lever:
            separable = corr_x < c.separability_max_corr and dv >= c.min_speed_change_mps
        off_ok = (not self.est_offset) or (
            self._offset_keyed()
            and self._have_marginal
            and self.time_offset_sigma_s < c.trusted_time_offset_sigma_s
            and separable
        )
        lev_ok = (not self.est_lever) or (
            self._have_marginal and float(np.max(self.lever_arm_sigma_m[:2])) < c.trusted_lever_arm_sigma_m
        )
        if self.est_offset and not self._offset_keyed():
            notes.append(
                "time offset not estimated yet: the speed has not changed by "
                f"{c.time_offset_min_speed_change_mps:.1f} m/s in {c.excitation_window_s:.0f} s: t_d*v and the "
                "along-track lever arm are not separable at constant speed (prior "
                f"{c.time_offset_prior_s * 1e3:.0f} +- {c.time_offset_prior_sigma_s * 1e3:.0f} ms kept)"
            )
        elif self.est_offset and not off_ok:
            why = f"std {self.time_offset_sigma_s * 1e3:.0f} ms"
            if dv < c.min_speed_change_mps:
                why += (
                    f"; speed changed by only {dv:.1f} m/s in {c.excitation_window_s:.0f} s: t_d*v and the "
                    "along-track lever arm are not separable"
                )
            elif corr_x >= c.separability_max_corr:
                why += f"; not separable from the along-track lever arm (corr {corr_x:.2f})"
            notes.append(f"time offset not yet trustworthy ({why})")
        if self.est_lever and not lev_ok:
            why = f"std x/y {self.lever_arm_sigma_m[0]:.2f}/{self.lever_arm_sigma_m[1]:.2f} m"
            if dh < c.min_heading_change_deg:
                why += f"; heading changed by only {dh:.0f} deg: needs turns"
            notes.append(f"lever arm not yet trustworthy ({why})")
        if (
            self.est_lever
            and self._have_marginal
            and self.lever_arm_sigma_m[2] > 0.8 * c.lever_arm_vertical_prior_sigma_m
        ):
            notes.append("vertical lever arm unobservable on level roads (kept at its prior)")
        return GnssCalibrationEstimate(
            t_ns,
            self.time_offset_s,
            self.time_offset_sigma_s,
            self.lever_arm_m.copy(),
            self.lever_arm_sigma_m.copy(),
            self._corr.copy(),
            self.est_offset,
            self.est_lever,
            bool(off_ok),
            bool(lev_ok),
            bool(separable),
            "; ".join(notes),
            1.0 + self.odom_scale_error,
            self.odom_scale_sigma,
            self.est_scale,
        )
