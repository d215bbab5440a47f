"""The one-step observation model: what the agent should receive next, given what it received
and what it did.

A small MLP maps the received observation ``obs_t (5, 4)`` (flattened) ‖ one-hot ``action_t`` to
the CHANGE ``obs_{t+1} − obs_t``, and the prediction is ``obs_t`` plus that change. The change
rather than the next observation itself: over one second most features barely move (a vehicle
keeping its lane, relative speeds), so the identity is already a good predictor and the network
only learns the correction (the ego's lane change after LANE_LEFT, the gap closing at a relative
speed); and targets of one scale train better than inputs copied through. The change of each
feature is standardised by its spread on the training transitions (``delta_scale``) for the
loss, so that the lateral features, whose changes are large, do not drown the rest.

It is fitted on CLEAN transitions only (:func:`fit`), and its ``surprise`` at a received
observation is the mean over the present features of the squared residual, each standardised by
its RMS on held-out clean transitions (:func:`residual_scale`): about 1 on clean transitions,
large where the observation broke the dynamics the model learned. A diagonal score rather than
a Mahalanobis one: the residuals of the vehicle rows are strongly non-Gaussian (rows are sorted
by distance, so a vehicle overtaking another swaps two rows), and a full covariance fitted on a
few thousand transitions would mostly learn those swaps.

Rows of absent vehicles (all zeros in Kinematics when fewer than 5 are in sight) are
discontinuous by design: a vehicle entering or leaving sight is no breach of dynamics. A row
counts only where the vehicle is present at both t and t + 1 (:func:`transition_mask`), in the
loss, in the scale and in the surprise. Transitions are pairs of consecutive real steps of one
recorded episode (:func:`transitions`): ``jaxguard.attacked_rollouts`` never records the NEXT_STEP
autoreset step, and the first step of an episode has no predecessor (its surprise is 0).

A checkpoint is ``NAME.msgpack`` (flax serialization bytes of the parameters and the residual
scale, never a pickle) and ``NAME.json`` (the config that built them), as for policies.
"""

from __future__ import annotations

import json
import math
import numbers
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import flax.linen as nn
import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxguard import envs, files

FORMAT = "jaxguard-dynamics/1"


