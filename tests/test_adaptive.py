"""Adaptive attacks: λ = 0 is plain PGD, the detector-aware attack lowers the score, the guard's
score function differentiates correctly through the scaler; the combinators (restarts, λ grids:
one BestOf) keep per row what they say, on the one key scheme."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import clean_driving_states
from sklearn.preprocessing import StandardScaler

import jaxguard
from jaxguard import adaptive, attacked_rollouts, attacks, detectors, envs, guard
from jaxguard.policy import Policy, init_params


def run(pol, attack, x0, tgt, eps, seed=0):
    """``attack`` on the rows ``x0`` at budget ``eps``, each row on its own key (the open loop)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), len(x0))
    return attacked_rollouts.attack_rows(pol, attack, x0, tgt, jnp.full(len(x0), eps), keys)


def from_x(steps, **kw):
    """The adaptive attackers' PGD from x itself (no random start)."""
    return attacks.PGDConfig(steps=steps, random_start=False, **kw)


@pytest.fixture(scope="module")
def setup():
    pol = jaxguard.load_policy()
    states = clean_driving_states(pol, 64, 11, 6)  # 384 clean driving states
    z = np.asarray(pol.hidden(jnp.asarray(states)))
    scaler = StandardScaler().fit(z[:256])
    det = detectors.make("KNN").fit(scaler.transform(z[:256]))
    sfn = guard.make_score_fn(scaler, det)
    s = np.asarray(sfn(jnp.asarray(z[256:])))
    rho = float(detectors.threshold_at_fpr(s, 0.05))
    x0 = jnp.asarray(states[256:320])
    tgt = jnp.full(64, envs.SLOWER, jnp.int32)
    return pol, sfn, rho, float(s.std()), x0, tgt


def test_lambda_zero_is_plain_pgd(setup):
    _, sfn, rho, sigma, x0, tgt = setup
    fresh = Policy(init_params(jax.random.PRNGKey(3)), {"hidden": 256})  # non-chaotic PGD
    ce0 = adaptive.Evasion(sfn, 0.0, rho, sigma, loss="ce", keep_best=False)
    x = run(fresh, adaptive.evasion_attack(from_x(20), ce0), x0, tgt, 1.5)
    ref = attacks.pgd_l2_rows(fresh.logits, x0, tgt, np.full(64, 1.5, np.float32), steps=20,
                              random_start=False)
    np.testing.assert_allclose(np.asarray(x), np.asarray(ref), atol=1e-5)


def test_adaptive_lowers_the_score(setup):
    pol, sfn, rho, sigma, x0, tgt = setup
    eps = 2.0
    plain = attacks.pgd_l2_rows(pol.logits, x0, tgt, np.full(64, eps, np.float32), steps=100)
    s_plain = np.asarray(sfn(pol.hidden(plain)))
    ce = adaptive.Evasion(sfn, 3.0, rho, sigma, loss="ce", keep_best=False)
    xa = run(pol, adaptive.evasion_attack(from_x(100), ce), x0, tgt, eps)
    s_adapt = np.asarray(sfn(pol.hidden(xa)))
    assert np.median(s_adapt) < np.median(s_plain)
    ok = (np.asarray(pol.act(xa)) == np.asarray(tgt)) & (s_adapt <= rho)
    ok_plain = (np.asarray(pol.act(plain)) == np.asarray(tgt)) & (s_plain <= rho)
    assert ok.mean() > ok_plain.mean()
    d = np.linalg.norm(np.asarray(xa - x0).reshape(64, -1), axis=1)
    assert np.all(d <= eps * (1 + 1e-5)) and np.all(np.abs(np.asarray(xa)) <= 1)


def test_feature_matching_moves_towards_profile(setup):
    pol, sfn, rho, _, x0, tgt = setup
    z0 = np.asarray(pol.hidden(x0))
    ref = np.tile(z0[:1], (64, 1))  # pull every state towards the first one's hidden state
    x = run(pol, adaptive.features_attack(from_x(50), ref, sfn, rho, lam=0.0, keep_best=False),
            x0, tgt, 1.0)
    before = np.linalg.norm(z0 - ref, axis=1)
    after = np.linalg.norm(np.asarray(pol.hidden(x)) - ref, axis=1)
    assert np.median(after) < np.median(before)


