import gymnasium as gym
import highway_env  # noqa: F401
import numpy as np
import pytest

from jaxguard import envs, rollouts


@pytest.fixture(scope="module", params=envs.BACKENDS)
def idle_records(request):
    with envs.make_vec_env(request.param, 4, seed=3) as env:
        return request.param, rollouts.run_episodes(env, rollouts.constant_policy(envs.IDLE), 2)


@pytest.mark.parametrize("backend", envs.BACKENDS)
def test_observation_layout(backend):
    with envs.make_vec_env(backend, 3, seed=0) as env:
        obs = env.reset()
        assert obs.shape == (3, 5, 4) and obs.dtype == np.float32
        for _ in range(3):
            obs, reward, term, trunc, info = env.step(np.full(3, envs.SLOWER))
            assert obs.shape == (3, 5, 4) and obs.dtype == np.float32
            assert np.all(np.abs(obs) <= 1.0)
            assert reward.shape == term.shape == trunc.shape == (3,)
            assert info["crashed"].dtype == bool and info["speed"].shape == (3,)
        # Ego row: absolute normalised x, lane y, speed / 80 (≈ 20 m/s after braking).
        assert np.all(np.abs(obs[:, 0, 2] - info["speed"] / 80) < 0.01)


def test_highway_backend_is_the_plain_gym_env():
    ref = gym.make(envs.ENV_ID, config=envs.HIGHWAY_CONFIG)
    o_ref, _ = ref.reset(seed=11)
    with envs.VecEnv("highway-env", 1, [11]) as env:
        o = env.reset()
        np.testing.assert_array_equal(o[0], o_ref)
        for a in (envs.FASTER, envs.LANE_LEFT, envs.IDLE):
            o, r, te, tr, info = env.step(np.array([a]))
            o_ref, r_ref, te_ref, tr_ref, info_ref = ref.step(a)
            np.testing.assert_array_equal(o[0], o_ref)
            assert r[0] == pytest.approx(r_ref) and te[0] == te_ref and tr[0] == tr_ref
            assert info["speed"][0] == pytest.approx(info_ref["speed"])


def test_idle_crashes_and_crash_flags(idle_records):
    _backend, rec = idle_records
    assert len(rec["crashed"]) == 8
    # Always IDLE crashes ~99 % of the time (docs/parity.md), well before the 40-step limit.
    assert rec["crashed"].mean() >= 0.75
    assert np.all(rec["length"][rec["crashed"]] <= envs.MAX_STEPS)
    assert np.all(rec["length"][~rec["crashed"]] == envs.MAX_STEPS)
    assert np.all(rec["action_counts"].sum(1) == rec["length"])
    assert np.all(rec["action_counts"][:, envs.IDLE] == rec["length"])


@pytest.mark.parametrize("backend", envs.BACKENDS)
def test_slower_survives_to_the_time_limit(backend):
    with envs.make_vec_env(backend, 4, seed=0) as env:
        rec = rollouts.run_episodes(env, rollouts.constant_policy(envs.SLOWER), 1)
    assert rec["length"].max() == envs.MAX_STEPS
    assert np.all(np.abs(rec["mean_speed"] - 20.0) < 0.6)


@pytest.mark.parametrize("backend", envs.BACKENDS)
def test_same_seeds_same_episodes_whatever_the_slot_count(backend):
    pol = rollouts.constant_policy(envs.IDLE)
    with envs.VecEnv(backend, 3, [5, 6, 7]) as env:
        a = rollouts.run_episodes(env, pol, 2)
    with envs.VecEnv(backend, 1, [6]) as env:
        b = rollouts.run_episodes(env, pol, 2)
    sel = a["seed"] == 6
    for key in ("length", "crashed", "return", "mean_speed"):
        np.testing.assert_array_equal(a[key][sel], b[key])
    np.testing.assert_array_equal(a["reset_obs"][sel], b["reset_obs"])


