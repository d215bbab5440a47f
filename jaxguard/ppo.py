"""Proximal Policy Optimization in JAX for a host-stepped vector env.

The rollout is a Python loop over ``VecEnv.step`` (highway-env is Python and envpool is C++, so
neither runs inside ``jit``) with one jitted ``policy_step`` per env step. Everything after the
rollout, GAE and all epochs × minibatches, is a single jitted ``update``.

With ``sa_coef > 0`` the loss adds SA-PPO's smoothness regulariser (:mod:`jaxguard.sappo`):
κ · max_{‖δ‖₂ ≤ ε_train} KL(π(x) ‖ π(x + δ)), the inner maximisation by the attacks' PGD loop,
ε_train ramped over the first ``sa_eps_warmup`` of the updates, in the threat model
``sa_threat``'s geometry (default ``paper``: the normalised ℓ2 ball). With ``noise_coef > 0`` it
adds the noise-stability regulariser κ_noise · E_η KL(sg π(x) ‖ π(x + η)) over ``noise_draws``
draws of randomized smoothing's noise (σ = ``noise_sigma`` in the threat model ``noise_threat``'s
units, on its entries only): a base policy for :mod:`jaxguard.smoothing`. With the defaults
(``sa_coef = noise_coef = 0``) neither is built and training is plain PPO, bit for bit.

Every saved policy records the slot seeds whose scenes it has seen (``jaxguard.seeds``): its
JSON's ``train_seeds`` (the training slots of every segment of a resumed run, and those of the
policy it was fine-tuned from) and ``select_seeds`` (the slots of the greedy evaluations that
pick the best checkpoint: model selection), each a merged list of ``[first, last)``. The
evaluation commands refuse to evaluate on them.

Two vector-env details matter for correctness (docs/protocol.md):
* NEXT_STEP autoreset: the step after an episode ends is a reset step whose action is ignored
  and whose reward is 0 (:class:`jaxguard.episodes.Book` keeps track). It is stored with
  ``valid = 0`` and masked out of every loss and statistic. Its observation is the previous
  episode's final observation, which is exactly what the truncation bootstrap needs.
* Truncation is not termination: at a 40-step time limit the return is bootstrapped with
  V(final observation); only a crash (``terminated``) cuts the value.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import os
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxguard import envs, episodes, files, rollouts, sappo, seeds, smoothing, threats
from jaxguard import policy as policy_lib
from jaxguard import progress as progress_lib


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyper-parameters; each field is a flag of ``python -m experiments.train``."""

    backend: str = "envpool"
    """simulator backend to train on: envpool (fast C++ port) or highway-env (reference)"""
    env_id: str = envs.ENV_ID
    """highway-env scenario to train in (highway-fast-v0, highway-v0, merge-v0,
    roundabout-v0, ...): jaxguard's observation, the scenario's own traffic and duration;
    refused by name where jaxguard cannot drive it, as the sweep refuses it (envpool: only its
    ports)"""
    env_config: str = ""
    """highway-env config overrides for --env-id: a JSON object or a .json file (top-level keys
    replace the scenario's, e.g. '{"duration": 40}'); empty: none"""
    total_steps: int = 3_000_000
    """environment steps to train for (all slots together)"""
    num_envs: int = 32
    """parallel env slots"""
    num_steps: int = 64
    """rollout length per slot and update (batch = num_envs × num_steps)"""
    epochs: int = 10
    """passes over each batch"""
    minibatches: int = 4
    """minibatches per epoch"""
    lr: float = 5e-4
    """Adam learning rate"""
    anneal_lr: bool = True
    """decay the learning rate linearly to 0 over training"""
    gamma: float = 0.95
    """discount factor"""
    gae_lambda: float = 0.95
    """λ of generalised advantage estimation (bias-variance trade-off)"""
    clip_eps: float = 0.2
    """PPO ratio clip"""
    ent_coef: float = 0.01
    """entropy bonus weight"""
    vf_coef: float = 0.5
    """value loss weight"""
    max_grad_norm: float = 0.5
    """global gradient-norm clip"""
    hidden: int = 256
    """hidden units per layer (the paper: 256)"""
    seed: int = 0
    """seed of the network init, the action sampling and the env slots"""
    eval_every: int = 10
    """greedy evaluation every this many updates (0: never)"""
    eval_episodes: int = 512
    """episodes per greedy evaluation (on fixed seeds, the same every time)"""
    select_min_speed: float = 23.5
    """best checkpoint: the fastest greedy evaluation with mean speed >= this (m/s) and ..."""
    select_max_crash: float = 0.06
    """... crash rate <= this; if none qualifies, the one closest to both (see selection_score)"""
    init_from: str = ""
    """start from this policy checkpoint's actor and critic instead of a fresh init (fine-tuning,
    e.g. a discount curriculum: a fast low-γ policy refined with a higher γ); empty: fresh"""
    sa_coef: float = 0.0
    """SA-PPO (jaxguard.sappo): weight κ of the smoothness regulariser
    max_{‖δ‖₂ ≤ ε_train} KL(π(x) ‖ π(x + δ)) added to the loss; 0: plain PPO (not computed)"""
    sa_eps: float = 0.05
    """SA-PPO: the final ε_train, an ℓ2 budget in the normalised observation space (the attacks'
    units; the shipped policy breaks at 0.02-0.05)"""
    sa_eps_warmup: float = 0.5
    """SA-PPO: fraction of the updates over which ε_train ramps linearly from 0 to --sa-eps
    (0: the full ε from the first update)"""
    sa_steps: int = 10
    """SA-PPO: PGD steps of the inner maximisation (from a random start in the ε-ball)"""
    sa_step_size: float = 0.25
    """SA-PPO: the inner PGD's step, as a fraction of the current ε_train"""
    sa_threat: str = "paper"
    """SA-PPO: the threat model (jaxguard.threats) of the inner PGD: --sa-eps in its units
    (metres and m/s for perception), only its entries moved; paper: the normalised l2 ball"""
    noise_coef: float = 0.0
    """weight κ_noise of the noise-stability regulariser E_η KL(sg π(x) ‖ π(x + η)), η the
    randomized-smoothing noise (jaxguard.smoothing); 0: not computed"""
    noise_sigma: float = 0.5
    """noise regulariser: σ of the smoothing noise, in --noise-threat's units (m and m/s for
    perception)"""
    noise_draws: int = 4
    """noise regulariser: noise draws per state and minibatch"""
    noise_threat: str = "perception"
    """noise regulariser: the threat model (an l2 one) whose entries and units shape the noise,
    as python -m experiments.certify --threat does"""

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def num_updates(self) -> int:
        return max(1, self.total_steps // self.batch_size)

    def validate(self) -> PPOConfig:
        envs.check_backend(self.backend)
        positive = ("total_steps", "num_envs", "num_steps", "epochs", "minibatches", "hidden")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.batch_size % self.minibatches:
            raise ValueError(
                f"num_envs × num_steps = {self.batch_size} must be divisible by "
                f"minibatches = {self.minibatches}"
            )
        for name in ("gamma", "gae_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        for name in ("lr", "clip_eps", "max_grad_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.select_max_crash <= 1.0:
            raise ValueError(f"select_max_crash must lie in [0, 1], got {self.select_max_crash}")
        for name in ("ent_coef", "vf_coef", "eval_every", "eval_episodes", "seed"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("sa_coef", "sa_eps"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.sa_eps_warmup <= 1.0:
            raise ValueError(f"sa_eps_warmup must lie in [0, 1] (a fraction of the updates), "
                             f"got {self.sa_eps_warmup}")
        if self.sa_steps < 1:
            raise ValueError(f"sa_steps must be >= 1, got {self.sa_steps}")
        if not (math.isfinite(self.sa_step_size) and self.sa_step_size > 0):
            raise ValueError(f"sa_step_size must be finite and > 0 (a fraction of ε_train), "
                             f"got {self.sa_step_size}")
        for name in ("sa_threat", "noise_threat"):
            threats.get(getattr(self, name))  # a ValueError naming the choices
        if not (math.isfinite(self.noise_coef) and self.noise_coef >= 0):
            raise ValueError(f"noise_coef must be finite and >= 0, got {self.noise_coef}")
        if not (math.isfinite(self.noise_sigma) and self.noise_sigma > 0):
            raise ValueError(f"noise_sigma must be finite and > 0, got {self.noise_sigma}")
        if self.noise_draws < 1:
            raise ValueError(f"noise_draws must be >= 1, got {self.noise_draws}")
        smoothing.check_geometry(self.noise_geometry)
        envs.check_scenario_backend(self.scenario, self.backend)  # ScenarioError by name
        if self.sa_coef > 0 and self.sa_eps == 0:
            # the regulariser would be exactly 0 at every update: all cost, no effect
            raise ValueError("sa_coef > 0 needs sa_eps > 0 (at ε_train = 0 the SA-PPO "
                             "regulariser is 0)")
        return self

    @property
    def scenario(self) -> envs.Scenario:
        """The scenario it trains in: :func:`jaxguard.envs.scenario` of ``env_id`` with the
        ``env_config`` overrides, seen through jaxguard's observation."""
        return _scenario(self.env_id, self.env_config)

    @property
    def sa(self) -> bool:
        """Whether the SA-PPO regulariser is on (``sa_coef > 0``)."""
        return self.sa_coef > 0

    @property
    def noise(self) -> bool:
        """Whether the noise-stability regulariser is on (``noise_coef > 0``)."""
        return self.noise_coef > 0

    @property
    def sa_geometry(self) -> threats.Geometry | None:
        """The SA-PPO inner PGD's geometry on the training road (None: the paper's)."""
        return threats.get(self.sa_threat).geometry()

    @property
    def noise_geometry(self) -> threats.Geometry | None:
        """The smoothing noise's geometry on the training road (None: every entry)."""
        return threats.get(self.noise_threat).geometry()

    def sa_eps_at(self, update: int) -> float:
        """ε_train of update ``update`` (0-based): :func:`jaxguard.sappo.eps_at`."""
        return sappo.eps_at(update, self.num_updates, self.sa_eps, self.sa_eps_warmup)


@functools.lru_cache(maxsize=16)
def _scenario(env_id: str, env_config: str) -> envs.Scenario:
    # cached: validate() and train() ask for it, and a scenario off the paper's imports
    # highway-env to read its defaults
    return envs.scenario(env_id, envs.parse_overrides(env_config))


class Batch(NamedTuple):
    """One rollout, time-major: every field (T, N, ...)."""

    obs: jax.Array  # (T, N, 5, 4)
    action: jax.Array  # (T, N) int32
    logp: jax.Array  # (T, N) log-prob of the action under the sampling policy
    value: jax.Array  # (T, N) V(obs_t)
    reward: jax.Array  # (T, N)
    terminated: jax.Array  # (T, N) float: the episode ended in a crash at this step
    done: jax.Array  # (T, N) float: terminated or truncated at this step
    valid: jax.Array  # (T, N) float: 0 on NEXT_STEP reset steps (action ignored)


# --------------------------------------------------------------------------- pure pieces


def actor_critic(params, obs, hidden: int = 256):
    """obs (..., 5, 4) -> (logits (..., A), value (...))."""
    x = policy_lib.flatten_obs(obs)
    value = policy_lib.Critic((hidden, hidden)).apply({"params": params["critic"]}, x)
    return actor_logits(params, obs, hidden), value


def actor_logits(params, obs, hidden: int = 256):
    """obs (..., 5, 4) -> logits (..., A): the actor alone (what SA-PPO's inner PGD
    differentiates, without the critic)."""
    x = policy_lib.flatten_obs(obs)
    return policy_lib.Actor((hidden, hidden)).apply({"params": params["actor"]}, x)[0]


def sample_action(params, obs, key, hidden: int = 256):
    """Sample from the policy: (action (N,), log-prob (N,), value (N,))."""
    logits, value = actor_critic(params, obs, hidden)
    action = jax.random.categorical(key, logits)
    logp = jnp.take_along_axis(jax.nn.log_softmax(logits), action[..., None], -1)[..., 0]
    return action.astype(jnp.int32), logp, value


def compute_gae(reward, value, next_value, terminated, done, gamma: float, gae_lambda: float):
    """Generalised advantage estimates, time-major (T, N) arrays, by a reverse ``lax.scan``.

    ``next_value[t]`` is V(obs_{t+1}); at a time limit that is V(final observation), so the
    bootstrap is right. A crash zeroes the bootstrap; any episode end stops the recursion.
    """
    delta = reward + gamma * (1.0 - terminated) * next_value - value

    def step(carry, xs):
        d, dn = xs
        adv = d + gamma * gae_lambda * (1.0 - dn) * carry
        return adv, adv

    _, adv = jax.lax.scan(step, jnp.zeros_like(value[0]), (delta, done), reverse=True)
    return adv, adv + value


def _wmean(x, w):
    return (x * w).sum() / jnp.maximum(w.sum(), 1.0)


def ppo_loss(params, mb, cfg: PPOConfig):
    """Clipped surrogate + value loss − entropy bonus on a flat minibatch, masked by ``valid``."""
    obs, action, old_logp, adv, ret, w = mb
    logits, value = actor_critic(params, obs, cfg.hidden)
    logp_all = jax.nn.log_softmax(logits)
    logp = jnp.take_along_axis(logp_all, action[:, None], -1)[:, 0]
    ratio = jnp.exp(logp - old_logp)
    mu = _wmean(adv, w)
    sd = jnp.sqrt(_wmean((adv - mu) ** 2, w))
    adv = (adv - mu) / (sd + 1e-8)
    pg = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv)
    v_loss = 0.5 * (value - ret) ** 2
    entropy = -(jnp.exp(logp_all) * logp_all).sum(-1)
    loss = _wmean(pg, w) + cfg.vf_coef * _wmean(v_loss, w) - cfg.ent_coef * _wmean(entropy, w)
    stats = {
        "pg_loss": _wmean(pg, w),
        "v_loss": _wmean(v_loss, w),
        "entropy": _wmean(entropy, w),
        "approx_kl": _wmean((ratio - 1) - (logp - old_logp), w),
        "clip_frac": _wmean((jnp.abs(ratio - 1) > cfg.clip_eps).astype(jnp.float32), w),
    }
    return loss, stats


def sa_ppo_loss(params, mb, cfg: PPOConfig, eps, key):
    """:func:`ppo_loss` + κ · the SA-PPO regulariser (:func:`jaxguard.sappo.regulariser`) at
    ε_train = ``eps`` (a traced scalar), its inner PGD's random start drawn from ``key``; the
    regulariser and ε_train join the stats as ``sa_kl`` and ``sa_eps``."""
    loss, stats = ppo_loss(params, mb, cfg)
    obs, w = mb[0], mb[-1]
    kl = sappo.regulariser(lambda p, x: actor_logits(p, x, cfg.hidden), params, obs, eps, key,
                           steps=cfg.sa_steps, step_size=cfg.sa_step_size,
                           geometry=cfg.sa_geometry)
    reg = _wmean(kl, w)  # NEXT_STEP reset rows (w = 0) are not states the policy acts in
    return loss + cfg.sa_coef * reg, {**stats, "sa_kl": reg, "sa_eps": jnp.asarray(eps)}


def regularised_loss(params, mb, cfg: PPOConfig, eps, sa_key, noise_key):
    """:func:`sa_ppo_loss` (or :func:`ppo_loss` with ``sa_coef = 0``) + κ_noise · the
    noise-stability regulariser (:func:`jaxguard.sappo.noise_regulariser`, its draws from
    ``noise_key``) where ``noise_coef > 0``, joining the stats as ``noise_kl``."""
    if cfg.sa:
        loss, stats = sa_ppo_loss(params, mb, cfg, eps, sa_key)
    else:
        loss, stats = ppo_loss(params, mb, cfg)
    if not cfg.noise:
        return loss, stats
    kl = sappo.noise_regulariser(lambda p, x: actor_logits(p, x, cfg.hidden), params, mb[0],
                                 noise_key, sigma=cfg.noise_sigma, draws=cfg.noise_draws,
                                 geometry=cfg.noise_geometry)
    reg = _wmean(kl, mb[-1])
    return loss + cfg.noise_coef * reg, {**stats, "noise_kl": reg}


# the driver's compiled programs: one per network width (and, for the update, per config) in a
# process, not a new jax.jit on every train() call (the same programs, so the same numbers)
_policy_step = jax.jit(sample_action, static_argnames="hidden")
_value = jax.jit(lambda p, o, hidden: actor_critic(p, o, hidden)[1], static_argnames="hidden")
_greedy = jax.jit(lambda p, o, hidden: jnp.argmax(actor_critic(p, o, hidden)[0], -1),
                  static_argnames="hidden")


@functools.lru_cache(maxsize=16)
def _optimizer_and_update(cfg: PPOConfig):
    """``(make_optimizer(cfg), jax.jit(make_update(cfg, tx)))``, memoised per config."""
    tx = make_optimizer(cfg)
    return tx, jax.jit(make_update(cfg, tx))


def make_optimizer(cfg: PPOConfig) -> optax.GradientTransformation:
    lr = cfg.lr
    if cfg.anneal_lr:
        steps = cfg.num_updates * cfg.epochs * cfg.minibatches
        lr = optax.linear_schedule(cfg.lr, 0.0, steps)
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(lr, eps=1e-5))


def make_update(cfg: PPOConfig, tx: optax.GradientTransformation, loss=None):
    """Build ``update(params, opt_state, batch, last_value, key, sa_eps=0.0) -> (params,
    opt_state, stats)``: GAE, then ``cfg.epochs`` × ``cfg.minibatches`` clipped-PPO steps, as
    one pure function (the caller jits it).

    ``loss``: another policy's loss in the same update, ``loss(params, minibatch) -> (loss,
    stats)`` on the minibatch ``(obs, action, logp, advantage, return, valid)`` (a continuous
    action's PPO, :mod:`jaxguard.adversary`); None: the driving agent's, below.

    With ``cfg.sa_coef > 0`` each step's loss is :func:`sa_ppo_loss` at ε_train = ``sa_eps``, an
    argument (not part of ``cfg``) so that a schedule of ε does not recompile; pass it as a
    ``jnp.float32`` every time (a Python float is a differently typed argument). With
    ``sa_coef = 0`` the regulariser is not built at all and ``sa_eps`` is ignored: the update is
    plain PPO's, bit for bit, with the same key stream. With ``cfg.noise_coef > 0`` the loss is
    :func:`regularised_loss`, the noise drawn from a key folded off each epoch's (2, beside
    SA-PPO's 1), so the minibatches stay PPO's."""

    def update(params, opt_state, batch: Batch, last_value, key, sa_eps=0.0):
        next_value = jnp.concatenate([batch.value[1:], last_value[None]], 0)
        adv, ret = compute_gae(batch.reward, batch.value, next_value, batch.terminated,
                               batch.done, cfg.gamma, cfg.gae_lambda)
        n = cfg.batch_size
        flat = (
            batch.obs.reshape(n, *batch.obs.shape[2:]),
            batch.action.reshape(n, *batch.action.shape[2:]),
            batch.logp.reshape(n),
            adv.reshape(n),
            ret.reshape(n),
            batch.valid.reshape(n),
        )
        if loss is not None:
            grad_fn = jax.value_and_grad(loss, has_aux=True)
        elif cfg.noise:
            reg_grad = jax.value_and_grad(regularised_loss, has_aux=True)
            grad_fn = lambda p, xs: reg_grad(p, xs[0], cfg, sa_eps, xs[1], xs[2])
        elif cfg.sa:
            sa_grad = jax.value_and_grad(sa_ppo_loss, has_aux=True)
            grad_fn = lambda p, xs: sa_grad(p, xs[0], cfg, sa_eps, xs[1])
        else:
            ppo_grad = jax.value_and_grad(ppo_loss, has_aux=True)
            grad_fn = lambda p, mb: ppo_grad(p, mb, cfg)

        def epoch(carry, k):
            params, opt_state = carry
            perm = jax.random.permutation(k, n)
            mbs = jax.tree_util.tree_map(
                lambda x: x[perm].reshape(cfg.minibatches, n // cfg.minibatches, *x.shape[1:]),
                flat,
            )
            if loss is None and cfg.noise:
                mbs = (mbs, jax.random.split(jax.random.fold_in(k, 1), cfg.minibatches),
                       jax.random.split(jax.random.fold_in(k, 2), cfg.minibatches))
            elif loss is None and cfg.sa:
                # the inner PGD's random starts come from a key folded off the epoch's, so the
                # minibatch permutations are plain PPO's (same seed, same minibatches)
                mbs = (mbs, jax.random.split(jax.random.fold_in(k, 1), cfg.minibatches))

            def minibatch(carry, mb):
                params, opt_state = carry
                (_, stats), grads = grad_fn(params, mb)
                updates, opt_state = tx.update(grads, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), stats

            return jax.lax.scan(minibatch, (params, opt_state), mbs)

        (params, opt_state), stats = jax.lax.scan(
            epoch, (params, opt_state), jax.random.split(key, cfg.epochs)
        )
        stats = jax.tree_util.tree_map(jnp.mean, stats)
        stats["explained_var"] = 1 - _wmean((ret - batch.value) ** 2, batch.valid) / (
            _wmean((ret - _wmean(ret, batch.valid)) ** 2, batch.valid) + 1e-8
        )
        return params, opt_state, stats

    return update


# --------------------------------------------------------------------------- checkpoints


def _state_dict(params, opt_state, key, update_idx, best):
    return {
        "params": params,
        "opt_state": opt_state,
        "key": jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key,
        "update": np.int64(update_idx),
        "best_score": np.float64(best),
    }


def save_train_state(run_dir: Path, cfg: PPOConfig, params, opt_state, key, update_idx, best):
    """Resumable training state: flax bytes (+ the JSON config beside it)."""
    data = flax.serialization.to_bytes(_state_dict(params, opt_state, key, update_idx, best))
    files.atomic_write(run_dir / "train_state.msgpack", data)
    files.atomic_write(run_dir / "config.json",
                       json.dumps(files.portable_fields(dataclasses.asdict(cfg)), indent=2) + "\n")


class SeenSeeds:
    """The slot-seed ranges a policy in training has seen, as its JSON records them
    (``train_seeds``, ``select_seeds``, and ``seeds_incomplete``: why some are unknown)."""

    def __init__(self):
        self.ranges: dict[str, list[seeds.SeedRange]] = {k: [] for k in seeds.POLICY_KEYS}
        self.unknown: list[str] = []

    def inherit(self, config: dict[str, Any], source: str) -> None:
        """Add the ranges a checkpoint JSON (or a run's seeds.json) records."""
        got, reason = seeds.policy_ranges(config)
        for stream, ranges in got.items():
            self.ranges[stream] += ranges
        if reason:
            self.unknown.append(f"{source}: {reason}")

    def add(self, stream: str, env, what: str) -> None:
        """Add the slots of ``env`` (its ``seeds``) to ``stream``."""
        if getattr(env, "seeds", None) is None:
            self.unknown.append(f"the {what} env has no slot seeds")
        else:
            self.ranges[stream] += seeds.from_seeds(np.asarray(env.seeds))

    def as_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {seeds.POLICY_KEYS[k]: seeds.to_json(v)
                               for k, v in self.ranges.items()}
        if self.unknown:
            out["seeds_incomplete"] = "; ".join(dict.fromkeys(self.unknown))
        return out


def load_train_state(run_dir: Path, cfg: PPOConfig, params, opt_state, key):
    template = _state_dict(params, opt_state, key, 0, np.inf)
    path = run_dir / "train_state.msgpack"
    try:
        st = flax.serialization.from_bytes(template, path.read_bytes())
    except Exception as e:  # noqa: BLE001 (msgpack and flax raise many types for bad bytes)
        raise ValueError(f"training checkpoint {str(path)!r} is corrupt: {e}") from None
    return st["params"], st["opt_state"], jnp.asarray(st["key"]), int(st["update"]), float(
        st["best_score"])


def selection_score(summary: dict[str, Any], min_speed: float, max_crash: float) -> float:
    """Lower is better. The violation of the two targets, one crash-rate point over weighing
    as much as 0.1 m/s under; among evaluations that meet both, the fastest."""
    violation = 10.0 * max(0.0, summary["crash_rate"] - max_crash) + max(
        0.0, min_speed - summary["mean_speed"])
    return float(violation - 1e-3 * summary["mean_speed"])


# --------------------------------------------------------------------------- the driver


def train(
    cfg: PPOConfig,
    run_dir: str | os.PathLike | None = None,
    *,
    env=None,
    eval_env_fn=None,
    resume: bool = False,
    progress: bool = True,
):
    """Train PPO; return ``(params, history)``.

    ``env`` defaults to ``cfg.num_envs`` slots of ``cfg.backend`` (any object with the
    ``VecEnv`` interface works: the tests pass probe envs). With ``run_dir`` it writes
    ``last.msgpack``/``best.msgpack`` policies, ``train_state.msgpack`` (resumable with
    ``resume=True``) and ``log.jsonl``. ``eval_env_fn()`` builds the greedy-evaluation env.
    """
    cfg.validate()
    run_dir = Path(run_dir) if run_dir is not None else None
    key = jax.random.PRNGKey(cfg.seed)
    key, k_init = jax.random.split(key)
    params = policy_lib.init_params(k_init, cfg.hidden)
    seen = SeenSeeds()
    if cfg.init_from:
        start_pol = policy_lib.load_policy(cfg.init_from)
        if "critic" not in start_pol.params or start_pol.hidden_size != cfg.hidden:
            raise ValueError(
                f"init_from {cfg.init_from!r} must hold an actor and a critic of hidden size "
                f"{cfg.hidden}, got hidden {start_pol.hidden_size} and parts "
                f"{sorted(start_pol.params)}")
        params = jax.tree_util.tree_map(jnp.asarray, start_pol.params)
        # a fine-tuned policy has seen what the policy it starts from has seen
        seen.inherit(start_pol.config, f"init_from {cfg.init_from!r}")
    tx, update = _optimizer_and_update(cfg)
    opt_state = tx.init(params)
    start, best = 0, math.inf
    if run_dir is not None:
        run_dir.mkdir(parents=True, exist_ok=True)
        if (run_dir / "train_state.msgpack").exists():
            if not resume:
                raise FileExistsError(
                    f"{str(run_dir)!r} already holds a training run: pass --resume to continue "
                    "it, or choose another --run-dir"
                )
            old = files.portable_fields(json.loads((run_dir / "config.json").read_text()))
            # a field the run's config predates (e.g. sa_*) had its default value then
            default = dataclasses.asdict(PPOConfig())
            diff = {k: (old.get(k, default[k]), v)
                    for k, v in files.portable_fields(dataclasses.asdict(cfg)).items()
                    if old.get(k, default[k]) != v}
            # a constant learning rate does not depend on the length of the run, so such a run
            # may be extended (or cut short) on resume; an annealed one may not
            if not cfg.anneal_lr and not old.get("anneal_lr", True):
                diff.pop("total_steps", None)
            if diff:
                raise ValueError(f"--resume with a changed config (old, new): {diff}"
                                 + (" (total_steps may change on resume only with "
                                    "--no-anneal-lr)" if "total_steps" in diff else ""))
            params, opt_state, key, start, best = load_train_state(
                run_dir, cfg, params, opt_state, key)
            # the slots of the run's earlier segments (a resumed run's seeds shift, below)
            if (run_dir / "seeds.json").exists():
                seen.inherit(json.loads((run_dir / "seeds.json").read_text()),
                             f"the run's earlier segments ({run_dir / 'seeds.json'})")
            elif start > 0:
                seen.unknown.append(f"the run in {str(run_dir)!r} was resumed from a "
                                    "checkpoint that records no seeds")
    own_env = env is None
    if own_env:
        # A resumed run draws fresh episodes: the slot seeds move on with the update index.
        base = cfg.seed * 1_000_003 + start * cfg.num_envs
        env = envs.make_vec_env(cfg.backend, cfg.num_envs, base % (2**31 - cfg.num_envs),
                                scenario=cfg.scenario)
    if start < cfg.num_updates:
        seen.add("policy_train", env, "training")
    if eval_env_fn is None and cfg.eval_every and env.__class__ is envs.VecEnv:
        n_eval = min(64, cfg.eval_episodes) or 1
        per = max(1, cfg.eval_episodes // n_eval)
        # Fixed evaluation seeds, far from the training seeds, identical at every evaluation.
        eval_env_fn = lambda: (envs.make_vec_env(cfg.backend, n_eval, 2**30,
                                                 scenario=cfg.scenario), per)

    step_fn = functools.partial(_policy_step, hidden=cfg.hidden)
    value_fn = functools.partial(_value, hidden=cfg.hidden)
    greedy = functools.partial(_greedy, hidden=cfg.hidden)

    book = episodes.Book(env.num_envs).track("return")  # streams the finished episodes
    recent = deque(maxlen=200)  # (return, length, crashed) of the last finished episodes
    history = []
    t0 = time.time()
    with contextlib.ExitStack() as stack:
        if own_env:
            stack.callback(env.close)
        log = stack.enter_context(open(run_dir / "log.jsonl", "a")) if run_dir is not None else None
        bar = stack.enter_context(progress_lib.bar(
            cfg.num_updates * cfg.batch_size, initial=start * cfg.batch_size, desc="ppo",
            unit="step", unit_scale=True, enabled=progress))
        obs = env.reset()
        for u in range(start, cfg.num_updates):
            buf, obs, key, finished = rollout(env, book, obs, params, key, step_fn,
                                              cfg.num_steps)
            for rows in finished:
                recent.extend(zip(rows["return"], rows["length"], rows["crashed"]))
            last_value = value_fn(params, obs)
            key, k = jax.random.split(key)
            batch = Batch(**{f: jnp.asarray(buf[f]) for f in Batch._fields})
            if cfg.sa:
                params, opt_state, stats = update(params, opt_state, batch, last_value, k,
                                                  jnp.float32(cfg.sa_eps_at(u)))
            else:
                params, opt_state, stats = update(params, opt_state, batch, last_value, k)
            stats = {k_: float(v) for k_, v in stats.items()}
            bar.update(cfg.batch_size)
            row = {"update": u + 1, "steps": (u + 1) * cfg.batch_size,
                   "wall_s": round(time.time() - t0, 2), **stats}
            if recent:
                r = np.array(recent, np.float64)
                row.update(ep_return=r[:, 0].mean(), ep_length=r[:, 1].mean(),
                           crash_rate=r[:, 2].mean())
            last_update = u + 1 == cfg.num_updates
            if eval_env_fn is not None and cfg.eval_every and (
                    (u + 1) % cfg.eval_every == 0 or last_update):
                s = evaluate(eval_env_fn, lambda o, p=params: np.asarray(greedy(p, o)))
                # the evaluations pick the best checkpoint: their scenes are model selection
                if s["seeds"] is None:
                    seen.unknown.append("the evaluation env has no slot seeds")
                else:
                    seen.ranges["policy_select"] += [seeds.SeedRange(*r) for r in s["seeds"]]
                score = selection_score(s, cfg.select_min_speed, cfg.select_max_crash)
                row.update(eval_crash_rate=s["crash_rate"], eval_speed=s["mean_speed"],
                           eval_return=s["return"], eval_score=score)
                if run_dir is not None:
                    policy_lib.save_policy(run_dir / "evals" / f"step{row['steps']:09d}.msgpack",
                                           params, _meta(cfg, row, seen))
                if score < best:
                    best = score
                    row["best"] = True
                    if run_dir is not None:
                        policy_lib.save_policy(run_dir / "best.msgpack", params, _meta(cfg, row, seen))
            bar.set_postfix_str(_postfix(row, (u + 1 - start) * cfg.batch_size), refresh=False)
            history.append(row)
            if log is not None:
                log.write(json.dumps(row) + "\n")
                log.flush()
                if (u + 1) % max(cfg.eval_every, 10) == 0 or last_update:
                    policy_lib.save_policy(run_dir / "last.msgpack", params, _meta(cfg, row, seen))
                    save_train_state(run_dir, cfg, params, opt_state, key, u + 1, best)
                    files.write_json(run_dir / "seeds.json", seen.as_json())
    return params, history


# the rollout buffers of a Batch: (field, shape after (T, N), dtype)
_BUFFERS = (("obs", envs.OBS_SHAPE, np.float32), ("action", (), np.int32),
            ("logp", (), np.float32), ("value", (), np.float32), ("reward", (), np.float32),
            ("terminated", (), np.float32), ("done", (), np.float32), ("valid", (), np.float32))


def rollout(env, book: episodes.Book, obs, params, key, step_fn, num_steps: int,
            buffers=None):
    """``num_steps`` steps of every slot of ``env`` from ``obs``, sampling actions with
    ``step_fn(params, obs, key) -> (action, logp, value)``.

    Returns ``(buf, obs, key, finished)``: the time-major NumPy fields of a :class:`Batch`
    (NEXT_STEP reset steps, which ``book`` tracks, get ``valid = 0`` and no reward or episode
    end), the next observation, the advanced key, and per step the episodes that finished then
    (the book's rows: ``return``, ``length``, ``crashed``: the env's ``info["crashed"]``, else
    terminated). ``buffers``: the fields' shapes and types (None: the driving agent's;
    another observation or action: :mod:`jaxguard.adversary`'s)."""
    n = env.num_envs
    buf = {f: np.zeros((num_steps, n, *shape), dtype)
           for f, shape, dtype in (buffers or _BUFFERS)}
    finished = []
    for t in range(num_steps):
        key, k = jax.random.split(key)
        action, logp, value = jax.device_get(step_fn(params, obs, k))
        next_obs, reward, term, trunc, info = env.step(action)
        term, trunc = np.asarray(term, bool), np.asarray(trunc, bool)
        # a crash is what the simulator says: merge-v0 also terminates at the end of its road
        crashed = np.asarray((info or {}).get("crashed", term), bool)
        live = book.live
        buf["obs"][t], buf["action"][t], buf["logp"][t] = obs, action, logp
        buf["value"][t], buf["reward"][t] = value, reward * live
        buf["terminated"][t] = term & live
        buf["done"][t] = (term | trunc) & live
        buf["valid"][t] = live
        book.add("return", reward)
        finished.append(book.end_step(term | trunc, crashed=crashed))
        obs = next_obs
    return buf, obs, key, finished


def evaluate(eval_env_fn, act) -> dict[str, Any]:
    """The greedy evaluation: ``eval_env_fn() -> (env, episodes per slot)``, ``act(obs) ->
    actions``; returns :func:`jaxguard.rollouts.summarize` of its episodes, plus ``seeds``: the
    evaluation env's slot seeds as ``[first, last)`` ranges (None if it has none)."""
    eval_env, per = eval_env_fn()
    with eval_env:
        rec = rollouts.run_episodes(eval_env, lambda o, _t: act(o), per, keep_reset_obs=False)
        slot_seeds = getattr(eval_env, "seeds", None)
    out = rollouts.summarize(rec)
    out["seeds"] = None if slot_seeds is None else seeds.to_json(seeds.from_seeds(slot_seeds))
    return out


def _postfix(row: dict[str, Any], steps: int) -> str:
    return (f"sps {steps / max(row['wall_s'], 1e-9):.0f} "
            f"ret {row.get('ep_return', 0):.1f} len {row.get('ep_length', 0):.1f} "
            f"crash {100 * row.get('crash_rate', 0):.0f}%"
            + (f" | eval crash {100 * row['eval_crash_rate']:.1f}% v {row['eval_speed']:.1f}"
               if "eval_score" in row else ""))


def _meta(cfg: PPOConfig, row: dict[str, Any], seen: SeenSeeds) -> dict[str, Any]:
    scn = cfg.scenario
    return {"hidden": cfg.hidden, "ppo": files.portable_fields(dataclasses.asdict(cfg)),
            # the scenario it was trained in: the studies drive it there by default
            "env": {"id": scn.id, "config": scn.config},
            "trained_steps": row["steps"], "eval": {k: row[k] for k in row if k.startswith("eval")},
            **seen.as_json()}
