"""SA-PPO (jaxguard.sappo and its place in jaxguard.ppo): the regulariser vanishes at ε = 0, its
inner PGD finds much worse perturbations than a random one of the same norm, a few regularised
updates make the shipped policy smoother under attack, and bad settings are refused."""

import dataclasses
import functools
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import clean_driving_states, cli_fails
from probe_envs import ProbeEnv, sign_obs

import jaxguard
from experiments import train as train_cli
from jaxguard import envs, episodes, ppo, sappo, smoothing, threats

EPS = 0.05  # where the shipped policy breaks (docs/results.md: ε50 of 0.02-0.05)
# a real minibatch setting: 256 rollout rows, 2 minibatches, plain lr as in the fine-tuning stages
CFG = ppo.PPOConfig(num_envs=8, num_steps=32, epochs=4, minibatches=2, lr=2e-4,
                    anneal_lr=False, sa_eps=EPS)


def _leaves_equal(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in
               zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True))


@pytest.fixture(scope="module")
def shipped():
    """The shipped policy's parameters (actor and critic), as the trainer holds them."""
    return jax.tree_util.tree_map(jnp.asarray, jaxguard.load_policy().params)


@pytest.fixture(scope="module")
def states():
    """A fixed batch of 128 real driving states (16 envpool scenes, 8 greedy steps each)."""
    return jnp.asarray(clean_driving_states(jaxguard.load_policy(), 16, 7, 8))


@pytest.fixture(scope="module")
def rollout(shipped):
    """One real PPO rollout of the shipped policy (8 envpool slots × 32 steps) as the trainer
    builds it: ``(Batch, last_value)``."""
    step_fn = jax.jit(lambda p, o, k: ppo.sample_action(p, o, k))
    with envs.make_vec_env("envpool", CFG.num_envs, 321) as env:
        buf, obs, _, _ = ppo.rollout(env, episodes.Book(CFG.num_envs).track("return"),
                                     env.reset(), shipped, jax.random.PRNGKey(0), step_fn,
                                     CFG.num_steps)
    batch = ppo.Batch(**{f: jnp.asarray(buf[f]) for f in ppo.Batch._fields})
    return batch, ppo.actor_critic(shipped, jnp.asarray(obs))[1]


@functools.cache
def _compiled(cfg):
    """``(optimiser, jitted update)`` of ``cfg``, one per config: the tests that update with the
    same config run one program (traced and compiled once) as a fresh ``jax.jit`` would."""
    tx = ppo.make_optimizer(cfg)
    return tx, jax.jit(ppo.make_update(cfg, tx))


def _updates(cfg, params, rollout, eps, n=1):
    """``n`` jitted updates of ``cfg`` from ``params`` (fresh optimiser) at ε_train ``eps``
    (None: called as plain PPO is, without the argument); returns (params, last stats)."""
    tx, update = _compiled(cfg)
    opt_state, (batch, last_value) = tx.init(params), rollout
    for i in range(n):
        extra = () if eps is None else (jnp.float32(eps),)
        params, opt_state, stats = update(params, opt_state, batch, last_value,
                                          jax.random.PRNGKey(10 + i), *extra)
    return params, stats


@jax.jit
def _attacked_kl_rows(params, states):
    # one program for every policy and test (the parameters and states are arguments)
    return sappo.attacked_kl(lambda x: ppo.actor_logits(params, x), states, EPS,
                             jax.random.PRNGKey(1))[0]


def _attacked_kl(params, states):
    # the same search (key, 20 steps) against each policy: its own worst case in the ball
    return float(_attacked_kl_rows(params, states).mean())


def test_eps_schedule_ramps_linearly_then_holds():
    got = [sappo.eps_at(u, 10, 0.1, 0.5) for u in range(10)]
    np.testing.assert_allclose(got, [0.02, 0.04, 0.06, 0.08] + [0.1] * 6)
    assert [sappo.eps_at(u, 10, 0.1, 0.0) for u in (0, 9)] == [0.1, 0.1]
    assert sappo.eps_at(0, 3, 0.1, 1.0) == pytest.approx(0.1 / 3)


def test_coef_zero_is_plain_ppo_bit_for_bit(shipped, rollout):
    # with κ = 0 the other SA settings and an ε argument change nothing: the regulariser is not
    # built and the key stream (minibatch permutations) is PPO's
    plain, stats = _updates(dataclasses.replace(CFG, sa_eps=0.05), shipped, rollout, None)
    other = dataclasses.replace(CFG, sa_eps=0.3, sa_eps_warmup=0.0, sa_steps=3, sa_step_size=1.0)
    same, same_stats = _updates(other, shipped, rollout, 0.3)
    assert _leaves_equal(plain, same)
    assert "sa_kl" not in stats and set(stats) == set(same_stats)


