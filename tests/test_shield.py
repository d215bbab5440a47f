"""The action shield (jaxguard/shield.py): its worst-case margins are a sound bound of the margin
of every true scene in the threat set (sampled true states, and the set's own worst case found
by PGD on the margin, in the perception, localisation and paper threat models), a bound at
half the radius is broken by the same search (the test has teeth), the bound is exact where the
clearance is linear (a vehicle dead ahead), the choice follows the preference order, the
engine's decision records what the shield did, and bad settings are refused by name."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import clean_driving_states

import jaxguard
from jaxguard import attacked_rollouts, attacks, envs, files, shield, threats

# threat model, radius (its units): the perception and localisation ones in m and m/s, the
# paper's normalised (0.02 is 4 m along the road, 1.6 m/s)
CASES = [("perception", 0.5), ("perception", 1.09), ("perception", 3.0),
         ("localisation", 1.0), ("localisation", 2.7), ("paper", 0.01), ("paper", 0.05)]


@pytest.fixture(scope="module")
def policy():
    return jaxguard.load_policy()


@pytest.fixture(scope="module")
def states(policy):
    """Real received observations: 24 scenes over their first 12 greedy steps, the ones where
    some action's margin is below CAP (a vehicle in play)."""
    obs = clean_driving_states(policy, 24, 7, 12)
    m = shield.make("perception", 0.0).margins(obs)
    return obs[np.any(m < shield.CAP, axis=1)][:160]


def _geometry(threat):
    return threats.get(threat).geometry()


def true_states(obs, threat, r, n, seed):
    """``(n, R, V, 4)``: true scenes in the threat set of radius r around each received row
    (uniform in the ball, and ``n // 2`` of them pushed onto its boundary), the rows of absent
    vehicles left absent (what the bound assumes)."""
    rng = np.random.default_rng(seed)
    geo = _geometry(threat)
    present = np.any(obs != 0, axis=-1, keepdims=True)
    out = []
    for i in range(n):
        noise = jnp.asarray(rng.normal(size=(len(obs), obs[0].size + 2)), jnp.float32)
        eps = jnp.full(len(obs), r, jnp.float32)
        if geo is None:
            u = attacks.unit_ball_start(noise, obs[0].size).reshape(obs.shape)
            d = np.asarray(u) * r
            if i % 2:
                d = d / np.linalg.norm(d.reshape(len(d), -1), axis=1)[:, None, None] * r
            x = obs + d * present
        else:
            x = np.asarray(threats.start(geo, jnp.asarray(obs), eps, noise))
            if i % 2:  # onto the boundary: scale the change up, project back
                x = np.asarray(threats.project(geo, jnp.asarray(obs),
                                               jnp.asarray(obs + 10 * (x - obs)), eps))
        out.append(np.clip(x, -1, 1).astype(np.float32))
    return np.stack(out)


@functools.cache
def _worst_program(threat, steps, rule):
    """One compiled search per threat model, steps and rule, whatever the action and radius
    (both are arguments: five actions and four radii share it)."""
    sh0 = shield.make(threat, 0.0, rule=rule)
    geo = _geometry(threat)

    def run(x0, present, eps, noise, action):
        def loss_fn(x):
            x = x.reshape(x0.shape)
            x = x0 + (x - x0) * present  # absent rows stay absent
            m = jnp.take(sh0.margins_jax(x), action, axis=1)
            return m, jnp.zeros(m.shape, bool)

        return attacks.pgd(loss_fn, x0, eps, eps / 8, steps=steps, noise=noise, geometry=geo)

    return jax.jit(run)


def worst_found(obs, threat, r, action, steps=40, seed=0, random_start=True, rule=None):
    """The true scenes PGD finds, inside the set, with the smallest margin of ``action``
    (the exact margin's subgradient, from random starts or the received scene; steps of
    r/8)."""
    present = jnp.asarray(np.any(obs != 0, axis=-1, keepdims=True), jnp.float32)
    x0 = jnp.asarray(obs)
    noise = attacks.row_noise(jax.random.split(jax.random.PRNGKey(seed), len(obs)),
                              obs[0].size) if random_start else None
    eps = jnp.full(len(obs), r, jnp.float32)
    x = _worst_program(threat, steps, rule)(x0, present, eps, noise, jnp.int32(action))
    x = np.asarray(x).reshape(obs.shape)
    return np.clip(obs + (x - obs) * np.asarray(present), -1, 1).astype(np.float32)


