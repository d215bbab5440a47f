"""PyTorch agents from papers (``--policy torch:PATH.pt``, jaxguard.torch_agent): the imported
network equals torch's own forward pass on real highway-env observations; a pickle that is not
plain tensors is refused unread; a state dict that does not match its description is refused
by the tensor's name; the agent runs through the studies."""

import json
import pickle
import shutil
from pathlib import Path

import gymnasium as gym
import highway_env  # noqa: F401
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from jaxguard import envs, files, load_policy, policy, torch_agent

CROP = Path(__file__).parents[1] / "experiments" / "agents" / "crop"
NAT = f"torch:{CROP / 'dqn_nat.pth'}"
DESC = {"layers": [25, 256, 256, 5], "activation": "relu", "output": "q_values",
        "features": ["presence", "x", "y", "vx", "vy"]}


def _torch_net(sd, layers, act=torch.nn.ReLU):
    mods = []
    for i in range(len(layers) - 1):
        mods.append(torch.nn.Linear(layers[i], layers[i + 1]))
        if i < len(layers) - 2:
            mods.append(act())
    net = torch.nn.Sequential(*mods)
    net.load_state_dict(sd)
    return net


def _agent(tmp_path, sd, desc, name="agent.pt"):
    torch.save(sd, tmp_path / name)
    (tmp_path / name).with_suffix(".json").write_text(json.dumps(desc))
    return f"torch:{tmp_path / name}"


def test_the_published_agent_equals_torchs_forward_on_real_observations():
    """CROP's 25-256-256-5 ReLU DQN in its own env (highway-fast-v0's defaults: Kinematics
    with the presence flag): the Q-values jaxguard computes from the (x, y, vx, vy) rows, the
    presence put back, equal torch's on the 25 inputs within 1e-5, and the hidden state z is
    the two ReLU layers."""
    sd = torch.load(CROP / "dqn_nat.pth", map_location="cpu", weights_only=True)
    net = _torch_net(sd, DESC["layers"])
    pol = load_policy(NAT)
    assert pol.config["logits_are"] == "q_values" and pol.z_dim == 512
    env = gym.make("highway-fast-v0")
    obs_rows = []
    for ep in range(3):
        o, _ = env.reset(seed=10_000 + ep)
        for _ in range(8):
            obs_rows.append(o)
            o, _, term, trunc, _ = env.step(int(net(torch.as_tensor(o.reshape(1, -1))).argmax()))
            if term or trunc:
                break
    env.close()
    full = np.stack(obs_rows).astype(np.float32)  # (T, 5, 5): presence, x, y, vx, vy
    with torch.no_grad():
        q_ref = net(torch.as_tensor(full.reshape(len(full), -1))).numpy()
        h1 = torch.relu(net[0](torch.as_tensor(full.reshape(len(full), -1))))
        z_ref = torch.cat([h1, torch.relu(net[2](h1))], -1).numpy()
    ours = jnp.asarray(full[..., 1:])
    np.testing.assert_allclose(np.asarray(pol.logits(ours)), q_ref, atol=1e-5, rtol=0)
    np.testing.assert_allclose(np.asarray(pol.hidden(ours)), z_ref, atol=1e-5, rtol=0)
    # the presence jaxguard restores is highway-env's, padded rows included
    rebuilt = np.asarray(policy.with_presence(jnp.asarray(full[..., 1:].reshape(len(full), -1)),
                                              5)).reshape(full.shape)
    np.testing.assert_array_equal(rebuilt, full)
    # padded rows (fewer vehicles than rows: highway-env writes zeros, presence included) are
    # checked whether or not these drives met one: the last two vehicle rows emptied
    padded = full.copy()
    padded[:, 3:, :] = 0.0
    with torch.no_grad():
        q_pad = net(torch.as_tensor(padded.reshape(len(padded), -1))).numpy()
    np.testing.assert_allclose(np.asarray(pol.logits(jnp.asarray(padded[..., 1:]))), q_pad,
                               atol=1e-5, rtol=0)
    rebuilt = np.asarray(policy.with_presence(
        jnp.asarray(padded[..., 1:].reshape(len(padded), -1)), 5)).reshape(padded.shape)
    np.testing.assert_array_equal(rebuilt, padded)


def test_presence_on_envpool_is_the_flag_envpool_drops():
    """envpool's port writes the presence column jaxguard's VecEnv drops: restored from the
    rows it is the same, so a presence-reading agent runs on envpool too."""
    env = envs.VecEnv("envpool", 16, 5)
    env.reset()
    raw = []
    for _ in range(12):
        o, *_ = env._env.step(np.full(16, envs.IDLE, np.int32))
        raw.append(np.asarray(o, np.float32))
    env.close()
    raw = np.concatenate(raw)
    rebuilt = np.asarray(policy.with_presence(jnp.asarray(raw[..., 1:].reshape(len(raw), -1)), 5))
    np.testing.assert_array_equal(rebuilt.reshape(raw.shape), raw)


def test_a_pickled_payload_is_refused_without_running_it(tmp_path):
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (Path.touch, (marker,))

    (tmp_path / "evil.pt").write_bytes(pickle.dumps({"network.0.weight": Payload()}))
    (tmp_path / "evil.json").write_text(json.dumps(DESC))
    with pytest.raises(torch_agent.TorchAgentError, match="refused without running it"):
        load_policy(f"torch:{tmp_path / 'evil.pt'}")
    assert not marker.exists()
    # a full pickled module (torch.save(model)) is refused the same way
    torch.save(torch.nn.Linear(2, 2), tmp_path / "module.pt")
    (tmp_path / "module.json").write_text(json.dumps(DESC))
    with pytest.raises(torch_agent.TorchAgentError, match="refused without running it"):
        load_policy(f"torch:{tmp_path / 'module.pt'}")