@pytest.mark.parametrize("backend", envs.BACKENDS)
def test_a_scene_does_not_depend_on_the_episodes_before_it(backend):
    # IDLE crashes early, SLOWER drives 40 steps: different actions, different lengths, and
    # still the same scenes episode by episode (what common random numbers rest on)
    runs = []
    for action in (envs.IDLE, envs.SLOWER):
        with envs.VecEnv(backend, 2, [5, 6], workers=1) as env:
            runs.append(rollouts.run_episodes(env, rollouts.constant_policy(action), 3))
    assert not np.array_equal(runs[0]["length"], runs[1]["length"])
    np.testing.assert_array_equal(runs[0]["reset_obs"], runs[1]["reset_obs"])


@pytest.mark.slow
def test_highway_worker_pool_matches_single_process():
    pol = rollouts.constant_policy(envs.IDLE)
    with envs.make_vec_env("highway-env", 3, seed=0, workers=2) as env:
        a = rollouts.run_episodes(env, pol, 1)
    with envs.make_vec_env("highway-env", 3, seed=0, workers=1) as env:
        b = rollouts.run_episodes(env, pol, 1)
    for key in ("length", "crashed", "return", "mean_speed", "reset_obs"):
        np.testing.assert_array_equal(a[key], b[key])


def test_next_step_reset_step_is_masked():
    # A slot that ended returns, on the next step, reward 0 and the new episode's first
    # observation; run_episodes must not count that step.
    with envs.make_vec_env("envpool", 2, seed=0) as env:
        rec = rollouts.run_episodes(env, rollouts.constant_policy(envs.IDLE), 3)
    assert np.all(rec["action_counts"].sum(1) == rec["length"])
    assert np.all(rec["length"] >= 1)
    # Each later episode starts from a fresh scene (ego x back near 150 m / 200).
    assert np.all(rec["reset_obs"][:, 0, 0] < 0.8)


@pytest.mark.parametrize("backend, workers", [("envpool", None), ("highway-env", 1),
                                             ("highway-env", 2)])
def test_reset_slots_starts_the_scene_the_episode_end_would(backend, workers):
    # Slot 1 is cut short after 3 steps: its next episode is the one it meets when its first
    # episode runs to the 40-step limit (then one NEXT_STEP reset step); slots 0 and 2 drive on.
    seeds, slower = [5, 6, 7], np.full(3, envs.SLOWER)
    with envs.VecEnv(backend, 3, seeds, workers=workers) as env:
        env.reset()
        for _ in range(envs.MAX_STEPS + 1):
            natural_first, *_ = env.step(slower)
        natural_next, *_ = env.step(slower)
    with envs.VecEnv(backend, 3, seeds, workers=workers) as env:
        env.reset()
        for _ in range(3):
            before, *_ = env.step(slower)
        fresh = env.reset_slots(np.array([False, True, False]))
        assert fresh.shape == (1, 5, 4)
        np.testing.assert_array_equal(fresh[0], natural_first[1])
        obs, reward, term, trunc, _ = env.step(slower)
        np.testing.assert_array_equal(obs[1], natural_next[1])  # and it drives on from there
        assert not (term | trunc).any() and np.all(reward > 0)  # a real step in every slot
        assert not np.array_equal(obs[[0, 2]], before[[0, 2]])
        assert env.reset_slots(np.zeros(3, bool)).shape == (0, 5, 4)
        with pytest.raises(ValueError, match=r"mask must have shape \(3,\)"):
            env.reset_slots(np.ones(2, bool))


def test_bad_inputs():
    with pytest.raises(ValueError, match="unknown backend 'gym'.*highway-env, envpool"):
        envs.VecEnv("gym", 1)
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        envs.VecEnv("envpool", 0)
    with pytest.raises(ValueError, match="seeds must be"):
        envs.VecEnv("envpool", 2, [1, 2, 3])
    with envs.make_vec_env("envpool", 2) as env:
        env.reset()
        with pytest.raises(ValueError, match=r"action must have shape \(2,\)"):
            env.step(np.zeros(3, int))
        with pytest.raises(ValueError, match="action ids must lie in"):
            env.step(np.array([0, 7]))
