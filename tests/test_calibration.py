"""Calibration rules for the guard's ρ: per-step rates as nominal, per-episode stop rates ≤ α on
drives the calibration never saw (and not far below), a sequential rule that catches a small
persistent shift, and realised rates measured on evaluated episodes only.

Everything random is synthetic with explicit seeds; repetitions are vectorised where the API
allows and otherwise kept to cheap calls on small arrays, so the file runs in seconds."""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable

import numpy as np
import pytest
from scipy import stats

from jaxguard import calibration as cal
from jaxguard import guard, metrics

T = 40  # the paper's episode length
Z999 = 3.2905  # a 99.9 % interval: the seeds are fixed, but a reseeded run should not flake


def ar1_episodes(rng: np.random.Generator, shape: tuple[int, ...], phi: float = 0.6,
                 min_len: int = 5, t_max: int = T) -> np.ndarray:
    """``(*shape, t_max)`` stationary AR(1) score trajectories (unit marginal variance), each of a
    uniform random length in [min_len, t_max] and NaN after it: exchangeable drives whose steps
    are correlated, as a detector's scores along one drive are."""
    e = rng.standard_normal((*shape, t_max))
    x = np.empty_like(e)
    x[..., 0] = e[..., 0]
    for t in range(1, t_max):  # over steps only; every drive and repetition at once
        x[..., t] = phi * x[..., t - 1] + math.sqrt(1 - phi * phi) * e[..., t]
    length = rng.integers(min_len, t_max + 1, shape)
    x[np.arange(t_max) >= length[..., None]] = np.nan
    return x


def false_stops(calibrate: Callable[[np.ndarray], cal.Calibration], n: int, reps: int, seed: int, **episodes) -> int:
    """How many of ``reps`` fresh clean drives are stopped, each by a rule calibrated on its own
    n fresh clean drives: ``reps`` independent Bernoulli trials whose rate is the rule's
    P(a new clean drive is stopped), marginal over the calibration sample."""
    rng = np.random.default_rng(seed)
    calib = ar1_episodes(rng, (reps, n), **episodes)
    fresh = ar1_episodes(rng, (reps, 1), **episodes)
    return sum(int(cal.first_alarm(fresh[r], calibrate(calib[r]))[0] >= 0) for r in range(reps))


def conformal_rate(n: int, alpha: float) -> float:
    """(n+1−k)/(n+1), k = ⌈(n+1)(1−α)⌉: the exact stop rate of the conformal ρ without ties."""
    k = math.ceil(round((n + 1) * (1 - alpha), 9))
    return (n + 1 - k) / (n + 1)


# --- per_episode: split-conformal on episode maxima -----------------------------------------------


def test_per_episode_is_the_conformal_order_statistic():
    rng = np.random.default_rng(0)
    x = ar1_episodes(rng, (20,))
    m = np.sort(np.nanmax(x, axis=1))
    c = cal.per_episode(x, 0.1)  # k = ⌈21 · 0.9⌉ = 19
    assert (c.rule, c.threshold, c.target, c.samples) == ("per_episode", m[18], 0.1, 20)
    assert cal.per_episode(x[:19], 0.05).threshold == np.nanmax(x[:19])  # k = 19 = n: the max
    # the same drives given by lengths, with garbage after the ends, calibrate the same ρ
    length = (~np.isnan(x)).sum(axis=1)
    assert cal.per_episode(np.nan_to_num(x, nan=1e6), 0.1, lengths=length).threshold == m[18]
    # the rank is exact for a decimal α: in floats, 1000 · (1 − 0.059) rounds up to 941.0000…01
    y = rng.standard_normal((999, 1))
    assert cal.per_episode(y, 0.059).threshold == np.sort(y[:, 0])[940]


