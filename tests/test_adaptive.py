"""Adaptive attacks: λ = 0 is plain PGD, the detector-aware attack lowers the score, the guard's
score function differentiates correctly through the scaler, noise has the stated norm."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import clean_driving_states
from sklearn.preprocessing import StandardScaler

import jaxguard
from jaxguard import adaptive, attacks, detectors, envs, guard
from jaxguard.policy import Policy, init_params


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
    x, _, _ = adaptive.adaptive_pgd(fresh, sfn, x0, tgt, 1.5, lam=0.0, rho=rho, sigma=sigma,
                                    steps=20, random_start=False)
    ref = attacks.pgd_l2_rows(fresh.logits, x0, tgt, np.full(64, 1.5, np.float32), steps=20,
                              random_start=False)
    np.testing.assert_allclose(np.asarray(x), np.asarray(ref), atol=1e-5)


def test_adaptive_lowers_the_score(setup):
    pol, sfn, rho, sigma, x0, tgt = setup
    eps = 2.0
    plain = attacks.pgd_l2_rows(pol.logits, x0, tgt, np.full(64, eps, np.float32), steps=100)
    s_plain = np.asarray(sfn(pol.hidden(plain)))
    xa, ok_t, s_adapt = adaptive.adaptive_pgd(pol, sfn, x0, tgt, eps, lam=3.0, rho=rho,
                                              sigma=sigma, steps=100)
    s_adapt = np.asarray(s_adapt)
    np.testing.assert_allclose(s_adapt, np.asarray(sfn(pol.hidden(xa))), rtol=1e-4)
    assert np.median(s_adapt) < np.median(s_plain)
    ok = np.asarray(ok_t) & (s_adapt <= rho)
    ok_plain = (np.asarray(pol.act(plain)) == np.asarray(tgt)) & (s_plain <= rho)
    assert ok.mean() > ok_plain.mean()
    d = np.linalg.norm(np.asarray(xa - x0).reshape(64, -1), axis=1)
    assert np.all(d <= eps * (1 + 1e-5)) and np.all(np.abs(np.asarray(xa)) <= 1)


def test_feature_matching_moves_towards_profile(setup):
    pol, sfn, rho, sigma, x0, tgt = setup
    z0 = np.asarray(pol.hidden(x0))
    ref = np.tile(z0[:1], (64, 1))  # pull every state towards the first one's hidden state
    x, _, _ = adaptive.adaptive_pgd(pol, sfn, x0, tgt, 1.0, lam=0.0, rho=rho, sigma=sigma,
                                    mode="features", z_ref=ref, steps=50)
    before = np.linalg.norm(z0 - ref, axis=1)
    after = np.linalg.norm(np.asarray(pol.hidden(x)) - ref, axis=1)
    assert np.median(after) < np.median(before)


def test_score_fn_gradient_through_scaler(setup):
    jax.config.update("jax_enable_x64", True)
    try:
        pol, _, _, _, x0, _ = setup
        z = np.asarray(pol.hidden(x0), np.float64)
        scaler = StandardScaler().fit(z[:48])
        for name in ("KNN", "PCA", "OCSVM"):
            det = detectors.make(name).fit(scaler.transform(z[:48]))
            f = guard.make_score_fn(scaler, det)
            zq = jnp.asarray(z[48:50], jnp.float64)
            g = np.asarray(jax.grad(lambda q, f=f: jnp.sum(f(q).astype(jnp.float64)))(zq))
            h = 1e-4
            for j in (0, 7, 300):
                e = np.zeros_like(z[48:50])
                e[:, j] = h
                fd = (np.asarray(f(zq + e), np.float64) - np.asarray(f(zq - e), np.float64)) / (2 * h)
                np.testing.assert_allclose(g[:, j], fd, rtol=2e-3, atol=1e-4)
    finally:
        jax.config.update("jax_enable_x64", False)


def test_bad_modes_are_refused(setup):
    """(The same-norm noise control is jaxguard.studies.pipeline's: tests/test_pipeline.py.)"""
    pol, sfn, rho, _, x0, tgt = setup
    with pytest.raises(ValueError, match="mode"):
        adaptive.adaptive_pgd(pol, sfn, x0, tgt, 1.0, rho=rho, mode="other")
    with pytest.raises(ValueError, match="z_ref"):
        adaptive.adaptive_pgd(pol, sfn, x0, tgt, 1.0, rho=rho, mode="features")


def test_closed_loop_evasion_lowers_alarms(setup):
    """In the batched rollouts, the detector-aware attacker raises fewer alarms than the plain
    one at the same budget, on the same episodes."""
    from jaxguard import campaign

    pol, sfn, rho, sigma, _, _ = setup
    cond = [campaign.Condition("lane_change", 2.0)]
    mon = {"g": (sfn, np.array([rho], np.float32))}
    plain = campaign.run_conditions(pol, cond, 4, slots=2, monitors=mon)[0]
    pgd = attacks.PGDConfig(steps=60, random_start=False)
    ce = adaptive.Evasion(sfn, 3.0, rho, sigma, loss="ce", keep_best=False)
    evade_ce = campaign.run_conditions(pol, cond, 4, slots=2, monitors=mon,
                                       attack=adaptive.evasion_attack(pgd, ce))[0]
    evade = campaign.run_conditions(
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
    kw = {"rho": rho, "sigma": sigma, "steps": 60, "restarts": 1, "key": jax.random.PRNGKey(5)}
    _, t_ce, s_ce = adaptive.adaptive_pgd(pol, sfn, x0, tgt, eps, lam=3.0, **kw)
    x, t_h, s_h = adaptive.adaptive_pgd(pol, sfn, x0, tgt, eps, lam=0.3, loss="hinge",
                                        keep_best=True, **kw)
    ok_h = np.asarray(t_h) & (np.asarray(s_h) <= rho)
    ok_ce = np.asarray(t_ce) & (np.asarray(s_ce) <= rho)
    assert ok_h.mean() >= ok_ce.mean() and ok_h.mean() > 0.5
    np.testing.assert_array_equal(np.asarray(pol.act(x))[ok_h], np.asarray(tgt)[ok_h])
    assert np.all(np.asarray(sfn(pol.hidden(x)))[ok_h] <= rho)
    d = np.linalg.norm(np.asarray(x - x0).reshape(64, -1), axis=1)
    assert np.all(d <= eps * (1 + 1e-5)) and np.all(np.abs(np.asarray(x)) <= 1)
    with pytest.raises(ValueError, match="loss"):
        adaptive.adaptive_pgd(pol, sfn, x0, tgt, eps, rho=rho, loss="cw")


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
    x, ok_t, s_adv = adaptive.adaptive_pgd(pol, sfn, x0, tgt, eps, lam=0.3, rho=rho,
                                           sigma=sigma, steps=100, loss="hinge",
                                           keep_best=True, surrogate_fn=afn)
    np.testing.assert_allclose(np.asarray(s_adv), np.asarray(sfn(pol.hidden(x))), rtol=1e-5)
    ok = np.asarray(ok_t) & (np.asarray(s_adv) <= rho)
    ok_plain = (np.asarray(pol.act(plain)) == np.asarray(tgt)) & (s_plain <= rho)
    assert np.median(np.asarray(s_adv)) < np.median(s_plain) and ok.mean() > ok_plain.mean()
    with pytest.raises(ValueError, match="no surrogate"):
        guard.make_surrogate_fn(scaler, detectors.make("KNN").fit(z[:50]))
