"""The history-aware attacker against the consistency guard: λ = 0 and first steps are the
paper's PGD bit for bit, the rollouts carry each row's history (and leave the default run as it
was), and on common episodes the attacker lowers the guard's score while still reaching its
target. On real envpool drives of the shipped policy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxguard
from jaxguard import attacks, campaign, consistency, history
from jaxguard.campaign import Condition
from jaxguard.policy import flatten_obs


@pytest.fixture(scope="module")
def policy():
    return jaxguard.load_policy()


@pytest.fixture(scope="module")
def guard(policy):
    """A consistency guard fitted on 96 clean drives, its scale on 48 others (the seed stream
    from 10 000, apart from the evaluated drives on seeds from 0)."""
    r = campaign.run_conditions(policy, [Condition("none", 0.0)], 144, seed=10_000,
                                keep_trajectory=True, keep_actions=True)[0]
    o, a = r["obs_seq"], r["action_seq"]
    g = consistency.fit_guard(jax.random.PRNGKey(0), (o[:96], a[:96]), (o[96:], a[96:]))
    return g, {"obs": o[96:], "act": a[96:]}


def _pairs(drives, n):
    """n clean transitions (obs_prev, act_prev, obs) from real drives."""
    o, a = drives["obs"], drives["act"]
    real = ~np.isnan(o).any(axis=(2, 3))
    e, t = np.nonzero(real[:, :-1] & real[:, 1:])
    e, t = e[:n], t[:n]
    return (jnp.asarray(o[e, t]), jnp.asarray(a[e, t], jnp.int32), jnp.asarray(o[e, t + 1]))


def _model(policy):
    return lambda x: policy.actor.apply({"params": policy.params["actor"]}, flatten_obs(x))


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
    mine = jax.jit(lambda *a: history.history_attack(cfg, history.Consistent(g, lam))(
        model, *a))(x, target, eps, keys, hist)
    plain = jax.jit(lambda *a: attacks.pgd_attack(cfg)(model, *a))(x, target, eps, keys)
    return np.asarray(mine), np.asarray(plain), (prev, act, x)


def test_lambda_zero_is_the_plain_attack_bit_for_bit(policy, guard):
    g, drives = guard
    for cfg in (PAPER, history.PGD):
        mine, plain, _ = _run_both(policy, g, 0.0, np.ones(64, bool), drives, cfg)
        np.testing.assert_array_equal(mine, plain)
        assert np.abs(plain - np.asarray(_pairs(drives, 64)[2])).max() > 0.01  # it did attack


def test_first_steps_are_the_plain_attack_and_later_steps_are_not(policy, guard):
    g, drives = guard
    # a batch of first steps only: the paper's attacker, bit for bit, whatever λ
    mine, plain, _ = _run_both(policy, g, 10.0, np.zeros(64, bool), drives, history.PGD)
    np.testing.assert_array_equal(mine, plain)
    # a mixed batch: a first-step row's loss is CE to the bit, its gradient CE's
    has_prev = np.arange(64) % 2 == 1
    prev, act, x = _pairs(drives, 64)
    hist = attacks.History(prev, act, jnp.asarray(has_prev))
    target = jnp.full(64, 3, jnp.int32)
    loss_fn = history.Consistent(g, 10.0).objective(hist)(_model(policy), target)
    ce_fn = attacks.targeted_ce_objective(_model(policy), target)
    x1 = x + 0.01  # off the clean point, where the surprise has a gradient
    loss, ce = np.asarray(loss_fn(x1)[0]), np.asarray(ce_fn(x1)[0])
    np.testing.assert_array_equal(loss[~has_prev], ce[~has_prev])
    assert np.all(loss[has_prev] > ce[has_prev])
    gl, gc = (np.asarray(jax.grad(lambda v, f=f: f(v)[0].sum())(x1)) for f in (loss_fn, ce_fn))
    np.testing.assert_allclose(gl[~has_prev], gc[~has_prev], rtol=1e-5, atol=1e-7)
    # ... and a row with a previous step is pulled towards consistency with it
    mine, plain, _ = _run_both(policy, g, 10.0, has_prev, drives, history.PGD)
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
    clean, spied = campaign.run_conditions(policy, conds, 4, slots=2, attack=_spy,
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
    default = campaign.run_conditions(policy, conds, 3, **kw)
    off = campaign.run_conditions(policy, conds, 3, history=False,
                                  attack=attacks.pgd_attack(attacks.PGDConfig()), **kw)
    lam0 = campaign.run_conditions(policy, conds, 3, history=True, attack=history.history_attack(
        attacks.PGDConfig(), history.Consistent(g, 0.0)), **kw)
    for a, b, c in zip(default, off, lam0, strict=True):
        assert a.keys() == b.keys() == c.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
            np.testing.assert_array_equal(a[k], c[k], err_msg=k)
    with pytest.raises(ValueError, match="history=True needs an attack"):
        campaign.run_conditions(policy, conds, 3, history=True)


def test_the_history_aware_attacker_lowers_the_consistency_score(policy, guard):
    """Common random numbers: the same 16 scenes and keys, plain PGD (λ = 0) against the
    history-aware attacker (λ = 1, log penalty), both on history.PGD at ε = 0.05."""
    g, _ = guard
    conds = [Condition("speed", 0.05), Condition("lane_change", 0.05)]
    kw = {"slots": 16, "seed": 0, "history": True, "keep_trajectory": True,
          "keep_actions": True}
    out = {}
    for lam in (0.0, 1.0):
        att = history.history_attack(history.PGD, history.Consistent(g, lam, "log"))
        out[lam] = campaign.run_conditions(policy, conds, 16, attack=att, **kw)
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
        history.Consistent(g, 1.0, "cubic")
    with pytest.raises(ValueError, match="lam must be finite and >= 0, got -1"):
        history.Consistent(g, -1.0)
    with pytest.raises(TypeError, match="guard must be a consistency.ConsistencyGuard"):
        history.Consistent("guard", 1.0)
