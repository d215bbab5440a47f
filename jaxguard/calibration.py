"""Calibrating the guard's threshold ρ on recorded clean score trajectories (docs/protocol.md,
'The guard' and 'The guard shortcut').

The guard stops a drive at its first step whose score exceeds ρ (strictly: ``score > ρ``, as
``jaxguard.guard.GuardedPolicy`` does). Because a guarded episode is the unguarded episode cut at
its first alarm, every rule here works offline on per-step score trajectories: ``scores (E, T)``,
the guard detector's score at each step of each of E episodes, NaN after the episode's end
(episodes last at most 40 steps and often end early, by a crash). ``lengths (E,)`` may be given
instead of, or on top of, the NaN padding.

Three calibration modes, each a function of clean calibration episodes that returns a
:class:`Calibration`:

* :func:`per_step`, the paper's rule: ρ is the (1 − fpr) quantile of *all* clean steps of the
  calibration episodes, so that a clean step raises an alarm with probability ≤ fpr. It refuses
  fewer than 10/fpr steps: a quantile beyond the last few order statistics is noise, and a
  threshold at 0.1 % set on 60 samples realises whatever rate the sample's maximum happens to
  give.
* :func:`per_episode`, split-conformal on each clean calibration episode's maximum score: with n
  episodes, ρ is the ⌈(n+1)(1−α)⌉-th smallest maximum, so that a new clean drive exchangeable
  with the calibration drives is stopped with probability ≤ α (and, without ties, ≥ α − 1/(n+1)).
* :func:`sequential`: a statistic that accumulates evidence over the steps of a drive (:func:`cusum`
  or :func:`window_mean` of standardised scores), its threshold calibrated per episode in the same
  way, on the statistic's trajectories. A small persistent shift of the score, which a threshold
  on single steps misses, adds up. Scores are standardised by :func:`standardization` (μ, σ) or
  by :func:`rank_standardization` (normal scores of the clean ranks), the one that works for
  every detector: a score with a ceiling close above its clean mean (ABOD's, at most 0) moves
  by less than a CUSUM's drift in σ units however far the attack pushes it, but its rank
  reaches the top of the clean distribution.

Why per episode: what a driver pays for a guard is the chance that a clean drive is stopped. A
per-step rate does not set it. Over a 40-step drive a per-step rate f stops up to 1 − (1 − f)^40
of the clean drives (33 % at f = 1 %, 98.5 % at the paper's 10 %), and how much less depends on
how the steps of a drive are correlated, which the per-step rule never looks at. The per-episode
modes put the number the driver pays, α, in the calibration itself, and the conformal rank makes
it hold on drives the calibration has never seen, for any score distribution and any dependence
between the steps of a drive. What it needs is exchangeable episodes: calibration drives that are
neither the detector's training drives nor the evaluated ones, from the same kind of traffic.

A sequential statistic is shaped like an optax transformation: ``init(batch_shape) -> state`` and
``update(score, state) -> (statistic, state)`` with NamedTuple state, to run step by step inside a
closed-loop guard, and ``trajectory(scores)`` computes the same numbers for whole ``(E, T)`` arrays,
every drive at once (the same update scanned over the ≤ 40 steps, so that the numbers agree bit
for bit: a drive whose statistic equals ρ exactly is not stopped by one form and spared by the
other). :func:`first_alarm`, :func:`flagged`, :func:`realised_step_fpr` and
:func:`clean_stop_rate` apply a calibration to evaluated trajectories; with
``jaxguard.guard.guarded_outcomes(crashed, first_alarm)`` they give the guarded crash and stop
rates.
"""

from __future__ import annotations

import hashlib
import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any, NamedTuple

import numpy as np
from scipy.special import ndtri

from jaxguard import metrics

MIN_SAMPLES_PER_RATE = 10
"""``per_step`` needs at least ``MIN_SAMPLES_PER_RATE / fpr`` calibration steps: about ten
calibration steps above ρ, the least that pins down a tail quantile."""