def violations(bound, obs, xs, sh0, tol=1e-3):
    """How many (true scene, action) pairs have a nominal margin below the bound."""
    nominal = np.stack([sh0.nominal(x) for x in xs])
    return int(np.sum(nominal < bound[None] - tol))


@pytest.mark.slow
@pytest.mark.parametrize("threat,r", CASES)
def test_the_bound_holds_for_sampled_and_adversarial_true_states(states, threat, r):
    sh = shield.make(threat, r)
    sh0 = sh.at(0.0)
    bound = sh.margins(states)
    xs = true_states(states, threat, r, 16, seed=1)
    assert violations(bound, states, xs, sh0) == 0
    for a in range(5):
        x = worst_found(states, threat, r, a)
        nominal = sh0.nominal(x)[:, a]
        assert np.all(nominal >= bound[:, a] - 1e-3), (threat, r, a, np.min(nominal - bound[:, a]))
    # the bound is no lie in the other direction: it is the received scene's own margin at
    # r = 0 and falls as r grows
    np.testing.assert_array_equal(shield.make(threat, 0.0).margins(states), sh0.nominal(states))
    assert np.all(bound <= sh0.nominal(states) + 1e-4)
    assert np.all(shield.make(threat, 2 * r).margins(states) <= bound + 1e-4)


@pytest.mark.parametrize("threat,r", [("perception", 1.09), ("localisation", 2.7),
                                      ("paper", 0.05)])
@pytest.mark.slow
def test_a_bound_at_half_the_radius_is_broken(states, threat, r):
    """The mutation: the bound computed for r / 2 claimed for r. The same searches find true
    scenes below it, so the soundness test above can fail."""
    sh0 = shield.make(threat, 0.0)
    mutated = shield.make(threat, r / 2).margins(states)
    found = violations(mutated, states, true_states(states, threat, r, 16, seed=1), sh0)
    for a in range(5):
        x = worst_found(states, threat, r, a)
        found += int(np.sum(sh0.nominal(x)[:, a] < mutated[:, a] - 1e-3))
    assert found > 0


def _scene(dx, dvx, ego_speed=25.0, dy=0.0, vy=0.0, ego_lane=1):
    """One received observation: the ego in ``ego_lane`` at ``ego_speed`` and one vehicle at
    (dx, dy) m with relative speeds (dvx, vy) m/s."""
    s = np.asarray(threats.world_scale())
    o = np.zeros((1, 5, 4), np.float32)
    o[0, 0] = np.array([200.0, 4.0 * ego_lane, ego_speed, 0.0]) / s
    o[0, 1] = np.array([dx, dy, dvx, vy]) / s
    return o


def test_the_bound_is_exact_for_a_vehicle_dead_ahead():
    """A vehicle in the ego's lane, far enough not to be beside it: with one plan per action
    (no escape) every keep-lane clearance is linear in its x and vx, ``g_k = … + x + vx·t_k``,
    so the worst case over the ℓ2 ball is the smallest over frames k of the nominal margin
    minus r·√(1 + t_k²), reached by moving the vehicle by r along (1, t_k)/√(1 + t_k²) at the
    binding frame. The witnesses, one per frame time of the shield's grid (the terminal
    frame's too), are scored on the received-scene margin alone: their smallest equals the
    bound, and PGD on the margin (which may stop at another frame's witness: the minimum of
    linear clearances is concave) never goes below it. (With escapes an action's margin is
    its best plan's worst case: sound, but the attacker must beat every plan at once, so the
    true worst case may lie above it.)"""
    obs = _scene(30.0, -3.0)
    rule = shield.Rule(escape=False)
    sh0 = shield.make("perception", 0.0, rule=rule)
    scale = np.asarray(threats.world_scale())
    t_long = shield._tables(sh0.road, rule)[2]
    for r in (0.5, 1.09, 2.0):
        bound = shield.make("perception", r, rule=rule).margins(obs)[0]
        witnesses = np.repeat(obs, len(t_long), 0)
        u = np.stack([np.ones_like(t_long), t_long], 1) / np.sqrt(1 + t_long[:, None] ** 2)
        witnesses[:, 1, 0] -= r * u[:, 0] / scale[0]
        witnesses[:, 1, 2] -= r * u[:, 1] / scale[2]
        reached = sh0.nominal(witnesses)[:, shield.IDLE]
        assert np.all(reached >= bound[shield.IDLE] - 1e-3)
        assert reached.min() <= bound[shield.IDLE] + 1e-3, (r, reached.min(), bound)
        x = worst_found(obs, "perception", r, shield.IDLE, steps=80, random_start=False,
                        rule=rule)
        assert sh0.nominal(x)[:, shield.IDLE].min() >= bound[shield.IDLE] - 1e-3
        # and it is below the nominal by at least r (the √(1 + t²) ≥ 1 of the clearance)
        assert bound[shield.IDLE] <= sh0.nominal(obs)[0, shield.IDLE] - r + 1e-4


