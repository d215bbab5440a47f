"""The driving agent's networks, its checkpoint format and the ``Policy`` handle.

The actor is the paper's MLP: two hidden layers of 256 tanh units whose post-activation outputs
are the hidden states z1 and z2 that the detectors watch; the critic is a separate MLP of the
same shape. A checkpoint is two files side by side: ``NAME.msgpack`` (flax serialization bytes of
the parameters, never a pickle) and ``NAME.json`` (the config that built them).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import flax.linen as nn
import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import envs, files

FORMAT = "jaxguard-policy/1"
SHIPPED_POLICY = Path(__file__).parent / "assets" / "policy.msgpack"
# the robust policy (SA-PPO, experiments/train_robust.sh), shipped beside it
ROBUST_POLICY = Path(__file__).parent / "assets" / "robust.msgpack"
NAMED = {None: SHIPPED_POLICY, "shipped": SHIPPED_POLICY, "robust": ROBUST_POLICY}
OBS_DIM = envs.OBS_SHAPE[0] * envs.OBS_SHAPE[1]  # the paper's observation, flattened


# the latent layers' activations a checkpoint may name (SB3's Tanh and ReLU among them)
ACTIVATIONS = {"tanh": nn.tanh, "relu": nn.relu, "elu": nn.elu, "leaky_relu": nn.leaky_relu,
               "silu": nn.silu, "gelu": partial(nn.gelu, approximate=False),  # torch's GELU
               "sigmoid": nn.sigmoid}


def with_presence(x: jax.Array, rows: int) -> jax.Array:
    """Flattened observations (..., rows·F) -> (..., rows·(F + 1)) with highway-env's
    ``presence`` feature put back in front of each row: 1 for the ego row and for every row
    the observation fills, 0 for the all-zero rows it pads with (highway-env's
    KinematicObservation fills absent vehicles with zeros; a real vehicle never sits at
    exactly the ego's position and speed). A network trained on the default Kinematics
    features (presence, x, y, vx, vy) then reads jaxguard's (x, y, vx, vy). The flag carries
    no gradient: the attacker moves the features, and a padded row it moves off zero becomes
    a vehicle, as a sensor that reports one."""
    rows_ = x.reshape(*x.shape[:-1], rows, x.shape[-1] // rows)
    present = jnp.any(rows_ != 0, axis=-1).at[..., 0].set(True)
    flag = jax.lax.stop_gradient(present.astype(x.dtype))[..., None]
    out = jnp.concatenate([flag, rows_], axis=-1)
    return out.reshape(*x.shape[:-1], rows * (rows_.shape[-1] + 1))


class Actor(nn.Module):
    """obs (..., 20) -> (logits (..., A), z (..., sum(layers))): z is every latent layer's
    post-activation output, concatenated (the paper's z1 ‖ z2 for its two layers of 256).
    ``presence_rows`` > 0: the network reads highway-env's presence flag too
    (:func:`with_presence` over that many rows), as an imported agent may."""

    layers: tuple[int, ...] = (256, 256)
    activation: str = "tanh"
    num_actions: int = envs.NUM_ACTIONS
    presence_rows: int = 0

    @nn.compact
    def __call__(self, x):
        init = nn.initializers.orthogonal
        act = ACTIVATIONS[self.activation]
        if self.presence_rows:
            x = with_presence(x, self.presence_rows)
        h, zs = x, []
        for i, width in enumerate(self.layers):
            h = act(nn.Dense(width, kernel_init=init(np.sqrt(2)), name=f"dense{i + 1}")(h))
            zs.append(h)
        # A small last layer keeps the initial policy near uniform (PureJaxRL, CleanRL).
        logits = nn.Dense(self.num_actions, kernel_init=init(0.01), name="logits")(h)
        return logits, jnp.concatenate(zs, axis=-1)


class Critic(nn.Module):
    """obs (..., 20) -> value (...)."""

    layers: tuple[int, ...] = (256, 256)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, x):
        init = nn.initializers.orthogonal
        h = x
        for width in self.layers:
            h = ACTIVATIONS[self.activation](nn.Dense(width, kernel_init=init(np.sqrt(2)))(h))
        return nn.Dense(1, kernel_init=init(1.0))(h)[..., 0]


def flatten_obs(obs: jax.Array) -> jax.Array:
    """obs (..., V, F) -> (..., V·F): (..., 5, 4) -> (..., 20) for the paper's observation."""
    return obs.reshape(*obs.shape[:-2], obs.shape[-2] * obs.shape[-1])


def config_obs_shape(config: dict[str, Any]) -> tuple[int, int]:
    """The observation shape a checkpoint config's env gives (the paper's (5, 4) if it
    names none)."""
    env = config.get("env") or envs.env_config()
    return envs.obs_shape(env["config"]["observation"])


def init_params(key: jax.Array, hidden: int = 256) -> dict[str, Any]:
    """Fresh ``{"actor": ..., "critic": ...}`` parameters of the paper's networks (two layers
    of ``hidden`` tanh units each)."""
    return init_params_for(key, {"hidden": hidden})


def architecture(config: dict[str, Any]) -> dict[str, Any]:
    """The networks a checkpoint config describes: ``layers`` (the actor's latent widths;
    default two of ``hidden``), ``activation`` (default tanh), ``num_actions``, and
    ``critic_layers`` (None: no critic, e.g. an imported Q-network)."""
    hidden = int(config.get("hidden", 256))
    layers = tuple(int(w) for w in config.get("layers", (hidden, hidden)))
    activation = config.get("activation", "tanh")
    if not layers or min(layers) < 1:
        raise ValueError(f"layers must be one or more widths >= 1, got {list(layers)}")
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, got "
                         f"{activation!r}")
    critic = config.get("critic_layers", layers)
    return {"layers": layers, "activation": activation,
            "num_actions": int(config.get("num_actions", envs.NUM_ACTIONS)),
            "critic_layers": None if critic is None else tuple(int(w) for w in critic),
            "presence_rows": config_obs_shape(config)[0] if config.get("input_presence") else 0}


def init_params_for(key: jax.Array, config: dict[str, Any]) -> dict[str, Any]:
    """Fresh parameters of the networks ``config`` describes (:func:`architecture`)."""
    arch = architecture(config)
    k_actor, k_critic = jax.random.split(key)
    dummy = jnp.zeros((1, int(np.prod(config_obs_shape(config)))), jnp.float32)
    out = {"actor": Actor(arch["layers"], arch["activation"], arch["num_actions"],
                          arch["presence_rows"]).init(k_actor, dummy)["params"]}
    if arch["critic_layers"] is not None:
        out["critic"] = Critic(arch["critic_layers"], arch["activation"]).init(
            k_critic, dummy)["params"]
    return out


def _check_obs(obs, want: tuple[int, int] = envs.OBS_SHAPE) -> None:
    shape = tuple(obs.shape)
    if len(shape) < 2 or shape[-2:] != tuple(want):
        raise ValueError(
            f"observation must have shape (..., {want[0]}, {want[1]}), got {shape}"
        )


# eq=False: hashed by identity, so ``policy.logits`` can be a static argument of ``jit``
# (the attacks compile once per policy object and shape).
@dataclass(frozen=True, eq=False)
class Policy:
    """A trained actor(-critic) with the paper's views of it.

    ``logits``, ``act``, ``hidden`` and ``value`` are JAX-traceable: they can sit inside ``jit``,
    ``grad`` and ``vmap`` (an attack differentiates through ``logits``).
    """

    params: dict[str, Any]
    config: dict[str, Any] = field(default_factory=dict)

    @property
    def hidden_size(self) -> int:
        """The width of PPO's layers (its training config's ``hidden``)."""
        return int(self.config.get("hidden", 256))

    @property
    def actor(self) -> Actor:
        """The actor network (flax module) the parameters ``params["actor"]`` belong to."""
        arch = architecture(self.config)
        return Actor(arch["layers"], arch["activation"], arch["num_actions"],
                     arch["presence_rows"])

    @property
    def z_dim(self) -> int:
        """The width of the hidden state z (every latent layer, concatenated)."""
        return int(sum(self.actor.layers))

    @property
    def env_config(self) -> dict[str, Any]:
        """``{"id": env_id, "config": highway-env config}`` of the env it was trained on."""
        return self.config.get("env", envs.env_config())

    @property
    def obs_shape(self) -> tuple[int, int]:
        """The observation (vehicles, features) it takes: (5, 4) for the paper's."""
        return config_obs_shape(self.config)

    def scenario(self, env_id: str | None = None,
                 overrides: dict[str, Any] | None = None) -> envs.Scenario:
        """The scenario ``env_id`` (default: its own) as this policy must see it
        (:func:`jaxguard.envs.scenario`: its observation, checked)."""
        return envs.scenario(env_id, overrides, self.env_config)

    def _actor(self, obs):
        _check_obs(obs, self.obs_shape)
        x = flatten_obs(jnp.asarray(obs, jnp.float32))
        return self.actor.apply({"params": self.params["actor"]}, x)

    def logits(self, obs: jax.Array) -> jax.Array:
        """obs (..., 5, 4) -> action logits (..., 5)."""
        return self._actor(obs)[0]

    def act(self, obs: jax.Array) -> jax.Array:
        """obs (..., 5, 4) -> greedy action ids (...,) int32."""
        return jnp.argmax(self.logits(obs), axis=-1).astype(jnp.int32)

    def hidden(self, obs: jax.Array) -> jax.Array:
        """obs (..., 5, 4) -> z = z1 ‖ z2 (..., z_dim), the latent layers' activations."""
        return self._actor(obs)[1]

    def value(self, obs: jax.Array) -> jax.Array:
        """obs (..., 5, 4) -> critic value (...)."""
        _check_obs(obs, self.obs_shape)
        if "critic" not in self.params:
            raise ValueError("this policy has no critic (an imported Q-network)")
        x = flatten_obs(jnp.asarray(obs, jnp.float32))
        arch = architecture(self.config)
        return Critic(arch["critic_layers"], arch["activation"]).apply(
            {"params": self.params["critic"]}, x)


# --------------------------------------------------------------------------- checkpoints


def _paths(path: str | os.PathLike) -> tuple[Path, Path]:
    p = Path(path)
    if p.suffix == ".json":
        p = p.with_suffix(".msgpack")
    elif p.suffix != ".msgpack":
        p = p.with_name(p.name + ".msgpack")
    return p, p.with_suffix(".json")


def save_policy(path: str | os.PathLike, params: dict[str, Any], config: dict[str, Any]) -> Path:
    """Write ``path`` (.msgpack, parameters) and its .json config atomically; return the
    .msgpack path."""
    bin_path, json_path = _paths(path)
    bin_path.parent.mkdir(parents=True, exist_ok=True)
    config = {"format": FORMAT, "hidden": 256, "env": envs.env_config(), **config}
    params = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32), params)
    files.atomic_write(bin_path, flax.serialization.to_bytes(params))
    files.atomic_write(json_path, json.dumps(config, indent=2, sort_keys=True) + "\n")
    return bin_path


