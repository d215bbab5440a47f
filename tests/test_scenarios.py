"""Other highway-env scenarios (``--env-id``, ``--env-config``; jaxguard.envs.scenario): a
scenario keeps its own length and traffic and takes the policy's observation; what an agent
cannot drive is refused by name before any work; the reference backend is the plain gym env of
the scenario; the sweep drives one and records it."""

import json
import re

import gymnasium as gym
import numpy as np
import pytest
from helpers import SMALL_CHUNK, cli_fails

from jaxguard import envs, files, load_policy, rollouts
from jaxguard.studies import parity

PAPER_OBS = envs.HIGHWAY_CONFIG["observation"]


def test_a_scenario_keeps_its_length_and_takes_the_policys_observation():
    assert envs.scenario() is envs.PAPER_SCENARIO
    assert load_policy().scenario() is envs.PAPER_SCENARIO
    rb = envs.scenario("roundabout-v0")
    # roundabout-v0: 11 s at 1 Hz; its own target speeds stay (no action override)
    assert (rb.max_steps, rb.obs_shape, rb.envpool_id) == (11, (5, 4), None)
    assert rb.config == {"observation": PAPER_OBS, "duration": 11}
    merge = envs.scenario("merge-v0")  # no time limit of its own: jaxguard's
    assert merge.max_steps == envs.DEFAULT_DURATION == merge.config["duration"]
    # envpool: its two ports, with jaxguard's observation and nothing else moved
    assert envs.scenario("highway-v0").envpool_id == "Highway-v0"
    assert envs.scenario("highway-v0", {"duration": 20}).max_steps == 20
    assert envs.scenario("highway-v0", {"duration": 20}).envpool_id == "Highway-v0"
    assert envs.scenario(None, {"vehicles_density": 2}).envpool_id is None
    # the policy's whole config on its own id, only its observation elsewhere
    assert envs.scenario(None, {"vehicles_density": 2}).config["duration"] == 40
    assert envs.scenario("highway-v0").config["duration"] == 40


@pytest.mark.parametrize("env_id, overrides, message", [
    ("nope-v0", None, "unknown env id 'nope-v0': highway-env registers"),
    ("intersection-v0", None, "'lateral': False"),
    ("parking-v0", None, "ContinuousAction"),
    ("racetrack-v0", None, "ContinuousAction"),
    ("two-way-v0", None, "two-way-v0 cannot be driven: its reward divides by zero"),
    (None, {"observation": {"type": "Kinematics"}},
     "differs from the one the policy was trained for in {'features'"),
    (None, {"observation": {**PAPER_OBS, "vehicles_count": 7}}, "'vehicles_count': 7"),
    (None, {"observation": {"type": "TimeToCollision"}}, "observation type 'TimeToCollision'"),
    (None, {"controlled_vehicles": 2}, "jaxguard drives one vehicle"),
    ("roundabout-v0", {"duration": 0}, "must be > 0"),
])
def test_what_an_agent_cannot_drive_is_refused_by_name(env_id, overrides, message):
    with pytest.raises(envs.ScenarioError, match=re.escape(message)):
        envs.scenario(env_id, overrides)


def test_envpool_runs_only_its_ports_and_overrides_are_parsed():
    with pytest.raises(envs.ScenarioError, match="envpool has no port of merge-v0.*--backend "
                                                 "highway-env"):
        envs.VecEnv("envpool", 1, 0, scenario=envs.scenario("merge-v0"))
    assert envs.parse_overrides('{"vehicles_density": 2}') == {"vehicles_density": 2}
    assert envs.parse_overrides(None) == {}
    with pytest.raises(envs.ScenarioError, match="must be a JSON object.*got list"):
        envs.parse_overrides("[1]")
    with pytest.raises(envs.ScenarioError, match="neither valid JSON nor a readable .json"):
        envs.parse_overrides("missing.json")
    with pytest.raises(ValueError, match="--env-id must be a scenario envpool has ported"):
        parity.ParityConfig(env_id="merge-v0")