def _road(rows, ego_speed, lane=1):
    """One received observation: the ego in ``lane`` at ``ego_speed`` and vehicles at
    ``rows`` [(dx, dy, dvx, vy)] m and m/s."""
    s = np.asarray(threats.world_scale())
    o = np.zeros((1, 5, 4), np.float32)
    o[0, 0] = np.array([200.0, 4.0 * lane, ego_speed, 0.0]) / s
    for i, row in enumerate(rows):
        o[0, 1 + i] = np.array(row, np.float64) / s
    return o


def test_the_plans_see_a_way_out_and_a_trap():
    """The ego cannot slow below 20 m/s. Behind a car 25 m ahead closing at 5 m/s: keeping
    the lane is safe only because the next lane is free (its plan changes lanes later), so
    without escapes, or with both next lanes taken, it is not. At 20 m/s behind a car at
    18 m/s, 16 m ahead: the horizon alone sees room; the terminal condition sees the gap run
    out, and a longer settle time moves the verdict."""
    sh = lambda **kw: shield.make("perception", 0.0, rule=shield.Rule(**kw))
    free = _road([[25.0, 0.0, -5.0, 0.0]], 22.0)
    taken = _road([[25.0, 0.0, -5.0, 0.0], [0.0, -4.0, 0.0, 0.0], [0.0, 4.0, 0.0, 0.0]], 22.0)
    assert sh().margins(free)[0, shield.IDLE] > 0
    assert sh(escape=False).margins(free)[0, shield.IDLE] < 0
    assert sh().margins(taken)[0, shield.IDLE] < 0
    assert shield.plans(shield.Rule()).shape == (25, 3)
    assert shield.plans(shield.Rule(escape=False)).shape == (5, 3)
    slow = _road([[16.0, 0.0, -2.0, 0.0]], 20.0)
    assert sh(escape=False, settle_time=0.0).margins(slow)[0, shield.IDLE] > 0
    assert sh(escape=False).margins(slow)[0, shield.IDLE] < 0
    m = [sh(escape=False, settle_time=ts).margins(_road([[22.0, 0.0, -2.0, 0.0]], 20.0))[0, 1]
         for ts in (0.0, 1.0, 3.0, 5.0)]
    assert np.all(np.diff(m) < 0) and m[0] > 0 > m[-1]


def test_margins_read_the_scene():
    """Close behind a slower car in the lane: FASTER is unsafe and SLOWER safer than IDLE; a
    clear road is CAP everywhere; a car alongside in the left lane blocks LANE_LEFT only."""
    sh = shield.make("perception", 0.0)
    m = sh.margins(_scene(12.0, -5.0))[0]
    assert m[shield.FASTER] < 0 and m[shield.SLOWER] > m[shield.IDLE] > m[shield.FASTER]
    clear = sh.margins(np.concatenate([_scene(0, 0)[:, :1], np.zeros((1, 4, 4), np.float32)],
                                      1))[0]
    np.testing.assert_array_equal(clear, np.full(5, shield.CAP, np.float32))
    side = sh.margins(_scene(0.0, 0.0, dy=-4.0))[0]
    assert side[shield.LANE_LEFT] < 0
    assert np.all(side[[shield.IDLE, shield.LANE_RIGHT, shield.FASTER, shield.SLOWER]] > 0)
    # a lane change at the road's edge does nothing: it is IDLE's margin
    edge = sh.margins(_scene(12.0, -5.0, ego_lane=0))[0]
    assert edge[shield.LANE_LEFT] == edge[shield.IDLE]