def load_policy(path: str | os.PathLike | None = None,
                env: dict[str, Any] | None = None) -> Policy:
    """Load a policy: None or ``"shipped"`` (the shipped policy), ``"robust"`` (the shipped
    robust policy, SA-PPO: ``experiments/train_robust.sh``), a jaxguard checkpoint
    (``NAME.msgpack`` + ``NAME.json``), or ``"sb3:PATH.zip"`` (a Stable-Baselines3 agent,
    :mod:`jaxguard.sb3`). Raises a clear error when the files are missing, unreadable, or hold
    parameters of the wrong structure. ``env``: the ``{"id", "config"}`` an SB3 agent was
    trained for (its zip does not say; default: jaxguard's highway-fast,
    :func:`jaxguard.envs.env_config`); a jaxguard checkpoint records its own and ignores it."""
    from jaxguard import sb3, torch_agent

    if sb3.is_sb3(path):
        params, config = sb3.load(str(path), env)
        return policy_from_params(params, {"format": FORMAT, **config})
    if torch_agent.is_torch(path):
        if env is not None:
            raise ValueError("a PyTorch agent's description says what it was trained on "
                             "(env_id, env_config): env= is for SB3 zips")
        params, config = torch_agent.load(str(path))
        return policy_from_params(params, {"format": FORMAT, **config})
    bin_path, json_path = _paths(_named(path))
    if path == "robust" and not bin_path.is_file():
        raise FileNotFoundError(f"the robust policy {str(bin_path)!r} is not in this checkout: "
                                "train it with bash experiments/train_robust.sh")
    for p in (bin_path, json_path):
        if not p.is_file():
            raise FileNotFoundError(
                f"policy checkpoint {str(p)!r} not found: a checkpoint is NAME.msgpack "
                "(flax serialization bytes) plus NAME.json (its config), or sb3:PATH.zip"
            )
    try:
        config = json.loads(json_path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"policy config {str(json_path)!r} is not valid JSON: {e}") from None
    if not isinstance(config, dict):  # a bad file, not a bad argument: hence ValueError
        raise ValueError(f"policy config {str(json_path)!r} is not a JSON object")  # noqa: TRY004
    if config.get("format") != FORMAT:
        raise ValueError(
            f"policy config {str(json_path)!r} has format {config.get('format')!r}, "
            f"expected {FORMAT!r}"
        )
    if env is not None and env != config.get("env", envs.env_config()):
        raise ValueError(f"policy checkpoint {str(json_path)!r} records the env it was trained "
                         f"on ({config.get('env', envs.env_config())['id']}); env= declares "
                         "one for SB3 zips only")
    try:
        return _from_bytes(bin_path.read_bytes(), config)
    except ValueError as e:
        raise ValueError(
            f"policy checkpoint {str(bin_path)!r} is corrupt or not a jaxguard policy: {e}"
        ) from None


