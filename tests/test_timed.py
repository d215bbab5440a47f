"""The strategically timed attack (jaxguard.timed): Lin et al.'s preference, a threshold that
a clean drive meets on about k of its steps, and in the rollouts never more than k attacked
steps per drive, each one where the victim's preference reaches the threshold."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxguard import attacked_rollouts, attackers, attacks, seeds, timed
from jaxguard import policy as policy_lib


@pytest.fixture(scope="module")
def victim():
    return policy_lib.load_policy("shipped")


def test_preference_is_the_largest_minus_the_smallest_probability():
    logits = jnp.array([[0.0, 0.0, 0.0], [np.log(3.0), 0.0, -np.inf]])
    np.testing.assert_allclose(np.asarray(timed.preference(logits)), [0.0, 0.75], atol=1e-6)


def test_threshold_is_met_by_about_k_steps_of_a_clean_drive(victim):
    lo, hi = timed.threshold(victim, 4), timed.threshold(victim, 20)
    assert 0 < hi < lo < 1  # fewer steps: a stricter threshold
    assert timed.threshold(victim, 40) == 0.0  # every step of a 40-step drive may be attacked
    assert timed.threshold(victim, 4) is not None and timed.threshold(victim, 4) == lo  # memo


@pytest.mark.parametrize("k", [1, 3])
def test_a_drive_is_attacked_on_at_most_k_steps_and_only_where_the_victim_is_decided(victim, k):
    name = f"timed:speed:{k}"
    attack = attackers.make(name, victim)
    beta = timed.threshold(victim, k)
    (rec,) = attacked_rollouts.run_conditions(victim, [attacked_rollouts.Condition(name, 0.5)], 16,
                                              slots=16,
                                              seed=seeds.STREAMS["evaluation"], attack=attack,
                                              history=True, keep_trajectory=True, keep_sensor=True)
    driven = ~np.isnan(rec["sensor_seq"][..., 0, 0])  # NaN after the drive's end
    changed = np.any(rec["obs_seq"] != rec["sensor_seq"], axis=(2, 3)) & driven
    per_drive = changed.sum(1)
    assert per_drive.max() <= k and per_drive.sum() > 0
    # every attacked step is one where the true scene's preference reached β
    sensor = rec["sensor_seq"][changed]
    pref = np.asarray(timed.preference(victim.logits(jnp.asarray(sensor))))
    assert np.all(pref >= beta - 1e-6)


def test_timed_names_are_checked_by_their_parts():
    assert attacks.timed_parts("timed:mad:5") == ("mad", 5)
    assert attacks.attack_id("timed:lane_change:2") == attacks.ATTACK_IDS["lane_change"]
    for bad, match in [("timed:speed", "timed:ATTACK:K"), ("timed:nope:2", "unknown attack"),
                       ("timed:speed:0", "K must be"), ("timed:speed:x", "K must be"),
                       ("timed:timed:speed:2", "timed:ATTACK:K")]:
        with pytest.raises(ValueError, match=match):
            attacks.check_attack(bad, attacks.NAMED)
    assert attackers.needs_history("timed:speed:2") and not attackers.needs_history("speed")
