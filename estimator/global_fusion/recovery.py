"""After chi-square refusals: re-anchoring when GNSS is consistently right, and fixes accepted in hindsight.

Two ways out of a run of refused fixes:

* *Re-anchoring* (``stuck``): GNSS has disagreed with the estimate for ``reanchor_after_s``,
  consistently (the recent innovations agree with each other within twice their sigma): the
  estimate is wrong, not the fixes. The current piece is restarted under a loose prior shifted
  onto them (``EnuAnchoring.reanchor_from_gnss``). Not when the run began with a *step of the
  fixes*: the innovations of its first ``ONSET_S`` jumped from those of the fixes accepted just
  before it (beyond their noise and the prediction's growth in between) to an offset the
  prediction's covariance at that moment does not explain. The odometry, healthy, cannot have
  moved the estimate that far between two fixes: the receiver did (a biased stretch reported
  with its nominal sigma). Such a run re-anchors only once the estimate's own uncertainty, its
  growth since the run began scaled by the drift measured after earlier gaps
  (``consistency.DriftConsistency``), explains the offset, or once the offset has moved from the
  onset's by more than the prediction's growth allows (not a rigid offset: the odometry is not
  as healthy as it looked), or after ``reanchor_max_s``.
* *Hindsight* (``regate``): after an outlier burst (multipath) the prediction can be off by
  more than the gate allows, so clean fixes after it are refused too until the window
  statistic recovers. Once ``hindsight_after_fixes`` fixes have been accepted since the last
  chi-square refusal, each refused fix whose keyframe is still in the smoother's window gets
  its statistic again, against the current estimate of its keyframe moved to its time, and is
  fused when it passes the gate's own two tests in hindsight: alone (3 dof) and over at least
  one run of up to ``chi2_window`` consecutive refused fixes that contains it (3 dof each, as
  Eq. 23). The window keeps a burst out whose fixes report a covariance large enough for each
  to pass alone; a clean fix right after a burst has a run of clean ones after it. The others
  are kept for the next test until their keyframe leaves the window. The causal output already
  given is not changed; the smoothed trajectory and everything after are.

A step of the fixes is also looked for on the sequence of *all* fixes tested against the
odometry, those that passed the gate included (``observe``): a step that starts while the gate
is wide (just after a burst the estimate absorbed) lets its first fixes pass, and their fusion
pulls the estimate towards the offset, so no run of refusals lasts ``ONSET_S``. Each fix is
compared with the odometry itself, not with the prediction its predecessors moved: ``d = p_fix -
R_enu_odom a_odom`` (``a_odom`` the antenna in the odometry frame, ``R_enu_odom`` the piece's
current rotation) is constant, up to the fixes' noise, while the fixes and a healthy odometry
agree. When the mean ``d`` of the last ``ONSET_S`` (rigid: spread within twice the fixes'
sigma, its two halves agreeing) differs from that of the ``BEFORE_S`` before it beyond their noise (at
``STEP_CONFIDENCE``) and beyond what the prediction's covariance at the step explains (at the
gate's confidence), an episode starts. The test fires as soon as enough of the onset is past
the step, so the step is then placed where it splits the window best (one shift of the mean,
largest likelihood ratio) and measured between the ``STEP_REF_S`` of fixes on each side of that
place (``BiasEpisode.step_m``; a longer baseline would add the odometry's drift); once measured
fully it must still be beyond the fixes' noise, or the episode ends (the detector's look was
chance). Its fixes, passed or not, are then judged against the odometry over a short baseline:
a fix is the receiver's while ``d`` stays at the level of the episode's recent fixes rather than
stepping back by the step. It ends when ``END_ODOM_FIXES`` fixes or more in a row step back and
their mean has moved from that level as surely as a step that starts an episode
(``STEP_CONFIDENCE``): nearer the level less the step alone is not enough, as the step measured
from a few seconds of fixes can be short by a metre and the level lifted by the noise of its own
last seconds. The episode's run of refusals is its own (no onset test, no re-anchoring before
``reanchor_max_s``), and its refusals from the step on are not kept for the hindsight test (once
the estimate has drifted towards the receiver's offset they would pass it). An episode's onset
(``take_onset``) gives where its step was placed, the step as measured there, and the fixes of
the step fused before it was seen: the estimator takes their factors out of the graph, revises
their decisions, and fuses them and the episode's later fixes through an offset state started
from that step (``estimator``). A run's onset test places and measures its step too, on the
same fixes against the odometry (their levels do not carry the prediction's error at the
onset, the run's innovations do): a fix fused just before the run's first refusal is the
step's when the step is placed at or before it and the fix's level is nearer the onset's than
the one before. ``stepping_back`` says when the episode's end is being voted on (those fixes
are not the receiver's until the vote says so).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace
from itertools import islice

import numpy as np

from gvio.estimator.config import GlobalFusionConfig
from gvio.estimator.global_fusion.consistency import DriftConsistency
from gvio.estimator.global_fusion.gating import chi2_threshold, mahalanobis_sq
from gvio.estimator.global_fusion.odometry import OdomPiece
from gvio.estimator.global_fusion.records import HindsightPass, PassedFix, RefusedFix, RejectedFix
from gvio.estimator.global_fusion.writer import GraphWriter
from gvio.estimator.types import NS_PER_S, seconds

ONSET_S = 2.0  # the first refusals of a run, tested for a step of the fixes
BEFORE_S = 3.0  # the fixes that passed the test this long before a run
TRACK_MIN_FIXES = 5  # recent refusals needed to track an episode's offset as the estimate drifts
END_FIXES = 3  # fixes in a row stepping back by the offset that end an episode
STEP_CONFIDENCE = 1.0 - 1e-6  # a step of the fixes against the odometry: tested at every fix, rarely by chance
STEP_MIN_FIXES = 5  # fixes needed on each side of a step
STEP_SIDE_MIN_FIXES = 3  # fixes on each side of the place a step is put at
END_ODOM_FIXES = 5  # fixes in a row stepping back against the odometry that end an episode seen there
STEP_REF_S = 3.0  # a step is measured between the fixes this long on each side of it (the odometry drifts)
_EPS_I3 = 1e-9 * np.eye(3)  # keeps a sum of covariances invertible


@dataclass(frozen=True, slots=True)
class OdomFix:
    """A fix tested against the odometry: its innovation and the antenna in the odometry frame."""

    t_ns: int
    piece_id: int
    p_enu_m: np.ndarray
    a_odom_m: np.ndarray  # the predicted antenna in the piece's odometry frame
    innovation_m: np.ndarray  # against the prediction
    cov_enu_m2: np.ndarray  # the fix's
    cov_pred_m2: np.ndarray  # the prediction's


def _odom_levels(fixes, R_enu_odom: np.ndarray) -> np.ndarray:
    """``p_fix - R_enu_odom a_odom`` of each fix, relative to the first one (ENU, m)."""
    return _levels(np.array([f.p_enu_m for f in fixes]), np.array([f.a_odom_m for f in fixes]), R_enu_odom)


def _levels(p: np.ndarray, a: np.ndarray, R_enu_odom: np.ndarray) -> np.ndarray:
    """``_odom_levels`` of the fixes' positions ``p`` and antennas in the odometry frame ``a`` (n x 3)."""
    return (p - p[0]) - (a - a[0]) @ R_enu_odom.T