def test_per_episode_refuses_when_the_rank_exceeds_n():
    """n < (1−α)/α would need ρ = +inf, a guard that can never fire: refused, naming the need."""
    x = ar1_episodes(np.random.default_rng(1), (19,))
    cal.per_episode(x, 0.05)  # 19 episodes: exactly enough for 5 %
    with pytest.raises(ValueError, match=r"18 calibration episodes .* alpha=0.05.* = 19 exceeds "
                                         r"n = 18.*need at least 19 episodes"):
        cal.per_episode(x[:18], 0.05)
    with pytest.raises(ValueError, match="need at least 99 episodes"):
        cal.per_episode(x, 0.01)


@pytest.mark.slow
@pytest.mark.parametrize(("n", "alpha", "phi"), [(19, 0.05, 0.6), (49, 0.1, 0.0), (30, 0.05, 0.9)])
def test_per_episode_stops_at_most_alpha_of_fresh_drives_and_not_far_less(n, alpha, phi):
    """The conformal guarantee, checked as stated: over 4000 independent calibrate-on-n /
    drive-once trials, the share of clean drives stopped is ≤ α within its binomial interval,
    and it is tight: the interval holds the exact (n+1−k)/(n+1) ≥ α − 1/(n+1)."""
    reps = 4000
    k = false_stops(lambda c: cal.per_episode(c, alpha), n, reps, seed=n, phi=phi)
    lo, hi = metrics.wilson_interval(k, reps, Z999)
    exact = conformal_rate(n, alpha)
    assert alpha - 1 / (n + 1) <= exact <= alpha
    assert lo <= alpha, f"stopped {k}/{reps} clean drives: above alpha={alpha}"
    assert lo <= exact <= hi, f"stopped {k}/{reps}, the conformal rank gives {exact:.4f}"
    assert hi >= alpha - 1 / (n + 1)


@pytest.mark.slow
@pytest.mark.parametrize(("n", "alpha"), [(19, 0.05), (9, 0.1)])
def test_a_naive_quantile_of_the_maxima_breaks_the_bound_for_small_n(n, alpha):
    """The uncorrected (1−α) sample quantile (numpy's linear interpolation, as
    detectors.threshold_at_fpr) sits below the conformal rank for small n and stops clearly
    more than α of the fresh drives; the corrected rank on the same draws does not."""
    reps = 4000

    def naive(c):
        q = float(np.quantile(np.nanmax(c, axis=1), 1 - alpha))
        return cal.Calibration("naive", q, alpha, c.shape[0])

    k_naive = false_stops(naive, n, reps, seed=7)
    k_conf = false_stops(lambda c: cal.per_episode(c, alpha), n, reps, seed=7)
    assert metrics.wilson_interval(k_naive, reps, Z999)[0] > alpha, (k_naive, reps)
    assert metrics.wilson_interval(k_conf, reps, Z999)[0] <= alpha, (k_conf, reps)


def test_ties_only_lower_the_stop_rate():
    """Piecewise-constant scores (HBOS, IForest) tie; with the strict alarm the bound still holds."""
    reps, n, alpha = 3000, 19, 0.05
    rng = np.random.default_rng(11)
    calib = np.round(ar1_episodes(rng, (reps, n)))  # maxima in {0, 1, 2, 3, …}: ties everywhere
    fresh = np.round(ar1_episodes(rng, (reps, 1)))
    k = sum(int(cal.first_alarm(fresh[r], cal.per_episode(calib[r], alpha))[0] >= 0)
            for r in range(reps))
    assert metrics.wilson_interval(k, reps, Z999)[0] <= alpha
    # a score equal to ρ is not an alarm: all-equal maxima give ρ = that value and no stop
    flat = np.ones((n, 5))
    assert cal.first_alarm(flat, cal.per_episode(flat, alpha)).tolist() == [-1] * n


# --- per_step: the paper's rule, sized for the rate -----------------------------------------------