@pytest.mark.slow
def test_score_fn_gradient_through_scaler(setup):
    jax.config.update("jax_enable_x64", True)
    try:
        pol, _, _, _, x0, _ = setup
        z = np.asarray(pol.hidden(x0), np.float64)
        scaler = StandardScaler().fit(z[:48])
        for name in ("KNN", "PCA", "OCSVM"):
            det = detectors.make(name).fit(scaler.transform(z[:48]))
            f = jax.jit(guard.make_score_fn(scaler, det))  # one program each, not op by op
            zq = jnp.asarray(z[48:50], jnp.float64)
            g = np.asarray(jax.jit(jax.grad(lambda q, f=f: jnp.sum(f(q).astype(jnp.float64))))(zq))
            h = 1e-4
            for j in (0, 7, 300):
                e = np.zeros_like(z[48:50])
                e[:, j] = h
                fd = (np.asarray(f(zq + e), np.float64) - np.asarray(f(zq - e), np.float64)) / (2 * h)
                np.testing.assert_allclose(g[:, j], fd, rtol=2e-3, atol=1e-4)
    finally:
        jax.config.update("jax_enable_x64", False)


def test_best_of_keeps_each_rows_first_win_else_the_nearest():
    """A BestOf of three made-up attempts (each adds its own constant) and a made-up judge:
    per row the first attempt that wins, else the one of the lowest rank, the first of equals;
    attempt i sees the keys of attempt_keys(keys, i) (attempt 0 the rows' own)."""
    obs = jnp.zeros((5, 5, 4))
    keys = jax.random.split(jax.random.PRNGKey(0), 5)
    seen = []

    def attempt(c):
        def attack(model, x, target, eps, k):
            seen.append(np.asarray(k))
            return x + c
        return attack

    won = jnp.array([[0, 1, 0, 0, 0], [0, 1, 1, 0, 0], [1, 1, 0, 0, 0]], bool)  # (attempt, row)
    rank = jnp.array([[3.0, 0, 0, 2, 1], [1.0, 0, 0, 2, 1], [2.0, 0, 0, 1, 1]])

    def judge(model, x, target):
        # which attempt made x (traced: BestOf judges every attempt in one mapped call)
        i = jnp.round(x[0, 0, 0]).astype(jnp.int32)
        return won[i], rank[i]

    best = attacks.best_of([attempt(0.0), attempt(1.0), attempt(2.0)], judge)
    x, pick = best.picked(None, obs, jnp.zeros(5, jnp.int32), jnp.ones(5), keys)
    np.testing.assert_array_equal(np.asarray(pick), [2, 0, 1, 2, 0])
    np.testing.assert_array_equal(np.asarray(x)[:, 0, 0], [2.0, 0.0, 1.0, 2.0, 0.0])
    np.testing.assert_array_equal(seen[0], np.asarray(keys))
    for i in (1, 2):
        np.testing.assert_array_equal(seen[i], np.asarray(attacks.attempt_keys(keys, i)))
        assert not np.array_equal(seen[i], seen[0])
    # one attempt is that attacker itself; none is refused, as are zero restarts
    only = attempt(0.0)
    assert attacks.best_of([only]) is only
    assert attacks.restarts(attacks.PGDConfig(), n=1) is attacks.pgd_attack(attacks.PGDConfig())
    with pytest.raises(ValueError, match="at least one attempt"):
        attacks.BestOf((), judge)
    with pytest.raises(ValueError, match="restarts must be >= 1, got 0"):
        attacks.restarts(attacks.PGDConfig(), n=0)
    with pytest.raises(ValueError, match="at least one lambda"):
        adaptive.lam_grid(lambda lam: only, (), judge)


def test_best_of_traces_each_distinct_attack_and_its_judge_once():
    """Five restarts of one attack and two of another: under jit each attack is traced once
    (mapped over its attempts' keys) and the judge once (mapped over the seven results), so a
    program holds one copy of each, not seven; per row the pick is still the first attempt of
    the lowest rank, the attempts on their own keys (attempt_keys)."""
    traced = {"a": 0, "b": 0, "judge": 0}

    def attack(name, scale):
        def run(model, x, target, eps, k):
            traced[name] += 1
            return x + scale * jax.vmap(jax.random.uniform)(k)[:, None, None]
        return run

    def judge(model, x, target):
        traced["judge"] += 1
        return jnp.zeros(x.shape[0], bool), x[:, 0, 0]

    a, b = attack("a", 1.0), attack("b", -1.0)
    attempts = (a, b, a, a, b, a, a)
    obs = jnp.zeros((6, 5, 4))
    keys = jax.random.split(jax.random.PRNGKey(4), 6)
    x, pick = jax.jit(attacks.best_of(attempts, judge).picked, static_argnums=0)(
        None, obs, jnp.zeros(6, jnp.int32), jnp.ones(6), keys)
    assert traced == {"a": 1, "b": 1, "judge": 1}
    alone = np.stack([np.asarray(f(None, obs, None, None, attacks.attempt_keys(keys, i)))
                      for i, f in enumerate(attempts)])
    np.testing.assert_array_equal(np.asarray(pick), np.argmin(alone[:, :, 0, 0], 0))
    np.testing.assert_array_equal(np.asarray(x), alone[np.asarray(pick), np.arange(6)])