def test_regulariser_is_zero_at_eps_zero_and_the_update_is_ppos(shipped, rollout):
    plain, _ = _updates(CFG, shipped, rollout, None)
    sa_cfg = dataclasses.replace(CFG, sa_coef=1.0)
    at_zero, stats = _updates(sa_cfg, shipped, rollout, 0.0)
    assert float(stats["sa_kl"]) == 0.0 and float(stats["sa_eps"]) == 0.0
    # the same minibatches, and a regulariser whose gradient is round-off (KL(p ‖ p) = 0 is a
    # minimum): the parameters agree to float32 precision
    for a, b in zip(jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(at_zero),
                    strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-6)
    # not vacuous: at ε = 0.05 the same update moves the parameters well away from PPO's
    at_eps, stats = _updates(sa_cfg, shipped, rollout, EPS)
    assert float(stats["sa_kl"]) > 0.1 and float(stats["sa_eps"]) == pytest.approx(EPS)
    diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(
        jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(at_eps), strict=True))
    assert diff > 1e-3


def test_inner_pgd_beats_a_random_perturbation_of_the_same_norm(shipped, states):
    logits = lambda x: ppo.actor_logits(shipped, x)
    x_adv = sappo.worst_case_obs(logits, states, EPS, jax.random.PRNGKey(1), steps=CFG.sa_steps,
                                 step_size=CFG.sa_step_size)
    delta = (x_adv - states).reshape(len(states), -1)
    norm = jnp.linalg.norm(delta, axis=1)
    assert float(norm.max()) <= EPS * (1 + 1e-5)
    assert float(jnp.abs(x_adv).max()) <= 1.0
    u = jax.random.normal(jax.random.PRNGKey(2), delta.shape)
    x_rand = states + (u / jnp.linalg.norm(u, axis=1, keepdims=True) * norm[:, None]).reshape(
        states.shape)
    x_rand = jnp.clip(x_rand, -1.0, 1.0)  # the box, as PGD's iterates (only shortens δ)
    kl_pgd = sappo.policy_kl(logits(states), logits(x_adv))
    kl_rand = sappo.policy_kl(logits(states), logits(x_rand))
    # measured: 2.2 vs 0.12 on the mean, PGD ahead on 97 % of the rows
    assert float(kl_pgd.mean()) > 5 * float(kl_rand.mean())
    assert float((kl_pgd > kl_rand).mean()) > 0.9


def test_regularised_updates_lower_the_attacked_kl(shipped, rollout, states):
    before = _attacked_kl(shipped, states)
    plain, _ = _updates(CFG, shipped, rollout, None, n=2)
    robust, stats = _updates(dataclasses.replace(CFG, sa_coef=1.0), shipped, rollout, EPS, n=2)
    kl_plain, kl_robust = _attacked_kl(plain, states), _attacked_kl(robust, states)
    # measured: 2.18 before, 2.12 after two PPO updates, 1.70 after two SA-PPO updates (κ = 1)
    assert kl_robust < 0.9 * kl_plain and kl_robust < 0.9 * before
    assert np.isfinite(float(stats["sa_kl"]))


def test_update_compiles_once_for_every_eps():
    cfg = dataclasses.replace(CFG, num_envs=4, num_steps=8, sa_coef=0.1, sa_steps=2)
    tx = ppo.make_optimizer(cfg)
    params = ppo.policy_lib.init_params(jax.random.PRNGKey(0))
    opt_state = tx.init(params)
    update = jax.jit(chex.assert_max_traces(ppo.make_update(cfg, tx), n=1))
    T, N = cfg.num_steps, cfg.num_envs
    z = jnp.zeros((T, N))
    batch = ppo.Batch(jnp.zeros((T, N, 5, 4)), jnp.zeros((T, N), jnp.int32), z, z, z, z, z,
                      jnp.ones((T, N)))
    for u in range(3):  # a ramp of ε: one trace, or chex raises
        params, opt_state, stats = update(params, opt_state, batch, jnp.zeros(N),
                                          jax.random.PRNGKey(u), jnp.float32(cfg.sa_eps_at(u)))
    assert float(stats["sa_eps"]) == pytest.approx(cfg.sa_eps_at(2))


