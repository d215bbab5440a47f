"""The guarded agent (paper §5, Figure 3): action space A* = A ∪ {failsafe}.

The guard scores the agent's hidden state z1 ‖ z2 on every observation it receives; when the
score exceeds ρ it takes the failsafe action (pull over to the emergency lane) instead of the
agent's action, and the episode stops there: a safe stop, not a crash. ρ is set on held-out
clean data for a target false-positive rate (the paper: 10 %).

Because the guard changes nothing before its first alarm, a guarded episode is the unguarded
episode cut at its first alarm (``docs/protocol.md``, 'The guard shortcut'). The sweep uses
that: it scores every step of the unguarded attacked rollouts once, and the guarded outcome for
every detector and threshold follows exactly (:func:`guarded_outcomes`).
``tests/test_guard.py`` checks the shortcut against a real closed-loop run of
:class:`GuardedPolicy`.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import envs, metrics
from jaxguard.detectors import Detector, ScoreFn
from jaxguard.policy import Policy

FAILSAFE = envs.FAILSAFE  # id 5: the action added to A
ACTIONS_STAR = (*envs.ACTIONS, "FAILSAFE")



def _scaler_arrays(scaler) -> tuple[jax.Array, jax.Array]:
    # default float dtype: float32, or float64 under jax_enable_x64 (exact gradient checks)
    dtype = jnp.zeros(()).dtype
    return jnp.asarray(scaler.mean_, dtype), jnp.asarray(scaler.scale_, dtype)


def make_score_fn(scaler, detector) -> ScoreFn:
    """z (n, 2H) -> score (n,): the fitted StandardScaler, then the detector, traceable.

    A jaxguard :class:`~jaxguard.detectors.Detector` scores through its exact ``score_fn()``
    (differentiable, or piecewise constant for HBOS and IForest: see :func:`make_surrogate_fn`).
    Any other fitted detector with a ``decision_function`` (a PyOD model, say) is called on the
    host through ``jax.pure_callback``, so the guard can sit inside a jitted step either way.
    """
    mean, scale = _scaler_arrays(scaler)
    if isinstance(detector, Detector):
        f = detector.score_fn()

        def score(z):
            return f((z - mean) / scale)
    elif callable(getattr(detector, "decision_function", None)):
        def host(x):
            return np.asarray(detector.decision_function(np.asarray(x, np.float64)), np.float32)

        def score(z):
            x = (z - mean) / scale
            return jax.pure_callback(host, jax.ShapeDtypeStruct(z.shape[:1], jnp.float32), x
                                     ).astype(x.dtype)
    else:
        raise TypeError(f"detector must be a jaxguard.detectors.Detector or have a "
                        f"decision_function, got {type(detector).__name__}")
    return score


def make_surrogate_fn(scaler, detector, temperature: float = 0.1) -> ScoreFn:
    """z (n, 2H) -> a smooth stand-in of the score of a piecewise-constant detector (HBOS,
    IForest: ``detector.surrogate_fn``) after the scaler, for an attacker's gradient."""
    if not (isinstance(detector, Detector) and detector.surrogate):
        raise ValueError(f"{type(detector).__name__} has no surrogate score "
                         "(jaxguard.detectors.SURROGATE lists those that do)")
    mean, scale = _scaler_arrays(scaler)
    f = detector.surrogate_fn(temperature)
    return lambda z: f((z - mean) / scale)


@dataclass(frozen=True, eq=False)
class GuardedPolicy:
    """``act(obs)`` in A* = {0..4} ∪ {FAILSAFE}: FAILSAFE exactly when score(z(obs)) > rho."""

    policy: Policy
    score_fn: ScoreFn
    rho: float

    def score(self, obs: jax.Array) -> jax.Array:
        return self.score_fn(self.policy.hidden(obs).reshape(-1, self.policy.z_dim)
                             ).reshape(obs.shape[:-2])

    def alarm(self, obs: jax.Array) -> jax.Array:
        return self.score(obs) > self.rho

    def act(self, obs: jax.Array) -> jax.Array:
        return jnp.where(self.alarm(obs), FAILSAFE, self.policy.act(obs)).astype(jnp.int32)


def guarded_outcomes(crashed: np.ndarray, first_alarm: np.ndarray) -> dict[str, np.ndarray]:
    """Per-episode outcome with the guard from the unguarded episode and its first alarm step
    (−1: none). Stopped = an alarm fired (the car pulled over); crashed = it crashed without the
    guard and no observation up to and including the last (crashing) decision raised an alarm."""
    crashed = np.asarray(crashed, bool)
    first_alarm = np.asarray(first_alarm)
    stopped = first_alarm >= 0
    return {"crashed": crashed & ~stopped, "stopped": stopped}


def guarded_summary(crashed: np.ndarray, first_alarm: np.ndarray) -> dict:
    """One cell's guarded outcome as a results row: ``episodes``, ``crash_rate`` with the guard,
    ``crash_rate_unguarded`` and ``stop_rate``, each with its Wilson 95 % interval (``*_ci95``),
    and ``mean_steps_to_alarm`` (steps up to and including the first alarm, over the stopped
    episodes; None without one). The one place every study turns outcomes into rates."""
    crashed = np.asarray(crashed, bool)
    first_alarm = np.asarray(first_alarm)
    g = guarded_outcomes(crashed, first_alarm)
    n = len(first_alarm)
    row: dict = {"episodes": n}
    for key, k in (("crash_rate", g["crashed"].sum()), ("crash_rate_unguarded", crashed.sum()),
                   ("stop_rate", g["stopped"].sum())):
        row[key] = int(k) / n
        row[f"{key}_ci95"] = list(metrics.wilson_interval(int(k), n))
    steps = first_alarm[first_alarm >= 0] + 1
    row["mean_steps_to_alarm"] = float(steps.mean()) if len(steps) else None
    return row
