"""Batched attacked rollouts."""

import chex
import jax.numpy as jnp
import numpy as np
import pytest

import jaxguard
from jaxguard import attacked_rollouts, attacks, seeds
from jaxguard.attacked_rollouts import Condition


@pytest.fixture(scope="module")
def policy():
    return jaxguard.load_policy()


def _same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_batched_equals_one_by_one(policy):
    conds = [Condition("none", 0.0), Condition("brake", 2.0), Condition("lane_change", 0.5)]
    together = attacked_rollouts.run_conditions(policy, conds, 5, slots=2, seed=3, keep_hidden=True)
    for c, rec in zip(conds, together):
        alone = attacked_rollouts.run_conditions(policy, [c], 5, slots=2, seed=3,
                                                 keep_hidden=True)[0]
        _same(rec, alone)
    # and the whole thing is reproducible
    _same(together[1], attacked_rollouts.run_conditions(policy, conds, 5, slots=2, seed=3,
                                                        keep_hidden=True)[1])


def test_records(policy):
    conds = [Condition("none", 0.0), Condition("speed", 1.0)]
    clean, speed = attacked_rollouts.run_conditions(policy, conds, [6, 4], slots=3,
                                                    keep_hidden=True)
    assert len(clean["crashed"]) == 6 and len(speed["crashed"]) == 4
    assert np.all(np.isnan(clean["target_frac"])) and np.all(clean["mean_delta"] == 0)
    assert np.all((speed["target_frac"] >= 0) & (speed["target_frac"] <= 1))
    assert np.all(speed["mean_delta"] <= 1.0 + 1e-5) and speed["mean_delta"].mean() > 0.5
    assert np.all((clean["length"] >= 1) & (clean["length"] <= 40))
    assert np.all(clean["sample_t"] < clean["length"])
    assert clean["z_sample"].shape == (6, 2 * policy.hidden_size)
    assert np.all(np.abs(clean["z_sample"]) <= 1)  # tanh activations
    # an episode that did not crash ran the full 40 steps
    assert np.all(np.r_[clean["length"], speed["length"]][~np.r_[clean["crashed"],
                                                                 speed["crashed"]]] == 40)
    # a speed attack drives faster than the clean agent
    assert speed["mean_speed"].mean() > clean["mean_speed"].mean()


def test_conditions_and_errors(policy):
    conds = attacked_rollouts.sweep_conditions(["brake", "speed"], [0, 1.0, 2.0])
    assert [c.name for c in conds] == ["none", "brake@1", "brake@2", "speed@1", "speed@2"]
    with pytest.raises(ValueError, match="unknown attack 'swerve'"):
        Condition("swerve", 1.0)
    with pytest.raises(ValueError, match="eps must be finite and >= 0"):
        Condition("brake", -1.0)
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        attacked_rollouts.run_conditions(policy, conds, 0)


def test_the_engine_runs_the_attack_it_is_given(policy):
    conds = [Condition("none", 0.0), Condition("brake", 2.0)]
    default = attacked_rollouts.run_conditions(policy, conds, 3, slots=3)
    paper = attacked_rollouts.run_conditions(policy, conds, 3, slots=3,
                                             attack=attacks.pgd_attack(attacks.PGDConfig()))
    for a, b in zip(default, paper):
        _same(a, b)
    seen = {}

    def no_attack(model, obs, target, eps, keys):
        logits, hidden = model(obs)
        seen.update(logits=logits.shape, hidden=hidden.shape, keys=keys.shape)
        return obs

    clean, brake = attacked_rollouts.run_conditions(policy, conds, 3, slots=3, attack=no_attack)
    assert seen == {"logits": (6, 5), "hidden": (6, 2 * policy.hidden_size), "keys": (6, 2)}
    # an attack that returns x leaves the brake slots driving exactly as the clean ones
    for key in ("crashed", "length", "return", "mean_speed"):
        np.testing.assert_array_equal(brake[key], clean[key], err_msg=key)
        np.testing.assert_array_equal(clean[key], default[0][key], err_msg=key)
    assert np.all(brake["mean_delta"] == 0)
    assert default[1]["mean_speed"].mean() < clean["mean_speed"].mean() - 1  # the real one brakes


def test_an_attack_never_touches_the_clean_rows(policy):
    """Whatever attack the engine is handed, the clean condition (ε = 0) drives on what it saw:
    its records equal those of a run with the paper's attacker."""
    conds = [Condition("none", 0.0), Condition("speed", 1.0)]
    default = attacked_rollouts.run_conditions(policy, conds, 3, slots=3)

    def shove(model, obs, target, eps, keys):  # moves every row, ε or not
        return jnp.clip(obs + 0.5, -1.0, 1.0)

    clean, speed = attacked_rollouts.run_conditions(policy, conds, 3, slots=3, attack=shove)
    for key in ("crashed", "length", "return", "mean_speed", "mean_delta"):
        np.testing.assert_array_equal(clean[key], default[0][key], err_msg=key)
    assert np.all(clean["mean_delta"] == 0) and np.all(speed["mean_delta"] > 0)