@pytest.mark.parametrize("fpr", [0.001, 0.01, 0.1])
def test_per_step_realises_its_nominal_rate_on_fresh_steps(fpr):
    """i.i.d. N(0, 1) steps, so the realised rate on (infinitely many) fresh steps is exactly
    sf(ρ). With N ≥ 10/fpr calibration steps it lies within the binomial interval of the
    nominal at the calibration's size in most draws, its mean is the conformal rank's exact
    value (≤ fpr, within 1/(N+1)), and realised_step_fpr on a finite evaluated set measures it."""
    rng = np.random.default_rng(int(1 / fpr))
    reps, n_ep = 300, math.ceil(10 / fpr / 20)  # lengths ≥ 20 give N ≥ 10/fpr steps
    q, exact, inside = np.empty(reps), np.empty(reps), 0
    for r in range(reps):
        x = rng.standard_normal((n_ep, T))
        x[np.arange(T) >= rng.integers(20, T + 1, n_ep)[:, None]] = np.nan
        c = cal.per_step(x, fpr)
        assert (c.rule, c.target, c.samples) == ("per_step", fpr, int((~np.isnan(x)).sum()))
        assert c.samples >= 10 / fpr
        q[r], exact[r] = stats.norm.sf(c.threshold), conformal_rate(c.samples, fpr)
        lo, hi = metrics.wilson_interval(round(fpr * c.samples), c.samples)
        inside += lo <= q[r] <= hi
        if r < 3:  # a finite evaluated set: Binomial(M, sf(ρ)) flagged steps
            ev = rng.standard_normal((math.ceil(200 / fpr / T), T))
            m = ev.size
            k = round(cal.realised_step_fpr(ev, c) * m)
            lo, hi = metrics.wilson_interval(k, m, Z999)
            assert lo <= q[r] <= hi, (k, m, q[r])
    se = q.std(ddof=1) / math.sqrt(reps)
    assert exact.mean() <= fpr
    assert abs(q.mean() - exact.mean()) <= Z999 * se, (q.mean(), exact.mean(), se)
    assert inside / reps >= 0.85, inside


def test_per_step_refuses_too_few_samples():
    rng = np.random.default_rng(3)
    paper = rng.standard_normal((60, 1))  # the paper's one step per episode, 60 on highway-env
    with pytest.raises(ValueError, match=r"fpr=0.001 needs at least 10/fpr = 10000 clean "
                                         r"calibration steps, got 60 \(in 60 episodes\)"):
        cal.per_step(paper, 0.001)
    steps = rng.standard_normal((143, 1))
    cal.per_step(steps, 0.07)  # 10 / 0.07 = 142.9: 143 steps suffice
    with pytest.raises(ValueError, match="143 clean calibration steps, got 142"):
        cal.per_step(steps[:142], 0.07)
    cal.per_step(rng.standard_normal((250, T)), 0.001)  # exactly 10000 steps: enough


# --- the sequential rule --------------------------------------------------------------------------


STANDARDIZATIONS = {"moments": cal.standardization, "ranks": cal.rank_standardization}


@pytest.fixture(scope="module", params=list(STANDARDIZATIONS))
def clean_standardization(request):
    """From clean drives of their own, so the calibration drives stay exchangeable."""
    return STANDARDIZATIONS[request.param](
        ar1_episodes(np.random.default_rng(100), (100,), phi=0.0))


def make(name: str, std: cal.Standardization) -> cal.Statistic:
    return cal.cusum(std, drift=0.5) if name == "cusum" else cal.window_mean(std, 10)


