"""Randomized smoothing (jaxguard/smoothing.py): the certified radius of a linear policy is its
distance to the decision boundary within the Monte Carlo bound, in normalised units and in a
threat model's world units; Clopper–Pearson covers and is not trivially loose; the noise lands
only where the attacker may touch, with sd σ in world units; an attack inside the certified
radius does not move the smoothed action of the shipped policy; bad parameters are refused by
name; a row's votes do not depend on its batch."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import clean_driving_states
from scipy import stats

import jaxguard
from jaxguard import attacked_rollouts, attacks, envs, seeds, smoothing, threats

BETA = 1e-4
"""The certificates' 1 − confidence in the analytic checks: every point must hold."""


@pytest.fixture(scope="module")
def policy():
    return jaxguard.load_policy()


@pytest.fixture(scope="module")
def states(policy):
    """16 real driving states (8 scenes, their first 2 greedy steps)."""
    return jnp.asarray(clean_driving_states(policy, 8, 1, 2))


# --------------------------------------------------------------------------- a linear policy

W = np.random.default_rng(0).normal(size=20).astype(np.float32)
B = np.float32(0.3)


def linear(x):
    """Two actions, logits [0, w·x + b] on the flattened observation: f(x) = 1 iff w·x + b > 0."""
    s = x.reshape(x.shape[0], -1) @ jnp.asarray(W) + B
    return jnp.stack([jnp.zeros_like(s), s], axis=-1)


def _effective_w(x, geometry):
    """``(N, 20)``: the gradient of w·x + b w.r.t. the noise's own coordinates per point (the
    world units of the touched entries: w on them, divided by the scale; w itself without a
    geometry)."""
    if geometry is None:
        return np.broadcast_to(W, (len(x), 20))
    m = np.asarray(geometry.entries(jnp.asarray(x))).reshape(len(x), -1)
    scale = np.tile(np.asarray(geometry.scale), 5)
    return W * m / scale