class _FixWindow:
    """The fixes of the step test's window (``RefusedFixes.observe``), oldest first, and beside
    them, one row a fix, their stamps, positions, antennas in the odometry frame and covariances:
    the test at every fix reads them as arrays instead of stacking its ~50 fixes again."""

    def __init__(self, capacity: int = 256) -> None:
        self.fixes: deque[OdomFix] = deque()
        self._t_ns = np.empty(capacity, dtype=np.int64)
        self._rows = np.empty((capacity, 15))  # p_enu_m (3), a_odom_m (3), cov_enu_m2 (9)
        self._i0 = 0  # the row of fixes[0]

    def __len__(self) -> int:
        return len(self.fixes)

    def append(self, fix: OdomFix) -> None:
        n = len(self.fixes)
        i = self._i0 + n
        if i == len(self._t_ns):  # at the end of the rows: the window moves to their start
            if 2 * n > len(self._t_ns):
                self._t_ns = np.concatenate([self._t_ns, np.empty_like(self._t_ns)])
                self._rows = np.concatenate([self._rows, np.empty_like(self._rows)])
            self._t_ns[:n] = self._t_ns[self._i0 : i].copy()
            self._rows[:n] = self._rows[self._i0 : i].copy()
            self._i0, i = 0, n
        self._t_ns[i] = fix.t_ns
        row = self._rows[i]
        row[0:3] = fix.p_enu_m
        row[3:6] = fix.a_odom_m
        row[6:15] = np.asarray(fix.cov_enu_m2).reshape(9)
        self.fixes.append(fix)

    def popleft(self) -> None:
        self.fixes.popleft()
        self._i0 += 1

    def clear(self) -> None:
        self.fixes.clear()
        self._i0 = 0

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Stamps (ns), positions, antennas in the odometry frame (n x 3) and covariances (n x 3 x 3)."""
        rows = self._rows[self._i0 : self._i0 + len(self.fixes)]
        return (
            self._t_ns[self._i0 : self._i0 + len(self.fixes)],
            rows[:, 0:3],
            rows[:, 3:6],
            rows[:, 6:].reshape(-1, 3, 3),
        )


def _rigid_within_noise(values_m: np.ndarray, cov_m2: np.ndarray) -> bool:
    """Whether the rows of ``values_m`` (one 3-vector per fix, m) keep together: their RMS spread
    about their mean at most twice the fixes' RMS sigma (``cov_m2``: their covariances stacked, n x 3 x 3)."""
    spread = float(np.sqrt(np.mean(np.sum((values_m - values_m.mean(axis=0)) ** 2, axis=1))))
    return not spread > 2.0 * float(np.sqrt(np.mean(np.trace(cov_m2, axis1=1, axis2=2))))


def _split_at_step(d_m: np.ndarray, fixes) -> int:
    """Where a step splits ``d_m`` (one level per fix, m) best: the index of the first fix after
    it, maximising ``n1 n2 / n |mean_after - mean_before|^2`` in the fixes' mean covariance (the
    likelihood ratio of one shift of the mean), at least ``STEP_SIDE_MIN_FIXES`` on each side."""
    n = len(d_m)
    R_inv = np.linalg.inv(np.mean([f.cov_enu_m2 for f in fixes], axis=0))
    csum = np.cumsum(d_m, axis=0)
    best, best_k = -1.0, n // 2
    for k in range(STEP_SIDE_MIN_FIXES, n - STEP_SIDE_MIN_FIXES + 1):
        delta = (csum[-1] - csum[k - 1]) / (n - k) - csum[k - 1] / k
        stat = k * (n - k) / n * float(delta @ R_inv @ delta)
        if stat > best:
            best, best_k = stat, k
    return best_k