def test_the_reference_backend_is_the_plain_gym_env_of_the_scenario():
    scn = envs.scenario("roundabout-v0")
    ref = gym.make(scn.id, config=scn.config)
    o_ref, _ = ref.reset(seed=11)
    compared = 0
    with envs.VecEnv("highway-env", 1, [11], scenario=scn) as env:
        o = env.reset()
        np.testing.assert_array_equal(o[0], o_ref)
        for a in (envs.SLOWER, envs.IDLE, envs.FASTER, envs.IDLE):
            o, r, te, tr, info = env.step(np.array([a]))
            o_ref, r_ref, te_ref, tr_ref, info_ref = ref.step(a)
            assert (te[0], tr[0]) == (te_ref, tr_ref)
            if te[0] or tr[0]:
                break  # NEXT_STEP autoreset: the next observation is the next episode's
            np.testing.assert_array_equal(o[0], o_ref)
            assert r[0] == pytest.approx(r_ref) and info["speed"][0] == pytest.approx(
                info_ref["speed"])
            compared += 1
    assert compared >= 3


def test_the_scenarios_duration_cuts_every_episode():
    """merge-v0 has no time limit of its own: with ``duration`` 3 every episode of a car that
    slows down ends by its third step (TimeLimit), most of them at it."""
    scn = envs.scenario("merge-v0", {"duration": 3})
    assert scn.max_steps == 3
    with envs.VecEnv("highway-env", 4, 0, workers=1, scenario=scn) as env:
        rec = rollouts.run_episodes(env, rollouts.constant_policy(envs.SLOWER), 2)
    assert rec["length"].max() == 3 and (rec["length"] == 3).mean() >= 0.5
    assert rec["reset_obs"].shape == (8, 5, 4)


def test_a_policy_and_a_scenario_of_other_observations_do_not_meet():
    from jaxguard import attacked_rollouts

    wide = envs.scenario(None, {"observation": {**PAPER_OBS, "vehicles_count": 7}},
                         trained_for={"id": envs.ENV_ID, "config": {
                             **envs.HIGHWAY_CONFIG,
                             "observation": {**PAPER_OBS, "vehicles_count": 7}}})
    assert wide.obs_shape == (7, 4)
    with pytest.raises(ValueError, match=r"takes observations \(5, 4\), the scenario "
                                         r"highway-fast-v0 gives \(7, 4\)"):
        attacked_rollouts.run_conditions(load_policy(), [attacked_rollouts.Condition("none", 0.0)],
                                         1,
                                         backend="highway-env", scenario=wide)


SMALL = ["--episodes", "3", "--clean-episodes", "6", "--train-samples", "6",
         "--calibration-episodes", "10", "--eps", "0,1", "--attacks", "speed", "--slots", "3",
         "--detectors", "KNN", "--detect-eps", "1", "--guard-detectors", "OCSVM",
         "--calibrations", "per_episode", "--guard-alphas", "0.1", "--no-progress", *SMALL_CHUNK]


@pytest.mark.highway_env
def test_the_sweep_drives_another_scenario_and_records_it(tmp_path, capsys):
    from experiments import sweep as sweep_cli

    out = tmp_path / "rb"
    argv = SMALL + ["--backend", "highway-env", "--env-id", "roundabout-v0", "--out", str(out)]
    assert sweep_cli.main(argv) == 0
    res = files.load_results(out / "results.json")
    scn = res["meta"]["scenario"]
    assert (scn["id"], scn["max_steps"], scn["envpool"]) == ("roundabout-v0", 11, None)
    assert json.loads((out / "config.json").read_text())["scenario"] == scn
    assert "scenario `roundabout-v0`" in (out / "REPORT.md").read_text()
    assert "roundabout-v0" in capsys.readouterr().out
    clean = res["crash_rate"][0]
    assert clean["attack"] == "none" and clean["episodes"] == 6
    assert any(r["calibration"] == "per_episode" for r in res["guarded"])
    # the same folder with the paper's scenario is another run: refused before work
    cli_fails(sweep_cli.main, SMALL + ["--backend", "highway-env", "--out", str(out)], capsys,
              "holds a sweep with another configuration", "scenario")