def _rows(n, seed):
    """``(n, 5, 4)`` random observations in the box, some other vehicles absent."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.5, 0.5, (n, 5, 4)).astype(np.float32)
    x[:, 1:][rng.random((n, 4)) < 0.25] = 0.0
    return x


@pytest.mark.parametrize("geometry", [
    None,
    threats.PERCEPTION.geometry(np.array([200.0, 16.0, 80.0, 80.0], np.float32)),
], ids=["paper", "perception"])
def test_linear_radius_is_the_distance_to_the_boundary(geometry):
    """For f(x) = [w·x + b > 0] under the noise, P(f(x + η) = side) = Φ(d/σ), d the distance to
    the boundary in the noise's coordinates (world units over the touched entries: the
    gradient w projected onto them, divided by the scale), so the exact radius is d. The
    certified R is at most d at every point (confidence 1 − β each) and at least σ·Φ⁻¹ of the
    true p less a Monte Carlo slack at this n: R = d within the Monte Carlo bound, in the
    noise's own units. The action is the boundary's side."""
    sigma = 0.05 if geometry is None else 1.5  # normalised units / metres and m/s
    t = np.array([0.2, -0.5, 1.0, -1.5, 2.0, -2.5, -0.2, 0.5, -1.0, 1.5, -2.0, 2.5])
    x = _rows(len(t), seed=1)
    assert np.any(np.all(x == 0, axis=-1))  # absent vehicles: present_only has work to do
    weff = _effective_w(x, geometry)
    norm = np.linalg.norm(weff, axis=1)
    # move each point along weff (in the noise's coordinates) to the logit t·σ·‖weff‖
    logit = x.reshape(len(x), -1) @ W + B
    step = (t * sigma * norm - logit) / norm**2
    scale = 1.0 if geometry is None else np.tile(np.asarray(geometry.scale), 5)
    x = (x.reshape(len(x), -1) + step[:, None] * weff / scale).astype(np.float32).reshape(x.shape)
    if geometry is not None:  # the absent rows and the ego were not moved
        assert np.all(np.asarray(geometry.entries(jnp.asarray(x))).reshape(len(x), -1)
                      == (weff != 0))
    d = np.abs(x.reshape(len(x), -1).astype(np.float64) @ W + B) / norm  # what float32 holds
    np.testing.assert_allclose(d, np.abs(t) * sigma, rtol=1e-3)

    n = 20_000
    cert = smoothing.certify(linear, x, jax.random.PRNGKey(2), sigma, 1000, n, BETA, geometry)
    np.testing.assert_array_equal(cert.action, (t > 0).astype(np.int32))
    assert not cert.abstain.any()
    assert np.all(cert.radius <= d * (1 + 1e-6) + 1e-9), (cert.radius, d)
    p = stats.norm.cdf(d / sigma)
    slack = (4.0 + stats.norm.ppf(1 - BETA)) * np.sqrt(p * (1 - p) / n) + 2.0 / n
    assert np.all(cert.radius >= sigma * stats.norm.ppf(p - slack)), (cert.radius, d)


# --------------------------------------------------------------------------- Clopper–Pearson


@pytest.mark.parametrize("n", [20, 500])
def test_clopper_pearson_covers_and_is_not_loose(n):
    """Over 20 000 Binomial(n, p) draws per p, the lower bound is at most p in at least 1 − β of
    them (less a Monte Carlo margin of 4 sd), its mean gap to p is within 1.5× the normal
    bound's z·sd + 1/n (where np(1 − p) ≥ 4), and at the bound the count's tail P(X ≥ k) is β (its definition), with
    the closed forms at k = 0 (0) and k = n (β^(1/n))."""
    rng = np.random.default_rng(n)
    draws = 20_000
    for beta in (0.05, 0.001):
        for p in (0.3, 0.9, 0.99):
            k = rng.binomial(n, p, draws)
            low = smoothing.clopper_pearson_lower(k, n, beta)
            cover = np.mean(low <= p)
            assert cover >= 1 - beta - 4 * np.sqrt(beta * (1 - beta) / draws), (beta, p, cover)
            sd = np.sqrt(p * (1 - p) / n)
            if n * p * (1 - p) >= 4:  # where the normal bound is a fair yardstick
                gap = np.mean(p - low)
                assert gap <= 1.5 * (stats.norm.ppf(1 - beta) * sd + 1 / n), (beta, p, gap)
        ks = np.arange(1, n + 1)
        low = smoothing.clopper_pearson_lower(ks, n, beta)
        np.testing.assert_allclose(stats.binom.sf(ks - 1, n, low), beta, rtol=1e-6)
        assert np.all(np.diff(low) > 0)
        assert smoothing.clopper_pearson_lower(0, n, beta) == 0.0
        np.testing.assert_allclose(smoothing.clopper_pearson_lower(n, n, beta),
                                   beta ** (1 / n), rtol=1e-10)


# --------------------------------------------------------------------------- the noise


def test_noise_lands_only_on_the_threat_models_entries():
    """Under ``perception`` (other vehicles' x, y, vx, vy, present ones only) on highway-v0's
    road: the ego row and absent rows get exactly no noise, every touched entry gets some, and
    in world units it has mean 0 and sd σ per feature; without a geometry every entry gets
    N(0, σ²) in normalised units."""
    geo = threats.get("perception").geometry(threats.world_scale(4))
    x0 = np.random.default_rng(3).uniform(-0.5, 0.5, (3, 5, 4)).astype(np.float32)
    x0[0, 2] = x0[1, [1, 4]] = x0[2, 3] = 0.0  # absent vehicles
    x0 = jnp.asarray(x0)
    sigma, draws = 2.0, 20_000
    keys = jax.random.split(jax.random.PRNGKey(4), 3)
    eta = np.asarray(jax.vmap(lambda k, x: smoothing.draw_noise(k, x, sigma, draws, geo))(
        keys, x0))  # (3, draws, 5, 4)
    absent = ~np.asarray(jnp.any(x0 != 0, axis=-1))
    assert absent.sum() == 4
    on = ~absent
    on[:, 0] = False  # the other vehicles in sight
    for i in range(3):
        assert np.all(eta[i, :, 0] == 0)
        assert np.all(eta[i][:, absent[i]] == 0)
        assert np.all(eta[i][:, on[i]] != 0)
    world = eta * np.asarray(geo.scale)  # (3, draws, 5, 4) in m and m/s
    for f in range(4):
        u = world[..., f].transpose(0, 2, 1)[on]  # (touched vehicles, draws)
        assert abs(u.mean()) < 4 * sigma / np.sqrt(u.size)
        np.testing.assert_allclose(u.std(), sigma, rtol=0.02)
    paper = np.asarray(smoothing.draw_noise(keys[0], x0[0], 0.03, draws))
    assert np.all(paper != 0)
    np.testing.assert_allclose(paper.std(axis=0), 0.03, rtol=0.05)


# --------------------------------------------------------------------------- the certificate holds


def test_attack_inside_the_certified_radius_keeps_the_smoothed_action(policy, states):
    """The shipped policy smoothed under ``perception`` (σ = 1 m, m/s) on 16 real states: PGD in
    that geometry at budget r towards each state's runner-up action (the base policy's second
    logit) leaves the smoothed action (PREDICT, fresh draws) as it was on every state certified
    to R ≥ r, and the guard takes it or the failsafe there; the same attack at 4r moves the
    smoothed action of some of them (the attack has teeth: the check is not vacuous)."""
    geo = threats.PERCEPTION.geometry()
    sigma, r = 1.0, 0.5
    cert = smoothing.certify(policy, states, jax.random.PRNGKey(0), sigma, 64, 1000, 1e-3, geo)
    certified = cert.radius >= r
    assert certified.sum() >= 8, cert.radius
    logits = np.array(policy.logits(states))
    logits[np.arange(len(states)), cert.action] = -np.inf
    target = jnp.asarray(logits.argmax(axis=1), jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(3), len(states))
    attack = attacks.pgd_attack(attacks.PGDConfig(steps=20, step_size=0.1, relative_step=True),
                                geometry=geo)
    moved = []
    for eps in (r, 4 * r):
        x = attacked_rollouts.attack_rows(policy, attack, states, target,
                                          jnp.full(len(states), eps), keys)
        assert np.all(np.asarray(threats.size(geo, x - states)) <= eps * (1 + 1e-5) + 1e-4)
        pred = smoothing.predict(policy, x, jax.random.PRNGKey(1), sigma, 2000, 1e-3, geo)
        moved.append((pred.abstain | (pred.action != cert.action))[certified])
        if eps == r:
            assert not moved[-1].any(), np.flatnonzero(certified)[moved[-1]]
            at = smoothing.certify(policy, x, jax.random.PRNGKey(5), sigma, 64, 2000, 1e-3, geo)
            guard = smoothing.guarded_action(at, r)[certified]
            assert np.all((guard == cert.action[certified]) | (guard == envs.FAILSAFE))
    assert moved[1].any()


def test_the_guard_takes_the_smoothed_action_only_where_certified():
    """R ≥ r: the smoothed action; R < r or an abstention (even at r = 0): the failsafe."""
    cert = smoothing.Certificate(np.array([1, 2, 3, 4], np.int32), np.array([0.4, 0.6, 0.7, 0.9]),
                                 np.array([-np.inf, 0.2, 0.5, 1.0]),
                                 np.array([True, False, False, False]))
    np.testing.assert_array_equal(smoothing.guarded_action(cert, 0.5), [5, 5, 3, 4])
    np.testing.assert_array_equal(smoothing.guarded_action(cert, 0.0, failsafe=7), [7, 2, 3, 4])


# --------------------------------------------------------------------------- refusals


def _never(x):
    raise AssertionError("the base policy was called before the inputs were checked")


@pytest.mark.parametrize("kwargs,name", [
    ({"sigma": 0.0}, "sigma"), ({"sigma": -1.0}, "sigma"), ({"sigma": float("nan")}, "sigma"),
    ({"sigma": float("inf")}, "sigma"), ({"sigma": True}, "sigma"),
    ({"n": 0}, "n"), ({"n": 10.0}, "n"), ({"n": True}, "n"),
    ({"n0": 0}, "n0"), ({"n0": 2.5}, "n0"),
    ({"beta": 0.0}, "beta"), ({"beta": 1.0}, "beta"), ({"beta": float("nan")}, "beta"),
    ({"batch": 0}, "batch"),
])
def test_bad_parameters_are_refused_by_name(kwargs, name):
    """Each bad value is refused with a ValueError naming the parameter, before the base
    policy runs."""
    args = {"sigma": 0.1, "n0": 10, "n": 100, "beta": 0.01, "batch": 64, **kwargs}
    obs = jnp.zeros((2, 5, 4))
    with pytest.raises(ValueError, match=rf"^{name} must .*got {re.escape(repr(kwargs[name]))}"):
        smoothing.certify(_never, obs, jax.random.PRNGKey(0), args["sigma"], args["n0"],
                          args["n"], args["beta"], batch=args["batch"])


def test_bad_norms_radii_and_levels_are_refused_by_name():
    """A ``vehicle`` or ``box`` threat model is refused (only l2 is certified), as are a bad r,
    α, β and mismatched keys."""
    obs = jnp.zeros((2, 5, 4))
    key = jax.random.PRNGKey(0)
    for norm in ("vehicle", "box"):
        geo = threats.ThreatModel("t", rows="others", norm=norm).geometry()
        with pytest.raises(ValueError, match=rf"l2 .*'{norm}'"):
            smoothing.vote_counts(_never, obs, key, 1.0, 10, geo)
    cert = smoothing.Certificate(np.zeros(1, np.int32), np.ones(1), np.ones(1), np.zeros(1, bool))
    for r in (-0.1, float("inf"), float("nan")):
        with pytest.raises(ValueError, match=r"^r must be a finite number >= 0"):
            smoothing.guarded_action(cert, r)
    with pytest.raises(ValueError, match=r"^alpha must"):
        smoothing.predict(_never, obs, key, 1.0, 10, 1.5)
    with pytest.raises(ValueError, match=r"^beta must"):
        smoothing.clopper_pearson_lower(3, 10, 0.0)
    with pytest.raises(ValueError, match=r"^key must .*\(3, 2\)"):
        smoothing.vote_counts(_never, obs, jax.random.split(key, 3), 1.0, 10)


# --------------------------------------------------------------------------- batch independence


def test_a_rows_votes_do_not_depend_on_its_batch(policy, states):
    """With one key per row, rows 0 and 3 alone get the very counts they get inside the batch
    of 16 (n not a multiple of the block: the overhang does not vote, each row's counts sum to
    n); a certificate likewise."""
    keys = jax.random.split(jax.random.PRNGKey(6), len(states))
    geo = threats.PERCEPTION.geometry()
    together = np.asarray(smoothing.vote_counts(policy, states, keys, 1.0, 1500, geo))
    np.testing.assert_array_equal(together.sum(axis=1), 1500)
    assert (together.max(axis=1) < 1500).any()  # the noise moves some votes
    for i in (0, 3):
        alone = smoothing.vote_counts(policy, states[i:i + 1], keys[i:i + 1], 1.0, 1500, geo)
        np.testing.assert_array_equal(np.asarray(alone)[0], together[i])
    c16 = smoothing.certify(policy, states, keys, 1.0, 16, 1500, 1e-3, geo)
    c1 = smoothing.certify(policy, states[3:4], keys[3:4], 1.0, 16, 1500, 1e-3, geo)
    assert c1.action[0] == c16.action[3] and c1.radius[0] == c16.radius[3]


# --------------------------------------------------------------------------- the conservative policy


@pytest.mark.parametrize("n,beta,sigma,r", [(1024, 1e-3, 0.5, 0.5), (1024, 1e-3, 0.5, 1.09),
                                            (200, 0.05, 1.0, 0.0), (64, 1e-3, 0.1, 1.0)])
def test_the_conservative_thresholds_are_the_least_counts_that_pass(n, beta, sigma, r):
    """k_lane: the least count whose Clopper–Pearson lower bound at 1 − β/4 certifies r
    (n + 1 where none does); k_speed: the least count whose upper bound reaches Φ(−r/σ);
    each checked against scipy's beta quantiles directly, on both sides."""
    k_lane, k_speed = smoothing.conservative_thresholds(n, beta, sigma, r)

    def lower(k):
        return 0.0 if k == 0 else stats.beta.ppf(beta / 4, k, n - k + 1)

    def lane_ok(k):
        return k <= n and lower(k) > 0 and sigma * stats.norm.ppf(lower(k)) >= r

    def upper(k):
        return 1.0 if k == n else stats.beta.ppf(1 - beta / 4, k + 1, n - k)

    assert (k_lane == n + 1 and not lane_ok(n)) or (lane_ok(k_lane) and not lane_ok(k_lane - 1))
    p = stats.norm.cdf(-r / sigma)
    assert upper(k_speed) >= p - 1e-12 and (k_speed == 0 or upper(k_speed - 1) < p)


