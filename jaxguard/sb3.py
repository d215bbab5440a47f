"""Stable-Baselines3 agents as jaxguard policies, read without unpickling anything that can run code.

An SB3 model zip holds ``data`` (JSON), ``policy.pth`` (the policy's ``state_dict``, written by
``torch.save``) and more. In ``data`` SB3 stores what JSON cannot hold (spaces, schedules, the
policy class, sometimes ``policy_kwargs``) as base64 cloudpickles under ``":serialized:"``,
beside the readable attributes it could turn into JSON or strings. This module never decodes a
``":serialized:"`` entry: it reads the readable attributes (the observation space's shape, the
action space's ``n``, the policy class's module and name, ``net_arch`` and ``activation_fn``),
and the weights with ``torch.load(..., weights_only=True)``, which refuses any pickled object
that is not a tensor. The weights fix the layers' widths; the activation comes from
``policy_kwargs`` or the class's default.

Supported (refused by name otherwise): SB3 2.x zips (2.0 to 2.9; the layout of ``data`` and
``policy.pth`` has been stable since 2.0) of

* ``ActorCriticPolicy`` (PPO's and A2C's ``"MlpPolicy"``): the actor is
  ``mlp_extractor.policy_net`` then ``action_net``; the hidden state z is every latent layer
  of ``policy_net``, concatenated; the critic (``mlp_extractor.value_net``, ``value_net``) is
  kept;
* ``DQNPolicy`` (DQN's ``"MlpPolicy"``): the actor is ``q_net.q_net``, its Q-values serve as the
  logits (the greedy action is their argmax, as SB3's ``predict(deterministic=True)``); z is
  every hidden layer of the Q-network; no critic.

The observation must be the one the agent is declared to be trained for (an SB3 zip does not
say which highway-env config made it): by default jaxguard's, a Box of shape (5, 4)
(Kinematics x, y, vx, vy of five vehicles, ``jaxguard.envs.HIGHWAY_CONFIG``), else the
Kinematics observation of the env config given to :func:`load` (``--env-config`` on the
command line), flattened as SB3's ``FlattenExtractor`` does; and a Discrete(5) action space
(DiscreteMetaAction). Torch (``pip install -e ".[sb3]"``) is needed
to read the weights; nothing here imports SB3 itself.
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from jaxguard import envs, files

PREFIX = "sb3:"
INSTALL = 'pip install -e ".[sb3]"'
SUPPORTED_VERSIONS = (2,)  # major versions
# (module, class) -> kind; SB3's "MlpPolicy" names resolve to these two classes
SUPPORTED = {("stable_baselines3.common.policies", "ActorCriticPolicy"): "actor_critic",
             ("stable_baselines3.dqn.policies", "DQNPolicy"): "q_network"}
# torch.nn activation classes -> jaxguard.policy.ACTIVATIONS names
ACTIVATIONS = {"Tanh": "tanh", "ReLU": "relu", "ELU": "elu", "LeakyReLU": "leaky_relu",
               "SiLU": "silu", "GELU": "gelu", "Sigmoid": "sigmoid"}
DEFAULT_ACTIVATION = {"actor_critic": "tanh", "q_network": "relu"}


class SB3Error(ValueError):
    """A zip jaxguard cannot import (the message says what and why); raised before any
    weight is used."""


def is_sb3(spec) -> bool:
    return isinstance(spec, str) and spec.startswith(PREFIX)


def zip_path(spec: str) -> Path:
    """``"sb3:path/to/model.zip"`` -> the zip's path."""
    if not is_sb3(spec) or not spec[len(PREFIX):]:
        raise SB3Error(f"an SB3 policy is named sb3:PATH.zip, got {spec!r}")
    return Path(spec[len(PREFIX):])


def _class_name(entry: dict) -> tuple[str | None, str | None]:
    """The module and name of a class SB3 stored (its readable attributes only)."""
    module = entry.get("__module__")
    init = str(entry.get("__init__", ""))
    m = re.match(r"<function (\w+)\.__init__", init)
    return module, m.group(1) if m else None


