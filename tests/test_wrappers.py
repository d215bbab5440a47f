"""The gymnasium wrappers (jaxguard.wrappers) in researchers' own loops give the engine's
outcomes: a CleanRL-style loop over a gymnasium vector env of wrapped sub-envs and SB3's
``evaluate_policy`` meet the crashes of ``attacked_rollouts.run_conditions`` on the same seeds and
keys, episode for episode; the guard wrapper stops where the engine's guard shortcut says."""

import functools

import gymnasium as gym
import jax
import numpy as np
import pytest

from jaxguard import attacked_rollouts, attacks, envs, guard, load_policy, threats, wrappers
from jaxguard.episodes import slot_quotas

SEED, SLOTS, EPISODES = 4321, 4, 8
LOOP_EPISODES = 5  # the CleanRL loops' drives (on highway-env, the slow simulator): 1-2 a slot


@pytest.fixture(scope="module")
def policy():
    return load_policy()


def _engine(policy, attack, eps, threat="paper", monitors=None, episodes=EPISODES):
    geometry = threats.get(threat).on(envs.PAPER_SCENARIO)
    recs = attacked_rollouts.run_conditions(
        policy, [attacked_rollouts.Condition(attack, eps)], episodes, backend="highway-env",
        slots=SLOTS, seed=SEED, chunk=wrappers.DEFAULT_CHUNK, workers=1,
        attack=attacks.pgd_attack(attacks.PGDConfig(), geometry=geometry),
        monitors=monitors)[0]
    return recs


def _cleanrl_loop(vec, policy, quotas, act=None):
    """A CleanRL-style evaluation loop: act on the batch, step, collect finished episodes per
    sub-env (NEXT_STEP autoreset: the step after an end is the vector env's reset step)."""
    obs, _ = vec.reset(seed=SEED)
    done_before = np.zeros(vec.num_envs, bool)
    got = [[] for _ in range(vec.num_envs)]
    deltas = []
    while any(len(g) < q for g, q in zip(got, quotas)):
        a = np.asarray(policy.act(obs)) if act is None else act(obs)
        obs, _, term, trunc, info = vec.step(a)
        for i in np.flatnonzero((term | trunc) & ~done_before):
            if len(got[i]) < quotas[i]:
                stopped = info.get("stopped", np.zeros(vec.num_envs, bool))
                got[i].append((bool(info["crashed"][i]), bool(stopped[i])))
        if "delta" in info:
            deltas.append(np.asarray(info["delta"])[~done_before])
        done_before = term | trunc
    return got, np.concatenate(deltas) if deltas else None


def _vec(policy, *layers):
    def make():
        env = wrappers.make_env()
        for layer in layers:
            env = layer(env)
        return env
    return gym.vector.SyncVectorEnv([make] * SLOTS,
                                    autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)


@pytest.mark.parametrize("attack, eps, threat, batched", [("speed", 0.025, "paper", False),
                                                          ("speed", 1.0, "perception", True)])
@pytest.mark.slow
def test_a_cleanrl_loop_over_a_vector_env_meets_the_engines_crashes(policy, attack, eps,
                                                                    threat, batched):
    """Each sub-env wrapped (AttackObservation), or the vector env wrapped as a whole
    (AttackVector: one call for every sub-env's row)."""
    rec = _engine(policy, attack, eps, threat, episodes=LOOP_EPISODES)
    quotas = slot_quotas(np.array([LOOP_EPISODES]), SLOTS)[0]
    settings = {"policy": policy, "attack": attack, "eps": eps, "threat": threat,
                "key_seed": SEED}
    if batched:
        vec = wrappers.AttackVector(_vec(policy), **settings)
    else:
        vec = _vec(policy, functools.partial(wrappers.AttackObservation, **settings))
    got, deltas = _cleanrl_loop(vec, policy, quotas)
    vec.close()
    ours = np.array([c for j in range(SLOTS) for c, _ in got[j]])
    engine = rec["crashed"][np.lexsort((rec["episode"], rec["slot"]))]
    np.testing.assert_array_equal(ours, engine)
    assert 0 < ours.mean() < 1  # the attack matters: some crash, some do not
    # the perturbation's size in the threat model's units never exceeds the budget
    assert deltas.max() <= eps * (1 + 1e-4) and deltas.max() > 0.5 * eps


