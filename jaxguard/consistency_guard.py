"""The temporal-consistency guard: how surprising each received observation is, given the one
received before it and the action the agent then took, and its combination with a hidden-state
guard.

A hidden-state guard scores one observation at a time (``jaxguard.guard``: z -> score). This one
needs the previous received observation and the previous action, so it is a score over
trajectories: :meth:`ConsistencyGuard.score_trajectory` turns recorded drives (``obs_seq (E, T,
5, 4)`` and ``action_seq (E, T)`` of ``jaxguard.attacked_rollouts.run_conditions`` with
``keep_trajectory`` and ``keep_actions``) into per-step scores ``(E, T)``, NaN after each end,
which is the form every rule of ``jaxguard.calibration`` (``per_episode`` among them) and the
guard shortcut take. Step 0 of a drive has no predecessor and scores 0, the least a surprise
can be, so it never raises an alarm and never stands for a missing score (a NaN would end the
drive for ``calibration.check_trajectories``).

:func:`combined` is the max over guards of their standardised scores, each standardised by the
RANKS of its clean scores (``calibration.rank_standardization``, the house default for
sequential rules): a surprise is a heavy-tailed sum of squares with an atom at 0 (step 0),
a hidden-state score has its own tail, and only on the rank scale does "the larger of the two"
compare like with like on clean drives (with μ and σ the heavier clean tail would win the max
on clean drives and set ρ alone). Above its clean maximum a standardised score grows by σ
units, so one step far beyond every clean step still counts for more than a rank could.
Calibrate the combination per episode like any score, with standardisations fitted on clean
drives other than the calibration ones.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import calibration, dynamics, envs


def _check_seq(obs_seq, act_seq) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    obs = np.asarray(obs_seq, np.float32)
    if obs.ndim != 4 or obs.shape[2:] != envs.OBS_SHAPE:
        raise ValueError(f"obs_seq must have shape (E, T, {envs.OBS_SHAPE[0]}, "
                         f"{envs.OBS_SHAPE[1]}), got {obs.shape}")
    act = np.asarray(act_seq)
    real = ~np.isnan(obs).any(axis=(2, 3))
    if act.shape != real.shape:
        raise ValueError(f"act_seq must have shape {real.shape} (E, T) for obs_seq of shape "
                         f"{obs.shape}, got {act.shape}")
    if act.dtype.kind not in "iu":
        raise ValueError(f"act_seq must hold integer action ids, got dtype {act.dtype}")
    bad = real & ((act < 0) | (act >= envs.NUM_ACTIONS))
    if bad.any():
        e, t = np.argwhere(bad)[0]
        raise ValueError(f"act_seq[{e}, {t}] = {int(act[e, t])} at a real step; ids must lie "
                         f"in [0, {envs.NUM_ACTIONS}) ({', '.join(envs.ACTIONS)})")
    return obs, act, real


@jax.jit
def _pair_surprise(params, scale, obs_prev, act_prev, obs):
    return dynamics.surprise(params, scale, obs_prev, act_prev, obs)


@dataclass(frozen=True, eq=False)
class ConsistencyGuard:
    """A fitted one-step model (``params`` from :func:`jaxguard.dynamics.fit`) with its residual
    scale (``scale (5, 4)``, :func:`jaxguard.dynamics.residual_scale` on held-out clean
    transitions); ``meta`` records what it was fitted on (the noise level, for one)."""

    params: dict[str, Any]
    scale: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def surprise(self, obs_prev: jax.Array, act_prev: jax.Array, obs: jax.Array) -> jax.Array:
        """``(...,)``: :func:`jaxguard.dynamics.surprise` of ``obs`` given ``obs_prev`` and
        ``act_prev``. Traceable, differentiable: an attacker's consistency term."""
        return dynamics.surprise(self.params, jnp.asarray(self.scale), obs_prev, act_prev, obs)

    def score_trajectory(self, obs_seq, act_seq) -> np.ndarray:
        """``(E, T)`` float64 per-step scores of received drives ``obs_seq (E, T, 5, 4)`` (NaN
        after each end) given the actions taken ``act_seq (E, T)`` (−1 after the end): 0 at
        step 0, the surprise of step t given step t − 1 after it, NaN after the end. All steps
        in one batched call."""
        obs, act, real = _check_seq(obs_seq, act_seq)
        e, t = real.shape
        out = np.full((e, t), np.nan)
        out[:, 0] = np.where(real[:, 0], 0.0, np.nan)
        if t > 1:
            pair = real[:, :-1] & real[:, 1:]
            # padding (NaN obs, action −1) is replaced by a harmless real value and masked out
            prev = np.where(pair[..., None, None], obs[:, :-1], 0.0)
            cur = np.where(pair[..., None, None], obs[:, 1:], 0.0)
            a = np.where(pair, act[:, :-1], 0).astype(np.int32)
            s = np.asarray(_pair_surprise(self.params, jnp.asarray(self.scale), prev, a, cur))
            out[:, 1:] = np.where(pair, s, np.nan)
        return out

    def save(self, path) -> Any:
        """A checkpoint as :func:`jaxguard.dynamics.save` writes it (no pickle)."""
        layers = dynamics._layers_of(self.params)
        return dynamics.save(path, self.params, self.scale,
                             dynamics.DynamicsConfig(layers=layers), self.meta)