@pytest.mark.parametrize("name", ["cusum", "window_mean"])
def test_sequential_fires_on_a_step_change(name, clean_standardization):
    """A 1σ mean shift from step 20 (i.i.d. noise): the sequential rule at α = 5 % stops nearly
    every drive, most within a few steps of the change; a threshold on the raw score calibrated
    per episode at the same α stops about a third of them."""
    rng = np.random.default_rng(5)
    calib = ar1_episodes(rng, (200,), phi=0.0)
    rule = cal.sequential(make(name, clean_standardization), calib, 0.05)
    assert (rule.rule, rule.samples, rule.target) == (name, 200, 0.05)
    x = ar1_episodes(rng, (2000,), phi=0.0, min_len=T)
    x[:, 20:] += 1.0
    fa = cal.first_alarm(x, rule)
    delay = np.where(fa >= 20, fa - 20, T)
    assert (fa[fa >= 0] < 20).mean() < 0.1  # alarms on the clean prefix stay at the false rate
    # measured: median delay 6.5 (CUSUM) / 7 (window) steps, 77 / 81 % within 10, 95 % by the end
    assert np.median(delay) <= 8, np.percentile(delay, [50, 75, 90])
    assert (delay <= 10).mean() >= 0.7
    assert (fa >= 20).mean() >= 0.9
    single = cal.first_alarm(x, cal.per_episode(calib, 0.05))
    assert (fa >= 20).mean() > (single >= 20).mean() + 0.25


@pytest.mark.slow
@pytest.mark.parametrize("name", ["cusum", "window_mean"])
def test_sequential_is_quiet_on_stationary_noise_at_its_rate(name, clean_standardization):
    """On stationary correlated clean noise, calibrated per episode (n = 39, α = 5 %: the exact
    rate is 2/40), the sequential rule stops ≤ α of fresh clean drives, and not far less."""
    reps, n, alpha = 2000, 39, 0.05
    stat = make(name, clean_standardization)
    k = false_stops(lambda c: cal.sequential(stat, c, alpha), n, reps, seed=21, phi=0.6)
    lo, hi = metrics.wilson_interval(k, reps, Z999)
    assert lo <= alpha <= hi, (k, reps)


_RANKS_REF = np.random.default_rng(1).normal(0.5, 2.0, (50, 8))
_RANKS = cal.rank_standardization(_RANKS_REF)


@pytest.mark.parametrize("stat", [cal.cusum(cal.moments(0.3, 1.7), 0.5),
                                  cal.cusum(cal.moments(-1.0, 0.5), 0.0),
                                  cal.cusum(_RANKS, 0.5),
                                  cal.window_mean(cal.moments(0.3, 1.7), 1),
                                  cal.window_mean(cal.moments(0.3, 1.7), 7),
                                  cal.window_mean(cal.moments(0.3, 1.7), 64),
                                  cal.window_mean(_RANKS, 3)],
                         ids=lambda s: f"{s.name}-{s.params}")
def test_step_by_step_equals_vectorised(stat):
    """init/update fed one step at a time, one drive alone (a closed-loop guard), gives the
    trajectory form's numbers bit for bit, so the same first alarms even for the calibration
    drive whose maximum IS ρ; both equal an independent closed form (Lindley's recursion unrolled
    for CUSUM, running sums for the window)."""
    rng = np.random.default_rng(9)
    x = 2.0 * ar1_episodes(rng, (64,), min_len=1) + 0.5
    vec = stat.trajectory(x)
    real = ~np.isnan(x)
    assert vec.shape == x.shape and np.isnan(vec[~real]).all() and not np.isnan(vec[real]).any()
    steps = np.full_like(x, np.nan)
    for e in range(x.shape[0]):  # one drive, scalar state
        state = stat.init()
        for t in range(int(real[e].sum())):
            s, state = stat.update(x[e, t], state)
            assert np.shape(s) == ()
            steps[e, t] = s
    np.testing.assert_array_equal(steps, vec)
    p = stat.params
    if p["standardization"] == "moments":
        z = np.where(real, (x - p["mu"]) / p["sigma"], 0.0)
    else:  # normal scores of the mid-ranks among the reference steps, by brute force
        ref = _RANKS_REF.ravel()
        u = ((x[..., None] > ref).sum(-1) + (x[..., None] == ref).sum(-1) / 2 + 0.5) / (
            ref.size + 1)
        tail = stats.norm.ppf((ref.size + 0.5) / (ref.size + 1)) + (x - ref.max()) / ref.std(
            ddof=1)
        z = np.where(real, np.where(x > ref.max(), tail, stats.norm.ppf(u)), 0.0)
    if stat.name == "cusum":
        w = np.cumsum(z - p["drift"], axis=1)
        closed = w - np.minimum(0.0, np.minimum.accumulate(w, axis=1))
    else:
        c = np.cumsum(z, axis=1)
        lag = np.zeros_like(c)
        lag[:, p["width"]:] = c[:, :-p["width"]]
        closed = (c - lag) / p["width"]
    np.testing.assert_allclose(vec[real], closed[real], rtol=0, atol=1e-12)
    rule = cal.sequential(stat, x, 0.1)
    a = np.where(real, steps > rule.threshold, False)
    looped = np.where(a.any(axis=1), a.argmax(axis=1), -1)
    np.testing.assert_array_equal(cal.first_alarm(x, rule), looped)
    np.testing.assert_array_equal(cal.flagged(x, rule), a.sum(axis=1))