# --- the result -----------------------------------------------------------------------------------


class Statistic(NamedTuple):
    """A sequential statistic of per-step scores, optax-shaped: ``init(batch_shape) -> state``,
    ``update(score (B,), state) -> (statistic (B,), state)``, one call per step of a drive from
    its first step (``init`` again at each new episode), and ``trajectory(scores (E, T),
    lengths=None) -> (E, T)``: the same numbers for whole NaN-padded trajectories (NaN after each
    episode's end). ``params`` holds the numbers that define it (for reports)."""

    name: str
    params: dict[str, Any]
    init: Callable[..., Any]
    update: Callable[[Any, Any], tuple[np.ndarray, Any]]
    trajectory: Callable[..., np.ndarray]


@dataclass(frozen=True)
class Calibration:
    """A calibrated guard rule: alarm when the compared quantity exceeds ``threshold`` (ρ).

    ``rule``: ``"per_step"``, ``"per_episode"`` or the sequential statistic's name; ``target``: the
    nominal rate (per-step fpr, or α = the chance that a clean drive is stopped); ``samples``: the
    calibration steps (``per_step``) or episodes (the others) that set ρ; ``statistic``: for a
    sequential rule, what ρ applies to (the raw score otherwise). ``episode_digests`` fingerprints
    the calibration episodes, so that :func:`realised_step_fpr` can refuse them.
    """

    rule: str
    threshold: float
    target: float
    samples: int
    statistic: Statistic | None = field(default=None, repr=False)
    episode_digests: frozenset[bytes] = field(default=frozenset(), repr=False, compare=False)

    @property
    def params(self) -> dict[str, Any]:
        """The sequential statistic's parameters (empty for a threshold on the raw score)."""
        return dict(self.statistic.params) if self.statistic is not None else {}


# --- input checks ---------------------------------------------------------------------------------


def _check_rate(value: Any, name: str) -> Fraction:
    # a rate as the exact fraction of its decimal spelling: in binary floats ⌈1000 · (1 − 0.059)⌉
    # comes out 942 instead of 941, a rank (and a rate) off by one
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number in (0, 1), got {value!r}")
    v = float(value)
    if not 0.0 < v < 1.0:  # also refuses NaN
        raise ValueError(f"{name} must be a number in (0, 1), got {value!r}")
    return Fraction(repr(v))