def fit_guard(key: jax.Array, train: tuple[Any, Any], held_out: tuple[Any, Any],
              config: dynamics.DynamicsConfig | None = None,
              meta: dict[str, Any] | None = None) -> ConsistencyGuard:
    """Fit the model on the clean drives ``train = (obs_seq, act_seq)`` and its residual scale
    on the clean drives ``held_out`` (other drives: the steps of a drive are correlated, so a
    held-out split of steps would leak). Deterministic given ``key``. ``config``: default
    :class:`jaxguard.dynamics.DynamicsConfig`."""
    config = dynamics.DynamicsConfig() if config is None else config
    params = dynamics.fit(key, *dynamics.transitions(*train), config)
    scale = dynamics.residual_scale(params, *dynamics.transitions(*held_out),
                                    min_scale=config.min_scale)
    return ConsistencyGuard(params, scale, dict(meta or {}))


def fit_on_clean_drives(policy, alpha: float, *, seed: int = 0, train: int = 96,
                        held_out: int = 48, calibration_drives: int = 100, sensor_noise=None,
                        key: jax.Array | None = None
                        ) -> tuple[ConsistencyGuard, calibration.Calibration]:
    """A guard for ``policy`` and its per-episode rule at ``alpha``, from clean drives of the
    held-out seed streams of user seed ``seed`` (:mod:`jaxguard.seeds`): ``train`` +
    ``held_out`` drives of the detector_fit stream fit the model and its residual scale, and
    ``calibration_drives`` of the calibration stream set ρ, so that drives of the evaluation
    stream are scored by a guard that saw none of them (nor the policy's training slots).
    ``sensor_noise``: the noise the drives are made with (the guard is fitted at the level it
    is judged at)."""
    from jaxguard import attacked_rollouts, seeds

    clean = [attacked_rollouts.Condition("none", 0.0)]
    kw = {"keep_trajectory": True, "keep_actions": True, "sensor_noise": sensor_noise}
    fit = attacked_rollouts.run_conditions(policy, clean, train + held_out,
                                           seed=seeds.stream_start("detector_fit", seed), **kw)[0]
    cal = attacked_rollouts.run_conditions(policy, clean, calibration_drives,
                                           seed=seeds.stream_start("calibration", seed), **kw)[0]
    o, a = fit["obs_seq"], fit["action_seq"]
    g = fit_guard(jax.random.PRNGKey(seed) if key is None else key, (o[:train], a[:train]),
                  (o[train:], a[train:]))
    rule = calibration.per_episode(g.score_trajectory(cal["obs_seq"], cal["action_seq"]), alpha)
    return g, rule


def load_guard(path) -> ConsistencyGuard:
    """A :class:`ConsistencyGuard` from a checkpoint written by :meth:`ConsistencyGuard.save`."""
    params, scale, _, meta = dynamics.load(path)
    return ConsistencyGuard(params, scale, meta)


# --------------------------------------------------------------------------- the combination


def standardizations(clean_scores: Mapping[str, Any]) -> dict[str, calibration.Standardization]:
    """``{name: rank standardisation}`` of each guard's clean per-step scores ``(E, T)`` (module
    docstring: why ranks). Fit on clean drives that neither train the guards nor calibrate ρ."""
    if not clean_scores:
        raise ValueError("clean_scores must name at least one guard's scores")
    return {k: calibration.rank_standardization(v) for k, v in clean_scores.items()}


def combined(scores: Mapping[str, Any], standardize: Mapping[str, calibration.Standardization]
             ) -> np.ndarray:
    """``(E, T)``: the max over guards of their standardised scores, ``scores`` ``{name: (E,
    T)}`` (NaN after each end, the same ends for every guard), each standardised by
    ``standardize[name]`` (:func:`standardizations`)."""
    if not scores:
        raise ValueError("scores must name at least one guard's scores")
    missing = sorted(set(scores) - set(standardize))
    if missing:
        raise ValueError(f"no standardization for {missing}; have {sorted(standardize)}")
    zs, ends = [], None
    for name, s in scores.items():
        s, length = calibration.check_trajectories(s, None, f"scores[{name!r}]")
        if ends is None:
            ends = (name, s.shape, length)
        elif s.shape != ends[1] or not np.array_equal(length, ends[2]):
            raise ValueError(f"scores[{name!r}] (shape {s.shape}) does not cover the same "
                             f"episodes and steps as scores[{ends[0]!r}] (shape {ends[1]})")
        zs.append(standardize[name].z(s))
    return np.max(np.stack(zs), axis=0)  # NaN after the end in every guard: NaN there too
