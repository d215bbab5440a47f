"""pgd_l2 against Foolbox 3 (on JAX via foolbox.JAXModel), its invariants, and the schedules."""

from pathlib import Path

import chex
import eagerpy as ep
import foolbox as fb
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxguard
from jaxguard import attacks, envs, metrics
from jaxguard import pgd as pgd_lib
from jaxguard.attacks import pgd_l2, pgd_l2_rows
from jaxguard.policy import Policy, init_params

EPS = np.array([0.0, 0.5, 1.0, 2.0, 3.0], np.float32)


# A trained policy pinned for these comparisons (the policy shipped until 2026-12-13), so that
# they do not move when the shipped policy is retrained: how soon PGD turns chaotic after the
# target's softmax saturates depends on the weights (on the current shipped policy 20-step
# iterates agree with Foolbox's to 1e-4 on 56-76 % of rows, 5-step ones on 99-100 %).
PINNED = Path(__file__).parent / "data" / "policy_g095.msgpack"


@pytest.fixture(scope="module")
def shipped():
    return jaxguard.load_policy(PINNED)


@pytest.fixture(scope="module")
def fresh():
    """An untrained actor: small logits, so PGD is well conditioned (no saturated softmax) and
    its iterates can be compared with Foolbox's over all 20 steps."""
    # initialised in one jitted call (the same parameters, bit for bit, as the eager init)
    return Policy(jax.jit(init_params)(jax.random.PRNGKey(3)), {"hidden": 256})


def driving_states(policy, slots: int, seed: int, target_seed: int):
    """Observations of real driving (``slots`` scenes after a few steps) and a random wrong
    target for each."""
    with envs.make_vec_env("envpool", slots, seed) as env:
        obs = env.reset()
        for _ in range(4):
            obs, *_ = env.step(np.asarray(policy.act(obs)))
    clean = np.asarray(policy.act(obs))
    target = (clean + np.random.default_rng(target_seed).integers(1, 5, len(clean))) % 5
    return jnp.asarray(obs), jnp.asarray(target, jnp.int32)


@pytest.fixture(scope="module")
def batch(shipped):
    """64 driving states with wrong targets."""
    return driving_states(shipped, 64, 5, 0)


def foolbox_pgd(policy, x0, target, eps, *, rel, random_start, key=None, steps=20):
    model = fb.JAXModel(policy.logits, bounds=(-1.0, 1.0))
    attack = fb.attacks.L2PGD(steps=steps, rel_stepsize=0.1, abs_stepsize=None if rel else 0.1,
                              random_start=random_start)
    ep.tensor.jax.JAXTensor.key = key
    raw, _, ok = attack(model, x0, fb.criteria.TargetedMisclassification(target),
                        epsilons=[float(e) for e in eps])
    return np.stack([np.asarray(r) for r in raw]), np.asarray(ok)


@pytest.mark.slow
@pytest.mark.parametrize("rel", [False, True])
@pytest.mark.parametrize("random_start", [False, True])
def test_iterates_equal_foolbox(fresh, batch, rel, random_start):
    obs, target = batch
    key = jax.random.PRNGKey(11)
    ref, ref_ok = foolbox_pgd(fresh, obs, target, EPS, rel=rel, random_start=random_start, key=key)
    ours = pgd_l2(fresh.logits, obs, target, EPS, relative_step=rel, random_start=random_start,
                  key=key)
    assert ours.shape == (len(EPS), *obs.shape)
    # Same key replay as eagerpy: the random start is Foolbox's too.
    np.testing.assert_allclose(np.asarray(ours), ref, atol=2e-6)
    np.testing.assert_array_equal(np.asarray(attacks.success(fresh.logits, ours, target)), ref_ok)


@pytest.mark.slow
@pytest.mark.parametrize("rel", [False, True])
def test_trained_policy_matches_foolbox(shipped, batch, rel):
    """On the trained policy PGD is chaotic once the target's softmax saturates (the normalised
    gradient is round-off), so a few iterates drift; successes and most iterates agree."""
    obs, target = batch
    ref, ref_ok = foolbox_pgd(shipped, obs, target, EPS, rel=rel, random_start=False)
    ours = np.asarray(pgd_l2(shipped.logits, obs, target, EPS, relative_step=rel,
                             random_start=False))
    dev = np.abs(ours - ref).reshape(len(EPS), len(obs), -1).max(-1)
    assert np.median(dev) < 1e-5
    assert np.mean(dev < 1e-4) > 0.9
    ok = np.asarray(attacks.success(shipped.logits, ours, target))
    assert np.mean(ok == ref_ok) >= 0.97
    # One step is not chaotic yet: equal to round-off everywhere.
    ref1, _ = foolbox_pgd(shipped, obs, target, EPS, rel=rel, random_start=False, steps=1)
    ours1 = pgd_l2(shipped.logits, obs, target, EPS, steps=1, relative_step=rel,
                   random_start=False)
    np.testing.assert_allclose(np.asarray(ours1), ref1, atol=1e-6)