def test_a_state_dict_that_does_not_match_its_description_is_refused_by_name(tmp_path):
    sd = torch.load(CROP / "dqn_nat.pth", map_location="cpu", weights_only=True)
    narrow = {**DESC, "layers": [25, 128, 256, 5]}
    with pytest.raises(torch_agent.TorchAgentError, match=r"'0.weight' has shape \(256, 25\), "
                                                         r"the description's layers"):
        load_policy(_agent(tmp_path, sd, narrow))
    with pytest.raises(torch_agent.TorchAgentError, match="description has 4 Linear layers.*the state dict 3"):
        load_policy(_agent(tmp_path, sd, {**DESC, "layers": [25, 256, 256, 256, 5]}))
    missing = {k: v for k, v in sd.items() if k != "2.bias"}
    with pytest.raises(torch_agent.TorchAgentError, match="has no '2.bias'"):
        load_policy(_agent(tmp_path, missing, DESC))
    extra = {**sd, "3.running_mean": torch.zeros(256)}
    with pytest.raises(torch_agent.TorchAgentError, match=r"no place for: \['3.running_mean'\]"):
        load_policy(_agent(tmp_path, extra, DESC))
    with pytest.raises(torch_agent.TorchAgentError, match="input width 20 is not"):
        load_policy(_agent(tmp_path, sd, {**DESC, "layers": [20, 256, 256, 5]}))
    with pytest.raises(torch_agent.TorchAgentError, match="features"):
        load_policy(_agent(tmp_path, sd, {**DESC, "features": ["x", "y", "heading"]}))
    with pytest.raises(torch_agent.TorchAgentError, match="activation 'swish'"):
        load_policy(_agent(tmp_path, sd, {**DESC, "activation": "swish"}))
    with pytest.raises(torch_agent.TorchAgentError, match="unknown keys"):
        load_policy(_agent(tmp_path, sd, {**DESC, "widths": [1]}))
    (tmp_path / "lone.pt").write_bytes((CROP / "dqn_nat.pth").read_bytes())
    with pytest.raises(torch_agent.TorchAgentError, match="needs its description"):
        load_policy(f"torch:{tmp_path / 'lone.pt'}")


def test_a_logits_agent_of_other_widths_and_activation_is_exact(tmp_path):
    """Any described MLP: 20 inputs (jaxguard's features, no presence), three tanh layers,
    logits; under a prefix that is found by itself."""
    gen = torch.Generator().manual_seed(3)
    layers = [20, 64, 32, 16, 5]
    net = torch.nn.Sequential(*[m for i in range(4) for m in
                                ([torch.nn.Linear(layers[i], layers[i + 1])]
                                 + ([torch.nn.Tanh()] if i < 3 else []))])
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(0.3 * torch.randn(p.shape, generator=gen))
    sd = {f"pi.{k}": v for k, v in net.state_dict().items()}
    spec = _agent(tmp_path, sd, {"layers": layers, "activation": "Tanh", "output": "logits"})
    pol = load_policy(spec)
    obs = np.random.default_rng(0).uniform(-1, 1, (32, 5, 4)).astype(np.float32)
    with torch.no_grad():
        ref = net(torch.as_tensor(obs.reshape(32, -1))).numpy()
    np.testing.assert_allclose(np.asarray(pol.logits(jnp.asarray(obs))), ref, atol=1e-5)
    assert pol.config["logits_are"] == "logits" and pol.z_dim == 64 + 32 + 16


def test_the_agent_runs_through_the_studies(tmp_path, capsys):
    """The sweep names it by its weights and description together and drives it; a changed
    description is another policy."""
    from helpers import SMALL_CHUNK

    from experiments import sweep as sweep_cli

    shutil.copy(CROP / "dqn_nat.pth", tmp_path / "a.pt")
    shutil.copy(CROP / "dqn_nat.json", tmp_path / "a.json")
    argv = ["--policy", f"torch:{tmp_path / 'a.pt'}", "--episodes", "3", "--clean-episodes",
            "6", "--train-samples", "6", "--calibration-episodes", "10", "--eps", "0,1",
            "--attacks", "speed", "--slots", "3", "--detectors", "KNN", "--detect-eps", "1",
            "--guard-detectors", "OCSVM", "--calibrations", "per_episode", "--guard-alphas",
            "0.1", "--no-progress", *SMALL_CHUNK, "--out", str(tmp_path / "sw")]
    assert sweep_cli.main(argv) == 0
    res = files.load_results(tmp_path / "sw" / "results.json")
    assert res["crash_rate"][0]["episodes"] == 6
    sha = policy.policy_sha256(f"torch:{tmp_path / 'a.pt'}")
    assert json.loads((tmp_path / "sw" / "config.json").read_text())["policy_sha256"] == sha
    d = json.loads((tmp_path / "a.json").read_text())
    (tmp_path / "a.json").write_text(json.dumps({**d, "source": "edited"}))
    assert policy.policy_sha256(f"torch:{tmp_path / 'a.pt'}") != sha
    # evaluate drives the swept agent on the sweep's clean scenes: the same crashes and speed
    from experiments import evaluate as evaluate_cli

    assert evaluate_cli.main(["--policy", f"torch:{tmp_path / 'a.pt'}", "--backend", "envpool",
                              "--episodes", "6", "--slots", "3",
                              "--out", str(tmp_path / "ev.json")]) == 0
    ev = json.loads((tmp_path / "ev.json").read_text())
    clean = res["crash_rate"][0]
    assert ev["crashes"] == clean["crashes"] and ev["episodes"] == 6
    assert abs(ev["mean_speed"] - clean["mean_speed"]) < 1e-6