@dataclass(frozen=True)
class DynamicsConfig:
    """How the one-step model is built and fitted."""

    layers: tuple[int, ...] = (128, 128)
    """Hidden widths of the MLP (tanh)."""
    epochs: int = 40
    """Passes over the training transitions (a fixed count: no early stopping, so a fit is a
    function of its key and data alone)."""
    batch: int = 256
    """Transitions per minibatch (the last partial minibatch of an epoch is dropped)."""
    lr: float = 1e-3
    """Adam's learning rate."""
    min_scale: float = 1e-3
    """Floor of the per-feature residual scale (normalised units). Without noise some features
    are exactly predictable (the ego's x is clipped at 1, vy is 0 outside lane changes) and a
    zero scale would make a float rounding an alarm; 1e-3 is a tenth of what an ℓ2 perturbation
    of ε = 0.05 spread over 20 features moves each one."""

    def __post_init__(self):
        object.__setattr__(self, "layers", tuple(self.layers))
        if not self.layers or any(isinstance(w, bool) or not isinstance(w, numbers.Integral)
                                  or w < 1 for w in self.layers):
            raise ValueError(f"layers must be one or more integer widths >= 1, got "
                             f"{list(self.layers)}")
        for name in ("epochs", "batch"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        for name in ("lr", "min_scale"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (
                    math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")


class OneStep(nn.Module):
    """``(obs (N, V·F), action one-hot (N, A)) -> standardised change (N, V·F)``."""

    layers: tuple[int, ...]
    out: int

    @nn.compact
    def __call__(self, obs_flat, action_onehot):
        h = jnp.concatenate([obs_flat, action_onehot], axis=-1)
        for width in self.layers:
            h = nn.tanh(nn.Dense(width)(h))
        # zero-initialised head: the untrained model predicts "nothing changes", the baseline
        # the fit must beat
        return nn.Dense(self.out, kernel_init=nn.initializers.zeros)(h)


# --------------------------------------------------------------------------- inputs


def present(obs: jax.Array) -> jax.Array:
    """``(..., V, F) -> (..., V)`` bool: the rows that hold a vehicle (Kinematics pads absent
    ones with zeros; a real vehicle at exactly the ego's position and speed would be a crash)."""
    return jnp.any(obs != 0, axis=-1)


def transition_mask(obs_prev: jax.Array, obs: jax.Array) -> jax.Array:
    """``(..., V, F)`` float: 1 on the features of rows present at both steps, else 0."""
    both = present(obs_prev) & present(obs)
    return jnp.broadcast_to(both[..., None], obs.shape).astype(obs.dtype)


def _check_obs(obs, name: str) -> np.ndarray:
    a = np.asarray(obs, np.float32)
    if a.ndim < 2 or a.shape[-2:] != envs.OBS_SHAPE:
        raise ValueError(f"{name} must have shape (..., {envs.OBS_SHAPE[0]}, "
                         f"{envs.OBS_SHAPE[1]}), got {a.shape}")
    return a


def _check_actions(act, shape: tuple[int, ...], name: str) -> np.ndarray:
    a = np.asarray(act)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if a.dtype.kind not in "iu":
        raise ValueError(f"{name} must hold integer action ids, got dtype {a.dtype}")
    if a.size and (a.min() < 0 or a.max() >= envs.NUM_ACTIONS):
        bad = a[(a < 0) | (a >= envs.NUM_ACTIONS)][0]
        raise ValueError(f"{name} holds action id {int(bad)}; ids must lie in "
                         f"[0, {envs.NUM_ACTIONS}) ({', '.join(envs.ACTIONS)})")
    return a.astype(np.int32)


def check_transitions(obs_t, act_t, obs_next) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated ``(obs_t (M, 5, 4) float32, act_t (M,) int32, obs_next (M, 5, 4) float32)``:
    shapes agree, actions are ids of :data:`jaxguard.envs.ACTIONS`, observations are finite."""
    o = _check_obs(obs_t, "obs_t")
    n = _check_obs(obs_next, "obs_next")
    if o.ndim != 3 or n.shape != o.shape:
        raise ValueError(f"obs_t and obs_next must both have shape (M, 5, 4), got {o.shape} "
                         f"and {n.shape}")
    if len(o) == 0:
        raise ValueError("no transitions (M = 0)")
    for a, name in ((o, "obs_t"), (n, "obs_next")):
        if not np.isfinite(a).all():
            raise ValueError(f"{name} holds NaN or inf (padding after an episode's end is no "
                             "transition: build them with dynamics.transitions)")
    return o, _check_actions(act_t, (len(o),), "act_t"), n


def transitions(obs_seq, act_seq) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every transition of recorded episodes: ``obs_seq (E, T, 5, 4)`` (NaN after each end) and
    ``act_seq (E, T)`` (the action taken at each step, −1 after the end; campaign's
    ``keep_actions``) -> ``(obs_t (M, 5, 4), act_t (M,), obs_next (M, 5, 4))``, M = Σ (length −
    1), one per pair of consecutive real steps, in (episode, step) order."""
    obs_seq = _check_obs(obs_seq, "obs_seq")
    if obs_seq.ndim != 4:
        raise ValueError(f"obs_seq must have shape (E, T, 5, 4), got {obs_seq.shape}")
    act = np.asarray(act_seq)
    real = ~np.isnan(obs_seq).any(axis=(2, 3))
    if act.shape != real.shape:
        raise ValueError(f"act_seq must have shape {real.shape} (E, T) for obs_seq of shape "
                         f"{obs_seq.shape}, got {act.shape}")
    pair = real[:, :-1] & real[:, 1:]
    a = act[:, :-1][pair]
    return obs_seq[:, :-1][pair], _check_actions(a, a.shape, "act_seq"), obs_seq[:, 1:][pair]


# --------------------------------------------------------------------------- the model


def _net(layers: tuple[int, ...]) -> OneStep:
    return OneStep(tuple(layers), int(np.prod(envs.OBS_SHAPE)))


def _layers_of(params: dict[str, Any]) -> tuple[int, ...]:
    # the hidden widths are in the parameters' shapes, so the score functions need no config
    net = params["net"]
    dense = sorted(net, key=lambda k: int(k.rsplit("_", 1)[1]))
    return tuple(int(net[k]["kernel"].shape[1]) for k in dense[:-1])


def predict(params: dict[str, Any], obs_prev: jax.Array, act_prev: jax.Array) -> jax.Array:
    """``obs_prev (..., 5, 4)``, ``act_prev (...,)`` -> the predicted next observation
    ``(..., 5, 4)``: obs_prev + the predicted change. Traceable."""
    lead = obs_prev.shape[:-2]
    flat = obs_prev.reshape(-1, int(np.prod(envs.OBS_SHAPE)))
    onehot = jax.nn.one_hot(act_prev.reshape(-1), envs.NUM_ACTIONS, dtype=flat.dtype)
    change = _net(_layers_of(params)).apply({"params": params["net"]}, flat, onehot)
    return obs_prev + (change.reshape(*lead, *envs.OBS_SHAPE) * params["delta_scale"])


def residuals(params: dict[str, Any], obs_prev: jax.Array, act_prev: jax.Array,
              obs: jax.Array) -> jax.Array:
    """``(..., 5, 4)``: obs − the prediction from (obs_prev, act_prev), 0 on rows absent at
    either step (:func:`transition_mask`). Traceable."""
    return (obs - predict(params, obs_prev, act_prev)) * transition_mask(obs_prev, obs)


def init(key: jax.Array, config: DynamicsConfig) -> dict[str, Any]:
    """Fresh ``{"net", "delta_scale"}`` (delta_scale 1: set by :func:`fit`)."""
    d = int(np.prod(envs.OBS_SHAPE))
    net = _net(config.layers).init(key, jnp.zeros((1, d)),
                                   jnp.zeros((1, envs.NUM_ACTIONS)))["params"]
    return {"net": net, "delta_scale": jnp.ones(envs.OBS_SHAPE, jnp.float32)}


def fit(key: jax.Array, obs_t, act_t, obs_next, config: DynamicsConfig = DynamicsConfig()
        ) -> dict[str, Any]:
    """Fit the one-step model on clean transitions ``(obs_t (M, 5, 4), act_t (M,), obs_next
    (M, 5, 4))`` (:func:`transitions`): Adam on the masked mean squared error of the
    standardised change, ``config.epochs`` passes of shuffled minibatches, the whole fit one
    jitted scan. Deterministic given ``key``. Returns ``{"net", "delta_scale"}``."""
    if not isinstance(config, DynamicsConfig):
        raise TypeError(f"config must be a dynamics.DynamicsConfig, got {type(config).__name__}")
    o, a, n = check_transitions(obs_t, act_t, obs_next)
    if len(o) < config.batch:
        raise ValueError(f"fit needs at least one minibatch of {config.batch} transitions, "
                         f"got {len(o)}")
    mask = np.asarray(transition_mask(o, n))
    change = (n - o) * mask
    count = np.maximum(mask.sum(axis=0), 1.0)
    # RMS of each feature's change about 0: the loss weighs every feature alike
    delta_scale = np.sqrt((change ** 2).sum(axis=0) / count)
    delta_scale = np.maximum(delta_scale, config.min_scale).astype(np.float32)

    k_init, k_shuffle = jax.random.split(key)
    params = init(k_init, config)
    params["delta_scale"] = jnp.asarray(delta_scale)
    opt = optax.adam(config.lr)
    per_epoch = len(o) // config.batch
    data = (jnp.asarray(o), jnp.asarray(a), jnp.asarray(n))

    def loss_fn(net, batch):
        bo, ba, bn = batch
        p = {"net": net, "delta_scale": params["delta_scale"]}
        r = residuals(p, bo, ba, bn) / p["delta_scale"]
        m = transition_mask(bo, bn)
        return jnp.sum(r ** 2) / jnp.maximum(jnp.sum(m), 1.0)

    def minibatch(carry, idx):
        net, opt_state = carry
        batch = jax.tree_util.tree_map(lambda x: x[idx], data)
        loss, g = jax.value_and_grad(loss_fn)(net, batch)
        updates, opt_state = opt.update(g, opt_state, net)
        return (optax.apply_updates(net, updates), opt_state), loss

    def epoch(carry, k):
        perm = jax.random.permutation(k, len(o))[:per_epoch * config.batch]
        carry, losses = jax.lax.scan(minibatch, carry, perm.reshape(per_epoch, config.batch))
        return carry, losses.mean()

    @jax.jit
    def run(net, k):
        carry = (net, opt.init(net))
        (net, _), losses = jax.lax.scan(epoch, carry, jax.random.split(k, config.epochs))
        return net, losses

    net, _ = run(params["net"], k_shuffle)
    return {"net": net, "delta_scale": params["delta_scale"]}


def residual_scale(params: dict[str, Any], obs_t, act_t, obs_next,
                   min_scale: float = DynamicsConfig.min_scale) -> np.ndarray:
    """``(5, 4)`` float32: each feature's RMS residual on HELD-OUT clean transitions (not the
    ones :func:`fit` saw, which it has partly memorised), over the rows present at both steps,
    floored at ``min_scale`` (:attr:`DynamicsConfig.min_scale`). A feature never present
    (count 0) gets the floor."""
    o, a, n = check_transitions(obs_t, act_t, obs_next)
    r = np.asarray(jax.jit(residuals)(params, jnp.asarray(o), jnp.asarray(a), jnp.asarray(n)))
    count = np.asarray(transition_mask(o, n)).sum(axis=0)
    rms = np.sqrt((r.astype(np.float64) ** 2).sum(axis=0) / np.maximum(count, 1))
    return np.maximum(np.where(count > 0, rms, 0.0), min_scale).astype(np.float32)


def surprise(params: dict[str, Any], scale: jax.Array, obs_prev: jax.Array,
             act_prev: jax.Array, obs: jax.Array) -> jax.Array:
    """``(...,)``: the mean over the features present at both steps of (residual / scale)²,
    for ``obs_prev (..., 5, 4)``, ``act_prev (...,)``, ``obs (..., 5, 4)``: about 1 on clean
    transitions (``scale`` from :func:`residual_scale`). Traceable (and differentiable in
    ``obs`` and ``obs_prev``, for an attacker that minimises it)."""
    m = transition_mask(obs_prev, obs)
    r = residuals(params, obs_prev, act_prev, obs) / scale
    return jnp.sum(r ** 2, axis=(-2, -1)) / jnp.maximum(jnp.sum(m, axis=(-2, -1)), 1.0)


# --------------------------------------------------------------------------- checkpoints


def _paths(path: str | os.PathLike) -> tuple[Path, Path]:
    p = Path(path)
    p = p.with_suffix(".msgpack") if p.suffix in (".json", ".msgpack") else p.with_name(
        p.name + ".msgpack")
    return p, p.with_suffix(".json")


def save(path: str | os.PathLike, params: dict[str, Any], scale, config: DynamicsConfig,
         meta: dict[str, Any] | None = None) -> Path:
    """Write ``path`` (.msgpack: flax serialization bytes of ``{"params", "scale"}``) and its
    .json (the format, the config and ``meta``, e.g. the noise level it was fitted at)
    atomically; return the .msgpack path."""
    bin_path, json_path = _paths(path)
    bin_path.parent.mkdir(parents=True, exist_ok=True)
    state = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32),
                                   {"params": params, "scale": scale})
    files.atomic_write(bin_path, flax.serialization.to_bytes(state))
    doc = {"format": FORMAT, "config": {**asdict(config), "layers": list(config.layers)},
           "meta": meta or {}}
    files.atomic_write(json_path, json.dumps(doc, indent=2, sort_keys=True) + "\n")
    return bin_path


def load(path: str | os.PathLike) -> tuple[dict[str, Any], np.ndarray, DynamicsConfig, dict]:
    """``(params, scale, config, meta)`` from a checkpoint written by :func:`save`; a clear error
    when a file is missing, the JSON is not this format, or the bytes do not fit the config."""
    bin_path, json_path = _paths(path)
    for p in (bin_path, json_path):
        if not p.is_file():
            raise FileNotFoundError(f"dynamics checkpoint {str(p)!r} not found: a checkpoint is "
                                    "NAME.msgpack (flax serialization bytes) plus NAME.json")
    try:
        doc = json.loads(json_path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"dynamics config {str(json_path)!r} is not valid JSON: {e}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise ValueError(f"dynamics config {str(json_path)!r} has format {got!r}, expected "
                         f"{FORMAT!r}")
    config = DynamicsConfig(**doc["config"])
    template = jax.tree_util.tree_map(
        np.asarray, {"params": init(jax.random.PRNGKey(0), config),
                     "scale": np.ones(envs.OBS_SHAPE, np.float32)})
    try:
        state = flax.serialization.from_bytes(template, bin_path.read_bytes())
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"dynamics checkpoint {str(bin_path)!r} does not match its config "
                         f"{doc['config']}: {e}") from None
    shapes = jax.tree_util.tree_map(np.shape, state)
    if shapes != jax.tree_util.tree_map(np.shape, template):
        raise ValueError(f"dynamics checkpoint {str(bin_path)!r} holds arrays of other shapes "
                         f"than its config {doc['config']} builds")
    return state["params"], np.asarray(state["scale"]), config, doc.get("meta", {})