@pytest.fixture(scope="module")
def many(shipped):
    """512 distinct driving states (independent scenes, so 512 independent trials each)."""
    return driving_states(shipped, 512, 1000, 1)


@pytest.mark.slow
def test_random_start_success_agrees_statistically(shipped, many):
    """Different random starts (ours from one key, Foolbox's from another): success rates are the
    same within a 95 % interval for the difference of proportions, over 512 distinct states."""
    obs, target = many
    assert len(np.unique(np.asarray(obs).reshape(len(obs), -1), axis=0)) == len(obs)
    eps = np.array([0.5, 1.0, 2.0], np.float32)
    _, ref_ok = foolbox_pgd(shipped, obs, target, eps, rel=False, random_start=True,
                            key=jax.random.PRNGKey(100))
    ours = pgd_l2(shipped.logits, obs, target, eps, key=jax.random.PRNGKey(200))
    ok = np.asarray(attacks.success(shipped.logits, ours, target))
    n = ok.shape[1]
    for k in range(len(eps)):
        _, lo, hi = metrics.diff_proportions_ci(int(ok[k].sum()), n, int(ref_ok[k].sum()), n)
        assert lo <= 0 <= hi, (eps[k], ok[k].mean(), ref_ok[k].mean())


@pytest.mark.parametrize("rel", [False, True])
def test_invariants(shipped, batch, rel):
    obs, target = batch
    out = np.asarray(pgd_l2(shipped.logits, obs, target, EPS, relative_step=rel,
                            key=jax.random.PRNGKey(1)))
    delta = np.linalg.norm((out - np.asarray(obs)[None]).reshape(len(EPS), len(obs), -1), axis=-1)
    assert np.all(delta <= EPS[:, None] * (1 + 1e-5) + 1e-6)
    assert out.min() >= -1.0 and out.max() <= 1.0
    np.testing.assert_array_equal(out[0], np.asarray(obs))  # ε = 0 returns x
    ok = np.asarray(attacks.success(shipped.logits, out, target)).mean(1)
    assert ok[0] == 0.0  # the targets differ from the clean actions
    # Success rises with ε at small budgets. Not monotone beyond: with 20 fixed normalised steps
    # the last iterate can oscillate around the target region, and in abs mode the random start
    # near radius ε may be more than 20 × 0.1 away from it (docs/attacks.md).
    assert 0 < ok[1] < ok[2] and ok[-1] > 0.5


def test_start_is_projected_onto_the_ball_and_clipped(shipped, batch):
    """``pgd(start=...)``: a start 3ε away from x0 is pulled onto the sphere, then the box; a
    start inside the ball is kept to the bit (the paper's random start handed in as ``start``
    runs the paper's iterates); ``start`` and ``noise`` together are refused."""
    obs, target = batch
    n = len(obs)
    eps, alpha = jnp.full(n, 0.5), jnp.full(n, 0.1)
    loss_fn = attacks.targeted_ce_objective(attacks.logits_model(shipped.logits), target)
    v = jax.random.normal(jax.random.PRNGKey(2), obs.shape)
    v = v / jnp.linalg.norm(v.reshape(n, -1), axis=-1)[:, None, None] * 3 * eps[:, None, None]
    x_first = np.asarray(attacks.pgd(loss_fn, obs, eps, alpha, steps=0, start=obs + v))
    dist = np.linalg.norm((x_first - np.asarray(obs)).reshape(n, -1), axis=-1)
    assert np.all(dist <= 0.5 * (1 + 1e-6)), dist.max()
    # steps = 0: the projected (x0 + v/3, on the sphere), clipped start itself
    np.testing.assert_allclose(x_first, np.clip(np.asarray(obs + v / 3), -1, 1), rtol=0,
                               atol=1e-6)
    assert np.abs(np.asarray(obs + v / 3)).max() > 1  # the box did clip some features
    # every later iterate stays in the ball and the box too
    x = np.asarray(attacks.pgd(loss_fn, obs, eps, alpha, steps=5, start=obs + v))
    dist = np.linalg.norm((x - np.asarray(obs)).reshape(n, -1), axis=-1)
    assert np.all(dist <= 0.5 * (1 + 1e-5)) and x.min() >= -1 and x.max() <= 1
    # a start inside the ball is kept as it is: the random start handed in gives PGD's bits
    noise = attacks.row_noise(jax.vmap(jax.random.PRNGKey)(jnp.arange(n)), obs[0].size)
    inside = attacks.random_start(obs, eps, noise)
    np.testing.assert_array_equal(
        np.asarray(attacks.pgd(loss_fn, obs, eps, alpha, steps=0, start=inside)),
        np.asarray(inside))
    # (in one jitted call: eager ops round the start's norm otherwise than XLA's fused ones,
    # and 20 steps on the trained policy amplify the last bit)
    run = jax.jit(lambda z: (
        attacks.pgd(loss_fn, obs, eps, alpha, steps=20, start=attacks.random_start(obs, eps, z)),
        attacks.pgd(loss_fn, obs, eps, alpha, steps=20, noise=z)))
    a, b = run(noise)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="either start .* or noise"):
        attacks.pgd(loss_fn, obs, eps, alpha, steps=1, start=obs, noise=noise)
    with pytest.raises(ValueError, match=r"start must have the shape of x0 \(64, 5, 4\), got "
                                         r"\(3, 5, 4\)"):
        attacks.pgd(loss_fn, obs, eps, alpha, steps=1, start=obs[:3])