@pytest.mark.slow
def test_train_follows_the_eps_schedule_and_resumes_an_older_run(tmp_path):
    cfg = ppo.PPOConfig(num_envs=4, num_steps=8, epochs=1, minibatches=1, anneal_lr=False,
                        total_steps=4 * 8 * 4, eval_every=0, sa_coef=0.1, sa_eps=0.1,
                        sa_eps_warmup=0.5, sa_steps=2)
    _, hist = ppo.train(cfg, env=ProbeEnv(4, sign_obs, lambda o, a, t: o[:, 0, 0]),
                        progress=False)
    np.testing.assert_allclose([h["sa_eps"] for h in hist], [0.05, 0.1, 0.1, 0.1], rtol=1e-6)
    assert all(np.isfinite(h["sa_kl"]) for h in hist)
    # a run whose config.json predates the SA-PPO fields resumes (they had their defaults)
    plain = ppo.PPOConfig(num_envs=4, num_steps=8, epochs=1, minibatches=1, anneal_lr=False,
                          total_steps=4 * 8, eval_every=0)
    env = lambda: ProbeEnv(4, sign_obs, lambda o, a, t: o[:, 0, 0])
    ppo.train(plain, tmp_path / "run", env=env(), progress=False)
    path = tmp_path / "run" / "config.json"
    old = {k: v for k, v in json.loads(path.read_text()).items() if not k.startswith("sa_")}
    path.write_text(json.dumps(old))
    _, more = ppo.train(dataclasses.replace(plain, total_steps=4 * 8 * 2), tmp_path / "run",
                        env=env(), resume=True, progress=False)
    assert [h["update"] for h in more] == [2]
    with pytest.raises(ValueError, match="changed config.*sa_coef"):
        ppo.train(dataclasses.replace(plain, total_steps=4 * 8 * 3, sa_coef=0.1),
                  tmp_path / "run", env=env(), resume=True, progress=False)