@pytest.mark.parametrize("stat", [cal.cusum(cal.moments(0.0, 1.0)),
                                  cal.window_mean(cal.moments(0.0, 1.0), 3)],
                         ids=lambda s: s.name)
def test_update_leaves_its_state_alone(stat):
    """States are values, as in optax: an update returns a new state and never edits the one it
    was given, so a guard can keep, compare or replay them."""
    state = stat.init((2,))
    _, state = stat.update(np.array([3.0, -1.0]), state)
    kept = [np.copy(v) for v in state]
    _, new = stat.update(np.array([5.0, 2.0]), state)
    for before, after in zip(kept, state, strict=True):
        np.testing.assert_array_equal(before, after)
    assert isinstance(new, tuple) and type(new) is type(state)


def test_rank_cusum_fires_on_a_score_with_a_ceiling():
    """A score capped at 0 whose clean mean sits 0.23σ below the cap (like ABOD in the
    sweep): an attack that pins it to the cap moves it by less than the drift k = 0.5 in σ
    units, so the moment-standardised CUSUM never rises on any drive, clean or attacked, and
    never fires; on the ranks the capped steps are the top of the clean distribution and the
    same rule at the same α stops nearly every attacked drive, and ≤ α of clean ones."""
    rng = np.random.default_rng(4)

    def drives(n, attacked=False):
        x = -rng.exponential(size=(n, T)) ** 3  # mean −6, σ 26: the cap 0.23σ above it
        if attacked:
            x[:, 10:] = 0.0
        return x

    ref, calib, clean, attacked = drives(100), drives(300), drives(2000), drives(2000, True)
    moments = cal.cusum(cal.standardization(ref))
    assert (0 - moments.params["mu"]) / moments.params["sigma"] < moments.params["drift"]
    m_rule = cal.sequential(moments, calib, 0.05)
    assert m_rule.threshold == 0.0 and (cal.first_alarm(attacked, m_rule) == -1).all()
    rule = cal.sequential(cal.cusum(cal.rank_standardization(ref)), calib, 0.05)
    assert (cal.first_alarm(attacked, rule) >= 10).mean() > 0.95
    k = int((cal.first_alarm(clean, rule) >= 0).sum())
    assert metrics.wilson_interval(k, 2000, Z999)[0] <= 0.05, k
    # a single step far beyond every clean one is enough by itself, as with μ and σ
    jump = drives(200)
    jump[:, 10] = -jump[:, 10] + 100 * moments.params["sigma"]
    fa = cal.first_alarm(jump, rule)
    assert (fa[fa >= 0] < 10).mean() < 0.1 and (fa == 10).mean() > 0.9


