"""PyTorch agents from papers as jaxguard policies: ``--policy torch:PATH.pt``.

Papers on attacking and certifying highway agents publish their networks as a PyTorch
``state_dict`` saved with ``torch.save`` (CROP's ``radial_rl-cleanrl`` DQNs, for one: a
25-256-256-5 ReLU Q-network on highway-fast-v0). A state dict holds the weights and nothing of
what they mean, so the agent comes with a small description beside it, ``PATH.json``::

    {"layers": [25, 256, 256, 5],       # widths: input, every hidden layer, output
     "activation": "relu",              # of the hidden layers (torch names work too: "ReLU")
     "output": "q_values",              # or "logits": the greedy action is their argmax
     "features": ["presence", "x", "y", "vx", "vy"],   # the Kinematics features it reads
     "env_id": "highway-fast-v0",       # the scenario it was trained in (default: the paper's)
     "env_config": {},                  # config keys it was trained with beyond the env's
                                        # defaults and the observation (default: none)
     "prefix": "network",               # the nn.Sequential's key prefix in the state dict
                                        # (default: found, if the dict holds one Sequential)
     "source": "where it comes from"}   # free text, kept in the results

The weights are read with ``torch.load(weights_only=True)``, which refuses any pickled object
that is not a tensor (a payload that would run code is refused unread), and checked against
the description layer by layer: a missing, extra or misshapen tensor is refused by its key.
The network is an MLP of ``torch.nn.Linear`` layers with the activation between them (a
``Sequential`` of Linear, activation, Linear, ...); its hidden layers are the hidden state z
the detectors watch, and the rest of jaxguard runs it as its own (``jaxguard.policy.Actor``).

Observations: jaxguard's are the Kinematics rows (x, y, vx, vy) of five vehicles, normalised
and relative (``jaxguard.envs.HIGHWAY_CONFIG``). ``features`` may be exactly those, or those
after highway-env's default ``presence`` flag, which jaxguard then puts back from the rows
(``jaxguard.policy.with_presence``: 1 on every row the observation fills, as highway-env
writes it); any other feature list is refused by name, as is an input width that is not
vehicles × features. Torch (``pip install -e ".[torch]"``) is needed only to read the weights.
"""

from __future__ import annotations

import io
import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from jaxguard import envs, files
from jaxguard.sb3 import ACTIVATIONS as TORCH_ACTIVATIONS
from jaxguard.sb3 import _dense

PREFIX = "torch:"
INSTALL = 'pip install -e ".[torch]"'
FEATURES = ("x", "y", "vx", "vy")  # jaxguard's observation's (threats.FEATURES)
OUTPUTS = ("q_values", "logits")
KEYS = ("layers", "activation", "output", "features", "env_id", "env_config", "prefix",
        "source")


class TorchAgentError(ValueError):
    """A PyTorch agent jaxguard cannot import (the message says what and why); raised before
    any weight is used."""


def is_torch(spec) -> bool:
    return isinstance(spec, str) and spec.startswith(PREFIX)


def paths(spec: str) -> tuple[Path, Path]:
    """``"torch:path/agent.pt"`` -> (the weights, the description ``path/agent.json``)."""
    if not is_torch(spec) or not spec[len(PREFIX):]:
        raise TorchAgentError(f"a PyTorch agent is named torch:PATH.pt (its description "
                              f"beside it as PATH.json), got {spec!r}")
    pt = Path(spec[len(PREFIX):])
    return pt, pt.with_suffix(".json")