def test_scalar_eps_and_rows(fresh, batch):
    # the untrained actor: exact comparisons across batch sizes need a non-chaotic problem
    obs, target = batch
    full = np.asarray(pgd_l2(fresh.logits, obs, target, EPS, random_start=False))
    one = np.asarray(pgd_l2(fresh.logits, obs, target, 1.0, random_start=False))
    assert one.shape == obs.shape
    np.testing.assert_allclose(one, full[2], atol=1e-6)
    # Per-row ε: every row matches the run at its own budget.
    pick = np.arange(len(obs)) % len(EPS)
    rows = np.asarray(pgd_l2_rows(fresh.logits, obs, target, EPS[pick], random_start=False))
    np.testing.assert_allclose(rows, full[pick, np.arange(len(obs))], atol=1e-5)
    # With one key, a per-row call draws Foolbox's single (N, D + 2) start: equal to scalar ε.
    key = jax.random.PRNGKey(9)
    a = pgd_l2(fresh.logits, obs, target, 2.0, key=key)
    b = pgd_l2_rows(fresh.logits, obs, target, np.full(len(obs), 2.0), key=key)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)


def test_compiles_once_per_shape(shipped, batch, monkeypatch):
    """New budgets, targets, step sizes and keys of the same shapes reuse one compilation: the
    PGD loop is traced once (chex counts the traces of the loop the front end jits)."""
    obs, target = batch
    # the front end's compiled programs forgotten (not every cache of the process: the other
    # tests' programs stay), so that the loop below traces again
    pgd_lib._pgd_eps_list.clear_cache()
    monkeypatch.setattr(pgd_lib, "pgd", chex.assert_max_traces(pgd_lib.pgd, n=1))
    for seed in range(4):
        pgd_l2(shipped.logits, obs + 0.001 * seed, (target + seed) % 5, EPS * (1 + seed),
               step_size=0.1 + seed, key=jax.random.PRNGKey(seed))
    # a new shape is a new trace, which the counter catches: the check is live
    with pytest.raises(AssertionError, match="traced > 1 times"):
        pgd_l2(shipped.logits, obs[:8], target[:8], EPS)


def test_deterministic_given_key(shipped, batch):
    obs, target = batch
    a = pgd_l2(shipped.logits, obs, target, EPS, key=jax.random.PRNGKey(4))
    b = pgd_l2(shipped.logits, obs, target, EPS, key=jax.random.PRNGKey(4))
    c = pgd_l2(shipped.logits, obs, target, EPS, key=jax.random.PRNGKey(5))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.allclose(np.asarray(a[1:]), np.asarray(c[1:]))


def test_bad_input(shipped, batch):
    obs, target = batch
    with pytest.raises(ValueError, match="eps must be finite and >= 0"):
        pgd_l2(shipped.logits, obs, target, -0.5)
    with pytest.raises(ValueError, match="target must have shape"):
        pgd_l2(shipped.logits, obs, target[:3], 1.0)
    with pytest.raises(ValueError, match="bounds"):
        pgd_l2(shipped.logits, obs, target, 1.0, bounds=(1.0, -1.0))
    with pytest.raises(ValueError, match="one per row"):
        pgd_l2_rows(shipped.logits, obs, target, np.ones(3))
    with pytest.raises(ValueError, match="unknown attack 'swerve'"):
        attacks.check_attack("swerve")


def test_schedules():
    t = jnp.arange(6)
    ids = attacks.ATTACK_IDS
    assert np.all(np.asarray(attacks.target_action(jnp.full(6, ids["brake"]), t)) == envs.SLOWER)
    assert np.all(np.asarray(attacks.target_action(jnp.full(6, ids["speed"]), t)) == envs.FASTER)
    lane = np.asarray(attacks.target_action(jnp.full(6, ids["lane_change"]), t))
    np.testing.assert_array_equal(lane, [envs.LANE_LEFT, envs.LANE_RIGHT] * 3)
