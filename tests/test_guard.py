"""The guarded agent: failsafe exactly above ρ, stops are not crashes, and the sweep's
per-step alarm records equal a real closed-loop guarded run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxguard
from jaxguard import campaign, envs, guard
from jaxguard.campaign import Condition


@pytest.fixture(scope="module")
def policy():
    return jaxguard.load_policy()


def score_fn(z):
    # any function of the hidden state will do for the guard's logic
    return jnp.abs(z[:, 3]) + z[:, 300]


def test_failsafe_exactly_above_rho(policy):
    obs = jax.random.uniform(jax.random.PRNGKey(0), (200, 5, 4), minval=-1, maxval=1)
    s = np.asarray(score_fn(policy.hidden(obs)))
    rho = float(np.median(s))
    g = guard.GuardedPolicy(policy, score_fn, rho)
    act = np.asarray(g.act(obs))
    np.testing.assert_array_equal(act == guard.FAILSAFE, s > rho)
    np.testing.assert_array_equal(act[s <= rho], np.asarray(policy.act(obs))[s <= rho])
    np.testing.assert_allclose(np.asarray(g.score(obs)), s, rtol=1e-6)
    assert guard.ACTIONS_STAR[guard.FAILSAFE] == "FAILSAFE"
    # jit-able as a whole
    np.testing.assert_array_equal(np.asarray(jax.jit(g.act)(obs)), act)


def test_stop_is_not_a_crash():
    crashed = np.array([True, True, False, False])
    first_alarm = np.array([-1, 5, 3, -1])
    out = guard.guarded_outcomes(crashed, first_alarm)
    np.testing.assert_array_equal(out["crashed"], [True, False, False, False])
    np.testing.assert_array_equal(out["stopped"], [False, True, True, False])


def closed_loop_first_failsafe(policy, g, seeds, episodes):
    """A real guarded run on the clean agent: the first FAILSAFE of each episode (the env is
    then stepped on with the agent's action until the episode ends, as the sweep does)."""
    first = {s: [] for s in seeds}
    with envs.VecEnv("envpool", len(seeds), seeds) as env:
        obs = env.reset()
        t = np.zeros(len(seeds), int)
        fa = np.full(len(seeds), -1)
        resetting = np.zeros(len(seeds), bool)
        while min(len(v) for v in first.values()) < episodes:
            a_star = np.asarray(g.act(obs))
            fa = np.where((a_star == guard.FAILSAFE) & (fa < 0) & ~resetting, t, fa)
            obs, _, term, trunc, _ = env.step(np.asarray(policy.act(obs)))
            live = ~resetting
            t[live] += 1
            ended = live & (term | trunc)
            for i in np.flatnonzero(ended):
                first[seeds[i]].append(fa[i])
            t[resetting] = 0
            fa[resetting] = -1
            resetting = ended
    return first


def test_sweep_alarms_equal_closed_loop(policy):
    seeds = [7, 8]
    z = np.asarray(policy.hidden(jax.random.uniform(jax.random.PRNGKey(1), (64, 5, 4), minval=-1,
                                                    maxval=1)))
    rho = float(np.quantile(np.asarray(score_fn(jnp.asarray(z))), 0.3))
    g = guard.GuardedPolicy(policy, score_fn, rho)
    rec = campaign.run_conditions(policy, [Condition("none", 0.0)], 4, slots=2, seed=7,
                                  monitors={"f": (score_fn, np.array([rho], np.float32))})[0]
    loop = closed_loop_first_failsafe(policy, g, seeds, 4)
    for slot, ep, fa in zip(rec["slot"], rec["episode"], rec["first_alarm"][:, 0, 0]):
        assert loop[seeds[slot]][ep] == fa
    assert np.any(rec["first_alarm"] >= 0)