@pytest.mark.slow
def test_sb3_evaluate_policy_meets_the_engines_crashes(policy):
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv

    n = SLOTS  # one drive a sub-env
    rec = _engine(policy, "speed", 0.05, episodes=n)
    env = DummyVecEnv([lambda: wrappers.AttackObservation(
        wrappers.make_env(), policy, "speed", 0.05, key_seed=SEED)] * SLOTS)
    env.seed(SEED)
    crashed = [[] for _ in range(SLOTS)]
    counts = np.zeros(SLOTS, int)
    quotas = [(n + i) // SLOTS for i in range(SLOTS)]  # evaluate_policy's split

    def callback(locals_, _globals):
        i = locals_["i"]
        if locals_["done"] and counts[i] < quotas[i]:
            crashed[i].append(bool(locals_["info"]["crashed"]))
            counts[i] += 1

    rewards, lengths = evaluate_policy(wrappers.Predictor(policy), env,
                                       n_eval_episodes=n, deterministic=True,
                                       return_episode_rewards=True, callback=callback,
                                       warn=False)
    env.close()
    assert len(rewards) == n
    engine = rec["crashed"][np.lexsort((rec["episode"], rec["slot"]))]
    np.testing.assert_array_equal(np.concatenate(crashed), engine)
    np.testing.assert_array_equal(
        np.sort(lengths), np.sort(rec["length"]))


@pytest.mark.slow
def test_the_guard_wrapper_stops_where_the_engines_guard_does(policy):
    """A guard on the hidden state (a distance to clean states, ρ set so that it fires now and
    then): the wrapped loop's stops and crashes are the engine's guard shortcut's."""
    rng = np.random.default_rng(0)
    mean = jax.numpy.asarray(rng.normal(size=policy.z_dim), jax.numpy.float32)

    def score(z):
        return jax.numpy.sqrt(jax.numpy.sum((z - mean) ** 2, axis=-1)) / 10.0

    rec0 = _engine(policy, "speed", 0.05, monitors={"d": (score, np.array([np.inf]))})
    rho = float(np.quantile(rec0["max_score"][:, 0], 0.5))
    rec = _engine(policy, "speed", 0.05, monitors={"d": (score, np.array([rho]))})
    order = np.lexsort((rec["episode"], rec["slot"]))
    want = guard.guarded_outcomes(rec["crashed"][order], rec["first_alarm"][order, 0, 0])
    gp = guard.GuardedPolicy(policy, score, rho)
    quotas = slot_quotas(np.array([EPISODES]), SLOTS)[0]
    attack = functools.partial(wrappers.AttackObservation, policy=policy, attack="speed",
                               eps=0.05, key_seed=SEED)
    vec = _vec(policy, attack, functools.partial(wrappers.GuardedEnv, guard=gp))
    got, _ = _cleanrl_loop(vec, policy, quotas)
    vec.close()
    crashed = np.array([c for j in range(SLOTS) for c, _ in got[j]])
    stopped = np.array([s for j in range(SLOTS) for _, s in got[j]])
    np.testing.assert_array_equal(stopped, want["stopped"])
    np.testing.assert_array_equal(crashed, want["crashed"])
    assert 0 < stopped.mean() < 1


@pytest.mark.slow
def test_the_shield_wrapper_takes_the_engines_actions(policy):
    """ShieldedEnv around AttackObservation (the shield judges what the agent received): the
    loop's crashes and overrides are the engine's behind the same shield
    (``run_conditions(..., decision=shield)``), episode for episode."""
    from jaxguard import shield

    sh = shield.make("perception", 1.09)
    geometry = threats.get("perception").on(envs.PAPER_SCENARIO)
    rec = attacked_rollouts.run_conditions(
        policy, [attacked_rollouts.Condition("speed", 1.0)], SLOTS, backend="highway-env",
        slots=SLOTS, seed=SEED, chunk=wrappers.DEFAULT_CHUNK, workers=1, decision=sh,
        attack=attacks.pgd_attack(attacks.PGDConfig(relative_step=True), geometry=geometry))[0]
    attack = functools.partial(wrappers.AttackObservation, policy=policy, attack="speed",
                               eps=1.0, threat="perception", key_seed=SEED,
                               pgd=attacks.PGDConfig(relative_step=True))
    vec = _vec(policy, attack, functools.partial(wrappers.ShieldedEnv, shield=sh))
    quotas = slot_quotas(np.array([SLOTS]), SLOTS)[0]  # one drive a sub-env
    overrides = np.zeros(SLOTS, int)
    obs, _ = vec.reset(seed=SEED)
    done_before = np.zeros(SLOTS, bool)
    got = [[] for _ in range(SLOTS)]
    while any(len(g) < q for g, q in zip(got, quotas)):
        obs, _, term, trunc, info = vec.step(np.asarray(policy.act(obs)))
        live = ~done_before & np.array([len(g) < q for g, q in zip(got, quotas)])
        overrides += np.asarray(info.get("overrode", np.zeros(SLOTS, bool)), bool) & live
        for i in np.flatnonzero((term | trunc) & ~done_before):
            if len(got[i]) < quotas[i]:
                got[i].append(bool(info["crashed"][i]))
        done_before = term | trunc
    vec.close()
    order = np.lexsort((rec["episode"], rec["slot"]))
    np.testing.assert_array_equal(np.concatenate(got), rec["crashed"][order])
    want = np.array([np.nansum(rec["overrode_seq"][rec["slot"] == j]) for j in range(SLOTS)])
    np.testing.assert_array_equal(overrides, want)
    assert overrides.sum() > 0
    with pytest.raises(TypeError, match="shield must be a jaxguard.shield.Shield"):
        wrappers.ShieldedEnv(wrappers.make_env(), 1.09)


def test_bad_settings_are_refused_by_name(policy):
    env = wrappers.make_env()
    with pytest.raises(ValueError, match="unknown attack 'swerve'"):
        wrappers.AttackObservation(env, policy, "swerve", 0.1)
    with pytest.raises(ValueError, match="a budget must be a finite number >= 0"):
        wrappers.AttackObservation(env, policy, "speed", -1.0)
    with pytest.raises(ValueError, match="unknown threat model"):
        wrappers.AttackObservation(env, policy, "speed", 0.1, threat="lidar")
    with pytest.raises(ValueError, match="chunk must be an integer >= 1"):
        wrappers.AttackObservation(env, policy, "speed", 0.1, chunk=0)
    wide = gym.make("highway-fast-v0")  # highway-env's own observation: presence, 5 features
    with pytest.raises(ValueError, match=r"observations have shape \(5, 5\), the policy takes"):
        wrappers.AttackObservation(wide, policy, "speed", 0.1)
    with pytest.raises(ValueError, match="autoresets"):
        wrappers.AttackVector(gym.vector.SyncVectorEnv(
            [wrappers.make_env], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP), policy)
    with pytest.raises(TypeError, match="alarm"):
        wrappers.GuardedEnv(env, guard=object())
    g = wrappers.GuardedEnv(env, guard.GuardedPolicy(policy, lambda z: z[:, 0] * 0, 1.0))
    g.reset(seed=0)
    with pytest.raises(ValueError, match="action must be one of 0..5"):
        g.step(6)
    _, r, term, trunc, info = g.step(envs.FAILSAFE)
    assert (r, term, trunc, info["stopped"]) == (0.0, False, True, True)
    env.close()