def test_rank_standardization_by_hand():
    std = cal.rank_standardization([[1.0, 2.0, 2.0, np.nan], [3.0, np.nan, np.nan, np.nan]])
    sigma = np.std([1.0, 2.0, 2.0, 3.0], ddof=1)
    assert std.params == {"n": 4, "min": 1.0, "max": 3.0, "sigma": sigma}
    # mid-ranks among 1, 2, 2, 3 (n = 4): u = (#below + #equal / 2 + 1/2) / 5
    u = np.array([0.5, 1.0, 2.5, 4.0]) / 5
    np.testing.assert_allclose(std.z(np.array([0.0, 1.0, 2.0, 3.0])), stats.norm.ppf(u))
    # beyond the clean maximum: the top rank's score plus the distance in σ units
    top = stats.norm.ppf(4.5 / 5)
    np.testing.assert_allclose(std.z(np.array([3.5, 9.0])), top + np.array([0.5, 6.0]) / sigma)
    assert np.isnan(std.z(np.array([np.nan])))[0]


def test_cusum_and_window_by_hand():
    c = cal.cusum(cal.moments(1.0, 2.0), drift=0.5)  # z = (s − 1) / 2 − 0.5
    np.testing.assert_allclose(c.trajectory([[5.0, 1.0, -5.0, 9.0, np.nan]]),
                               [[1.5, 1.0, 0.0, 3.5, np.nan]])
    w = cal.window_mean(cal.moments(1.0, 2.0), width=2)  # z = (s − 1) / 2, 0 before the drive
    np.testing.assert_allclose(w.trajectory([[5.0, 1.0, -5.0, np.nan]]),
                               [[1.0, 1.0, -1.5, np.nan]])


# --- applying a rule to evaluated drives ----------------------------------------------------------


def test_first_alarm_flagged_and_the_guarded_outcome():
    scores = np.array([[0.0, 2.0, 0.0, 3.0],
                       [0.0, 1.0, np.nan, np.nan],  # exactly ρ: not an alarm (strict >)
                       [1.5, 0.0, 0.0, np.nan]])
    rule = cal.Calibration("per_step", 1.0, 0.1, 100)
    np.testing.assert_array_equal(cal.first_alarm(scores, rule), [1, -1, 0])
    np.testing.assert_array_equal(cal.flagged(scores, rule), [2, 0, 1])
    out = guard.guarded_outcomes(np.array([True, True, False]), cal.first_alarm(scores, rule))
    np.testing.assert_array_equal(out["crashed"], [False, True, False])
    np.testing.assert_array_equal(out["stopped"], [True, False, True])
    # a step after the end does not count, whatever it holds
    np.testing.assert_array_equal(cal.first_alarm(np.nan_to_num(scores, nan=9.0), rule,
                                                  lengths=[4, 2, 3]), [1, -1, 0])
    rate, ci = cal.clean_stop_rate(cal.first_alarm(scores, rule))
    assert rate == pytest.approx(2 / 3) and ci == metrics.wilson_interval(2, 3)


def test_realised_fpr_is_measured_on_evaluated_episodes_only():
    """The realised rate takes the evaluated clean drives by name and refuses any calibration
    drive among them, even one, even cast to float32; on evaluated drives it is the share of
    real steps above ρ."""
    assert next(iter(inspect.signature(cal.realised_step_fpr).parameters)) == \
        "evaluated_clean_scores"
    rng = np.random.default_rng(4)
    calib, evaluated = ar1_episodes(rng, (300,)), ar1_episodes(rng, (300,))
    rule = cal.per_step(calib, 0.1)
    real = ~np.isnan(evaluated)
    manual = (evaluated[real] > rule.threshold).sum() / real.sum()
    assert cal.realised_step_fpr(evaluated, rule) == manual
    assert cal.realised_step_fpr(evaluated, rule.threshold) == manual  # a bare ρ: no check
    for mixed in (calib, np.vstack([evaluated, calib[7:8]]), calib.astype(np.float32)):
        with pytest.raises(ValueError, match="episodes that calibrated this per_step rule"):
            cal.realised_step_fpr(mixed, rule)
    seq = cal.sequential(cal.cusum(cal.moments(0.0, 1.0)), calib, 0.05)
    with pytest.raises(ValueError, match="calibrated this cusum rule"):
        cal.realised_step_fpr(calib[:3], seq)
    assert cal.realised_step_fpr(evaluated, seq) == cal.flagged(evaluated, seq).sum() / real.sum()