def test_the_conservative_action_on_known_counts():
    """A lane change only at k_lane votes (left before right); else the lane kept with the
    most cautious command whose votes at rank <= it reach k_speed."""
    L, I, R, F, S = range(5)
    counts = np.array([[90, 0, 0, 10, 0],    # left certified
                       [89, 0, 0, 11, 0],    # left one vote short: 89 not-faster votes -> IDLE
                       [0, 0, 95, 5, 0],     # right certified
                       [0, 5, 0, 90, 5],     # 5 SLOWER votes reach k_speed: SLOWER
                       [0, 4, 0, 92, 4],     # 4 SLOWER short, 8 not-faster: IDLE
                       [0, 2, 0, 96, 2],     # 4 not-faster short: FASTER
                       [20, 0, 0, 0, 80]])   # a majority for SLOWER, left not certified
    got = smoothing.conservative_action(jnp.asarray(counts), 90, 5)
    np.testing.assert_array_equal(got, [L, I, R, S, I, F, S])


def test_the_conservative_policy_inside_r_changes_lanes_and_speeds_only_as_the_clean_one(
        policy, states):
    """The shipped policy under ``perception`` (σ = 1 m, m/s), r = 0.5, on 16 real states and the
    same states pushed by PGD through the smoothing noise (EOT, 32 draws) inside r towards a
    lane change or FASTER: wherever the conservative policy changes lanes on what it received,
    more than half of the clean state's votes (8192 draws) are for that change, and its speed
    command is never above the clean votes' median rank. The attack has teeth: inside r it
    wins its targets' votes, at 4r it moves the votes' majority of some states."""
    geo = threats.PERCEPTION.geometry()
    sigma, r = 1.0, 0.5
    dec = smoothing.Conservative(sigma, r, n=1024, geometry=geo)
    k_lane, k_speed = dec.thresholds
    clean = np.asarray(smoothing.vote_counts(policy, states, jax.random.PRNGKey(11), sigma, 8192,
                                             geo), np.float64) / 8192
    rank = smoothing.SPEED_RANK
    targets = jnp.asarray(np.resize([envs.LANE_LEFT, envs.FASTER, envs.LANE_RIGHT],
                                    len(states)), jnp.int32)
    attack = smoothing.eot_attack(attacks.PGDConfig(steps=20, step_size=0.1, relative_step=True),
                                  sigma, 32, geo)
    keys = jax.random.split(jax.random.PRNGKey(12), len(states))
    hits, moved = {}, 0
    for eps in (0.0, r, 4 * r):
        x = attacked_rollouts.attack_rows(policy, attack, states, targets,
                                          jnp.full(len(states), eps), keys)
        assert np.all(np.asarray(threats.size(geo, x - states)) <= eps * (1 + 1e-5) + 1e-4)
        c = np.asarray(smoothing.vote_counts(policy, x, jax.random.PRNGKey(13), sigma, 1024, geo))
        hits[eps] = int(np.take_along_axis(c, np.asarray(targets)[:, None], 1).sum())
        if eps == 4 * r:  # outside the certificate: only the attack's strength is checked
            moved = int(np.sum(c.argmax(axis=1) != clean.argmax(axis=1)))
            continue
        action = np.asarray(smoothing.conservative_action(jnp.asarray(c), k_lane, k_speed))
        for i, a in enumerate(action):
            if a in (envs.LANE_LEFT, envs.LANE_RIGHT):
                assert clean[i, a] > 0.5 - 0.02, (i, a, clean[i])
            else:  # P_clean(rank <= rank(a) - 1) < 1/2: the command is at most the median
                assert clean[i][rank <= rank[a] - 1].sum() < 0.5 + 0.02, (i, a, clean[i])
    assert hits[r] > hits[0.0] and moved > 0, (hits, moved)


