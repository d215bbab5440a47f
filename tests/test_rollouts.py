"""Episode collection: baselines, the guarded loop's failsafe stop on both backends."""

import numpy as np
import pytest

import jaxguard
from jaxguard import attacked_rollouts, envs, rollouts, seeds
from jaxguard.guard import FAILSAFE


def stop_at_step(base, stop_t):
    """A guarded stand-in: ``base``'s action, but FAILSAFE at step ``stop_t[i]`` of every
    episode of slot i (−1: never)."""
    stop_t = np.asarray(stop_t)
    return lambda obs, t: np.where(t == stop_t, FAILSAFE, base(obs, t))


@pytest.mark.parametrize("backend, base, workers", [
    ("envpool", envs.IDLE, 1), ("envpool", envs.SLOWER, 1), ("highway-env", envs.IDLE, 2)])
def test_failsafe_stops_the_episode_and_keeps_the_scenes(backend, base, workers):
    act = rollouts.constant_policy(base)
    per = 2  # slot 0 stops in its first episode (one after it), slot 1 in its last
    with envs.make_vec_env(backend, 3, seed=4, workers=workers) as env:
        ref = rollouts.run_episodes(env, act, per)
    length = ref["length"].reshape(3, per)
    # slot i stops one step before episode i's own end (so the void step is the env's last:
    # a crash for IDLE, the time limit for SLOWER); slot 2 never stops
    stop_t = np.array([length[0, 0] - 1, length[1, 1] - 1, -1])
    with envs.make_vec_env(backend, 3, seed=4, workers=workers) as env:
        rec = rollouts.run_episodes(env, stop_at_step(act, stop_t), per, failsafe=True)
    s = np.repeat(stop_t, per)
    stopped = (s >= 0) & (s < ref["length"])
    assert stopped[0] and stopped[per + 1] and not stopped[2 * per:].any()
    np.testing.assert_array_equal(rec["stopped"], stopped)
    np.testing.assert_array_equal(rec["length"], np.where(stopped, s, ref["length"]))
    np.testing.assert_array_equal(rec["crashed"], ref["crashed"] & ~stopped)
    np.testing.assert_array_equal(rec["action_counts"].sum(1), rec["length"])
    # every episode, stopped or after a stop, began from the scene it had without the guard
    np.testing.assert_array_equal(rec["reset_obs"], ref["reset_obs"])
    for key in ("return", "mean_speed"):
        np.testing.assert_array_equal(rec[key][~stopped], ref[key][~stopped], err_msg=key)


def test_records_and_actors():
    act, label = rollouts.make_actor("slower")
    assert label == "slower"
    rec = rollouts.collect("envpool", act, 5, num_envs=2)
    assert len(rec["crashed"]) == 6  # 2 slots × ceil(5 / 2) episodes
    assert tuple(rec) == (*rollouts.RECORD_FIELDS, "reset_obs", "action_counts")
    assert list(rec["slot"]) == [0, 0, 0, 1, 1, 1] and list(rec["episode"]) == [0, 1, 2] * 2
    s = rollouts.summarize(rec)
    assert s["episodes"] == 6 and s["action_hist"]["SLOWER"] == 1.0
    with pytest.raises(FileNotFoundError, match="'fast.msgpack' not found.*'shipped', 'robust', slower"):
        rollouts.make_actor("fast")
    with pytest.raises(ValueError, match="unknown baseline policy 'fast'"):
        rollouts.baseline_policy("fast")
    with pytest.raises(ValueError, match="episodes_per_slot must be >= 1"):
        rollouts.run_episodes(None, act, 0)


def test_stream_episodes_are_the_campaigns_clean_condition():
    """``experiments.evaluate`` (rollouts.stream_episodes) and a sweep's clean condition
    (attacked_rollouts.run_conditions) lay a stream out alike: the same episodes, record by
    record."""
    pol = jaxguard.load_policy()
    first = seeds.stream_start("evaluation", 0)
    ev = rollouts.stream_episodes("envpool", rollouts.greedy_policy(pol), 70, seed=first)
    (cl,) = attacked_rollouts.run_conditions(pol, [attacked_rollouts.Condition("none", 0.0)], 70,
                                             seed=first)
    assert len(ev["crashed"]) == 70
    for key in ("slot", "seed", "episode", "crashed", "length", "mean_speed", "return"):
        np.testing.assert_array_equal(ev[key], cl[key], err_msg=key)
    small = rollouts.stream_episodes("envpool", rollouts.constant_policy(envs.IDLE), 5, seed=7,
                                     slots=3)
    assert list(zip(small["slot"], small["episode"])) == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0)]
    assert list(small["seed"]) == [7, 7, 8, 8, 9]