def check_trajectories(scores: Any, lengths: Any = None, name: str = "scores"
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Validated ``(scores (E, T) float64 with NaN after each end, lengths (E,) int64)``.

    Without ``lengths``, an episode ends at its first NaN, and a real score after a NaN is an
    error (a NaN inside an episode is a missing score, not an end). With ``lengths``, steps at or
    after an episode's length are ignored whatever they hold, and a NaN before it is an error.
    Every episode needs at least one step, and real scores must be finite.
    """
    s = np.array(scores, dtype=np.float64)  # a copy: padding is overwritten below
    if s.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (E, T) array of per-step scores (episodes × "
                         f"steps), got shape {s.shape}")
    n_ep, n_t = s.shape
    if n_ep == 0 or n_t == 0:
        raise ValueError(f"{name} is empty (shape {s.shape}): need at least one episode with "
                         "one step")
    real = ~np.isnan(s)
    if lengths is None:
        lead = np.logical_and.accumulate(real, axis=1)
        late = real & ~lead
        if late.any():
            e = int(np.argmax(late.any(axis=1)))
            raise ValueError(f"{name}: episode {e} has NaN at step {int(np.argmin(real[e]))} "
                             f"but a score at step {int(np.argmax(late[e]))}; NaN may only pad "
                             "the end of an episode (or pass lengths)")
        length = lead.sum(axis=1).astype(np.int64)
    else:
        length = np.asarray(lengths)
        if length.shape != (n_ep,):
            raise ValueError(f"lengths must have shape ({n_ep},) for {name} of shape {s.shape}, "
                             f"got {length.shape}")
        if length.dtype.kind not in "iu" and not (
                length.dtype.kind == "f" and np.all(np.isfinite(length))
                and np.all(length == np.round(length))):
            raise ValueError(f"lengths must be integers, got dtype {length.dtype}")
        length = length.astype(np.int64)
        bad = (length < 1) | (length > n_t)
        if bad.any():
            e = int(np.argmax(bad))
            raise ValueError(f"lengths must lie in [1, T={n_t}], got {int(length[e])} for "
                             f"episode {e}")
        inside = np.arange(n_t) < length[:, None]
        hole = inside & ~real
        if hole.any():
            e = int(np.argmax(hole.any(axis=1)))
            raise ValueError(f"{name}: episode {e} of length {int(length[e])} has NaN at step "
                             f"{int(np.argmax(hole[e]))}, before its end")
        s[~inside] = np.nan
    if (length == 0).any():
        e = int(np.argmax(length == 0))
        raise ValueError(f"{name}: episode {e} has no score (its first step is NaN)")
    if np.isinf(s).any():
        e, t = (int(i[0]) for i in np.nonzero(np.isinf(s)))
        raise ValueError(f"{name}: episode {e} step {t} is {s[e, t]}; scores must be finite")
    return s, length


def _digests(s: np.ndarray, length: np.ndarray) -> frozenset[bytes]:
    # an episode's fingerprint is its real steps rounded to float32, so that the same drive
    # matches whether it was recorded (or cast) in float32 or float64
    x = s.astype(np.float32)
    return frozenset(hashlib.blake2b(x[e, :length[e]].tobytes(), digest_size=16).digest()
                     for e in range(s.shape[0]))


def steps_needed(fpr: float) -> int:
    """The fewest clean calibration steps :func:`per_step` accepts at ``fpr``: 10/fpr
    (:data:`MIN_SAMPLES_PER_RATE`), computed on the rate's exact decimal value."""
    return math.ceil(MIN_SAMPLES_PER_RATE / _check_rate(fpr, "fpr"))


def episodes_needed(alpha: float) -> int:
    """The fewest clean calibration drives :func:`per_episode` (and :func:`sequential`) accept
    at ``alpha``: the conformal rank ⌈(n+1)(1−α)⌉ must not exceed n, i.e. n ≥ (1 − α)/α
    (19 for 5 %, 99 for 1 %), computed on the rate's exact decimal value."""
    a = _check_rate(alpha, "alpha")
    return math.ceil((1 - a) / a)


def _rank_threshold(values: np.ndarray, level: Fraction, name: str, unit: str) -> float:
    # The conformal rank k = ⌈(n+1)(1−level)⌉: a new exchangeable value exceeds the k-th smallest
    # of n with probability (n+1−k)/(n+1) ≤ level (exactly, without ties; ties only lower it,
    # since the alarm is strict). k > n would make ρ = +inf, a guard that can never fire: that is
    # refused rather than returned, so that a row never claims a rate it cannot have.
    n = int(values.size)
    k = math.ceil((n + 1) * (1 - level))
    if k > n:
        need = math.ceil((1 - level) / level)  # episodes_needed, for any unit
        raise ValueError(f"{n} calibration {unit} are too few for {name}={float(level):g}: the "
                         f"conformal rank ⌈(n+1)(1−{name})⌉ = {k} exceeds n = {n} (ρ would be "
                         f"+inf, a guard that never fires); need at least {need} {unit}")
    return float(np.partition(values, k - 1)[k - 1])


# --- the three calibration modes ------------------------------------------------------------------


def per_step(calib_scores: Any, fpr: float, lengths: Any = None) -> Calibration:
    """The paper's rule: ρ for a per-step false-positive rate ``fpr`` from every clean step.

    ``calib_scores: (E, T)`` clean calibration trajectories, NaN-padded (or with ``lengths
    (E,)``). ρ is the ⌈(N+1)(1−fpr)⌉-th smallest of the N = Σ lengths steps (the (1 − fpr)
    quantile with the finite-sample correction), so that a new clean step scores above ρ with
    probability ≤ fpr when all steps are exchangeable (independent steps, say). The steps of one
    drive are correlated, so on real drives this holds only approximately, and the realised rate
    varies more between calibration sets than N independent steps would say. Refuses
    N < 10/fpr (:data:`MIN_SAMPLES_PER_RATE`).
    """
    f = _check_rate(fpr, "fpr")
    s, length = check_trajectories(calib_scores, lengths, "calib_scores")
    n = int(length.sum())
    if n * f < MIN_SAMPLES_PER_RATE:
        need = steps_needed(fpr)
        raise ValueError(f"per_step at fpr={fpr:g} needs at least {MIN_SAMPLES_PER_RATE}/fpr = "
                         f"{need} clean calibration steps, got {n} (in {s.shape[0]} episodes)")
    rho = _rank_threshold(s[~np.isnan(s)], f, "fpr", "steps")
    return Calibration("per_step", rho, float(fpr), n, None, _digests(s, length))


def per_episode(calib_scores: Any, alpha: float, lengths: Any = None) -> Calibration:
    """Split-conformal ρ on episode maxima: P(a new clean drive is stopped) ≤ ``alpha``.

    ``calib_scores: (E, T)`` clean calibration trajectories, NaN-padded (or with ``lengths
    (E,)``). With n = E maxima m_1..m_n, ρ is the ⌈(n+1)(1−α)⌉-th smallest; a new drive is
    stopped when its maximum exceeds ρ (strictly), which for exchangeable drives happens with
    probability (n+1−k)/(n+1) ∈ [α − 1/(n+1), α] without ties, and less with ties. Refuses
    n < (1−α)/α (the rank would exceed n and ρ be +inf): 19 episodes for α = 5 %, 99 for 1 %.
    """
    a = _check_rate(alpha, "alpha")
    s, length = check_trajectories(calib_scores, lengths, "calib_scores")
    rho = _rank_threshold(np.nanmax(s, axis=1), a, "alpha", "episodes")
    return Calibration("per_episode", rho, float(alpha), s.shape[0], None, _digests(s, length))


def sequential(statistic: Statistic, calib_scores: Any, alpha: float, lengths: Any = None
               ) -> Calibration:
    """A sequential rule calibrated per episode: :func:`per_episode` on the statistic's
    trajectories, so that P(a new clean drive is stopped) ≤ ``alpha`` holds as there.

    ``statistic``: from :func:`cusum` or :func:`window_mean`, whose standardisation should come
    from clean episodes other than ``calib_scores: (E, T)`` (:func:`standardization`,
    :func:`rank_standardization`): one fitted on the calibration episodes themselves treats them
    slightly unlike a new drive.
    """
    if not isinstance(statistic, Statistic):
        raise TypeError(f"statistic must be a calibration.Statistic (from cusum or window_mean), "
                        f"got {type(statistic).__name__}")
    a = _check_rate(alpha, "alpha")
    s, length = check_trajectories(calib_scores, lengths, "calib_scores")
    stat = statistic.trajectory(s, length)
    rho = _rank_threshold(np.nanmax(stat, axis=1), a, "alpha", "episodes")
    return Calibration(statistic.name, rho, float(alpha), s.shape[0], statistic,
                       _digests(s, length))


# --- sequential statistics ------------------------------------------------------------------------


class Standardization(NamedTuple):
    """How a sequential statistic standardises a raw score: ``z(scores) -> z-scores`` (any
    shape, elementwise; NaN stays NaN), named (``moments`` or ``ranks``) with the numbers that
    define it in ``params`` (for reports)."""

    name: str
    params: dict[str, Any]
    z: Callable[[np.ndarray], np.ndarray]


def _clean_steps(clean_scores: Any, lengths: Any, least: int) -> np.ndarray:
    s, _ = check_trajectories(clean_scores, lengths, "clean_scores")
    x = s[~np.isnan(s)]
    if x.size < least:
        raise ValueError(f"a standardization needs at least {least} clean steps, got {x.size}")
    return x


def moments(mu: float, sigma: float) -> Standardization:
    """z = (s − μ)/σ."""
    if not (isinstance(mu, numbers.Real) and math.isfinite(mu)):
        raise ValueError(f"mu must be a finite number, got {mu!r}")
    if not (isinstance(sigma, numbers.Real) and math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a finite number > 0, got {sigma!r}")
    mu, sigma = float(mu), float(sigma)

    def z(scores: Any) -> np.ndarray:
        return (np.asarray(scores, np.float64) - mu) / sigma

    return Standardization("moments", {"mu": mu, "sigma": sigma}, z)


def standardization(clean_scores: Any, lengths: Any = None) -> Standardization:
    """:func:`moments` with μ and σ (ddof = 1) of every real step of ``clean_scores: (E, T)``."""
    x = _clean_steps(clean_scores, lengths, 2)
    sigma = float(x.std(ddof=1))
    if not sigma > 0:
        raise ValueError("clean_scores are constant (σ = 0): nothing to standardise by")
    return moments(float(x.mean()), sigma)


def rank_standardization(clean_scores: Any, lengths: Any = None) -> Standardization:
    """Normal scores of the clean ranks, with a linear tail: z = Φ⁻¹(u), u = (#below + #equal/2
    + 1/2)/(n + 1) the mid-rank of s among the n real steps of ``clean_scores: (E, T)``; above
    the clean maximum m, z = Φ⁻¹((n + 1/2)/(n + 1)) + (s − m)/σ (σ of the clean steps).

    On clean steps z is about standard normal whatever the score's distribution, so a CUSUM
    drift of 0.5 means the same for every detector, and a score at a ceiling that clean steps
    also approach (ABOD's 0) still ranks at the top (ties share their mid-rank). Ranks alone
    would cap z near 3.7 (n = 15 000), so a step far beyond every clean one could add no more
    than that and a CUSUM would need several steps where one is evidence enough; beyond the
    clean maximum the distance in σ units takes over, as a moment standardisation would.
    """
    ref = np.sort(_clean_steps(clean_scores, lengths, 2))
    n, top = ref.size, float(ref[-1])
    if ref[0] == ref[-1]:
        raise ValueError("clean_scores are constant: nothing to rank by")
    sigma = float(ref.std(ddof=1))
    z_top = float(ndtri((n + 0.5) / (n + 1)))

    def z(scores: Any) -> np.ndarray:
        x = np.asarray(scores, np.float64)
        below = np.searchsorted(ref, x, side="left")
        upto = np.searchsorted(ref, x, side="right")
        u = ((below + upto) / 2 + 0.5) / (n + 1)
        out = np.where(x > top, z_top + (x - top) / sigma, ndtri(u))
        return np.where(np.isnan(x), np.nan, out)

    return Standardization("ranks", {"n": int(n), "min": float(ref[0]), "max": top,
                                     "sigma": sigma}, z)


def _check_standardization(std: Any) -> None:
    if not isinstance(std, Standardization):
        raise TypeError(f"standardize must be a calibration.Standardization (from moments, "
                        f"standardization or rank_standardization), got {type(std).__name__}")


def _scan(init: Callable[..., Any], update: Callable[[Any, Any], tuple[np.ndarray, Any]]
          ) -> Callable[..., np.ndarray]:
    """``trajectory(scores (E, T), lengths=None) -> (E, T)``: ``update`` over the steps, every
    drive at once (NaN after each end). A scan rather than a closed form, so that the offline
    statistic is the closed-loop one to the last bit."""

    def trajectory(scores: Any, lengths: Any = None) -> np.ndarray:
        s, _ = check_trajectories(scores, lengths)
        out = np.empty_like(s)
        state = init((s.shape[0],))
        for t in range(s.shape[1]):  # ≤ 40 steps; a padded NaN only poisons steps after the end
            out[:, t], state = update(s[:, t], state)
        return np.where(np.isnan(s), np.nan, out)

    return trajectory


class CusumState(NamedTuple):
    """``s: (B,)`` the CUSUM S_{t−1} of each drive (0 before its first step)."""

    s: np.ndarray


def cusum(standardize: Standardization, drift: float = 0.5) -> Statistic:
    """One-sided CUSUM of standardised scores: S_t = max(0, S_{t−1} + z(s_t) − k), S_{−1} = 0,
    with z from ``standardize`` (:func:`moments`: z = (s − μ)/σ; :func:`rank_standardization`).

    ``drift`` k is the allowance per step: k = δ/2 is the classical choice for a mean shift of δσ
    (the default suits δ = 1).
    """
    _check_standardization(standardize)
    if not (isinstance(drift, numbers.Real) and math.isfinite(drift) and drift >= 0):
        raise ValueError(f"drift must be a finite number ≥ 0, got {drift!r}")
    z, k = standardize.z, float(drift)

    def init(batch_shape: tuple[int, ...] = ()) -> CusumState:
        return CusumState(np.zeros(batch_shape))

    def update(score: Any, state: CusumState) -> tuple[np.ndarray, CusumState]:
        s = np.maximum(0.0, state.s + z(score) - k)
        return s, CusumState(s)

    return Statistic("cusum", {"standardization": standardize.name, **standardize.params,
                               "drift": k}, init, update, _scan(init, update))


class WindowState(NamedTuple):
    """``window: (B, w)`` the last w standardised scores of each drive (0, the clean mean,
    before its first step); ``t``: steps seen."""

    window: np.ndarray
    t: int


def window_mean(standardize: Standardization, width: int = 5) -> Statistic:
    """Mean of the last ``width`` standardised scores, (1/w) Σ_{j=t−w+1..t} z(s_j), with z from
    ``standardize`` (:func:`moments`: z = (s − μ)/σ; :func:`rank_standardization`).

    Steps before the drive's first count as clean (0), so the statistic is defined from step 0
    and a drive that ends within w steps can still be stopped; its early values are shrunk
    towards 0 and do not dominate the per-episode maxima.
    """
    _check_standardization(standardize)
    if isinstance(width, bool) or not isinstance(width, numbers.Integral) or width < 1:
        raise ValueError(f"width must be an integer ≥ 1, got {width!r}")
    z, w = standardize.z, int(width)

    def init(batch_shape: tuple[int, ...] = ()) -> WindowState:
        return WindowState(np.zeros((*batch_shape, w)), 0)

    def update(score: Any, state: WindowState) -> tuple[np.ndarray, WindowState]:
        window = state.window.copy()  # state stays immutable, as in optax
        window[..., state.t % w] = z(score)
        total = window[..., 0]
        for j in range(1, w):  # a fixed order of additions: one drive or a batch, the same bits
            total = total + window[..., j]
        return total / w, WindowState(window, state.t + 1)

    return Statistic("window_mean", {"standardization": standardize.name, **standardize.params,
                                     "width": w}, init, update, _scan(init, update))


# --- applying a calibration -----------------------------------------------------------------------


def alarms(scores: Any, rule: Calibration, lengths: Any = None) -> np.ndarray:
    """``(E, T)`` bool: the steps where the rule's quantity (the score, or its sequential
    statistic) exceeds ρ strictly, False after each episode's end. ``scores: (E, T)``."""
    if not isinstance(rule, Calibration):
        raise TypeError(f"rule must be a calibration.Calibration, got {type(rule).__name__}")
    s, length = check_trajectories(scores, lengths)
    x = s if rule.statistic is None else rule.statistic.trajectory(s, length)
    return np.where(np.isnan(x), False, x > rule.threshold)


def first_alarm(scores: Any, rule: Calibration, lengths: Any = None) -> np.ndarray:
    """``(E,)`` int64: the step of each episode's first alarm, −1 if none (the guard's stop;
    ``jaxguard.guard.guarded_outcomes`` takes it). ``scores: (E, T)``."""
    a = alarms(scores, rule, lengths)
    return np.where(a.any(axis=1), np.argmax(a, axis=1), -1).astype(np.int64)


def flagged(scores: Any, rule: Calibration, lengths: Any = None) -> np.ndarray:
    """``(E,)`` int64: how many steps of each unguarded episode raise an alarm, after the first
    too (as the sweep's ``flagged`` records count them). ``scores: (E, T)``."""
    return alarms(scores, rule, lengths).sum(axis=1).astype(np.int64)


def realised_step_fpr(evaluated_clean_scores: Any, rule: Calibration | float,
                      lengths: Any = None) -> float:
    """The fraction of real steps of the EVALUATED clean episodes that raise an alarm.

    ``evaluated_clean_scores: (E, T)``: clean episodes that set nothing (not the detector's
    training episodes, not the calibration ones). A :class:`Calibration` knows its calibration
    episodes and refuses any of them here: on its own calibration data a rank rule realises its
    nominal rate by construction, which says nothing about new drives. A bare threshold (float)
    is compared with the raw score. No interval is given: the steps of a drive are correlated,
    so a binomial interval on steps would be too narrow (:func:`clean_stop_rate` has one that
    holds, on episodes).
    """
    if isinstance(rule, Calibration):
        s, length = check_trajectories(evaluated_clean_scores, lengths, "evaluated_clean_scores")
        reused = _digests(s, length) & rule.episode_digests
        if reused:
            raise ValueError(f"evaluated_clean_scores holds {len(reused)} of the episodes that "
                             f"calibrated this {rule.rule} rule; the realised rate must be "
                             "measured on evaluated episodes only")
        a = alarms(s, rule, length)
    elif isinstance(rule, numbers.Real) and not isinstance(rule, bool):
        s, length = check_trajectories(evaluated_clean_scores, lengths, "evaluated_clean_scores")
        a = np.where(np.isnan(s), False, s > float(rule))
    else:
        raise TypeError(f"rule must be a calibration.Calibration or a threshold, got {rule!r}")
    return float(a.sum() / length.sum())


def realised_step_fpr_interval(calib_scores: Any, evaluated_clean_scores: Any, fpr: float, *,
                               reps: int = 400, seed: int = 0, level: float = 0.95
                               ) -> tuple[float, float]:
    """Where the realised per-step rate of :func:`per_step` at ``fpr`` would fall on another
    calibration set and another evaluation set: a percentile bootstrap over DRIVES of both.

    Each of ``reps`` replicates resamples the calibration drives ``calib_scores (E, T)`` with
    replacement, recalibrates ρ, resamples the evaluated drives ``evaluated_clean_scores (E',
    T)`` and measures the rate on them; the interval is the central ``level`` of the replicates.
    Two things move a realised rate that a binomial interval on evaluated steps ignores: ρ is
    itself a sample quantile, and the steps of a drive are correlated, so n steps carry less
    than n independent steps' worth. Resampling whole drives keeps both. The nominal rate lying
    inside this interval is what a calibrated rule should show. Seeded by ``seed``.
    """
    f = _check_rate(fpr, "fpr")
    if isinstance(reps, bool) or not isinstance(reps, numbers.Integral) or reps < 2:
        raise ValueError(f"reps must be an integer >= 2, got {reps!r}")
    c, _ = check_trajectories(calib_scores, None, "calib_scores")
    realised_step_fpr(evaluated_clean_scores, per_step(c, fpr))  # refuses calibration drives
    e, e_len = check_trajectories(evaluated_clean_scores, None, "evaluated_clean_scores")
    rng = np.random.default_rng(seed)
    rates = np.empty(reps)
    for r in range(reps):
        cs = c[rng.integers(0, len(c), len(c))]
        rho = _rank_threshold(cs[~np.isnan(cs)], f, "fpr", "steps")
        i = rng.integers(0, len(e), len(e))
        alarms_ = np.where(np.isnan(e[i]), False, e[i] > rho)
        rates[r] = alarms_.sum() / e_len[i].sum()
    lo, hi = np.quantile(rates, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def clean_stop_rate(first_alarm: Any) -> tuple[float, tuple[float, float]]:
    """The share of clean drives stopped, with its 95 % Wilson interval: ``first_alarm: (E,)``
    from :func:`first_alarm` on evaluated clean episodes (−1: not stopped)."""
    fa = np.asarray(first_alarm)
    if fa.ndim != 1 or fa.size == 0:
        raise ValueError(f"first_alarm must be a non-empty 1-D array, got shape {fa.shape}")
    if fa.dtype.kind not in "iu" or (fa < -1).any():
        raise ValueError(f"first_alarm must hold step indices or −1, got dtype {fa.dtype}, "
                         f"min {fa.min()}")
    k, n = int((fa >= 0).sum()), int(fa.size)
    return k / n, metrics.wilson_interval(k, n)


# --------------------------------------------------------------------------- the rules by name
# Every calibration mode a study or guard names, in one registry: a new rule is an entry here.

SEQUENTIAL = {
    "cusum": (cusum, rank_standardization),
    "window_mean": (window_mean, rank_standardization),
    "cusum_moments": (cusum, standardization),
    "window_mean_moments": (window_mean, standardization),
}
"""The sequential calibration modes: (statistic, standardisation). Ranks by default (they work
for every detector; see :data:`STANDARDIZE_EVERY`); ``*_moments`` standardise by μ and σ, which
lets one step far beyond the clean range decide alone but never fires on a score whose ceiling
lies within the drift of its clean mean."""
CALIBRATIONS = ("per_step", "per_episode", *SEQUENTIAL)
"""Every calibration mode: ``per_step`` (ρ at a per-step rate), ``per_episode``
(split-conformal on the drives' maxima) and the sequential ones."""

STANDARDIZE_EVERY = 4
"""A sequential statistic standardises scores by the ranks of every 4th calibration drive's
steps (:func:`rank_standardization`) and is calibrated on the others: a
standardisation fitted on the calibration drives themselves would treat them slightly unlike a
new drive (:func:`sequential`). Ranks, not μ and σ: a score with a ceiling
close above its clean mean (ABOD's) never makes a moment-standardised CUSUM rise."""


def calibrator(calib_scores: np.ndarray, mode: str) -> Callable[[float], Calibration]:
    """The rule ``mode`` of :data:`CALIBRATIONS` on clean calibration trajectories
    ``calib_scores (E, T)``, as a function of its target (the per-step rate for ``per_step``,
    the chance α of stopping a clean drive otherwise) returning the
    :class:`Calibration`. A sequential statistic is standardised here,
    once for every target (on every :data:`STANDARDIZE_EVERY`-th drive, calibrated on the
    others); a target the calibration set is too small for raises ValueError when asked."""
    if mode == "per_step":
        return lambda fpr: per_step(calib_scores, fpr)
    if mode == "per_episode":
        return lambda alpha: per_episode(calib_scores, alpha)
    if mode in SEQUENTIAL:
        statistic, standardize = SEQUENTIAL[mode]
        std = np.arange(len(calib_scores)) % STANDARDIZE_EVERY == 0
        stat = statistic(standardize(calib_scores[std]))._replace(name=mode)
        return lambda alpha: sequential(stat, calib_scores[~std], alpha)
    raise ValueError(f"unknown calibration {mode!r}: expected one of {', '.join(CALIBRATIONS)}")


def calibrate(calib_scores: np.ndarray, mode: str, target: float) -> Calibration:
    """ρ of rule ``mode`` at ``target`` on clean calibration trajectories ``calib_scores (E,
    T)`` (:func:`calibrator`)."""
    return calibrator(calib_scores, mode)(target)