# --- errors that name the bad value ---------------------------------------------------------------


@pytest.mark.parametrize("bad", [0, 1, 1.5, -0.1, float("nan")])
@pytest.mark.parametrize("mode", ["per_step", "per_episode", "sequential"])
def test_rates_outside_the_unit_interval_are_refused(mode, bad):
    x = np.zeros((200, 10))
    fn = {"per_step": lambda r: cal.per_step(x, r), "per_episode": lambda r: cal.per_episode(x, r),
          "sequential": lambda r: cal.sequential(cal.cusum(cal.moments(0.0, 1.0)), x, r)}[mode]
    name = "fpr" if mode == "per_step" else "alpha"
    with pytest.raises(ValueError, match=rf"{name} must be a number in \(0, 1\), got {bad!r}"):
        fn(bad)
    with pytest.raises(TypeError, match=rf"{name} must be a number in \(0, 1\), got '0.1'"):
        fn("0.1")


@pytest.mark.parametrize(("scores", "lengths", "message"), [
    (np.zeros(40), None, r"must be a 2-D \(E, T\) array .* got shape \(40,\)"),
    (np.zeros((2, 3, 4)), None, r"got shape \(2, 3, 4\)"),
    (np.zeros((0, 40)), None, r"is empty \(shape \(0, 40\)\)"),
    (np.zeros((3, 0)), None, r"is empty \(shape \(3, 0\)\)"),
    ([[1.0, 2.0], [1.0, np.nan], [np.nan, 2.0]], None,
     "episode 2 has NaN at step 0 but a score at step 1"),
    ([[1.0, 2.0, np.nan], [1.0, np.nan, 3.0]], None,
     "episode 1 has NaN at step 1 but a score at step 2"),
    ([[1.0, np.nan, 2.0]], [3], "episode 0 of length 3 has NaN at step 1, before its end"),
    ([[1.0, np.inf]], None, "episode 0 step 1 is inf; scores must be finite"),
    ([[np.nan, np.nan]], None, "episode 0 has NaN at step 0 but|episode 0 has no score"),
    ([[1.0, 2.0]], [3], r"lengths must lie in \[1, T=2\], got 3 for episode 0"),
    ([[1.0, 2.0]], [0], r"got 0 for episode 0"),
    ([[1.0, 2.0]], [1, 2], r"lengths must have shape \(1,\) .* got \(2,\)"),
    ([[1.0, 2.0]], [1.5], "lengths must be integers"),
])
def test_bad_trajectories_are_refused_by_name(scores, lengths, message):
    with pytest.raises(ValueError, match=message):
        cal.per_episode(scores, 0.5, lengths=lengths)


def test_bad_parameters_are_refused_by_name():
    x = np.zeros((5, 3))
    with pytest.raises(ValueError, match="sigma must be a finite number > 0, got 0.0"):
        cal.moments(0.0, 0.0)
    with pytest.raises(ValueError, match="drift must be a finite number ≥ 0, got -1"):
        cal.cusum(cal.moments(0.0, 1.0), drift=-1)
    with pytest.raises(ValueError, match="width must be an integer ≥ 1, got 0"):
        cal.window_mean(cal.moments(0.0, 1.0), width=0)
    with pytest.raises(TypeError, match="standardize must be a calibration.Standardization"):
        cal.cusum(0.0, 1.0)
    with pytest.raises(ValueError, match="constant"):
        cal.standardization(x)
    with pytest.raises(ValueError, match="constant"):
        cal.rank_standardization(x)
    with pytest.raises(ValueError, match="at least 2 clean steps, got 1"):
        cal.rank_standardization([[1.0, np.nan]])
    with pytest.raises(TypeError, match="statistic must be a calibration.Statistic"):
        cal.sequential("cusum", x, 0.5)
    with pytest.raises(ValueError, match=r"first_alarm must be a non-empty 1-D array, got shape "
                                         r"\(0,\)"):
        cal.clean_stop_rate(np.array([], np.int64))
    with pytest.raises(ValueError, match="min -2"):
        cal.clean_stop_rate(np.array([3, -2]))