def _shape(entry: Any) -> tuple[int, ...] | None:
    v = entry.get("_shape") if isinstance(entry, dict) else None
    if isinstance(v, str):
        v = json.loads(v.replace("(", "[").replace(")", "]").replace(",]", "]"))
    return None if v is None else tuple(int(x) for x in v)


def read_zip(path) -> dict[str, Any]:
    """What the importer reads from an SB3 zip: ``{"version", "policy_class", "kind",
    "obs_shape", "num_actions", "policy_kwargs", "state_dict"}`` (the state dict as NumPy
    arrays). Raises :class:`SB3Error` naming what is unsupported."""
    path = Path(path)
    if not path.is_file():
        raise SB3Error(f"SB3 model {str(path)!r} not found")
    try:
        z = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise SB3Error(f"{str(path)!r} is not a zip file (an SB3 model.zip)") from None
    with z:
        names = set(z.namelist())
        for need in ("data", "policy.pth"):
            if need not in names:
                raise SB3Error(f"{str(path)!r} has no {need!r}: not an SB3 model zip")
        version = (z.read("_stable_baselines3_version").decode().strip()
                   if "_stable_baselines3_version" in names else "unknown")
        try:
            data = json.loads(z.read("data"))
        except (ValueError, UnicodeDecodeError) as e:
            raise SB3Error(f"{str(path)!r}: its data is not JSON ({e})") from None
        weights = z.read("policy.pth")
    major = version.split(".")[0]
    if not major.isdigit() or int(major) not in SUPPORTED_VERSIONS:
        raise SB3Error(f"{str(path)!r} was saved by Stable-Baselines3 {version}; supported: "
                       f"{', '.join(f'{v}.x' for v in SUPPORTED_VERSIONS)}")
    module, name = _class_name(data.get("policy_class") or {})
    kind = SUPPORTED.get((module, name))
    if kind is None:
        raise SB3Error(f"{str(path)!r} holds a {name or 'unknown'} policy (module "
                       f"{module or 'unknown'}); supported: "
                       f"{', '.join(f'{n} ({m})' for m, n in SUPPORTED)}, the MlpPolicy of "
                       "PPO, A2C and DQN")
    obs_shape = _shape(data.get("observation_space"))
    act = data.get("action_space") or {}
    if "Discrete'" not in str(act.get(":type:", "")) or "n" not in act:
        raise SB3Error(f"{str(path)!r}: the action space is {act.get(':type:', 'unknown')}; "
                       "jaxguard attacks discrete actions (DiscreteMetaAction)")
    kwargs = data.get("policy_kwargs") or {}
    return {"version": version, "policy_class": name, "kind": kind, "obs_shape": obs_shape,
            "num_actions": int(act["n"]),
            "policy_kwargs": {k: v for k, v in kwargs.items() if not k.startswith(":")},
            "state_dict": _load_weights(weights, path)}


def _load_weights(blob: bytes, path: Path) -> dict[str, np.ndarray]:
    try:
        import torch
    except ImportError:
        raise SB3Error(f"reading an SB3 zip needs torch, an optional extra: {INSTALL}"
                       ) from None
    try:  # weights_only: tensors and plain containers only; any other object is refused
        sd = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 (torch raises UnpicklingError, RuntimeError, ...)
        raise SB3Error(f"{str(path)!r}: policy.pth is not a plain state dict of tensors, "
                       f"refused without running it ({type(e).__name__}: "
                       f"{str(e).splitlines()[0][:200]})") from None
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise SB3Error(f"{str(path)!r}: policy.pth is not a state dict of tensors")
    return {k: v.detach().cpu().numpy().astype(np.float32) for k, v in sd.items()}