def test_the_conservative_policy_at_r_zero_and_no_noise_is_the_base_policy(policy):
    """σ → 0 and r = 0: every vote is the base policy's, so the conservative policy drives
    exactly its drives (crashes, lengths, speeds), recording a certified lane change where the
    base policy changes lanes and no cautious step; a bad r is refused by name."""
    first = seeds.stream_start("evaluation", 0)
    geo = threats.PERCEPTION.geometry()
    (base,) = attacked_rollouts.run_conditions(policy, [attacked_rollouts.Condition("none", 0.0)],
                                               8, seed=first,
                                               keep_actions=True)
    dec = smoothing.Conservative(1e-7, 0.0, n=64, geometry=geo)
    (cons,) = attacked_rollouts.run_conditions(policy, [attacked_rollouts.Condition("none", 0.0)],
                                               8, seed=first,
                                               decision=dec)
    for key in ("crashed", "length", "mean_speed"):
        np.testing.assert_array_equal(base[key], cons[key], err_msg=key)
    lanes = np.isin(base["action_seq"], (envs.LANE_LEFT, envs.LANE_RIGHT))
    live = base["action_seq"] >= 0
    np.testing.assert_array_equal(cons["lane_certified_seq"][live] == 1, lanes[live])
    assert np.all(cons["cautious_seq"][live] == 0)
    for bad in (-0.5, float("nan")):
        with pytest.raises(ValueError, match=r"^r must be a finite number >= 0"):
            smoothing.Conservative(0.5, bad)
