"""The global pose graph (paper Fig. 3, Eqs. 24-25) on gtsam's incremental fixed-lag smoother.

One ``Pose3`` per keyframe: the body pose in ENU (paper Eq. 19). Factors: ``BetweenFactorPose3``
between consecutive keyframes of one odometry piece (Eq. 24), ``GPSFactorArm`` with the lever
arm under a Huber kernel and a full-covariance Gaussian (Eq. 25), and loose priors that anchor
the first keyframe of a piece. Keyframes older than ``lag_s`` are marginalised, so an update
costs the same after an hour as after a minute; their last estimate is kept for the smoothed
trajectory. A GNSS factor added with a tag can be removed again while its keyframe is in the
window (``remove_tagged``: from the smoother and from the batch's factor set); the fixes of a
receiver-offset episode are fused through an offset state (``add_offset_state``,
``add_offset_gnss``: antenna + offset = fix).
"""

from __future__ import annotations

import logging
import math
import time
from functools import lru_cache

import gtsam
import numpy as np

from gvio.estimator.geometry import pose3

log = logging.getLogger(__name__)


def key_of(index: int) -> int:
    """gtsam key of keyframe ``index``."""
    return gtsam.symbol("x", index)


_ENU_UP = gtsam.Unit3(np.array([0.0, 0.0, 1.0]))
_NO_WEIGHT_3 = gtsam.noiseModel.Isotropic.Sigma(3, 1e6)  # a factor that keeps a link and weighs nothing


@lru_cache(maxsize=8)
def _attitude_noise(sigma_rad: float) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Isotropic.Sigma(2, sigma_rad)


def gaussian(cov: np.ndarray) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, dtype=float))


@lru_cache(maxsize=8)
def _huber_estimator(k: float) -> gtsam.noiseModel.mEstimator.Base:
    return gtsam.noiseModel.mEstimator.Huber.Create(k)


