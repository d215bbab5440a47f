"""Stable-Baselines3 agents imported as jaxguard policies (jaxguard/sb3.py), against SB3's own
forward pass (torch) on agents with every parameter randomised: logits (or Q-values) and values
to 1e-5, the same greedy actions, on random and on real observations; unsupported zips are
refused by name, a pickled object where the weights should be is refused without being run,
and pickled payloads in the data JSON are never run."""

import base64
import io
import json
import pickle
import zipfile

import gymnasium as gym
import highway_env  # noqa: F401 (registers the envs)
import numpy as np
import pytest
import torch
from stable_baselines3 import A2C, DQN, PPO

import jaxguard
from jaxguard import envs, files, sb3
from jaxguard.policy import policy_file

# (algorithm, policy_kwargs): SB3's defaults (PPO: 64-64 tanh, shared arch; DQN: 64-64 relu),
# and other widths, depths and activations, an asymmetric actor and critic among them
AGENTS = {
    "ppo": (PPO, {}),
    "ppo_relu_asym": (PPO, {"net_arch": {"pi": [32, 48], "vf": [16]},
                            "activation_fn": torch.nn.ReLU}),
    "a2c_three": (A2C, {"net_arch": [40, 30, 20], "activation_fn": torch.nn.ELU}),
    "dqn": (DQN, {}),
    "dqn_wide": (DQN, {"net_arch": [128, 32], "activation_fn": torch.nn.Tanh}),
}


def _env(features=("x", "y", "vx", "vy")):
    config = {**envs.HIGHWAY_CONFIG,
              "observation": {**envs.HIGHWAY_CONFIG["observation"], "features": list(features)}}
    return gym.make(envs.ENV_ID, config=config)