def _linears(sd: dict[str, np.ndarray], prefix: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """The Linear layers of a ``torch.nn.Sequential`` at ``prefix`` in order: (W, b)."""
    idx = sorted({int(m.group(1)) for k in sd
                  if (m := re.fullmatch(re.escape(prefix) + r"\.(\d+)\.weight", k))})
    return [(sd[f"{prefix}.{i}.weight"], sd[f"{prefix}.{i}.bias"]) for i in idx]


def _dense(w: np.ndarray, b: np.ndarray) -> dict[str, np.ndarray]:
    return {"kernel": np.ascontiguousarray(w.T), "bias": b}  # torch y = x Wᵀ + b


def _activation(info: dict) -> str:
    fn = info["policy_kwargs"].get("activation_fn")
    if fn is None:
        return DEFAULT_ACTIVATION[info["kind"]]
    m = re.search(r"\.(\w+)'>$", str(fn))
    name = m.group(1) if m else str(fn)
    if name not in ACTIVATIONS:
        raise SB3Error(f"activation {name} is not supported; supported: "
                       f"{', '.join(ACTIVATIONS)}")
    return ACTIVATIONS[name]


def convert(info: dict, *, source: str = "",
            obs_shape: tuple[int, int] = envs.OBS_SHAPE) -> tuple[dict, dict]:
    """``(params, config)`` of a jaxguard policy from :func:`read_zip`'s output; ``obs_shape``:
    the observation the agent is declared to take."""
    sd = info["state_dict"]
    if info["obs_shape"] != tuple(obs_shape):
        default = tuple(obs_shape) == envs.OBS_SHAPE
        raise SB3Error(
            f"{source}: the agent observes shape {info['obs_shape']}, its declared env gives "
            f"{tuple(obs_shape)}"
            + (" (jaxguard's: Kinematics x, y, vx, vy of 5 vehicles, normalised, relative, "
               "jaxguard.envs.HIGHWAY_CONFIG): pass --env-config with the observation it was "
               "trained on" if default else ""))
    if info["num_actions"] != envs.NUM_ACTIONS:
        raise SB3Error(f"{source}: the agent has {info['num_actions']} actions, jaxguard's "
                       f"DiscreteMetaAction has {envs.NUM_ACTIONS}")
    if info["kind"] == "actor_critic":
        latent = _linears(sd, "mlp_extractor.policy_net")
        head = [(sd["action_net.weight"], sd["action_net.bias"])]
        value = _linears(sd, "mlp_extractor.value_net")
        value_head = (sd["value_net.weight"], sd["value_net.bias"])
    else:
        q = _linears(sd, "q_net.q_net")
        latent, head, value = q[:-1], q[-1:], None
    if not latent:
        raise SB3Error(f"{source}: the policy network has no hidden layer, so no hidden state "
                       "for a detector to watch")
    if latent[0][0].shape[1] != int(np.prod(obs_shape)):
        raise SB3Error(f"{source}: the first layer takes {latent[0][0].shape[1]} inputs, not "
                       f"the flattened observation's {int(np.prod(obs_shape))}")
    actor = {f"dense{i + 1}": _dense(w, b) for i, (w, b) in enumerate(latent)}
    actor["logits"] = _dense(*head[0])
    params = {"actor": actor}
    config = {"layers": [int(w.shape[0]) for w, _ in latent],
              "activation": _activation(info), "num_actions": info["num_actions"],
              "critic_layers": None if value is None else [int(w.shape[0]) for w, _ in value],
              "logits_are": "q_values" if info["kind"] == "q_network" else "logits"}
    if value is not None:
        params["critic"] = {f"Dense_{i}": _dense(w, b)
                            for i, (w, b) in enumerate([*value, value_head])}
    return params, config


def load(spec: str, env_config: dict | None = None) -> tuple[dict, dict]:
    """``(params, config)`` of the SB3 zip ``spec`` (``"sb3:path.zip"``), for
    :func:`jaxguard.policy.load_policy` to check and wrap. ``env_config``: the ``{"id",
    "config"}`` it was trained on, recorded in its config (an SB3 zip does not hold it;
    default: jaxguard's)."""
    path = zip_path(spec)
    info = read_zip(path)
    env = env_config if env_config is not None else envs.env_config()
    params, arch = convert(info, source=str(path),
                           obs_shape=envs.obs_shape(env["config"]["observation"]))
    config = {**arch, "env": env,
              "source": {"kind": "sb3", "file": path.name, "sha256": files.sha256(path),
                         "sb3_version": info["version"], "policy_class": info["policy_class"]}}
    return params, config
