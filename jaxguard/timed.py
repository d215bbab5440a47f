"""The strategically timed attack (Lin et al., IJCAI 2017): attack only the few steps of a drive
where the victim's preference between actions is strongest, at most ``k`` of them.

The victim's preference at a received observation is ``c(s) = max_a π(a|s) − min_a π(a|s)``.
The attacker changes the observation only where ``c(s) ≥ β`` and it has changed fewer than
``k`` of the drive's earlier steps; elsewhere the victim receives the true scene. Its
threshold is set once per victim, where a clean drive would meet it on ``k`` of its steps: β is
the ``1 − k/T`` quantile of ``c`` over every step of 64 clean drives of the ``adversary_select``
stream (T the scenario's steps per drive; an attacker watching the victim before it strikes),
so it attacks about the ``k`` most decided moments of a drive and never more than ``k``. On the
steps it attacks it is another attack (a schedule's targeted PGD, MAD, ...) at the drive's ε.

Its name in a study is ``timed:ATTACK:K`` (e.g. ``timed:speed:4``); it runs as a
:data:`jaxguard.attacks.HistoryAttackFn` (the rollouts carry each drive's count of attacked
steps, :attr:`jaxguard.attacks.History.spent`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import attacks, envs, seeds

CALIBRATION_DRIVES = 64


def preference(logits: jax.Array) -> jax.Array:
    """Lin et al.'s ``c(s)``: per row the largest action probability minus the smallest."""
    p = jax.nn.softmax(logits, axis=-1)
    return jnp.max(p, axis=-1) - jnp.min(p, axis=-1)


def threshold(policy, k: int, scenario: envs.Scenario = envs.PAPER_SCENARIO,
              backend: str = "envpool") -> float:
    """β: the ``1 − k/T`` quantile of the victim's preference over every step of
    :data:`CALIBRATION_DRIVES` clean drives of the ``adversary_select`` stream (module
    docstring); 0 when ``k ≥ T`` (every step may be attacked)."""
    return _threshold(policy, int(k), scenario, backend)


@functools.lru_cache(maxsize=32)
def _threshold(policy, k: int, scenario, backend) -> float:
    from jaxguard import rollouts

    steps = int(scenario.max_steps)
    if k >= steps:
        return 0.0
    logits = jax.jit(policy.logits)
    seen = []

    def act(obs, t):
        lg = logits(obs)
        seen.append(np.asarray(preference(lg)))
        return np.asarray(jnp.argmax(lg, -1))

    rollouts.stream_episodes(backend, act, CALIBRATION_DRIVES, seed=seeds.ADVERSARY_SELECT,
                             scenario=scenario)
    return float(np.quantile(np.concatenate(seen), 1.0 - k / steps))


@functools.lru_cache(maxsize=64)
def timed_attack(inner: attacks.AttackFn, k: int, beta: float) -> attacks.HistoryAttackFn:
    """``inner`` on the rows whose preference is at least ``beta`` while their drive has
    spent fewer than ``k`` attacked steps; the rest receive the observation itself."""

    def attack(model, obs, target, eps, keys, hist):
        go = (preference(model(obs)[0]) >= beta) & (hist.spent < k)
        x = inner(model, obs, target, eps, keys)
        return jnp.where(go[:, None, None], x, obs)

    return attack