def _randomise(model, seed):
    """Every parameter of an SB3 agent (each layer's weight and bias, the action, value and Q
    heads, DQN's target net) drawn at random: a fresh PPO/A2C agent's biases are all zero
    (orthogonal init), so a dropped or swapped bias would go unseen against it."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.policy.parameters():
            scale = 1 / np.sqrt(p.shape[1]) if p.ndim == 2 else 0.5
            p.copy_(scale * torch.randn(p.shape, generator=gen))
    return model


@pytest.fixture(scope="module")
def zips(tmp_path_factory):
    """SB3 agents (seeded) with every parameter randomised, saved as SB3 saves them."""
    root = tmp_path_factory.mktemp("sb3")
    env = _env()
    out = {}
    for k, (name, (algo, kwargs)) in enumerate(AGENTS.items()):
        model = _randomise(algo("MlpPolicy", env, seed=0, device="cpu", policy_kwargs=kwargs), k)
        sd = model.policy.state_dict()
        assert all(torch.count_nonzero(v) == v.numel() for v in sd.values()), name
        model.save(root / f"{name}.zip")
        out[name] = root / f"{name}.zip"
    return out


@pytest.fixture(scope="module")
def real_obs():
    """Observations the agent meets: 40 steps of 8 envpool slots under random actions."""
    rng = np.random.default_rng(0)
    with envs.VecEnv("envpool", 8, 10_000_000) as env:
        obs = [env.reset()]
        for _ in range(39):
            obs.append(env.step(rng.integers(0, envs.NUM_ACTIONS, 8))[0])
    return np.concatenate(obs).astype(np.float32)


def _sb3_outputs(name, path, obs):
    algo = AGENTS[name][0]
    model = algo.load(path, device="cpu")
    t = torch.as_tensor(obs)
    with torch.no_grad():
        if algo is DQN:
            raw, value = model.q_net(t).numpy(), None
        else:
            pol = model.policy
            latent = pol.mlp_extractor.forward_actor(pol.extract_features(
                t, pol.pi_features_extractor))
            raw = pol.action_net(latent).numpy()
            value = pol.predict_values(t).numpy()[:, 0]
    greedy = model.predict(obs, deterministic=True)[0]
    return raw, value, greedy


@pytest.mark.slow
@pytest.mark.parametrize("name", list(AGENTS))
def test_converted_outputs_equal_sb3s(name, zips, real_obs):
    policy = jaxguard.load_policy(f"sb3:{zips[name]}")
    random_obs = np.random.default_rng(1).normal(size=(256, 5, 4)).astype(np.float32)
    for obs in (random_obs, real_obs):
        raw, value, greedy = _sb3_outputs(name, zips[name], obs)
        np.testing.assert_allclose(np.asarray(policy.logits(obs)), raw, atol=1e-5, rtol=0)
        np.testing.assert_array_equal(np.asarray(policy.act(obs)), greedy)
        if value is not None:
            np.testing.assert_allclose(np.asarray(policy.value(obs)), value, atol=1e-5, rtol=0)
    # the hidden state is every latent layer, concatenated
    algo, kwargs = AGENTS[name]
    arch = kwargs.get("net_arch", [64, 64])
    layers = arch["pi"] if isinstance(arch, dict) else arch
    assert policy.config["layers"] == layers
    assert policy.hidden(real_obs).shape == (len(real_obs), sum(layers)) == (
        len(real_obs), policy.z_dim)
    assert ("critic" in policy.params) == (algo is not DQN)
    src = policy.config["source"]
    assert src["kind"] == "sb3" and src["sha256"] == files.sha256(zips[name])
    assert policy_file(f"sb3:{zips[name]}") == zips[name]


def test_a_converted_policy_travels_and_runs_a_campaign(zips):
    """An imported agent goes through the rest of jaxguard as any policy: its bytes and JSON
    round-trip (how a Ray worker gets it), and a short attacked rollout runs on it."""
    from jaxguard import attacked_rollouts
    from jaxguard.policy import policy_from_bytes, policy_to_bytes

    policy = jaxguard.load_policy(f"sb3:{zips['dqn_wide']}")
    back = policy_from_bytes(*policy_to_bytes(policy))
    obs = np.random.default_rng(2).normal(size=(16, 5, 4)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(back.logits(obs)), np.asarray(policy.logits(obs)))
    (clean, att) = attacked_rollouts.run_conditions(
        policy, [attacked_rollouts.Condition("none", 0.0),
                 attacked_rollouts.Condition("speed", 1.0)], 4,
        slots=4, seed=10_000_000, keep_hidden=True)
    assert clean["z_sample"].shape == (4, 160) and np.all(att["mean_delta"] > 0)


def _rewrite(src, dst, *, data=None, pth=None):
    """A copy of the zip ``src`` with its data (a function of the JSON) or policy.pth
    replaced."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.namelist():
            blob = zin.read(item)
            if item == "data" and data is not None:
                blob = json.dumps(data(json.loads(blob))).encode()
            if item == "policy.pth" and pth is not None:
                blob = pth
            zout.writestr(item, blob)
    return dst


def test_an_unsupported_policy_class_is_refused_by_name(zips, tmp_path):
    def multi_input(d):
        d["policy_class"]["__init__"] = "<function MultiInputActorCriticPolicy.__init__ at 0x0>"
        return d

    bad = _rewrite(zips["ppo"], tmp_path / "multi.zip", data=multi_input)
    with pytest.raises(sb3.SB3Error, match="holds a MultiInputActorCriticPolicy policy"):
        jaxguard.load_policy(f"sb3:{bad}")