def test_restarts_keep_the_picked_attempts_own_result(setup):
    """Restarts of the detector-aware attacker: every row's result is, to the bit, what its
    kept restart gives alone on that restart's keys (restart 0 from x, the others from random
    starts), a row some restart wins is won, and more restarts never win fewer rows."""
    pol, sfn, rho, sigma, x0, tgt = setup
    ev = adaptive.Evasion(sfn, 0.3, rho, sigma)
    cfg = from_x(5, step_size=0.05, relative_step=True)  # short: restart 0 leaves rows to win
    three = adaptive.evasion_attack(cfg, ev, 3)
    assert isinstance(three, attacks.BestOf) and len(three.attempts) == 3
    keys = jax.random.split(jax.random.PRNGKey(2), 64)
    eps = jnp.full(64, 0.2)
    x, pick = attacked_rollouts.attack_rows(pol, three, x0, tgt, eps, keys, with_pick=True)
    x, pick = np.asarray(x), np.asarray(pick)
    judge = adaptive.evasion_judge(sfn, rho)
    alone = []
    for i, att in enumerate(three.attempts):
        xi = attacked_rollouts.attack_rows(pol, att, x0, tgt, eps, attacks.attempt_keys(keys, i))
        alone.append(np.asarray(xi))
        np.testing.assert_array_equal(x[pick == i], alone[i][pick == i])
    model = attacked_rollouts.agent_model(pol.actor, pol.params["actor"])
    won = np.stack([np.asarray(judge(model, jnp.asarray(a), tgt)[0]) for a in alone])
    np.testing.assert_array_equal(np.asarray(judge(model, jnp.asarray(x), tgt)[0]), won.any(0))
    # a won row keeps the first restart that won it
    np.testing.assert_array_equal(pick[won.any(0)], np.argmax(won, 0)[won.any(0)])
    assert np.sum(pick > 0) >= 4  # the random restarts do win rows restart 0 does not
    one = np.asarray(attacked_rollouts.attack_rows(pol, adaptive.evasion_attack(cfg, ev), x0, tgt,
                                                   eps,
                                                   keys))
    np.testing.assert_array_equal(one, alone[0])  # restart 0 is the single attacker, to the bit


def test_closed_loop_evasion_lowers_alarms(setup):
    """In the batched rollouts, the detector-aware attacker raises fewer alarms than the plain
    one at the same budget, on the same episodes."""
    from jaxguard import attacked_rollouts

    pol, sfn, rho, sigma, _, _ = setup
    cond = [attacked_rollouts.Condition("lane_change", 2.0)]
    mon = {"g": (sfn, np.array([rho], np.float32))}
    plain = attacked_rollouts.run_conditions(pol, cond, 4, slots=2, monitors=mon)[0]
    pgd = attacks.PGDConfig(steps=60, random_start=False)
    ce = adaptive.Evasion(sfn, 3.0, rho, sigma, loss="ce", keep_best=False)
    evade_ce = attacked_rollouts.run_conditions(pol, cond, 4, slots=2, monitors=mon,
                                                attack=adaptive.evasion_attack(pgd, ce))[0]
    evade = attacked_rollouts.run_conditions(
        pol, cond, 4, slots=2, monitors=mon,
        attack=adaptive.evasion_attack(pgd, adaptive.Evasion(sfn, 0.3, rho, sigma)))[0]

    def frac(r):
        return r["flagged"][:, 0, 0].sum() / r["length"].sum()

    assert frac(evade_ce) < frac(plain) and frac(evade) < frac(plain)
    assert np.mean(evade_ce["target_frac"]) > 0.5
    # the hinge attacker with its first success kept: the target on most steps, unflagged
    hit = evade["target_frac"] * evade["length"]
    assert np.mean(evade["target_frac"]) > 0.8 and frac(evade) <= frac(evade_ce)
    assert hit.sum() > evade["flagged"][:, 0, 0].sum()


