"""The untargeted attacks (jaxguard.untargeted) against their definitions on known cases: a
linear critic, whose value-minimising δ over an ℓ2 ball (or a threat model's set) is the
negative gradient direction scaled to the budget; a linear softmax policy, whose
KL-maximising δ is known (two actions: ±ε along w; five actions and a small ε: ε times the
top eigenvector of the Fisher matrix WᵀΣW); and a real scene, where the physical attack aims
at the action of the smallest RSS margin."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxguard import attacks, envs, shield, threats, untargeted
from jaxguard import policy as policy_lib

LONG = attacks.PGDConfig(steps=300, step_size=0.05, relative_step=True)  # converges on a smooth loss


def _keys(n, seed=0):
    return jax.random.split(jax.random.PRNGKey(seed), n)


def _linear_model(W, b):
    W, b = jnp.asarray(W, jnp.float32), jnp.asarray(b, jnp.float32)
    return lambda x: (x.reshape(x.shape[0], -1) @ W.T + b, None)


def _cos(a, b):
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


def test_critic_attack_on_a_linear_value_reaches_the_closed_form_minimiser():
    """min_{‖δ‖ ≤ ε} w·(x + δ) is at δ = −ε w/‖w‖: the loop gets there from its random start."""
    rng = np.random.default_rng(0)
    w = rng.normal(size=20).astype(np.float32)
    x0 = jnp.asarray(rng.uniform(-0.05, 0.05, (4, 5, 4)), jnp.float32)
    eps = jnp.array([0.05, 0.2, 0.4, 0.6], jnp.float32)
    model = _linear_model(np.zeros((5, 20)), np.zeros(5))
    loss = untargeted.value_loss(model, x0, lambda x: x.reshape(x.shape[0], -1) @ w)
    x = untargeted._run(loss, LONG, None, x0, eps, _keys(4))
    d = np.asarray(x - x0).reshape(4, -1)
    want = -np.asarray(eps)[:, None] * w / np.linalg.norm(w)
    np.testing.assert_allclose(d, want, atol=2e-3)
    # a mutated minimiser (the positive direction) is far from what the attack finds
    assert np.abs(d + want).max() > 0.01


def test_critic_attack_in_the_perception_threat_model_reaches_its_closed_form():
    """In world units: min over ‖u‖₂ ≤ ε of Σ wᵢ uᵢ / sᵢ on the touched entries (other present
    vehicles only) is u = −ε v/‖v‖, v = w/s there; nothing else moves."""
    scn = envs.PAPER_SCENARIO
    geo = threats.get("perception").on(scn)
    scale = np.asarray(threats.scenario_scale(scn), np.float64)
    rng = np.random.default_rng(1)
    w = rng.normal(size=(5, 4))
    x0 = np.zeros((2, 5, 4), np.float32)
    x0[:, :3] = rng.uniform(-0.1, 0.1, (2, 3, 4))  # ego and two others present, two rows absent
    eps = np.array([0.5, 2.0], np.float32)  # metres and m/s
    loss = untargeted.value_loss(_linear_model(np.zeros((5, 20)), np.zeros(5)),
                                 jnp.asarray(x0),
                                 lambda x: jnp.sum(x * jnp.asarray(w, jnp.float32), (1, 2)))
    x = np.asarray(untargeted._run(loss, LONG, geo, jnp.asarray(x0), jnp.asarray(eps), _keys(2)))
    touched = np.zeros((5, 4), bool)
    touched[1:3] = True
    v = np.where(touched, w / scale, 0.0)
    for i, e in enumerate(eps):
        u = -e * v / np.linalg.norm(v)
        np.testing.assert_allclose((x[i] - x0[i]) * scale, u, atol=5e-3 * e)
    assert np.all(x[:, ~touched] == x0[:, ~touched])


def _kl2(a, t):
    """KL(p0 ‖ q) of two actions with logit gaps a and a + t."""
    p, q = 1 / (1 + np.exp(-a)), 1 / (1 + np.exp(-(a + t)))
    return p * np.log(p / q) + (1 - p) * np.log((1 - p) / (1 - q))


def test_mad_on_a_two_action_linear_policy_reaches_the_closed_form_maximum():
    """logits (0, w·x): KL is convex in t = w·δ, 0 at t = 0 and symmetric at an even start, so
    its maximum over the ball is ε‖w‖ along ±w, which MAD reaches."""
    rng = np.random.default_rng(2)
    w = rng.normal(size=20).astype(np.float32)
    W = np.stack([np.zeros(20, np.float32), w])
    model = _linear_model(W, np.zeros(2))
    x0 = np.zeros((3, 5, 4), np.float32)
    eps = jnp.array([0.1, 0.3, 0.5], jnp.float32)
    x = untargeted.mad_attack(LONG)(model, jnp.asarray(x0), None, eps, _keys(3))
    d = np.asarray(x - x0).reshape(3, -1)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), np.asarray(eps), rtol=1e-3)
    assert all(abs(_cos(di, w)) > 0.999 for di in d)
    got = np.asarray(untargeted.kl_divergence(model(jnp.asarray(x0))[0], model(x)[0]))
    want = _kl2(0.0, np.asarray(eps) * np.linalg.norm(w))
    np.testing.assert_allclose(got, want, rtol=2e-3)


def test_mad_on_a_five_action_linear_policy_follows_the_top_fisher_direction():
    """For a small ε, KL(π(x) ‖ π(x + δ)) ≈ ½ δᵀ Wᵀ Σ W δ with Σ = diag(p) − ppᵀ: the maximiser is
    ε times the top eigenvector of WᵀΣW (up to sign)."""
    rng = np.random.default_rng(3)
    W = rng.normal(size=(5, 20)).astype(np.float32)
    b = rng.normal(size=5).astype(np.float32)
    model = _linear_model(W, b)
    x0 = np.zeros((2, 5, 4), np.float32)
    p = np.exp(b - b.max())
    p /= p.sum()
    F = W.T @ (np.diag(p) - np.outer(p, p)) @ W
    top = np.linalg.eigh(F)[1][:, -1]
    eps = jnp.array([0.01, 0.01], jnp.float32)
    cfg = attacks.PGDConfig(steps=300, step_size=0.05, relative_step=True)
    x = untargeted.mad_attack(cfg)(model, jnp.asarray(x0), None, eps, _keys(2, 5))
    d = np.asarray(x - x0).reshape(2, -1)
    assert all(abs(_cos(di, top)) > 0.995 for di in d)
    # the second eigenvector (a mutated answer) is not what it finds
    second = np.linalg.eigh(F)[1][:, -2]
    assert all(abs(_cos(di, second)) < 0.1 for di in d)


def test_mad_refuses_no_random_start():
    with pytest.raises(ValueError, match="random start"):
        untargeted.mad_attack(attacks.PGDConfig(random_start=False))


def _q_policy(seed=0):
    config = {"hidden": 16, "critic_layers": None, "logits_are": "q_values",
              "activation": "relu"}
    params = policy_lib.init_params_for(jax.random.PRNGKey(seed), config)
    return policy_lib.policy_from_params(params, config)


def test_critic_attack_on_a_q_network_targets_the_lowest_q_action():
    pol = _q_policy()
    assert "critic" not in pol.params
    rng = np.random.default_rng(4)
    obs = jnp.asarray(rng.uniform(-0.3, 0.3, (6, 5, 4)), jnp.float32)
    eps, keys = jnp.full((6,), 0.5, jnp.float32), _keys(6)
    model = lambda x: pol._actor(x)
    got = untargeted.critic_attack(pol)(model, obs, None, eps, keys)
    aim = jnp.argmin(pol.logits(obs), -1).astype(jnp.int32)
    want = attacks.pgd_attack()(model, obs, aim, eps, keys)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_critic_attack_on_the_shipped_policy_lowers_its_value():
    pol = policy_lib.load_policy("shipped")
    rng = np.random.default_rng(5)
    scn_obs = np.zeros((16, 5, 4), np.float32)
    scn_obs[:, :, :] = rng.uniform(-0.2, 0.2, (16, 5, 4))
    obs = jnp.asarray(scn_obs)
    model = lambda x: pol._actor(x)
    x = untargeted.critic_attack(pol)(model, obs, None, jnp.full((16,), 0.5, jnp.float32),
                                      _keys(16))
    assert float(jnp.mean(pol.value(x))) < float(jnp.mean(pol.value(obs))) - 0.1
    assert np.all(np.asarray(pol.value(x)) <= np.asarray(pol.value(obs)) + 1e-3)


def test_critic_attack_refuses_an_agent_without_critic_or_q_values():
    pol = _q_policy()
    bare = policy_lib.policy_from_params(pol.params, {**pol.config, "logits_are": "logits"})
    with pytest.raises(ValueError, match="critic"):
        untargeted.critic_attack(bare)


@pytest.mark.slow
def test_physical_attack_aims_at_the_smallest_margin_of_the_scene():
    """A car 12 m ahead in the ego's lane, closing: FASTER has the smallest margin, and an
    empty road breaks the tie towards FASTER too; the attack is targeted PGD towards that."""
    scale = threats.world_scale()
    ego = np.array([0.0, 4.0, 25.0, 0.0]) / scale      # middle lane, 25 m/s
    ahead = np.array([12.0, 0.0, -5.0, 0.0]) / scale   # 12 m ahead, 5 m/s slower
    right = np.array([-3.0, 4.0, 0.0, 0.0]) / scale    # beside, one lane right
    obs = np.zeros((3, 5, 4), np.float32)
    obs[:, 0] = ego
    obs[0, 1] = ahead
    obs[1, 1] = right
    m = shield.make("perception", 0.0).nominal(obs)
    aim = np.asarray(untargeted.riskiest_action(jnp.asarray(m)))
    assert aim[0] == envs.FASTER and m[0, envs.FASTER] == m[0].min()
    assert m[1, aim[1]] == m[1].min() and aim[1] == envs.LANE_RIGHT
    assert np.all(m[2] == m[2, 0]) and aim[2] == envs.FASTER  # empty road: the tie
    pol = policy_lib.load_policy("shipped")
    model = lambda x: pol._actor(x)
    o, eps, keys = jnp.asarray(obs), jnp.full((3,), 0.3, jnp.float32), _keys(3)
    got = untargeted.physical_attack()(model, o, None, eps, keys)
    want = attacks.pgd_attack()(model, o, jnp.asarray(aim), eps, keys)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_make_names_every_untargeted_attack_and_refuses_others():
    pol = policy_lib.load_policy("shipped")
    for name in untargeted.NAMES:
        assert callable(untargeted.make(name, pol))
        assert name in attacks.UNTARGETED and name in attacks.NAMED
    with pytest.raises(ValueError, match="mad, critic, physical"):
        untargeted.make("speed", pol)
