"""Batched attacked rollouts."""

import chex
import numpy as np
import pytest

import jaxguard
from jaxguard import attacks, campaign
from jaxguard.campaign import Condition


@pytest.fixture(scope="module")
def policy():
    return jaxguard.load_policy()


def _same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_batched_equals_one_by_one(policy):
    conds = [Condition("none", 0.0), Condition("brake", 2.0), Condition("lane_change", 0.5)]
    together = campaign.run_conditions(policy, conds, 5, slots=2, seed=3, keep_hidden=True)
    for c, rec in zip(conds, together):
        alone = campaign.run_conditions(policy, [c], 5, slots=2, seed=3, keep_hidden=True)[0]
        _same(rec, alone)
    # and the whole thing is reproducible
    _same(together[1], campaign.run_conditions(policy, conds, 5, slots=2, seed=3,
                                               keep_hidden=True)[1])


def test_records(policy):
    conds = [Condition("none", 0.0), Condition("speed", 1.0)]
    clean, speed = campaign.run_conditions(policy, conds, [6, 4], slots=3, keep_hidden=True)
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
    conds = campaign.sweep_conditions(["brake", "speed"], [0, 1.0, 2.0])
    assert [c.name for c in conds] == ["none", "brake@1", "brake@2", "speed@1", "speed@2"]
    with pytest.raises(ValueError, match="unknown attack 'swerve'"):
        Condition("swerve", 1.0)
    with pytest.raises(ValueError, match="eps must be finite and >= 0"):
        Condition("brake", -1.0)
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        campaign.run_conditions(policy, conds, 0)


def test_the_engine_runs_the_attack_it_is_given(policy):
    conds = [Condition("none", 0.0), Condition("brake", 2.0)]
    default = campaign.run_conditions(policy, conds, 3, slots=3)
    paper = campaign.run_conditions(policy, conds, 3, slots=3,
                                    attack=attacks.pgd_attack(attacks.PGDConfig()))
    for a, b in zip(default, paper):
        _same(a, b)
    seen = {}

    def no_attack(model, obs, target, eps, keys):
        logits, hidden = model(obs)
        seen.update(logits=logits.shape, hidden=hidden.shape, keys=keys.shape)
        return obs

    clean, brake = campaign.run_conditions(policy, conds, 3, slots=3, attack=no_attack)
    assert seen == {"logits": (6, 5), "hidden": (6, 2 * policy.hidden_size), "keys": (6, 2)}
    # an attack that returns x leaves the brake slots driving exactly as the clean ones
    for key in ("crashed", "length", "return", "mean_speed"):
        np.testing.assert_array_equal(brake[key], clean[key], err_msg=key)
        np.testing.assert_array_equal(clean[key], default[0][key], err_msg=key)
    assert np.all(brake["mean_delta"] == 0)
    assert default[1]["mean_speed"].mean() < clean["mean_speed"].mean() - 1  # the real one brakes


def test_the_step_compiles_once_per_run(policy, monkeypatch):
    """However many steps and episodes a run takes, its jitted step is traced once (chex
    raises on a second trace)."""
    make = campaign.make_step_fn
    monkeypatch.setattr(campaign, "make_step_fn",
                        lambda *a, **k: chex.assert_max_traces(make(*a, **k), n=1))
    mon = {"m": (lambda z: z[:, 0], np.array([0.0, 0.5], np.float32))}
    recs = campaign.run_conditions(policy, [Condition("none", 0.0), Condition("speed", 1.0)],
                                   4, slots=2, keep_hidden=True, monitors=mon)
    assert sum(r["length"].sum() for r in recs) > 40  # many steps, one trace


def test_monitor_records_agree(policy):
    """first_alarm, flagged and max_score are three accumulators of the same per-step alarms:
    they must tell the same story, episode by episode."""
    thr = np.array([0.49, 0.8, 1.3], np.float32)
    mon = {"a": (lambda z: z[:, 7], thr), "b": (lambda z: z[:, 10] - z[:, 400], thr)}
    for rec in campaign.run_conditions(policy, [Condition("none", 0.0),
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