def _nearer_after(after, d_after_m: np.ndarray, level_before_m: np.ndarray) -> tuple[OdomFix, ...]:
    """The fixes ``after`` a step (their levels ``d_after_m``) whose level is nearer
    the mean level after it than ``level_before_m``, each in its own covariance: the placed step
    may still have a fix or two of the clean side after it."""
    level_after = d_after_m.mean(axis=0)
    out = []
    for f, d_f in zip(after, d_after_m, strict=True):
        W = f.cov_enu_m2 + _EPS_I3
        if mahalanobis_sq(d_f - level_after, W) < mahalanobis_sq(d_f - level_before_m, W):
            out.append(f)
    return tuple(out)


def _mean_offset(fixes) -> tuple[np.ndarray, np.ndarray]:
    """Mean innovation of ``fixes`` and its covariance from their own noise (R / n)."""
    n = len(fixes)
    m = np.mean([f.innovation_m for f in fixes], axis=0)
    R = np.mean([f.cov_enu_m2 for f in fixes], axis=0)
    return m, R / n


@dataclass(frozen=True, slots=True)
class EpisodeOnset:
    """Where an episode's step was placed, and the fixes observed from there on before it was seen."""

    t_step_ns: int
    step_m: np.ndarray  # the step (ENU, m): the receiver's offset as measured at the onset
    fixes: tuple[OdomFix, ...]  # the fixes at or after the step observed before the detection

    @property
    def fix_t_ns(self) -> tuple[int, ...]:
        return tuple(f.t_ns for f in self.fixes)


@dataclass(frozen=True, slots=True)
class BiasEpisode:
    """A run that began with a step of the fixes: the receiver's offset against the odometry."""

    t0_ns: int  # the run's first refusal
    piece_id: int
    offset_m: np.ndarray  # mean innovation over the onset (ENU)
    offset_cov_m2: np.ndarray  # its covariance from the fixes' noise
    step_m: np.ndarray | None = None  # seen on all fixes against the odometry (``observe``): the step