def read_description(path: Path) -> dict[str, Any]:
    """The description at ``path``, checked: every key known, every value of its kind."""
    if not path.is_file():
        raise TorchAgentError(
            f"a PyTorch agent needs its description {str(path)!r} beside the weights: a JSON "
            'object such as {"layers": [25, 256, 256, 5], "activation": "relu", "output": '
            '"q_values", "features": ["presence", "x", "y", "vx", "vy"]} (jaxguard/'
            "torch_agent.py)")
    try:
        d = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise TorchAgentError(f"description {str(path)!r} is not valid JSON: {e}") from None
    if not isinstance(d, dict):
        raise TorchAgentError(f"description {str(path)!r} must be a JSON object")
    unknown = sorted(set(d) - set(KEYS))
    if unknown:
        raise TorchAgentError(f"description {str(path)!r}: unknown keys {unknown}; known: "
                              f"{', '.join(KEYS)}")
    for need in ("layers", "activation", "output"):
        if need not in d:
            raise TorchAgentError(f"description {str(path)!r} has no {need!r}")
    layers = d["layers"]
    if (not isinstance(layers, list) or len(layers) < 3
            or not all(isinstance(w, int) and not isinstance(w, bool) and w >= 1
                       for w in layers)):
        raise TorchAgentError(f"description {str(path)!r}: layers must be the widths [input, "
                              f"hidden..., output] (at least one hidden layer, each >= 1), "
                              f"got {layers!r}")
    act = str(d["activation"])
    names = {**{k.lower(): v for k, v in TORCH_ACTIVATIONS.items()},
             **{v: v for v in TORCH_ACTIVATIONS.values()}}
    if act.lower() not in names and act not in names:
        raise TorchAgentError(f"description {str(path)!r}: activation {act!r} is not "
                              f"supported; supported: {', '.join(TORCH_ACTIVATIONS.values())} "
                              f"(or torch's {', '.join(TORCH_ACTIVATIONS)})")
    if d["output"] not in OUTPUTS:
        raise TorchAgentError(f"description {str(path)!r}: output must be one of "
                              f"{', '.join(OUTPUTS)}, got {d['output']!r}")
    feats = tuple(d.get("features", FEATURES))
    if feats not in (FEATURES, ("presence", *FEATURES)):
        raise TorchAgentError(
            f"description {str(path)!r}: features {list(feats)}: jaxguard's agents read "
            f"{list(FEATURES)}, optionally after highway-env's 'presence' flag")
    if not isinstance(d.get("env_config", {}), dict):
        raise TorchAgentError(f"description {str(path)!r}: env_config must be a JSON object")
    return {**d, "activation": names.get(act.lower(), names.get(act)), "features": list(feats)}


def read_weights(path: Path) -> dict[str, np.ndarray]:
    """The state dict at ``path`` as NumPy arrays; a pickle that is not plain tensors is
    refused without running it."""
    if not path.is_file():
        raise TorchAgentError(f"PyTorch weights {str(path)!r} not found")
    try:
        import torch
    except ImportError:
        raise TorchAgentError(f"reading PyTorch weights needs torch, an optional extra: "
                              f"{INSTALL}") from None
    try:  # weights_only: tensors and plain containers only; any other object is refused
        sd = torch.load(io.BytesIO(path.read_bytes()), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 (torch raises UnpicklingError, RuntimeError, ...)
        raise TorchAgentError(
            f"{str(path)!r} is not a plain state dict of tensors, refused without running it "
            f"({type(e).__name__}: {str(e).splitlines()[0][:200]})") from None
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]  # the common {"state_dict": ..., "epoch": ...} wrapping
    if not isinstance(sd, dict) or not sd or not all(isinstance(v, torch.Tensor)
                                                     for v in sd.values()):
        raise TorchAgentError(f"{str(path)!r} is not a state dict of tensors (torch.save("
                              "model.state_dict()))")
    return {str(k): v.detach().cpu().numpy().astype(np.float32) for k, v in sd.items()}


def _prefix(sd: dict[str, np.ndarray], given: str | None, source: str) -> str:
    if given is not None:
        return str(given)
    found = sorted({m.group(1) for k in sd
                    if (m := re.fullmatch(r"(.*?)\.?\d+\.weight", k))})
    if len(found) != 1:
        raise TorchAgentError(f"{source}: the state dict holds layers under prefixes "
                              f"{found or 'none'}: name the network's with \"prefix\"")
    return found[0]