def load_agent(spec: str | os.PathLike | None = None, env_id: str | None = None,
               env_config: str | dict[str, Any] | None = None) -> tuple[Policy, envs.Scenario]:
    """The policy ``spec`` (:func:`load_policy`) and the scenario it drives in: ``env_id``
    (default: the one it was trained on) with ``env_config``'s overrides (a dict, JSON text or
    a .json path: :func:`jaxguard.envs.parse_overrides`), checked against the policy
    (:func:`jaxguard.envs.scenario`). An SB3 zip does not record what it was trained on: its
    agent is taken to see jaxguard's observation unless ``env_config`` has an
    ``"observation"``, which is then taken as the agent's too."""
    from jaxguard import sb3

    overrides = (dict(env_config) if isinstance(env_config, dict)
                 else envs.parse_overrides(env_config))
    declared = None
    if sb3.is_sb3(spec) and "observation" in overrides:
        declared = envs.env_config()
        declared["config"]["observation"] = overrides["observation"]
    policy = load_policy(spec, declared)
    return policy, policy.scenario(env_id, overrides)


def policy_file(spec: str | os.PathLike | None = None) -> Path:
    """The file whose bytes name a policy (its sha256 goes into a run's results): the
    shipped or given ``.msgpack``, or the SB3 zip."""
    from jaxguard import sb3, torch_agent

    if sb3.is_sb3(spec):
        return sb3.zip_path(str(spec))
    if torch_agent.is_torch(spec):
        return torch_agent.paths(str(spec))[0]
    return _paths(_named(spec))[0]