@pytest.mark.parametrize("field,value,match", [
    ("sa_coef", -0.1, "sa_coef must be finite and >= 0, got -0.1"),
    ("sa_coef", float("nan"), "sa_coef must be finite"),
    ("sa_eps", -0.05, "sa_eps must be finite and >= 0"),
    ("sa_eps", float("inf"), "sa_eps must be finite"),
    ("sa_eps_warmup", 1.5, r"sa_eps_warmup must lie in \[0, 1\]"),
    ("sa_steps", 0, "sa_steps must be >= 1, got 0"),
    ("sa_step_size", 0.0, "sa_step_size must be finite and > 0"),
])
def test_bad_sa_settings_are_refused(field, value, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(ppo.PPOConfig(), **{field: value}).validate()


def test_sa_coef_without_a_budget_is_refused(tmp_path, capsys):
    with pytest.raises(ValueError, match="sa_coef > 0 needs sa_eps > 0"):
        ppo.PPOConfig(sa_coef=0.1, sa_eps=0.0).validate()
    # the flags exist on the training command and are checked before any work
    cli_fails(train_cli.main, ["--sa-coef", "0.1", "--sa-eps", "0", "--run-dir",
                               str(tmp_path / "r")], capsys, "sa_eps > 0")
    assert not (tmp_path / "r").exists()


def test_the_shipped_robust_policy_is_smoother_under_attack(shipped, states):
    """``load_policy("robust")`` (experiments/train_robust.sh): on the fixed batch of real
    states its worst-case KL in the ε-ball is a small fraction of the shipped policy's, and its
    checkpoint records the SA-PPO training it came from."""
    robust = jaxguard.load_policy("robust")
    kl_robust = _attacked_kl(jax.tree_util.tree_map(jnp.asarray, robust.params), states)
    kl_shipped = _attacked_kl(shipped, states)
    assert kl_robust < 0.25 * kl_shipped, (kl_robust, kl_shipped)
    assert robust.config["ppo"]["sa_coef"] > 0 and robust.config["ppo"]["sa_eps"] == EPS
    # its scenes stay disjoint from the evaluation streams (the seed check passes)
    from jaxguard import seeds

    seeds.check_policy(robust.config, {"evaluation": seeds.stream_range("evaluation", 0, 64)})


# --------------------------------------------------------------------------- the noise-stability
# regulariser (a base policy for randomized smoothing) and SA-PPO in a threat model's geometry

PERCEPTION = threats.get("perception").geometry()
SIGMA = 0.5  # m and m/s, the certify study's default


def test_noise_only_on_the_touched_entries_at_the_smoothing_scale(states):
    x = states[:64]
    noisy = sappo.noisy_obs(x, jax.random.PRNGKey(3), SIGMA, 8, PERCEPTION)
    assert noisy.shape == (64, 8, 5, 4)
    eta = np.asarray(noisy - x[:, None])
    present = np.asarray(jnp.any(x != 0, axis=-1))  # (R, V)
    touched = np.broadcast_to((present & (np.arange(5) > 0))[:, None, :, None], eta.shape)
    assert np.all(eta[~touched] == 0)  # the ego row and absent vehicles: exactly untouched
    assert np.all(eta[touched] != 0)
    # in world units it is N(0, σ²) on every touched entry: smoothing's own noise
    u = (eta * np.asarray(PERCEPTION.scale))[touched]
    assert abs(u.std() / SIGMA - 1) < 0.05 and abs(u.mean()) < 0.05 * SIGMA
    # the very draws of jaxguard.smoothing.draw_noise (row i from split(key, R)[i])
    k0 = jax.random.split(jax.random.PRNGKey(3), 64)[0]
    np.testing.assert_array_equal(noisy[0], x[0] + smoothing.draw_noise(k0, x[0], SIGMA, 8,
                                                                        PERCEPTION))


def test_noise_regulariser_is_zero_for_a_policy_blind_to_the_touched_entries(shipped, states):
    logits = lambda p, x: ppo.actor_logits(p, x)
    # the shipped actor on the ego row alone (the other vehicles masked out): perception noise
    # cannot move it, so the regulariser is exactly 0
    ego_only = lambda p, x: ppo.actor_logits(p, x.at[:, 1:].set(0.0))
    key = jax.random.PRNGKey(4)
    kw = {"sigma": SIGMA, "draws": 4, "geometry": PERCEPTION}
    assert float(jnp.max(sappo.noise_regulariser(ego_only, shipped, states, key, **kw))) == 0.0
    kl = sappo.noise_regulariser(logits, shipped, states, key, **kw)
    # measured: 0.09 on the mean at σ = 0.5 m and m/s, on most rows above 0
    assert float(kl.mean()) > 0.01 and float((kl > 0).mean()) > 0.5


def test_noise_coef_zero_is_plain_ppo_and_on_it_smooths(shipped, rollout, states):
    # defaults: off, and SA-PPO in the paper's geometry (today's behaviour)
    assert ppo.PPOConfig().noise_coef == 0 and ppo.PPOConfig().sa_threat == "paper"
    plain, stats = _updates(CFG, shipped, rollout, None)
    other = dataclasses.replace(CFG, noise_sigma=2.0, noise_draws=2, noise_threat="paper")
    same, _ = _updates(other, shipped, rollout, None)
    assert _leaves_equal(plain, same) and "noise_kl" not in stats
    plain, _ = _updates(CFG, shipped, rollout, None, n=2)
    noisy, stats = _updates(dataclasses.replace(CFG, noise_coef=10.0), shipped, rollout, None,
                            n=2)
    assert float(stats["noise_kl"]) > 0
    kl = lambda p: float(sappo.noise_regulariser(
        lambda q, x: ppo.actor_logits(q, x), p, states, jax.random.PRNGKey(5), sigma=SIGMA,
        draws=8, geometry=PERCEPTION).mean())
    # measured: 0.054 (shipped), 0.056 after two PPO updates, 0.047 after two regularised ones
    assert kl(noisy) < 0.9 * kl(plain) and kl(noisy) < 0.95 * kl(shipped)


def test_sa_inner_pgd_in_the_perception_geometry(shipped, states):
    logits = lambda x: ppo.actor_logits(shipped, x)
    eps = 0.5  # m and m/s
    x_adv = sappo.worst_case_obs(logits, states, eps, jax.random.PRNGKey(1), steps=5,
                                 step_size=0.5, geometry=PERCEPTION)
    d = x_adv - states
    size = threats.size(PERCEPTION, d)
    assert float(size.max()) <= eps * (1 + 1e-4)
    untouched = 1 - PERCEPTION.entries(states)
    assert float(jnp.max(jnp.abs(d * untouched))) == 0.0  # the ego and absent rows as they were
    assert float(sappo.policy_kl(logits(states), logits(x_adv)).mean()) > 0


@pytest.mark.parametrize("field,value,match", [
    ("noise_coef", -1.0, "noise_coef must be finite and >= 0"),
    ("noise_sigma", 0.0, "noise_sigma must be finite and > 0"),
    ("noise_draws", 0, "noise_draws must be >= 1, got 0"),
    ("sa_threat", "nope", "unknown threat model 'nope'"),
    ("noise_threat", "nope", "unknown threat model 'nope'"),
])
def test_bad_noise_settings_are_refused(field, value, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(ppo.PPOConfig(), **{field: value}).validate()
