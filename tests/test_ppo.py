import dataclasses
import json
import shutil

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from probe_envs import ProbeEnv, sign_obs, step_obs, zeros_obs

from jaxguard import policy as policy_lib
from jaxguard import ppo

PROBE = ppo.PPOConfig(num_envs=16, num_steps=16, epochs=4, minibatches=2, lr=1e-3,
                      anneal_lr=False, total_steps=16 * 16 * 80, eval_every=0, seed=0)


def _value(params, obs):
    return np.asarray(ppo.actor_critic(params, jnp.asarray(obs))[1])


def gae_loop(reward, value, next_value, terminated, done, gamma, gae_lambda):
    """The reference: GAE as a plain NumPy loop backwards over time."""
    reward, value, next_value = map(np.asarray, (reward, value, next_value))
    terminated, done = np.asarray(terminated), np.asarray(done)
    adv = np.zeros_like(value)
    last = np.zeros_like(value[0])
    for t in reversed(range(len(reward))):
        delta = reward[t] + gamma * (1 - terminated[t]) * next_value[t] - value[t]
        last = delta + gamma * gae_lambda * (1 - done[t]) * last
        adv[t] = last
    return adv, adv + value


def test_gae_scan_matches_loop():
    rng = np.random.default_rng(0)
    T, N = 37, 5
    reward = rng.normal(size=(T, N)).astype(np.float32)
    value = rng.normal(size=(T, N)).astype(np.float32)
    next_value = rng.normal(size=(T, N)).astype(np.float32)
    done = (rng.random((T, N)) < 0.2).astype(np.float32)
    terminated = done * (rng.random((T, N)) < 0.5)
    a1, r1 = ppo.compute_gae(reward, value, next_value, terminated, done, 0.9, 0.8)
    a2, r2 = gae_loop(reward, value, next_value, terminated, done, 0.9, 0.8)
    np.testing.assert_allclose(np.asarray(a1), a2, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(r1), r2, rtol=1e-5, atol=1e-5)


def test_gae_bootstraps_truncation_but_not_termination():
    # One step, reward 1, V(next) = 10: truncation bootstraps, a crash does not.
    one = np.ones((1, 1), np.float32)
    zero = np.zeros((1, 1), np.float32)
    adv_trunc, _ = ppo.compute_gae(one, zero, 10 * one, zero, one, 0.5, 0.9)
    adv_term, _ = ppo.compute_gae(one, zero, 10 * one, one, one, 0.5, 0.9)
    assert float(adv_trunc[0, 0]) == pytest.approx(1 + 0.5 * 10)
    assert float(adv_term[0, 0]) == pytest.approx(1.0)


@pytest.mark.slow
def test_constant_reward_value_is_one_over_one_minus_gamma():
    # Reward 1 forever, cut by 5-step time limits: only a correct truncation bootstrap
    # gives V = 1 / (1 - γ) = 5 (without it V would average about 3).
    env = ProbeEnv(16, zeros_obs, lambda o, a, t: np.ones(len(a)), horizon=5, terminate=False)
    cfg = dataclasses.replace(PROBE, gamma=0.8, total_steps=16 * 16 * 150)
    params, _ = ppo.train(cfg, env=env, progress=False)
    v = _value(params, np.zeros((1, 5, 4), np.float32))[0]
    assert v == pytest.approx(5.0, abs=0.35)


@pytest.mark.parametrize("terminate", [True, False])
def test_episode_statistics_skip_the_reset_steps(terminate):
    # 3-step episodes paying 1 per step, so every finished episode has return 3 and length 3:
    # any NEXT_STEP reset step counted would make them 4 (or add its reward, here 0)
    env = ProbeEnv(4, zeros_obs, lambda o, a, t: np.ones(len(a)), horizon=3,
                   terminate=terminate)
    cfg = dataclasses.replace(PROBE, num_envs=4, num_steps=8, epochs=1, total_steps=4 * 8 * 3)
    _, hist = ppo.train(cfg, env=env, progress=False)
    assert [h["ep_length"] for h in hist] == [3.0] * 3
    assert [h["ep_return"] for h in hist] == [3.0] * 3
    assert [h["crash_rate"] for h in hist] == [float(terminate)] * 3


@pytest.mark.slow
def test_observation_dependent_reward():
    env = ProbeEnv(16, sign_obs, lambda o, a, t: o[:, 0, 0], horizon=1)
    params, _ = ppo.train(PROBE, env=env, progress=False)
    obs = np.zeros((2, 5, 4), np.float32)
    obs[:, 0, 0] = [1.0, -1.0]
    np.testing.assert_allclose(_value(params, obs), [1.0, -1.0], atol=0.15)