class RefusedFixes:
    """The current run of chi-square refusals and the refusals kept for the hindsight test."""

    def __init__(self, config: GlobalFusionConfig, writer: GraphWriter, drift: DriftConsistency) -> None:
        self.config = config
        self._writer = writer
        self._drift = drift
        self.run: list[RejectedFix] = []  # chi-square refusals in a row
        self._before: deque[PassedFix] = deque()  # fixes that passed the test, the last BEFORE_S
        self._run_before: list[PassedFix] = []  # those just before the current run
        self._step: bool | None = None  # the current run began with a step of the fixes (None: not judged yet)
        self.held = 0  # runs that began with a step of the fixes
        self.episode: BiasEpisode | None = None
        self._back: list[tuple[int, np.ndarray]] = []  # (t_ns, innovation) of the fixes in a row stepping back
        # (when, the episode, whether the estimate was re-anchored onto its fixes) of the last one to end
        self._ended: tuple[int, BiasEpisode, bool] | None = None
        self.episode_refused = 0  # fixes that passed the test but were refused as the episode's
        self._hindsight: deque[RefusedFix] = deque()
        self._accepted_run = 0  # fixes accepted since the last chi-square refusal
        self.hindsight_accepted = 0
        self._seq = _FixWindow()  # all fixes tested against the odometry, the last ONSET_S + BEFORE_S
        self._level: deque[OdomFix] = deque()  # an episode's recent fixes judged the receiver's (its level)
        self._level_back: list[OdomFix] = []  # fixes in a row stepping back from that level
        self._clean: list[OdomFix] = []  # the clean fixes before the episode's step (STEP_REF_S)
        self._after: list[OdomFix] = []  # its fixes judged the receiver's, the first STEP_REF_S
        self._step_now: np.ndarray | None = None  # the step, measured between them
        self._step_confirmed = False  # the step measured over STEP_REF_S after it, and still beyond the noise
        # a step seen while a run of refusals was in progress, its onset test not yet made
        self._pending: tuple[BiasEpisode, list[OdomFix]] | None = None
        self._last: tuple[OdomFix, np.ndarray] | None = None  # the fix just observed and the rotation
        self._last_judged: int | None = None  # the fix last judged against an episode's level
        self.steps_seen = 0  # episodes started from all fixes (``observe``)
        self._onset: EpisodeOnset | None = None  # an episode just started: its step's fixes (``take_onset``)
        self._offset_fit_ns: int | None = None  # the last fix of the episode fused through its offset state

    def offset_fits(self, t_ns: int) -> None:
        """The fix stamped ``t_ns`` was fused through the episode's offset state (it fits it)."""
        self._offset_fit_ns = t_ns

    @property
    def stepping_back(self) -> bool:
        """Whether the fixes of the episode that holds have begun to step back (its end's vote is on)."""
        return bool(self._back or self._level_back)

    def take_onset(self) -> EpisodeOnset | None:
        """The onset of the episode started since the last call (its fixes fused before the
        step was seen are to be taken out of the graph), or None."""
        out, self._onset = self._onset, None
        return out

    def observe(self, fix: OdomFix, R_enu_odom: np.ndarray) -> None:
        """Every fix tested against the odometry's prediction, before its decision: looks for a
        step of the fixes against the odometry (module docstring) and starts an episode."""
        self._last = (fix, R_enu_odom)
        seq = self._seq
        if seq.fixes and seq.fixes[-1].piece_id != fix.piece_id:
            seq.clear()
        seq.append(fix)
        while seq.fixes and seconds(fix.t_ns - seq.fixes[0].t_ns) > ONSET_S + BEFORE_S:
            seq.popleft()
        if self.episode is not None:
            return
        if self._pending is not None and not self.run:
            # the run in progress when the step was seen ended before its onset test: start it
            ep, window = self._pending
            self._pending = None
            if seconds(fix.t_ns - window[-1].t_ns) <= BEFORE_S:
                later = [f for f in seq.fixes if f.t_ns > window[-1].t_ns and f.t_ns != fix.t_ns]
                self._start_seen_on_odometry(ep, [*window, *later], R_enu_odom)
                return
        # the fixes' stamps increase (``intake``): those before the onset come first
        t_ns, p, a, C = seq.arrays()
        nb = int(np.count_nonzero((fix.t_ns - t_ns) / NS_PER_S >= ONSET_S))  # ``seconds`` of each age
        n_on = len(seq) - nb
        if n_on < STEP_MIN_FIXES or nb < STEP_MIN_FIXES:
            return
        if seconds(fix.t_ns - seq.fixes[nb].t_ns) < 0.8 * ONSET_S:
            return
        d = _levels(p, a, R_enu_odom)
        d_be, d_on, C_be, C_on = d[:nb], d[nb:], C[:nb], C[nb:]
        # means as sums over the count: ``ndarray.mean``'s own steps, without its call overhead
        R_on = C_on.sum(axis=0) / n_on
        step = d_on.sum(axis=0) / n_on - d_be.sum(axis=0) / nb
        S = R_on / n_on
        S = S + C_be.sum(axis=0) / nb / nb + _EPS_I3
        # every test below can end it, without side effects; the one that ends it at most fixes
        # (no step) comes first
        if mahalanobis_sq(step, S) <= chi2_threshold(STEP_CONFIDENCE, 3):
            return
        if not (_rigid_within_noise(d_be, C_be) and _rigid_within_noise(d_on, C_on)):
            return  # not rigid on one side (a burst, a turn the odometry gets wrong)
        half = n_on // 2  # the onset all after the step: its halves agree
        S_h = R_on * (1.0 / half + 1.0 / (n_on - half))
        if mahalanobis_sq(d_on[:half].mean(axis=0) - d_on[half:].mean(axis=0), S_h) > self._threshold():
            return
        before, onset = list(islice(seq.fixes, nb)), list(islice(seq.fixes, nb, None))
        if mahalanobis_sq(step, S + onset[0].cov_pred_m2) <= self._threshold():
            return  # the prediction's uncertainty at the step explains it
        if self._returns_from_episode(step, S + onset[0].cov_pred_m2, onset[0].t_ns, fix.piece_id):
            return
        tail = [f for f in onset if seconds(fix.t_ns - f.t_ns) < 1.0]
        m, S_m = _mean_offset(tail)  # the offset as the estimate sees it now (partly absorbed)
        ep = BiasEpisode(onset[0].t_ns, fix.piece_id, m, S_m, step)
        window = [*before, *onset[:-1]]  # the fix observed now is judged next, as the episode's
        if self.run and self._step is None:
            self._pending = (ep, window)  # a run in progress: its own onset test first
            return
        if self.run and self._step is False:
            return  # the run in progress was judged not a step: re-anchoring decides it
        self._start_seen_on_odometry(ep, window, R_enu_odom)

    def _start_seen_on_odometry(self, ep: BiasEpisode, window: list[OdomFix], R_enu_odom: np.ndarray) -> None:
        """Start the episode of a step seen in ``window`` (the fixes before and after it): the
        step is placed where it splits the window best (the test fires as soon as enough of the
        onset is past the step, so the onset's first fixes may still be from before it), and
        measured between the ``STEP_REF_S`` of fixes on each side of that place."""
        k = _split_at_step(_odom_levels(window, R_enu_odom), window)
        t_step = window[k].t_ns
        self._clean = [f for f in window[:k] if seconds(t_step - f.t_ns) <= STEP_REF_S]
        self._after = list(window[k:])
        d = _odom_levels([*self._clean, *self._after], R_enu_odom)
        self._step_now = d[len(self._clean) :].mean(axis=0) - d[: len(self._clean)].mean(axis=0)
        self.episode = replace(ep, t0_ns=t_step, step_m=self._step_now)
        self._level = deque(self._after)
        self._level_back = []
        self._step_confirmed = False
        d_w = _odom_levels(window, R_enu_odom)
        named = _nearer_after(window[k:], d_w[k:], d_w[:k].mean(axis=0))
        self._onset = EpisodeOnset(t_step, self._step_now, named)
        self._step = True
        self.held += 1
        self.steps_seen += 1
        # the refusals from the step on are the receiver's: no hindsight test passes them later
        self._hindsight = deque(h for h in self._hindsight if h.t_ns < t_step)

    def _judge_seen_on_odometry(self, t_ns: int, innovation_m: np.ndarray) -> tuple[float, float] | None:
        """A fix while an episode seen against the odometry holds: the step is measured again
        against the odometry; with a rigid recent offset of refusals (the episode refuses all
        its fixes, so it soon has one) the step-back vote is the one against the recent
        estimate, by that step (the offset against the odometry: the step's fused fixes made
        the innovations smaller, not the receiver's offset), else the vote against the
        odometry. Returns both statistics, or None when the episode ended."""
        odom = self._odom_episode_refusal(t_ns)
        if self.episode is None:
            return None
        tracked = self._tracked_offset()
        if tracked is None or self._step_now is None:
            return odom
        self._level_back = []  # the vote against the estimate decides
        d_bias, d_clean, ended = self._vote_back(t_ns, innovation_m, tracked, self._step_now)
        if ended and len(self._back) >= END_ODOM_FIXES and self._stepped_back(self._back_shift(tracked)):
            self._end_episode(t_ns)
            return None
        return d_bias, d_clean

    def _odom_episode_refusal(self, t_ns: int) -> tuple[float, float] | None:
        """For an episode seen against the odometry: the statistics of the fix just observed
        to the episode's level and to that level less its step (``END_FIXES`` in a row, their
        mean), or None when it ended the episode (or is not the fix observed)."""
        ep = self.episode
        assert ep is not None and ep.step_m is not None, "only called while such an episode holds"
        if self._last is None or self._last[0].t_ns != t_ns or not self._level:
            return None
        fix, R = self._last
        back = [*self._level_back, fix]
        d = _odom_levels([*self._level, *back], R)
        nl = len(self._level)
        level = d[:nl].mean(axis=0)
        r = d[nl:].mean(axis=0)
        step = ep.step_m if self._step_now is None else self._step_now
        R_fix = np.mean([f.cov_enu_m2 for f in back], axis=0) / len(back)
        S = R_fix + np.mean([f.cov_enu_m2 for f in self._level], axis=0) / len(self._level) + 1e-9 * np.eye(3)
        d_bias = mahalanobis_sq(r - level, S)
        d_clean = mahalanobis_sq(r - (level - step), S)
        if d_bias < d_clean:
            self._level_back = []
            self._level.extend(back)
            while self._level and seconds(t_ns - self._level[0].t_ns) > BEFORE_S:
                self._level.popleft()
            if not self._measure_step(back, R):
                self._end_episode(t_ns)  # measured fully, the step is within the fixes' noise
                return None
            return d_bias, d_clean
        self._level_back = back
        if len(back) >= END_ODOM_FIXES and self._stepped_back((r - level, S)):
            self._end_episode(t_ns)
            return None
        return d_bias, d_clean

    def _stepped_back(self, shift: tuple[np.ndarray, np.ndarray]) -> bool:
        """Whether the fixes stepping back (their mean shift from the episode's level and its
        covariance from the fixes' noise) moved beyond that noise as surely as a step that starts
        an episode (``STEP_CONFIDENCE``): nearer the level less the step is not enough when the
        step is underestimated (its fixes' noise) or the level is off by the noise of its own
        last seconds."""
        m, S = shift
        return mahalanobis_sq(m, S + 1e-9 * np.eye(3)) > chi2_threshold(STEP_CONFIDENCE, 3)

    def _back_shift(self, tracked: tuple[np.ndarray, np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """The fixes stepping back against the recent estimate: their mean innovation less the
        tracked offset, and its covariance from the fixes' noise."""
        m, S, R = tracked
        n = len(self._back)
        return np.mean([b[1] for b in self._back], axis=0) - m, R / n + S

    def _measure_step(self, judged: list[OdomFix], R_enu_odom: np.ndarray) -> bool:
        """Fixes judged the receiver's in the first ``STEP_REF_S`` of the episode measure its
        step; the first one after them confirms it: returns False when the step, measured
        fully, is no longer beyond the fixes' noise (at ``STEP_CONFIDENCE``: the detector's
        first look, a few fixes after it, was chance)."""
        ep = self.episode
        assert ep is not None, "only called while an episode holds"
        if self._step_confirmed or not self._clean:
            return True
        new = [f for f in judged if seconds(f.t_ns - ep.t0_ns) <= STEP_REF_S]
        self._after.extend(new)
        d = _odom_levels([*self._clean, *self._after], R_enu_odom)
        nc = len(self._clean)
        self._step_now = d[nc:].mean(axis=0) - d[:nc].mean(axis=0)
        if len(new) == len(judged):
            return True
        self._step_confirmed = True
        S = np.mean([f.cov_enu_m2 for f in self._clean], axis=0) / nc
        S = S + np.mean([f.cov_enu_m2 for f in self._after], axis=0) / len(self._after)
        return mahalanobis_sq(self._step_now, S + 1e-9 * np.eye(3)) > chi2_threshold(STEP_CONFIDENCE, 3)

    def passed_test(self, fix: PassedFix) -> None:
        """A fix passed the chi-square test against the odometry's prediction."""
        self._before.append(fix)
        while self._before and seconds(fix.t_ns - self._before[0].t_ns) > BEFORE_S:
            self._before.popleft()

    def refused(self, fix: RejectedFix, keep: RefusedFix | None) -> None:
        """A chi-square refusal; ``keep``: also keep it for the hindsight test."""
        ep = self.episode
        if ep is not None and ep.step_m is not None:
            keep = None  # the receiver's: not kept for the hindsight test
            if self._last is not None and self._last[0].t_ns == fix.t_ns and self._last_judged != fix.t_ns:
                self._last_judged = fix.t_ns
                if self._judge_seen_on_odometry(fix.t_ns, fix.innovation_m) is None and self.episode is None:
                    self.run.clear()
        elif self.episode is not None and self._back and fix.t_ns != self._back[-1][0]:
            # a chi-square refusal while fixes step back: it votes too; once they have, the
            # offset is gone and what follows is a new run (the estimate's own drift)
            tracked = self._tracked_offset()
            if tracked is not None and self._vote_back(fix.t_ns, fix.innovation_m, tracked)[2]:
                self._end_episode(fix.t_ns)
                self.run.clear()
        if not self.run:
            self._run_before = [b for b in self._before if seconds(fix.t_ns - b.t_ns) <= BEFORE_S]
            # the first refusal of an episode seen against the odometry: the run is the episode's
            self._step = True if ep is not None and ep.step_m is not None and self.episode is ep else None
        self.run.append(fix)
        self._accepted_run = 0
        if keep is not None:
            self._hindsight.append(keep)
            lag_ns = int(self.config.smoother_lag_s * 1e9)  # older ones cannot be fused any more
            while self._hindsight and fix.t_ns - self._hindsight[0].t_ns > lag_ns:
                self._hindsight.popleft()

    def passed(self) -> None:
        """A fix passed the chi-square test (or had none): the run of refusals is over."""
        self.run.clear()

    def fused(self) -> bool:
        """A fix was fused; returns whether the hindsight test is due."""
        self._accepted_run += 1
        return bool(self._hindsight) and self._accepted_run % self.config.gating.hindsight_after_fixes == 0

    def stuck(self, phi: int, piece: OdomPiece | None) -> bool:
        """GNSS has disagreed with the estimate for ``reanchor_after_s``, consistently: we are
        wrong, unless the run began with a step of the fixes that the estimate's drift does not
        explain yet (module docstring)."""
        run = self.run
        c = self.config
        if run and self._step is None and seconds(run[-1].t_ns - run[0].t_ns) >= ONSET_S:
            self._step = self._began_with_step(piece)
            self._pending = None  # the run's onset test decides
            self.held += int(self._step)
            if self._step and piece is not None:
                m, S = _mean_offset([r for r in run if seconds(r.t_ns - run[0].t_ns) <= ONSET_S])
                self.episode = BiasEpisode(run[0].t_ns, piece.id, m, S)
                self._onset = self._place_run_step(run[0].t_ns) or EpisodeOnset(run[0].t_ns, m, ())
        duration_s = seconds(run[-1].t_ns - run[0].t_ns) if run else 0.0
        if not run or duration_s < c.reanchor_after_s or len(run) < 10:
            return False
        if not (phi and piece is not None and piece.in_graph):
            return False
        if self._back:
            return False  # fixes are stepping back by the episode's offset: wait for their vote
        fits = self._offset_fit_ns
        if self.episode is not None and fits is not None and fits >= self.episode.t0_ns:
            # the episode's fixes fit its offset state (the receiver's offset is rigid, the
            # estimate holds to the odometry): not re-anchored onto them unless held too long
            if seconds(run[-1].t_ns - fits) <= BEFORE_S and duration_s < c.reanchor_max_s:
                return False
        recent = np.array([r.innovation_m for r in run if seconds(run[-1].t_ns - r.t_ns) <= 3.0])
        spread = float(np.sqrt(np.mean(np.sum((recent - recent.mean(axis=0)) ** 2, axis=1))))
        sigma = float(np.sqrt(np.mean([np.trace(r.cov_enu_m2) for r in run[-len(recent) :]])))
        if spread > 2.0 * sigma:
            return False
        recent_fixes = self.recent()
        # an episode seen against the odometry itself is judged there, fix by fix (``observe``):
        # the estimate's drift since does not bear on it
        seen_on_odometry = self.episode is not None and self.episode.step_m is not None
        if (
            not self._step
            or duration_s >= c.reanchor_max_s
            or (not seen_on_odometry and (not self._rigid(recent_fixes) or self._drift_explains(recent_fixes)))
        ):
            self._end_episode(run[-1].t_ns, reanchored=True)
            return True
        return False

    def _place_run_step(self, t_run_ns: int) -> EpisodeOnset | None:
        """A run judged a step by its onset test: the step placed and measured on the fixes
        against the odometry (``_split_at_step`` over the window of ``observe``: unlike the run's
        innovations, those levels do not carry the prediction's error at the onset); the fixes
        that passed the gate between that place and the run's first refusal are the step's when
        each one's level is nearer the mean level of the fixes after the place than that of
        those before (with its own covariance). None when the window is too short or the step
        is placed away from the run's start (more than ``BEFORE_S`` before it or ``ONSET_S`` after)."""
        window = list(self._seq.fixes)
        if self._last is None or len(window) < 2 * STEP_SIDE_MIN_FIXES:
            return None
        R = self._last[1]
        d = _odom_levels(window, R)
        k = _split_at_step(d, window)
        t_step = window[k].t_ns
        if not -BEFORE_S <= seconds(t_step - t_run_ns) <= ONSET_S:
            return None
        named = _nearer_after(window[k:], d[k:], d[:k].mean(axis=0))
        named = tuple(f for f in named if f.t_ns < t_run_ns)
        step = d[k:].mean(axis=0) - d[:k].mean(axis=0)
        return EpisodeOnset(t_step, step, named)

    def _end_episode(self, t_ns: int, reanchored: bool = False) -> None:
        self._back = []
        self._level_back = []
        if self.episode is not None:
            self._ended = (t_ns, self.episode, reanchored)
        self.episode = None

    def _rigid(self, recent: list[RejectedFix]) -> bool:
        """Whether the recent offset is still the onset's, within the fixes' noise and the
        prediction's growth since (unscaled: the graph's own, the more permissive): a receiver's
        offset against healthy odometry stays put; one that keeps growing says the odometry is
        not as healthy as it looks (a skid-steer's heading in a turn), and we are wrong."""
        ep = self.episode
        P_start, P_now = self.run[0].cov_pred_m2, recent[-1].cov_pred_m2
        if ep is None or P_start is None or P_now is None:
            return True
        m, S = _mean_offset(recent)
        S = S + ep.offset_cov_m2 + self._drift.growth(P_start, P_now) + 1e-9 * np.eye(3)
        return mahalanobis_sq(m - ep.offset_m, S) <= self._threshold()

    def episode_refusal(
        self, t_ns: int, innovation_m: np.ndarray, cov_innovation_m2: np.ndarray, piece: OdomPiece | None
    ) -> str | None:
        """While a run that began with a step of the fixes lasts (``reanchor_max_s`` at most, on
        its piece), a fix that passed the chi-square test is still the receiver's unless it steps
        back by the episode's offset: nearer the recent refusals' mean innovation (the offset as
        seen from the estimate now, which drifts on the odometry alone, possibly towards the
        biased fixes) than that mean less the onset's offset (the receiver's offset gone), with
        the fixes' own noise, ``END_FIXES`` in a row (their mean; the earlier ones are refused).
        Without a rigid recent offset to compare with (fewer than
        ``TRACK_MIN_FIXES`` refusals in the last 3 s, or spread beyond twice their sigma, as in
        a multipath burst), nearer the onset's offset than zero with the gate's covariance.
        Returns the reason to refuse it, else None (and the episode is over)."""
        ep = self.episode
        if ep is None:
            return None
        if piece is None or piece.id != ep.piece_id or seconds(t_ns - ep.t0_ns) > self.config.reanchor_max_s:
            self._end_episode(t_ns)
            return None
        if ep.step_m is not None:
            self._last_judged = t_ns
            stats = self._judge_seen_on_odometry(t_ns, innovation_m)
            if stats is None:
                return None  # the episode ended (or the fix was not observed against the odometry)
            return self._episode_reason(t_ns, stats[0], stats[1], "stepping back against the odometry")
        tracked = self._tracked_offset()
        if tracked is None:
            d_bias = mahalanobis_sq(innovation_m - ep.offset_m, cov_innovation_m2 + ep.offset_cov_m2)
            d_clean = mahalanobis_sq(innovation_m, cov_innovation_m2)
            if d_bias >= d_clean:
                self._end_episode(t_ns)
                return None
            return self._episode_reason(t_ns, d_bias, d_clean, "to the prediction")
        # both hypotheses against the same, recent, estimate: the fixes' own noise decides, over
        # END_FIXES fixes in a row (one fix 1.5 sigma off would end it by chance)
        d_bias, d_clean, ended = self._vote_back(t_ns, innovation_m, tracked)
        if ended:
            self._end_episode(t_ns)
            return None
        return self._episode_reason(t_ns, d_bias, d_clean, "without it")

    def _vote_back(
        self,
        t_ns: int,
        innovation_m: np.ndarray,
        tracked: tuple[np.ndarray, np.ndarray, np.ndarray],
        offset_m: np.ndarray | None = None,
    ) -> tuple[float, float, bool]:
        """Add a fix to the fixes in a row that step back by the episode's offset, or clear them
        when it does not; returns both statistics of their mean and whether ``END_FIXES`` of
        them do."""
        ep = self.episode
        assert ep is not None, "only called while an episode holds"
        m, S, R = tracked
        back = self._back = [*self._back, (t_ns, innovation_m)]
        n = len(back)
        r = np.mean([b[1] for b in back], axis=0)
        S = R / n + S + ep.offset_cov_m2
        d_bias = mahalanobis_sq(r - m, S)
        d_clean = mahalanobis_sq(r - (m - (ep.offset_m if offset_m is None else offset_m)), S)
        if d_bias < d_clean:
            self._back = []
        return d_bias, d_clean, d_bias >= d_clean and n >= END_FIXES

    def _episode_reason(self, t_ns: int, d_bias: float, d_clean: float, other: str) -> str:
        ep = self.episode
        assert ep is not None, "only called while an episode holds"
        self.episode_refused += 1
        return (
            f"receiver offset {float(np.linalg.norm(ep.offset_m)):.1f} m for {seconds(t_ns - ep.t0_ns):.1f} s "
            f"against healthy odometry (chi2 {d_bias:.1f} to it; {d_clean:.1f} {other})"
        )

    def _tracked_offset(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The mean innovation of the run's last 3 s, its covariance from the fixes' noise and
        that noise (one fix's), when they are enough and agree with each other (a rigid
        offset), else None."""
        pending = {b[0] for b in self._back}  # the fixes stepping back are not the offset's
        recent = [f for f in self.recent() if f.t_ns not in pending] if self.run else []
        if len(recent) < TRACK_MIN_FIXES:
            return None
        if not _rigid_within_noise(
            np.array([f.innovation_m for f in recent]), np.array([f.cov_enu_m2 for f in recent])
        ):
            return None
        m, S = _mean_offset(recent)
        return m, S, S * len(recent)

    def _threshold(self) -> float:
        return chi2_threshold(self.config.gating.chi2_confidence, 3)

    def _began_with_step(self, piece: OdomPiece | None) -> bool:
        """Whether the run's first ``ONSET_S`` of refusals jumped away from the fixes that passed
        just before it on the same piece, to an offset the prediction's covariance then does not
        explain."""
        run = self.run
        onset = [r for r in run if seconds(r.t_ns - run[0].t_ns) <= ONSET_S and r.cov_pred_m2 is not None]
        before = [b for b in self._run_before if piece is not None and b.piece_id == piece.id]
        if not onset or not before or run[0].cov_pred_m2 is None:
            return False  # nothing to compare with (after an outage, a new piece): not a step
        m_on, S_on = _mean_offset(onset)
        m_be, S_be = _mean_offset(before)
        growth = self._drift.growth(before[-1].cov_pred_m2, run[0].cov_pred_m2)
        S_step = S_on + S_be + growth + 1e-9 * np.eye(3)
        if self._returns_from_episode(m_on - m_be, S_step, run[0].t_ns, piece.id if piece is not None else None):
            return False
        thr = self._threshold()
        jumped = mahalanobis_sq(m_on - m_be, S_step) > thr
        unexplained = mahalanobis_sq(m_on, S_on + run[0].cov_pred_m2) > thr
        return bool(jumped and unexplained)

    def _returns_from_episode(self, step_m: np.ndarray, cov_m2: np.ndarray, t_ns: int, piece_id: int | None) -> bool:
        """Whether a step (``cov_m2`` its covariance) goes back along the last episode's offset, on
        its piece (or the piece its re-anchoring started) and within ``reanchor_max_s`` of its
        end: some positive multiple of the offset taken off explains it within that covariance
        and the offset's (gate's confidence). That is the receiver's offset ending, seen from an
        estimate that drifted (or was pulled, or re-anchored) towards it meanwhile: not a new
        episode, the run re-anchors as any other. A step across the offset (a new receiver
        offset a few seconds after a burst's end) is not one."""
        if self._ended is None or piece_id is None:
            return False
        t_end, ep, reanchored = self._ended
        same_piece = piece_id == ep.piece_id or (reanchored and piece_id > ep.piece_id)
        if not same_piece or seconds(t_ns - t_end) > self.config.reanchor_max_s:
            return False
        v = ep.offset_m if ep.step_m is None else ep.step_m
        W = np.linalg.inv(cov_m2 + ep.offset_cov_m2 + 1e-9 * np.eye(3))
        vWv = float(v @ W @ v)
        alpha = -float(v @ W @ step_m) / vWv if vWv > 0.0 else 0.0
        if not alpha > 0.0:
            return False
        r = step_m + alpha * v
        return float(r @ W @ r) <= self._threshold()

    def _drift_explains(self, recent: list[RejectedFix]) -> bool:
        """Whether the estimate's uncertainty now, its growth since the run began scaled by the
        measured drift, explains the recent offset."""
        P_start, P_now = self.run[0].cov_pred_m2, recent[-1].cov_pred_m2
        if P_start is None or P_now is None:
            return True
        m, S = _mean_offset(recent)
        return mahalanobis_sq(m, self._drift.honest(P_start, P_now) + S) <= self._threshold()

    def recent(self) -> list[RejectedFix]:
        """The refusals of the last 3 s of the run (what re-anchoring moves onto)."""
        return [r for r in self.run if seconds(self.run[-1].t_ns - r.t_ns) <= 3.0]

    def regate(self, piece: OdomPiece | None) -> list[HindsightPass]:
        """Test the kept refusals again against the estimate as it is now (module docstring);
        fuses those that pass and returns them with the statistic they passed with."""
        gate = self.config.gating
        w = self._writer
        L = w.lever_now()
        items, stats = [], []
        for item in self._hindsight:
            if piece is None or item.piece_id != piece.id:
                continue
            tie = w.fix_tie(item.t_ns)
            T_kf = None if tie is None else w.estimate_in_window(tie.keyframe)
            if tie is None or T_kf is None:
                continue
            T = T_kf @ tie.T_kf_fix
            P = w.antenna_cov(T[:3, :3], L)
            items.append(item)
            stats.append(
                mahalanobis_sq(
                    item.p_enu_m - (T[:3, :3] @ L + T[:3, 3]), item.cov_enu_m2 if P is None else item.cov_enu_m2 + P
                )
            )
        keep: deque[RefusedFix] = deque()
        accepted: list[HindsightPass] = []
        p = gate.chi2_window
        thr = [chi2_threshold(gate.chi2_confidence, 3 * n) for n in range(1, p + 1)]  # by run length
        for j, item in enumerate(items):
            # every run of up to p consecutive refused fixes that contains j (shorter at the ends)
            wins = [stats[a : a + p] for a in range(max(0, j - p + 1), j + 1)]
            if stats[j] > thr[0] or not any(sum(win) <= thr[len(win) - 1] for win in wins):
                keep.append(item)
                continue
            if not w.attach(item.t_ns, item.p_enu_m, item.cov_enu_m2, note_motion=False):
                continue
            accepted.append(HindsightPass(item, stats[j], thr[0]))
            self.hindsight_accepted += 1
        self._hindsight = keep
        return accepted
