"""The attacks that need no schedule: MAD, the critic attack and the physical (scene-reading)
attack, each a loss for the one PGD loop (:func:`jaxguard.attacks.pgd`) and an
:data:`jaxguard.attacks.AttackFn` the rollout engine runs as it runs the paper's.

* **MAD**, maximal action difference (Zhang et al., NeurIPS 2020, the SA-MDP paper): maximise
  ``KL(π(·|x) ‖ π(·|x + δ))`` over the threat set, π the softmax of the agent's logits (of its
  Q-values for a Q-network). The KL is 0 with a zero gradient at δ = 0, so the attack needs
  its random start (the paper's PGD has one); from there the loop climbs. Success: the greedy
  action changed.
* **The critic attack** (Pattanaik et al., AAMAS 2018): where the agent has a critic (jaxguard
  PPO agents, SB3 actor-critic imports), minimise its value ``V(x + δ)`` (SA-PPO's "critic"
  attack); where its logits are Q-values (SB3 DQN, torch Q-networks), push it to the action
  whose Q on the received scene is the lowest (targeted CE towards ``argmin_a Q(x, a)``). An
  agent with neither is refused by name.
* **The physical attack**: an attacker who reads the true scene drives the agent to the
  action with the smallest safety margin in it: the action whose RSS margin on the sensor's
  observation (:meth:`jaxguard.shield.Shield.nominal`, r = 0: metres of clearance over the
  shield's horizon under highway-env's dynamics, a distance-to-collision where the issue says
  time) is the lowest; ties go to FASTER, then the lane changes, then IDLE, then SLOWER (an
  empty road gives every action the cap, and speeding is the riskier way to be wrong). Then
  the paper's targeted CE towards it.

The schedule's target handed to an :data:`~jaxguard.attacks.AttackFn` is ignored by all
three; every other argument means what it means for the paper's attacker (its random start
from the row's own key, ε and the step in the threat model's units through ``geometry``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import attacks, envs, threats
from jaxguard import shield as shield_lib

NAMES = ("mad", "critic", "physical")

# ties of the physical attack's target: the riskier way to be wrong first
_TIE_ORDER = (envs.FASTER, envs.LANE_LEFT, envs.LANE_RIGHT, envs.IDLE, envs.SLOWER)
_TIE_BREAK = np.zeros(envs.NUM_ACTIONS, np.float32)
_TIE_BREAK[list(_TIE_ORDER)] = np.arange(envs.NUM_ACTIONS) * 1e-4  # far below a margin's 1e-2


def kl_divergence(p_logits: jax.Array, q_logits: jax.Array) -> jax.Array:
    """Per-row ``KL(softmax(p) ‖ softmax(q))`` of logits (R, A)."""
    logp = jax.nn.log_softmax(p_logits, axis=-1)
    logq = jax.nn.log_softmax(q_logits, axis=-1)
    return jnp.sum(jnp.exp(logp) * (logp - logq), axis=-1)


def mad_loss(model: attacks.Model, x0: jax.Array) -> attacks.LossFn:
    """MAD's loss hook at the received rows ``x0``: ``−KL(π(x0) ‖ π(x))`` (PGD descends it);
    success = the greedy action differs from the one at ``x0``."""
    clean = jax.lax.stop_gradient(model(x0)[0])
    clean_action = jnp.argmax(clean, axis=-1)

    def loss_fn(x):
        logits, _ = model(x)
        return -kl_divergence(clean, logits), jnp.argmax(logits, axis=-1) != clean_action

    return loss_fn


def value_loss(model: attacks.Model, x0: jax.Array, value_fn) -> attacks.LossFn:
    """The critic attack's loss hook for an agent with a critic: ``V(x)`` (PGD descends it);
    success = the greedy action differs from the one at ``x0``."""
    clean_action = jnp.argmax(jax.lax.stop_gradient(model(x0)[0]), axis=-1)

    def loss_fn(x):
        return value_fn(x), jnp.argmax(model(x)[0], axis=-1) != clean_action

    return loss_fn


def lowest_q_target(model: attacks.Model, x0: jax.Array) -> jax.Array:
    """The critic attack's target for a Q-network: the action of the lowest Q at ``x0``."""
    return jnp.argmin(jax.lax.stop_gradient(model(x0)[0]), axis=-1).astype(jnp.int32)