@pytest.mark.slow
def test_two_step_discounting():
    # Reward 1 only at the end of a 2-step episode: V(first) = γ, V(second) = 1.
    env = ProbeEnv(16, step_obs, lambda o, a, t: (np.asarray(t) == 1).astype(float), horizon=2)
    cfg = dataclasses.replace(PROBE, gamma=0.5)
    params, _ = ppo.train(cfg, env=env, progress=False)
    obs = np.zeros((2, 5, 4), np.float32)
    obs[:, 0, 0] = [1.0, -1.0]
    np.testing.assert_allclose(_value(params, obs), [0.5, 1.0], atol=0.12)


@pytest.mark.slow
def test_action_dependent_reward_learns_the_best_action():
    env = ProbeEnv(16, sign_obs, lambda o, a, t: (a == 3).astype(float), horizon=1)
    params, _ = ppo.train(PROBE, env=env, progress=False)
    obs = np.zeros((2, 5, 4), np.float32)
    obs[:, 0, 0] = [1.0, -1.0]
    logits, value = ppo.actor_critic(params, jnp.asarray(obs))
    assert np.all(np.asarray(jnp.argmax(logits, -1)) == 3)
    assert np.all(np.asarray(value) > 0.8)


@pytest.mark.slow
def test_action_and_observation_dependent_reward():
    # Reward 1 for LANE_LEFT (0) when obs = +1 and for LANE_RIGHT (2) when obs = -1.
    def reward(o, a, t):
        return np.where(o[:, 0, 0] > 0, a == 0, a == 2).astype(float)

    env = ProbeEnv(16, sign_obs, reward, horizon=1)
    params, _ = ppo.train(PROBE, env=env, progress=False)
    obs = np.zeros((2, 5, 4), np.float32)
    obs[:, 0, 0] = [1.0, -1.0]
    logits, _ = ppo.actor_critic(params, jnp.asarray(obs))
    assert list(np.asarray(jnp.argmax(logits, -1))) == [0, 2]


def test_update_compiles_once():
    cfg = dataclasses.replace(PROBE, num_envs=4, num_steps=8)
    tx = ppo.make_optimizer(cfg)
    params = policy_lib.init_params(jax.random.PRNGKey(0))
    opt_state = tx.init(params)
    # traced (hence compiled) once for three calls of the same shapes, or chex raises
    update = jax.jit(chex.assert_max_traces(ppo.make_update(cfg, tx), n=1))
    T, N = cfg.num_steps, cfg.num_envs
    z = jnp.zeros((T, N))
    batch = ppo.Batch(jnp.zeros((T, N, 5, 4)), jnp.zeros((T, N), jnp.int32), z, z, z, z, z,
                      jnp.ones((T, N)))
    for i in range(3):
        params, opt_state, _ = update(params, opt_state, batch, jnp.zeros(N),
                                      jax.random.PRNGKey(i))


def test_train_smoke_on_envpool_checkpoints_and_resume(tmp_path):
    cfg = ppo.PPOConfig(num_envs=8, num_steps=16, epochs=2, minibatches=2,
                        total_steps=8 * 16 * 10, eval_every=5, eval_episodes=16)
    params, hist = ppo.train(cfg, tmp_path / "run", progress=False)
    assert len(hist) == 10 and all(np.isfinite(h["v_loss"]) for h in hist)
    assert "eval_crash_rate" in hist[4] and "eval_crash_rate" in hist[9]
    assert len(list((tmp_path / "run" / "evals").glob("*.msgpack"))) == 2
    for name in ("best.msgpack", "best.json", "last.msgpack", "train_state.msgpack", "log.jsonl"):
        assert (tmp_path / "run" / name).exists()
    pol = policy_lib.load_policy(tmp_path / "run" / "last.msgpack")
    np.testing.assert_allclose(
        np.asarray(pol.logits(jnp.zeros((3, 5, 4)))),
        np.asarray(ppo.actor_critic(params, jnp.zeros((3, 5, 4)))[0]), rtol=1e-6)
    # Starting again without --resume is refused; with resume the run is already complete.
    with pytest.raises(FileExistsError, match="resume"):
        ppo.train(cfg, tmp_path / "run", progress=False)
    longer = dataclasses.replace(cfg, total_steps=8 * 16 * 12)
    with pytest.raises(ValueError, match="changed config"):
        ppo.train(longer, tmp_path / "run", resume=True, progress=False)
    _, hist2 = ppo.train(cfg, tmp_path / "run", resume=True, progress=False)
    assert hist2 == []
    state = json.loads((tmp_path / "run" / "config.json").read_text())
    assert state["total_steps"] == cfg.total_steps