def test_choose_follows_the_preference_order():
    m = np.full((6, 5), 10.0, np.float32)
    m[0, shield.FASTER] = -1  # FASTER unsafe: IDLE
    m[1, [shield.FASTER, shield.IDLE]] = -1  # then SLOWER
    m[2, [shield.FASTER, shield.IDLE, shield.SLOWER]] = -1  # then a swerve, left first
    m[3] = -5.0  # nothing safe, all equal: the agent's own action
    m[4] = -5.0
    m[4, shield.LANE_RIGHT] = -1  # nothing safe: the largest margin
    m[5, shield.LANE_LEFT] = -1  # LANE_LEFT unsafe: keep the lane (IDLE)
    agent = np.array([3, 3, 3, 3, 3, 0])
    a, over, none = (np.asarray(v) for v in shield.choose(jnp.asarray(m), jnp.asarray(agent)))
    np.testing.assert_array_equal(a, [shield.IDLE, shield.SLOWER, shield.LANE_LEFT,
                                      shield.FASTER, shield.LANE_RIGHT, shield.IDLE])
    np.testing.assert_array_equal(over, [1, 1, 1, 0, 1, 1])
    np.testing.assert_array_equal(none, [0, 0, 0, 1, 1, 0])


@pytest.mark.slow
def test_act_keeps_the_kind_of_its_input(states):
    sh = shield.make("perception", 1.09)
    agent = np.full(len(states), shield.FASTER)
    out_np = sh.act(states, agent)
    assert isinstance(out_np, np.ndarray) and out_np.dtype == np.int32
    # JAX in, JAX out, traceable (under jit: one program where op-by-op dispatch compiles
    # two hundred small ones)
    out_jax = jax.jit(sh.act)(jnp.asarray(states), jnp.asarray(agent))
    assert isinstance(out_jax, jax.Array)
    np.testing.assert_array_equal(out_np, np.asarray(out_jax))
    assert isinstance(jax.jit(sh.margins)(jnp.asarray(states)), jax.Array)
    # it overrides FASTER somewhere in these scenes, only where FASTER is unsafe, always
    # where another action is safe, and otherwise for a larger margin
    m = sh.margins(states)
    over = out_np != agent
    assert np.any(over)
    assert np.all(m[over, shield.FASTER] < 0)
    some_safe = np.any(m >= 0, axis=1)
    np.testing.assert_array_equal(over[some_safe], m[some_safe, shield.FASTER] < 0)
    # where none is safe at r, the action taken is safe at the largest radius of the grade
    # at which any is (shield.LEVELS), or has the largest margin of the received scene
    graded = np.stack([sh.at(1.09 * lv).margins(states) for lv in shield.LEVELS])
    rows = np.flatnonzero(~some_safe)
    assert len(rows)
    for i in rows:
        level = next((k for k in range(len(graded)) if np.any(graded[k, i] >= 0)), None)
        if level is None:
            assert graded[-1, i, out_np[i]] >= graded[-1, i].max() - 0.01
        else:
            assert graded[level, i, out_np[i]] >= 0


def test_the_engine_records_what_the_shield_did(policy):
    """As the rollout engine's decision: the actions taken are the shield's on what the agent
    received and its greedy action there, the override flag marks where they differ, and the
    margins are the shield's on the recorded observations."""
    sh = shield.make("perception", 1.09)
    rec = attacked_rollouts.run_conditions(policy, [attacked_rollouts.Condition("none", 0.0)], 8,
                                           slots=8,
                                           seed=123, decision=sh, keep_trajectory=True,
                                           keep_actions=True)[0]
    live = rec["action_seq"] >= 0
    obs = rec["obs_seq"][live]
    agent = np.asarray(policy.act(jnp.asarray(obs)))
    np.testing.assert_array_equal(rec["agent_action_seq"][live].astype(int), agent)
    np.testing.assert_array_equal(rec["action_seq"][live], sh.act(obs, agent))
    np.testing.assert_array_equal(rec["overrode_seq"][live].astype(bool),
                                  rec["action_seq"][live] != agent)
    m = np.stack([rec[f"margin_{a}_seq"][live] for a in range(5)], -1)
    np.testing.assert_allclose(m, sh.margins(obs), atol=1e-4)
    assert np.all(np.isnan(rec["overrode_seq"][~live]))


@pytest.mark.parametrize("r", [-0.1, math.nan, math.inf, True, "1"])
def test_bad_radius_refused_by_name(r):
    with pytest.raises(ValueError, match="radius r must be a finite number >= 0"):
        shield.make("perception", r)