@pytest.mark.parametrize("argv, message", [
    (["--env-id", "merge-v0"], "envpool has no port of merge-v0"),
    (["--env-id", "intersection-v0", "--backend", "highway-env"], "five meta-actions"),
    (["--env-config", '{"observation": {"type": "Kinematics"}}'],
     "differs from the one the policy was trained for"),
    (["--env-config", "{bad"], "is neither valid JSON nor a readable .json file"),
])
def test_the_sweep_refuses_a_scenario_before_work(argv, message, tmp_path, capsys):
    from experiments import sweep as sweep_cli

    cli_fails(sweep_cli.main, SMALL + argv + ["--out", str(tmp_path / "x")], capsys, message)
    assert not (tmp_path / "x").exists()


def test_evaluate_and_render_take_the_scenario(tmp_path, capsys):
    from experiments import evaluate, render

    path = tmp_path / "ev.json"
    assert evaluate.main(["--env-id", "highway-v0", "--episodes", "8", "--slots", "8",
                          "--out", str(path)]) == 0
    s = json.loads(path.read_text())
    assert s["scenario"]["envpool"] == "Highway-v0" and s["episodes"] == 8
    assert s["length"] <= 40
    cli_fails(evaluate.main, ["--env-id", "merge-v0", "--episodes", "2"], capsys,
              "envpool has no port of merge-v0")
    cli_fails(render.main, ["--env-id", "roundabout-v0", "--steps", "12", "--out",
                            str(tmp_path / "r")], capsys, "--steps must be <= 11")
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("argv, message", [
    (["--env-id", "merge-v0"], "envpool has no port of merge-v0"),
    (["--env-id", "two-way-v0", "--backend", "highway-env"], "two-way-v0 cannot be driven"),
    (["--env-id", "intersection-v0", "--backend", "highway-env"], "five meta-actions"),
    (["--env-id", "no-such-v0"], "unknown env id 'no-such-v0'"),
    (["--env-config", '{"observation": {"type": "Kinematics"}}'],
     "differs from the one the policy was trained for"),
])
def test_train_refuses_a_scenario_it_cannot_drive_before_work(argv, message, tmp_path, capsys):
    from experiments import train as train_cli

    cli_fails(train_cli.main, argv + ["--run-dir", str(tmp_path / "r"), "--no-progress"],
              capsys, message)
    assert not (tmp_path / "r").exists()


@pytest.mark.highway_env
def test_train_drives_its_scenario_and_the_policy_keeps_it(tmp_path):
    """A policy trained with --env-id roundabout-v0 records the scenario; the studies then
    drive it there by default (its own id, its whole config), on highway-env."""
    from experiments import train as train_cli

    run = tmp_path / "rb"
    assert train_cli.main(["--env-id", "roundabout-v0", "--backend", "highway-env",
                           "--num-envs", "2", "--num-steps", "8", "--minibatches", "2",
                           "--epochs", "1", "--total-steps", "32", "--eval-every", "0",
                           "--run-dir", str(run), "--no-progress"]) == 0
    pol = load_policy(run / "last.msgpack")
    assert pol.env_config["id"] == "roundabout-v0"
    scn = pol.scenario()
    assert (scn.id, scn.max_steps, scn.envpool_id) == ("roundabout-v0", 11, None)
    assert scn == envs.scenario("roundabout-v0")
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert log[-1]["steps"] == 32


@pytest.mark.highway_env
def test_a_merge_that_reaches_the_end_of_its_road_is_not_a_crash():
    """merge-v0 terminates at the end of its road as well as on a crash; only the simulator's
    ``crashed`` counts (every rollout and training log), so a car that drives the ramp out
    safely ends terminated and not crashed (braking, 7 of these 8 drives do)."""
    scn = envs.scenario("merge-v0")
    with envs.VecEnv("highway-env", 8, 0, workers=1, scenario=scn) as env:
        env.reset()
        ended = np.zeros(8, bool)
        term_only = 0
        for _ in range(scn.max_steps):
            _, _, term, trunc, info = env.step(np.full(8, envs.SLOWER))
            term_only += int((term & ~info["crashed"] & ~ended).sum())
            ended |= term | trunc
            if ended.all():
                break
    with envs.VecEnv("highway-env", 8, 0, workers=1, scenario=scn) as env:
        rec = rollouts.run_episodes(env, rollouts.constant_policy(envs.SLOWER), 1)
    assert term_only >= 1  # the fixture: some drives reach the end of the road
    assert int(rec["crashed"].sum()) == 8 - term_only - int((rec["length"] == scn.max_steps).sum())