def test_realised_rate_interval_covers_the_nominal_rate():
    """Over repeated draws of correlated drives (AR(1), φ = 0.8) a per-step rule at 5 % on 60
    calibration drives, evaluated on 150 others: the drive bootstrap's interval holds the
    nominal rate in about 95 % of the draws, while the binomial range of the nominal on the
    evaluated steps (steps taken as independent, ρ as exact) holds the realised rate far less
    often: that range is the wrong yardstick for a realised per-step rate. And the interval is
    not vacuous: about as wide as the realised rates' own spread over the draws."""
    rng = np.random.default_rng(12)
    trials, fpr, inside, binomial, widths, realised = 60, 0.05, 0, 0, [], []
    for _ in range(trials):
        calib = ar1_episodes(rng, (60,), phi=0.8)
        ev = ar1_episodes(rng, (150,), phi=0.8)
        lo, hi = cal.realised_step_fpr_interval(calib, ev, fpr, reps=200, seed=1)
        inside += lo <= fpr <= hi
        widths.append(hi - lo)
        steps = int(np.sum(~np.isnan(ev)))
        b_lo, b_hi = metrics.wilson_interval(fpr * steps, steps)
        realised.append(cal.realised_step_fpr(ev, cal.per_step(calib, fpr)))
        binomial += b_lo <= realised[-1] <= b_hi
    # measured: 60 / 60 inside the bootstrap interval, 26 / 60 inside the binomial range; mean
    # width 0.053 against 0.044 for the central 95 % of the realised rates (2 · 1.96 sd)
    assert inside >= 0.85 * trials, inside
    assert binomial <= 0.7 * trials, binomial
    assert np.mean(widths) <= 1.5 * 2 * 1.96 * np.std(realised), (np.mean(widths),
                                                                  np.std(realised))
    assert cal.realised_step_fpr_interval(calib, ev, fpr, reps=50, seed=3) == \
        cal.realised_step_fpr_interval(calib, ev, fpr, reps=50, seed=3)
    with pytest.raises(ValueError, match="holds 150 of the episodes that calibrated"):
        cal.realised_step_fpr_interval(ev, ev, fpr)
    with pytest.raises(ValueError, match="reps must be an integer >= 2, got 1"):
        cal.realised_step_fpr_interval(calib, ev, fpr, reps=1)


def test_what_each_rule_needs_is_what_it_refuses():
    """steps_needed / episodes_needed are exactly the sizes per_step / per_episode accept: one
    fewer is refused (decimal rates computed exactly: 1000 · 0.001 is 10/0.001 = 10000)."""
    rng = np.random.default_rng(2)
    for fpr in (0.001, 0.01, 0.07, 0.1):
        n = cal.steps_needed(fpr)
        x = rng.standard_normal((n, 1))
        cal.per_step(x, fpr)
        with pytest.raises(ValueError, match=f"{n} clean calibration steps, got {n - 1}"):
            cal.per_step(x[:-1], fpr)
    assert cal.steps_needed(0.001) == 10_000 and cal.steps_needed(0.07) == 143
    for alpha in (0.01, 0.05, 0.059, 0.1, 0.3):
        n = cal.episodes_needed(alpha)
        x = rng.standard_normal((n, 3))
        cal.per_episode(x, alpha)
        with pytest.raises(ValueError, match=f"need at least {n} episodes"):
            cal.per_episode(x[:-1], alpha)
    assert (cal.episodes_needed(0.05), cal.episodes_needed(0.01)) == (19, 99)