def test_bad_threat_and_scenario_refused_by_name():
    with pytest.raises(ValueError, match="unknown threat model 'gps'"):
        shield.make("gps", 1.0)
    with pytest.raises(TypeError, match="ThreatModel with a geometry"):
        shield.make(object(), 1.0)
    merge = envs.scenario("merge-v0")
    with pytest.raises(ValueError, match="knows the dynamics of highway-fast-v0, highway-v0, "
                                         "not 'merge-v0'"):
        shield.make("perception", 1.0, merge)
    with pytest.raises(ValueError, match="horizon must be"):
        shield.Rule(horizon=0)
    with pytest.raises(ValueError, match="front_brake must be a finite number >= 0"):
        shield.Rule(front_brake=-1.0)
    with pytest.raises(ValueError, match="settle_time must be a finite number >= 0"):
        shield.Rule(settle_time=float("nan"))
    with pytest.raises(TypeError, match="escape must be True or False, got 1"):
        shield.Rule(escape=1)
    with pytest.raises(ValueError, match=r"obs must be received observations \(R, 5, 4\)"):
        shield.make("perception", 1.0).margins(np.zeros((3, 20), np.float32))


def test_highway_v0_has_its_own_road():
    road = shield.road_of(envs.scenario("highway-v0"))
    assert (road.frames, road.lanes) == (15, 4)
    assert road.scale[1] == 16.0


def test_with_nothing_safe_at_r_the_largest_radius_with_a_safe_action_decides():
    """Level 0 (r): nothing safe; level 1 (r·0.75): only SLOWER; the graded choice takes
    SLOWER, not the largest margin at r (LANE_RIGHT); with nothing safe anywhere, the largest
    margin of the last level."""
    at_r = np.full((2, 5), -3.0, np.float32)
    at_r[:, shield.LANE_RIGHT] = -0.5
    lower = np.full((2, 5), -2.0, np.float32)
    lower[0, shield.SLOWER] = 0.4
    last = np.full((2, 5), -1.0, np.float32)
    last[1, shield.IDLE] = -0.2
    a, over, none = (np.asarray(v) for v in shield.choose_graded(
        jnp.asarray(np.stack([at_r, lower, last])), jnp.asarray([3, 3])))
    np.testing.assert_array_equal(a, [shield.SLOWER, shield.IDLE])
    np.testing.assert_array_equal(none, [True, True])
    np.testing.assert_array_equal(over, [True, True])


@pytest.mark.slow
def test_the_attackers_who_know_the_shield_beat_the_one_who_does_not(policy, states):
    """On real received observations behind the shield at r = 1.09 m, attacked at ε = 1.09
    towards FASTER: the aware attacker gets the target through the shield on more rows than
    the paper's PGD, which ignores it (120 against 112 of 160 when written); where it claims
    success, the shield does let the target through. The adaptive attacker (hinge loss, λ
    grid, restarts) passes the target on more rows than the aware one (127 against 119), each
    such row inside the ε-ball and let through. The conservatism attacker makes the shield
    refuse the agent's own action on more rows than the received observation does (53
    against 18)."""
    from jaxguard.shield_attacks import (
        adaptive_attack,
        aware_attack,
        conservatism_attack,
        pass_judge,
    )

    sh = shield.make("perception", 1.09)
    geo = threats.get("perception").geometry()
    cfg = attacks.PGDConfig(relative_step=True)
    model = attacked_rollouts.agent_model(policy.actor, policy.params["actor"])
    obs = jnp.asarray(states)
    n = len(states)
    target = jnp.full(n, shield.FASTER, jnp.int32)
    eps = jnp.full(n, 1.09, jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(3), n)

    # each step under jit: one program apiece (op by op, each compiles dozens of small ones)
    @jax.jit
    def decided(x):
        agent = jnp.argmax(model(x)[0], -1).astype(jnp.int32)
        action, _, _, margins = sh.decide(x, agent)
        return action, agent, margins

    def taken(x):
        action, agent, _ = decided(x)
        return np.asarray(action), np.asarray(agent)

    def run(attack):
        return jax.jit(lambda o: attack(model, o, target, eps, keys))(obs)

    plain = taken(run(attacks.pgd_attack(cfg, geometry=geo)))[0]
    x_aware = run(aware_attack(sh, cfg, 1.0, geo))
    aware, agent = taken(x_aware)
    won = (agent == shield.FASTER) & (np.asarray(decided(x_aware)[2])[:, shield.FASTER] >= 0)
    assert np.all(aware[won] == shield.FASTER)
    assert (aware == shield.FASTER).sum() > (plain == shield.FASTER).sum()
    x_adaptive = run(adaptive_attack(sh, cfg, (0.3, 1.0, 3.0), 2, geo))
    judge = jax.jit(lambda x: pass_judge(sh)(model, x, target)[0])
    passed = lambda x: np.asarray(judge(x))
    assert passed(x_adaptive).sum() > passed(x_aware).sum()
    adaptive_taken, _ = taken(x_adaptive)
    assert np.all(adaptive_taken[passed(x_adaptive)] == shield.FASTER)
    assert np.all(np.asarray(threats.size(geo, x_adaptive - obs)) <= 1.09 * (1 + 1e-4))
    x_cons = run(conservatism_attack(sh, cfg, geo))
    refused = lambda x: (taken(x)[0] != taken(x)[1]) | np.asarray(
        ~np.any(np.asarray(decided(x)[2]) >= 0, 1))
    assert refused(x_cons).sum() > refused(obs).sum()