def test_the_step_compiles_once_per_run(policy, monkeypatch):
    """However many steps and episodes a run takes, its jitted step is traced once (chex
    raises on a second trace)."""
    make = attacked_rollouts.make_step_fn
    monkeypatch.setattr(attacked_rollouts, "make_step_fn",
                        lambda *a, **k: chex.assert_max_traces(make(*a, **k), n=1))
    mon = {"m": (lambda z: z[:, 0], np.array([0.0, 0.5], np.float32))}
    recs = attacked_rollouts.run_conditions(policy,
                                            [Condition("none", 0.0), Condition("speed", 1.0)],
                                            4, slots=2, keep_hidden=True, monitors=mon)
    assert sum(r["length"].sum() for r in recs) > 40  # many steps, one trace


def test_runs_of_one_attacker_share_one_compiled_step(policy, monkeypatch):
    """A second run with the same actor, attacker, score functions and batch shape, but other
    thresholds, seeds and episode counts, reuses the first run's compiled step (chex raises on
    a second trace), and its records are those of a step compiled afresh."""
    make, built = attacked_rollouts.make_step_fn, []

    def counted(*a, **k):
        built.append(a)
        return chex.assert_max_traces(make(*a, **k), n=1)

    monkeypatch.setattr(attacked_rollouts, "make_step_fn", counted)

    def score(z):
        return z[:, 3]

    conds = [Condition("none", 0.0), Condition("speed", 0.5)]
    attack = attacks.pgd_attack(attacks.PGDConfig(steps=3))
    assert attacks.pgd_attack(attacks.PGDConfig(steps=3)) is attack  # one per configuration
    first = attacked_rollouts.run_conditions(policy, conds, 2, slots=2, attack=attack,
                                             monitors={"m": (score, np.array([0.1], np.float32))})
    second = attacked_rollouts.run_conditions(policy, conds, 3, slots=2, seed=7, attack=attack,
                                              monitors={"m": (score, np.array([0.9], np.float32))})
    assert len(built) == 1  # one step built (and traced) for both runs
    attacked_rollouts.jitted_step.cache_clear()  # compiled afresh: the same records
    monkeypatch.setattr(attacked_rollouts, "make_step_fn", make)
    fresh = attacked_rollouts.run_conditions(policy, conds, 3, slots=2, seed=7, attack=attack,
                                             monitors={"m": (score, np.array([0.9], np.float32))})
    for a, b in zip(second, fresh, strict=True):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert first[0]["first_alarm"].shape == (2, 1, 1)
    # the thresholds are the run's own: 0.9 alarms on fewer steps than 0.1
    assert second[1]["flagged"].sum() < attacked_rollouts.run_conditions(
        policy, conds, 3, slots=2, seed=7, attack=attack,
        monitors={"m": (score, np.array([0.1], np.float32))})[1]["flagged"].sum()


def test_monitor_records_agree(policy):
    """first_alarm, flagged and max_score are three accumulators of the same per-step alarms:
    they must tell the same story, episode by episode."""
    thr = np.array([0.49, 0.8, 1.3], np.float32)
    mon = {"a": (lambda z: z[:, 7], thr), "b": (lambda z: z[:, 10] - z[:, 400], thr)}
    for rec in attacked_rollouts.run_conditions(policy, [Condition("none", 0.0),
                                                         Condition("lane_change", 2.0)], 4, slots=2,
                                                monitors=mon):
        fa, fl, mx = rec["first_alarm"], rec["flagged"], rec["max_score"]
        assert fa.shape == fl.shape == (4, 2, 3) and mx.shape == (4, 2)
        alarmed = mx[:, :, None] > thr
        np.testing.assert_array_equal(fa >= 0, alarmed)
        np.testing.assert_array_equal(fl > 0, alarmed)
        length = rec["length"][:, None, None]
        assert np.all(fa < length) and np.all(fl <= np.where(fa >= 0, length - fa, 0))
        assert alarmed.any() and not alarmed.all()


