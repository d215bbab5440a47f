"""The temporal-consistency guard: sensor noise, the one-step model, the trajectory score and its
combination, on real clean envpool drives of the shipped policy."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxguard
from jaxguard import attacked_rollouts, calibration, consistency_guard, dynamics, noise

CLEAN = [attacked_rollouts.Condition("none", 0.0)]


@pytest.fixture(scope="module")
def policy():
    return jaxguard.load_policy()


@pytest.fixture(scope="module")
def drives(policy):
    """192 clean drives with their actions: 96 train the model, 48 set its scale and the
    threshold, 48 are the test drives (fewer training drives leave the ego's lateral residual
    twice as wide, and a one-lane jump, diluted over 20 features, near the clean tail)."""
    r = attacked_rollouts.run_conditions(policy, CLEAN, 192, keep_trajectory=True,
                                         keep_actions=True)[0]
    return r


@pytest.fixture(scope="module")
def split(drives):
    o, a = drives["obs_seq"], drives["action_seq"]
    return {"train": (o[:96], a[:96]), "held": (o[96:144], a[96:144]),
            "test": (o[144:], a[144:])}


@pytest.fixture(scope="module")
def guard(split):
    return consistency_guard.fit_guard(jax.random.PRNGKey(0), split["train"], split["held"])


def _surprise(g, tr):
    return np.asarray(g.surprise(jnp.asarray(tr[0]), jnp.asarray(tr[1]), jnp.asarray(tr[2])))


# --------------------------------------------------------------------------- recorded actions


def test_action_seq_is_recorded_behind_its_flag(policy, drives):
    a, real = drives["action_seq"], ~np.isnan(drives["obs_seq"]).any(axis=(2, 3))
    np.testing.assert_array_equal(a >= 0, real)  # −1 exactly after the end
    np.testing.assert_array_equal(real.sum(axis=1), drives["length"])
    # the agent acted greedily on what it received: its action at each real step
    x = drives["obs_seq"][real]
    np.testing.assert_array_equal(np.asarray(policy.act(jnp.asarray(x))), a[real])
    plain = attacked_rollouts.run_conditions(policy, CLEAN, 6, slots=3, keep_trajectory=True)[0]
    assert "action_seq" not in plain
    same = attacked_rollouts.run_conditions(policy, CLEAN, 6, slots=3, keep_trajectory=True,
                                            keep_actions=True,
                                            sensor_noise=noise.SensorNoise(0.0, 0.0))[0]
    for k in plain:  # the flags, off or at zero noise, change no record
        np.testing.assert_array_equal(plain[k], same[k], err_msg=k)


def test_sensor_noise_in_the_rollout(policy):
    kw = {"slots": 3, "keep_trajectory": True, "keep_actions": True,
          "sensor_noise": noise.STATED}
    a = attacked_rollouts.run_conditions(policy, CLEAN, 6, **kw)[0]
    b = attacked_rollouts.run_conditions(policy, CLEAN, 6, **kw)[0]
    np.testing.assert_array_equal(a["obs_seq"], b["obs_seq"])  # seeded per row and step
    clean = attacked_rollouts.run_conditions(policy, CLEAN, 6, slots=3, keep_trajectory=True)[0]
    first = a["obs_seq"][:, 0] - clean["obs_seq"][:, 0]  # same scene, noisy sensor
    assert np.abs(first).max() > 0
    # the lateral noise dominates: about 0.083 normalised (1 m) where no clip intervenes
    assert 0.05 < first[:, 1:, 1].std() < 0.12
    with pytest.raises(TypeError, match="SensorNoise"):
        attacked_rollouts.run_conditions(policy, CLEAN, 1, slots=1, sensor_noise=0.1)


# --------------------------------------------------------------------------- the noise model


@pytest.mark.highway_env
def test_noise_std_round_trips_through_highway_envs_normalisation():
    """The normalised std, mapped back through the range highway-env itself normalises by,
    is 1 m and 0.5 m/s; drawn noise has that std, leaves absent rows zero and stays in [−1, 1]."""
    from jaxguard import envs

    env = envs.make_highway()
    try:
        env.reset(seed=0)
        obs_type = env.unwrapped.observation_type
        import pandas as pd

        obs_type.features_range = None
        obs_type.normalize_obs(pd.DataFrame({f: [0.0] for f in noise.FEATURES}))
        ranges = obs_type.features_range
    finally:
        env.close()
    span = np.array([ranges[f][1] - ranges[f][0] for f in noise.FEATURES])
    np.testing.assert_allclose(noise.STATED.std * span / 2, [1.0, 1.0, 0.5, 0.5], rtol=1e-6)

    obs = np.zeros((4000, 5, 4), np.float32)
    obs[:, :3] = 0.2  # three present rows far from the clip; rows 3 and 4 absent
    keys = jax.random.split(jax.random.PRNGKey(1), len(obs))
    noisy = np.asarray(noise.STATED.apply(jnp.asarray(obs), keys))
    d = (noisy - obs)[:, :3].reshape(-1, 4)
    np.testing.assert_allclose(d.std(axis=0) * span / 2, [1.0, 1.0, 0.5, 0.5], rtol=0.05)
    np.testing.assert_array_equal(noisy[:, 3:], 0.0)
    edge = np.asarray(noise.STATED.apply(jnp.full((64, 5, 4), 0.99), keys[:64]))
    assert edge.max() <= 1.0 and edge.max() == 1.0  # clipped as highway-env clips
    with pytest.raises(ValueError, match="position_m must be a finite number >= 0, got -1"):
        noise.SensorNoise(-1, 0.5)
    with pytest.raises(ValueError, match="lanes must be an integer >= 1, got 0"):
        noise.SensorNoise(1.0, 0.5, lanes=0)


# --------------------------------------------------------------------------- the model


def test_transitions_pair_consecutive_steps_of_one_drive(drives):
    o, a, n = dynamics.transitions(drives["obs_seq"], drives["action_seq"])
    assert len(o) == int((drives["length"] - 1).sum())
    first = int(drives["length"][0]) - 1  # drive 0's transitions come first, in step order
    np.testing.assert_array_equal(n[:first - 1], o[1:first])
    np.testing.assert_array_equal(a[:first], drives["action_seq"][0, :first])
    with pytest.raises(ValueError, match=r"act_seq must have shape \(192, 40\)"):
        dynamics.transitions(drives["obs_seq"], drives["action_seq"][:, :3])


@pytest.mark.slow
def test_clean_residual_below_held_out_quantile_and_a_jump_rises_above(guard, split):
    held = dynamics.transitions(*split["held"])
    test = dynamics.transitions(*split["test"])
    rho = np.quantile(_surprise(guard, held), 0.99)
    clean = _surprise(guard, test)
    assert np.mean(clean <= rho) > 0.97  # new clean drives stay below the held-out quantile
    assert 0.5 < clean.mean() < 2.0  # standardised by held-out residuals: about 1
    # the model learned something: the identity ("nothing changes") is far more surprised
    mask = np.asarray(dynamics.transition_mask(test[0], test[2]))
    ident = (((test[2] - test[0]) * mask / guard.scale) ** 2).sum((1, 2)) / mask.sum((1, 2))
    assert clean.mean() < 0.3 * ident.mean()
    # one observation with the ego moved by one lane (4 m = 1/3 normalised) sideways
    jump = test[2].copy()
    jump[:, 0, 1] += np.where(jump[:, 0, 1] > 0.5, -1, 1) / 3
    assert np.mean(_surprise(guard, (test[0], test[1], jump)) > rho) > 0.95


def test_fit_is_deterministic_for_a_key(split):
    tr = dynamics.transitions(*split["train"])
    cfg = dynamics.DynamicsConfig(layers=(32,), epochs=3)
    a = dynamics.fit(jax.random.PRNGKey(7), *tr, cfg)
    b = dynamics.fit(jax.random.PRNGKey(7), *tr, cfg)
    c = dynamics.fit(jax.random.PRNGKey(8), *tr, cfg)
    leaves = jax.tree_util.tree_leaves
    for x, y in zip(leaves(a), leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert any(not np.array_equal(x, y) for x, y in zip(leaves(a["net"]), leaves(c["net"]),
                                                        strict=True))
    with pytest.raises(ValueError, match="act_t holds action id 5"):
        dynamics.fit(jax.random.PRNGKey(0), tr[0], np.full(len(tr[0]), 5), tr[2], cfg)
    with pytest.raises(ValueError, match="epochs must be an integer >= 1, got 0"):
        dynamics.DynamicsConfig(epochs=0)


def test_absent_vehicles_are_masked(guard, split):
    o, a, n = dynamics.transitions(*split["test"])
    gone = n.copy()
    gone[:, 4] = 0.0  # the farthest vehicle leaves sight at t + 1
    s = _surprise(guard, (o, a, gone))
    # by hand: the mean standardised squared residual over the 16 features of rows 0..3
    pred = np.asarray(dynamics.predict(guard.params, jnp.asarray(o), jnp.asarray(a)))
    by_hand = (((gone - pred)[:, :4] / guard.scale[:4]) ** 2).mean(axis=(1, 2))
    np.testing.assert_allclose(s, by_hand, rtol=1e-4, atol=1e-6)
    # unmasked, the zero row would read as a vehicle teleported onto the ego
    unmasked = (((gone - pred) / guard.scale) ** 2).mean(axis=(1, 2))
    rho = np.quantile(_surprise(guard, dynamics.transitions(*split["held"])), 0.99)
    assert np.mean(s <= rho) > 0.95
    clean = np.median(_surprise(guard, (o, a, n)))
    assert np.median(s) < 1.5 * clean and np.median(unmasked) > 5 * clean
    np.testing.assert_array_equal(np.asarray(dynamics.present(gone))[:, 4], False)


# --------------------------------------------------------------------------- trajectories


def test_score_trajectory(guard, split):
    o, a = split["test"]
    s = guard.score_trajectory(o, a)
    real = ~np.isnan(o).any(axis=(2, 3))
    np.testing.assert_array_equal(~np.isnan(s), real)  # NaN exactly after the end
    np.testing.assert_array_equal(s[:, 0], 0.0)  # no predecessor: the least surprise
    # step t scores the pair (t − 1, t): the same numbers as the transitions, in order
    pair = real[:, :-1] & real[:, 1:]
    # (to float32 rounding: XLA picks kernels by the batch's shape)
    np.testing.assert_allclose(s[:, 1:][pair], _surprise(guard, dynamics.transitions(o, a)),
                               rtol=1e-4, atol=1e-6)
    calibration.check_trajectories(s)  # a valid (E, T) trajectory for every calibration rule
    bad = a.copy()
    bad[3, 2] = 7
    with pytest.raises(ValueError, match=r"act_seq\[3, 2\] = 7"):
        guard.score_trajectory(o, bad)


def test_combined_is_the_max_of_rank_standardised_scores():
    rng = np.random.default_rng(0)
    e, t = 200, 40
    hidden = rng.normal(size=(e, t))
    cons = rng.chisquare(3, size=(e, t))  # heavy right tail, unlike the hidden score
    std = consistency_guard.standardizations({"hidden": hidden[:100], "cons": cons[:100]})
    calib = {"hidden": hidden[100:], "cons": cons[100:]}
    both = consistency_guard.combined(calib, std)
    zh, zc = std["hidden"].z(calib["hidden"]), std["cons"].z(calib["cons"])
    assert (both >= zh).all() and (both >= zc).all()
    assert ((both == zh) | (both == zc)).all()
    # on the rank scale neither clean score dominates the max
    share = np.mean(zc > zh)
    assert 0.4 < share < 0.6
    rule = calibration.per_episode(both, 0.05)
    # a drive whose consistency score alone jumps, at one step, is stopped by the combination
    h_new, c_new = rng.normal(size=(1, t)), rng.chisquare(3, size=(1, t))
    c_new[0, 7] = 60.0
    alone = calibration.per_episode(calib["hidden"], 0.05)
    assert calibration.first_alarm(h_new, alone)[0] == -1  # the hidden-state guard alone: no
    fa = calibration.first_alarm(consistency_guard.combined({"hidden": h_new, "cons": c_new}, std),
                                 rule)
    assert fa[0] >= 0 and fa[0] <= 7
    with pytest.raises(ValueError, match="no standardization for"):
        consistency_guard.combined({"other": hidden}, std)
    short = cons[100:].copy()
    short[:, -1] = np.nan
    with pytest.raises(ValueError, match="does not cover the same episodes and steps"):
        consistency_guard.combined({"hidden": calib["hidden"], "cons": short}, std)


def test_checkpoint_round_trip(guard, split, tmp_path):
    g = consistency_guard.ConsistencyGuard(guard.params, guard.scale, {"noise": "none"})
    path = g.save(tmp_path / "dyn")
    doc = json.loads((tmp_path / "dyn.json").read_text())
    assert doc["format"] == dynamics.FORMAT and doc["config"]["layers"] == [128, 128]
    back = consistency_guard.load_guard(path)
    assert back.meta == {"noise": "none"}
    np.testing.assert_array_equal(back.scale, g.scale)
    np.testing.assert_array_equal(back.score_trajectory(*split["test"]),
                                  g.score_trajectory(*split["test"]))
    (tmp_path / "dyn.json").write_text(json.dumps({**doc, "format": "other/1"}))
    with pytest.raises(ValueError, match="has format 'other/1'"):
        consistency_guard.load_guard(path)
    (tmp_path / "dyn.json").write_text(json.dumps({**doc, "config": {**doc["config"],
                                                                       "layers": [64]}}))
    with pytest.raises(ValueError, match="does not match its config|other shapes"):
        consistency_guard.load_guard(path)


@pytest.mark.slow
def test_fit_on_clean_drives_uses_the_held_out_streams(policy):
    """The probes' guard: fitted on the detector_fit stream and calibrated on the calibration
    stream of the user seed, so its ρ is the per-episode quantile of those drives' scores
    (recomputed here from the calibration stream itself) and another seed gives another fit."""
    from jaxguard import seeds

    g, rule = consistency_guard.fit_on_clean_drives(policy, 0.1, train=24, held_out=12,
                                                    calibration_drives=20)
    cal = attacked_rollouts.run_conditions(policy, [attacked_rollouts.Condition("none", 0.0)], 20,
                                           seed=seeds.stream_start("calibration", 0),
                                           keep_trajectory=True, keep_actions=True)[0]
    want = calibration.per_episode(g.score_trajectory(cal["obs_seq"], cal["action_seq"]), 0.1)
    assert rule.threshold == want.threshold
    g1, _ = consistency_guard.fit_on_clean_drives(policy, 0.1, seed=1, train=24, held_out=12,
                                                  calibration_drives=20)
    assert not np.array_equal(np.asarray(g.scale), np.asarray(g1.scale))