def huber(k: float, base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Robust.Create(_huber_estimator(k), base)


def fix_noise(cov_enu_m2: np.ndarray, huber_k: float | None) -> gtsam.noiseModel.Base:
    """A fix's noise model: Gaussian of its covariance, under a Huber kernel when ``huber_k``."""
    model = gaussian(cov_enu_m2)
    return model if huber_k is None else huber(huber_k, model)


class PoseGraph:
    """Keyframe pose graph; add nodes and factors, then ``update()`` once per keyframe.

    With ``keep_all=True`` every factor and initial value is also kept for the offline batch
    smoother (``batch_estimate``).
    """

    READ_AHEAD_S = 3.0

    def __init__(
        self,
        lag_s: float,
        relinearize_threshold: float,
        keep_all: bool = False,
        relinearize_skip: int = 1,
        factorization: str = "CHOLESKY",
        marginalize_every_s: float = 0.0,
        relinearize_translation_m: float | None = None,
        wildfire_threshold: float | None = None,
    ) -> None:
        self._factorization = factorization
        self.lag_s = lag_s
        self._quantum_s = marginalize_every_s
        self._relin = relinearize_threshold
        self._relin_skip = relinearize_skip
        self._relin_translation_m = relinearize_translation_m
        self._wildfire = wildfire_threshold
        self._smoother = self._make()
        self._factors = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        self._t_s: dict[int, float] = {}  # index -> smoother stamp (s, ``_stamp``) of nodes in the window
        self.estimates: dict[int, np.ndarray] = {}  # index -> T_enu_body (kept after marginalisation)
        self.latest_t_s = -np.inf
        self.keep_all = keep_all
        self.all_factors = gtsam.NonlinearFactorGraph() if keep_all else None
        self.all_values = gtsam.Values() if keep_all else None
        self.update_times_s: list[float] = []  # wall time of every update
        self.update_stamps_s: list[float] = []  # log time of every update
        self._next_read_s = -np.inf
        self._cutoff_s = -np.inf  # the smoother's marginalisation cutoff at the last update
        self.failures = 0
        # vector variables besides the poses (GNSS time offset, lever arm): key -> stamp (s) while
        # in the window, their latest estimate, and the std used to re-anchor them on a rebuild
        self._vec_t: dict[int, float] = {}
        self.vec_estimates: dict[int, np.ndarray] = {}
        self.vec_sigmas: dict[int, np.ndarray] = {}
        self.batch_vectors: dict[int, np.ndarray] = {}  # vector variables of the last batch solve
        self._aux_t: dict[int, float] = {}  # auxiliary Point3 variables (per-fix effective lever arms)
        self.aux_values: dict[int, np.ndarray] = {}  # their initial values (batch solve only)
        # removable factors (a fix's GNSS factor), by tag: the tags of those added since the last
        # update with their node and position in it; then the smoother's index of each and its
        # position in ``all_factors``, while its node is in the window
        # (tag, node, position in the update, in ``all_factors``, the factor's keys)
        self._tag_new: list[tuple[int, int, int, int, list[int]]] = []
        # tag -> (node, smoother index, position in ``all_factors``, keys)
        self._tag_slots: dict[int, tuple[int, int, int, list[int]]] = {}
        self._tags_of: dict[int, list[int]] = {}  # node -> its tags in ``_tag_slots``
        self._to_remove: list[int] = []  # smoother indices removed at the next update
        self.batch_removed: set[int] = set()  # positions in ``all_factors`` the batch leaves out

    def _relinearize_thresholds(self) -> float | gtsam.ISAM2ThresholdMap:
        """ISAM2's relinearisation thresholds: one for every variable, or with
        ``relinearize_translation_m`` a map by key letter (every letter of this graph's keys
        must be in it) in which the translations (of the poses and of the per-fix effective
        lever arms) have their own.

        The factors are nearly linear in translation (the between, GNSS and calibration
        factors are linear in the positions given the rotations; the rotation Jacobian of a
        GNSS factor moves with the lever arm by its size over the lever's), so a relinearisation
        for a few centimetres buys no accuracy, but each one re-eliminates the Bayes tree from
        that variable's clique to the root."""
        r, t = self._relin, self._relin_translation_m
        if t is None:
            return r
        m = gtsam.ISAM2ThresholdMap()
        m.insert(("x", np.array([r, r, r, t, t, t])))  # Pose3 tangent: rotation, translation
        m.insert(("e", np.full(3, t)))  # per-fix effective lever arms (Point3, m)
        m.insert(("o", np.full(3, t)))  # receiver offsets of an episode (ENU, m)
        for c, dim in (("d", 1), ("l", 3), ("s", 1)):  # time offset, lever arm, odometry scale
            m.insert((c, np.full(dim, r)))
        return m

    def _make(self) -> gtsam.IncrementalFixedLagSmoother:
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self._relinearize_thresholds())
        p.relinearizeSkip = self._relin_skip
        p.setFactorization(self._factorization)
        p.findUnusedFactorSlots = True  # reuse the slots of marginalised factors: bounded memory and cost
        if self._wildfire is not None:  # (None: gtsam's default, 0.001)
            # back-substitution stops where the change falls below this (read: the newest pose and
            # the calibration keys at the root; the nodes about to leave are read with a full one)
            p.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(self._wildfire))
        return gtsam.IncrementalFixedLagSmoother(self.lag_s, p)

    def _stamped(self, key: int, t_s: float) -> float:
        """Give ``key`` its smoother timestamp; returns it."""
        stamp = self._stamp(t_s)
        self._stamps.insert((key, stamp))
        if stamp < self._cutoff_s:  # older than the last cutoff: the next update looks again
            self._cutoff_s = -np.inf
        return stamp

    def _stamp(self, t_s: float) -> float:
        """The smoother's timestamp for a variable of time ``t_s``: rounded up to the next multiple
        of ``marginalize_every_s`` (when set), so that variables leave the window in chunks, once
        per ``marginalize_every_s``, and the updates in between re-eliminate only the top of the
        Bayes tree instead of the whole window."""
        q = self._quantum_s
        return math.ceil(t_s / q - 1e-9) * q if q > 0 else t_s

    # ------------------------------------------------------------------ building
    def in_window(self, index: int) -> bool:
        """Whether a node can still take factors."""
        return index in self._t_s

    def add_node(self, index: int, t_s: float, T_enu_body: np.ndarray) -> None:
        k = key_of(index)
        self._values.insert(k, pose3(T_enu_body))
        self._t_s[index] = self._stamped(k, t_s)
        self.estimates[index] = T_enu_body
        if self.all_values is not None:
            self.all_values.insert(k, pose3(T_enu_body))

    def _add(self, f, tag: int | None = None, node: int | None = None) -> None:
        """Queue ``f`` for the next update; with ``tag`` (and the ``node`` it is on) it can be
        removed later (``remove_tagged``)."""
        if tag is not None:
            assert node is not None, "a removable factor names its node"
            n_all = self.all_factors.size() if self.all_factors is not None else -1
            self._tag_new.append((tag, node, self._factors.size(), n_all, list(f.keys())))
        self._factors.add(f)
        if self.all_factors is not None:
            self.all_factors.add(f)

    def remove_tagged(self, tag: int) -> bool:
        """Remove the factor added with ``tag`` from the smoother (at the next update) and from the
        batch's factor set; False when it is not in the smoother (not updated yet, its node
        marginalised, a rebuild)."""
        slot = self._tag_slots.pop(tag, None)
        if slot is None:
            return False
        node, index, pos_all, keys = slot
        self._tags_of[node].remove(tag)
        self._to_remove.append(index)
        if len(keys) == 2:
            # a calibrated fix's measurement (pose, per-fix lever arm): the smoother keeps the
            # pair linked by a factor of no weight. Removed outright, the marginalisation of that
            # Point3 later fails in gtsam ("Asking to remove variables from the variable index
            # that are not unused").
            self._factors.add(gtsam.GPSFactorArmCalib(keys[0], keys[1], np.zeros(3), _NO_WEIGHT_3))
        if pos_all >= 0:
            self.batch_removed.add(pos_all)
        return True

    def add_prior(self, index: int, T_enu_body: np.ndarray, cov_tangent: np.ndarray) -> None:
        self._add(gtsam.PriorFactorPose3(key_of(index), pose3(T_enu_body), gaussian(cov_tangent)))

    def add_attitude(self, index: int, up_body: np.ndarray, sigma_rad: float) -> None:
        """Roll/pitch prior: the body-frame direction ``up_body`` is the ENU up (2 DOF; yaw and
        position free)."""
        up = np.asarray(up_body, dtype=float)
        self._add(
            gtsam.AttitudeFactorPose3(
                key_of(index), _ENU_UP, _attitude_noise(sigma_rad), gtsam.Unit3(up / np.linalg.norm(up))
            )
        )

    def add_between(self, i: int, j: int, T_i_j: np.ndarray, cov_tangent: np.ndarray) -> None:
        self._add(gtsam.BetweenFactorPose3(key_of(i), key_of(j), pose3(T_i_j), gaussian(cov_tangent)))

    def add_vector(self, key: int, t_s: float, value: np.ndarray, prior_sigma: np.ndarray) -> None:
        """A vector variable (any gtsam key) with timestamp ``t_s`` (marginalised like a node)."""
        v = np.asarray(value, dtype=float).copy()
        self._values.insert(key, v)
        self._vec_t[key] = self._stamped(key, t_s)
        self.vec_estimates[key] = v
        self.vec_sigmas[key] = np.asarray(prior_sigma, dtype=float)
        if self.all_values is not None:
            self.all_values.insert(key, v)

    def touch_vector(self, key: int, t_s: float) -> None:
        """Re-stamp a vector variable in the window with ``t_s`` (it then leaves ``lag_s`` after that).

        The calibration keys are re-stamped while they take factors, so that the smoother
        marginalises them only after every pose they connect to (a leaf then). Stamped at their
        creation instead, they left while their fixes' poses were still in the window, and the
        fixed-lag smoother re-linearised every factor of the affected cliques on every update.
        """
        stamp = self._stamp(t_s)
        if key in self._vec_t and stamp > self._vec_t[key]:
            self._stamps.insert((key, stamp))
            self._vec_t[key] = stamp

    def add_aux_point(self, key: int, t_s: float, value: np.ndarray) -> None:
        """An auxiliary Point3 variable (marginalised like a node at ``t_s``; dropped on a rebuild)."""
        v = np.asarray(value, dtype=float).reshape(3).copy()
        self._values.insertPoint3(key, v)
        self._aux_t[key] = self._stamped(key, t_s)
        if self.all_values is not None:
            self.all_values.insertPoint3(key, v)
            self.aux_values[key] = v

    def has_vector(self, key: int) -> bool:
        """Whether a vector variable can still take factors."""
        return key in self._vec_t

    def add_factor(self, f, tag: int | None = None, node: int | None = None) -> None:
        """Any factor (its keys must be in the window or added in this update); with ``tag``
        removable later (``remove_tagged``), ``node`` the keyframe whose marginalisation ends that."""
        self._add(f, tag, node)

    def vector_estimate(self, key: int) -> np.ndarray:
        """Current estimate of a vector variable (the last one read when unavailable)."""
        if key in self._vec_t:
            try:
                self.vec_estimates[key] = np.asarray(self._smoother.calculateEstimateVector(key), dtype=float)
            except (RuntimeError, IndexError):
                pass
        return self.vec_estimates[key]

    def joint_marginal_covariance(self, keys: list[int]) -> np.ndarray | None:
        """Joint marginal covariance of variables in the window (blocks in ``keys`` order)."""
        try:
            return np.asarray(self._smoother.getISAM2().jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix())
        except (RuntimeError, IndexError, ValueError):
            return None

    def add_gnss(
        self,
        index: int,
        p_enu_antenna: np.ndarray,
        lever_body_m: np.ndarray,
        cov_enu_m2: np.ndarray,
        huber_k: float | None,
        tag: int | None = None,
    ) -> None:
        """GNSS antenna position at node ``index`` with lever arm (in that node's body frame);
        with ``tag`` removable later (``remove_tagged``)."""
        model = fix_noise(cov_enu_m2, huber_k)
        self._add(
            gtsam.GPSFactorArm(key_of(index), np.asarray(p_enu_antenna, float), np.asarray(lever_body_m, float), model),
            tag,
            index,
        )

    def add_offset_state(self, n: int, t_s: float, offset_m: np.ndarray, cov_m2: np.ndarray) -> int:
        """Receiver-offset state ``n`` (ENU, m; a vector variable stamped ``t_s``) under a prior
        ``offset_m`` with covariance ``cov_m2``; returns its key."""
        key = gtsam.symbol("o", n)
        value = np.asarray(offset_m, dtype=float).reshape(3)
        self.add_vector(key, t_s, value, np.sqrt(np.diag(cov_m2)))
        self._add(gtsam.PriorFactorVector(key, value, gaussian(cov_m2)))
        return key

    def add_offset_gnss(
        self,
        index: int,
        p_enu_antenna: np.ndarray,
        lever_body_m: np.ndarray,
        cov_enu_m2: np.ndarray,
        huber_k: float | None,
        offset_key: int,
    ) -> None:
        """A fix that errs by a receiver offset (the vector variable ``offset_key``, ENU, m):
        ``p_enu_body + R_enu_body lever + offset = fix``. Only the fixes of a receiver-offset
        episode take it (a Python factor: gtsam has no built-in one of this form)."""
        model = fix_noise(cov_enu_m2, huber_k)
        z = np.asarray(p_enu_antenna, dtype=float).reshape(3)
        lever = np.asarray(lever_body_m, dtype=float).reshape(3)
        lever_x = np.array([[0.0, -lever[2], lever[1]], [lever[2], 0.0, -lever[0]], [-lever[1], lever[0], 0.0]])
        pose_key = key_of(index)

        def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
            T = v.atPose3(pose_key)
            R = T.rotation().matrix()
            if H is not None:
                H[0] = np.hstack([-R @ lever_x, R])  # Pose3 tangent: rotation, then translation (body)
                H[1] = np.eye(3)
            return T.translation() + R @ lever + v.atVector(offset_key) - z

        self._add(gtsam.CustomFactor(model, gtsam.KeyVector([pose_key, offset_key]), error))

    # ------------------------------------------------------------------ solving
    def update(self, t_now_s: float) -> float:
        """Solve with everything added since the last call; returns the wall time (s)."""
        if self._factors.size() == 0 and self._values.size() == 0 and not self._to_remove:
            return 0.0
        self.latest_t_s = max(self.latest_t_s, t_now_s)
        # the smoother's rule on the stamps it was given: newest stamp - lag; while it stays the
        # same nothing leaves (every variable added since has a stamp at or after it)
        cutoff = self._stamp(self.latest_t_s) - self.lag_s
        if cutoff != self._cutoff_s:
            leaving = [i for i, t in self._t_s.items() if t < cutoff]
            leaving_vec = [k for k, t in self._vec_t.items() if t < cutoff]
            leaving_aux = [k for k, t in self._aux_t.items() if t < cutoff]
        else:
            leaving, leaving_vec, leaving_aux = [], [], []
        self._cutoff_s = cutoff
        for k in leaving_vec:
            self.vector_estimate(k)
        # keep the final estimate of nodes about to be marginalised: read, in one pass every
        # READ_AHEAD_S, every node that will leave within the next READ_AHEAD_S (their values
        # hardly change in the last seconds of the window)
        if self.latest_t_s >= self._next_read_s:
            soon = [i for i, t in self._t_s.items() if t < cutoff + self.READ_AHEAD_S]
            if soon:
                try:
                    est = self._smoother.getISAM2().calculateBestEstimate()
                    for i in soon:
                        k = key_of(i)
                        if est.exists(k):
                            self.estimates[i] = est.atPose3(k).matrix()
                except (RuntimeError, IndexError):
                    pass
            self._next_read_s = self.latest_t_s + 0.5 * self.READ_AHEAD_S
        t0 = time.perf_counter()
        try:
            self._smoother.update(self._factors, self._values, self._stamps, self._to_remove)
            self._note_tagged()
        except RuntimeError as e:  # IndeterminantLinearSystem etc.: the smoother state is unusable
            self.failures += 1
            log.warning("pose-graph update failed (%s); rebuilding from the latest estimates", e)
            self._rebuild()
        self._tag_new = []
        self._to_remove = []
        dt = time.perf_counter() - t0
        self.update_times_s.append(dt)
        self.update_stamps_s.append(t_now_s)
        for i in leaving:
            self._t_s.pop(i, None)
            for tag in self._tags_of.pop(i, ()):  # marginalised with its node: its index is reused
                self._tag_slots.pop(tag, None)
        for k in leaving_vec:
            self._vec_t.pop(k, None)
        for k in leaving_aux:
            self._aux_t.pop(k, None)
        self._factors = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        return dt

    def _note_tagged(self) -> None:
        """After an update: the smoother's index of each removable factor it added (indices of
        factors still in the smoother stay put; a marginalised factor's slot is reused)."""
        if not self._tag_new:
            return
        new = self._smoother.getISAM2Result().getNewFactorsIndices()
        for tag, node, pos, pos_all, keys in self._tag_new:
            if node in self._t_s:
                self._tag_slots[tag] = (node, int(new[pos]), pos_all, keys)
                self._tags_of.setdefault(node, []).append(tag)

    def _rebuild(self) -> None:
        """Fresh smoother holding the newest node of the window under a loose prior."""
        self._smoother = self._make()
        self._tag_slots, self._tags_of = {}, {}  # their factors are gone with the old smoother
        self._aux_t = {}  # per-fix auxiliaries: their factors are gone with the old smoother
        if not self._t_s:
            return
        newest = max(self._t_s)  # keyframe indices grow with time
        T = self.estimates[newest]
        self._t_s = {newest: self._t_s[newest]}
        f = gtsam.NonlinearFactorGraph()
        f.add(
            gtsam.PriorFactorPose3(
                key_of(newest), pose3(T), gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, 0.2, 3.0, 3.0, 3.0]))
            )
        )
        v = gtsam.Values()
        v.insert(key_of(newest), pose3(T))
        st = gtsam.FixedLagSmootherKeyTimestampMap()
        st.insert((key_of(newest), self._t_s[newest]))
        for k, t in self._vec_t.items():  # calibration variables: their last estimate and std
            x = self.vec_estimates[k]
            f.add(gtsam.PriorFactorVector(k, x, gtsam.noiseModel.Diagonal.Sigmas(np.maximum(self.vec_sigmas[k], 1e-6))))
            v.insert(k, x)
            st.insert((k, t))
        self._smoother.update(f, v, st)

    def refresh(self, index: int) -> np.ndarray:
        """Current estimate of a node in the window (stored for later; the last one if unavailable)."""
        try:
            T = self._smoother.calculateEstimatePose3(key_of(index)).matrix()
        except (RuntimeError, IndexError):
            return self.estimates[index]
        self.estimates[index] = T
        return T

    def refresh_window(self) -> None:
        """Read every node still in the window (for the smoothed trajectory), with a full
        back-substitution (``wildfire_threshold`` leaves the deep cliques' last changes out)."""
        try:
            est = self._smoother.getISAM2().calculateBestEstimate()
        except (RuntimeError, IndexError):
            return
        for i in self._t_s:
            k = key_of(i)
            if est.exists(k):
                self.estimates[i] = est.atPose3(k).matrix()

    def marginal_covariance(self, index: int) -> np.ndarray | None:
        """6x6 marginal covariance of a node in the window (Pose3 tangent: rot, trans; body)."""
        try:
            return np.asarray(self._smoother.marginalCovariance(key_of(index)))
        except (RuntimeError, IndexError):
            return None

    def batch_estimate(self) -> dict[int, np.ndarray]:
        """Levenberg-Marquardt over every factor ever added (requires ``keep_all``)."""
        if self.all_values is None or self.all_factors is None or self.all_values.size() == 0:
            return {}
        init = gtsam.Values()
        for i in self.estimates:
            k = key_of(i)
            if self.all_values.exists(k):
                init.insert(k, pose3(self.estimates[i]))
        for k, x in self.vec_estimates.items():
            if self.all_values.exists(k):
                init.insert(k, x)
        for k, x in self.aux_values.items():
            init.insertPoint3(k, x)
        factors = self.all_factors
        if self.batch_removed:  # the factors removed from the smoother are left out here too
            factors = gtsam.NonlinearFactorGraph()
            for i in range(self.all_factors.size()):
                if i not in self.batch_removed:
                    factors.add(self.all_factors.at(i))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(50)
        result = gtsam.LevenbergMarquardtOptimizer(factors, init, params).optimize()
        out = {}
        for i in self.estimates:
            k = key_of(i)
            if result.exists(k):
                out[i] = result.atPose3(k).matrix()
        self.batch_vectors = {k: np.asarray(result.atVector(k)) for k in self.vec_estimates if result.exists(k)}
        return out