@pytest.mark.slow
def test_the_study_runs_every_attacker_and_refuses_bad_settings(tmp_path, policy):
    """A tiny study: clean rows per radius, every attacker's rows, strongest and breaking
    point rows, its files; the attacked drives are the clean drives' scenes (same slots and
    seeds); bad settings refused by name before any work."""
    from jaxguard.studies import pipeline
    from jaxguard.studies import shield as study

    named = ("mad", "timed:physical:3")  # blind to the shield, once per budget
    cfg = study.ShieldConfig(episodes=4, radii=(0.0, 1.09), eps=(1.09,), attacks=("speed",),
                             steps=2, draws=2, attackers=study.DEFAULT_ATTACKERS + named,
                             progress=False)
    res = study.run(cfg, policy, tmp_path)
    assert [c["r"] for c in res["clean"]] == [0.0, 1.09]
    assert all(c["episodes"] == 4 and c["stop_rate"] == 0 for c in res["clean"])
    assert all(a["episodes"] == 4 for a in res["attacked"])
    who = {(a["attacker"], a["r"]) for a in res["attacked"]}
    assert who == {("pgd", None), ("pgd", 1.09), ("aware", 1.09), ("conservatism", 1.09),
                   ("random", 1.09), *((n, 1.09) for n in named)}
    row = {a["attacker"]: a for a in res["attacked"] if a["r"] == 1.09}
    for n in named:  # each its own attack, counted for the speed cell; no target share
        assert row[n]["attack"] == n and row[n]["target_frac"] is None
    # the timed attack pushes on at most 3 steps of a drive, MAD on every one
    assert 0 < row["timed:physical:3"]["mean_delta"] < row["mad"]["mean_delta"] <= 1.09 + 1e-5
    (s,) = res["strongest"]
    cell = [a["crash"]["rate"] for a in res["attacked"] if a["r"] == 1.09]
    assert s["crash_rate"] == max(cell) and s["which"] in (*study.ATTACKERS, *named)
    assert {b["attacker"] for b in res["breaking_point"]} >= {"strongest", "pgd"}
    for name in ("results.json", "clean.csv", "attacked.csv", "shield.png", "REPORT.md"):
        assert (tmp_path / name).exists()
    assert res["meta"]["seeds"]["evaluation"][0] == 10_000_000
    for bad, field_name in (({"radii": (-1.0,)}, "radii"), ({"eps": (0.0,)}, "eps"),
                            ({"attackers": ("madd",)}, "attackers"), ({"threat": "gps"}, "threat"),
                            ({"horizon": 0}, "horizon"), ({"draws": 0}, "draws"),
                            ({"settle_time": -1.0}, "settle_time"),
                            ({"backend": "carla"}, "backend"), ({"lams": ()}, "lams"),
                            ({"lams": (float("nan"),)}, "lams"), ({"restarts": 0}, "restarts")):
        with pytest.raises(pipeline.ConfigError, match=field_name):
            study.ShieldConfig(**bad)
    # the adaptive attacker's settings name a folder only when it runs (older folders resume)
    assert "lams" not in cfg.identity() and "restarts" not in cfg.identity()
    with_adaptive = study.ShieldConfig(attackers=("adaptive",), lams=(1.0,), restarts=3)
    assert with_adaptive.identity()["lams"] == [1.0]
    assert with_adaptive.identity()["restarts"] == 3


