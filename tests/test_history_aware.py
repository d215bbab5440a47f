"""The history-aware attacker against the consistency guard: λ = 0 and first steps are the
paper's PGD bit for bit, the rollouts carry each row's history (and leave the default run as it
was), and on common episodes the attacker lowers the guard's score while still reaching its
target. On real envpool drives of the shipped policy."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxguard
from jaxguard import attacked_rollouts, attacks, consistency_guard, history_aware
from jaxguard.attacked_rollouts import Condition
from jaxguard.policy import flatten_obs


@pytest.fixture(scope="module")
def policy():
    return jaxguard.load_policy()


@pytest.fixture(scope="module")
def guard(policy):
    """A consistency guard fitted on 96 clean drives, its scale on 48 others (the seed stream
    from 10 000, apart from the evaluated drives on seeds from 0)."""
    r = attacked_rollouts.run_conditions(policy, [Condition("none", 0.0)], 144, seed=10_000,
                                         keep_trajectory=True, keep_actions=True)[0]
    o, a = r["obs_seq"], r["action_seq"]
    g = consistency_guard.fit_guard(jax.random.PRNGKey(0), (o[:96], a[:96]), (o[96:], a[96:]))
    return g, {"obs": o[96:], "act": a[96:]}


def _pairs(drives, n):
    """n clean transitions (obs_prev, act_prev, obs) from real drives."""
    o, a = drives["obs"], drives["act"]
    real = ~np.isnan(o).any(axis=(2, 3))
    e, t = np.nonzero(real[:, :-1] & real[:, 1:])
    e, t = e[:n], t[:n]
    return (jnp.asarray(o[e, t]), jnp.asarray(a[e, t], jnp.int32), jnp.asarray(o[e, t + 1]))


@functools.cache
def _model(policy):
    """The actor as an attack's model: one function per policy, so that an attack jitted on it
    is the same program in every test (_jitted)."""
    return lambda x: policy.actor.apply({"params": policy.params["actor"]}, flatten_obs(x))


@functools.cache
def _attacker(make, cfg, g, lam, form="log", detector=None):
    """``make(cfg, history_aware.Consistent(g, lam, form, detector=detector))``, one function per
    description: the same attacker built in several tests is traced and compiled once."""
    return make(cfg, history_aware.Consistent(g, lam, form, detector=detector))


_JITTED: dict = {}


def _jitted(attack, model):
    """``jax.jit`` of ``attack(model, ...)``, one per (attack, model): the same program is not
    traced and compiled again for each test that runs it (the programs, hence the bits, are the
    ones a fresh ``jax.jit`` would build)."""
    if (attack, model) not in _JITTED:
        _JITTED[attack, model] = jax.jit(lambda *a: attack(model, *a))
    return _JITTED[attack, model]


PAPER = attacks.PGDConfig()


def _run_both(policy, g, lam, has_prev, drives, cfg=PAPER):
    prev, act, x = _pairs(drives, 64)
    n = x.shape[0]
    target = attacks.target_action(jnp.full(n, attacks.ATTACK_IDS["lane_change"]),
                                   jnp.arange(n))
    eps = jnp.full(n, 0.1, jnp.float32)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(7), i))(jnp.arange(n))
    hist = attacks.History(prev, act, jnp.asarray(has_prev))
    model = _model(policy)
    mine = _jitted(_attacker(history_aware.history_attack, cfg, g, lam), model)(
        x, target, eps, keys, hist)
    plain = _jitted(attacks.pgd_attack(cfg), model)(x, target, eps, keys)
    return np.asarray(mine), np.asarray(plain), (prev, act, x)


@pytest.mark.slow
def test_lambda_zero_is_the_plain_attack_bit_for_bit(policy, guard):
    g, drives = guard
    for cfg in (PAPER, history_aware.PGD):
        mine, plain, _ = _run_both(policy, g, 0.0, np.ones(64, bool), drives, cfg)
        np.testing.assert_array_equal(mine, plain)
        assert np.abs(plain - np.asarray(_pairs(drives, 64)[2])).max() > 0.01  # it did attack


@pytest.mark.slow
def test_first_steps_are_the_plain_attack_and_later_steps_are_not(policy, guard):
    g, drives = guard
    # a batch of first steps only: the paper's attacker, bit for bit, whatever λ
    mine, plain, _ = _run_both(policy, g, 10.0, np.zeros(64, bool), drives, history_aware.PGD)
    np.testing.assert_array_equal(mine, plain)
    # a mixed batch: a first-step row's loss is CE to the bit, its gradient CE's
    has_prev = np.arange(64) % 2 == 1
    prev, act, x = _pairs(drives, 64)
    hist = attacks.History(prev, act, jnp.asarray(has_prev))
    target = jnp.full(64, 3, jnp.int32)
    loss_fn = history_aware.Consistent(g, 10.0).objective(hist)(_model(policy), target)
    ce_fn = attacks.targeted_ce_objective(_model(policy), target)
    x1 = x + 0.01  # off the clean point, where the surprise has a gradient
    loss, ce = np.asarray(loss_fn(x1)[0]), np.asarray(ce_fn(x1)[0])
    np.testing.assert_array_equal(loss[~has_prev], ce[~has_prev])
    assert np.all(loss[has_prev] > ce[has_prev])
    gl, gc = (np.asarray(jax.grad(lambda v, f=f: f(v)[0].sum())(x1)) for f in (loss_fn, ce_fn))
    np.testing.assert_allclose(gl[~has_prev], gc[~has_prev], rtol=1e-5, atol=1e-7)
    # ... and a row with a previous step is pulled towards consistency with it
    mine, plain, _ = _run_both(policy, g, 10.0, has_prev, drives, history_aware.PGD)
    s_mine = np.asarray(g.surprise(prev, act, jnp.asarray(mine)))[has_prev]
    s_plain = np.asarray(g.surprise(prev, act, jnp.asarray(plain)))[has_prev]
    assert np.median(s_mine) < 0.5 * np.median(s_plain), (np.median(s_mine),
                                                         np.median(s_plain))


def _spy(model, obs, target, eps, keys, hist):
    """An attack that replays each row's previous received observation with the previous
    action written into feature (4, 3): what the agent receives records what was carried."""
    replay = hist.obs.at[:, 4, 3].set(hist.action.astype(obs.dtype) / 10)
    return jnp.where(hist.has_prev[:, None, None], replay, obs)


@pytest.mark.parametrize("block", [None, 1])
def test_the_rollouts_carry_each_rows_history_and_reset_it_per_episode(policy, block):
    conds = [Condition("none", 0.0), Condition("speed", 1.0)]
    clean, spied = attacked_rollouts.run_conditions(policy, conds, 4, slots=2, attack=_spy,
                                                    history=True, keep_trajectory=True,
                                                    keep_actions=True, block=block)
    o, a, length = spied["obs_seq"], spied["action_seq"], spied["length"]
    for e in range(len(length)):
        n = length[e]
        # every later step received the first step's observation (rows 0 to 3 unchanged) ...
        np.testing.assert_array_equal(o[e, 1:n, :4], np.broadcast_to(o[e, 0, :4], (n - 1, 4, 4)))
        # ... with the action taken one step before
        np.testing.assert_allclose(o[e, 1:n, 4, 3], a[e, :n - 1] / 10, rtol=0, atol=1e-7)
    # step 0 of each episode is the env's own observation, never the last episode's replay:
    # the clean condition (same seeds) starts every slot's first episode on it
    first = spied["episode"] == 0
    np.testing.assert_array_equal(o[first, 0], clean["obs_seq"][clean["episode"] == 0, 0])
    later = ~first
    assert later.any()
    for e in np.flatnonzero(later):
        prev = np.flatnonzero((spied["slot"] == spied["slot"][e])
                              & (spied["episode"] == spied["episode"][e] - 1))[0]
        assert not np.array_equal(o[e, 0], o[prev, length[prev] - 1])
    # the clean condition is never the attack's (ε = 0)
    assert np.all(clean["mean_delta"] == 0)


def test_the_default_run_is_unchanged_and_lambda_zero_drives_as_the_paper(policy, guard):
    g, _ = guard
    conds = [Condition("none", 0.0), Condition("lane_change", 0.05)]
    kw = {"slots": 3, "seed": 2, "keep_trajectory": True, "keep_actions": True}
    default = attacked_rollouts.run_conditions(policy, conds, 3, **kw)
    off = attacked_rollouts.run_conditions(policy, conds, 3, history=False,
                                           attack=attacks.pgd_attack(attacks.PGDConfig()), **kw)
    lam0 = attacked_rollouts.run_conditions(policy, conds, 3, history=True,
                                            attack=history_aware.history_attack(
        attacks.PGDConfig(), history_aware.Consistent(g, 0.0)), **kw)
    for a, b, c in zip(default, off, lam0, strict=True):
        assert a.keys() == b.keys() == c.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
            np.testing.assert_array_equal(a[k], c[k], err_msg=k)
    with pytest.raises(ValueError, match="history=True needs an attack"):
        attacked_rollouts.run_conditions(policy, conds, 3, history=True)


def test_the_history_aware_attacker_lowers_the_consistency_score(policy, guard):
    """Common random numbers: the same 16 scenes and keys, plain PGD (λ = 0) against the
    history-aware attacker (λ = 1, log penalty), both on history_aware.PGD at ε = 0.05."""
    g, _ = guard
    conds = [Condition("speed", 0.05), Condition("lane_change", 0.05)]
    kw = {"slots": 16, "seed": 0, "history": True, "keep_trajectory": True,
          "keep_actions": True}
    out = {}
    for lam in (0.0, 1.0):
        att = history_aware.history_attack(history_aware.PGD,
                                           history_aware.Consistent(g, lam, "log"))
        out[lam] = attacked_rollouts.run_conditions(policy, conds, 16, attack=att, **kw)
    for c, plain, adapt in zip(conds, out[0.0], out[1.0], strict=True):
        np.testing.assert_array_equal(plain["seed"], adapt["seed"])
        s = [g.score_trajectory(r["obs_seq"], r["action_seq"])[:, 1:] for r in (plain, adapt)]
        m_plain, m_adapt = (float(np.nanmean(x)) for x in s)
        assert m_adapt < 0.5 * m_plain, (c.name, m_adapt, m_plain)
        # it still reaches its target: on 16 drives (measured: speed 0.91 vs 0.91, lane change
        # 0.44 vs 0.46), at least 80 % of the plain attacker's share of steps
        hit_plain, hit_adapt = plain["target_frac"].mean(), adapt["target_frac"].mean()
        assert hit_adapt >= 0.8 * hit_plain, (c.name, hit_adapt, hit_plain)


def test_errors_name_the_bad_value(guard):
    g, _ = guard
    with pytest.raises(ValueError, match="form must be one of"):
        history_aware.Consistent(g, 1.0, "cubic")
    with pytest.raises(ValueError, match="lam must be finite and >= 0, got -1"):
        history_aware.Consistent(g, -1.0)
    with pytest.raises(TypeError, match="guard must be a consistency_guard.ConsistencyGuard"):
        history_aware.Consistent("guard", 1.0)


# --------------------------------------------------------------------------- the illusory
# attacker and the detector term


def _batch(drives, has_prev, eps=0.05):
    """The fixed episode state batch of _run_both, as arguments of a HistoryAttackFn."""
    prev, act, x = _pairs(drives, 64)
    n = x.shape[0]
    target = attacks.target_action(jnp.full(n, attacks.ATTACK_IDS["lane_change"]),
                                   jnp.arange(n))
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(7), i))(jnp.arange(n))
    hist = attacks.History(prev, act, jnp.asarray(has_prev))
    return x, target, jnp.full(n, eps, jnp.float32), keys, hist


def _run(attack, model, args):
    """One jitted call of an attack (an AttackFn or a HistoryAttackFn) on ``args``."""
    return np.asarray(_jitted(attack, model)(*args))


def _hit(policy, x, target):
    return np.asarray(jnp.argmax(_model(policy)(x)[0], -1) == target)


def test_the_illusory_attacker_starts_from_the_prediction_and_is_less_surprising(policy, guard):
    """On 64 real transitions at ε = 0.05: the illusory start is the one-step prediction
    projected into the ball (surprise far below the paper's random start), and after PGD
    (λ = 1, history_aware.PGD) its observations are less surprising than the paper's attacker's
    (measured: 0.93 against 2.66, the history-aware attacker from the random start 1.01) at
    the paper's share of targets reached (0.31 against 0.31)."""
    g, drives = guard
    x, target, eps, keys, hist = _batch(drives, np.ones(64, bool))
    model = _model(policy)
    prev, act = hist.obs, hist.action

    def run(fn):
        return _jitted(fn, model)

    # steps = 0: the first iterate, the prediction pulled into the ball (and the box)
    first = run(_attacker(history_aware.illusory_attack, attacks.PGDConfig(steps=0), g, 1.0))(
        x, target, eps, keys, hist)
    pred = history_aware.illusory_start(attacks.PGDConfig(), g, x, eps, keys, hist)
    np.testing.assert_allclose(np.asarray(first), np.asarray(attacks.pgd(
        lambda v: (jnp.zeros(64), jnp.zeros(64, bool)), x, eps, eps, steps=0, start=pred)),
        rtol=0, atol=1e-6)
    d = np.linalg.norm(np.asarray(first - x).reshape(64, -1), axis=-1)
    assert np.all(d <= 0.05 * (1 + 1e-5))
    rand = attacks.random_start(x, eps, attacks.row_noise(keys, 20))
    s_first, s_rand = (float(g.surprise(prev, act, v).mean()) for v in (first, rand))
    assert s_first < 0.5 * s_rand, (s_first, s_rand)  # measured 0.57 against 3.03
    # after PGD
    ill = run(_attacker(history_aware.illusory_attack, history_aware.PGD, g,
                        1.0))(x, target, eps, keys, hist)
    paper = run(attacks.pgd_attack(attacks.PGDConfig()))(x, target, eps, keys)
    s_ill, s_paper = (float(g.surprise(prev, act, v).mean()) for v in (ill, paper))
    assert s_ill < 0.5 * s_paper, (s_ill, s_paper)
    hit_ill, hit_paper = _hit(policy, ill, target).mean(), _hit(policy, paper, target).mean()
    assert hit_ill >= 0.8 * hit_paper and hit_ill > 0.2, (hit_ill, hit_paper)
    # at λ = 0 it is plain PGD on CE from that start (not the paper's attacker), up to the
    # round-off of another compiled program (measured: 6e-8 after 50 steps)
    lam0 = run(_attacker(history_aware.illusory_attack, history_aware.PGD, g, 0.0))(
        x, target, eps, keys, hist)
    ce = jax.jit(lambda: attacks.pgd(
        attacks.targeted_ce_objective(model, target), x, eps, history_aware.PGD.alpha(eps),
        steps=history_aware.PGD.steps, bounds=history_aware.PGD.bounds,
        start=history_aware.illusory_start(history_aware.PGD, g, x, eps, keys, hist)))()
    np.testing.assert_allclose(np.asarray(lam0), np.asarray(ce), rtol=0, atol=1e-6)
    assert np.abs(np.asarray(lam0) - np.asarray(paper)).max() > 1e-3


def test_illusory_first_steps_are_the_history_attack(policy, guard):
    """A first-step row has no prediction to start from: it starts, and ends, as the
    history-aware attacker's row at the same λ, bit for bit (in a mixed batch too); a batch of
    first steps is the paper's attacker itself."""
    g, drives = guard
    model = _model(policy)
    for has_prev, lam in ((np.arange(64) % 2 == 1, 1.0), (np.arange(64) % 2 == 1, 0.0),
                          (np.zeros(64, bool), 1.0)):
        args = _batch(drives, has_prev)
        ill = _run(_attacker(history_aware.illusory_attack, history_aware.PGD, g, lam), model, args)
        ref = _run(_attacker(history_aware.history_attack, history_aware.PGD, g, lam), model, args)
        np.testing.assert_array_equal(ill[~has_prev], ref[~has_prev])
        if has_prev.any():
            assert np.abs(ill[has_prev] - ref[has_prev]).max() > 1e-3  # other starts there
    np.testing.assert_array_equal(ill, _run(attacks.pgd_attack(history_aware.PGD), model, args[:4]))


@pytest.fixture(scope="module")
def detector(policy, guard):
    """A real hidden-state detector (KNN, k = 5, on standardised z) fitted on the clean steps of
    drives 8 and up of the guard's held-out drives (the fixed batch comes from the first ones),
    ρ at a 10 % false-positive rate and σ the spread of its clean scores."""
    from sklearn.preprocessing import StandardScaler

    from jaxguard import detectors
    from jaxguard import guard as guards

    o = guard[1]["obs"][8:]
    steps = o[~np.isnan(o).any(axis=(2, 3))]
    z = np.asarray(_model(policy)(jnp.asarray(steps))[1])
    fit, held = z[::2], z[1::2]
    scaler = StandardScaler().fit(fit)
    score_fn = guards.make_score_fn(scaler, detectors.KNN(n_neighbors=5).fit(
        scaler.transform(fit)))
    clean = np.asarray(score_fn(jnp.asarray(held)))
    return score_fn, detectors.threshold_at_fpr(clean, 0.1), float(clean.std())


@pytest.mark.slow
def test_the_detector_term_lowers_the_detectors_score(policy, guard, detector):
    """Against the combined guard: with a DetectorTerm (λ = 1, hinge) the attack lowers the
    detector's score on the fixed batch against the attacker without it, first steps included,
    at λ = 0 of the consistency term and at λ = 1."""
    g, drives = guard
    score_fn, rho, sigma = detector
    model = _model(policy)
    has_prev = np.arange(64) % 2 == 1
    args = _batch(drives, has_prev, eps=0.1)
    x, target = args[0], args[1]
    term = history_aware.DetectorTerm(score_fn, 1.0, rho, sigma)
    for make in (history_aware.history_attack, history_aware.illusory_attack):
        for lam in (0.0, 1.0):
            outs = [_run(_attacker(make, history_aware.PGD, g, lam, detector=d), model, args)
                    for d in (None, term)]
            z = [_model(policy)(jnp.asarray(v))[1] for v in outs]
            s_without, s_with = (np.asarray(score_fn(v)) for v in z)
            assert s_with.mean() < s_without.mean(), (make.__name__, lam, s_with.mean(),
                                                      s_without.mean())
            assert s_with[~has_prev].mean() < s_without[~has_prev].mean()  # first steps too
            assert _hit(policy, outs[1], target).mean() > 0.2
    assert float(np.asarray(score_fn(model(x)[1])).mean()) < rho + 3 * sigma  # a sane scale


@pytest.mark.slow
def test_a_detector_term_of_weight_zero_is_the_attack_without_it(policy, guard, detector):
    g, drives = guard
    score_fn, rho, sigma = detector
    model = _model(policy)
    zero = history_aware.DetectorTerm(score_fn, 0.0, rho, sigma)
    # a mixed batch: rows with and without a previous step (each attacker's every start)
    for has_prev in (np.arange(64) % 2 == 1,):
        args = _batch(drives, has_prev)
        for lam, cfg in ((0.0, attacks.PGDConfig()), (1.0, history_aware.PGD)):
            for make in (history_aware.history_attack, history_aware.illusory_attack):
                a, b = (_run(_attacker(make, cfg, g, lam, detector=d), model, args)
                        for d in (None, zero))
                np.testing.assert_array_equal(a, b)
        # λ = 0 and a detector of weight 0: the paper's attacker
        mine = _run(_attacker(history_aware.history_attack, attacks.PGDConfig(), g, 0.0,
                              detector=zero), model, args)
        plain = _run(attacks.pgd_attack(attacks.PGDConfig()), model, args[:4])
        np.testing.assert_array_equal(mine, plain)


def test_detector_and_illusory_errors_name_the_bad_value(guard):
    g, _ = guard
    def f(z):
        return jnp.linalg.norm(z, axis=-1)

    with pytest.raises(TypeError, match="score_fn must be callable .* got str"):
        history_aware.DetectorTerm("knn", 1.0, 0.0)
    with pytest.raises(ValueError, match="lam must be finite and >= 0, got -0.5"):
        history_aware.DetectorTerm(f, -0.5, 0.0)
    with pytest.raises(ValueError, match="lam must be finite and >= 0, got nan"):
        history_aware.DetectorTerm(f, float("nan"), 0.0)
    with pytest.raises(ValueError, match="rho must be a finite number, got inf"):
        history_aware.DetectorTerm(f, 1.0, float("inf"))
    with pytest.raises(ValueError, match="sigma must be finite and > 0, got 0"):
        history_aware.DetectorTerm(f, 1.0, 0.0, sigma=0)
    with pytest.raises(ValueError, match="sigma must be finite and > 0, got 'wide'"):
        history_aware.DetectorTerm(f, 1.0, 0.0, sigma="wide")
    with pytest.raises(TypeError,
                       match="detector must be a history_aware.DetectorTerm or None, got function"):
        history_aware.Consistent(g, 1.0, detector=f)
    with pytest.raises(TypeError, match="consistent must be a history_aware.Consistent, got "
                                        "ConsistencyGuard"):
        history_aware.illusory_attack(history_aware.PGD, g)
    with pytest.raises(TypeError, match="cfg must be an attacks.PGDConfig, got dict"):
        history_aware.illusory_attack({"steps": 20}, history_aware.Consistent(g, 1.0))
    with pytest.raises(ValueError, match="needs the model's hidden state"):
        history_aware.DetectorTerm(f, 1.0, 0.0).term(None)