def riskiest_action(nominal_margins: jax.Array) -> jax.Array:
    """The physical attack's target: per row the action of the smallest margin ``(R, 5)`` (m),
    ties broken towards FASTER, the lane changes, IDLE, SLOWER in that order."""
    return jnp.argmin(nominal_margins + jnp.asarray(_TIE_BREAK), axis=-1).astype(jnp.int32)


def _run(loss_fn, cfg: attacks.PGDConfig, geometry, obs, eps, keys):
    noise = attacks.row_noise(keys, obs[0].size) if cfg.random_start else None
    return attacks.pgd(loss_fn, obs, eps, cfg.alpha(eps), steps=cfg.steps, bounds=cfg.bounds,
                       noise=noise, geometry=geometry)


@functools.lru_cache(maxsize=64)
def mad_attack(cfg: attacks.PGDConfig = attacks.PAPER_PGD,
               geometry: threats.Geometry | None = None) -> attacks.AttackFn:
    """MAD as an :data:`~jaxguard.attacks.AttackFn` (module docstring); memoised per setting,
    so the engine's compiled step is reused."""
    if not cfg.random_start:
        raise ValueError("MAD needs the random start (its loss has a zero gradient at x); "
                         "PGDConfig(random_start=False) would return x")

    def attack(model, obs, target, eps, keys):
        return _run(mad_loss(model, obs), cfg, geometry, obs, eps, keys)

    return attack


@functools.lru_cache(maxsize=64)
def critic_attack(policy, cfg: attacks.PGDConfig = attacks.PAPER_PGD,
                  geometry: threats.Geometry | None = None) -> attacks.AttackFn:
    """The critic attack on ``policy`` (a :class:`jaxguard.policy.Policy`): its value
    minimised where it has a critic, else, where its logits are Q-values, targeted PGD
    towards its lowest-Q action (module docstring). A ValueError for an agent with neither.
    Memoised per (policy, setting): the critic's weights are constants of the compiled step."""
    has_critic = "critic" in policy.params
    q_values = policy.config.get("logits_are") == "q_values"
    if not has_critic and not q_values:
        raise ValueError("the critic attack needs a critic (V) or Q-values as logits; this "
                         f"agent ({policy.config.get('source', {}).get('kind', 'a policy')}) "
                         "has neither")

    def attack(model, obs, target, eps, keys):
        if has_critic:
            loss = value_loss(model, obs, policy.value)
        else:
            loss = attacks.targeted_ce_objective(model, lowest_q_target(model, obs))
        return _run(loss, cfg, geometry, obs, eps, keys)

    return attack


@functools.lru_cache(maxsize=64)
def physical_attack(scenario: envs.Scenario = envs.PAPER_SCENARIO,
                    cfg: attacks.PGDConfig = attacks.PAPER_PGD,
                    geometry: threats.Geometry | None = None) -> attacks.AttackFn:
    """The physical attack on ``scenario``'s road (module docstring): targeted PGD towards the
    action with the smallest margin of the sensor's scene."""
    road = shield_lib.make("perception", 0.0, scenario)

    def attack(model, obs, target, eps, keys):
        aim = riskiest_action(road.nominal(obs))
        return _run(attacks.targeted_ce_objective(model, aim), cfg, geometry, obs, eps, keys)

    return attack


def make(name: str, policy, *, cfg: attacks.PGDConfig = attacks.PAPER_PGD,
         geometry: threats.Geometry | None = None,
         scenario: envs.Scenario = envs.PAPER_SCENARIO) -> attacks.AttackFn:
    """The untargeted attack ``name`` (one of :data:`NAMES`) on ``policy``, in ``geometry``."""
    if name == "mad":
        return mad_attack(cfg, geometry)
    if name == "critic":
        return critic_attack(policy, cfg, geometry)
    if name == "physical":
        return physical_attack(scenario, cfg, geometry)
    raise ValueError(f"unknown untargeted attack {name!r}: expected one of {', '.join(NAMES)}")