def test_the_command_line_refuses_before_work(tmp_path, capsys):
    from experiments import shield as front

    with pytest.raises(SystemExit) as e:
        front.main(["--radii", "nan", "--out", str(tmp_path / "x")])
    assert e.value.code == 2 and "--radii" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_crash_causes_read_the_true_scenes():
    """One crashed drive per cause, built by hand (3 steps, the crash on the last): the
    action let through (said safe); no safe action from the first step; a car that was in
    the next lane the step before (cut in); a car nowhere the step before (unseen); a car
    seen in the lane the step before (seen in lane). A drive that did not crash counts
    nowhere."""
    from jaxguard.studies import shield as study

    scale = np.asarray(threats.world_scale())
    e, t = 6, 3
    rec = {"crashed": np.array([1, 1, 1, 1, 1, 0], bool), "length": np.full(e, t),
           "action_seq": np.full((e, t), shield.IDLE), "no_safe_seq": np.zeros((e, t)),
           "sensor_seq": np.zeros((e, t, 5, 4), np.float32)}
    for a in range(5):
        rec[f"margin_{a}_seq"] = np.full((e, t), 5.0)
    ego = np.array([200.0, 4.0, 25.0, 0.0]) / scale
    rec["sensor_seq"][:, :, 0] = ego
    for i in range(1, 5):  # no safe action at the crash step, the taken action unsafe
        rec["no_safe_seq"][i, -1] = 1
        for a in range(5):
            rec[f"margin_{a}_seq"][i, -1] = -1.0
    rec["no_safe_seq"][1] = 1  # no safe action from the first step on
    car = lambda dx, dy, dvx: np.array([dx, dy, dvx, 0.0]) / scale
    rec["sensor_seq"][2, 1, 1], rec["sensor_seq"][2, 2, 1] = car(12, 4, -2), car(10, 0, -2)
    rec["sensor_seq"][3, 1, 1], rec["sensor_seq"][3, 2, 1] = car(60, 0, 0), car(8, 0, -2)
    rec["sensor_seq"][4, 1, 1], rec["sensor_seq"][4, 2, 1] = car(14, 0, -4), car(10, 0, -4)
    got = study.crash_causes(rec, scale)
    assert got == {"said_safe": 1, "from_start": 1, "cut_in": 1, "unseen": 1,
                   "seen_in_lane": 1}


@pytest.mark.slow
def test_the_defences_comparisons_shield_row_drives_as_the_engine(tmp_path):
    """python -m experiments.defences --rows shield: its clean drives are the rollout engine's
    behind shield.make(threat, certified_r) on the same evaluation seeds, drive for drive
    (crash rate, speed, override share); its aware attacker is the shield-aware one."""
    from jaxguard import seeds
    from jaxguard.studies import defences

    cfg = defences.DefencesConfig(
        threat="perception", rows=("shield",), eps=(0.0, 1.09), attacks=("speed", "mad"),
        episodes=6, certified_r=1.09, aware_steps=2, progress=False, out=tmp_path / "d")
    d = defences.run(cfg, log=lambda line: None)
    assert d["guards"] == {} and cfg.row("shield").label == "action shield (r 1.09)"
    (cost,) = d["clean_cost"]
    rec = attacked_rollouts.run_conditions(
        jaxguard.load_policy(), [attacked_rollouts.Condition("none", 0.0)], 6,
        seed=seeds.stream_start("evaluation", 0), decision=shield.make("perception", 1.09),
        chunk=cfg.chunk)[0]
    assert cost["crash_rate"] == rec["crashed"].mean() and cost["stop_rate"] == 0.0
    assert cost["mean_speed"] == pytest.approx(rec["mean_speed"].mean())
    assert cost["override_share"] == pytest.approx(shield.shares(rec)["override_share"])
    assert d["attackers"]["shield/aware"]["attacker"] == "shield_aware"
    assert {c["attacker"] for c in d["cells"]} == {"paper", "aware"}
    # MAD, blind to the shield, through its decision: the engine's drives under the same
    # attacker, and no aware attacker for it
    from jaxguard import attackers

    geo = threats.get("perception").on(envs.PAPER_SCENARIO)
    (mad,) = attacked_rollouts.run_conditions(
        jaxguard.load_policy(), [attacked_rollouts.Condition("mad", 1.09)], 6,
        seed=seeds.stream_start("evaluation", 0), decision=shield.make("perception", 1.09),
        attack=attackers.make("mad", None, cfg=defences.paper_pgd(cfg), geometry=geo),
        chunk=cfg.chunk)
    cells = [c for c in d["cells"] if c["attack"] == "mad"]
    assert [(c["attacker"], c["eps"]) for c in cells] == [("paper", 1.09)]
    assert cells[0]["crash_rate"] == mad["crashed"].mean()
    assert cells[0]["mean_speed"] == pytest.approx(mad["mean_speed"].mean())
    assert "shield-aware" in (cfg.out / "REPORT.md").read_text()