def policy_sha256(spec: str | os.PathLike | None = None) -> str:
    """The sha256 that names a policy in a run's identity: its :func:`policy_file`'s, and for
    a PyTorch agent that of its weights and description together (the description decides
    what the weights compute)."""
    from jaxguard import torch_agent

    if torch_agent.is_torch(spec):
        pt, desc = torch_agent.paths(str(spec))
        import hashlib

        return hashlib.sha256(b"torch\0" + bytes.fromhex(files.sha256(pt))
                              + bytes.fromhex(files.sha256(desc))).hexdigest()
    return files.sha256(policy_file(spec))


def _named(spec):
    """The checkpoint a policy name stands for (None, 'shipped', 'robust'), else ``spec``."""
    return NAMED.get(spec, spec) if spec is None or isinstance(spec, str) else spec


def _template(config: dict[str, Any]):
    # the networks' tree and shapes only (jax.eval_shape: nothing is initialised or compiled;
    # an eager flax init here cost seconds on a process's first load)
    try:
        return jax.eval_shape(lambda key: init_params_for(key, config), jax.random.PRNGKey(0))
    except ValueError as e:
        raise ValueError(f"the config's network: {e}") from None


def policy_from_params(params: dict[str, Any], config: dict[str, Any]) -> Policy:
    """A :class:`Policy` of ``params`` (NumPy or JAX arrays), checked against the networks
    ``config`` describes (same tree, same shapes; ValueError otherwise)."""
    template = _template(config)
    same_tree = (jax.tree_util.tree_structure(template)
                 == jax.tree_util.tree_structure(params))
    if not same_tree or not jax.tree_util.tree_all(jax.tree_util.tree_map(
            lambda a, b: np.shape(a) == np.shape(b), template, params)):
        raise ValueError("parameter shapes differ from the config's network")
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), params)
    return Policy(params=params, config=config)


def _from_bytes(data: bytes, config: dict[str, Any]) -> Policy:
    template = _template(config)
    try:
        raw = flax.serialization.msgpack_restore(data)
        params = flax.serialization.from_state_dict(template, raw)
    except Exception as e:  # noqa: BLE001 (msgpack and flax raise many types for bad bytes)
        raise ValueError(str(e)) from None
    return policy_from_params(params, config)


def policy_to_bytes(policy: Policy) -> tuple[bytes, str]:
    """``(flax serialization bytes of the parameters, the config as JSON)``: a policy in the
    checkpoint's own format, to hand to another process (a Ray worker) without pickling it."""
    params = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32), policy.params)
    return flax.serialization.to_bytes(params), json.dumps(policy.config, sort_keys=True)


def policy_from_bytes(data: bytes, config_json: str) -> Policy:
    """The inverse of :func:`policy_to_bytes` (ValueError on bytes of another network)."""
    config = json.loads(config_json)
    if not isinstance(config, dict):
        raise ValueError("the policy config must be a JSON object")  # noqa: TRY004
    return _from_bytes(data, config)