def test_hinge_loss_is_zero_once_both_goals_are_met():
    logits = jnp.array([[0.0, 2.0, 0.0, 0.0, 0.0], [0.0, 0.05, 0.0, 0.0, 0.0]])
    tgt = jnp.array([1, 1])

    def score(z):
        return z[:, 0]

    z = jnp.array([[-1.0], [-1.0]])  # score 1 σ below ρ = 0
    loss = adaptive.evasion_loss(logits, z, tgt, score, 1.0, 0.0, 1.0, "hinge")
    # row 0: margin 2 > κ and score met → 0; row 1: margin 0.05 < κ → κ − 0.05 left to gain
    np.testing.assert_allclose(np.asarray(loss), [0.0, adaptive.KAPPA - 0.05], atol=1e-6)
    loss = adaptive.evasion_loss(logits, z + 2.0, tgt, score, 2.0, 0.0, 1.0, "hinge")
    np.testing.assert_allclose(np.asarray(loss)[0], 2.0 * (1.0 + adaptive.KAPPA), rtol=1e-6)


def test_keep_best_returns_successes_and_beats_the_last_iterate(setup):
    """With the first success kept, every row reported successful is a real success (its x
    in the budget takes the target with score <= rho), and the hinge attack succeeds on at
    least as many rows as the CE loss's last iterate at the same steps."""
    pol, sfn, rho, sigma, x0, tgt = setup
    eps = 1.5
    ce = adaptive.Evasion(sfn, 3.0, rho, sigma, loss="ce", keep_best=False)
    hinge = adaptive.Evasion(sfn, 0.3, rho, sigma)
    judge = adaptive.evasion_judge(sfn, rho)
    model = attacked_rollouts.agent_model(pol.actor, pol.params["actor"])
    x_ce = run(pol, adaptive.evasion_attack(from_x(60), ce), x0, tgt, eps, seed=5)
    x = run(pol, adaptive.evasion_attack(from_x(60), hinge), x0, tgt, eps, seed=5)
    ok_ce, ok_h = (np.asarray(judge(model, v, tgt)[0]) for v in (x_ce, x))
    assert ok_h.mean() >= ok_ce.mean() and ok_h.mean() > 0.5
    np.testing.assert_array_equal(np.asarray(pol.act(x))[ok_h], np.asarray(tgt)[ok_h])
    assert np.all(np.asarray(sfn(pol.hidden(x)))[ok_h] <= rho)
    d = np.linalg.norm(np.asarray(x - x0).reshape(64, -1), axis=1)
    assert np.all(d <= eps * (1 + 1e-5)) and np.all(np.abs(np.asarray(x)) <= 1)


@pytest.mark.slow
def test_surrogate_attack_evades_hbos(setup):
    """HBOS has no gradient; following its smooth surrogate the attack still lowers the real
    score and beats plain PGD, and success is judged by the real score."""
    pol, _, _, _, x0, tgt = setup
    with envs.make_vec_env("envpool", 64, 12) as env:
        obs = env.reset()
        states = [obs := env.step(np.asarray(pol.act(obs)))[0] for _ in range(6)]
    z = np.asarray(pol.hidden(jnp.asarray(np.concatenate(states))))
    scaler = StandardScaler().fit(z[:256])
    det = detectors.make("HBOS").fit(scaler.transform(z[:256]))
    sfn = guard.make_score_fn(scaler, det)
    sigma = float(np.asarray(sfn(jnp.asarray(z[256:]))).std())
    afn = guard.make_surrogate_fn(scaler, det, 0.1)
    eps = 2.0
    plain = attacks.pgd_l2_rows(pol.logits, x0, tgt, np.full(64, eps, np.float32), steps=100)
    s_plain = np.asarray(sfn(pol.hidden(plain)))
    # HBOS is weak on these states: a threshold that stops half of plain PGD's examples
    rho = float(np.median(s_plain))
    x = run(pol, adaptive.evasion_attack(from_x(100), adaptive.Evasion(
        sfn, 0.3, rho, sigma, surrogate_fn=afn)), x0, tgt, eps)
    s_adv = np.asarray(sfn(pol.hidden(x)))  # success is judged by the real score
    ok = (np.asarray(pol.act(x)) == np.asarray(tgt)) & (s_adv <= rho)
    ok_plain = (np.asarray(pol.act(plain)) == np.asarray(tgt)) & (s_plain <= rho)
    assert np.median(np.asarray(s_adv)) < np.median(s_plain) and ok.mean() > ok_plain.mean()
    with pytest.raises(ValueError, match="no surrogate"):
        guard.make_surrogate_fn(scaler, detectors.make("KNN").fit(z[:50]))