@pytest.mark.slow
def test_the_sweep_drives_behind_the_shield(tmp_path, capsys):
    """python -m experiments.sweep --shield R: every crash row gains the shield's override and
    no-safe shares, its clean row is the engine's behind shield.make(threat, R) on the same
    evaluation seeds, the radius joins the folder's identity (none: as before), and a bad
    radius or a road the shield does not know is refused before work."""
    from helpers import cli_fails

    from experiments import sweep as sweep_cli
    from jaxguard import seeds
    from jaxguard.studies.pipeline import ConfigError
    from jaxguard.studies.sweep import SweepConfig, validate

    out = tmp_path / "s"
    argv = ["--threat", "perception", "--eps", "0,1.09", "--attacks", "speed", "--episodes",
            "4", "--clean-episodes", "4", "--detectors", "none", "--guard-detectors", "none",
            "--slots", "4", "--shield", "1.09", "--no-progress", "--out", str(out)]
    assert sweep_cli.main(argv) == 0
    res = files.load_results(out / "results.json")
    assert res["meta"]["config"]["shield"] == 1.09
    assert all("override_share" in r and "no_safe_share" in r for r in res["crash_rate"])
    clean = next(r for r in res["crash_rate"] if r["attack"] == "none")
    rec = attacked_rollouts.run_conditions(
        jaxguard.load_policy(), [attacked_rollouts.Condition("none", 0.0)], 4, slots=4,
        seed=seeds.stream_start("evaluation", 0), decision=shield.make("perception", 1.09),
        chunk=SweepConfig.chunk)[0]
    assert clean["crashes"] == int(rec["crashed"].sum())
    assert clean["override_share"] == pytest.approx(shield.shares(rec)["override_share"])
    assert "shield" not in SweepConfig().identity()
    with pytest.raises(ConfigError, match="shield must be a finite radius >= 0"):
        validate(SweepConfig(shield=float("inf")))
    cli_fails(sweep_cli.main, ["--env-id", "merge-v0", "--backend", "highway-env", "--shield",
                               "1", "--out", str(tmp_path / "m")], capsys,
              "the shield knows the dynamics of")


@pytest.mark.parametrize("argv, needle", [
    (["--pairs", "0"], "--pairs must be >= 1, got 0"),
    (["--shield", "-1"], "--shield must be a radius >= 0, got -1.0"),
    (["--sweep-args", "--shield 2"], "--sweep-args must not hold --shield or --out"),
])
def test_the_cost_benchmark_refuses_bad_settings_before_work(argv, needle, tmp_path, capsys):
    from helpers import cli_fails

    from experiments import bench_shield

    out = tmp_path / "b.json"
    cli_fails(bench_shield.main, argv + ["--out", str(out)], capsys, needle)
    assert not out.exists()


def test_each_share_comes_from_its_own_record():
    """A deciding defence may record an ``overrode`` extra without ``no_safe``: its override
    share alone, no KeyError; a run behind no shield has none."""
    over = np.array([[1.0, 0.0, np.nan], [1.0, 1.0, 0.0]])
    assert shield.shares({"overrode_seq": over}) == {"override_share": pytest.approx(0.6)}
    assert shield.shares({"overrode_seq": over, "no_safe_seq": np.zeros((2, 3))}) == {
        "override_share": pytest.approx(0.6), "no_safe_share": 0.0}
    assert shield.shares({"crashed": np.zeros(2)}) == {}