def test_the_trajectory_is_what_the_monitors_scored(policy):
    """``obs_seq`` holds every observation the agent received (after the attack), NaN after the
    episode's end: scored offline, it gives the online monitors' first alarms and maxima."""
    thr = np.array([0.3, 0.6], np.float32)

    def f(z):
        return z[:, 7] - z[:, 300]

    conds = [Condition("none", 0.0), Condition("lane_change", 1.0)]
    recs = attacked_rollouts.run_conditions(policy, conds, 4, slots=2, keep_trajectory=True,
                                            monitors={"m": (f, thr)})
    plain = attacked_rollouts.run_conditions(policy, conds, 4, slots=2)
    for rec, ref in zip(recs, plain):
        for key in ref:  # recording the trajectory changes nothing else
            np.testing.assert_array_equal(rec[key], ref[key], err_msg=key)
        seq = rec["obs_seq"]
        assert seq.shape == (4, 40, 5, 4)
        real = ~np.isnan(seq).any(axis=(2, 3))
        np.testing.assert_array_equal(real, np.arange(40) < rec["length"][:, None])
        assert np.all(np.isnan(seq[~real])) and np.all(np.abs(seq[real]) <= 1)
        s = np.full(real.shape, -np.inf)
        s[real] = np.asarray(f(policy.hidden(seq[real])))
        np.testing.assert_allclose(s.max(1), rec["max_score"][:, 0], rtol=1e-5, atol=1e-6)
        alarm = s[:, :, None] > thr
        first = np.where(alarm.any(1), alarm.argmax(1), -1)
        np.testing.assert_array_equal(first, rec["first_alarm"][:, 0])
    # the monitors scored the attacked observations, which differ from the clean ones here, so
    # the agreement above says obs_seq holds what the agent received
    assert recs[1]["mean_delta"].min() > 0.5


def test_the_sampled_perturbation_is_what_the_agent_received(policy):
    """``delta_sample`` is the received observation minus the clean one at the reservoir's
    step: the trajectory at ``sample_t`` minus ``obs_sample``; zero on the clean rows, and its
    ℓ2 norm at most ε."""
    conds = [Condition("none", 0.0), Condition("speed", 0.05)]
    recs = attacked_rollouts.run_conditions(policy, conds, 4, slots=2, keep_hidden=True,
                                            keep_trajectory=True)
    for rec, c in zip(recs, conds):
        e = np.arange(len(rec["crashed"]))
        got = rec["obs_seq"][e, rec["sample_t"]] - rec["obs_sample"]
        np.testing.assert_allclose(rec["delta_sample"], got, atol=1e-7)
        norm = np.linalg.norm(rec["delta_sample"].reshape(len(e), -1), axis=1)
        assert np.all(norm <= c.eps + 1e-6)
    assert not recs[0]["delta_sample"].any() and recs[1]["delta_sample"].any()


@pytest.mark.slow
def test_a_chunked_grid_is_the_same_bits_in_blocks(policy):
    """With ``chunk`` every per-row computation of the step runs in fixed chunks: a grid of 11
    speed budgets (176 rows a step, four chunks of 44) gives the same records, bit for bit, the
    hidden states and the recorded δ included, as one call or in blocks of 8 slots (two calls
    of 88 rows: an executor's units). (Unchunked, the two differ in the last bits; a cell alone
    against inside the default grid of 704 rows: tests/test_sweep.py.) A bad chunk size is
    refused by name."""
    first = seeds.stream_start("evaluation", 0)
    grid = [Condition("speed", e) for e in (0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 1.5, 2.0,
                                             2.5, 3.0)]
    whole = attacked_rollouts.run_conditions(policy, grid, 16, seed=first, chunk=44,
                                             keep_hidden=True)
    blocked = attacked_rollouts.run_conditions(policy, grid, 16, seed=first, chunk=44, block=8,
                                               keep_hidden=True)
    for a, b in zip(whole, blocked):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    # the attack took hold: the largest budget crashes more drives than the smallest
    assert whole[-1]["crashed"].mean() > whole[0]["crashed"].mean()
    for bad in (0, True, 2.5):
        with pytest.raises(ValueError, match="chunk must be an integer >= 1"):
            attacked_rollouts.run_conditions(policy, [grid[1]], 2, seed=first, chunk=bad)


def test_a_streams_episodes_do_not_depend_on_the_grid(policy):
    """The stream's episode i is episode i // W of slot i % W, with W the constant stream width:
    the clean condition gives the same records alone and beside two attacked conditions (other
    episode counts, other slot counts), and its first 40 episodes are those of a 70-episode
    run. Attacked conditions run only the slots that keep an episode."""
    first, w = seeds.stream_start("evaluation", 0), seeds.WIDTH
    clean = Condition("none", 0.0)
    (alone,) = attacked_rollouts.run_conditions(policy, [clean], 70, seed=first)
    brake, beside, speed = attacked_rollouts.run_conditions(
        policy, [Condition("brake", 1.0), clean, Condition("speed", 2.0)], [10, 70, 5],
        seed=first)
    _same(alone, beside)
    assert sorted(zip(alone["slot"], alone["episode"])) == sorted((i % w, i // w)
                                                                  for i in range(70))
    np.testing.assert_array_equal(alone["seed"], first + alone["slot"])
    assert list(speed["slot"]) == list(range(5)) and list(brake["slot"]) == list(range(10))
    (fewer,) = attacked_rollouts.run_conditions(policy, [clean], 40, seed=first)
    index = {(s, e): k for k, (s, e) in enumerate(zip(alone["slot"], alone["episode"]))}
    same = [index[(s, e)] for s, e in zip(fewer["slot"], fewer["episode"])]
    for key in ("seed", "crashed", "length", "return", "mean_speed"):
        np.testing.assert_array_equal(fewer[key], alone[key][same], err_msg=key)