class _Payload:
    """Unpickling this runs code: it would create a file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_pickled_object_instead_of_weights_is_refused_unrun(zips, tmp_path):
    marker = tmp_path / "pwned"
    buf = io.BytesIO()
    torch.save({"mlp_extractor.policy_net.0.weight": _Payload(marker)}, buf)
    bad = _rewrite(zips["ppo"], tmp_path / "evil.zip", pth=buf.getvalue())
    with pytest.raises(sb3.SB3Error, match="not a plain state dict of tensors, refused"):
        jaxguard.load_policy(f"sb3:{bad}")
    assert not marker.exists()
    # the payload is live: a plain torch.load would have run it
    torch.load(io.BytesIO(buf.getvalue()), weights_only=False)
    assert marker.exists()


def test_payloads_in_the_data_json_are_never_run(zips, tmp_path):
    """Every cloudpickled entry of the zip's ``data`` (the policy class, the spaces, the
    schedules, ``policy_kwargs``), and one more under a new key, replaced by a live payload
    (each creates its own file when unpickled): the zip imports as the clean one does, from
    the readable attributes beside them, and no payload runs; SB3's own reading of that
    ``data`` runs every one."""
    planted = {}

    def plant(d):
        d["extra_object"] = {":type:": "<class 'object'>", ":serialized:": ""}
        for key, entry in d.items():
            if isinstance(entry, dict) and ":serialized:" in entry:
                planted[key] = tmp_path / f"ran_{key}"
                blob = pickle.dumps(_Payload(planted[key]))
                entry[":serialized:"] = base64.b64encode(blob).decode()
        return d

    name = "ppo_relu_asym"  # its policy_kwargs (net_arch, ReLU) are serialized too
    evil = _rewrite(zips[name], tmp_path / "evil.zip", data=plant)
    assert {"policy_class", "observation_space", "action_space", "policy_kwargs",
            "extra_object"} <= set(planted)
    got = jaxguard.load_policy(f"sb3:{evil}")
    assert not any(m.exists() for m in planted.values())
    clean = jaxguard.load_policy(f"sb3:{zips[name]}")
    assert {k: v for k, v in got.config.items() if k != "source"} == {
        k: v for k, v in clean.config.items() if k != "source"}
    obs = np.random.default_rng(3).normal(size=(32, 5, 4)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(got.logits(obs)), np.asarray(clean.logits(obs)))
    # the payloads are live: SB3's own reading of the data unpickles (runs) every one
    from stable_baselines3.common.save_util import json_to_data

    with zipfile.ZipFile(evil) as z:
        json_to_data(z.read("data").decode())
    assert all(m.exists() for m in planted.values())


def test_another_observation_or_version_is_refused(tmp_path, zips):
    """An agent trained with highway-env's default features (presence first: shape (5, 5))
    is refused before any work, naming both shapes; so is an SB3 1.x zip and a non-zip."""
    model = PPO("MlpPolicy", _env(("presence", "x", "y", "vx", "vy")), seed=0, device="cpu")
    model.save(tmp_path / "presence.zip")
    with pytest.raises(sb3.SB3Error, match=r"observes shape \(5, 5\), its declared env "
                                           r"gives \(5, 4\).*pass --env-config"):
        jaxguard.load_policy(f"sb3:{tmp_path / 'presence.zip'}")
    old = tmp_path / "old.zip"
    with zipfile.ZipFile(zips["ppo"]) as zin, zipfile.ZipFile(old, "w") as zout:
        for item in zin.namelist():
            zout.writestr(item, b"1.8.0" if item == "_stable_baselines3_version"
                          else zin.read(item))
    with pytest.raises(sb3.SB3Error, match="saved by Stable-Baselines3 1.8.0; supported: 2.x"):
        jaxguard.load_policy(f"sb3:{old}")
    (tmp_path / "x.zip").write_text("not a zip")
    with pytest.raises(sb3.SB3Error, match="is not a zip file"):
        jaxguard.load_policy(f"sb3:{tmp_path / 'x.zip'}")
    with pytest.raises(sb3.SB3Error, match="not found"):
        jaxguard.load_policy(f"sb3:{tmp_path / 'missing.zip'}")


def test_the_sweep_runs_on_an_imported_agent(zips, tmp_path, capsys):
    """``--policy sb3:...`` on the front door: the run is named by the zip's sha256, warns
    that the agent's training seeds are unknown, and a zip it cannot import exits 2 before
    any work."""
    from helpers import SMALL_CHUNK, cli_fails

    from experiments import sweep as sweep_cli

    small = ["--episodes", "3", "--clean-episodes", "6", "--train-samples", "6", "--eps",
             "0,1", "--attacks", "speed", "--slots", "3", "--detectors", "KNN", "--detect-eps", "1",
             "--guard-detectors", "none", "--no-progress", *SMALL_CHUNK]
    out = tmp_path / "sw"
    assert sweep_cli.main(small + ["--policy", f"sb3:{zips['ppo']}", "--out", str(out)]) == 0
    meta = files.load_results(out / "results.json")["meta"]
    assert meta["policy"] == "sb3:ppo.zip"  # outside the repository: its name (and sha256)
    assert meta["policy_sha256"] == files.sha256(zips["ppo"])
    assert "training seeds are unknown" in capsys.readouterr().err
    bad = tmp_path / "bad.zip"
    bad.write_text("not a zip")
    cli_fails(sweep_cli.main, small + ["--policy", f"sb3:{bad}", "--out", str(tmp_path / "b")],
              capsys, "is not a zip file")
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize("argv, message", [
    (["--timesteps", "0"], "--timesteps must be >= 1, got 0"),
    (["--envs", "0"], "--envs must be >= 1, got 0"),
    (["--seed", "9999999"], "--seed must lie in [0, 9999996]"),
    (["--layers", "64,0"], "--layers must be a comma list of widths >= 1, got '64,0'"),
    (["--out", "model.pt"], "--out must end in .zip"),
])
def test_train_sb3_refuses_bad_input_before_training(argv, message, tmp_path, capsys):
    from helpers import cli_fails

    from experiments import train_sb3

    argv = argv if "--out" in argv else [*argv, "--out", str(tmp_path / "m.zip")]
    cli_fails(train_sb3.main, argv, capsys, message)
    assert not (tmp_path / "m.zip").exists()


def test_train_sb3_refuses_an_unwritable_out(tmp_path, capsys):
    from helpers import cli_fails

    from experiments import train_sb3

    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    cli_fails(train_sb3.main, ["--out", str(blocker / "m.zip")], capsys,
              "is not a writable folder")


@pytest.mark.slow
def test_an_agent_of_another_observation_is_declared_and_drives(tmp_path, capsys):
    """An SB3 agent trained on seven vehicles (shape (7, 4)) is refused until --env-config
    declares that observation; declared, its logits equal SB3's on the scenario's own
    observations, and the sweep's rollouts and evaluate drive it on highway-env."""
    from helpers import cli_fails

    from experiments import evaluate
    from jaxguard import attacked_rollouts
    from jaxguard.policy import load_agent

    seven = {**envs.HIGHWAY_CONFIG["observation"], "vehicles_count": 7}
    config = {**envs.HIGHWAY_CONFIG, "observation": seven}
    PPO("MlpPolicy", gym.make(envs.ENV_ID, config=config), seed=0, device="cpu").save(
        tmp_path / "seven.zip")
    spec = f"sb3:{tmp_path / 'seven.zip'}"
    with pytest.raises(sb3.SB3Error, match=r"observes shape \(7, 4\).*pass --env-config"):
        load_agent(spec)
    policy, scn = load_agent(spec, None, json.dumps({"observation": seven}))
    assert policy.obs_shape == scn.obs_shape == (7, 4) and scn.envpool_id is None
    assert policy.env_config["config"]["observation"] == seven
    with envs.VecEnv("highway-env", 4, 3, workers=1, scenario=scn) as env:
        obs = [env.reset()]
        for _ in range(5):
            obs.append(env.step(np.asarray(policy.act(obs[-1])))[0])
    obs = np.concatenate(obs).astype(np.float32)
    assert obs.shape == (24, 7, 4)
    model = PPO.load(tmp_path / "seven.zip", device="cpu")
    with torch.no_grad():
        pol = model.policy
        ref = pol.action_net(pol.mlp_extractor.forward_actor(pol.extract_features(
            torch.as_tensor(obs), pol.pi_features_extractor))).numpy()
    np.testing.assert_allclose(np.asarray(policy.logits(obs)), ref, atol=1e-5)
    (rec,) = attacked_rollouts.run_conditions(policy, [attacked_rollouts.Condition("speed", 0.5)],
                                              2, slots=2,
                                              backend="highway-env", scenario=scn, keep_hidden=True,
                                              keep_trajectory=True)
    assert rec["obs_sample"].shape == (2, 7, 4) and rec["obs_seq"].shape == (2, 40, 7, 4)
    out = tmp_path / "ev.json"
    argv = ["--policy", spec, "--backend", "highway-env", "--episodes", "2", "--slots", "2"]
    assert evaluate.main(argv + ["--env-config", json.dumps({"observation": seven}),
                                 "--out", str(out)]) == 0
    assert json.loads(out.read_text())["scenario"]["obs_shape"] == [7, 4]
    cli_fails(evaluate.main, argv, capsys, "observes shape (7, 4)", "--env-config")