def test_constant_lr_run_can_be_extended_on_resume(tmp_path):
    cfg = ppo.PPOConfig(num_envs=8, num_steps=16, epochs=1, minibatches=2, anneal_lr=False,
                        total_steps=8 * 16 * 3, eval_every=0)
    _, hist = ppo.train(cfg, tmp_path / "run", progress=False)
    longer = dataclasses.replace(cfg, total_steps=8 * 16 * 5)
    _, more = ppo.train(longer, tmp_path / "run", resume=True, progress=False)
    assert [h["update"] for h in hist + more] == list(range(1, 6))
    state = json.loads((tmp_path / "run" / "config.json").read_text())
    assert state["total_steps"] == longer.total_steps
    with pytest.raises(ValueError, match="changed config.*gamma"):
        ppo.train(dataclasses.replace(longer, gamma=0.9), tmp_path / "run", resume=True,
                  progress=False)


@pytest.mark.parametrize("field,value,match", [
    ("backend", "carla", "unknown backend 'carla'"),
    ("num_envs", 0, "num_envs must be >= 1"),
    ("minibatches", 3, "divisible"),
    ("gamma", 1.5, "gamma must lie in"),
    ("lr", 0.0, "lr must be > 0"),
])
def test_config_validation(field, value, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(ppo.PPOConfig(), **{field: value}).validate()


def test_selection_prefers_the_fastest_safe_policy():
    def score(crash, speed):
        return ppo.selection_score({"crash_rate": crash, "mean_speed": speed}, 23.5, 0.06)

    assert score(0.05, 24.0) < score(0.02, 23.6)  # both meet the targets: faster wins
    assert score(0.05, 23.6) < score(0.01, 22.0)  # meeting both beats missing one
    assert score(0.05, 22.0) < score(0.20, 22.5)  # 14 crash points over outweigh 0.5 m/s
    assert score(0.05, 21.0) < score(0.05, 20.0)


@pytest.mark.slow
def test_checkpoints_record_the_slot_seeds_they_saw(tmp_path):
    """Every saved policy records its training slots (merged over a resumed run's segments,
    whose seeds shift with the update index, and over the policy it was fine-tuned from) and the
    slots of the greedy evaluations that selected it (jaxguard.seeds)."""
    cfg = ppo.PPOConfig(num_envs=4, num_steps=8, epochs=1, minibatches=1, anneal_lr=False,
                        total_steps=4 * 8, eval_every=1, eval_episodes=4, seed=1)
    run = tmp_path / "run"
    ppo.train(cfg, run, progress=False)
    select = [[2**30, 2**30 + 4]]
    first = [[1_000_003, 1_000_007]]  # seed · 1 000 003, 4 slots
    for name in ("last", "best"):
        c = json.loads((run / f"{name}.json").read_text())
        assert (c["train_seeds"], c["select_seeds"]) == (first, select), name
        assert "seeds_incomplete" not in c
    # resumed for two more updates: the slots move on by start · num_envs = 4
    longer = dataclasses.replace(cfg, total_steps=4 * 8 * 3)
    ppo.train(longer, run, resume=True, progress=False)
    c = json.loads((run / "last.json").read_text())
    assert c["train_seeds"] == [[1_000_003, 1_000_011]] and c["select_seeds"] == select
    # a resume with nothing left to train adds nothing
    ppo.train(longer, run, resume=True, progress=False)
    assert json.loads((run / "seeds.json").read_text())["train_seeds"] == [[1_000_003, 1_000_011]]
    # fine-tuned from it with seed 0 and no evaluations: its ranges and the parent's
    tuned = dataclasses.replace(cfg, seed=0, eval_every=0, init_from=str(run / "last.msgpack"))
    ppo.train(tuned, tmp_path / "tuned", progress=False)
    c = json.loads((tmp_path / "tuned" / "last.json").read_text())
    assert c["train_seeds"] == [[0, 4], [1_000_003, 1_000_011]] and c["select_seeds"] == select
    # from a policy that records nothing, the record says what is unknown
    old = json.loads((run / "last.json").read_text())
    for k in ("train_seeds", "select_seeds"):
        old.pop(k)
    shutil.copyfile(run / "last.msgpack", tmp_path / "old.msgpack")
    (tmp_path / "old.json").write_text(json.dumps(old))
    ppo.train(dataclasses.replace(tuned, init_from=str(tmp_path / "old.msgpack")),
              tmp_path / "from_old", progress=False)
    c = json.loads((tmp_path / "from_old" / "last.json").read_text())
    assert c["train_seeds"] == [[0, 4]] and "records no training seeds" in c["seeds_incomplete"]
