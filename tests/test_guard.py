"""The guarded agent: failsafe exactly above ρ, stops are not crashes, and the sweep's
per-step alarm records give the outcomes of a real closed-loop guarded run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import closed_loop_matches_shortcut

import jaxguard
from jaxguard import attacked_rollouts, envs, guard, rollouts
from jaxguard.attacked_rollouts import Condition
from jaxguard.policy import Policy, init_params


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


def test_closed_loop_equals_the_shortcut():
    """A real closed-loop guarded run, GuardedPolicy in the loop: FAILSAFE stops the episode
    (a stop, not a crash) and the slot drives on with its next episode. Episode by episode on
    the same seeds, its outcome is what guard.guarded_outcomes derives from the unguarded run
    with every step scored (the sweep's shortcut), and its episodes are the same scenes."""
    # an untrained agent crashes often, so every kind of episode occurs (see the asserts below)
    pol = Policy(init_params(jax.random.PRNGKey(4)))

    def score(z):
        return z[:, 10] - z[:, 400]

    z = pol.hidden(jax.random.uniform(jax.random.PRNGKey(1), (64, 5, 4), minval=-1, maxval=1))
    rho = float(np.quantile(np.asarray(score(z)), 0.5))
    seeds, per_slot = [7, 8, 9], 4
    unguarded = attacked_rollouts.run_conditions(pol, [Condition("none", 0.0)],
                                                 len(seeds) * per_slot,
                                                 slots=len(seeds), seed=seeds[0],
                                                 monitors={"g": (score, np.array([rho], np.float32))})[0]
    first_alarm = unguarded["first_alarm"][:, 0, 0]
    closed, shortcut = closed_loop_matches_shortcut(pol, score, rho, seeds, per_slot, unguarded,
                                                    first_alarm)
    free = ~shortcut["stopped"]
    for key in ("return", "mean_speed"):
        np.testing.assert_array_equal(closed[key][free], unguarded[key][free], err_msg=key)
    # the test means something only if every kind of episode occurs: stops after some steps,
    # stops of episodes that would have crashed, crashes the guard missed, quiet survivals,
    # and an unstopped episode after a stop in the same slot (the stop kept the scene order)
    stopped, crashed = shortcut["stopped"], unguarded["crashed"]
    assert np.any(stopped & (first_alarm > 0)) and np.any(stopped & crashed)
    assert np.any(~stopped & crashed) and np.any(~stopped & ~crashed)
    by_slot = stopped.reshape(len(seeds), per_slot)
    assert any(np.any(row[:k]) and not row[k] for row in by_slot for k in range(1, per_slot))


def test_failsafe_needs_a_guarded_loop(policy):
    g = guard.GuardedPolicy(policy, score_fn, -np.inf)  # alarms on every observation
    with envs.VecEnv("envpool", 2, [7, 8]) as env:
        with pytest.raises(ValueError, match="action ids must lie in"):
            rollouts.run_episodes(env, rollouts.greedy_policy(g), 1)
        # in a guarded loop every episode stops at once, and the loop still ends
        rec = rollouts.run_episodes(env, rollouts.greedy_policy(g), 3, failsafe=True)
    assert np.all(rec["stopped"]) and not np.any(rec["crashed"]) and np.all(rec["length"] == 0)
    assert np.all(np.isnan(rec["mean_speed"])) and np.all(rec["action_counts"] == 0)