def convert(sd: dict[str, np.ndarray], desc: dict[str, Any], *,
            source: str = "") -> tuple[dict, dict]:
    """``(params, config)`` of a jaxguard policy from a state dict and its description;
    :class:`TorchAgentError` naming the first tensor that does not fit."""
    prefix = _prefix(sd, desc.get("prefix"), source)
    dot = f"{prefix}." if prefix else ""
    idx = sorted({int(m.group(1)) for k in sd
                  if (m := re.fullmatch(re.escape(dot) + r"(\d+)\.weight", k))})
    layers = desc["layers"]
    if len(idx) != len(layers) - 1:
        raise TorchAgentError(
            f"{source}: the description has {len(layers) - 1} Linear layers ({layers}), the "
            f"state dict {len(idx)} under prefix {prefix!r}: "
            + ", ".join(f"{dot}{i}.weight {tuple(sd[f'{dot}{i}.weight'].shape)}" for i in idx))
    want = {}
    for n, i in enumerate(idx):
        want[f"{dot}{i}.weight"] = (layers[n + 1], layers[n])
        want[f"{dot}{i}.bias"] = (layers[n + 1],)
    for key, shape in want.items():
        if key not in sd:
            raise TorchAgentError(f"{source}: the state dict has no {key!r} (the description's "
                                  f"Linear layer of shape {shape})")
        if tuple(sd[key].shape) != shape:
            raise TorchAgentError(f"{source}: {key!r} has shape {tuple(sd[key].shape)}, the "
                                  f"description's layers {layers} give {shape}")
    extra = sorted(k for k in sd if k.startswith(dot) and k not in want) if prefix else sorted(
        k for k in sd if k not in want)
    if extra:
        raise TorchAgentError(f"{source}: the state dict holds tensors the described MLP has "
                              f"no place for: {extra[:6]}{' ...' if len(extra) > 6 else ''}")
    if layers[-1] != envs.NUM_ACTIONS:
        raise TorchAgentError(f"{source}: the network has {layers[-1]} outputs, jaxguard's "
                              f"DiscreteMetaAction has {envs.NUM_ACTIONS} actions")
    lin = [(sd[f"{dot}{i}.weight"], sd[f"{dot}{i}.bias"]) for i in idx]
    actor = {f"dense{n + 1}": _dense(w, b) for n, (w, b) in enumerate(lin[:-1])}
    actor["logits"] = _dense(*lin[-1])
    config = {"layers": list(layers[1:-1]), "activation": desc["activation"],
              "num_actions": layers[-1], "critic_layers": None,
              "logits_are": desc["output"],
              "input_presence": desc["features"][0] == "presence"}
    return {"actor": actor}, config


def trained_for(desc: dict[str, Any]) -> dict[str, Any]:
    """The ``{"id", "config"}`` a described agent was trained in: its env id with its
    config keys and jaxguard's observation (the features it reads, less presence)."""
    env_id = desc.get("env_id") or envs.ENV_ID
    if env_id == envs.ENV_ID and not desc.get("env_config"):
        return envs.env_config()
    config = {**desc.get("env_config", {}),
              "observation": dict(envs.HIGHWAY_CONFIG["observation"]),
              "action": dict(envs.HIGHWAY_CONFIG["action"])}
    return {"id": env_id, "config": config}


def load(spec: str) -> tuple[dict, dict]:
    """``(params, config)`` of the described PyTorch agent ``spec`` (``"torch:PATH.pt"``),
    for :func:`jaxguard.policy.load_policy` to check and wrap."""
    pt, desc_path = paths(spec)
    desc = read_description(desc_path)
    sd = read_weights(pt)
    env = trained_for(desc)
    obs = envs.obs_shape(env["config"]["observation"])
    width = obs[0] * (obs[1] + (desc["features"][0] == "presence"))
    if desc["layers"][0] != width:
        raise TorchAgentError(
            f"{desc_path}: the input width {desc['layers'][0]} is not the observation's "
            f"{obs[0]} vehicles × {len(desc['features'])} features ({desc['features']}) = "
            f"{width}")
    params, arch = convert(sd, desc, source=str(pt))
    config = {**arch, "env": env,
              "source": {"kind": "torch", "file": pt.name, "sha256": files.sha256(pt),
                         "description_sha256": files.sha256(desc_path),
                         "citation": str(desc.get("source", ""))}}
    return params, config
